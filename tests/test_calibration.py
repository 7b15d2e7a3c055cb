"""Calibration: gyro bias at rest, accelerometer six-position / linear model, Li & Griffiths magnetometer
fit with MotionCal's gates, and the per-sensor JSON files."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from agof_viz import calibration as cal
from agof_viz import quaternion as qt
from agof_viz.sources.base import MargSample

G = cal.STANDARD_GRAVITY
HARD = np.array([20.0, -13.0, 35.0])
# non-symmetric soft iron: a few % of scale difference and cross-coupling
SOFT = np.array([[1.06, 0.04, -0.03], [0.01, 0.95, 0.05], [-0.04, 0.02, 1.02]])
EARTH = np.array([0.0, 20.0, -43.64])  # µT, ENU, |B| ≈ 48 µT, dip ≈ 65°


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(7)


def raw_mag(rng: np.random.Generator, field_sensor: np.ndarray, noise: float = 0.4) -> np.ndarray:
    """Distorted readings of true sensor-frame fields: S b + h + noise."""
    return field_sensor @ SOFT.T + HARD + rng.normal(scale=noise, size=field_sensor.shape)


def full_sphere(rng: np.random.Generator, n: int = 800, scale: float = 1.0) -> np.ndarray:
    q = qt.normalize(rng.normal(size=(n, 4)))  # uniformly random orientations
    return raw_mag(rng, qt.rotate_inverse(q, EARTH * scale))


def cap(rng: np.random.Generator, n: int = 180) -> np.ndarray:
    """Field directions only with z > 0.6 in the sensor's true frame (arm swings only)."""
    z = rng.uniform(0.6, 1.0, n)
    phi = rng.uniform(0, 2 * math.pi, n)
    r = np.sqrt(1 - z * z)
    u = np.column_stack([r * np.cos(phi), r * np.sin(phi), z])
    return raw_mag(rng, 48.0 * u)


# ---------------------------------------------------------------------------------------------------------
# Magnetometer


def test_mag_fit_full_sphere_recovers_hard_iron(rng):
    pts = full_sphere(rng)
    fit = cal.fit_mag(pts)
    assert np.all(np.abs(fit.h - HARD) < 0.5)
    mag = np.linalg.norm(fit.apply(pts), axis=1)
    assert mag.std() / mag.mean() < 0.015
    raw = np.linalg.norm(pts - pts.mean(axis=0), axis=1)
    assert mag.std() / mag.mean() < 0.5 * raw.std() / raw.mean()
    assert fit.coverage_pct >= 85.0
    assert fit.fit_error_pct < 1.5
    # W symmetric, det 1: B is the geometric-mean radius of the raw ellipsoid
    assert np.allclose(fit.W, fit.W.T)
    assert np.linalg.det(fit.W) == pytest.approx(1.0)
    assert fit.B == pytest.approx(48.0 * np.linalg.det(SOFT) ** (1 / 3), rel=0.01)
    assert abs(mag.mean() - fit.B) < 0.2
    # W·S is a scaled rotation: soft iron removed up to the unidentifiable rotation
    WS = fit.W @ SOFT
    assert np.allclose(WS.T @ WS / np.linalg.det(WS) ** (2 / 3), np.eye(3), atol=0.01)


def test_mag_calibrator_streaming(rng):
    mc = cal.MagCalibrator()
    st0 = mc.status()
    assert not st0.acceptable and st0.n_points == 0
    pts = full_sphere(rng, 1500)
    kept = sum(mc.add(p) for p in pts)
    assert len(mc) == 650 < kept  # bounded like MotionCal (later points replace earlier ones)
    assert not mc.add(mc.points[0] + 0.1)  # near-duplicate dropped
    assert not mc.add([np.nan, 0, 0])
    assert not mc.add_sample(MargSample(0, 0.0, (0, 0, 0), (0, 0, G), None))
    status = mc.status()
    assert status.acceptable, status.message
    assert status.message == "ok" and status.reasons == ()
    assert status.coverage_pct >= 85.0 and status.visited.shape == (100,)
    assert status.fit_error_pct is not None and status.fit_error_pct < 1.5
    assert status.hard_iron is not None and np.all(np.abs(status.hard_iron - HARD) < 0.5)
    assert status.field is not None and 40 < status.field < 56
    fit = mc.fit()
    assert fit.n_points == 650
    assert mc.fit(pts).n_points == 1500
    with pytest.raises(cal.CalibrationError, match="coverage"):
        mc.fit(cap(rng))


