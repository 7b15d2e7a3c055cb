"""The simulated arm: its truth is self-consistent, physically right-handed, and deterministic."""

from __future__ import annotations

import itertools
import math
import time

import numpy as np
import pytest
from helpers import wait_until
from scipy.spatial.transform import Rotation

from agof_viz import quaternion as qt
from agof_viz.sources.simulator import SimConfig, SimRecording, Simulator, compose_forearm, compose_humerus
from agof_viz.synthetic import earth_field, gyro_integration

G_UP = np.array([0.0, 0.0, 9.81])


@pytest.fixture(scope="module")
def ideal() -> SimRecording:
    """One error-free loop (disturbances still on: they are the environment, not a sensor error)."""
    return Simulator(noise=False).generate(60.0)


@pytest.fixture(scope="module")
def noisy() -> SimRecording:
    return Simulator(seed=3).generate(60.0)


def deg(rad: np.ndarray) -> np.ndarray:
    return np.degrees(rad)


# --- ground truth ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("jitter", [0.0, 0.0005])
def test_integrated_gyro_reproduces_sensor_orientation(jitter):
    cfg = SimConfig(gyr_noise=0.0, acc_noise=0.0, mag_noise=0.0, gyr_bias=0.0, gyr_bias_drift=0.0,
                    scale_error=0.0, jitter=jitter)
    rec = Simulator(cfg).generate(60.0)
    assert np.ptp(np.diff(rec.t)) > 0 if jitter else np.ptp(np.diff(rec.t)) < 1e-12
    for s in (0, 1):
        q = gyro_integration(rec.t, rec.gyr[s], rec.sensor_quat[s, 0])
        err = deg(qt.angle_between(q, rec.sensor_quat[s])).max()
        assert err < 0.1, f"sensor {s}: {err:.4f}°"
        assert deg(np.linalg.norm(rec.gyr[s], axis=1)).max() > 50  # the arm did move


def test_accelerometer_at_rest_is_gravity(ideal):
    rest = (ideal.t < 3.9) | (ideal.t > 50.1)
    for s in (0, 1):
        expected = qt.rotate_inverse(ideal.sensor_quat[s, rest], G_UP)
        assert np.abs(ideal.acc[s, rest] - expected).max() < 1e-8


def test_accelerometer_adds_linear_acceleration_of_the_sensor():
    """Against a finite difference of the recorded sensor positions, on a grid (400 Hz) that is not
    the simulator's own difference step."""
    rate = 400.0
    rec = Simulator(noise=False, rate=rate).generate(11.0, start=39.0)  # reaching: both sensors move
    for s, (name, peak) in enumerate((("upper_arm_sensor", 0.2), ("forearm_sensor", 1.0))):
        p = rec.positions[name]
        fd = (p[2:] - 2 * p[1:-1] + p[:-2]) * rate**2
        lin = qt.rotate(rec.sensor_quat[s], rec.acc[s]) - G_UP
        assert np.abs(lin[1:-1] - fd).max() < 2e-3
        assert np.linalg.norm(fd, axis=1).max() > peak  # a real test: the sensor did accelerate


def test_accelerometer_during_elbow_flexion_matches_circular_motion():
    """Elbow 0→120° in 20–22 s with the humerus still: the forearm sensor circles the elbow axis
    (thorax Z, east here) with φ(t) minimum-jerk, so a = φ̈ Z × r + φ̇² (−r⊥)."""
    rec = Simulator(noise=False).generate(2.0, start=20.0)
    u = (rec.t - 20.0) / 2.0
    span = math.radians(120.0)
    rate = span / 2.0 * 30 * u**2 * (1 - u) ** 2
    accel = span / 4.0 * 60 * u * (1 - u) * (1 - 2 * u)
    axis = np.array([1.0, 0.0, 0.0])
    r = rec.positions["forearm_sensor"] - rec.positions["elbow"]
    expected = accel[:, None] * np.cross(axis, r) - rate[:, None] ** 2 * (r - np.outer(r @ axis, axis))
    lin = qt.rotate(rec.sensor_quat[1], rec.acc[1]) - G_UP
    assert np.abs(lin - expected)[2:-2].max() < 1e-5
    assert np.abs(lin - expected).max() < 1e-3  # the ±1 ms difference step rounds the jerk steps off
    assert np.abs(expected).max() > 0.5


