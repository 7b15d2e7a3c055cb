"""A hinge's axis in both sensor frames from the two gyros alone, without the relative orientation
(Seel, Schauer and Raisch 2012: a hinge turns both segments alike about every axis but its own, so
‖ω₁ × j₁‖ = ‖ω₂ × j₂‖ at every instant), and what it tells of the relative heading.

Why apart from :func:`~agof_viz.joints.axes.fit_axes`: that fit reads the axis off the relative rate, which
needs the relative orientation — while the heading is not known, an axis fitted on the acquisition's rows
carries its error back to the heading. This one needs neither, so once both axes are known each sample's
own orientations place the axis in both earth frames, and the turn between its two horizontal parts is
the relative heading (:func:`axis_heading`), whenever the axis is not vertical. Its sign in each frame is
arbitrary: the axis's vertical part, the same in both frames, chooses the pair's signs
(:func:`resolve_signs`); an axis that stays horizontal leaves the heading known only up to a half turn."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from numba import njit

FloatArray = npt.NDArray[np.float64]

HINGE_MOVING = 0.2
"""rad/s: rows where either rate is above this enter the fit (a still pair fits any axes)."""
RATE_FLOOR = 0.2
"""rad/s: added to the rows' rates where they divide the residual (still rows)."""
HINGE_MIN_ROWS = 60
"""Rows of motion a fit needs."""
HINGE_ITERATIONS = 20
"""Levenberg-Marquardt iterations per start."""
HINGE_STARTS = 4
"""Cold starts per axis (spread over a half sphere: an axis and its opposite fit alike)."""
HINGE_SIGMA_MAX = math.radians(5.0)
"""rad: axes less certain than this (per axis, from the fit's curvature and its residual) are not used: the
motion did not tell them (a sensor that turned only about the hinge, or not at all)."""
HINGE_RESIDUAL = 0.15
"""The fit's RMS residual as a share of the RMS rate above which the rows are no hinge's."""
HINGE_TURNED = 0.2
"""rad/s: the RMS rate about the hinge (the difference of both segments' rates along their axes) the rows
must show: two segments that turn as one fit any axis pair the relative orientation maps onto each other —
the common rotation axis exactly, whatever the hinge — so without the hinge turning the fit tells nothing."""
AMBIGUOUS = 2.0
"""Fits within this factor of the best cost are as good …"""
APART = math.radians(10.0)
"""… and if one of them puts an axis this far from the best fit's, the axes are ambiguous."""
CORRELATION_ROWS = 0.2
"""s over which a fit's residuals stay correlated (a gyro's noise is white, its lag and bias error are not):
the axes' variance counts one independent row per this long."""
VERTICAL_TOL = math.sin(math.radians(8.0))
"""The axis's vertical part must agree between the two earth frames to this (RMS over the rows) with one
choice of signs, or the fitted axes are not the hinge's."""
SIGN_MARGIN = math.sin(math.radians(12.0))
"""… and disagree by at least this with the other choice for the choice to count (else a half-turn
ambiguity: the axis lay near the horizontal throughout)."""


@njit(cache=True)
def _unit_sph(phi, theta):
    c = math.cos(phi)
    return np.array([c * math.cos(theta), c * math.sin(theta), math.sin(phi)])


@njit(cache=True)
def _residuals(x, w1, w2, f, jac):
    """Per row (‖ω₁ × j₁‖² − ‖ω₂ × j₂‖²) / (‖ω₁‖ + ‖ω₂‖ + ``RATE_FLOOR``) into ``f`` and its derivatives by
    the spherical angles x (φ₁, θ₁, φ₂, θ₂) into ``jac``; returns the cost ½ Σ f². Squared norms, not
    norms: a gyro's noise adds 2σ² to each squared norm alike, so it cancels (a norm's rectified noise
    does not, and tilts the axis of a sensor that hardly turns); smooth where the rate lies along an axis.
    The divisor makes each row's residual a rate again, so that fast rows do not outweigh the rest."""
    cost = 0.0
    for k in range(2):
        phi, theta = x[2 * k], x[2 * k + 1]
        j = _unit_sph(phi, theta)
        dphi = np.array([-math.sin(phi) * math.cos(theta), -math.sin(phi) * math.sin(theta), math.cos(phi)])
        dtheta = np.array([-math.cos(phi) * math.sin(theta), math.cos(phi) * math.cos(theta), 0.0])
        w = w1 if k == 0 else w2
        sign = 1.0 if k == 0 else -1.0
        for i in range(w.shape[0]):
            wx, wy, wz = w[i, 0], w[i, 1], w[i, 2]
            scale = 1.0 / (math.sqrt(w1[i, 0] ** 2 + w1[i, 1] ** 2 + w1[i, 2] ** 2)
                           + math.sqrt(w2[i, 0] ** 2 + w2[i, 1] ** 2 + w2[i, 2] ** 2) + RATE_FLOOR)
            ww = wx * wx + wy * wy + wz * wz
            wj = wx * j[0] + wy * j[1] + wz * j[2]
            sq = ww - wj * wj  # ‖ω × j‖² for a unit j
            if k == 0:
                f[i] = sq * scale
            else:
                f[i] -= sq * scale
            # d‖ω × j‖²/dj along the sphere = −2 (ω·j) ω (the part along j does not move it)
            gx, gy, gz = -2.0 * wj * wx * scale, -2.0 * wj * wy * scale, -2.0 * wj * wz * scale
            jac[i, 2 * k] = sign * (gx * dphi[0] + gy * dphi[1] + gz * dphi[2])
            jac[i, 2 * k + 1] = sign * (gx * dtheta[0] + gy * dtheta[1] + gz * dtheta[2])
    for i in range(f.shape[0]):
        cost += 0.5 * f[i] * f[i]
    return cost


