"""The few quaternion operations the project needs, scalar first ``[w, x, y, z]``.

Convention (design.md): a sensor orientation ``q`` rotates sensor-frame vectors into the earth frame,
``v_earth = q ⊗ [0 v_sensor] ⊗ q*``, which is the paper's ``ˢₑq̂`` in its mathematical definition (E19).

Each formula is written once, as a scalar numba kernel (``*_s`` functions, used by the compiled filter);
the NumPy-facing functions below loop those kernels over arrays, so the filter and the rest of the code
cannot disagree about a sign.

This is the one module that talks to scipy's ``Rotation`` (for Euler sequences), always with
``scalar_first=True``; everything else uses the functions here.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import numpy.typing as npt
from numba import njit
from scipy.spatial.transform import Rotation

FloatArray = npt.NDArray[np.float64]

# ---------------------------------------------------------------------------------------------------------
# Scalar kernels (numba): tuples in, tuples out, no allocation.


@njit(cache=True)
def mul_s(aw, ax, ay, az, bw, bx, by, bz):
    """Hamilton product a ⊗ b."""
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


@njit(cache=True)
def rotate_s(w, x, y, z, vx, vy, vz):
    """R(q) v = q ⊗ [0 v] ⊗ q* (sensor → earth)."""
    # t = 2 q_vec × v ;  v' = v + w t + q_vec × t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


@njit(cache=True)
def rotate_inv_s(w, x, y, z, vx, vy, vz):
    """R(q)ᵀ v = q* ⊗ [0 v] ⊗ q (earth → sensor)."""
    return rotate_s(w, -x, -y, -z, vx, vy, vz)


@njit(cache=True)
def exp_s(rx, ry, rz):
    """Unit quaternion of the rotation vector r (axis · angle, rad): exp([0 r/2])."""
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-8:
        # second-order series, exact to rounding for such small angles
        return (1.0 - angle * angle / 8.0, 0.5 * rx, 0.5 * ry, 0.5 * rz)
    s = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), rx * s, ry * s, rz * s)


@njit(cache=True)
def normalize_s(w, x, y, z):
    """q/‖q‖; the identity for a zero or non-finite input (never NaN)."""
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (n > 1e-300) or not math.isfinite(n):
        return (1.0, 0.0, 0.0, 0.0)
    return (w / n, x / n, y / n, z / n)


@njit(cache=True)
def from_matrix_s(r00, r01, r02, r10, r11, r12, r20, r21, r22):
    """Unit quaternion (w ≥ 0) of a rotation matrix, by Shepperd's stable branch choice."""
    tr = r00 + r11 + r22
    if tr > r00 and tr > r11 and tr > r22:
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(max(1.0 + r00 - r11 - r22, 0.0))
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 > r22:
        s = 2.0 * math.sqrt(max(1.0 + r11 - r00 - r22, 0.0))
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 + r22 - r00 - r11, 0.0))
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    return normalize_s(w, x, y, z)


# ---------------------------------------------------------------------------------------------------------
# Array loops over the kernels.


@njit(cache=True)
def _mul_rows(a, b, out):
    for i in range(out.shape[0]):
        ia = i if a.shape[0] > 1 else 0
        ib = i if b.shape[0] > 1 else 0
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = mul_s(
            a[ia, 0], a[ia, 1], a[ia, 2], a[ia, 3], b[ib, 0], b[ib, 1], b[ib, 2], b[ib, 3]
        )


@njit(cache=True)
def _rotate_rows(q, v, out, inverse):
    for i in range(out.shape[0]):
        iq = i if q.shape[0] > 1 else 0
        iv = i if v.shape[0] > 1 else 0
        s = -1.0 if inverse else 1.0
        out[i, 0], out[i, 1], out[i, 2] = rotate_s(
            q[iq, 0], s * q[iq, 1], s * q[iq, 2], s * q[iq, 3], v[iv, 0], v[iv, 1], v[iv, 2]
        )


@njit(cache=True)
def _exp_rows(r, out):
    for i in range(out.shape[0]):
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = exp_s(r[i, 0], r[i, 1], r[i, 2])


@njit(cache=True)
def _from_matrix_rows(m, out):
    for i in range(out.shape[0]):
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = from_matrix_s(
            m[i, 0, 0], m[i, 0, 1], m[i, 0, 2], m[i, 1, 0], m[i, 1, 1], m[i, 1, 2],
            m[i, 2, 0], m[i, 2, 1], m[i, 2, 2],
        )


def _rows(a: npt.ArrayLike, width: int) -> tuple[FloatArray, bool]:
    arr = np.asarray(a, dtype=np.float64)
    single = arr.ndim == 1
    arr = np.ascontiguousarray(arr.reshape(-1, width))
    return arr, single