def test_sensor_positions_are_on_the_segments(ideal):
    lengths = ideal.lengths
    assert lengths["upper_arm"] == pytest.approx(0.186 * 1.75)
    assert lengths["forearm"] == pytest.approx(0.146 * 1.75)
    assert lengths["hand"] == pytest.approx(0.108 * 1.75)
    pos = ideal.positions
    assert np.allclose(np.linalg.norm(pos["elbow"] - pos["shoulder"], axis=1), lengths["upper_arm"])
    assert np.allclose(np.linalg.norm(pos["wrist"] - pos["elbow"], axis=1), lengths["forearm"])
    # forearm sensor: 80 % down the forearm, 3 cm off its axis
    axis = (pos["wrist"] - pos["elbow"]) / lengths["forearm"]
    rel = pos["forearm_sensor"] - pos["elbow"]
    along = np.sum(rel * axis, axis=1)
    assert np.allclose(along, 0.8 * lengths["forearm"])
    assert np.allclose(np.linalg.norm(rel - along[:, None] * axis, axis=1), 0.03)


def test_magnetometer_is_the_rotated_earth_field_outside_disturbances(ideal):
    field = earth_field(50.0, 60.0)
    calm = (ideal.t < 30.0) | (ideal.t >= 35.0)
    for s in (0, 1):
        expected = qt.rotate_inverse(ideal.sensor_quat[s], field)
        off = np.linalg.norm(ideal.mag[s] - expected, axis=1)
        assert off[calm].max() < 1e-9
        if s == 0:
            assert off.max() < 1e-9  # the magnet is near the forearm only
        else:
            assert 18.0 < off.max() <= 20.0 + 1e-9
    assert np.allclose(np.linalg.norm(ideal.mag[1], axis=1)[calm], 50.0)


def test_disturbances_can_be_disabled():
    rec = Simulator(noise=False, disturbances=False).generate(6.0, start=29.0)
    expected = qt.rotate_inverse(rec.sensor_quat[1], earth_field())
    assert np.abs(rec.mag[1] - expected).max() < 1e-9
    assert not rec.mag_disturbance.any()


def test_angles_rebuild_segment_and_sensor_orientations(ideal):
    a = ideal.angles

    def scipy_q(seq: str, *angles: np.ndarray) -> np.ndarray:
        # upper-case scipy sequences are intrinsic: R = R1(a) R2(b) R3(c)
        return Rotation.from_euler(seq, np.stack(angles, axis=1), degrees=True).as_quat(scalar_first=True)

    hum = qt.multiply(ideal.thorax_quat, scipy_q("YXY", a["shoulder_plane"], a["shoulder_elevation"],
                                                  a["shoulder_axial"]))
    fore = qt.multiply(hum, scipy_q("ZXY", a["elbow_flexion"], a["elbow_carrying"], a["elbow_pronation"]))
    assert qt.angle_between(hum, ideal.segment_quat[0]).max() < 1e-7
    assert qt.angle_between(fore, ideal.segment_quat[1]).max() < 1e-7
    # the public composition helpers are the same formulas (angle_between resolves ~3e-8 rad near 0)
    own = compose_humerus(ideal.thorax_quat, a["shoulder_plane"], a["shoulder_elevation"],
                          a["shoulder_axial"])
    assert qt.angle_between(own, ideal.segment_quat[0]).max() < 1e-7
    own = compose_forearm(own, a["elbow_flexion"], a["elbow_carrying"], a["elbow_pronation"])
    assert qt.angle_between(own, ideal.segment_quat[1]).max() < 1e-7
    for s in (0, 1):
        sensor = qt.multiply(ideal.segment_quat[s], ideal.mounting[s])
        assert np.abs(sensor - ideal.sensor_quat[s]).max() < 1e-12
        # the mounting is a real strap, not the identity
        assert deg(qt.angle_between(ideal.mounting[s], [1.0, 0.0, 0.0, 0.0])) > 30


def test_first_seconds_are_the_anatomical_pose(ideal):
    early = ideal.t < 2.0
    for name, value in ideal.angles.items():
        assert np.all(value[early] == 0.0), name
    for s in (0, 1):
        assert np.abs(ideal.segment_quat[s, early] - ideal.thorax_quat).max() < 1e-12


# --- physical meaning --------------------------------------------------------------------------------------


