"""The kernel's small linear algebra, in plain floats: the printed ½-form of eq. 11 and its Jacobian (eq. 13),
the solvers of the normal equations (LU with pivoting, a Jacobi pseudo-inverse) and the initial attitudes
from gravity (tilt) and gravity plus field (TRIAD). They read no module constants."""

from __future__ import annotations

import math

from numba import njit

from agof_viz.filters.jit import KERNEL
from agof_viz.quaternion import exp_s, from_matrix_s, mul_s


@njit(**KERNEL)
def cross(ax, ay, az, bx, by, bz):
    return (ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx)


@njit(**KERNEL)
def half_form(q0, qx, qy, qz, dx, dy, dz):
    """The printed expansion of q* ⊗ d ⊗ q (eq. 11 rows, '½-form'), equal to R(q)ᵀd on ‖q‖ = 1 (E1)."""
    return (
        2 * dx * (0.5 - qy * qy - qz * qz) + 2 * dy * (q0 * qz + qx * qy) + 2 * dz * (qx * qz - q0 * qy),
        2 * dx * (qx * qy - q0 * qz) + 2 * dy * (0.5 - qx * qx - qz * qz) + 2 * dz * (q0 * qx + qy * qz),
        2 * dx * (q0 * qy + qx * qz) + 2 * dy * (qy * qz - q0 * qx) + 2 * dz * (0.5 - qx * qx - qy * qy),
    )


@njit(**KERNEL)
def half_form_jacobian(q0, qx, qy, qz, dx, dy, dz, homogeneous, out, row):
    """3×4 Jacobian of :func:`half_form` w.r.t. q into ``out[row:row+3]`` (eq. 13 corrected, E2–E5).

    With ``homogeneous`` the constant ½ is written as ½‖q‖², which adds 2 d qᵀ (docs/filter.md §2.3)."""
    out[row, 0] = 2 * dy * qz - 2 * dz * qy
    out[row, 1] = 2 * dy * qy + 2 * dz * qz
    out[row, 2] = -4 * dx * qy + 2 * dy * qx - 2 * dz * q0
    out[row, 3] = -4 * dx * qz + 2 * dy * q0 + 2 * dz * qx
    out[row + 1, 0] = -2 * dx * qz + 2 * dz * qx
    out[row + 1, 1] = 2 * dx * qy - 4 * dy * qx + 2 * dz * q0
    out[row + 1, 2] = 2 * dx * qx + 2 * dz * qz
    out[row + 1, 3] = -2 * dx * q0 - 4 * dy * qz + 2 * dz * qy
    out[row + 2, 0] = 2 * dx * qy - 2 * dy * qx
    out[row + 2, 1] = 2 * dx * qz - 2 * dy * q0 - 4 * dz * qx
    out[row + 2, 2] = 2 * dx * q0 + 2 * dy * qz - 4 * dz * qy
    out[row + 2, 3] = 2 * dx * qx + 2 * dy * qy
    if homogeneous:
        d = (dx, dy, dz)
        q = (q0, qx, qy, qz)
        for i in range(3):
            for j in range(4):
                out[row + i, j] += 2.0 * d[i] * q[j]