@njit(cache=True)
def _levenberg(x0, w1, w2, iterations):
    """Levenberg-Marquardt from ``x0``: the angles, the cost and JᵀJ at the answer."""
    n = w1.shape[0]
    f, jac = np.empty(n), np.empty((n, 4))
    f_new, jac_new = np.empty(n), np.empty((n, 4))
    x = x0.copy()
    cost = _residuals(x, w1, w2, f, jac)
    lam = 1e-3
    for _ in range(iterations):
        a = jac.T @ jac
        g = jac.T @ f
        damped = a.copy()
        for r in range(4):
            damped[r, r] += lam * (a[r, r] + 1e-9)
        step = np.linalg.solve(damped, -g)
        x_new = x + step
        cost_new = _residuals(x_new, w1, w2, f_new, jac_new)
        if cost_new < cost:
            small = cost - cost_new < 1e-10 * max(cost, 1e-12)
            x, cost = x_new, cost_new
            f[:], jac[:, :] = f_new, jac_new
            lam = max(lam * 0.3, 1e-9)
            if small:
                break
        else:
            lam *= 10.0
            if lam > 1e8:
                break
    return x, cost, jac.T @ jac


@njit(cache=True)
def _starts(count):
    """``count`` directions spread over the upper half sphere (a Fibonacci spiral), as spherical angles."""
    out = np.empty((count, 2))
    golden = math.pi * (3.0 - math.sqrt(5.0))
    for k in range(count):
        z = 1.0 - (k + 0.5) / count
        out[k, 0] = math.asin(z)
        out[k, 1] = golden * k
    return out


@njit(cache=True)
def _fits(w1, w2, iterations, count):
    """A fit from every pair of cold starts: their angles (count², 4) and costs (count²,)."""
    starts = _starts(count)
    xs, costs = np.empty((count * count, 4)), np.empty(count * count)
    x0 = np.empty(4)
    for a in range(count):
        for b in range(count):
            x0[0], x0[1], x0[2], x0[3] = starts[a, 0], starts[a, 1], starts[b, 0], starts[b, 1]
            x, cost, _ = _levenberg(x0, w1, w2, iterations)
            xs[a * count + b], costs[a * count + b] = x, cost
    return xs, costs


def _apart(x: FloatArray, y: FloatArray) -> float:
    """rad: how far apart two fits' axes are (the larger of the two axes' angles, signs ignored)."""
    return max(math.acos(min(1.0, abs(float(_unit_sph(x[2 * k], x[2 * k + 1])
                                            @ _unit_sph(y[2 * k], y[2 * k + 1]))))) for k in (0, 1))


def _hinge_rate(x: FloatArray, w1: FloatArray, w2: FloatArray) -> float:
    """rad/s: the RMS rate about the hinge of axes x over the rows (the axes' relative sign unknown: the
    smaller of the two)."""
    p1, p2 = w1 @ _unit_sph(x[0], x[1]), w2 @ _unit_sph(x[2], x[3])
    return float(min(np.sqrt(np.mean((p2 - p1) ** 2)), np.sqrt(np.mean((p2 + p1) ** 2))))


def _axis_sigma(x: FloatArray, cov: FloatArray, k: int) -> float:
    """rad: the RMS angle error of axis k (0, 1) from the spherical angles' covariance."""
    phi, theta = float(x[2 * k]), float(x[2 * k + 1])
    jac = np.array([[-math.sin(phi) * math.cos(theta), -math.cos(phi) * math.sin(theta)],
                    [-math.sin(phi) * math.sin(theta), math.cos(phi) * math.cos(theta)],
                    [math.cos(phi), 0.0]])
    block = cov[2 * k:2 * k + 2, 2 * k:2 * k + 2]
    return math.sqrt(max(float(np.trace(jac @ block @ jac.T)), 0.0))