@pytest.mark.parametrize("heading", [0.0, 90.0, 215.0])
def test_movements_point_where_the_clinic_says(heading):
    sim = Simulator(noise=False, heading=heading)
    psi = math.radians(heading)
    forward = np.array([math.sin(psi), math.cos(psi), 0.0])
    right = np.array([math.cos(psi), -math.sin(psi), 0.0])
    lu, lf = sim.lengths["upper_arm"], sim.lengths["forearm"]

    def at(t: float) -> SimRecording:
        return sim.generate(0.01, start=t)

    flex = at(7.0)  # peak forward flexion
    assert flex.angles["shoulder_elevation"][0] == pytest.approx(-90.0)
    elbow = flex.positions["elbow"][0] - flex.positions["shoulder"][0]
    assert elbow @ forward > 0.99 * lu and abs(elbow[2]) < 0.02

    abd = at(15.0)  # peak abduction (80°)
    assert abd.angles["shoulder_elevation"][0] == pytest.approx(-80.0)
    assert abd.angles["shoulder_plane"][0] == pytest.approx(0.0)
    elbow = abd.positions["elbow"][0]
    assert elbow @ right > 0.95 * lu and abs(elbow @ forward) < 1e-9 and -0.1 < elbow[2] < 0

    bent = at(27.5)  # elbow at 90°, arm hanging, palm forward
    assert bent.angles["elbow_flexion"][0] == pytest.approx(90.0)
    forearm = bent.positions["wrist"][0] - bent.positions["elbow"][0]
    assert forearm @ forward > 0.99 * lf
    # 90° pronation would turn the palm (segment X) medially: check the sign on the forearm frame
    q = compose_forearm(bent.segment_quat[0], 90.0, 0.0, 90.0)
    assert qt.rotate(q, [1.0, 0.0, 0.0])[0] @ -right > 0.99

    # internal rotation (axial > 0) swings a forearm that points forward towards the belly (medially)
    hum = compose_humerus(sim.thorax, 0.0, 0.0, 30.0)
    fore = compose_forearm(hum, 90.0, 0.0, 0.0)
    hand_dir = -qt.rotate(fore, [0.0, 1.0, 0.0])[0]
    assert hand_dir @ -right == pytest.approx(0.5) and hand_dir @ forward == pytest.approx(math.sqrt(0.75))

    rest = at(1.0)
    assert rest.positions["wrist"][0] == pytest.approx([0.0, 0.0, -(lu + lf)])


def test_script_loops_seamlessly():
    sim = Simulator(noise=False)
    a, b = sim.generate(2.0, start=59.0), sim.generate(2.0, start=119.0)
    assert np.allclose(a.sensor_quat, b.sensor_quat, atol=1e-12)
    assert np.allclose(a.gyr, b.gyr, atol=1e-9)
    assert np.abs(a.gyr).max() < 1e-9  # resting across the seam


# --- determinism -------------------------------------------------------------------------------------------


def test_same_seed_same_data_other_seed_other_noise(noisy):
    again = Simulator(seed=3).generate(60.0)
    for name in ("t", "gyr", "acc", "mag", "gyr_bias"):
        assert np.array_equal(getattr(again, name), getattr(noisy, name)), name
    other = Simulator(seed=4).generate(60.0)
    assert not np.allclose(other.gyr, noisy.gyr)
    assert not np.allclose(other.t, noisy.t)


def test_windows_agree_with_one_batch(noisy):
    part = Simulator(seed=3).generate(7.3, start=21.4)
    k0 = round(21.4 * 100)
    whole = noisy
    assert np.allclose(part.t, whole.t[k0 : k0 + len(part)], rtol=0, atol=1e-12)
    for name in ("gyr", "acc", "mag", "sensor_quat", "gyr_bias"):
        assert np.allclose(getattr(part, name), getattr(whole, name)[:, k0 : k0 + len(part)], atol=1e-12)


def test_stream_in_chunks_equals_generate():
    sim = Simulator(seed=5)
    batch = sim.generate(62.0)  # crosses the loop seam
    n = len(batch)
    streamed = list(itertools.islice(Simulator(seed=5).stream(chunk=0.37), 2 * n))
    assert [s.sensor for s in streamed[:4]] == [0, 1, 0, 1]
    t = np.array([s.t for s in streamed]).reshape(n, 2)
    assert np.array_equal(t[:, 0], t[:, 1])
    assert np.allclose(t[:, 0], batch.t, rtol=0, atol=1e-12)
    for field_name in ("gyr", "acc", "mag", "truth"):
        got = np.array([getattr(s, field_name) for s in streamed]).reshape(n, 2, -1).transpose(1, 0, 2)
        want = batch.sensor_quat if field_name == "truth" else getattr(batch, field_name)
        assert np.allclose(got, want, rtol=0, atol=1e-12), field_name
    sample = streamed[0]
    assert isinstance(sample.gyr, tuple) and all(type(v) is float for v in sample.gyr + sample.truth)


def test_samples_are_time_ordered(ideal):
    samples = ideal.samples()
    assert len(samples) == 2 * len(ideal)
    assert [s.sensor for s in samples[:4]] == [0, 1, 0, 1]
    assert all(a.t <= b.t for a, b in itertools.pairwise(samples))
    assert samples[3].truth == tuple(ideal.sensor_quat[1, 1])


