"""What the disturbance tests tested, per sample, is exposed as the kernel's own numbers.

``acc_error`` (m/s²), ``mag_error`` and ``mag_threshold`` (µT), ``dip`` and ``dip_ref`` (rad) are the very
values the kernel compares with ε_a, ε_m and the dip threshold on that sample: the tests below check them
against a direct computation on simple inputs, their NaN rules, and that the accept/reject flags follow
from them and the thresholds exactly (to the last bit at the threshold)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agof_viz import quaternion as qt
from agof_viz.filters.agof import Agof, AgofParams, agof_batch
from agof_viz.synthetic import agof_scenario, earth_field

RATE = 100.0
FIELD = earth_field(50.0, 60.0)  # ENU, µT: 50 µT dipping 60° below the horizontal
Q = qt.from_rotvec([0.3, -0.2, 1.1])  # some tilted, turned sensor
TESTED = ("acc_error", "mag_error", "mag_threshold", "dip", "dip_ref")


def still(n: int, q=Q, acc_norm: float = 9.81, field=FIELD):
    """A sensor held still at ``q``: (t, gyr, acc, mag) with exact readings."""
    t = np.arange(n) / RATE
    acc = np.tile(qt.rotate_inverse(q, [0.0, 0.0, acc_norm]), (n, 1))
    mag = np.tile(qt.rotate_inverse(q, field), (n, 1))
    return t, np.zeros((n, 3)), acc, mag


def dip_of(v) -> float:
    """Dip of an ENU field (rad, positive below the horizontal)."""
    return math.atan2(-v[2], math.hypot(v[0], v[1]))


def after_init(res) -> np.ndarray:
    """Samples that came after initialisation (the sample that completes it is not tested yet)."""
    return np.r_[False, res.initialised[:-1]]


def live(params: AgofParams, t, gyr, acc, mag) -> dict[str, np.ndarray]:
    """The new fields read from :class:`Agof` after every sample (the live path)."""
    f = Agof(params)
    rows = []
    for i in range(t.shape[0]):
        m = None if np.isnan(mag[i]).all() else mag[i]
        f.update(t[i], gyr[i], acc[i], m)
        rows.append([getattr(f, name) for name in TESTED])
    return dict(zip(TESTED, np.array(rows).T, strict=True))


@pytest.mark.parametrize("mode", ["paper", "recommended"])
def test_still_sensor_acc_error_is_its_distance_from_g(mode):
    """Held still, reading 9.81 m/s² with g = 9.80665: acc_error = |9.81 − g| on every sample once
    initialised (the low-passed vector of the recommended mode is the same constant vector), when the
    test compares with the fixed g."""
    g = 9.80665
    t, gyr, acc, mag = still(300)
    res = agof_batch(t, gyr, acc, mag, getattr(AgofParams, mode)(gravity=g, gravity_ref="fixed"))
    on = after_init(res)
    assert on.sum() > 150
    assert np.allclose(res.acc_error[on], abs(9.81 - g), rtol=0, atol=1e-12)
    assert not res.acc_rejected[on].any()
    assert np.allclose(res.mag_error[on], 0.0, atol=1e-12)
    assert np.allclose(res.mag_threshold[on], AgofParams().eps_mag)
    assert np.allclose(res.dip_ref[on], math.radians(60.0), atol=1e-9)


def test_acc_error_is_measured_from_the_norm_read_at_rest():
    """gravity_ref='initial' (the recommended mode): an accelerometer reading 2 % low (9.61 m/s² at rest)
    is not taken for acceleration; the ε_a test compares with the norm of the initial still window."""
    t, gyr, acc, mag = still(300)
    low = acc * 0.98
    for ref, expected in (("initial", 0.0), ("fixed", 9.81 - 0.98 * 9.81)):
        res = agof_batch(t, gyr, low, mag, AgofParams(gravity_ref=ref, eps_acc=0.1))
        on = after_init(res)
        assert np.allclose(res.acc_error[on], expected, atol=1e-9), ref
        assert res.acc_rejected[on].all() == (ref == "fixed")


# fields added (earth frame, µT): passes both tests; fails ε_m (×2); fails both; and one that turns the
# field to a 67° dip at the same norm, which only the dip test sees
ADDED = [[3.0, 0.0, 0.0], [0.0, 0.0, -10.0], [0.0, -4.0, 2.0], [-6.0, 5.0, 0.0],
         (earth_field(50.0, 67.0) - FIELD).tolist()]


@pytest.mark.parametrize("added", ADDED)
def test_added_field_gives_its_norm_change_and_dip(added):
    """A field added at t = 2 s: mag_error = | ‖m₀ + Δ‖ − ‖m₀‖ |, dip = the dip of m₀ + Δ against the
    reference dip of 60°, and the flags are what the thresholds say (paper: ε_m only)."""
    t, gyr, acc, mag = still(400)
    disturbed = FIELD + np.array(added)
    after = t >= 2.0
    mag[after] = qt.rotate_inverse(Q, disturbed)
    expected_error = abs(np.linalg.norm(disturbed) - np.linalg.norm(FIELD))
    for params in (AgofParams.paper(), AgofParams.recommended()):
        res = agof_batch(t, gyr, acc, mag, params)
        assert np.allclose(res.mag_error[after], expected_error, rtol=0, atol=1e-9)
        assert np.allclose(res.mag_threshold[after], params.eps_mag)
        if params.eps_dip is None:
            assert np.isnan(res.dip).all()
            assert (res.mag_rejected[after] == (expected_error > params.eps_mag)).all()
        else:
            assert np.allclose(res.dip[after], dip_of(disturbed), rtol=0, atol=1e-9)
            assert np.allclose(res.dip_ref[after], math.radians(60.0), rtol=0, atol=1e-9)
            off = abs(dip_of(disturbed) - math.radians(60.0)) > params.eps_dip
            assert (res.mag_rejected[after] == (expected_error > params.eps_mag or off)).all()


def test_recommended_mode_tests_the_low_passed_accelerometer():
    """A 0.1 s jolt of +3 m/s² along up: the raw reading is 3 m/s² off g, but the vector tested is the
    3 s low-pass, whose error grows by 3·(1 − (1 − k)ⁿ) — and it is that one which is exposed and passes."""
    t, gyr, acc, mag = still(400, q=np.array([1.0, 0.0, 0.0, 0.0]), acc_norm=9.81)
    jolt = (t >= 2.0) & (t < 2.1)
    acc[jolt, 2] += 3.0
    params = AgofParams.recommended()
    res = agof_batch(t, gyr, acc, mag, params)
    k = 1.0 - math.exp(-(1.0 / RATE) / params.acc_lowpass)
    n = np.cumsum(jolt)[jolt]
    assert np.allclose(res.acc_error[jolt], 3.0 * (1.0 - (1.0 - k) ** n), rtol=0, atol=1e-9)
    assert res.acc_error[jolt].max() < params.eps_acc and not res.acc_rejected[jolt].any()
    paper = agof_batch(t, gyr, acc, mag, AgofParams.paper())  # the raw vector: 3 m/s² off, rejected
    assert np.allclose(paper.acc_error[jolt], 3.0, atol=1e-9) and paper.acc_rejected[jolt].all()


def test_acc_threshold_is_exactly_the_kernels():
    """Paper mode (no low-pass), a level sensor reading ‖a‖ = z: the ε_a test compares acc_error with
    eps_acc itself. Readings one ulp apart around g + ε_a: exactly those with acc_error > ε_a are rejected,
    one at acc_error == ε_a is not."""
    params = AgofParams.paper()
    g, eps = params.gravity, params.eps_acc
    level = np.array([1.0, 0.0, 0.0, 0.0])
    t, gyr, acc, mag = still(300, q=level, acc_norm=g)
    z = g + eps
    zs = [z]
    for _ in range(6):
        zs.append(np.nextafter(zs[-1], math.inf))
        zs.insert(0, np.nextafter(zs[0], -math.inf))
    probe = slice(200, 200 + 2 * len(zs))
    acc[probe, 2] = np.repeat(zs, 2)[: probe.stop - probe.start]
    acc[probe.stop:, 2] = np.repeat([g + eps - 1e-9, g + eps + 1e-9], 50)[: 300 - probe.stop]
    res = agof_batch(t, gyr, acc, mag, params)
    on = after_init(res)
    err = np.abs(acc[:, 2] - g)  # ‖(0, 0, z)‖ = z exactly in IEEE arithmetic
    assert np.array_equal(res.acc_error[on], err[on])
    assert np.array_equal(res.acc_rejected[on], res.acc_error[on] > eps)
    tested = res.acc_error[200:]
    assert (tested == eps).any() and (tested > eps).any() and (tested < eps).any()
    assert not res.acc_rejected[200:][tested == eps].any()
    # the nearest errors above and below ε_a, one ulp of the reading away from it: rejected, not rejected
    above, below = tested[tested > eps].min(), tested[tested < eps].max()
    assert above - eps <= np.spacing(z) and eps - below <= np.spacing(z)
    assert res.acc_rejected[200:][tested == above].all()
    assert not res.acc_rejected[200:][tested == below].any()


def test_mag_threshold_is_exactly_the_kernels():
    """Paper mode: the field's norm pushed to within 1e-12…1e-6 µT of ‖m₀‖ ± ε_m on either side; every
    sample is rejected exactly when its mag_error exceeds its mag_threshold."""
    params = AgofParams.paper()
    t, gyr, acc, mag = still(400)
    m0 = np.linalg.norm(FIELD)
    deltas = np.array([d * s for d in (1e-12, 1e-9, 1e-6) for s in (-1.0, 1.0)])
    norms = np.concatenate([m0 + params.eps_mag + deltas, m0 - params.eps_mag - deltas])
    rows = np.arange(200, 200 + 4 * norms.size)
    mag[rows] = mag[rows] * np.repeat(norms, 4)[:, None] / m0
    res = agof_batch(t, gyr, acc, mag, params)
    on = after_init(res)
    assert np.array_equal(res.mag_rejected[on], res.mag_error[on] > res.mag_threshold[on])
    probe = res.mag_error[rows]
    assert (probe > params.eps_mag).any() and (probe <= params.eps_mag).any()
    assert np.allclose(probe, np.abs(np.linalg.norm(mag[rows], axis=1) - m0), rtol=0, atol=1e-9)


@pytest.mark.parametrize("changes", [
    {},
    {"eps_mag_rel": 0.04, "mag_test_tau": 0.5},
    {"eps_dip": math.radians(2.0), "selection": "predicted"},
    {"preset": "paper"},
    {"preset": "paper", "acc_lowpass": 1.0, "eps_dip": 0.1},
])
def test_flags_follow_from_the_exposed_numbers(changes):
    """On the synthetic scenario (motion, bursts, a magnet): with no hysteresis the flags are exactly
    the exposed numbers compared with the thresholds, sample by sample."""
    changes = dict(changes)
    params = getattr(AgofParams, changes.pop("preset", "recommended"))(**changes)
    sc = agof_scenario(1, duration=100.0)  # the magnet at 62–77 s, the shaking at 88–92 s
    mag = sc.mag.copy()
    mag[::9] = np.nan
    res = agof_batch(sc.t, sc.gyr, sc.acc, mag, params)
    on = after_init(res) & res.applied
    assert np.array_equal(res.acc_rejected[on], ~(res.acc_error[on] <= params.eps_acc))
    if params.acc_lowpass < 3.0:  # the 3 s low-pass of the recommended mode rides out the shaking
        assert res.acc_rejected[on].any()
    tested = on & np.isfinite(res.mag_error)
    failed = res.mag_error > res.mag_threshold
    if params.eps_dip is not None:
        failed |= np.abs(res.dip - res.dip_ref) > params.eps_dip
    assert np.array_equal(res.mag_rejected[tested], failed[tested])
    assert res.mag_rejected[tested].any() and not res.mag_rejected[tested].all()
    if params.eps_mag_rel is not None:
        m0 = res.mag_threshold[tested] / params.eps_mag_rel
        assert np.allclose(m0, np.linalg.norm(earth_field()), rtol=0.02)
    if params.acc_lowpass == 0:  # the raw vector is the one tested
        valid = on & np.isfinite(res.acc_error)
        assert np.allclose(res.acc_error[valid],
                           np.abs(np.linalg.norm(sc.acc[valid], axis=1) - params.gravity), rtol=0, atol=1e-12)


def test_hysteresis_rejects_more_than_the_tests():
    """With ``mag_clean_time`` a field that passes the tests may still be distrusted for a while: the
    flags are a superset of the failed tests, never fewer."""
    params = AgofParams.recommended(mag_clean_time=1.0)
    sc = agof_scenario(1, duration=100.0)  # the magnet at 62–77 s, the shaking at 88–92 s
    res = agof_batch(sc.t, sc.gyr, sc.acc, sc.mag, params)
    tested = res.initialised & np.isfinite(res.mag_error)
    failed = (res.mag_error > res.mag_threshold) | (np.abs(res.dip - res.dip_ref) > params.eps_dip)
    assert res.mag_rejected[tested & failed].all()
    assert (res.mag_rejected & ~failed)[tested].any()


def test_nan_where_nothing_was_tested():
    """NaN before initialisation, on skipped samples (repeated timestamp, bad gyro), for an invalid
    accelerometer (acc_error), for a missing or invalid field reading (mag_error, mag_threshold, dip);
    dip_ref from the reference on, whatever the sample."""
    t, gyr, acc, mag = still(300)
    mag[210] = np.nan  # no reading
    mag[211] = [np.inf, 0.0, 0.0]  # invalid reading
    acc[212] = 0.0  # invalid accelerometer
    t[213] = t[212]  # repeated timestamp: skipped
    gyr[214] = np.nan  # bad gyro: skipped
    params = AgofParams.recommended()
    res = agof_batch(t, gyr, acc, mag, params)
    first = int(np.argmax(res.initialised))
    assert 0 < first < 200
    for name in ("acc_error", "mag_error", "mag_threshold", "dip"):
        arr = getattr(res, name)
        assert np.isnan(arr[: first + 1]).all(), name  # the completing sample is not tested either
        assert np.isfinite(arr[first + 1: 210]).all(), name
        assert np.isnan(arr[213:215]).all(), name
        assert np.isfinite(arr[215:]).all(), name
    assert np.isnan(res.dip_ref[:first]).all() and np.isfinite(res.dip_ref[first:]).all()
    for name in ("mag_error", "mag_threshold", "dip"):
        assert np.isnan(getattr(res, name)[210:212]).all() and np.isfinite(getattr(res, name)[212])
    assert np.isfinite(res.acc_error[210:212]).all() and np.isnan(res.acc_error[212])
    assert not res.applied[213] and not res.applied[214]
    assert res.acc_rejected[212] and res.mag_rejected[211] and not res.mag_rejected[210]
    # the same from the live path
    got = live(params, t, gyr, acc, mag)
    for name in TESTED:
        assert np.array_equal(got[name], getattr(res, name), equal_nan=True), name


def test_dip_off_without_the_dip_test_and_ref_after_a_mag_less_start():
    t, gyr, acc, mag = still(400)
    res = agof_batch(t, gyr, acc, mag, AgofParams.recommended(eps_dip=None))
    assert np.isnan(res.dip).all() and np.isfinite(res.mag_error[after_init(res)]).all()
    assert np.isfinite(res.dip_ref[res.initialised]).all()  # the reference exists all the same
    mag[:250] = np.nan  # the field appears only after initialisation
    res = agof_batch(t, gyr, acc, mag, AgofParams.recommended())
    assert res.initialised[200] and np.isnan(res.dip_ref[:250]).all() and np.isnan(res.mag_error[:250]).all()
    assert np.allclose(res.dip_ref[250:], math.radians(60.0), atol=1e-9)
    assert np.allclose(res.dip[250:], math.radians(60.0), atol=1e-9)


def test_selection_off_reports_but_rejects_nothing():
    t, gyr, acc, mag = still(300, acc_norm=11.0)  # 1.19 m/s² off g: beyond ε_a
    res = agof_batch(t, gyr, acc, mag, AgofParams.paper(selection="off", init_acc_max=2.0))
    on = after_init(res)
    assert np.allclose(res.acc_error[on], 11.0 - 9.81, atol=1e-12)
    assert not res.acc_rejected[on].any()


def test_relative_threshold_is_given_in_the_fields_units():
    t, gyr, acc, mag = still(300)
    res = agof_batch(t, gyr, acc, mag / 50.0, AgofParams(eps_mag_rel=0.04))  # a normalised field
    on = after_init(res)
    assert np.allclose(res.mag_threshold[on], 0.04, rtol=1e-12)  # 0.04 × ‖m₀‖ = 0.04 × 1


def test_live_properties_are_the_last_samples():
    sc = agof_scenario(2, duration=20.0)
    params = AgofParams.recommended(eps_mag_rel=0.05)
    res = agof_batch(sc.t, sc.gyr, sc.acc, sc.mag, params)
    f = Agof(params)
    assert all(math.isnan(getattr(f, name)) for name in TESTED) and not f.initialised
    for i in range(sc.t.shape[0]):
        f.update(sc.t[i], sc.gyr[i], sc.acc[i], sc.mag[i])
    for name in TESTED:
        assert getattr(f, name) == getattr(res, name)[-1], name
        assert isinstance(getattr(f, name), float)
    assert f.initialised and f.at_rest == res.rest[-1]
    f.reset()
    assert all(math.isnan(getattr(f, name)) for name in TESTED)