def test_mag_calibrator_buffer_drops_outliers_and_crowding(rng):
    mc = cal.MagCalibrator(max_points=300)
    for p in full_sphere(rng, 400):
        mc.add(p)
    assert mc.status().acceptable
    outlier = HARD + SOFT @ np.array([0.0, 0.0, 70.0])  # a passing magnet
    assert mc.add(outlier)
    for p in full_sphere(rng, 50):
        mc.add(p)
    assert not np.any(np.all(mc.points == outlier, axis=1))
    # one pose held for a long time does not flood the buffer
    pose = full_sphere(rng, 1)[0]
    before = len(mc)
    for _ in range(500):
        mc.add(pose + rng.normal(scale=0.4, size=3))
    assert len(mc) == before
    assert np.sum(np.linalg.norm(mc.points - pose, axis=1) < 2.0) <= 3


def test_cap_only_coverage_refused(rng):
    pts = cap(rng)
    with pytest.raises(cal.CalibrationError, match="coverage") as exc:
        cal.fit_mag(pts)
    assert any("rotate the sensor through all directions" in r for r in exc.value.reasons)
    mc = cal.MagCalibrator()
    for p in pts:
        mc.add(p)
    status = mc.status()
    assert not status.acceptable and status.fit is None
    assert "coverage" in status.message and status.coverage_pct < 85.0


@pytest.mark.parametrize("scale", [90.0 / 48.0, 15.0 / 48.0])
def test_field_outside_motioncal_range_refused(rng, scale):
    with pytest.raises(cal.CalibrationError, match=r"field .* outside 22–67 µT"):
        cal.fit_mag((full_sphere(rng) - HARD) * scale + HARD)


def test_too_few_points_refused(rng):
    with pytest.raises(cal.CalibrationError, match="50 points < 150"):
        cal.fit_mag(full_sphere(rng, 50))


def test_fit_error_gate(rng):
    pts = full_sphere(rng, 400)
    pts += rng.normal(scale=5.0, size=pts.shape)
    with pytest.raises(cal.CalibrationError, match="fit error"):
        cal.fit_mag(pts)


@pytest.mark.parametrize(
    ("points", "match"),
    [
        (np.tile([10.0, 20.0, 30.0], (200, 1)), "identical"),
        (np.zeros((200, 3)), "identical"),
        (np.outer(np.linspace(-1, 1, 200), [3.0, 1.0, 2.0]) + 5, "collinear"),
        (np.column_stack([48 * np.cos(np.linspace(0, 6.28, 200)), 48 * np.sin(np.linspace(0, 6.28, 200)),
                          np.full(200, 7.0)]), "coplanar"),
        (np.vstack([np.ones((150, 3)), [[np.nan, 1.0, 2.0]]]), "not finite"),
        (np.full((5, 3), np.inf), "not finite"),
        (np.zeros((0, 3)), "points"),
        (np.zeros((20, 2)), "shape"),
        ([["a", "b", "c"]] * 20, "numeric"),
    ],
)
def test_degenerate_input_refused(points, match):
    with pytest.raises(cal.CalibrationError, match=match):
        cal.fit_mag(points)
    with pytest.raises(cal.CalibrationError):
        cal.ellipsoid_fit(points)


def test_nan_row_in_good_data_refused(rng):
    pts = full_sphere(rng)
    pts[17] = np.nan
    with pytest.raises(cal.CalibrationError, match="1 of 800 points are not finite"):
        cal.fit_mag(pts)


_LOOSE = cal.MagGates(min_points=10, min_coverage_pct=0.0, field_range=(0.0, math.inf),
                      max_fit_error_pct=math.inf)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    hnp.arrays(np.float64, st.tuples(st.integers(0, 200), st.sampled_from([3, 3, 3, 2, 4])),
               elements=st.floats(allow_nan=True, allow_infinity=True, width=64)
               | st.floats(-100.0, 100.0) | st.sampled_from([0.0, 1.0, -1.0, 1e300, 5e-324])),
)
def test_fit_never_raises_anything_else(points):
    for gates in (None, _LOOSE):
        try:
            fit = cal.fit_mag(points, gates)
        except cal.CalibrationError:
            continue
        assert np.all(np.isfinite(fit.W)) and np.all(np.isfinite(fit.h)) and fit.B > 0
    mc = cal.MagCalibrator(min_points=10)
    for row in points:
        mc.add(row[:3])
    mc.status()