# --- errors ------------------------------------------------------------------------------------------------


def test_timestamps_jitter_but_stay_strictly_increasing(noisy):
    t = noisy.t
    assert np.all(np.diff(t) > 0)
    dev = t - np.arange(len(t)) / 100.0
    assert np.abs(dev).max() <= 0.0005 + 1e-12
    assert np.std(dev[1:]) == pytest.approx(0.0005 / math.sqrt(3), rel=0.1)
    assert t[0] >= 0.0


def test_noise_and_bias_statistics(noisy):
    rest = (noisy.t > 0.5) & (noisy.t < 3.9) | (noisy.t > 50.5)
    sc = noisy.scale_error
    for s in (0, 1):
        gyr_err = noisy.gyr[s, rest] - noisy.gyr_bias[s, rest]  # the true rate is zero here
        assert np.std(gyr_err, axis=0) == pytest.approx([0.005] * 3, rel=0.1)
        assert np.abs(gyr_err.mean(axis=0)).max() < 4 * 0.005 / math.sqrt(rest.sum())
        acc_true = qt.rotate_inverse(noisy.sensor_quat[s, rest], G_UP) * (1 + sc["acc"][s])
        assert np.std(noisy.acc[s, rest] - acc_true, axis=0) == pytest.approx([0.05] * 3, rel=0.1)
        mag_true = qt.rotate_inverse(noisy.sensor_quat[s, rest], earth_field()) * (1 + sc["mag"][s])
        assert np.std(noisy.mag[s, rest] - mag_true, axis=0) == pytest.approx([0.3] * 3, rel=0.1)
    # the bias drifts slowly (random walk) from its drawn start
    change = np.abs(noisy.gyr_bias[:, -1] - noisy.gyr_bias[:, 0])
    assert 0 < change.max() < math.radians(0.2)
    steps = np.abs(np.diff(noisy.gyr_bias, axis=1)).max()
    assert steps < math.radians(0.002) * 0.01 * 10


def test_bias_and_scale_spread_over_seeds():
    bias, scale = [], []
    for seed in range(60):
        sim = Simulator(seed=seed)
        bias.append(sim.bias0)
        scale.append(sim.scale_error["gyr"])
    assert np.std(bias) == pytest.approx(math.radians(0.3), rel=0.15)
    assert np.std(scale) == pytest.approx(0.005, rel=0.15)
    rec = Simulator(seed=1, gyr_bias_drift=0.0).generate(5.0)
    assert np.array_equal(rec.gyr_bias[:, 0], rec.gyr_bias[:, -1])
    assert np.allclose(rec.gyr_bias[:, 0], Simulator(seed=1).bias0)


def test_ideal_switch_turns_every_error_off():
    rec = Simulator(noise=False, seed=9).generate(3.0)
    assert not rec.gyr_bias.any()
    assert all(not s.any() for s in rec.scale_error.values())
    assert np.allclose(rec.t, np.arange(300) / 100.0, rtol=0, atol=1e-15)
    with pytest.raises(ValueError):
        Simulator(jitter=0.006)


# --- as a source: pace and length ------------------------------------------------------------------------


def _per_sensor_times(samples: list) -> np.ndarray:
    """(n, 2) sample times, after checking the stream alternates sensor 0, 1 at each instant."""
    assert [s.sensor for s in samples] == [0, 1] * (len(samples) // 2)
    t = np.array([s.t for s in samples]).reshape(-1, 2)
    assert np.array_equal(t[:, 0], t[:, 1])
    return t[:, 0]


@pytest.mark.parametrize(("seconds", "chunk", "start"), [(2.5, 1.0, 0.0), (3.0, 0.37, 58.2)])
def test_a_stream_of_n_seconds_is_generate_of_n_seconds_then_ends(seconds, chunk, start):
    sim = Simulator(seed=2, seconds=seconds)
    streamed = list(sim.stream(chunk=chunk, start=start))  # ends by itself
    batch = Simulator(seed=2).generate(seconds, start=start)
    assert np.array_equal(_per_sensor_times(streamed), batch.t)
    gyr = np.array([s.gyr for s in streamed]).reshape(-1, 2, 3).transpose(1, 0, 2)
    assert np.array_equal(gyr, batch.gyr)
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="seconds"):
            Simulator(seconds=bad)


