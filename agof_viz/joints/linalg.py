"""Small vectors, 3 × 3 matrices and quaternions for the joint kernel, in plain loops: numba's @ on 3 × 3
arrays calls BLAS (~0.7 µs a product, against ~30 ns here), and building arrays from nested lists allocates
twice. numba's cache follows each file: a change here is recompiled into the kernel only once kernel.py
changes too (touch it)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from agof_viz.quaternion import exp_s, mul_s


@njit(cache=True)
def _mv(a, v):
    """a v."""
    out = np.empty(a.shape[0])
    for i in range(a.shape[0]):
        acc = 0.0
        for k in range(a.shape[1]):
            acc += a[i, k] * v[k]
        out[i] = acc
    return out


@njit(cache=True)
def _sandwich(a, c):
    """a c aᵀ (a covariance c carried through a)."""
    n, m = a.shape[0], a.shape[1]
    ac = np.empty(m)
    out = np.empty((n, n))
    for i in range(n):
        for l_ in range(m):
            acc = 0.0
            for k in range(m):
                acc += a[i, k] * c[k, l_]
            ac[l_] = acc
        for j in range(n):
            acc = 0.0
            for l_ in range(m):
                acc += ac[l_] * a[j, l_]
            out[i, j] = acc
    return out


@njit(cache=True)
def _vmv(u, a, v):
    """uᵀ a v."""
    acc = 0.0
    for i in range(a.shape[0]):
        for k in range(a.shape[1]):
            acc += u[i] * a[i, k] * v[k]
    return acc


@njit(cache=True)
def _finite(v):
    """Every element of the vector ``v`` is finite (np.all(np.isfinite(v)) without its temporary)."""
    for x in v:
        if not math.isfinite(x):
            return False
    return True


@njit(cache=True)
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True)
def _unit4(q):
    return q / math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)


@njit(cache=True)
def _mat(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    m = np.empty((3, 3))
    m[0, 0], m[0, 1], m[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    m[1, 0], m[1, 1], m[1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    m[2, 0], m[2, 1], m[2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    return m


@njit(cache=True)
def _qmul(a, b):
    out = np.empty(4)
    out[0], out[1], out[2], out[3] = mul_s(a[0], a[1], a[2], a[3], b[0], b[1], b[2], b[3])
    return out


@njit(cache=True)
def _qexp(v):
    out = np.empty(4)
    out[0], out[1], out[2], out[3] = exp_s(v[0], v[1], v[2])
    return out


@njit(cache=True)
def _cross(a, b):
    out = np.empty(3)
    out[0], out[1], out[2] = a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]
    return out


@njit(cache=True)
def _inv(a):
    """The inverse of a 1×1 or 3×3 matrix in closed form (numba's LAPACK path compiles slowly)."""
    if a.shape[0] == 1:
        return 1.0 / a
    out = np.empty((3, 3))
    out[0, 0] = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    out[0, 1] = a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]
    out[0, 2] = a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]
    out[1, 0] = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    out[1, 1] = a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]
    out[1, 2] = a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]
    out[2, 0] = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    out[2, 1] = a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]
    out[2, 2] = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    return out / (a[0, 0] * out[0, 0] + a[0, 1] * out[1, 0] + a[0, 2] * out[2, 0])


@njit(cache=True)
def _neg_skew(v):
    """−[u]×, the Jacobian of every vector measurement of the relative filter: with u = R(rel) v, a small
    turn δθ of rel moves it to R(exp(δθ) rel) v ≈ u + δθ × u = u − [u]× δθ."""
    m = np.empty((3, 3))
    m[0, 0], m[0, 1], m[0, 2] = 0.0, v[2], -v[1]
    m[1, 0], m[1, 1], m[1, 2] = -v[2], 0.0, v[0]
    m[2, 0], m[2, 1], m[2, 2] = v[1], -v[0], 0.0
    return m


@njit(cache=True)
def _wrap(a):
    """``a`` (rad) into [−π, π): arithmetic, not atan2(sin, cos) (three transcendentals a grid bin)."""
    return a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))
