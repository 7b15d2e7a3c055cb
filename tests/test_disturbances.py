"""Switchable disturbances of the simulated arm: each changes what it should and nothing else, they parse
from ``sim://arm`` options, a change while running shows within the promised delay, and a magnet near the
forearm is what the AGOF dip test is for."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from agof_viz import quaternion as qt
from agof_viz.filters.agof import AgofParams, agof_batch
from agof_viz.sources import open_source, simulator_from_url
from agof_viz.sources.paced import PacedSource
from agof_viz.sources.simulator import (
    EMIT_BLOCK,
    MAGNET_POSE_TIME,
    SHAKE_DIRECTION,
    Disturbances,
    SimRecording,
    Simulator,
)
from agof_viz.synthetic import dipole_field

SPAN = (18.0, 22.0)  # s: rest, then elbow flexion sweeping the forearm past the magnet
UNTOUCHED = ("t", "sensor_quat", "segment_quat")


def window(**disturbances: object) -> SimRecording:
    return Simulator(noise=False, disturbances=False, **disturbances).generate(40.0)


@pytest.fixture(scope="module")
def clean() -> SimRecording:
    return window()


def same(a: SimRecording, b: SimRecording, *names: str) -> None:
    for name in (*UNTOUCHED, *names):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    for key in a.angles:
        assert np.array_equal(a.angles[key], b.angles[key]), key
    for key in a.positions:
        assert np.array_equal(a.positions[key], b.positions[key]), key


def norm_and_dip(rec: SimRecording, s: int) -> tuple[np.ndarray, np.ndarray]:
    """‖m‖ (µT) and the dip (degrees, down positive) the sensor sees, from its true orientation."""
    m = rec.mag[s]
    norm = np.linalg.norm(m, axis=1)
    up = qt.rotate(rec.sensor_quat[s], m)[:, 2]
    return norm, np.degrees(np.arcsin(-up / norm))


# --- options -----------------------------------------------------------------------------------------------


def test_url_options_parse_into_disturbances():
    sim, speed = simulator_from_url(
        "sim://arm?magnet=60&magnet_distance=0.05&shake=5&shake_hz=3&bias_step=0.02&gyr_range=8.7&speed=0")
    assert speed == 0.0
    assert sim.disturbances == Disturbances(magnet=60.0, magnet_distance=0.05, shake=5.0, shake_hz=3.0,
                                            bias_step=(0.02, 0.02, 0.02), gyr_range=8.7)
    assert sim.disturbances.active
    sim, _ = simulator_from_url("sim://arm?bias_step=0.01,0,-0.02&gyr_range=0")
    assert sim.disturbances.bias_step == (0.01, 0.0, -0.02) and sim.disturbances.gyr_range is None
    plain = simulator_from_url("sim://arm")[0].disturbances
    assert plain == Disturbances() and not plain.active  # all off unless asked for
    for bad in ("magnet=-1", "magnet_distance=0", "shake_hz=0", "bias_step=1,2", "gyr_range=-3",
                "shake=nan"):
        with pytest.raises(ValueError):
            simulator_from_url(f"sim://arm?{bad}")


def test_runtime_api_validates_and_reads_back():
    sim = Simulator()
    now = sim.set_disturbances(shake=4, shake_hz=2.5)
    assert now == sim.disturbances == Disturbances(shake=4.0, shake_hz=2.5)
    with pytest.raises(ValueError):
        sim.set_disturbances(magnet=-5)
    with pytest.raises(ValueError, match="unknown"):
        sim.set_disturbances(wind=3)
    assert sim.disturbances == now  # a refused change changes nothing
    sim.disturbances = Disturbances(gyr_range=8.7)
    assert sim.set_disturbances(gyr_range=None).active is False


def test_only_simulator_sources_have_the_controls():
    src = open_source("sim://arm?speed=0&seconds=0.1&magnet=30")
    try:
        assert src.disturbances.magnet == 30.0
        assert src.set_disturbances(magnet=0.0).magnet == 0.0
        assert src.disturbances.magnet == 0.0
        list(src)
    finally:
        src.close()
    other = PacedSource("list://", lambda: iter([]))
    assert not hasattr(other, "set_disturbances") and not hasattr(other, "disturbances")


def test_dipole_field_on_and_across_the_axis():
    m = np.array([0.0, 0.0, 0.5])  # A·m²
    assert np.allclose(dipole_field(m, [0.0, 0.0, 0.1]), [0.0, 0.0, 0.2 * 0.5 / 0.1**3])  # 100 µT
    assert np.allclose(dipole_field(m, [0.2, 0.0, 0.0]), [0.0, 0.0, -0.1 * 0.5 / 0.2**3])
    far = dipole_field(m, [[0.0, 0.3, 0.0], [0.0, 0.6, 0.0]])
    assert far[0, 2] / far[1, 2] == pytest.approx(8.0)  # 1/r³


# --- each changes what it should and nothing else ---------------------------------------------------------


def test_magnet_changes_the_field_at_the_forearm_sensor_only(clean):
    rec = window(magnet=60, magnet_distance=0.05)
    same(rec, clean, "gyr", "acc", "gyr_bias")
    assert rec.shake_acc is None
    # in the magnet's pose it adds the field asked for, a point dipole's
    sim = Simulator(noise=False, disturbances=False, magnet=60, magnet_distance=0.05)
    at = sim.generate(0.01, start=MAGNET_POSE_TIME)
    assert np.linalg.norm(at.mag_disturbance[1, 0]) == pytest.approx(60.0, rel=1e-9)
    r = at.positions["forearm_sensor"][0] - sim.magnet_position()
    assert np.linalg.norm(r) == pytest.approx(0.05)
    assert np.allclose(at.mag_disturbance[1, 0], dipole_field(sim.magnet_moment(), r))
    # the forearm sensor: ‖m‖ and dip change, and by how much depends on where the arm is
    n0, d0 = norm_and_dip(clean, 1)
    n1, d1 = norm_and_dip(rec, 1)
    assert np.abs(n1 - n0).max() > 20.0 and np.abs(d1 - d0).max() > 20.0
    hanging = rec.t < 3.0  # the N-pose: the filters initialise undisturbed
    assert np.abs(n1 - n0)[hanging].max() < 0.5 and np.abs(d1 - d0)[hanging].max() < 0.5
    # the upper-arm sensor is far from the magnet: a fraction of a µT (the sensor noise is 0.3 µT)
    n0, d0 = norm_and_dip(clean, 0)
    n1, d1 = norm_and_dip(rec, 0)
    assert np.abs(n1 - n0).max() < 0.5 and np.abs(d1 - d0).max() < 1.0
    assert np.linalg.norm(rec.mag_disturbance[0], axis=1).max() < 1.0


def test_shake_adds_a_translation_to_the_accelerometers_only(clean):
    rec = window(shake=5, shake_hz=3)
    same(rec, clean, "gyr", "mag", "gyr_bias", "mag_disturbance")
    expected = 5.0 * np.sin(2 * math.pi * 3.0 * rec.t)[:, None] * np.asarray(SHAKE_DIRECTION)
    for s in (0, 1):
        added = qt.rotate(rec.sensor_quat[s], rec.acc[s] - clean.acc[s])  # back in the world frame
        assert np.abs(added - expected).max() < 1e-9
        assert np.allclose(rec.shake_acc[s], expected)
    assert np.linalg.norm(expected, axis=1).max() == pytest.approx(5.0, rel=1e-3)


def test_bias_step_offsets_the_gyros_by_the_step(clean):
    rec = window(bias_step=(0.02, 0.0, -0.01))
    same(rec, clean, "acc", "mag", "mag_disturbance")
    for s in (0, 1):
        assert np.allclose(rec.gyr[s] - clean.gyr[s], [0.02, 0.0, -0.01], rtol=0, atol=1e-12)
        assert np.allclose(rec.gyr_bias[s] - clean.gyr_bias[s], [0.02, 0.0, -0.01], rtol=0, atol=1e-15)


def test_saturation_clips_each_gyro_axis_at_the_range(clean):
    rng = 1.5  # rad/s: the script reaches 2.4 rad/s at the forearm
    rec = window(gyr_range=rng)
    same(rec, clean, "acc", "mag", "gyr_bias", "mag_disturbance")
    assert np.abs(rec.gyr).max() <= rng
    assert np.abs(clean.gyr).max() > rng  # a real test: something was clipped
    inside = np.abs(clean.gyr) <= rng
    assert np.array_equal(rec.gyr[inside], clean.gyr[inside])
    assert np.array_equal(rec.gyr[~inside], np.sign(clean.gyr[~inside]) * rng)
    assert np.array_equal(window(gyr_range=8.7).gyr, clean.gyr)  # ±500 °/s: the script stays inside


def test_stream_with_disturbances_equals_generate():
    """Applied block by block as it streams, the disturbances give :meth:`generate`'s numbers."""
    opts = dict(seed=2, magnet=60, shake=4, bias_step=0.01, gyr_range=2.0)
    batch = Simulator(**opts).generate(3.0, start=19.0)
    streamed = list(itertools.islice(Simulator(**opts).stream(chunk=0.37, start=19.0), 2 * len(batch)))
    for name in ("gyr", "acc", "mag"):
        got = np.array([getattr(s, name) for s in streamed]).reshape(-1, 2, 3).transpose(1, 0, 2)
        assert np.allclose(got, getattr(batch, name), rtol=0, atol=1e-12), name
    truth = np.array([s.truth for s in streamed]).reshape(-1, 2, 4).transpose(1, 0, 2)
    assert np.array_equal(truth, batch.sensor_quat)