def test_flat_out_delivers_sample_time_fast_in_order_and_stops():
    """``speed=0``: 60 s of sample time at 100 Hz in a small fraction of 60 s of wall time, every sample in
    order with the nominal rate's timestamps (the same data as in real time), then "finished"."""
    from agof_viz.sources import open_source

    wall = time.monotonic()
    src = open_source("sim://arm?seed=7&speed=0&seconds=60")
    try:
        got = list(src)  # iteration ends when the stream does
        took = time.monotonic() - wall
        stats = src.stats
    finally:
        src.close()
    t = _per_sensor_times(got)
    assert len(t) == 6000
    assert np.array_equal(t, Simulator(seed=7).generate(60.0).t)  # nothing dropped, repeated or reordered
    assert np.all(np.diff(t) > 0) and np.abs(np.diff(t) - 0.01).max() < 0.0011  # no gaps: 10 ms ± jitter
    assert took < 10.0, f"{took:.1f} s of wall time for 60 s of samples"  # ~0.3 s on an idle machine
    assert stats.state == "finished" and stats.received == 12000
    assert stats.overflow == 0 and stats.dropped == 0


def test_flat_out_waits_for_a_slow_consumer_on_a_bounded_queue():
    """The producer runs ahead of a consumer that reads nothing only up to the queue's bound (20 000
    samples and one batch), then waits; read at the consumer's own pace, every sample arrives in order."""
    from agof_viz.sources import open_source

    src = open_source("sim://arm?seed=1&speed=0&seconds=150")  # 30 000 samples
    try:
        seen: list[int] = []

        def full_and_waiting() -> bool:  # at the bound, and the count has not moved for 0.5 s
            seen.append(src.stats.received)
            return seen[-1] >= 20_000 and len(seen) > 25 and seen[-26] == seen[-1]

        assert wait_until(full_and_waiting, 60.0), seen[-1]
        assert seen[-1] <= 21_000 and src.stats.state == "connected"  # bounded, and not done
        got = []
        for s in src:  # ends when the stream does
            got.append(s)
            if len(got) % 1000 == 0:
                time.sleep(0.01)  # a consumer slower than the producer
        stats = src.stats
    finally:
        src.close()
    t = _per_sensor_times(got)
    assert len(t) == 15_000 and np.all(np.diff(t) > 0) and np.abs(np.diff(t) - 0.01).max() < 0.0011
    assert stats.state == "finished" and stats.received == 30_000 and stats.overflow == 0


def test_scaled_speed_paces_sample_time():
    """``speed=4``: 2 s of samples take about half a second, never less (pacing can only be late)."""
    from agof_viz.sources import open_source

    wall = time.monotonic()
    with open_source("sim://arm?speed=4&seconds=2") as src:
        got = list(src)
    took = time.monotonic() - wall
    assert len(got) == 400 and src.stats.state in ("finished", "closed")
    assert 0.45 < took < 20.0, took


def test_a_board_without_a_magnetometer_sends_no_field():
    from agof_viz.sources import simulator_from_url

    sim, _ = simulator_from_url("sim://arm?magnetometer=false&seed=1")
    rec = sim.generate(2.0)
    assert np.isnan(rec.mag).all() and np.isfinite(rec.gyr).all()
    assert all(s.mag is None for s in rec.samples())
    with_mag = simulator_from_url("sim://arm?seed=1")[0].generate(2.0)
    assert np.array_equal(rec.gyr, with_mag.gyr) and np.array_equal(rec.acc, with_mag.acc)


def test_soft_tissue_wobble_turns_the_sensor_on_its_segment_and_the_gyro_feels_it():
    from agof_viz import quaternion as qt
    from agof_viz.synthetic import body_rate

    calm = Simulator(seed=1).generate(40.0)
    wob = Simulator(seed=1, wobble=math.radians(3.0)).generate(40.0)
    off = np.degrees(qt.angle_between(calm.sensor_quat[1], wob.sensor_quat[1]))
    assert 0.5 < off.max() <= 3.0 * math.sqrt(3) + 1e-6  # a few degrees, bounded by the amplitude
    assert np.array_equal(calm.segment_quat, wob.segment_quat)  # the segments (and angles) are the truth's
    rate = body_rate(wob.t, wob.sensor_quat[1])[5:]
    err = wob.gyr[1][5:] - wob.gyr_bias[1][5:] - rate
    assert np.sqrt(np.mean(err**2)) < 0.05  # the gyro reads the wobbling sensor (noise and scale aside)
    streamed = Simulator(seed=1, wobble=math.radians(3.0))
    chunks = [s for _, s in zip(range(2 * 100 * 10), streamed.stream(chunk=0.7), strict=False)]
    q = np.array([s.truth for s in chunks if s.sensor == 1])
    assert np.allclose(q, wob.sensor_quat[1][:q.shape[0]], atol=1e-12)  # any window, the same wobble
