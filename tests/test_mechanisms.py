"""The recommended mode's mechanisms for real recordings, one test each (docs/recommended-mode.md):
proportional correction with separate tilt and heading gains, the accelerometer low-pass in a
gyro-propagated frame, bias learning at rest and in motion, predicting before correcting, and the
response to a saturated gyro."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agof_viz import quaternion as qt
from agof_viz.filters import state
from agof_viz.filters.agof import Agof, AgofParams, agof_batch
from agof_viz.synthetic import earth_field

FIELD = earth_field(50.0, 60.0)
G = 9.81
Q_TRUE = qt.from_euler_zyx(0.7, 0.3, -0.2)
UP = np.array([0.0, 0.0, 1.0])


def still_rows(q: np.ndarray, n: int, t0: float = 0.0, rate: float = 100.0, gyr=(0.0, 0.0, 0.0)):
    acc = qt.rotate_inverse(q, [0.0, 0.0, G])
    mag = qt.rotate_inverse(q, FIELD)
    return [(t0 + (i + 1) / rate, np.array(gyr, float), acc, mag) for i in range(n)]


def settled(params: AgofParams) -> Agof:
    f = Agof(params)
    for row in still_rows(Q_TRUE, 150):
        f.update(*row)
    assert f.initialised
    return f


def perturb(f: Agof, q: np.ndarray) -> None:
    f.quat = q


def tilt_angle(q: np.ndarray, q_ref: np.ndarray) -> float:
    """Angle between the up directions that q and q_ref predict in the sensor frame."""
    a, b = qt.rotate_inverse(q, UP), qt.rotate_inverse(q_ref, UP)
    return math.acos(min(1.0, float(a @ b)))


def heading_angle(q: np.ndarray, q_ref: np.ndarray) -> float:
    e = qt.multiply(q, qt.conjugate(q_ref))
    return abs(2.0 * math.atan2(e[3], e[0]))


# --------------------------------------------------------------------------- proportional correction
def test_small_tilt_error_decays_at_k_tilt():
    params = AgofParams(acc_lowpass=0.0, k_tilt=1.5)
    f = settled(params)
    theta = math.radians(1.0)
    perturb(f, qt.multiply(qt.from_rotvec([theta, 0.0, 0.0]), Q_TRUE))  # about a horizontal axis
    t, g, a, _ = still_rows(Q_TRUE, 1, t0=1.5)[0]
    f.update(t, g, a, None)
    after = tilt_angle(f.quat, Q_TRUE)
    assert math.isclose(theta - after, 1.5 * theta * 0.01, rel_tol=0.01)


def test_large_tilt_error_is_corrected_at_the_2beta_cap():
    params = AgofParams(acc_lowpass=0.0)
    f = settled(params)
    theta = math.radians(30.0)
    perturb(f, qt.multiply(qt.from_rotvec([0.0, theta, 0.0]), Q_TRUE))
    t, g, a, _ = still_rows(Q_TRUE, 1, t0=1.5)[0]
    f.update(t, g, a, None)
    assert math.isclose(theta - tilt_angle(f.quat, Q_TRUE), 2 * params.beta * 0.01, rel_tol=0.01)


def test_heading_error_decays_at_k_heading_and_leaves_tilt_alone():
    params = AgofParams(acc_lowpass=0.0)
    f = settled(params)
    psi = math.radians(10.0)
    start = qt.multiply(qt.from_rotvec([0.0, 0.0, psi]), Q_TRUE)  # turned about earth-up only
    perturb(f, start)
    t, g, a, m = still_rows(Q_TRUE, 1, t0=1.5)[0]
    f.update(t, g, a, m)
    assert math.isclose(psi - heading_angle(f.quat, Q_TRUE), psi / 9.0 * 0.01, rel_tol=0.01)
    assert tilt_angle(f.quat, start) < 1e-9


def test_fixed_correction_takes_a_full_step_on_a_tiny_error():
    """The printed law: whatever the error, the estimate moves 2β·Δt (with no soft floor), which is why
    undetected disturbances cost a full step each; the proportional law moves k·θ·Δt."""
    theta = math.radians(0.05)
    moved = {}
    for name, params in {"fixed": AgofParams(acc_lowpass=0.0, correction="fixed", delta_floor=0.0),
                         "proportional": AgofParams(acc_lowpass=0.0)}.items():
        f = settled(params)
        start = qt.multiply(qt.from_rotvec([theta, 0.0, 0.0]), Q_TRUE)
        perturb(f, start)
        t, g, a, _ = still_rows(Q_TRUE, 1, t0=1.5)[0]
        f.update(t, g, a, None)
        moved[name] = qt.angle_between(f.quat, start)
    assert math.isclose(moved["fixed"], 2 * AgofParams().beta * 0.01, rel_tol=0.01)  # overshoots θ
    assert math.isclose(moved["proportional"], theta * 0.01, rel_tol=0.02)


# ------------------------------------------------------------------------------ accelerometer low-pass
def rotating(rate: float, seconds: float, omega: np.ndarray, lin_acc=None):
    """Exact MARG samples of a sensor turning at constant body rate ω from Q_TRUE, with an optional
    earth-frame linear acceleration lin_acc(t)."""
    n = round(seconds * rate)
    t = np.arange(1, n + 1) / rate
    q = qt.multiply(np.tile(Q_TRUE, (n, 1)), qt.from_rotvec(np.outer(t, omega)))
    extra = np.zeros((n, 3)) if lin_acc is None else lin_acc(t)
    acc = qt.rotate_inverse(q, extra + [0.0, 0.0, G])
    mag = qt.rotate_inverse(q, np.tile(FIELD, (n, 1)))
    return t, np.tile(omega, (n, 1)), acc, mag, q


def test_lowpass_is_carried_with_the_gyro_rotation():
    """Turning at 1 rad/s, the low-passed vector is still exactly gravity in the current sensor frame:
    the filter lags only in the acceleration, never in the rotation."""
    f = settled(AgofParams())
    t, g, a, m, q = rotating(100.0, 3.0, np.array([1.0, 0.0, 0.3]))
    for row in zip(t + 1.5, g, a, m, strict=True):
        f.update(*row)
    lp = f.state[state.S_ALP:state.S_ALP + 3]
    assert np.allclose(lp, qt.rotate_inverse(q[-1], [0.0, 0.0, G]), atol=1e-6)


def test_lowpass_averages_out_back_and_forth_translation():
    """4 m/s² of horizontal back-and-forth acceleration at 0.5 Hz tilts the raw accelerometer by up to
    22°; with the low-passed vector the inclination stays within a degree (first order: 4 m/s² is
    attenuated to 0.42 m/s² by the 3 s low-pass, 2.4°, then to a third by the 1 s tilt gain)."""
    def shake(t):
        out = np.zeros((t.size, 3))
        out[:, 0] = 4.0 * np.sin(2 * np.pi * 0.5 * t)
        return out

    t, g, a, m, q = rotating(100.0, 20.0, np.zeros(3), lin_acc=shake)
    head = still_rows(Q_TRUE, 150)
    errors = {}
    for name, params in {"lowpass": AgofParams(),
                         "raw": AgofParams(acc_lowpass=0.0, eps_acc=math.inf)}.items():
        tt = np.concatenate([[r[0] for r in head], t + 1.5])
        gg = np.vstack([[r[1] for r in head], g])
        aa = np.vstack([[r[2] for r in head], a])
        mm = np.vstack([[r[3] for r in head], m])
        out = agof_batch(tt, gg, aa, mm, params).quat[len(head):]
        late = slice(t.size // 2, None)  # after the low-pass's start-up transient
        errors[name] = max(tilt_angle(o, qq) for o, qq in zip(out[late], q[late], strict=True))
    assert math.degrees(errors["lowpass"]) < 1.0
    assert errors["raw"] > 3 * errors["lowpass"]


# ------------------------------------------------------------------------------------- rest and bias
def test_rest_detector_and_bias_learned_only_at_rest():
    rng = np.random.default_rng(3)
    bias = np.array([0.01, -0.02, 0.005])
    rate, n_still = 100.0, 800
    rows = still_rows(Q_TRUE, n_still)
    t = np.array([r[0] for r in rows])
    gyr = bias + rng.normal(0, 0.003, (n_still, 3))
    acc = np.array([r[2] for r in rows]) + rng.normal(0, 0.03, (n_still, 3))
    mag = np.array([r[3] for r in rows]) + rng.normal(0, 0.3, (n_still, 3))
    # then a movement with a varying rate (so no rest test can mistake it for a bias)
    tm = t[-1] + np.arange(1, 301) / rate
    omega = np.outer(np.sin(2 * np.pi * (tm - tm[0])), [0.8, -0.5, 0.4])
    q = [Q_TRUE]
    for w in omega:
        q.append(qt.multiply(q[-1], qt.from_rotvec(w / rate)))
    q = np.array(q[1:])
    r = agof_batch(np.concatenate([t, tm]), np.vstack([gyr, omega + bias]),
                   np.vstack([acc, qt.rotate_inverse(q, [0.0, 0.0, G])]),
                   np.vstack([mag, qt.rotate_inverse(q, np.tile(FIELD, (300, 1)))]), AgofParams())
    first_rest = int(np.argmax(r.rest))
    assert 1.4 <= t[first_rest] <= 1.7  # rest_time 1.5 s after the start
    assert r.rest[first_rest:n_still].all()
    assert np.abs(r.bias[n_still - 1] - bias).max() < 1e-3
    assert not r.rest[n_still + 60:].any()
    assert np.array_equal(r.bias[n_still + 60:], np.tile(r.bias[n_still + 60], (240, 1)))


def test_a_noisy_board_at_rest_is_found_at_rest_and_its_bias_learned():
    """A consumer board's gyro noise (1 °/s per axis and sample at 200 Hz, 0.017 rad/s) put every raw
    reading about as far from ω̄ as ``rest_gyr`` (2 °/s over three axes): the rest broke before
    ``rest_time`` and no bias was learned. Judged on the reading low-passed against its noise, the rest
    holds and the bias (0.8 °/s) is learned to within a fifth (ω̄'s own noise); on the raw reading
    (``rest_noise_tau=0``) it is not."""
    rng = np.random.default_rng(5)
    rate, n = 200.0, 1600
    bias = np.radians([0.5, -0.6, 0.2])
    t = np.arange(n) / rate
    gyr = bias + rng.normal(0.0, 0.017, (n, 3))
    acc = np.tile(qt.rotate_inverse(Q_TRUE, [0.0, 0.0, G]), (n, 1)) + rng.normal(0.0, 0.1, (n, 3))
    learned = {}
    for tau in (AgofParams().rest_noise_tau, 0.0):
        r = agof_batch(t, gyr, acc, None, AgofParams(rest_noise_tau=tau))
        learned[tau] = (float(np.mean(r.rest[n // 2:])), float(np.linalg.norm(r.bias[-1] - bias)))
    share, error = learned[AgofParams().rest_noise_tau]
    assert share > 0.95 and error < 0.2 * np.linalg.norm(bias)
    raw_share, raw_error = learned[0.0]
    assert raw_share < 0.2 and raw_error > 0.5 * np.linalg.norm(bias)


def test_a_slow_turn_at_constant_speed_is_no_rest():
    """A turn about the vertical at 3 °/s, steady: ω − ω̄ is only noise and the accelerometer sees gravity
    alone, so the deviation tests pass — learned as the bias, the turn would vanish from the estimate. ω̄
    above ``rest_turn_max`` says it is a turn: no rest, no bias learned, the heading follows the turn."""
    rate, n = 100.0, 2000
    t = np.arange(n) / rate
    w = np.radians(3.0)
    gyr = np.tile([0.0, 0.0, w], (n, 1))
    acc = np.tile([0.0, 0.0, G], (n, 1))
    r = agof_batch(t, gyr, acc, None, AgofParams(init_window=0.0))
    assert not r.rest.any() and np.linalg.norm(r.bias[-1]) < 1e-9
    turned = 2.0 * math.atan2(r.quat[-1, 3], r.quat[-1, 0]) - 2.0 * math.atan2(r.quat[0, 3], r.quat[0, 0])
    assert abs(math.degrees(turned) - 3.0 * (t[-1] - t[0])) < 0.5
    slow = agof_batch(t, gyr, acc, None, AgofParams(init_window=0.0, rest_turn_max=1e9))
    assert slow.rest.any() and np.linalg.norm(slow.bias[-1]) > 0.5 * w  # without the guard: taken for bias


def test_rest_bias_does_not_run_away_on_magnetometer_only_corrections():
    """Cause 1 of broad-diagnosis.md: with the accelerometer rejected throughout a movement, the
    printed integrator (eq. 19) learns a bias from magnetometer-only corrections; the rest rule does
    not learn anything while moving."""
    t, g, a, m, _ = rotating(100.0, 20.0, np.array([0.0, 0.0, 0.6]))
    a = a * 1.2  # ‖a‖ 2 m/s² from g: rejected on every sample
    bias = {}
    for rule in ("eq19", "rest"):
        f = settled(AgofParams.paper(bias_rule=rule))
        perturb(f, qt.multiply(qt.from_rotvec([0.15, 0.0, 0.0]), Q_TRUE))  # a tilt error of 8.6°
        for row in zip(t + 1.5, g, a, m, strict=True):
            f.update(*row)
            assert f.acc_rejected
        bias[rule] = np.linalg.norm(f.bias)
    assert bias["eq19"] > 0.003  # rad/s (0.17 °/s, as large as a real bias), while the true bias is 0
    assert bias["rest"] < 1e-9


def test_paper_preset_keeps_the_printed_mechanisms():
    p = AgofParams.paper()
    assert (p.correction, p.acc_lowpass, p.bias_rule) == ("fixed", 0.0, "eq19")
    d = AgofParams()
    assert (d.correction, d.acc_lowpass, d.bias_rule) == ("proportional", 3.0, "rest")


def test_magnetometer_hysteresis_waits_for_a_clean_stretch():
    rows = still_rows(Q_TRUE, 200, t0=1.5)
    disturbed = [(t, g, a, m * 1.2) for t, g, a, m in rows[:100]]  # ‖m‖ +20 %: rejected
    flags = {}
    for wait in (0.0, 0.5):
        f = settled(AgofParams(mag_clean_time=wait))
        flags[wait] = []
        for row in disturbed + rows[100:]:
            f.update(*row)
            flags[wait].append(f.mag_rejected)
    assert all(flags[0.0][:100]) and not any(flags[0.0][100:])
    assert all(flags[0.5][:149]) and not any(flags[0.5][150:])  # trusted after 50 clean samples (0.5 s)


def test_low_passed_field_tests_ignore_noise_but_not_a_swinging_field():
    """Raw tests reject clean samples on noise alone and let a swinging (carried-magnet) field through
    whenever it crosses the band; low-passed tests do neither."""
    rng = np.random.default_rng(5)
    rows = still_rows(Q_TRUE, 1000, t0=1.5)
    t = np.array([r[0] for r in rows])
    unit = np.array([r[3] for r in rows]) / np.linalg.norm(FIELD)
    clean = unit * (np.linalg.norm(FIELD) + rng.normal(0.0, 1.2, (t.size, 1)))
    swinging = unit * (np.linalg.norm(FIELD) + 5.0 + 7.0 * np.sin(2 * np.pi * t))[:, None]
    rejected = {}
    for tau in (0.0, 0.5):
        for name, field in (("clean", clean), ("swinging", swinging)):
            f = settled(AgofParams(mag_test_tau=tau, acc_lowpass=0.0))
            flags = []
            for (ti, g, a, _), m in zip(rows, field, strict=True):
                f.update(ti, g, a, m)
                flags.append(f.mag_rejected)
            rejected[tau, name] = float(np.mean(flags[100:]))
    assert rejected[0.0, "clean"] > 0.05 and rejected[0.5, "clean"] == 0.0
    assert rejected[0.0, "swinging"] < 0.9 and rejected[0.5, "swinging"] == 1.0


# ------------------------------------------------------------------------------ predict, then correct
def test_predicting_first_removes_the_one_sample_lag():
    """Turning steadily at 1 rad/s with exact readings: compared with the estimate carried to the sample's
    time the filter stays exact; compared with the previous estimate (the paper) it settles ~0.5° off."""
    err = {}
    for first in (True, False):
        f = settled(AgofParams(predict_first=first))
        t, g, a, m, q = rotating(100.0, 3.0, np.array([1.0, 0.0, 0.3]))
        for row in zip(t + 1.5, g, a, m, strict=True):
            f.update(*row)
        err[first] = math.degrees(float(qt.angle_between(f.quat, q[-1])))
    assert err[True] < 1e-6 and err[False] > 0.3


# ------------------------------------------------------------------------------ bias learned in motion
def _moving(seconds: float, bias: np.ndarray, seed: int = 3, rate: float = 100.0):
    """Slow continuous turning about every axis (never at rest after the first 2 s) with a constant gyro
    bias, exact otherwise; 6D."""
    from agof_viz.synthetic import marg_from_motion

    t = np.arange(0.0, seconds, 1.0 / rate)
    on = np.clip((t - 2.0) / 2.0, 0.0, 1.0)
    yaw = on * 1.2 * np.sin(2 * np.pi * t / 11.0)
    pitch = on * 0.6 * np.sin(2 * np.pi * t / 7.0)
    roll = on * 0.8 * np.sin(2 * np.pi * t / 5.0)
    q = qt.multiply(Q_TRUE, qt.from_euler_zyx(yaw, pitch, roll))
    gyr, acc, _ = marg_from_motion(t, q, rng=np.random.default_rng(seed), gyr_bias=bias, gyr_noise=0.0,
                                   acc_noise=0.0)
    return t, gyr, acc, q


def test_bias_is_learned_in_motion_without_any_rest():
    """No rest after initialisation (the rest detector is never satisfied), a 0.6 °/s bias: learned in
    motion its error is about halved in 90 s (the components across gravity; the one along the vertical
    only as the sensor tilts); without, the bias stays unknown."""
    bias = np.radians([0.4, -0.3, 0.35])
    t, gyr, acc, _ = _moving(90.0, bias)
    no_rest = dict(rest_time=1e9)
    on = agof_batch(t, gyr, acc, None, AgofParams(**no_rest))
    off = agof_batch(t, gyr, acc, None, AgofParams(bias_motion_tau=0.0, **no_rest))
    assert not on.rest.any()
    err_on = np.degrees(np.linalg.norm(on.bias[-1] - bias))
    err_off = np.degrees(np.linalg.norm(off.bias[-1] - bias))
    assert err_off == pytest.approx(np.degrees(np.linalg.norm(bias)))
    assert err_on < 0.6 * err_off, (err_on, err_off)


def test_a_bias_known_from_rest_is_kept_certain():
    """At rest the bias uncertainty shrinks to a tenth of the prior, so learning in motion then moves it
    far less than from the prior."""
    f = settled(AgofParams())
    for row in still_rows(Q_TRUE, 1000, t0=1.5):
        f.update(*row)
    assert f.at_rest
    p = f.state[state.S_BIAS_P:state.S_BIAS_P + 9].reshape(3, 3)
    sigma = AgofParams().bias_sigma
    assert np.all(np.diag(p) < (2 * AgofParams().bias_rest_sigma * sigma) ** 2)  # the drift it allows on top
    fresh = Agof(AgofParams(rest_time=1e9))
    for row in still_rows(Q_TRUE, 150):
        fresh.update(*row)
    p_fresh = fresh.state[state.S_BIAS_P:state.S_BIAS_P + 9].reshape(3, 3)
    assert np.allclose(np.diag(p_fresh), sigma**2, rtol=0.05)


# ------------------------------------------------------------------------------ gyro saturation
def test_saturation_is_flagged_at_a_given_range_and_counted():
    from agof_viz.synthetic import swing_scenario

    sc = swing_scenario(rate=100.0)
    r = agof_batch(sc.t, sc.gyr, sc.acc, sc.mag, AgofParams(gyr_range=8.73))
    clipped = np.any(np.abs(sc.gyr) >= 0.995 * 8.73, axis=1)
    assert clipped.sum() > 5
    assert np.array_equal(r.gyr_saturated, clipped)
    assert r.counts["gyr_saturated"] == clipped.sum()
    f = Agof(AgofParams(gyr_range=8.73))
    flags = []
    for i in range(sc.t.size):
        f.update(sc.t[i], sc.gyr[i], sc.acc[i], sc.mag[i])
        flags.append(f.gyr_saturated)
    assert np.array_equal(flags, clipped) and f.gyr_range == pytest.approx(8.73)


def test_the_range_is_inferred_from_flat_tops_but_not_from_repeated_readings():
    """A board that repeats readings (up to 6 identical ones in a row, at any level, as BROAD's do) is not
    saturated; a clipped gyro is, from its second flat top at the same level or a first long one."""
    rng = np.random.default_rng(2)
    n = 3000
    t = np.arange(n) / 100.0
    base = 3.0 * np.sin(2 * np.pi * t / 1.3)[:, None] * np.array([1.0, 0.5, -0.7])
    held = np.repeat(base[::6] + rng.normal(0, 0.01, base[::6].shape), 6, axis=0)[:n]  # 6 in a row
    acc = np.tile([0.0, 0.0, G], (n, 1))
    r = agof_batch(t, held, acc, None)
    assert not r.gyr_saturated.any()
    f = Agof()
    for i in range(n):
        f.update(t[i], held[i], acc[i])
    assert f.gyr_range is None
    clipped = np.clip(base * 2.0, -4.5, 4.5)  # flat tops of ~13 samples at ±4.5
    r = agof_batch(t, clipped, acc, None)
    assert r.gyr_saturated.any()
    assert r.gyr_saturated.sum() >= 0.9 * np.any(np.abs(clipped) >= 4.5 * 0.995, axis=1).sum()


@pytest.mark.parametrize("rate", [100.0, 200.0])
def test_a_saturating_swing_is_survived_within_two_seconds(rate):
    """Issue 13's target: a 15 rad/s swing on a ±8.73 rad/s gyro leaves the recommended mode under 2° within
    2 s of the swing's end, with the range given or inferred; without the response it is still off by far
    more (the rotation the clipped gyro missed)."""
    from agof_viz.synthetic import recovery_time, swing_scenario

    sc = swing_scenario(rate=rate)
    end = sc.windows["swing"][1]
    times = {}
    for name, params in (("given", AgofParams(gyr_range=8.73)), ("inferred", AgofParams()),
                         ("off", AgofParams(sat_recovery=0.0))):
        r = agof_batch(sc.t, sc.gyr, sc.acc, sc.mag, params)
        err = np.degrees(qt.angle_between(r.quat, sc.quat))
        times[name] = recovery_time(sc.t, err, end)
        if name != "off":
            assert r.gyr_saturated.any() and r.recovering.any()
    assert times["given"] <= 2.0 and times["inferred"] <= 2.0, times
    assert times["off"] > 5.0, times


def test_vqf_takes_longer_after_the_same_swing():
    pytest.importorskip("vqf", reason="vqf needs the peers extra")
    from agof_viz.filters import peers
    from agof_viz.synthetic import recovery_time, swing_scenario

    sc = swing_scenario(rate=100.0, duration=40.0)
    end = sc.windows["swing"][1]
    ours = recovery_time(sc.t, np.degrees(qt.angle_between(agof_batch(sc.t, sc.gyr, sc.acc, sc.mag).quat,
                                                           sc.quat)), end)
    theirs = recovery_time(sc.t, np.degrees(qt.angle_between(peers.run_vqf(sc.t, sc.gyr, sc.acc, sc.mag),
                                                             sc.quat)), end)
    assert ours <= 2.0 < theirs, (ours, theirs)
