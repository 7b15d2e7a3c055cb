"""The joint as a sensor: two sensors on segments joined by a joint, each filtered by its own AGOF, and the
heading between their earth frames estimated from the joint itself.

For a hinge or an elbow the axes add a second, acceleration-free constraint: the relative rate of the two
sensors lies along the hinge's axis, or in the plane of the elbow's two axes (flexion fixed in segment 1,
pronation in segment 2), only for the right heading offset. The axes are fitted from the motion (a
hinge's as the relative rate's principal direction; an elbow's by least squares) every ``AXIS_REFIT`` s,
with the heading offset the acceleration gave so far, and each sample's residual, linearised in δ, is one
more measurement of the same filter.

Without a magnetometer each sensor's heading is its own, and drifts with its gyro bias; indoors the
magnetometer may be no better. But the two segments meet at the joint centre, so both sensors feel the
same acceleration there: measured by sensor k as a_k + ω_k × (ω_k × r_k) + ω̇_k × r_k, with r_k the
sensor's lever arm to the centre (Seel, Schauer and Raisch 2012). Rotated into each sensor's earth frame,
the two agree in their vertical part and differ in their horizontal part by exactly the heading offset δ
between the frames. So:

1. the lever arms r₁, r₂ are estimated from the data alone, by Gauss-Newton on the orientation-free
   condition ‖a₁,joint‖ = ‖a₂,joint‖ over the recent motion (re-estimated every ``REFIT`` s, causal);
2. the joint accelerations are high-passed in each earth frame (a tilt error's gravity leak varies
   slowly); each sample with enough horizontal acceleration at the joint measures δ; a scalar Kalman
   filter (random walk, its variance the certainty) follows it, wrapped on the circle;
3. sensor 2's orientation is turned by δ about the vertical into sensor 1's earth frame.

The same holds for a hinge (1D), the elbow (2D) or a ball joint (3D): no axes, no lever arms, no reference
are given. :func:`track_pair` runs it over a recording, causally (every output uses only the samples up
to it, so it is what the live path gets).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
from numba import njit

from agof_viz import quaternion as qt
from agof_viz.filters.agof import AgofParams, agof_batch
from agof_viz.quaternion import mul_s, rotate_s

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
Joint = Literal["1d", "2d", "3d"]

REFIT = 2.0
"""Seconds between two lever-arm fits while they still change …"""
REFIT_MAX = 16.0
"""… doubling up to this while they stay within ``LEVER_STEADY``."""
LEVER_STEADY = 0.005
FIT_WINDOW = 60.0
"""Seconds of the most recent motion each fit uses."""
FIT_RATE = 25.0
"""Hz: the fit's samples are decimated to this (the lever arms change with the mounting, not the motion)."""
LEVER_MAX = 1.0
"""Metres: a lever arm longer than this is no segment's; the fit is refused."""


@dataclass(frozen=True)
class PairResult:
    """What :func:`track_pair` estimated, one row per sample."""

    quat1: FloatArray
    """(N, 4) sensor 1 → the common earth frame (sensor 1's), scalar first."""
    quat2: FloatArray
    """(N, 4) sensor 2 → the same frame."""
    heading_offset: FloatArray
    """(N,) δ (rad): how far sensor 2's own earth frame is turned about the vertical from sensor 1's."""
    heading_sigma: FloatArray
    """(N,) its standard deviation (rad): the certainty of the correction."""
    converged: BoolArray
    """(N,) δ is known to ``CONVERGED_SIGMA``."""
    lever1: FloatArray
    """(N, 3) the lever arm of sensor 1 to the joint centre in use (m, sensor frame; NaN before a fit)."""
    lever2: FloatArray
    """(N, 3) the same for sensor 2."""
    axis1: FloatArray
    """(N, 3) the joint axis in use in sensor 1's frame (a hinge's, or an elbow's flexion axis; sign
    arbitrary); NaN before a fit, for a ball joint, or where the motion did not fit the joint."""
    axis2: FloatArray
    """(N, 3) sensor 2's: an elbow's second (pronation) axis; for a hinge the same axis, in frame 1."""


