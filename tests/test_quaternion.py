"""The quaternion helpers against scipy's Rotation (scalar first at every boundary)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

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
