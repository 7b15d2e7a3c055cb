"""The filter's public API: one compiled implementation behind the live and the batch path."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from agof_viz import quaternion as qt
from agof_viz.filters.agof import Agof, AgofParams, agof_batch
from agof_viz.synthetic import agof_scenario

CONFIGS = {
    "recommended": {},
    "paper": {"preset": "paper"},
    "tangent-full": {"mag_correction": "full", "mag_ref": "fixed"},
    "homogeneous-pinv": {"preset": "paper", "jacobian": "homogeneous", "solver": "pinv"},
    "paper-lm-eq17": {"preset": "paper", "solver": "lm", "update_rule": "eq17"},
    "predicted-ned": {"selection": "predicted", "frame": "NED", "init": "tilt"},
}

TESTED_FIELDS = ("acc_error", "mag_error", "mag_threshold", "dip", "dip_ref")


def make_params(spec: dict) -> AgofParams:
    spec = dict(spec)
    preset = spec.pop("preset", "recommended")
    return getattr(AgofParams, preset)(**spec)


_SUBPROCESS = """
import json, sys
import numpy as np
from agof_viz.filters.agof import AgofParams, agof_batch
from agof_viz.synthetic import agof_scenario
configs = json.loads(sys.argv[1])
sc = agof_scenario(5, duration=25.0)
mag = sc.mag.copy(); mag[::7] = np.nan
out = {}
for name, spec in configs.items():
    spec = dict(spec); preset = spec.pop("preset", "recommended")
    r = agof_batch(sc.t, sc.gyr, sc.acc, mag, getattr(AgofParams, preset)(**spec))
    tested = [r.acc_error, r.mag_error, r.mag_threshold, r.dip, r.dip_ref]
    out[name] = np.hstack([r.quat, r.bias, r.correction[:, None], r.k_t[:, None],
                           *(x[:, None] for x in tested)]).tolist()