def fit_hinge(t: FloatArray, w1: FloatArray, w2: FloatArray
              ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None:
    """The hinge's axis j₁ in sensor 1's frame and j₂ in sensor 2's (signs arbitrary) from both rates
    (rad/s, bias removed) at times ``t``, with each axis's uncertainty (rad, (2,)) and the fit's angles.
    From cold starts every time (a warm start keeps a wrong answer it once found). None when the rows
    are too few or too still, do not fit a hinge (``HINGE_RESIDUAL``), fit other axes as well
    (``AMBIGUOUS``), or do not tell an axis (``HINGE_SIGMA_MAX``)."""
    moving = (np.linalg.norm(w1, axis=1) > HINGE_MOVING) | (np.linalg.norm(w2, axis=1) > HINGE_MOVING)
    if int(moving.sum()) < HINGE_MIN_ROWS:
        return None
    t, w1, w2 = t[moving], np.ascontiguousarray(w1[moving]), np.ascontiguousarray(w2[moving])
    rate = float(np.sqrt(np.mean(np.sum(w1 * w1 + w2 * w2, axis=1))))
    n = t.shape[0]
    xs, costs = _fits(w1, w2, HINGE_ITERATIONS, HINGE_STARTS)
    best = int(np.argmin(costs))
    x, cost = xs[best], float(costs[best])
    if math.sqrt(2.0 * cost / n) > HINGE_RESIDUAL * rate or _hinge_rate(x, w1, w2) < HINGE_TURNED:
        return None
    # another pair of axes that fits about as well: the motion does not single the hinge out (a hinge
    # across a base that only turns about the vertical fits a family of them)
    rivals = costs <= AMBIGUOUS * cost + (0.01 * rate) ** 2 * n
    if any(_apart(xs[k], x) > APART for k in np.flatnonzero(rivals)):
        return None
    # the covariance robust to residuals that differ between rows (the sandwich: the rows that tell an
    # axis are often the ones its error shows in), counting one independent row per CORRELATION_ROWS
    f, jac = np.empty(n), np.empty((n, 4))
    _residuals(x, w1, w2, f, jac)
    try:
        bread = np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return None
    meat = (jac * (f * f)[:, None]).T @ jac
    span = float(t[-1] - t[0])
    cov = bread @ meat @ bread * (n / max(1.0, min(float(n), span / CORRELATION_ROWS)))
    sigma = np.array([_axis_sigma(x, cov, 0), _axis_sigma(x, cov, 1)])
    if not np.all(np.isfinite(sigma)) or float(sigma.max()) > HINGE_SIGMA_MAX:
        return None
    return _unit_sph(x[0], x[1]), _unit_sph(x[2], x[3]), sigma, x


def resolve_signs(j1: FloatArray, j2: FloatArray, q1: FloatArray, q2: FloatArray
                  ) -> tuple[FloatArray, bool, float] | None:
    """j₂ signed to match j₁ by the axis's vertical part, the same in both earth frames (q₁, q₂ (M, 4):
    each sensor's own orientation over the rows), whether the signs are known (False: the axis lay too
    near the horizontal to tell, and the heading it gives is known only up to a half turn) and the RMS
    disagreement of the two vertical parts (rad, about the axes' error: an independent check of the fit's
    own σ, which errors that persist over the rows — the sensors' lag, a bias — make too small). None when
    neither choice agrees (``VERTICAL_TOL``): the axes are not the hinge's."""
    from agof_viz import quaternion as qt

    z1 = qt.rotate(q1, np.broadcast_to(j1, q1.shape[:1] + (3,)))[:, 2]
    z2 = qt.rotate(q2, np.broadcast_to(j2, q2.shape[:1] + (3,)))[:, 2]
    same = float(np.sqrt(np.mean((z1 - z2) ** 2)))
    flip = float(np.sqrt(np.mean((z1 + z2) ** 2)))
    if min(same, flip) > VERTICAL_TOL:
        return None
    signed = j2 if same <= flip else -j2
    return signed, abs(same - flip) >= SIGN_MARGIN, min(same, flip)


@njit(cache=True)
def axis_heading(e1, e2):
    """The relative heading (rad) that turns the axis's horizontal part in sensor 2's earth frame (e₂)
    onto sensor 1's (e₁); NaN where the axis is within 10° of the vertical (an error ε across a horizontal
    part of length h turns it by ≈ ε/h: the caller's variance)."""
    n1 = math.sqrt(e1[0] ** 2 + e1[1] ** 2)
    n2 = math.sqrt(e2[0] ** 2 + e2[1] ** 2)
    if min(n1, n2) < 0.17:
        return math.nan
    return math.atan2(e2[0] * e1[1] - e2[1] * e1[0], e2[0] * e1[0] + e2[1] * e1[1])