def _pair(a: npt.ArrayLike, wa: int, b: npt.ArrayLike, wb: int) -> tuple[FloatArray, FloatArray, int, bool]:
    ra, sa = _rows(a, wa)
    rb, sb = _rows(b, wb)
    n = max(ra.shape[0], rb.shape[0])
    if ra.shape[0] not in (1, n) or rb.shape[0] not in (1, n):
        raise ValueError(f"cannot pair {ra.shape[0]} and {rb.shape[0]} rows")
    return ra, rb, n, sa and sb


def multiply(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Hamilton product a ⊗ b of quaternions (4,) or (N, 4); a single one pairs with every row."""
    ra, rb, n, single = _pair(a, 4, b, 4)
    out = np.empty((n, 4))
    _mul_rows(ra, rb, out)
    return out[0] if single else out


def conjugate(q: npt.ArrayLike) -> FloatArray:
    """q* = [w, −x, −y, −z] (the inverse of a unit quaternion)."""
    out = np.array(q, dtype=np.float64, copy=True)
    out[..., 1:] *= -1.0
    return out


def rotate(q: npt.ArrayLike, v: npt.ArrayLike) -> FloatArray:
    """R(q) v: sensor-frame vectors into the earth frame."""
    rq, rv, n, single = _pair(q, 4, v, 3)
    out = np.empty((n, 3))
    _rotate_rows(rq, rv, out, False)
    return out[0] if single else out


def rotate_inverse(q: npt.ArrayLike, v: npt.ArrayLike) -> FloatArray:
    """R(q)ᵀ v: earth-frame vectors into the sensor frame."""
    rq, rv, n, single = _pair(q, 4, v, 3)
    out = np.empty((n, 3))
    _rotate_rows(rq, rv, out, True)
    return out[0] if single else out


def from_rotvec(r: npt.ArrayLike) -> FloatArray:
    """Unit quaternion of rotation vectors (axis · angle in rad)."""
    rr, single = _rows(r, 3)
    out = np.empty((rr.shape[0], 4))
    _exp_rows(rr, out)
    return out[0] if single else out


def to_rotvec(q: npt.ArrayLike) -> FloatArray:
    """Rotation vector (axis · angle, angle in [0, π]) of unit quaternions."""
    qq = normalize(q)
    qq = np.where(qq[..., :1] < 0, -qq, qq)
    vec = qq[..., 1:]
    s = np.linalg.norm(vec, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, qq[..., :1])
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-300), 2.0)
    return vec * scale


def from_matrix(m: npt.ArrayLike) -> FloatArray:
    """Unit quaternions (w ≥ 0) of rotation matrices (3, 3) or (N, 3, 3)."""
    arr = np.asarray(m, dtype=np.float64)
    single = arr.ndim == 2
    arr = np.ascontiguousarray(arr.reshape(-1, 3, 3))
    out = np.empty((arr.shape[0], 4))
    _from_matrix_rows(arr, out)
    return out[0] if single else out


def to_matrix(q: npt.ArrayLike) -> FloatArray:
    """Rotation matrices R(q) (sensor → earth) of unit quaternions."""
    qq, single = _rows(q, 4)
    n = qq.shape[0]
    cols = [rotate(qq, np.broadcast_to(e, (n, 3))) for e in np.eye(3)]
    out = np.stack(cols, axis=-1)
    return out[0] if single else out


def normalize(q: npt.ArrayLike) -> FloatArray:
    """q/‖q‖ along the last axis."""
    arr = np.asarray(q, dtype=np.float64)
    return arr / np.linalg.norm(arr, axis=-1, keepdims=True)


def canonical(q: npt.ArrayLike) -> FloatArray:
    """The same rotation with w ≥ 0 (for display and export; the filter never needs it)."""
    arr = np.array(q, dtype=np.float64, copy=True)
    return np.where(arr[..., :1] < 0, -arr, arr)


def angle_between(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Rotation angle (rad) between orientations, 2·acos|⟨a, b⟩|, insensitive to the sign of q."""
    dot = np.abs(np.sum(normalize(a) * normalize(b), axis=-1))
    return 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))


def twist_z(q: npt.ArrayLike) -> FloatArray:
    """The angle (rad, in (−π, π]) of the part of q that turns about the vertical z (its twist in the
    swing-twist split): the heading a rotation applies, whatever it also tilts."""
    qq, single = _rows(q, 4)
    a = 2.0 * np.arctan2(qq[:, 3], qq[:, 0])
    out = np.arctan2(np.sin(a), np.cos(a))
    return out[0] if single else out