@settings(max_examples=60, deadline=None)
@given(
    st.integers(10, 80),
    st.floats(1e-6, 1e6),
    st.floats(0.0, 0.3),
    st.integers(0, 2**32 - 1),
)
def test_fit_on_noisy_spheres_of_any_scale_only_calibration_errors(n, radius, noise, seed):
    r = np.random.default_rng(seed)
    u = r.normal(size=(n, 3))
    pts = radius * (u / np.linalg.norm(u, axis=1, keepdims=True) + r.normal(scale=noise, size=(n, 3)))
    try:
        fit = cal.fit_mag(pts, _LOOSE)
    except cal.CalibrationError:
        return
    assert np.all(np.isfinite(fit.W)) and math.isfinite(fit.B)


def test_sphere_regions_equal_area(rng):
    u = rng.normal(size=(200_000, 3))
    counts = cal.region_counts(u)
    assert counts.shape == (100,) and counts.sum() == len(u)
    assert np.all(np.abs(counts / 2000.0 - 1.0) < 0.1)
    assert cal.sphere_regions([[0, 0, 1], [0, 0, -1], [0, 0, 0], [np.nan, 0, 0]]).tolist() == [0, 99, -1, -1]
    assert cal.coverage_pct(u) == 100.0
    assert cal.gaps_pct(counts) == 0.0 and cal.gaps_pct(np.zeros(100)) == 100.0


# ---------------------------------------------------------------------------------------------------------
# Gyro bias


BIAS = np.array([0.01, -0.02, 0.005])


def still_samples(rng, t0: float, t1: float, rate: float = 100.0, mag: bool = True):
    for t in np.arange(t0, t1, 1.0 / rate):
        g = BIAS + rng.normal(scale=0.002, size=3)
        a = np.array([0.0, 0.0, G]) + rng.normal(scale=0.02, size=3)
        m = (EARTH + rng.normal(scale=0.4, size=3)) if mag else None
        yield MargSample(0, float(t), tuple(g), tuple(a), None if m is None else tuple(m))


def test_gyro_bias_still_window(rng):
    est = cal.GyroBiasEstimator()
    assert est.result() is None
    progress = []
    for s in still_samples(rng, 0.0, 3.2):
        p = est.add(s)
        progress.append(p)
    assert progress[0].message.startswith("hold still")
    assert "1.5 / 3.0 s" in progress[150].message
    assert progress[-1].complete and progress[-1].progress == 1.0
    assert np.all(np.diff([p.progress for p in progress]) >= 0)
    b = est.result()
    assert b is not None and np.all(np.abs(b - BIAS) < 1e-3)


def test_gyro_bias_restarts_on_motion(rng):
    est = cal.GyroBiasEstimator()
    seen = [est.add(s) for s in still_samples(rng, 0.0, 1.5)]
    assert seen[-1].progress > 0.45 and not seen[-1].complete
    # 0.5 s of turning about the vertical at 1 rad/s, heading changes
    moving = []
    for k, t in enumerate(np.arange(1.5, 2.0, 0.01)):
        ang = 1.0 * 0.01 * k
        m = qt.rotate_inverse(qt.from_rotvec([0.0, 0.0, ang]), EARTH)
        s = MargSample(0, float(t), tuple(BIAS + [0.0, 0.0, 1.0]), (0.0, 0.0, G), tuple(m))
        moving.append(est.add(s))
    assert moving[0].restarted and not moving[0].still
    assert moving[0].message.startswith("moved: restarting")
    assert all(p.progress < 0.05 for p in moving)
    final = qt.rotate_inverse(qt.from_rotvec([0.0, 0.0, 0.5]), EARTH)
    after = []
    for t in np.arange(2.0, 5.2, 0.01):
        g = BIAS + rng.normal(scale=0.002, size=3)
        after.append(est.add(MargSample(0, float(t), tuple(g), (0.0, 0.0, G), tuple(final))))
    done = [p for p in after if p.complete]
    assert done, after[-1].message
    assert done[0].elapsed >= 3.0 - 1e-9
    b = est.result()
    assert b is not None and np.all(np.abs(b - BIAS) < 1e-3)