@njit(**KERNEL)
def sym_pinv_solve(a, b, n, rcond, v, x):
    """x = A⁺ b for symmetric A (n×n, overwritten) by cyclic Jacobi; eigenvalues below rcond·λ_max
    are dropped. ``v`` is n×n workspace."""
    for i in range(n):
        for j in range(n):
            v[i, j] = 1.0 if i == j else 0.0
    for _sweep in range(30):
        off = 0.0
        scale = 0.0
        for i in range(n):
            scale += a[i, i] * a[i, i]
            for j in range(i + 1, n):
                off += a[i, j] * a[i, j]
        if off <= 1e-30 * scale or off == 0.0:
            break
        for p in range(n - 1):
            for r in range(p + 1, n):
                if a[p, r] == 0.0:
                    continue
                theta = (a[r, r] - a[p, p]) / (2.0 * a[p, r])
                t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(n):
                    akp, akr = a[k, p], a[k, r]
                    a[k, p] = c * akp - s * akr
                    a[k, r] = s * akp + c * akr
                for k in range(n):
                    apk, ark = a[p, k], a[r, k]
                    a[p, k] = c * apk - s * ark
                    a[r, k] = s * apk + c * ark
                for k in range(n):
                    vkp, vkr = v[k, p], v[k, r]
                    v[k, p] = c * vkp - s * vkr
                    v[k, r] = s * vkp + c * vkr
    lam_max = 0.0
    for i in range(n):
        lam_max = max(lam_max, abs(a[i, i]))
    for i in range(n):
        x[i] = 0.0
    if lam_max == 0.0:
        return
    for k in range(n):
        lam = a[k, k]
        if abs(lam) <= rcond * lam_max:
            continue
        proj = 0.0
        for i in range(n):
            proj += v[i, k] * b[i]
        proj /= lam
        for i in range(n):
            x[i] += proj * v[i, k]


@njit(**KERNEL)
def lu_solve(a, b, n, x):
    """x = A⁻¹ b by Gaussian elimination with partial pivoting (A, b overwritten). Returns False when A
    is singular to working precision, as ``np.linalg.inv`` would raise."""
    scale = 0.0
    for i in range(n):
        for j in range(n):
            scale = max(scale, abs(a[i, j]))
    if scale == 0.0:
        return False
    for col in range(n):
        piv = col
        for r in range(col + 1, n):
            if abs(a[r, col]) > abs(a[piv, col]):
                piv = r
        if abs(a[piv, col]) <= 1e-15 * scale:
            return False
        if piv != col:
            for k in range(n):
                a[col, k], a[piv, k] = a[piv, k], a[col, k]
            b[col], b[piv] = b[piv], b[col]
        for r in range(col + 1, n):
            f = a[r, col] / a[col, col]
            for k in range(col, n):
                a[r, k] -= f * a[col, k]
            b[r] -= f * b[col]
    for i in range(n - 1, -1, -1):
        acc = b[i]
        for k in range(i + 1, n):
            acc -= a[i, k] * x[k]
        x[i] = acc / a[i, i]
    return True


@njit(**KERNEL)
def tilt_quat(ax, ay, az):
    """Orientation with yaw 0 whose predicted gravity is a (roll = atan2(a_y, a_z), docs/filter.md §2.0)."""
    roll = math.atan2(ay, az)
    pitch = math.atan2(-ax, math.sqrt(ay * ay + az * az))
    qy = exp_s(0.0, pitch, 0.0)
    qx = exp_s(roll, 0.0, 0.0)
    return mul_s(qy[0], qy[1], qy[2], qy[3], qx[0], qx[1], qx[2], qx[3])


@njit(**KERNEL)
def triad_quat(ax, ay, az, mx, my, mz):
    """ENU orientation from gravity and field (TRIAD): up from a, east = m × up, north = up × east."""
    an = math.sqrt(ax * ax + ay * ay + az * az)
    ux, uy, uz = ax / an, ay / an, az / an
    ex, ey, ez = cross(mx, my, mz, ux, uy, uz)
    en = math.sqrt(ex * ex + ey * ey + ez * ez)
    mn = math.sqrt(mx * mx + my * my + mz * mz)
    if not (en > 1e-3 * mn):  # field parallel to gravity: no heading information
        return tilt_quat(ax, ay, az)
    ex, ey, ez = ex / en, ey / en, ez / en
    nx, ny, nz = cross(ux, uy, uz, ex, ey, ez)
    # rows of R (sensor → earth) are the earth axes written in the sensor frame
    return from_matrix_s(ex, ey, ez, nx, ny, nz, ux, uy, uz)