AXIS_REFIT = 5.0
"""s between two fits of a hinge's or an elbow's axes."""
AXIS_PLANAR = 0.1
"""A fit is used only when what the axes leave unexplained is below this share of the relative rate."""
ROT_NOISE = 0.3
"""rad/s: the noise of the axis constraint's residual (gyro noise, the joint's slack, axis error)."""
CONVERGED_SIGMA = math.radians(3.0)
HEADING_DRIFT = math.radians(0.3)
"""rad/√s: how fast the heading offset may wander (the two gyros' bias difference about the vertical)."""
ACC_NOISE = 0.5
"""m/s²: the noise of a joint-centre acceleration (sensor noise, soft tissue, lever-arm error)."""
MIN_HORIZONTAL = 0.5
"""m/s²: a sample whose horizontal joint acceleration is weaker than this says nothing about δ."""
HIGH_PASS = 1.0
"""s: the horizontal joint accelerations are high-passed with this time constant in each earth frame, so a
tilt error's slowly varying gravity leak (g·ε, 0.34 m/s² per 2°) does not read as heading."""
CORRELATION = 0.2
"""s: successive samples' errors are far from independent (soft tissue, the filters' own errors); the
filter counts one independent measurement per this long."""
FIT_MOTION = 2.0
"""s of motion a lever-arm fit needs before its answer is used."""
MAG_PRIOR = math.radians(5.0)
"""rad: how far apart two magnetometer-referenced headings are taken to start."""


def angular_acceleration(t: FloatArray, gyr: FloatArray) -> FloatArray:
    """ω̇ (rad/s²) by the backward difference, causal: row k from rows k − 1 and k."""
    dw = np.zeros_like(gyr)
    dt = np.diff(t)
    dw[1:] = np.diff(gyr, axis=0) / np.where(dt > 0, dt, np.inf)[:, None]
    return dw