json.dump(out, sys.stdout)
"""


def test_compiled_equals_interpreted():
    """The numba kernel and the same Python code run by the interpreter give identical numbers (the
    estimates and what the disturbance tests tested, NaN in the same places)."""
    results = {}
    for jit in ("0", "1"):
        env = dict(os.environ, NUMBA_DISABLE_JIT=jit)
        proc = subprocess.run([sys.executable, "-c", _SUBPROCESS, json.dumps(CONFIGS)], env=env,
                              capture_output=True, text=True, check=True, timeout=600)
        results[jit] = json.loads(proc.stdout)
    for name in CONFIGS:
        a, b = np.array(results["0"][name]), np.array(results["1"][name])
        assert a.shape == b.shape
        assert np.array_equal(np.isnan(a), np.isnan(b)), name
        assert np.nanmax(np.abs(a - b)) <= 1e-12, name


@pytest.mark.parametrize("name", list(CONFIGS))
def test_batch_equals_per_sample_loop(name):
    params = make_params(CONFIGS[name])
    sc = agof_scenario(4, duration=30.0)
    mag = sc.mag.copy()
    mag[::5] = np.nan
    res = agof_batch(sc.t, sc.gyr, sc.acc, mag, params)
    f = Agof(params)
    for i in range(sc.t.shape[0]):
        m = None if i % 5 == 0 else mag[i]
        q = f.update(sc.t[i], sc.gyr[i], sc.acc[i], m)
        assert np.array_equal(q, res.quat[i])
        assert np.array_equal(f.bias, res.bias[i])
        assert f.acc_rejected == res.acc_rejected[i]
        assert f.mag_rejected == res.mag_rejected[i]
        assert f.correction == res.correction[i]
        assert f.k_t == res.k_t[i]
        assert f.initialised == res.initialised[i]
        assert f.at_rest == res.rest[i]
        for name in TESTED_FIELDS:  # what the tests tested: the same numbers, NaN on the same samples
            live, batch = getattr(f, name), getattr(res, name)[i]
            assert live == batch or (math.isnan(live) and math.isnan(batch)), (name, i)
    assert f.counts == res.counts


def test_params_replaced_between_samples_keep_state():
    sc = agof_scenario(0, duration=60.0)
    f = Agof(AgofParams.recommended())
    half = sc.t.shape[0] // 2
    for i in range(half):
        f.update(sc.t[i], sc.gyr[i], sc.acc[i], sc.mag[i])
    q_before, b_before = f.quat, f.bias
    f.params = AgofParams.paper(beta=0.03)
    assert f.initialised
    assert np.array_equal(f.quat, q_before) and np.array_equal(f.bias, b_before)
    f.update(sc.t[half], sc.gyr[half], sc.acc[half], sc.mag[half])
    assert qt.angle_between(f.quat, q_before) < math.radians(1.0)  # no jump, just one more sample
    assert f.params.beta == 0.03
    f.reset()
    assert not f.initialised and f.counts["samples"] == 0


@pytest.mark.parametrize("name", ["recommended", "paper", "predicted-ned"])
def test_a_batch_continues_from_a_state(name):
    """Two batches in a row, the second from the first's state, give exactly the numbers of one batch over
    both, and so does the live filter started from that state; the state handed in is not written."""
    params = make_params(CONFIGS[name])
    sc = agof_scenario(2, duration=30.0)
    whole = agof_batch(sc.t, sc.gyr, sc.acc, sc.mag, params)
    cut = sc.t.shape[0] // 3
    first = agof_batch(sc.t[:cut], sc.gyr[:cut], sc.acc[:cut], sc.mag[:cut], params)
    assert first.state is not None
    handed = first.state.copy()
    rest = agof_batch(sc.t[cut:], sc.gyr[cut:], sc.acc[cut:], sc.mag[cut:], params, state=first.state)
    assert np.array_equal(first.state, handed, equal_nan=True)
    assert np.array_equal(np.vstack([first.quat, rest.quat]), whole.quat)
    assert np.array_equal(np.vstack([first.bias, rest.bias]), whole.bias)
    assert rest.counts == whole.counts
    live = Agof(params, state=first.state)
    for i in range(cut, cut + 200):
        assert np.array_equal(live.update(sc.t[i], sc.gyr[i], sc.acc[i], sc.mag[i]), whole.quat[i])
    other = Agof(params)
    other.set_state(live.state)
    assert np.array_equal(other.update(sc.t[cut + 200], sc.gyr[cut + 200], sc.acc[cut + 200],
                                       sc.mag[cut + 200]), whole.quat[cut + 200])


def test_state_is_a_copy_and_a_wrong_one_is_refused():
    f = Agof()
    s = f.state
    s[:] = 7.0
    assert not f.initialised and np.array_equal(f.quat, [1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="state"):
        f.set_state(np.zeros(5))
    with pytest.raises(ValueError, match="state"):
        agof_batch([0.0], [[0.0, 0.0, 0.0]], [[0.0, 0.0, 9.81]], state=np.zeros((2, 3)))


@pytest.mark.parametrize("frame", ["ENU", "NED"])
def test_setting_quat_and_bias_moves_the_estimate(frame):
    """A set orientation (in the output frame) and bias are what the filter reads back and continues from:
    at rest with no usable vectors, the next sample turns it by (ω − ω_b)Δt only."""
    f = Agof(AgofParams(frame=frame, acc_lowpass=0.0))
    for i in range(150):
        f.update(i / 100.0, [0.0, 0.0, 0.0], [0.0, 0.0, 9.81], [0.0, 20.0, -45.0])
    assert f.initialised
    q_set = qt.from_rotvec([0.3, -0.2, 1.1])
    f.quat = 2.0 * q_set  # normalised
    f.bias = [0.01, 0.0, -0.02]
    assert qt.angle_between(f.quat, q_set) < 1e-12 and np.array_equal(f.bias, [0.01, 0.0, -0.02])
    omega = np.array([0.5, 0.0, 0.0])
    f.update(1.50, omega, [0.0, 0.0, 40.0], None)  # accelerometer rejected, no magnetometer
    assert f.acc_rejected
    assert qt.angle_between(f.quat, qt.multiply(q_set, qt.from_rotvec((omega - f.bias) * 0.01))) < 1e-9
    with pytest.raises(ValueError):
        f.quat = [0.0, 0.0, 0.0, 0.0]
    with pytest.raises(ValueError):
        f.bias = [0.0, math.nan, 0.0]


def test_frames_rotate_only_the_output():
    """A level sensor facing magnetic north: ENU Rz(90°), NED 180° about x, NWU identity."""
    q_enu = qt.from_rotvec([0.0, 0.0, math.pi / 2])
    field = np.array([0.0, 20.0, -45.0])
    n = 300
    t = np.arange(n) / 100.0
    acc = np.tile(qt.rotate_inverse(q_enu, [0, 0, 9.81]), (n, 1))
    mag = np.tile(qt.rotate_inverse(q_enu, field), (n, 1))
    gyr = np.zeros((n, 3))
    expected = {"ENU": q_enu, "NED": [0.0, 1.0, 0.0, 0.0], "NWU": [1.0, 0.0, 0.0, 0.0]}
    for frame, q in expected.items():
        res = agof_batch(t, gyr, acc, mag, AgofParams(frame=frame))
        assert qt.angle_between(res.quat[-1], q) < 1e-7, frame
        assert res.quat[-1][0] >= 0


def test_relative_magnetic_threshold():
    """Boards in arbitrary magnetometer units: ε_m as a share of ‖m₀‖."""
    sc = agof_scenario(0, duration=30.0)
    scaled = sc.mag / 50.0  # a normalised field, ‖m‖ ≈ 1
    res_abs = agof_batch(sc.t, sc.gyr, sc.acc, scaled, AgofParams())  # 2 µT ≫ the whole field
    res_rel = agof_batch(sc.t, sc.gyr, sc.acc, scaled, AgofParams(eps_mag_rel=0.04))
    res_ut = agof_batch(sc.t, sc.gyr, sc.acc, sc.mag, AgofParams())
    assert np.array_equal(res_rel.mag_rejected, res_ut.mag_rejected)
    assert res_abs.mag_rejected.sum() <= res_rel.mag_rejected.sum()


@pytest.mark.parametrize(
    "changes",
    [{"jacobian": "qr"}, {"beta": -1.0}, {"beta": float("nan")}, {"eps_dip": -0.1},
     {"mag_correction": "heading_only", "jacobian": "paper"}, {"frame": "XYZ"}, {"dt_max": 0.0},
     {"beta": "fast"}],
)
def test_invalid_params_raise(changes):
    with pytest.raises(ValueError):
        AgofParams(**changes)


def test_presets():
    assert AgofParams() == AgofParams.recommended()
    paper = AgofParams.paper()
    assert (paper.jacobian, paper.mag_correction, paper.mag_ref, paper.delta_floor) == (
        "paper", "full", "fixed", 0.0)
    assert (paper.beta, paper.zeta, paper.eps_acc, paper.eps_mag) == (0.0756, 0.003, 0.25, 2.0)
    assert paper.init == "triad"  # E16: every mode starts from the first still window


def test_initialisation_waits_for_a_still_window():
    """Moving at switch-on: the filter waits for stillness, then starts from the still window."""
    sc = agof_scenario(0, duration=30.0)
    t = sc.t
    gyr = sc.gyr.copy()
    gyr[t < 0.5] += 1.0  # turning during the first half second
    res = agof_batch(t, gyr, sc.acc, sc.mag)
    first = int(np.argmax(res.initialised))
    assert 1.4 <= t[first] <= 1.6  # 0.5 s of motion, then a full 1 s window
    assert qt.angle_between(res.quat[first], sc.quat[first]) < math.radians(1.0)


def test_enu_from_undoes_each_output_frame():
    from agof_viz.filters.agof import enu_from
    from agof_viz.synthetic import agof_scenario

    sc = agof_scenario(2, duration=5.0)
    enu = agof_batch(sc.t, sc.gyr, sc.acc, sc.mag, AgofParams()).quat
    for frame in ("NED", "NWU"):
        q = agof_batch(sc.t, sc.gyr, sc.acc, sc.mag, AgofParams(frame=frame)).quat
        assert np.degrees(qt.angle_between(qt.multiply(enu_from(frame), q), enu).max()) < 1e-9
    with pytest.raises(ValueError, match="unknown earth frame"):
        enu_from("XYZ")