def test_gyro_bias_rejects_tilt_acceleration_and_slow_turn(rng):
    est = cal.GyroBiasEstimator()
    p = est.add(MargSample(0, 0.0, (0, 0, 0), (0, 0, 1.1 * G), None))
    assert not p.still and "|acc|" in p.reason
    # slow steady turn at 5 °/s about the vertical: gyro constant, only mag reveals it
    est = cal.GyroBiasEstimator()
    w = math.radians(5.0)
    for t in np.arange(0.0, 10.0, 0.01):
        m = qt.rotate_inverse(qt.from_rotvec([0.0, 0.0, w * t]), EARTH)
        p = est.add(MargSample(0, float(t), (0.0, 0.0, w), (0.0, 0.0, G), tuple(m)))
    assert est.result() is None and not p.complete
    # other sensors are ignored once locked
    est = cal.GyroBiasEstimator(sensor=1)
    assert est.add(MargSample(0, 0.0, (0, 0, 0), (0, 0, G), None)).progress == 0.0


# ---------------------------------------------------------------------------------------------------------
# Accelerometer


ACC_SCALE = np.array([1.02, 0.98, 1.01])
ACC_BIAS = np.array([0.12, -0.2, 0.15])


def hold(rng, up_sensor: np.ndarray, t0: float, dur: float = 1.3, noise: float = 0.005):
    """Samples of a still sensor whose true up direction (sensor frame) is ``up_sensor``."""
    for t in np.arange(t0, t0 + dur, 0.01):
        a = ACC_SCALE * (G * up_sensor) + ACC_BIAS + rng.normal(scale=noise, size=3)
        yield MargSample(0, float(t), tuple(rng.normal(scale=0.002, size=3)), tuple(a), None)


def test_six_position_recovers_bias_and_scale(rng):
    six = cal.AccelSixPosition()
    t = 0.0
    faces = {"+x": [1, 0, 0], "-x": [-1, 0, 0], "+y": [0, 1, 0], "-y": [0, -1, 0], "+z": [0, 0, 1],
             "-z": [0, 0, -1]}
    for name, up in faces.items():
        # moving to the face: rejected
        for k in range(30):
            p = six.add(MargSample(0, t, (1.0, 0.5, 0.0), (3.0 * k, 0.0, G), None))
            t += 0.01
        assert not p.still
        recorded = [p for p in (six.add(s) for s in hold(rng, np.array(up, float), t)) if p.recorded]
        t += 1.3
        assert recorded and recorded[0].face == name
    # a tilted hold is not a face but is kept as a pose
    tilted = np.array([math.sin(0.4), 0.0, math.cos(0.4)])
    msgs = [p.message for p in (six.add(s) for s in hold(rng, tilted, t + 0.5)) if p.recorded]
    assert msgs and "not counted as a face" in msgs[0]
    assert six.faces_done == ("+x", "-x", "+y", "-y", "+z", "-z")
    assert len(six.poses) == 7
    res = six.result()
    assert res is not None
    assert np.all(np.abs(res.bias - ACC_BIAS) < 1e-3)
    assert np.all(np.abs(res.scale - ACC_SCALE) < 1e-3)
    assert np.allclose(res.K, np.diag(1 / res.scale)) and np.array_equal(res.b, res.bias)


def test_six_position_incomplete_gives_none(rng):
    six = cal.AccelSixPosition()
    for s in hold(rng, np.array([0.0, 0.0, 1.0]), 0.0):
        six.add(s)
    assert six.result() is None and six.faces_done == ("+z",)


def random_ups(rng, n):
    u = rng.normal(size=(n, 3))
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def test_linear_accel_model_from_random_orientations(rng):
    K = np.eye(3) + np.array([[0.02, 0.01, -0.015], [0.01, -0.03, 0.005], [-0.015, 0.005, 0.01]])
    b = np.array([0.1, -0.15, 0.2])
    u = random_ups(rng, 12)
    means = (G * u) @ np.linalg.inv(K).T + b + rng.normal(scale=1e-4, size=(12, 3))
    Kf, bf = cal.fit_accel_linear(means)
    assert np.max(np.abs(Kf - K)) < 1e-3 and np.max(np.abs(bf - b)) < 1e-3
    # with the orientations known (a jig), the full non-symmetric K
    Kn = K + np.array([[0.0, 0.02, 0.0], [-0.01, 0.0, 0.0], [0.0, 0.0, 0.0]])
    means = (G * u) @ np.linalg.inv(Kn).T + b + rng.normal(scale=1e-4, size=(12, 3))
    Kf, bf = cal.fit_accel_linear(means, up=u)
    assert np.max(np.abs(Kf - Kn)) < 1e-3 and np.max(np.abs(bf - b)) < 1e-3
    with pytest.raises(cal.CalibrationError, match="< 9"):
        cal.fit_accel_linear(means[:8])
    with pytest.raises(cal.CalibrationError):
        cal.fit_accel_linear(np.tile([0.0, 0.0, G], (12, 1)))
    with pytest.raises(cal.CalibrationError):
        cal.fit_accel_linear([[np.nan, 0, 0]] * 12)


