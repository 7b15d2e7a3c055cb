"""Lever arms from the joint centre's acceleration: both sensors feel the same acceleration there, so its
magnitude, which no orientation changes, fixes where the centre is in each sensor's frame (Seel, Schauer and
Raisch 2012).

The fit is numba-compiled (plain loops over floats, as the filter kernel): it runs between samples on the
pipeline thread and, over a recording, every few seconds of it."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
from numba import njit

from agof_viz.joints.params import LEVER_MAX

FloatArray = npt.NDArray[np.float64]


def angular_acceleration(t: FloatArray, gyr: FloatArray) -> FloatArray:
    """ω̇ (rad/s²) by the backward difference, causal: row k from rows k − 1 and k (row 0: 0)."""
    dw = np.zeros_like(gyr)
    dt = np.diff(t)
    dw[1:] = np.diff(gyr, axis=0) / np.where(dt > 0, dt, np.inf)[:, None]
    return dw


@njit(cache=True)
def rate_matrix(w: FloatArray, dw: FloatArray) -> FloatArray:
    """(3, 3) K with K r = ω × (ω × r) + ω̇ × r: the rotational part of a point's acceleration
    ([ω]×² + [ω̇]×), for one sample."""
    k = np.empty((3, 3))
    x, y, z = w[0], w[1], w[2]
    dx, dy, dz = dw[0], dw[1], dw[2]
    k[0, 0] = -(y * y + z * z)
    k[1, 1] = -(x * x + z * z)
    k[2, 2] = -(x * x + y * y)
    k[0, 1] = x * y - dz
    k[1, 0] = x * y + dz
    k[0, 2] = x * z + dy
    k[2, 0] = x * z - dy
    k[1, 2] = y * z - dx
    k[2, 1] = y * z + dx
    return k


@njit(cache=True)
def _gamma(w: FloatArray, dw: FloatArray) -> FloatArray:
    """(N, 3, 3) :func:`rate_matrix` of every sample."""
    n = w.shape[0]
    k = np.empty((n, 3, 3))
    for i in range(n):
        k[i] = rate_matrix(w[i], dw[i])
    return k


@njit(cache=True)
def _residuals(acc1, k1, acc2, k2, x, e, jac):
    """Each row's ‖a₁ + K₁ r₁‖ − ‖s a₂ + K₂ r₂‖ at ``x`` = (r₁, r₂, s) into ``e`` and its derivatives into
    ``jac`` (rows where a norm vanishes left out); returns how many rows were written."""
    m = 0
    g1, g2 = np.empty(3), np.empty(3)
    for i in range(acc1.shape[0]):  # written out: numba's @ on 3-vectors calls BLAS, ~1 µs a product
        for r in range(3):
            g1[r] = acc1[i, r] + k1[i, r, 0] * x[0] + k1[i, r, 1] * x[1] + k1[i, r, 2] * x[2]
            g2[r] = x[6] * acc2[i, r] + k2[i, r, 0] * x[3] + k2[i, r, 1] * x[4] + k2[i, r, 2] * x[5]
        n1 = math.sqrt(g1[0] * g1[0] + g1[1] * g1[1] + g1[2] * g1[2])
        n2 = math.sqrt(g2[0] * g2[0] + g2[1] * g2[1] + g2[2] * g2[2])
        if not (n1 > 1e-6 and n2 > 1e-6):
            continue
        e[m] = n1 - n2
        for c in range(3):  # d‖g‖/dr = (g/‖g‖)ᵀ K
            jac[m, c] = (g1[0] * k1[i, 0, c] + g1[1] * k1[i, 1, c] + g1[2] * k1[i, 2, c]) / n1
            jac[m, 3 + c] = -(g2[0] * k2[i, 0, c] + g2[1] * k2[i, 1, c] + g2[2] * k2[i, 2, c]) / n2
        jac[m, 6] = -(g2[0] * acc2[i, 0] + g2[1] * acc2[i, 1] + g2[2] * acc2[i, 2]) / n2
        m += 1
    return m


@njit(cache=True)
def _gauss_newton(acc1, k1, acc2, k2, x, iterations, free1, free2):
    """The iterations of :func:`fit_levers` from ``x`` = (r₁, r₂, s) (changed in place; a lever not
    ``free`` is held); False when the normal matrix is singular (the motion does not determine them)."""
    n = acc1.shape[0]
    jac = np.empty((n, 7))
    e = np.empty(n)
    for _ in range(iterations):
        m = _residuals(acc1, k1, acc2, k2, x, e, jac)
        if m == 0:
            return False
        scale = 1.4826 * np.median(np.abs(e[:m])) + 1e-9
        a = np.zeros((7, 7))
        b = np.zeros(7)
        for i in range(m):
            w = min(1.0, 1.5 * scale / max(abs(e[i]), 1e-12))  # Huber
            for r in range(7):
                b[r] -= jac[i, r] * w * e[i]
                for c in range(r, 7):
                    a[r, c] += jac[i, r] * w * jac[i, c]
        for r in range(7):
            for c in range(r):
                a[r, c] = a[c, r]
        if not np.all(np.isfinite(a)):
            return False
        held = 0.0  # a held lever: its rows and columns out, its diagonal at the others' scale
        for r in range(6):
            if (free1 if r < 3 else free2):
                held = max(held, a[r, r])
        for r in range(6):
            if not (free1 if r < 3 else free2):
                a[r, :] = 0.0
                a[:, r] = 0.0
                a[r, r] = held if held > 0.0 else 1.0
                b[r] = 0.0
        ev = np.linalg.eigvalsh(a)  # a is symmetric: its condition number is its eigenvalues' ratio
        if not ev[0] > 0.0 or ev[6] > 1e8 * ev[0]:
            return False
        step = np.linalg.solve(a, b)
        x += step
        if math.sqrt(np.sum(step * step)) < 1e-4:
            break
    return True


@njit(cache=True)
def median_period(t: FloatArray) -> float:
    """s: the median step of the times ``t`` (NaN for fewer than two, or with a NaN among them, as
    numpy's)."""
    if t.shape[0] < 2:
        return math.nan
    d = t[1:] - t[:-1]
    if not np.all(np.isfinite(d)):
        return math.nan if np.any(np.isnan(d)) else float(np.median(d))
    return np.median(d)


@njit(cache=True)
def lever_rows(rows):
    """From a fit window's rows (t, w1, w2, a1, a2, ω̇1, ω̇2, …): a₁, ω₁, ω̇₁, a₂, ω₂, ω̇₂ on the rows that
    are finite and moving (‖ω₁‖ + ‖ω₂‖ > 0.3 rad/s), and the seconds of motion they stand for (−1 with
    fewer than two finite rows)."""
    n = rows.shape[0]
    finite = np.zeros(n, dtype=np.bool_)
    moving = np.zeros(n, dtype=np.bool_)
    t = np.empty(n)
    m = 0
    for i in range(n):
        finite[i] = np.all(np.isfinite(rows[i, 1:17]))
        if finite[i]:
            t[m] = rows[i, 0]
            m += 1
            n1 = math.sqrt(rows[i, 1] ** 2 + rows[i, 2] ** 2 + rows[i, 3] ** 2)
            n2 = math.sqrt(rows[i, 4] ** 2 + rows[i, 5] ** 2 + rows[i, 6] ** 2)
            moving[i] = n1 + n2 > 0.3
    k = int(np.sum(moving))
    acc1, acc2, w1, w2, dw1, dw2 = (np.empty((k, 3)), np.empty((k, 3)), np.empty((k, 3)), np.empty((k, 3)),
                                    np.empty((k, 3)), np.empty((k, 3)))
    j = 0
    for i in range(n):
        if moving[i]:
            w1[j], w2[j] = rows[i, 1:4], rows[i, 4:7]
            acc1[j], acc2[j] = rows[i, 7:10], rows[i, 10:13]
            dw1[j], dw2[j] = rows[i, 13:16], rows[i, 16:19]
            j += 1
    motion = k * median_period(t[:m]) if m >= 2 else -1.0
    return acc1, w1, dw1, acc2, w2, dw2, motion


@njit(cache=True)
def _lever_covariance(acc1, k1, acc2, k2, x, free1, free2, rows_per_independent):
    """(2, 3, 3) in m²: each lever arm's covariance, from the fit ``x`` = (r₁, r₂, s)'s curvature and its
    residuals' robust scale (a held lever's, or with too few rows: ``LEVER_MAX`` per axis)."""
    n = acc1.shape[0]
    jac = np.empty((n, 7))
    e = np.empty(n)
    m = _residuals(acc1, k1, acc2, k2, x, e, jac)
    a = jac[:m].T @ jac[:m]
    out = np.zeros((2, 3, 3))
    for lever in range(2):
        for j in range(3):
            out[lever, j, j] = LEVER_MAX**2
    if m < 12:
        return out
    scale = 1.4826 * np.median(np.abs(e[:m]))
    free = np.array([free1, free1, free1, free2, free2, free2, True])
    idx = np.where(free)[0]
    sub = np.empty((idx.size, idx.size))
    for r in range(idx.size):
        for c in range(idx.size):
            sub[r, c] = a[idx[r], idx[c]]
    ev = np.linalg.eigvalsh(sub)
    if not ev[0] > 0.0:
        return out
    cov = np.linalg.inv(sub) * scale**2 * max(1.0, rows_per_independent)
    k = 0
    for lever in range(2):
        if free1 if lever == 0 else free2:
            out[lever] = cov[k:k + 3, k:k + 3]
            k += 3
    return out


def lever_covariance(acc1: FloatArray, k1: FloatArray, acc2: FloatArray, k2: FloatArray, fit: LeverFit,
                     free: tuple[bool, bool], rows_per_independent: float) -> FloatArray:
    """(2, 3, 3) in m²: the covariance of the lever arms ``fit`` fitted on these rows
    (``rows_per_independent``: rows closer than the errors' correlation time count as one): the
    joint-centre accelerations computed with them are that much less certain, which the heading
    measurements made of them must say."""
    x = np.append(fit.levers, fit.scale)
    args = (np.ascontiguousarray(v, dtype=np.float64) for v in (acc1, k1, acc2, k2, x))
    return _lever_covariance(*args, free[0], free[1], float(rows_per_independent))


class LeverFit(NamedTuple):
    """The lever arms (r₁, r₂), (6,) in m, and ``scale``: what sensor 2's accelerometer readings are
    multiplied by to read as sensor 1's (boards' scale errors differ by a few per cent: 0.45 m/s² of
    gravity at 4.6 %, which lever arms alone would absorb, tens of centimetres off)."""

    levers: FloatArray
    scale: float


SCALE_MAX = 0.15
"""The largest difference between the two accelerometers' scales a fit may find (beyond: not a scale)."""


def fit_levers(acc1: FloatArray, k1: FloatArray, acc2: FloatArray, k2: FloatArray,
               start: LeverFit | None = None, iterations: int = 15,
               free: tuple[bool, bool] = (True, True)) -> LeverFit | None:
    """Lever arms (r₁, r₂) and the accelerometers' scale ratio s that make ‖a₁ + K₁ r₁‖ = ‖s a₂ + K₂ r₂‖
    on every sample (Seel 2012, with the scale), by Gauss-Newton with a robust (Huber) weight; None when
    the motion does not determine them (too little rotation) or the answer is no segment's (longer than
    ``LEVER_MAX``). A lever not ``free`` (its sensor hardly turned: only the gyros' noise would fit it) is
    held at ``start`` (0 without one): it hardly enters the centre's acceleration either."""
    x = np.zeros(7)
    x[6] = 1.0
    if start is not None:
        x[:6], x[6] = start.levers, start.scale
    args = (np.ascontiguousarray(v, dtype=np.float64) for v in (acc1, k1, acc2, k2))
    if not _gauss_newton(*args, x, iterations, free[0], free[1]):
        return None
    if not np.all(np.isfinite(x)) or np.linalg.norm(x[:3]) > LEVER_MAX or np.linalg.norm(x[3:6]) > LEVER_MAX \
            or abs(x[6] - 1.0) > SCALE_MAX:
        return None
    return LeverFit(x[:6].copy(), float(x[6]))