# --- while running ----------------------------------------------------------------------------------------


def _first_offset(samples: list, reference: SimRecording, step: float) -> float:
    """Time of the first sample whose gyro is offset by ``step`` from the undisturbed reference."""
    k0 = round(samples[0].t * 100)
    for i, s in enumerate(samples):
        k, sensor = k0 + i // 2, s.sensor
        if abs(s.gyr[0] - reference.gyr[sensor, k, 0] - step) < 1e-9:
            return s.t
        assert abs(s.gyr[0] - reference.gyr[sensor, k, 0]) < 1e-9
    raise AssertionError("the change never showed")


def test_a_change_shows_in_the_stream_within_one_emit_block():
    sim = Simulator(noise=False)
    reference = Simulator(noise=False).generate(4.0)
    it = sim.stream()
    head = [next(it) for _ in range(2 * 137 + 1)]  # stop mid-block, mid-instant
    changed_after = head[-1].t
    sim.set_disturbances(bias_step=0.05)
    rest = list(itertools.islice(it, 200))
    t_on = _first_offset(head + rest, reference, 0.05)
    assert 0 < t_on - changed_after <= EMIT_BLOCK + 1e-9
    # and it stays on
    assert all(abs(s.gyr[0] - reference.gyr[s.sensor, round(s.t * 100), 0] - 0.05) < 1e-9
               for s in rest if s.t >= t_on)