def from_euler_zyx(yaw: npt.ArrayLike, pitch: npt.ArrayLike, roll: npt.ArrayLike) -> FloatArray:
    """q = Rz(yaw) ⊗ Ry(pitch) ⊗ Rx(roll), angles in rad (intrinsic z-y′-x″, aerospace order)."""
    yaw, pitch, roll = np.broadcast_arrays(
        np.asarray(yaw, float), np.asarray(pitch, float), np.asarray(roll, float)
    )
    z = np.zeros_like(yaw)
    qz = from_rotvec(np.stack([z, z, yaw], axis=-1))
    qy = from_rotvec(np.stack([z, pitch, z], axis=-1))
    qx = from_rotvec(np.stack([roll, z, z], axis=-1))
    return multiply(multiply(qz, qy), qx)


def to_euler_zyx(q: npt.ArrayLike) -> FloatArray:
    """(yaw, pitch, roll) in rad of q = Rz ⊗ Ry ⊗ Rx; the inverse of :func:`from_euler_zyx`."""
    w, x, y, z = np.moveaxis(normalize(q), -1, 0)
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    return np.stack([yaw, pitch, roll], axis=-1)


def to_euler(q: npt.ArrayLike, seq: str, degrees: bool = False) -> FloatArray:
    """Euler angles (..., 3) of quaternions (4,) or (N, 4) in the sequence ``seq``, scipy's spelling:
    upper case intrinsic (``"YXY"`` = Y-X′-Y″, ``"ZXY"``, ``"XZY"``), lower case extrinsic.

    Angles as scipy returns them (first and third in (−180°, 180°], the middle in [−90°, 90°] for
    three distinct axes and [0°, 180°] for a repeated one). At the gimbal lock the third angle is set
    to zero without a warning: the rotation is still exact, and callers flag the lock themselves."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # scipy's "Gimbal lock detected"
        return Rotation.from_quat(np.asarray(q, dtype=np.float64), scalar_first=True).as_euler(
            seq, degrees=degrees)


def from_euler(seq: str, angles: npt.ArrayLike, degrees: bool = False) -> FloatArray:
    """Quaternions (w ≥ 0) of Euler angles (3,) or (N, 3) in the sequence ``seq`` (as :func:`to_euler`):
    for ``"ZXY"``, q = R_Z(a₀) ⊗ R_X(a₁) ⊗ R_Y(a₂)."""
    q = Rotation.from_euler(seq, np.asarray(angles, dtype=np.float64), degrees=degrees)
    return canonical(q.as_quat(scalar_first=True))


def slerp_series(ts: npt.ArrayLike, q: npt.ArrayLike, t: npt.ArrayLike) -> FloatArray:
    """Orientations (M, 4) at times ``t`` (M,) of a series ``q`` (N, 4) sampled at increasing times
    ``ts`` (N,): slerp between the two samples around each time, along the shorter arc whatever the
    samples' signs; the sample itself at a sample time (the last one to rounding, and with the sign of
    its predecessor's hemisphere), held at the first or last sample outside ``ts``."""
    ts = np.asarray(ts, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    if ts.size == 1:
        return np.repeat(q, t.size, axis=0)
    i = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, ts.size - 2)
    span = ts[i + 1] - ts[i]
    u = np.clip(np.divide(t - ts[i], span, out=np.zeros_like(t), where=span > 0), 0.0, 1.0)
    step = to_rotvec(multiply(conjugate(q[i]), q[i + 1]))
    return multiply(q[i], from_rotvec(u[:, None] * step))


def mean(q: npt.ArrayLike) -> FloatArray:
    """Average orientation (4,), w ≥ 0, of quaternions (N, 4), e.g. a still window: the principal
    eigenvector of Σ q qᵀ, so insensitive to the sign of each q."""
    arr = np.atleast_2d(np.asarray(q, dtype=np.float64))
    w, v = np.linalg.eigh(arr.T @ arr)
    return canonical(v[:, np.argmax(w)])


def between_vectors(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """The shortest rotation taking the direction of ``a`` onto that of ``b`` (vectors (3,) or (N, 3),
    any non-zero length): ``rotate(q, a/‖a‖) = b/‖b‖``; half a turn about an axis orthogonal to ``a``
    when they are opposite."""
    ra, rb, n, single = _pair(a, 3, b, 3)
    ua = np.broadcast_to(ra / np.linalg.norm(ra, axis=1, keepdims=True), (n, 3))
    ub = np.broadcast_to(rb / np.linalg.norm(rb, axis=1, keepdims=True), (n, 3))
    c = np.sum(ua * ub, axis=1)
    out = np.column_stack([1.0 + c, np.cross(ua, ub)])  # [1 + a·b, a × b]
    opposite = c < -1.0 + 1e-9
    if np.any(opposite):
        uo = ua[opposite]
        other = np.where(np.abs(uo[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        out[opposite] = np.column_stack([np.zeros(uo.shape[0]), np.cross(uo, other)])
    out = normalize(out)
    return out[0] if single else out