# ---------------------------------------------------------------------------------------------------------
# Saved calibrations


def some_calibration(rng) -> cal.SensorCalibration:
    return cal.SensorCalibration(
        name="upper arm", sensor=0, gyr_bias=rng.normal(size=3) * 0.01,
        acc_K=np.eye(3) + rng.normal(size=(3, 3)) * 0.01, acc_b=rng.normal(size=3) * 0.1,
        mag_W=np.eye(3) + rng.normal(size=(3, 3)) * 0.02, mag_h=HARD + rng.normal(size=3) / 3,
        mag_field=48.123456789, quality={"mag_fit_error_pct": 0.8, "note": "lab"})


def test_json_round_trip_is_exact(rng, tmp_path):
    c = some_calibration(rng)
    text = c.to_json()
    back = cal.SensorCalibration.from_json(text)
    assert back == c
    for k in ("gyr_bias", "acc_K", "acc_b", "mag_W", "mag_h"):
        assert np.array_equal(getattr(back, k), getattr(c, k))
    d = json.loads(text)
    assert d["model"] == dict(cal.MODEL)
    assert "m_c = W (m - h)  (uT)" in text and "a_c = K (a - b_a)" in text and "w_c = w - b_g" in text
    assert d["date"].endswith("Z")
    path = c.save(tmp_path)
    assert path == tmp_path / "upper_arm.json"
    assert cal.SensorCalibration.load(path) == c
    assert cal.load_calibrations(tmp_path) == {"upper arm": c}


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda d: d["model"].__setitem__("mag", "m_c = S m - h  (uT)"), "model for 'mag'"),
        (lambda d: d["model"].__setitem__("acc", "a_c = K a - b"), "model for 'acc'"),
        (lambda d: d.pop("model"), "no 'model'"),
        (lambda d: d["model"].pop("gyr"), "model for 'gyr'"),
        (lambda d: d["model"].__setitem__("temp", "x"), "unknown model"),
        (lambda d: d.__setitem__("version", 2), "version"),
        (lambda d: d["mag"].__setitem__("W", [[1, 0], [0, 1]]), "mag.W"),
        (lambda d: d["gyr"].pop("b_g"), "b_g"),
        (lambda d: d.__setitem__("date", "yesterday"), "ISO 8601"),
    ],
)
def test_tampered_file_fails_to_load(rng, tmp_path, edit, match):
    path = some_calibration(rng).save(tmp_path)
    d = json.loads(path.read_text())
    edit(d)
    path.write_text(json.dumps(d))
    with pytest.raises(cal.CalibrationError, match=match) as exc:
        cal.SensorCalibration.load(path)
    assert str(path) in str(exc.value)
    with pytest.raises(cal.CalibrationError):
        cal.load_calibrations(tmp_path)
    with pytest.warns(UserWarning, match="calibration skipped"):
        assert cal.load_calibrations(tmp_path, strict=False) == {}


def test_whitespace_in_model_is_tolerated(rng):
    c = some_calibration(rng)
    d = c.to_dict()
    d["model"]["mag"] = " m_c = W (m - h) (uT) "
    assert cal.SensorCalibration.from_dict(d) == c


@pytest.mark.parametrize("name", ["../x", "..", "a/b", "a\\b", "x/../../y", "", "  ", "..."])
def test_save_refuses_path_names(tmp_path, name):
    d = tmp_path / "cal"
    d.mkdir()
    with pytest.raises(cal.CalibrationError):
        cal.SensorCalibration.identity(name).save(d)
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["cal"]


def test_file_names_are_sanitised(tmp_path):
    assert cal.calibration_file_name("Upper arm (left): #1") == "Upper_arm_left_1.json"
    assert cal.calibration_file_name("NUL") == "_NUL.json"
    assert cal.calibration_file_name(".hidden") == "hidden.json"
    p = cal.SensorCalibration.identity("wrist:2").save(tmp_path)
    assert p.parent == tmp_path and p.name == "wrist_2.json"