def test_a_change_on_a_running_source_shows_within_0_2_s():
    """At speed 1 a PacedSource hands samples on as they fall due: the change shows within 0.2 s of the
    sample time being delivered when it was made."""
    reference = Simulator(noise=False).generate(3.0)
    src = open_source("sim://arm?speed=1&seconds=1.5&noise=false")
    try:
        got, changed_at = [], None
        for s in src:
            got.append(s)
            if changed_at is None and s.t >= 0.8:
                changed_at = s.t
                src.set_disturbances(bias_step=0.05)
    finally:
        src.close()
    assert changed_at is not None
    t_on = _first_offset(got, reference, 0.05)
    assert 0 < t_on - changed_at <= 0.2, t_on - changed_at


# --- what the filter makes of it --------------------------------------------------------------------------


def _heading_deg(q: np.ndarray, truth: np.ndarray) -> np.ndarray:
    e = qt.multiply(q, qt.conjugate(truth))
    return np.degrees(np.abs(np.angle(np.exp(2j * np.arctan2(e[:, 3], e[:, 0])))))


def test_the_dip_test_keeps_a_magnet_near_the_forearm_out_of_the_heading():
    """AGOF recommended on the forearm sensor with ``magnet=60&magnet_distance=0.05``: turning the dip
    test off (``eps_dip=None``) lets the magnet pull the heading further; without the magnet both agree."""
    def errors(url: str, params: AgofParams) -> tuple[float, float, float]:
        rec = simulator_from_url(url)[0].generate(60.0)
        res = agof_batch(rec.t, rec.gyr[1], rec.acc[1], rec.mag[1], params)
        late = rec.t > 2.0
        total = np.degrees(qt.angle_between(res.quat, rec.sensor_quat[1]))[late]
        heading = _heading_deg(res.quat, rec.sensor_quat[1])[late]
        return float(heading.mean()), float(heading.max()), float(total.max())

    on, off = AgofParams.recommended(), AgofParams.recommended().replace(eps_dip=None)
    url = "sim://arm?seed=0&magnet=60&magnet_distance=0.05"
    with_dip, without_dip = errors(url, on), errors(url, off)
    assert without_dip[0] > 1.2 * with_dip[0]  # mean heading error
    assert without_dip[1] > 1.5 * with_dip[1]  # max heading error
    assert without_dip[2] > 1.5 * with_dip[2]  # max total error
    calm_on, calm_off = errors("sim://arm?seed=0", on), errors("sim://arm?seed=0", off)
    assert calm_off[0] < 1.2 * calm_on[0] + 0.05 and calm_on[0] < with_dip[0]
