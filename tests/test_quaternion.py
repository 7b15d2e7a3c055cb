"""The quaternion helpers against scipy's Rotation (scalar first at every boundary)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from agof_viz import quaternion as qt


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1)


def random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    return qt.normalize(rng.normal(size=(n, 4)))


def test_multiply_and_rotate_match_scipy(rng):
    a, b = random_quats(rng, 50), random_quats(rng, 50)
    v = rng.normal(size=(50, 3))
    ra = Rotation.from_quat(a, scalar_first=True)
    rb = Rotation.from_quat(b, scalar_first=True)
    ab = qt.multiply(a, b)
    assert np.allclose(qt.angle_between(ab, (ra * rb).as_quat(scalar_first=True)), 0, atol=1e-12)
    assert np.allclose(qt.rotate(a, v), ra.apply(v), atol=1e-12)
    assert np.allclose(qt.rotate_inverse(a, v), ra.inv().apply(v), atol=1e-12)


def test_rotate_is_q_v_qconj(rng):
    q = random_quats(rng, 1)[0]
    v = rng.normal(size=3)
    full = qt.multiply(qt.multiply(q, np.r_[0.0, v]), qt.conjugate(q))
    assert np.allclose(full[1:], qt.rotate(q, v), atol=1e-12)
    assert abs(full[0]) < 1e-12


def test_matrix_rotvec_euler_round_trips(rng):
    q = qt.canonical(random_quats(rng, 200))
    assert np.allclose(qt.from_matrix(qt.to_matrix(q)), q, atol=1e-12)
    assert np.allclose(qt.angle_between(qt.from_rotvec(qt.to_rotvec(q)), q), 0, atol=1e-7)
    ypr = qt.to_euler_zyx(q)
    assert np.allclose(qt.angle_between(qt.from_euler_zyx(*ypr.T), q), 0, atol=1e-7)
    ref = Rotation.from_quat(q, scalar_first=True).as_euler("ZYX")
    assert np.allclose(ypr, ref, atol=1e-9)


def test_from_matrix_every_branch():
    # 180° turns exercise the branches where the trace is not the largest entry
    for axis in np.eye(3):
        q = qt.from_rotvec(np.pi * axis)
        assert np.allclose(qt.angle_between(qt.from_matrix(qt.to_matrix(q)), q), 0, atol=1e-7)


def test_normalize_s_never_nan():
    assert qt.normalize_s(0.0, 0.0, 0.0, 0.0) == (1.0, 0.0, 0.0, 0.0)
    assert qt.normalize_s(np.nan, 0.0, 0.0, 0.0) == (1.0, 0.0, 0.0, 0.0)


# --- Euler sequences, slerp of a series, mean, shortest arc ---------------------------------------------


def axis_quat(axis: int, angle: float) -> np.ndarray:
    rv = np.zeros(3)
    rv[axis] = angle
    return qt.from_rotvec(rv)


@pytest.mark.parametrize("seq", ["YXY", "XZY", "ZXY", "ZYX", "zyx", "xyx"])
def test_euler_sequences_match_scipy_scalar_first(rng, seq):
    q = random_quats(rng, 100)
    ref = Rotation.from_quat(q, scalar_first=True)
    for degrees in (False, True):
        e = qt.to_euler(q, seq, degrees=degrees)
        assert e.shape == (100, 3)
        assert np.allclose(e, ref.as_euler(seq, degrees=degrees), atol=1e-9)
        back = qt.from_euler(seq, e, degrees=degrees)
        assert np.all(back[:, 0] >= 0)
        assert np.allclose(qt.angle_between(back, q), 0, atol=1e-7)
    assert qt.to_euler(q[0], seq).shape == (3,)


def test_euler_closed_forms_and_order():
    # a quarter turn about z, scalar first [cos 45°, 0, 0, sin 45°] (scalar-last: another rotation)
    q = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
    assert np.allclose(qt.to_euler(q, "ZXY", degrees=True), [90.0, 0.0, 0.0], atol=1e-12)
    assert np.allclose(qt.to_euler(q, "XZY", degrees=True), [0.0, 90.0, 0.0], atol=1e-12)
    # intrinsic Z-X'-Y'': q = R_Z(a) ⊗ R_X(b) ⊗ R_Y(c); extrinsic "zxy" is the reverse product
    a, b, c = 0.3, -0.7, 1.1
    intrinsic = qt.multiply(qt.multiply(axis_quat(2, a), axis_quat(0, b)), axis_quat(1, c))
    extrinsic = qt.multiply(qt.multiply(axis_quat(1, c), axis_quat(0, b)), axis_quat(2, a))
    assert np.allclose(qt.angle_between(qt.from_euler("ZXY", [a, b, c]), intrinsic), 0, atol=1e-12)
    assert np.allclose(qt.angle_between(qt.from_euler("zxy", [a, b, c]), extrinsic), 0, atol=1e-12)
    assert np.allclose(qt.from_euler("ZXY", [math.degrees(v) for v in (a, b, c)], degrees=True),
                       qt.from_euler("ZXY", [a, b, c]), atol=1e-12)


def test_to_euler_is_quiet_at_the_gimbal_lock():
    q = qt.from_euler("YXY", [30.0, 0.0, 40.0], degrees=True)  # middle angle 0: a lock of Y-X'-Y''
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        e = qt.to_euler(q, "YXY", degrees=True)
    assert np.allclose(qt.angle_between(qt.from_euler("YXY", e, degrees=True), q), 0, atol=1e-9)


def test_slerp_series_matches_scipy_and_is_exact_on_samples(rng):
    ts = np.sort(rng.uniform(0.0, 10.0, 30))
    smooth = qt.multiply(random_quats(rng, 1), qt.from_rotvec(np.cumsum(rng.normal(0, 0.2, (30, 3)), axis=0)))
    for k in range(1, 30):  # each sample in its predecessor's hemisphere
        smooth[k] *= np.sign(smooth[k] @ smooth[k - 1])
    mixed = np.where(rng.random((30, 1)) < 0.5, -smooth, smooth)  # the same orientations, mixed signs
    t = np.linspace(ts[0], ts[-1], 200)
    ref = Slerp(ts, Rotation.from_quat(smooth, scalar_first=True))(t).as_quat(scalar_first=True)
    for q in (smooth, mixed):
        out = qt.slerp_series(ts, q, t)
        assert out.shape == (200, 4)
        assert np.allclose(qt.angle_between(out, ref), 0, atol=1e-7)
        assert np.allclose(qt.angle_between(qt.slerp_series(ts, q, ts), q), 0, atol=1e-7)
    assert np.allclose(qt.slerp_series(ts, smooth, ts), smooth, atol=1e-12)  # the samples themselves


def test_slerp_series_takes_the_short_way_and_holds_outside():
    ident = np.array([1.0, 0.0, 0.0, 0.0])
    quarter = axis_quat(2, math.pi / 2)
    for end in (quarter, -quarter):  # −q is the same rotation: still 45° half way, not 135°
        mid = qt.slerp_series([0.0, 1.0], np.array([ident, end]), [0.5])
        assert np.allclose(qt.angle_between(mid, axis_quat(2, math.pi / 4)), 0, atol=1e-12)
    held = qt.slerp_series([0.0, 1.0], np.array([ident, quarter]), [-1.0, 2.0])
    assert np.allclose(held, [ident, quarter], atol=1e-12)
    assert np.allclose(qt.slerp_series([0.0], quarter[None], [0.0, 5.0]), [quarter, quarter])


def test_mean_is_sign_insensitive_and_matches_scipy(rng):
    centre = qt.canonical(random_quats(rng, 1)[0])
    window = qt.multiply(centre, qt.from_rotvec(rng.normal(0, 0.02, (50, 3))))
    flipped = np.where(rng.random((50, 1)) < 0.5, -window, window)
    m = qt.mean(flipped)
    assert m.shape == (4,) and m[0] >= 0
    assert np.allclose(m, qt.mean(window), atol=1e-12)
    ref = Rotation.from_quat(window, scalar_first=True).mean().as_quat(scalar_first=True)
    assert qt.angle_between(m, ref) < 1e-9
    assert np.allclose(qt.mean(np.array([centre, -centre])), centre, atol=1e-12)


def test_between_vectors_is_the_shortest_arc(rng):
    a, b = rng.normal(size=(100, 3)), rng.normal(size=(100, 3)) * 3.0
    q = qt.between_vectors(a, b)
    ua = a / np.linalg.norm(a, axis=1, keepdims=True)
    ub = b / np.linalg.norm(b, axis=1, keepdims=True)
    assert np.allclose(qt.rotate(q, ua), ub, atol=1e-12)
    # shortest: the angle between the vectors, about an axis normal to both
    assert np.allclose(qt.angle_between(q, [1.0, 0, 0, 0]), np.arccos(np.sum(ua * ub, axis=1)), atol=1e-7)
    assert np.allclose(np.sum(q[:, 1:] * ua, axis=1), 0, atol=1e-12)
    assert np.all(q[:, 0] >= 0)
    # one vector pairs with many; single vectors give a single quaternion
    assert np.allclose(qt.between_vectors(a[0], b), qt.between_vectors(np.tile(a[0], (100, 1)), b))
    assert np.allclose(qt.between_vectors([0, 0, 1.0], [0, 0, 2.0]), [1.0, 0, 0, 0])
    assert np.allclose(qt.between_vectors([1.0, 0, 0], [0, 1.0, 0]), axis_quat(2, math.pi / 2))


@pytest.mark.parametrize("a", [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.3, -0.5, 0.8]])
def test_between_vectors_opposite_is_half_a_turn(a):
    a = np.asarray(a) / np.linalg.norm(a)
    q = qt.between_vectors(a, -a)
    assert np.isclose(np.linalg.norm(q), 1.0)
    assert np.isclose(qt.angle_between(q, [1.0, 0, 0, 0]), math.pi)
    assert np.allclose(qt.rotate(q, a), -a, atol=1e-12)