def _gamma(w: FloatArray, dw: FloatArray) -> FloatArray:
    """(N, 3, 3) K with K r = ω × (ω × r) + ω̇ × r: the rotational part of a point's acceleration."""
    n = w.shape[0]
    wx = np.zeros((n, 3, 3))
    wx[:, 0, 1], wx[:, 0, 2], wx[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    wx[:, 1, 0], wx[:, 2, 0], wx[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    dx = np.zeros((n, 3, 3))
    dx[:, 0, 1], dx[:, 0, 2], dx[:, 1, 2] = -dw[:, 2], dw[:, 1], -dw[:, 0]
    dx[:, 1, 0], dx[:, 2, 0], dx[:, 2, 1] = dw[:, 2], -dw[:, 1], dw[:, 0]
    return wx @ wx + dx


def fit_levers(acc1: FloatArray, k1: FloatArray, acc2: FloatArray, k2: FloatArray,
               start: FloatArray | None = None, iterations: int = 15) -> FloatArray | None:
    """Lever arms (r₁, r₂), (6,) in m, that make ‖a₁ + K₁ r₁‖ = ‖a₂ + K₂ r₂‖ on every sample (Seel 2012),
    by Gauss-Newton with a robust (Huber) weight; None when the motion does not determine them (too little
    rotation) or the answer is no segment's (longer than ``LEVER_MAX``)."""
    x = np.zeros(6) if start is None else start.copy()
    for _ in range(iterations):
        g1 = acc1 + np.einsum("nij,j->ni", k1, x[:3])
        g2 = acc2 + np.einsum("nij,j->ni", k2, x[3:])
        n1 = np.linalg.norm(g1, axis=1)
        n2 = np.linalg.norm(g2, axis=1)
        ok = (n1 > 1e-6) & (n2 > 1e-6)
        e = (n1 - n2)[ok]
        jac = np.hstack([np.einsum("ni,nij->nj", g1[ok] / n1[ok, None], k1[ok]),
                         -np.einsum("ni,nij->nj", g2[ok] / n2[ok, None], k2[ok])])
        scale = 1.4826 * float(np.median(np.abs(e))) + 1e-9
        w = np.minimum(1.0, 1.5 * scale / np.maximum(np.abs(e), 1e-12))  # Huber
        a = jac.T @ (jac * w[:, None])
        if np.linalg.cond(a) > 1e8:
            return None
        step = np.linalg.solve(a, -(jac.T @ (w * e)))
        x = x + step
        if np.linalg.norm(step) < 1e-4:
            break
    if not np.all(np.isfinite(x)) or np.linalg.norm(x[:3]) > LEVER_MAX or np.linalg.norm(x[3:]) > LEVER_MAX:
        return None
    return x


@njit(cache=True)
def _high_pass(t, x, tau):
    """x minus its first-order low-pass (time constant ``tau``), causal; a NaN row restarts it (0 out)."""
    out = np.zeros_like(x)
    lp = np.zeros(x.shape[1])
    fresh = True
    for i in range(t.shape[0]):
        if not np.all(np.isfinite(x[i])):
            fresh = True
            continue
        if fresh:
            lp[:] = x[i]
            fresh = False
        else:
            k = 1.0 - math.exp(-max(t[i] - t[i - 1], 0.0) / tau)
            lp += k * (x[i] - lp)
        out[i] = x[i] - lp
    return out


@njit(cache=True)
def _axis_residual(q1, q2, w1, w2, j1, j2, dof, delta):
    """The axis constraint's residual with the heading offset ``delta``: for a hinge (dof 1) the relative
    rate's part across the axis j1 (frame 1), for an elbow (dof 2) the relative rate's part across the
    plane of j1 and j2 (frame 2's axis seen in frame 1); both 0 for a perfect joint and the right δ."""
    c, sn = math.cos(0.5 * delta), math.sin(0.5 * delta)
    r2 = mul_s(c, 0.0, 0.0, sn, q2[0], q2[1], q2[2], q2[3])  # sensor 2 in frame 1's earth frame
    rel = mul_s(q1[0], -q1[1], -q1[2], -q1[3], r2[0], r2[1], r2[2], r2[3])
    v = rotate_s(rel[0], rel[1], rel[2], rel[3], w2[0], w2[1], w2[2])
    wx, wy, wz = v[0] - w1[0], v[1] - w1[1], v[2] - w1[2]
    if dof == 1:
        return (j1[1] * wz - j1[2] * wy, j1[2] * wx - j1[0] * wz, j1[0] * wy - j1[1] * wx)
    a = rotate_s(rel[0], rel[1], rel[2], rel[3], j2[0], j2[1], j2[2])
    nx, ny, nz = j1[1] * a[2] - j1[2] * a[1], j1[2] * a[0] - j1[0] * a[2], j1[0] * a[1] - j1[1] * a[0]
    nn = math.sqrt(nx * nx + ny * ny + nz * nz)
    if nn < 1e-6:
        return (0.0, 0.0, 0.0)
    return ((nx * wx + ny * wy + nz * wz) / nn, 0.0, 0.0)


@njit(cache=True)
def _heading_filter(t, h1, h2, ok, delta0, var0, drift, noise, correlation, out_delta, out_var,
                    q1, q2, w1, w2, j1, j2, dof, rot_noise):
    """The scalar Kalman filter of δ: a random walk of density ``drift``², measured by the angle from the
    horizontal joint acceleration h2 (sensor 2's earth frame) to h1 (sensor 1's), with the variance
    (noise/‖h‖)² of an angle read off a vector of that length."""
    delta, var = delta0, var0
    for i in range(t.shape[0]):
        if i > 0:
            var += drift * drift * max(t[i] - t[i - 1], 0.0)
        if ok[i]:
            c = h2[i, 0] * h1[i, 0] + h2[i, 1] * h1[i, 1]
            s = h2[i, 0] * h1[i, 1] - h2[i, 1] * h1[i, 0]
            meas = math.atan2(s, c)
            dt = t[i] - t[i - 1] if i > 0 else correlation
            r = noise * noise / max(math.sqrt(h1[i, 0] ** 2 + h1[i, 1] ** 2)
                                    * math.sqrt(h2[i, 0] ** 2 + h2[i, 1] ** 2), 1e-12)
            r *= max(1.0, correlation / max(dt, 1e-9))
            innov = math.atan2(math.sin(meas - delta), math.cos(meas - delta))
            k = var / (var + r)
            delta = math.atan2(math.sin(delta + k * innov), math.cos(delta + k * innov))
            var = (1.0 - k) * var
        if dof > 0 and math.isfinite(j1[i, 0]) and math.isfinite(w1[i, 0]) and math.isfinite(w2[i, 0]):
            # the axis constraint, linearised in δ: one Gauss-Newton step as the measurement
            e0 = _axis_residual(q1[i], q2[i], w1[i], w2[i], j1[i], j2[i], dof, delta)
            e1 = _axis_residual(q1[i], q2[i], w1[i], w2[i], j1[i], j2[i], dof, delta + 1e-4)
            gg, ge = 0.0, 0.0
            for k3 in range(3):
                g = (e1[k3] - e0[k3]) / 1e-4
                gg += g * g
                ge += g * e0[k3]
            if gg > 1e-6:
                dt = t[i] - t[i - 1] if i > 0 else correlation
                r = rot_noise * rot_noise / gg * max(1.0, correlation / max(dt, 1e-9))
                k = var / (var + r)
                delta = delta - k * ge / gg
                delta = math.atan2(math.sin(delta), math.cos(delta))
                var = (1.0 - k) * var
        out_delta[i] = delta
        out_var[i] = var


def _sph(x: FloatArray) -> FloatArray:
    return np.array([math.cos(x[0]) * math.cos(x[1]), math.cos(x[0]) * math.sin(x[1]), math.sin(x[0])])


def _fit_axes(t: FloatArray, q1: FloatArray, q2: FloatArray, w1: FloatArray, w2: FloatArray,
              delta: FloatArray, dof: int) -> tuple[FloatArray, FloatArray]:
    """The joint's axes over time, causal: refitted every ``AXIS_REFIT`` s on the last ``FIT_WINDOW`` s
    with the heading offset estimated so far; a hinge's j1 (frame 1) as the relative rate's principal
    direction, an elbow's j1 (frame 1) and j2 (frame 2) as the axes whose plane holds the relative rate
    (least squares, Huber). NaN rows until the motion determines them."""
    from scipy.optimize import least_squares

    n = t.shape[0]
    ax1, ax2 = np.full((n, 3), np.nan), np.full((n, 3), np.nan)
    turn = qt.from_rotvec(np.outer(delta, [0.0, 0.0, 1.0]))
    rel = qt.multiply(qt.conjugate(q1), qt.multiply(turn, q2))
    wrel = qt.rotate(rel, w2) - w1
    warm: FloatArray | None = None
    for at in np.arange(t[0] + 2 * AXIS_REFIT, t[-1], AXIS_REFIT):
        i = int(np.searchsorted(t, at))
        lo = int(np.searchsorted(t, t[i] - FIT_WINDOW))
        rows = np.arange(lo, i, 4)
        rows = rows[np.isfinite(wrel[rows, 0]) & (np.linalg.norm(wrel[rows], axis=1) > 0.2)]
        if rows.size < 100:
            continue
        if dof == 1:
            _, sv, vt = np.linalg.svd(wrel[rows], full_matrices=False)
            if sv[1] < AXIS_PLANAR * sv[0]:
                ax1[i:], ax2[i:] = vt[0], vt[0]
            continue

        def residual(p: FloatArray, rows: npt.NDArray[np.int64] = rows) -> FloatArray:
            a = qt.rotate(rel[rows], np.tile(_sph(p[2:]), (rows.size, 1)))
            nrm = np.cross(_sph(p[:2]), a)
            return np.sum(nrm * wrel[rows], axis=1) / np.maximum(np.linalg.norm(nrm, axis=1), 1e-6)

        # the first fit searches from several starts; later ones start from the last answer, used or not
        starts = [warm] if warm is not None else [np.array([a, b, -a, b + 1.0]) for a in (0.3, -0.3)
                                                   for b in (0.0, 1.5, 3.0, -1.5)]
        best = min((least_squares(residual, s0, loss="huber", f_scale=0.1) for s0 in starts),
                   key=lambda sol: sol.cost)
        warm = best.x
        rms = math.sqrt(2.0 * best.cost / rows.size)
        if rms < AXIS_PLANAR * float(np.sqrt(np.mean(np.sum(wrel[rows] ** 2, axis=1)))):
            ax1[i:], ax2[i:] = _sph(warm[:2]), _sph(warm[2:])
    return ax1, ax2


def track_pair(
    t: npt.ArrayLike,
    gyr1: npt.ArrayLike,
    acc1: npt.ArrayLike,
    mag1: npt.ArrayLike | None,
    gyr2: npt.ArrayLike,
    acc2: npt.ArrayLike,
    mag2: npt.ArrayLike | None,
    joint: Joint = "2d",
    params: AgofParams | None = None,
) -> PairResult:
    """Both sensors' orientations in one earth frame, the heading between them carried by the joint.

    ``t`` (N,) s, common to both sensors; ``gyr`` rad/s, ``acc`` m/s², ``mag`` µT or None (6D). ``joint``
    is the joint's degrees of freedom: every joint has a centre (the acceleration constraint); a hinge
    (``"1d"``) and an elbow (``"2d"``) also have axes, fitted from the motion, whose rate constraint is
    added where the fit holds (``AXIS_PLANAR``).
    Causal: the lever arms at a sample come from the samples before it; the heading filter runs forward.
    The high-passed joint accelerations (``HIGH_PASS``) and the time constants are the module's."""
    if joint not in ("1d", "2d", "3d"):
        raise ValueError(f"joint must be '1d', '2d' or '3d', not {joint!r}")
    times = np.asarray(t, dtype=np.float64).reshape(-1)
    g1, a1, g2, a2 = (np.asarray(v, dtype=np.float64) for v in (gyr1, acc1, gyr2, acc2))
    p = params or AgofParams()
    r1 = agof_batch(times, g1, a1, mag1, p)
    r2 = agof_batch(times, g2, a2, mag2, p)
    w1, w2 = g1 - r1.bias, g2 - r2.bias
    k1 = _gamma(w1, angular_acceleration(times, w1))
    k2 = _gamma(w2, angular_acceleration(times, w2))
    n = times.shape[0]
    lever = np.full((n, 6), np.nan)
    x = None
    period = float(np.median(np.diff(times))) if n > 1 else 1.0
    step = max(1, round(1.0 / (FIT_RATE * period)))
    # refit on the recent motion from the samples before the fit only (causal), every REFIT s and less
    # often (up to REFIT_MAX) while the answer stays put; each answer holds until the next fit
    gap, at = REFIT, times[0] + REFIT if n else math.inf
    while n and at < times[-1]:
        i = int(np.searchsorted(times, at))
        lo = int(np.searchsorted(times, times[i] - FIT_WINDOW))
        rows = np.arange(lo, i, step)
        rows = rows[np.linalg.norm(w1[rows], axis=1) + np.linalg.norm(w2[rows], axis=1) > 0.3]
        if rows.size * step * period >= FIT_MOTION:
            fit = fit_levers(a1[rows], k1[rows], a2[rows], k2[rows], x)
            if fit is not None:
                steady = x is not None and float(np.linalg.norm(fit - x)) < LEVER_STEADY
                gap = min(2.0 * gap, REFIT_MAX) if steady else REFIT
                x = fit
        if x is not None:
            lever[i:] = x
        at = times[i] + gap
    have = np.all(np.isfinite(lever), axis=1)
    j1 = np.full((n, 3), np.nan)
    j2 = np.full((n, 3), np.nan)
    j1[have] = a1[have] + np.einsum("nij,nj->ni", k1[have], lever[have, :3])
    j2[have] = a2[have] + np.einsum("nij,nj->ni", k2[have], lever[have, 3:])
    e1 = np.full((n, 3), np.nan)
    e2 = np.full((n, 3), np.nan)
    e1[have] = qt.rotate(r1.quat[have], j1[have])
    e2[have] = qt.rotate(r2.quat[have], j2[have])
    h1, h2 = _high_pass(times, e1[:, :2], HIGH_PASS), _high_pass(times, e2[:, :2], HIGH_PASS)
    ok = (have & (np.linalg.norm(h1, axis=1) > MIN_HORIZONTAL) & (np.linalg.norm(h2, axis=1) > MIN_HORIZONTAL)
          & r1.initialised & r2.initialised)
    delta = np.empty(n)
    var = np.empty(n)
    # with both magnetometers the frames share magnetic north: δ starts at 0 ± MAG_PRIOR; without, unknown
    var0 = MAG_PRIOR**2 if mag1 is not None and mag2 is not None else math.pi**2
    hc1, hc2 = np.ascontiguousarray(h1), np.ascontiguousarray(h2)
    nan3 = np.full((n, 3), np.nan)
    _heading_filter(times, hc1, hc2, ok, 0.0, var0, HEADING_DRIFT, ACC_NOISE, CORRELATION, delta, var,
                    r1.quat, r2.quat, w1, w2, nan3, nan3, 0, ROT_NOISE)
    dof = {"1d": 1, "2d": 2}.get(joint, 0)
    ax1, ax2 = nan3, nan3
    if dof:  # the axes, fitted on what the joint did so far with that δ; then both constraints together
        ax1, ax2 = _fit_axes(times, r1.quat, r2.quat, w1, w2, delta, dof)
        _heading_filter(times, hc1, hc2, ok, 0.0, var0, HEADING_DRIFT, ACC_NOISE, CORRELATION, delta, var,
                        r1.quat, r2.quat, w1, w2, ax1, ax2, dof, ROT_NOISE)
    turn = qt.from_rotvec(np.outer(delta, [0.0, 0.0, 1.0]))
    q2 = qt.canonical(qt.multiply(turn, r2.quat))
    sigma = np.sqrt(var)
    return PairResult(quat1=r1.quat, quat2=q2, heading_offset=delta, heading_sigma=sigma,
                      converged=sigma < CONVERGED_SIGMA, lever1=lever[:, :3], lever2=lever[:, 3:],
                      axis1=ax1, axis2=ax2)