@pytest.mark.skipif(not hasattr(os, "symlink"), reason="no symlinks")
def test_save_refuses_symlink_out_of_directory(tmp_path):
    d = tmp_path / "cal"
    d.mkdir()
    outside = tmp_path / "outside.json"
    os.symlink(outside, d / "wrist.json")
    with pytest.raises(cal.CalibrationError, match="outside"):
        cal.SensorCalibration.identity("wrist").save(d)
    assert not outside.exists()


def test_load_calibrations_directory(rng, tmp_path):
    assert cal.load_calibrations(tmp_path / "missing") == {}
    a = some_calibration(rng)
    b = cal.SensorCalibration.identity("forearm", sensor=1)
    a.save(tmp_path)
    b.save(tmp_path)
    (tmp_path / "settings.json").write_text('{"theme": "dark"}')  # not ours: skipped
    got = cal.load_calibrations(tmp_path)
    assert set(got) == {"upper arm", "forearm"} and got["forearm"] == b
    # two files for one sensor name is an error, not a silent pick
    (tmp_path / "copy.json").write_text(b.to_json())
    with pytest.raises(cal.CalibrationError, match="both calibrate"):
        cal.load_calibrations(tmp_path)


def test_apply(rng):
    c = some_calibration(rng)
    gyr, acc, mag = rng.normal(size=3), rng.normal(size=3) + [0, 0, G], rng.normal(size=3) * 30
    s = MargSample(3, 1.25, tuple(gyr), tuple(acc), tuple(mag), (1.0, 0.0, 0.0, 0.0))
    out = c.apply(s)
    assert out is not s and out.sensor == 3 and out.t == 1.25 and out.truth == s.truth
    assert np.allclose(out.gyr, gyr - c.gyr_bias, rtol=0, atol=1e-12)
    assert np.allclose(out.acc, c.acc_K @ (acc - c.acc_b), rtol=0, atol=1e-12)
    assert out.mag is not None and np.allclose(out.mag, c.mag_W @ (mag - c.mag_h), rtol=0, atol=1e-12)
    assert c.apply(MargSample(0, 0.0, (0, 0, 0), (0, 0, G), None)).mag is None
    g2, a2, m2 = c.apply_arrays([gyr], [acc], [mag])
    assert np.allclose(g2[0], out.gyr) and np.allclose(a2[0], out.acc) and np.allclose(m2[0], out.mag)
    ident = cal.SensorCalibration.identity("x")
    assert ident.apply(s) == s
    assert ident.model == dict(cal.MODEL)
    with pytest.raises(ValueError):
        c.gyr_bias[0] = 1.0  # read-only: safe to share with the source thread


def test_with_results_and_identity(rng):
    pts = full_sphere(rng)
    fit = cal.fit_mag(pts)
    c = cal.SensorCalibration.identity("wrist", 1).with_mag(fit).with_gyr_bias(BIAS)
    assert np.array_equal(c.mag_h, fit.h) and c.mag_field == fit.B and np.array_equal(c.gyr_bias, BIAS)
    assert c.quality["mag_coverage_pct"] == fit.coverage_pct
    s = MargSample(1, 0.0, tuple(BIAS), (0.0, 0.0, G), tuple(pts[0]))
    out = c.apply(s)
    assert np.allclose(out.gyr, 0.0) and abs(np.linalg.norm(out.mag) - fit.B) < 2.0
    with pytest.raises(cal.CalibrationError):
        cal.SensorCalibration("x", gyr_bias=[np.nan, 0, 0])
    with pytest.raises(cal.CalibrationError):
        cal.SensorCalibration("x", mag_field=-3.0)


def test_package_reexports_and_floor_constants():
    """Every module of the package is one concern; the package keeps the old flat names."""
    from agof_viz import core
    from agof_viz.calibration import accel, files, gyro, mag

    assert cal.STANDARD_GRAVITY == core.STANDARD_GRAVITY == 9.80665
    assert cal.GyroBiasEstimator is gyro.GyroBiasEstimator
    assert cal.AccelSixPosition is accel.AccelSixPosition and cal.fit_accel_linear is accel.fit_accel_linear
    assert cal.MagCalibrator is mag.MagCalibrator and cal.fit_mag is mag.fit_mag
    assert cal.SensorCalibration is files.SensorCalibration
    assert cal.load_calibrations is files.load_calibrations
    assert all(hasattr(cal, name) for name in cal.__all__)
    assert MargSample is core.MargSample
