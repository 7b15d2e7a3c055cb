"""The joint as a sensor: two sensors on segments joined by a joint, each filtered by its own AGOF, and the
orientation between them (the heading above all, which no accelerometer sees) estimated from the joint.

The two segments meet at the joint centre, so both sensors feel the same acceleration there: measured by
sensor k as j_k = a_k + ω_k × (ω_k × r_k) + ω̇_k × r_k, with r_k the sensor's lever arm to the centre
(Seel, Schauer and Raisch 2012). In sensor 1's frame, j₁ = R(rel) j₂ for the true relative orientation
rel of sensor 2 in sensor 1 — whatever either sensor's heading or tilt error (Weygers and Kok 2020 build
their MEKF-acc on the same fact). So:

1. the lever arms r₁, r₂ are estimated from the data alone, by Gauss-Newton on the orientation-free
   condition ‖j₁‖ = ‖j₂‖ over the recent motion (refitted every ``REFIT`` s, causal);
2. acquisition: the heading offset δ between the two filters' earth frames, from any start, on a grid
   of headings (a Bayesian filter whose measurements each carry an ``OUTLIER`` share, so no single one
   decides). It is measured by the angle between the horizontal parts of one vector seen in both earth
   frames: the joint-centre acceleration (high-passed), and, while the joint does not move (both rates as
   fast, with the same vertical part), the rotation rate itself — the shoulder's swings with the elbow
   held give the forearm's heading within a second, before any lever arm is known; for a hinge or an
   elbow the axes that best fit the relative rate over trial headings may find it too
   (:func:`search_heading`);
3. once δ is known to ``ACQUIRED_SIGMA``, an error-state Kalman filter of rel takes over: the two gyros
   predict it, j₁ = R(rel) j₂ (and ω₁ = R(rel) ω₂ while the joint does not move) corrects all three of
   its angles, both filters' verticals add a weak prior, and so do their norths as far as they have
   lately agreed with the joint alone (``NORTH_TRUST``); for a hinge (1D) or an elbow (2D) the axes,
   fitted from the motion every ``AXIS_REFIT`` s (on a shadow of the filter without the angle
   constraint, so that axes and estimate cannot hold each other off), add the joint's own constraints
   (the hinge axis is one axis in both frames; the elbow's flexion and pronation axes keep their
   carrying angle; the relative rate lies along the hinge or in the plane of the elbow's axes).
   Corrections run at most every ``MEASURE_PERIOD``;
4. sensor 2's orientation is sensor 1's ⊗ rel: one earth frame, sensor 1's.

No axes, no lever arms, no reference are given: only the joint's degrees of freedom. :class:`JointTracker`
runs it sample by sample (the live path); :func:`track_pair` runs the same over a recording (the per-sensor
filters, then the tracker), so every output uses only the samples up to it.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from numba import njit

from agof_viz import quaternion as qt
from agof_viz.filters.agof import AgofParams, agof_batch
from agof_viz.quaternion import exp_s, mul_s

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
"""Hz: the lever-arm fit's samples are decimated to this (the lever arms change with the mounting, not the
motion)."""
LEVER_MAX = 1.0
"""Metres: a lever arm longer than this is no segment's; the fit is refused."""
FIT_MOTION = 2.0
"""s of motion a lever-arm fit needs before its answer is used."""
AXIS_REFIT = 5.0
"""s between two fits of a hinge's or an elbow's axes."""
AXIS_RATE = 12.5
"""Hz: the axis fit's samples are decimated to this …"""
AXIS_ROWS = 400
"""… and to at most this many (evenly spread over the window): the fit's cost is in its rows."""
AXIS_EVALS = 20
"""Residual evaluations a warm-started axis fit may take."""
AXIS_PLANAR = 0.1
"""A fit is used only when what the axes leave unexplained is below this share of the relative rate."""
QUICK_PERIOD = 0.25
"""s between two updates of an elbow's quick flexion axis (until the axes are fitted)."""
QUICK_RATE = 0.5
"""rad/s: the relative rate off the pronation axis that counts as flexing …"""
QUICK_MOTION = 0.2
"""… for this many seconds before the quick flexion axis is used …"""
QUICK_PLANAR = 0.05
"""… and only while the rate's energy off its main axis stays below this share (a flexion, not a
pronation or a shoulder motion leaking through an error of the relative orientation)."""

HEADING_DRIFT = math.radians(0.3)
"""rad/√s: how fast the heading offset may wander (the two gyros' bias difference about the vertical)."""
ACC_NOISE = 0.5
"""m/s²: the noise of a horizontal joint-centre acceleration during acquisition."""
MIN_HORIZONTAL = 0.2
"""m/s²: a sample whose horizontal joint acceleration is weaker than this says nothing about δ."""
HIGH_PASS = 1.0
"""s: during acquisition the horizontal joint accelerations are high-passed with this time constant in each
earth frame, so a tilt error's slowly varying gravity leak (g·ε, 0.34 m/s² per 2°) is not read as heading."""
CORRELATION = 0.2
"""s: successive samples' errors are far from independent (soft tissue, the filters' own errors); the
filters count one independent measurement per this long."""
MAG_PRIOR = math.radians(10.0)
"""rad: how far apart two magnetometer-referenced headings are taken to start (indoors the field differs
between the sensors by this much)."""
ACQUIRED_SIGMA = math.radians(20.0)
"""rad: the relative-orientation filter takes over once acquisition knows δ this well (its linearisation
holds from there)."""
TILT_SIGMA = math.radians(3.0)
"""rad: the relative tilt's uncertainty when it takes over (the two filters' tilt errors)."""
REL_DRIFT = 0.02
"""rad/√s: the relative orientation's random walk (both gyros' noise and the biases left to them)."""
JOINT_NOISE = 0.3
"""m/s²: the noise of j₁ − R(rel) j₂ (sensor noise, ω̇ from differences, soft tissue, lever-arm error)."""
GATE = 3.0
"""A joint-acceleration residual beyond this many standard deviations is shrunk to it (an impact)."""
RIGID_TOL = 0.05
"""rad/s: while the joint does not move, both rates' magnitudes and vertical parts agree to within this …"""
RIGID_SHARE = 0.05
"""… plus this share of the rate (the filters' tilt errors tip the vertical part: 3° ≈ 5 %)."""
RIGID_RATE = 0.5
"""rad/s: the horizontal rate a rigid sample needs to tell the heading between the frames."""
RIGID_NOISE = 0.05
"""rad/s: the noise of ω₁ − R(rel) ω₂ while the joint does not move (gyro noise, soft tissue) …"""
RIGID_LAG = 0.01
"""… plus ω̇ times this (s): the two sensors' samples, or their gyros' filters, a little apart in time."""
AXIS_NOISE = 0.06
"""rad: the joint's axis constraints on the orientation (slack in the joint, the fitted axes' error)."""
AXIS_RATE_NOISE = 0.3
"""rad/s: the relative rate's part off the joint's axes (gyro noise, slack, axis error)."""
MEASURE_PERIOD = 0.008
"""s: the shortest time between two measurement updates (every sample up to 125 Hz)."""
GAP_RATE = 1.0
"""rad/s: how fast the relative orientation may change unseen while a sensor is missing."""
OWN_TILT_NOISE = math.radians(3.0)
"""rad: how far the two sensors' own verticals, seen through rel, may disagree (their tilt errors)."""
OWN_HEADING_NOISE = math.radians(5.0)
"""rad: how far the two sensors' norths, seen through rel, may disagree with both magnetometers, at least …"""
NORTH_TRUST = 8.0
"""… and at least this many times their recent RMS disagreement with the joint alone (the shadow filter,
which does not use them) beyond the joint's own uncertainty: where the field differs between the two
sensors (near iron, a magnet) the joint carries the relative heading, where it is the same the norths
hold it (the arm still)."""
NORTH_WINDOW = 2.0
"""s: the time constant of that recent disagreement."""
CONVERGED_SIGMA = math.radians(3.0)


@dataclass(frozen=True)
class PairResult:
    """What :func:`track_pair` estimated, one row per sample."""

    quat1: FloatArray
    """(N, 4) sensor 1 → the common earth frame (sensor 1's), scalar first."""
    quat2: FloatArray
    """(N, 4) sensor 2 → the same frame: sensor 1's ⊗ the relative orientation."""
    heading_offset: FloatArray
    """(N,) δ (rad): how far the joint turns sensor 2's own filter about the vertical (its heading
    correction)."""
    heading_sigma: FloatArray
    """(N,) the standard deviation (rad) of the relative heading: the certainty of the correction."""
    converged: BoolArray
    """(N,) the relative heading is known to ``CONVERGED_SIGMA``."""
    lever1: FloatArray
    """(N, 3) the lever arm of sensor 1 to the joint centre in use (m, sensor frame; NaN before a fit)."""
    lever2: FloatArray
    """(N, 3) the same for sensor 2."""
    axis1: FloatArray
    """(N, 3) the joint axis in use in sensor 1's frame (a hinge's, or an elbow's flexion axis; sign
    arbitrary); NaN before a fit, for a ball joint, or where the motion did not fit the joint."""
    axis2: FloatArray
    """(N, 3) the same axis in sensor 2's frame for a hinge; an elbow's pronation axis."""


def angular_acceleration(t: FloatArray, gyr: FloatArray) -> FloatArray:
    """ω̇ (rad/s²) by the backward difference, causal: row k from rows k − 1 and k (row 0: 0)."""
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


def _sph(x: FloatArray) -> FloatArray:
    return np.array([math.cos(x[0]) * math.cos(x[1]), math.cos(x[0]) * math.sin(x[1]), math.sin(x[0])])


AxisFit = tuple[FloatArray, FloatArray, float, FloatArray | None]


def _elbow_residual(p: FloatArray, rel: FloatArray, wrel: FloatArray, scale: float) -> FloatArray:
    """An elbow's residuals for axes p (j₁, j₂ in spherical angles): per row the relative rate off the
    plane of j₁ and R(rel) j₂, then (weighted by ``scale``, rad/s) how far the angle between the axes
    strays from its mean. The rate alone also fits other pairs of axes on some motions (the two long axes
    of an arm that flexes and turns in phases); only the true pair keeps its angle."""
    b = qt.rotate(rel, np.tile(_sph(p[2:]), (rel.shape[0], 1)))
    a1 = _sph(p[:2])
    nrm = np.cross(a1, b)
    rate = np.sum(nrm * wrel, axis=1) / np.maximum(np.linalg.norm(nrm, axis=1), 1e-6)
    if scale == 0.0:
        return rate
    dots = b @ a1
    return np.concatenate([rate, scale * (dots - dots.mean())])


ELBOW_STARTS = tuple(np.array([a, b, -a, b + 1.0]) for a in (0.3, -0.3) for b in (0.0, 1.5, 3.0, -1.5))
"""Cold starts of an elbow fit (spherical angles of j₁, j₂): the axes are not known in either frame."""


def _fit_elbow(rel: FloatArray, wrel: FloatArray, starts: list[FloatArray] | tuple[FloatArray, ...],
               max_nfev: int | None = None) -> list[Any]:
    """Least-squares fits of an elbow's axes to these relative orientations and rates (Huber, residuals
    of :func:`_elbow_residual`), one per start."""
    from scipy.optimize import least_squares

    scale = float(np.sqrt(np.mean(np.sum(wrel**2, axis=1))))

    def residual(p: FloatArray) -> FloatArray:
        return _elbow_residual(p, rel, wrel, scale)

    return [least_squares(residual, s0, loss="huber", f_scale=0.1, max_nfev=max_nfev) for s0 in starts]


def _sph_of(v: FloatArray) -> FloatArray:
    """The spherical angles of :func:`_sph` for the unit vector ``v``."""
    return np.array([math.asin(float(np.clip(v[2], -1.0, 1.0))), math.atan2(float(v[1]), float(v[0]))])


HINT_TIE = 2.0
"""Elbow fits within this factor of the best cost count as equally good: the axis hint chooses."""


def fit_axes(rel: FloatArray, w1: FloatArray, w2: FloatArray, dof: int,
             warm: FloatArray | None = None, hint2: FloatArray | None = None) -> AxisFit | None:
    """A hinge's axis (dof 1) or an elbow's flexion axis j₁ (frame 1) and pronation axis j₂ (frame 2)
    (dof 2) from the relative rate R(rel) ω₂ − ω₁ over the rows given, with rel the relative orientation in
    use: the hinge's as the rate's principal direction, the elbow's as the axes whose plane holds the rate
    (least squares, Huber; ``warm`` is the last fit's answer to start from). Returns (j₁, j₂, c, warm):
    for a hinge j₂ is its axis in frame 2 and c = 1, for an elbow c is cos of the angle between the two
    axes (the carrying angle's complement), held by the joint; None when the rows do not fit the joint
    (``AXIS_PLANAR``), with the warm start still returned through the last element when there was one.

    ``hint2`` (an elbow's): roughly where j₂ lies in frame 2 (the forearm's long axis from the N-pose). A
    motion that moves one degree of freedom at a time (flexion at one pronation, pronation at one
    flexion, as exercises do) fits the swapped pair as well — the pronation axis fixed in the upper arm,
    the flexion axis in the forearm —; among fits as good (``HINT_TIE``) the one whose j₂ is nearest the
    hint is taken. Without a warm start the fit tries several starts (and the hint's)."""
    wrel = qt.rotate(rel, w2) - w1
    moving = np.linalg.norm(wrel, axis=1) > 0.2
    rel, wrel = rel[moving], wrel[moving]
    if rel.shape[0] < 100:
        return None
    if dof == 1:
        _, sv, vt = np.linalg.svd(wrel, full_matrices=False)
        if sv[1] >= AXIS_PLANAR * sv[0]:
            return None
        a1 = vt[0]
        in2 = qt.rotate_inverse(rel, np.tile(a1, (rel.shape[0], 1)))
        a2 = in2.mean(axis=0)
        return a1, a2 / np.linalg.norm(a2), 1.0, None

    # the first fit searches from several starts; later ones start from the last answer, used or not
    starts = [warm] if warm is not None else list(ELBOW_STARTS)
    if warm is None and hint2 is not None:
        h = _sph_of(hint2 / np.linalg.norm(hint2))
        starts += [np.array([x[0], x[1], h[0], h[1]]) for x in ELBOW_STARTS]
    # a warm start is near its answer: a few evaluations do (the fit runs in the pipeline thread)
    sols = _fit_elbow(rel, wrel, starts, AXIS_EVALS if warm is not None else None)
    best = min(sols, key=lambda sol: sol.cost)
    if hint2 is not None:
        tied = [sol for sol in sols if sol.cost <= HINT_TIE * best.cost]
        best = max(tied, key=lambda sol: abs(float(_sph(sol.x[2:]) @ hint2)))
    rms = float(np.sqrt(np.mean(_elbow_residual(best.x, rel, wrel, 0.0)[: rel.shape[0]] ** 2)))
    a1, a2 = _sph(best.x[:2]), _sph(best.x[2:])
    if rms >= AXIS_PLANAR * float(np.sqrt(np.mean(np.sum(wrel**2, axis=1)))):
        return np.full(3, np.nan), np.full(3, np.nan), math.nan, best.x
    c = float(np.median(qt.rotate(rel, np.tile(a2, (rel.shape[0], 1))) @ a1))
    return a1, a2, c, best.x


# --- the per-sample kernel (numba) ----------------------------------------------------------------------
# The state of one pair, in one float array (indices below) so that the live and the batch path carry it
# between calls alike.
_T, _W1, _W2, _LP1, _LP2, _DELTA, _VAR, _REL, _P = 0, 1, 4, 7, 9, 11, 12, 13, 17
_HAVE_PREV, _FRESH, _STARTED, _TM, _WM1, _WM2, _DIFFUSE, _NORTH, _GRID = 26, 27, 28, 29, 30, 33, 36, 37, 38
GRID_BINS = 120
"""The acquisition's grid over δ: log-probabilities of this many headings (3° apart) …"""
GRID_FLOOR = -30.0
"""… none less likely than e^this times the most likely (the heading can be found again from anywhere)."""
OUTLIER = 0.05
"""The share of heading measurements taken to be another motion's (the joint moved unseen, an impact):
each measurement's likelihood is this much uniform, so that no single sample can decide."""
OUTSIDE_VAR = 0.3
"""rad²: what the probability of δ outside ±45° of its most likely heading adds to δ's variance."""
STATE_SIZE = _GRID + GRID_BINS
STARTED = _STARTED
"""Index in :attr:`JointTracker.state`: > 0 once the relative-orientation filter has taken over."""


def new_state(magnetometers: bool) -> FloatArray:
    """A pair's state before its first sample: δ = 0 ± ``MAG_PRIOR`` when both sensors are referenced to
    magnetic north, unknown (uniform) otherwise."""
    s = np.zeros(STATE_SIZE)
    if magnetometers:
        c = _grid_centres()
        s[_GRID:] = np.maximum(-0.5 * c**2 / MAG_PRIOR**2, GRID_FLOOR)
        _grid_summary(s)
    else:  # no heading is more likely than another (the turn starts as none)
        s[_DELTA], s[_VAR] = 0.0, math.pi**2
    s[_REL] = 1.0
    s[_FRESH] = 1.0
    s[_T] = math.nan
    s[_TM] = math.nan
    return s


@njit(cache=True)
def _mat(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@njit(cache=True)
def _qmul(a, b):
    return np.array(mul_s(a[0], a[1], a[2], a[3], b[0], b[1], b[2], b[3]))


@njit(cache=True)
def _qexp(v):
    return np.array(exp_s(v[0], v[1], v[2]))


@njit(cache=True)
def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


@njit(cache=True)
def _axis_residual(rel, w1, w2, a1, a2, c, dof, rate):
    """The joint's constraints on rel (0 for a perfect joint): a hinge's axis is one axis in both frames
    (j₁ × R j₂), its relative rate along it; an elbow keeps the angle between its axes (j₁·R j₂ − c) and its
    relative rate in their plane."""
    r = _mat(rel)
    b = r @ a2
    if dof == 1:
        return _cross(r @ w2 - w1, a1) if rate else _cross(a1, b)
    if rate:
        nrm = _cross(a1, b)
        nn = math.sqrt(nrm[0] ** 2 + nrm[1] ** 2 + nrm[2] ** 2)
        return np.array([np.sum(nrm * (r @ w2 - w1)) / max(nn, 1e-6), 0.0, 0.0])
    return np.array([np.sum(a1 * b) - c, 0.0, 0.0])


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
def _correct(s, y, h, var):
    """One Kalman correction of the relative orientation in the state: residual y ≈ H δθ, noise var."""
    p = s[_P:_P + 9].reshape(3, 3)
    m = y.shape[0]
    k = p @ h.T @ _inv(h @ p @ h.T + np.eye(m) * var)
    dx = k @ y
    rel = _qmul(_qexp(dx), s[_REL:_REL + 4])
    s[_REL:_REL + 4] = rel / math.sqrt(np.sum(rel * rel))
    p = (np.eye(3) - k @ h) @ p
    s[_P:_P + 9] = (0.5 * (p + p.T)).ravel()


@njit(cache=True)
def _axis_update(s, w1, w2, a1, a2, c, dof, rate, var):
    rel = s[_REL:_REL + 4].copy()
    e0 = _axis_residual(rel, w1, w2, a1, a2, c, dof, rate)
    h = np.zeros((3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = 1e-5
        h[:, k] = (_axis_residual(_qmul(_qexp(d), rel), w1, w2, a1, a2, c, dof, rate) - e0) / 1e-5
    m = 3 if dof == 1 else 1
    _correct(s, -e0[:m], h[:m].copy(), var)


@njit(cache=True)
def _rigid(w1, w2, r1, r2):
    """The two segments turn as one (the joint does not move), by what does not depend on the orientation
    between them: both rates are as fast, with the same vertical part in their own earth frames."""
    n1 = math.sqrt(np.sum(w1 * w1))
    n2 = math.sqrt(np.sum(w2 * w2))
    tol = RIGID_TOL + RIGID_SHARE * max(n1, n2)
    return abs(n1 - n2) < tol and abs(np.sum(r1[2] * w1) - np.sum(r2[2] * w2)) < tol


@njit(cache=True)
def _grid_centres():
    return (np.arange(GRID_BINS) + 0.5) * (2.0 * math.pi / GRID_BINS) - math.pi


@njit(cache=True)
def _grid_summary(s):
    """δ and its variance from the grid: the mean and spread around its most likely heading (±45°), the
    variance widened by the probability outside (a second candidate is not a known heading)."""
    g = s[_GRID:_GRID + GRID_BINS]
    k = int(np.argmax(g))
    width = 2.0 * math.pi / GRID_BINS
    near = GRID_BINS // 8
    total = np.sum(np.exp(g))
    mass = m1 = m2 = 0.0
    for j in range(-near, near + 1):
        p = math.exp(g[(k + j) % GRID_BINS])
        mass += p
        m1 += p * j * width
        m2 += p * (j * width) ** 2
    mean = m1 / mass
    d = (k + 0.5) * width - math.pi + mean
    s[_DELTA] = math.atan2(math.sin(d), math.cos(d))
    s[_VAR] = m2 / mass - mean**2 + width**2 / 12.0 + (1.0 - mass / total) * OUTSIDE_VAR


@njit(cache=True)
def _grid_diffuse(s):
    """Spread the grid by the heading's drift since the last measurement (``_DIFFUSE``, rad²), in passes
    of a three-point blur (each adds half a bin's width squared)."""
    width = 2.0 * math.pi / GRID_BINS
    step = 0.5 * width**2
    passes = min(int(s[_DIFFUSE] / step), GRID_BINS)
    if passes == 0:
        return
    s[_DIFFUSE] -= passes * step
    p = np.exp(s[_GRID:_GRID + GRID_BINS])
    for _ in range(passes):
        p = 0.5 * p + 0.25 * (np.roll(p, 1) + np.roll(p, -1))
    g = np.log(np.maximum(p, 1e-300))
    s[_GRID:_GRID + GRID_BINS] = np.maximum(g - np.max(g), GRID_FLOOR)


@njit(cache=True)
def _grid_measure(s, meas, var, counted):
    """The acquisition measures δ = ``meas`` (rad) with variance ``var``, one of ``counted`` correlated
    samples: its likelihood, a Gaussian mixed with ``OUTLIER`` of uniform, tempered by ``counted``."""
    _grid_diffuse(s)
    c = _grid_centres()
    v = var + (2.0 * math.pi / GRID_BINS) ** 2 / 12.0
    g = s[_GRID:_GRID + GRID_BINS]
    for k in range(GRID_BINS):
        e = math.atan2(math.sin(meas - c[k]), math.cos(meas - c[k]))
        like = (1.0 - OUTLIER) * math.exp(-0.5 * e * e / v) / math.sqrt(2.0 * math.pi * v) \
            + OUTLIER / (2.0 * math.pi)
        g[k] += math.log(like) / counted
    s[_GRID:_GRID + GRID_BINS] = np.maximum(g - np.max(g), GRID_FLOOR)
    _grid_summary(s)


@njit(cache=True)
def _heading(s, h1, h2, noise, counted):
    """The acquisition's measurement of the angle that turns h₂ onto h₁ (the horizontal parts of one
    vector in the two earth frames), of standard deviation ``noise``/‖h‖ (per axis)."""
    n1, n2 = math.sqrt(h1[0] ** 2 + h1[1] ** 2), math.sqrt(h2[0] ** 2 + h2[1] ** 2)
    meas = math.atan2(h2[0] * h1[1] - h2[1] * h1[0], h2[0] * h1[0] + h2[1] * h1[1])
    _grid_measure(s, meas, noise**2 / (n1 * n2), counted)


@njit(cache=True)
def _acquire_rigid(s, e1, e2, noise, counted):
    """Acquisition from both rates in their own earth frames while the joint does not move."""
    if e1[0] ** 2 + e1[1] ** 2 > RIGID_RATE**2 and e2[0] ** 2 + e2[1] ** 2 > RIGID_RATE**2:
        _heading(s, e1[:2], e2[:2], noise, counted)


@njit(cache=True)
def _acquire_joint(s, e1, e2, dtm, counted):
    """Acquisition from the joint-centre accelerations in their own earth frames, high-passed (a tilt
    error's gravity leak varies slowly)."""
    if s[_FRESH] > 0:
        s[_LP1:_LP1 + 2] = e1[:2]
        s[_LP2:_LP2 + 2] = e2[:2]
        s[_FRESH] = 0.0
    else:
        k = 1.0 - math.exp(-dtm / HIGH_PASS)
        s[_LP1:_LP1 + 2] += k * (e1[:2] - s[_LP1:_LP1 + 2])
        s[_LP2:_LP2 + 2] += k * (e2[:2] - s[_LP2:_LP2 + 2])
    h1 = e1[:2] - s[_LP1:_LP1 + 2]
    h2 = e2[:2] - s[_LP2:_LP2 + 2]
    if h1[0] ** 2 + h1[1] ** 2 > MIN_HORIZONTAL**2 and h2[0] ** 2 + h2[1] ** 2 > MIN_HORIZONTAL**2:
        _heading(s, h1, h2, ACC_NOISE, counted)


@njit(cache=True)
def _neg_skew(v):
    """−[u]×, the Jacobian of every vector measurement of the relative filter: with u = R(rel) v, a small
    turn δθ of rel moves it to R(exp(δθ) rel) v ≈ u + δθ × u = u − [u]× δθ."""
    return np.array([[0.0, v[2], -v[1]], [-v[2], 0.0, v[0]], [v[1], -v[0], 0.0]])


@njit(cache=True)
def _match(s, v1, v2, var):
    """The relative filter's correction by one vector seen by both sensors: v₁ = R(rel) v₂ (Huber-gated at
    ``GATE`` standard deviations)."""
    v = _mat(s[_REL:_REL + 4]) @ v2
    y = v1 - v
    h = _neg_skew(v)
    p = s[_P:_P + 9].reshape(3, 3)
    m2 = y @ _inv(h @ p @ h.T + np.eye(3) * var) @ y
    if m2 > GATE**2:
        y = y * (GATE / math.sqrt(m2))
    _correct(s, y, h, var)


@njit(cache=True)
def _track(t, w1, a1, q1, w2, a2, q2, lever, ax1, ax2, c, dof, magnetometers, orient, s, out_turn, out_rel,
           out_var, out_dw, north):
    """Advance the pair's state ``s`` over these samples (lever arms and axes fixed over them; NaN when
    not known yet). Writes per sample the turn it applies to sensor 2's own orientation (N, 4), the
    relative orientation in use (N, 4), the relative heading's variance and ω̇ of both sensors (N, 6, for
    the fits). A sample with a NaN leaves the estimate where it was (its uncertainty grows). ``orient``:
    apply the axes' angle constraint (the shadow filter, whose rows the axes are fitted on, does not)."""
    have_lever = np.isfinite(lever[0])
    have_axes = dof > 0 and np.isfinite(ax1[0])
    vert = np.zeros(3)
    r1, r2 = np.eye(3), np.eye(3)
    for i in range(t.shape[0]):
        gyro_ok = np.all(np.isfinite(w1[i])) and np.all(np.isfinite(w2[i])) and np.isfinite(t[i])
        meas_ok = (np.all(np.isfinite(a1[i])) and np.all(np.isfinite(a2[i])) and np.all(np.isfinite(q1[i]))
                   and np.all(np.isfinite(q2[i])))
        out_dw[i] = np.nan
        if not gyro_ok:  # rel cannot be predicted: it stays, and ω̇ restarts after the gap
            s[_HAVE_PREV] = 0.0
            s[_FRESH] = 1.0
        else:
            dt = max(t[i] - s[_T], 0.0) if np.isfinite(s[_T]) else 0.0
            if s[_HAVE_PREV] == 0:  # after a gap (or at the start): what happened unseen is uncertain
                s[_VAR] += (GAP_RATE * dt) ** 2
                s[_DIFFUSE] += (GAP_RATE * dt) ** 2
                s[_P:_P + 9] += (np.eye(3) * (GAP_RATE * dt) ** 2).ravel()
            else:
                s[_VAR] += HEADING_DRIFT**2 * dt
                s[_DIFFUSE] += HEADING_DRIFT**2 * dt
                if s[_STARTED] > 0 and dt > 0:  # both gyros predict rel: rel ← Δq₁* ⊗ rel ⊗ Δq₂
                    d1 = _qexp(s[_W1:_W1 + 3] * dt)
                    d2 = _qexp(s[_W2:_W2 + 3] * dt)
                    rel = _qmul(_qmul(np.array([d1[0], -d1[1], -d1[2], -d1[3]]), s[_REL:_REL + 4]), d2)
                    s[_REL:_REL + 4] = rel / math.sqrt(np.sum(rel * rel))
                    a = _mat(d1).T
                    p = s[_P:_P + 9].reshape(3, 3)
                    s[_P:_P + 9] = (a @ p @ a.T + np.eye(3) * (REL_DRIFT**2 * dt)).ravel()
            fresh = s[_HAVE_PREV] == 0 or dt <= 0
            dw1 = np.zeros(3) if fresh else (w1[i] - s[_W1:_W1 + 3]) / dt
            dw2 = np.zeros(3) if fresh else (w2[i] - s[_W2:_W2 + 3]) / dt
            if not fresh:
                out_dw[i, :3], out_dw[i, 3:] = dw1, dw2
            # measured at most every MEASURE_PERIOD: at 1 kHz successive samples say the same (their errors
            # are correlated over CORRELATION anyway), and the corrections are most of the cost
            dtm = t[i] - s[_TM] if np.isfinite(s[_TM]) else dt
            measure = not np.isfinite(s[_TM]) or dtm >= MEASURE_PERIOD
            counted = max(1.0, CORRELATION / max(dtm, 1e-9))  # one independent measurement per CORRELATION
            if measure and not fresh and np.isfinite(s[_TM]) and dtm > dt:
                # ω̇ over the whole interval since the last measurement: at 1 kHz a one-sample difference of
                # the gyro is mostly its noise
                dw1 = (w1[i] - s[_WM1:_WM1 + 3]) / dtm
                dw2 = (w2[i] - s[_WM2:_WM2 + 3]) / dtm
            if measure or fresh:  # the next interval starts here (after a gap: afresh)
                s[_TM] = t[i]
                s[_WM1:_WM1 + 3] = w1[i]
                s[_WM2:_WM2 + 3] = w2[i]
            if meas_ok and measure:  # both filters' orientations, for every measurement below
                r1[:, :] = _mat(q1[i])
                r2[:, :] = _mat(q2[i])
            if not meas_ok:
                s[_FRESH] = 1.0
            elif measure and not fresh:
                # the joint does not move: both gyros see one rotation (its heading between the frames)
                rigid = _rigid(w1[i], w2[i], r1, r2)
                # while the rate changes fast, samples a little apart in time differ by ω̇·RIGID_LAG
                lag = RIGID_LAG * max(math.sqrt(np.sum(dw1 * dw1)), math.sqrt(np.sum(dw2 * dw2)))
                rigid_noise = math.sqrt(RIGID_NOISE**2 + lag**2)
                if rigid and s[_STARTED] == 0:
                    _acquire_rigid(s, r1 @ w1[i], r2 @ w2[i], rigid_noise, counted)
                j1, j2 = a1[i], a2[i]
                if have_lever:
                    j1 = a1[i] + _cross(w1[i], _cross(w1[i], lever[:3])) + _cross(dw1, lever[:3])
                    j2 = a2[i] + _cross(w2[i], _cross(w2[i], lever[3:])) + _cross(dw2, lever[3:])
                    if s[_STARTED] == 0:
                        _acquire_joint(s, r1 @ j1, r2 @ j2, dtm, counted)
                if s[_STARTED] == 0 and s[_VAR] < ACQUIRED_SIGMA**2:  # the relative filter takes over
                    hd = 0.5 * s[_DELTA]
                    turn = np.array([math.cos(hd), 0.0, 0.0, math.sin(hd)])
                    c1 = np.array([q1[i, 0], -q1[i, 1], -q1[i, 2], -q1[i, 3]])
                    rel = _qmul(_qmul(c1, turn), q2[i])
                    s[_REL:_REL + 4] = rel / math.sqrt(np.sum(rel * rel))
                    vert[:] = r1[2]  # the vertical in sensor 1's frame
                    s[_P:_P + 9] = (np.eye(3) * TILT_SIGMA**2
                                    + (s[_VAR] - TILT_SIGMA**2) * np.outer(vert, vert)).ravel()
                    s[_STARTED] = 1.0
                if s[_STARTED] > 0 and have_lever:  # j₁ = R(rel) j₂
                    _match(s, j1, j2, JOINT_NOISE**2 * counted)
                if s[_STARTED] > 0 and rigid:  # ω₁ = R(rel) ω₂
                    _match(s, w1[i], w2[i], rigid_noise**2 * counted)
            if s[_STARTED] > 0 and meas_ok and measure:  # the own filters: their verticals (and norths) agree
                for axis in range(2 if magnetometers else 1):
                    row = 2 - 2 * axis  # the vertical (row 2), then north (row 0)
                    v = _mat(s[_REL:_REL + 4]) @ r2[row]
                    h = _neg_skew(v)
                    y = r1[row] - v
                    if row == 2:
                        _correct(s, y, h, OWN_TILT_NOISE**2 * counted)
                    elif not orient:  # the shadow (the joint alone): how far the norths disagree with it,
                        # beyond what its own uncertainty explains
                        s[_NORTH] += (1.0 - math.exp(-dtm / NORTH_WINDOW)) * (np.sum(y * y) - s[_NORTH])
                        p = s[_P:_P + 9].reshape(3, 3)
                        north[i] = max(s[_NORTH] - r1[2] @ p @ r1[2], 0.0)
                    elif np.isfinite(north[i]):  # the norths, as far as they have agreed with the joint
                        var = max(OWN_HEADING_NOISE**2, NORTH_TRUST**2 * north[i])
                        _correct(s, y, h, var * counted)
            if s[_STARTED] > 0 and have_axes and measure:
                if orient:
                    _axis_update(s, w1[i], w2[i], ax1, ax2, c, dof, False, AXIS_NOISE**2 * counted)
                _axis_update(s, w1[i], w2[i], ax1, ax2, c, dof, True, AXIS_RATE_NOISE**2 * counted)
            s[_W1:_W1 + 3] = w1[i]
            s[_W2:_W2 + 3] = w2[i]
            s[_T] = t[i]
            s[_HAVE_PREV] = 1.0
        c1 = np.array([q1[i, 0], -q1[i, 1], -q1[i, 2], -q1[i, 3]])
        if s[_STARTED] > 0:  # the turn: what rel does to sensor 2's own orientation, q₁ ⊗ rel ⊗ q₂*
            out_rel[i] = s[_REL:_REL + 4]
            c2 = np.array([q2[i, 0], -q2[i, 1], -q2[i, 2], -q2[i, 3]])
            out_turn[i] = _qmul(_qmul(q1[i], out_rel[i]), c2)
            if np.all(np.isfinite(q1[i])):
                vert[:] = _mat(q1[i])[2]
            p = s[_P:_P + 9].reshape(3, 3)
            out_var[i] = vert @ p @ vert
        else:  # acquiring: sensor 2's filter turned by δ
            hd = 0.5 * s[_DELTA]
            out_turn[i] = np.array([math.cos(hd), 0.0, 0.0, math.sin(hd)])
            out_rel[i] = _qmul(_qmul(c1, out_turn[i]), q2[i])
            out_var[i] = s[_VAR]
        if not gyro_ok and np.isfinite(s[_T]) and np.isfinite(t[i]):  # a gap: what may have happened unseen
            out_var[i] += (GAP_RATE * max(t[i] - s[_T], 0.0)) ** 2


HEADING_SEARCH = 10
"""Degrees between the trial headings of the axes' heading search (while acquiring)."""
SEARCH_SHARP = 4.0
"""The search's best heading counts only when its residual is this many times below any other local
minimum's."""
SEARCH_SIGMA = math.radians(10.0)
"""rad: the uncertainty of a heading the search found."""


def _hinge_cost(rel: FloatArray, w1: FloatArray, w2: FloatArray) -> float:
    """The share of the relative rate off its principal axis with these relative orientations (0 for a
    perfect hinge)."""
    wrel = qt.rotate(rel, w2) - w1
    wrel = wrel[np.linalg.norm(wrel, axis=1) > 0.2]
    if wrel.shape[0] < 100:
        return math.inf
    sv = np.linalg.svd(wrel, compute_uv=False)
    return float(math.sqrt((sv[1] ** 2 + sv[2] ** 2) / max(float(np.sum(sv**2)), 1e-12)))


def search_heading(rel: FloatArray, q1: FloatArray, w1: FloatArray, w2: FloatArray,
                   dof: int) -> tuple[float, float] | None:
    """While acquiring: the turn about the vertical (rad) of the relative orientations ``rel`` that makes
    the relative rate best fit a hinge (dof 1) or an elbow (dof 2), by trying headings every
    ``HEADING_SEARCH`` degrees (q1: sensor 1's own orientations, whose vertical the turn is about), with
    its variance; None when no heading stands out (``SEARCH_SHARP``): a hinge's plane or an elbow's
    axes that fit several headings say nothing."""
    turns = np.radians(np.arange(0.0, 360.0, HEADING_SEARCH))
    c1 = qt.conjugate(q1)

    def turned(a: float) -> FloatArray:
        return qt.multiply(qt.multiply(c1, qt.from_rotvec([0.0, 0.0, a])), qt.multiply(q1, rel))

    if dof == 1:
        costs = np.array([_hinge_cost(turned(a), w1, w2) for a in turns])
    else:
        wrel_rows = np.linalg.norm(w2, axis=1) + np.linalg.norm(w1, axis=1) > 0.2
        rel, q1, c1, w1, w2 = rel[wrel_rows], q1[wrel_rows], c1[wrel_rows], w1[wrel_rows], w2[wrel_rows]
        if rel.shape[0] < 100:
            return None
        warm = None
        costs = np.empty(turns.size)
        for k, a in enumerate(turns):  # each trial heading's best axes, from the last trial's
            r = turned(float(a))
            starts = [warm] if warm is not None else list(ELBOW_STARTS)
            sol = min(_fit_elbow(r, qt.rotate(r, w2) - w1, starts, 40), key=lambda z: z.cost)
            warm = sol.x
            costs[k] = sol.cost
    best = int(np.argmin(costs))
    if not np.isfinite(costs[best]):
        return None
    # the best heading must beat every other local minimum clearly: a joint's rate constraint also fits the
    # heading half a turn away in part (an axis taken the other way round), and a weak motion fits many
    n = costs.size
    minima = [k for k in range(n) if costs[k] <= costs[k - 1] and costs[k] <= costs[(k + 1) % n] and k != best
              and min(abs(k - best), n - abs(k - best)) > 2]
    if minima and costs[best] * SEARCH_SHARP > min(costs[k] for k in minima):
        return None
    # the minimum's neighbourhood: a parabola through the three trials around it
    lo, hi = costs[best - 1], costs[(best + 1) % costs.size]
    curv = lo + hi - 2.0 * costs[best]
    shift = 0.5 * (lo - hi) / curv if curv > 0 else 0.0
    turn = float(turns[best]) + math.radians(HEADING_SEARCH) * float(np.clip(shift, -0.5, 0.5))
    return math.atan2(math.sin(turn), math.cos(turn)), SEARCH_SIGMA**2


def _heading_measurement(s: FloatArray, turn: float, var: float) -> None:
    """The acquisition measures δ turned by ``turn`` with variance ``var``."""
    _grid_measure(s, float(s[_DELTA]) + turn, var, 1.0)


class _Window:
    """The last ``FIT_WINDOW`` s of a pair's samples for the fits (per row t, w1, w2, a1, a2, ω̇1, ω̇2,
    rel, q1), in a buffer that grows by doubling and drops its old rows only when full (appending a
    chunk copies the chunk, not the window)."""

    WIDTH = 27

    def __init__(self) -> None:
        self._buf = np.empty((1024, self.WIDTH))
        self._size = 0

    @property
    def rows(self) -> FloatArray:
        """The rows of the last ``FIT_WINDOW`` s."""
        data = self._buf[: self._size]
        if self._size == 0:
            return data
        return data[int(np.searchsorted(data[:, 0], data[-1, 0] - FIT_WINDOW)):]

    def append(self, rows: FloatArray) -> None:
        n = rows.shape[0]
        self._reserve(n)
        self._buf[self._size:self._size + n] = rows
        self._size += n

    def push(self, t: float, *parts: FloatArray) -> None:
        """One row, written in place: t, then the parts' values in the row's order."""
        self._reserve(1)
        row = self._buf[self._size]
        row[0] = t
        k = 1
        for v in parts:
            row[k:k + v.shape[0]] = v
            k += v.shape[0]
        self._size += 1

    def _reserve(self, n: int) -> None:
        if self._size + n > self._buf.shape[0]:
            kept = self.rows
            capacity = max(self._buf.shape[0], 2 * (kept.shape[0] + n))
            buf = np.empty((capacity, self.WIDTH))
            buf[: kept.shape[0]] = kept
            self._buf, self._size = buf, kept.shape[0]


class JointTracker:
    """The pair's tracker, fed sample by sample or in chunks (the same answer either way): the outputs of
    both sensors' own filters in, the relative orientation and its certainty out. It owns the lever arms,
    the axes and the filters' state; :func:`track_pair` is it run over a whole recording."""

    def __init__(self, joint: Joint = "2d", magnetometers: bool = False) -> None:
        if joint not in ("1d", "2d", "3d"):
            raise ValueError(f"joint must be '1d', '2d' or '3d', not {joint!r}")
        self.joint: Joint = joint
        self.dof = {"1d": 1, "2d": 2}.get(joint, 0)
        self.magnetometers = magnetometers
        self.state = new_state(magnetometers)
        self.shadow = new_state(magnetometers)
        """The same filter without the elbow's angle constraint: the axes are fitted on its rows. Fitted on
        the constrained filter's own rows, axes and estimate can hold each other a few degrees off (seen on
        the simulator: 7° where the shadow-fitted axes give 0.5°)."""
        self.lever = np.full(6, np.nan)
        self.axis1, self.axis2, self.carrying = np.full(3, np.nan), np.full(3, np.nan), math.nan
        self._warm: FloatArray | None = None
        self._window = _Window()
        # one-sample buffers of :meth:`step`: t, w1, a1, q1, w2, a2, q2 in; rel, variance, ω̇ out
        self._one = [np.zeros(1)] + [np.zeros((1, k)) for k in (3, 3, 4, 3, 3, 4)]
        self._turn1, self._rel1 = np.zeros((1, 4)), np.zeros((1, 4))
        self._shadow1 = np.zeros((1, 4)), np.zeros((1, 4)), np.zeros(1)
        self._var1, self._dw1, self._north1 = np.zeros(1), np.zeros((1, 6)), np.zeros(1)
        self._gap = REFIT
        self._next_lever = math.nan
        self._next_axes = math.nan
        self._started_at = math.nan  # about when the relative filter took over (the first fit after)
        self._hint2: FloatArray | None = None
        self._next_quick = -math.inf
        self._quick_from = -math.inf  # window rows after this time are not in the quick axis's sums yet
        self._quick = np.zeros((3, 3))  # Σ w⊥ w⊥ᵀ dt of the flexing rows (rad²/s)
        self._quick_time = 0.0  # s of flexing rows in it
        self.quick_axis = np.full(3, np.nan)
        """An elbow's flexion axis in sensor 1's frame from its first flexions, before the axes are fitted:
        the main direction of the relative rate once the pronation axis (the hint) is taken out of it.
        Only the limb calibration uses it (its facing and humerus axis, :meth:`flexion_axis`), not the
        filter."""

    def update(self, t: FloatArray, w1: FloatArray, a1: FloatArray, q1: FloatArray, w2: FloatArray,
               a2: FloatArray, q2: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Take N samples of both sensors at common times ``t``: their rates with the filters' bias
        removed (rad/s), accelerations (m/s²) and orientations (each sensor → its own earth frame; NaN
        where the filter has none yet). Returns, per sample: the turn the joint applies to sensor 2's own
        orientation (N, 4; sensor 2 through the joint is turn ⊗ q₂, in sensor 1's earth frame), the
        relative heading's variance (N,) (rad²), the lever arms (N, 6) and the axes (N, 6) in use."""
        n = t.shape[0]
        turn, rel, var = np.empty((n, 4)), np.empty((n, 4)), np.empty(n)
        dw = np.empty((n, 6))
        levers, axes = np.empty((n, 6)), np.empty((n, 6))
        if n == 0:
            return turn, var, levers, axes
        if math.isnan(self._next_lever):
            self._next_lever, self._next_axes = t[0] + REFIT, t[0] + 2 * AXIS_REFIT
        i = 0
        while i < n:
            due = self._due()
            j = i + int(np.searchsorted(t[i:], due))
            if j > i:
                seg = slice(i, j)
                args = (t[seg], w1[seg], a1[seg], q1[seg], w2[seg], a2[seg], q2[seg], self.lever, self.axis1,
                        self.axis2, self.carrying, self.dof, self.magnetometers)
                shadow = np.empty((j - i, 4)), np.empty((j - i, 4)), np.empty(j - i)
                north = np.full(j - i, np.nan)
                _track(*args, False, self.shadow, *shadow, dw[seg], north)
                _track(*args, True, self.state, turn[seg], rel[seg], var[seg], dw[seg], north)
                levers[seg], axes[seg] = self.lever, np.concatenate([self.axis1, self.axis2])
                self._window.append(np.column_stack([t[seg], w1[seg], w2[seg], a1[seg], a2[seg], dw[seg],
                                                     shadow[1], q1[seg]]))
            if j < n:  # a fit is due at sample j: on the samples before it
                if t[j] >= self._next_lever:
                    self._fit_levers()
                    self._next_lever = t[j] + self._gap
                if self.dof and t[j] >= self._next_axes:
                    self._fit_axes()
                    self._next_axes = t[j] + AXIS_REFIT
                if self._quick_due() <= t[j]:
                    self._update_quick_axis()
                    self._next_quick = t[j] + QUICK_PERIOD
            i = j
        return turn, var, levers, axes

    def window_rows(self, rate: float = AXIS_RATE) -> tuple[FloatArray, FloatArray]:
        """The recent motion as the tracker has it: sensor 1's orientation and sensor 2's through the
        joint, (M, 4) each, the last ``FIT_WINDOW`` s at about ``rate`` Hz (for a calibration to check
        itself against)."""
        rows = self._rows(rate)
        rows = rows[np.all(np.isfinite(rows[:, 19:27]), axis=1)]
        q1 = qt.normalize(rows[:, 23:27])
        return q1, qt.multiply(q1, qt.normalize(rows[:, 19:23]))

    def set_axis_hint(self, axis2: npt.ArrayLike) -> None:
        """Where an elbow's pronation axis roughly lies in sensor 2's frame (the forearm's long axis, from
        the N-pose); the next axis fit starts afresh with it (see :func:`fit_axes`)."""
        self._hint2 = np.asarray(axis2, dtype=np.float64) / float(np.linalg.norm(axis2))
        self._warm = None

    def step(self, t: float, w1: npt.ArrayLike, a1: npt.ArrayLike, q1: npt.ArrayLike, w2: npt.ArrayLike,
             a2: npt.ArrayLike, q2: npt.ArrayLike) -> tuple[FloatArray, float]:
        """One sample (the live path, per forearm sample): :meth:`update` of one row; returns the turn
        (4,) and the relative heading's variance."""
        if not t < self._due():  # a fit is due (or the first sample): the general path
            rows = [np.asarray(v, dtype=np.float64).reshape(1, -1) for v in (w1, a1, q1, w2, a2, q2)]
            turn, var, _, _ = self.update(np.array([t], dtype=np.float64), *rows)
            return turn[0], float(var[0])
        one = self._one
        one[0][0] = t
        for k, v in enumerate((w1, a1, q1, w2, a2, q2), start=1):
            one[k][0] = v
        args = (*one, self.lever, self.axis1, self.axis2, self.carrying, self.dof, self.magnetometers)
        self._north1[0] = math.nan
        _track(*args, False, self.shadow, self._shadow1[0], self._shadow1[1], self._shadow1[2], self._dw1,
               self._north1)
        _track(*args, True, self.state, self._turn1, self._rel1, self._var1, self._dw1, self._north1)
        self._window.push(t, one[1][0], one[4][0], one[2][0], one[5][0], self._dw1[0], self._shadow1[1][0],
                          one[3][0])
        return self._turn1[0].copy(), float(self._var1[0])

    def flexion_axis(self) -> FloatArray | None:
        """An elbow's flexion axis in sensor 1's frame as best known (sign arbitrary): the fitted one, else
        the quick one from the first flexions; None before either (or for another joint)."""
        if self.dof != 2:
            return None
        for axis in (self.axis1, self.quick_axis):
            if np.isfinite(axis).all():
                return axis
        return None

    def _quick_due(self) -> float:
        """When the quick flexion axis updates next (never once the axes are fitted, or for another joint)."""
        return self._next_quick if self.dof == 2 and not np.isfinite(self.axis1).all() else math.inf

    def _due(self) -> float:
        """The sample time of the next fit or update that runs between samples."""
        return min(self._next_lever, self._next_axes if self.dof else math.inf, self._quick_due())

    def _update_quick_axis(self) -> None:
        """Add the flexing rows since the last update to the quick axis's sums (rows of the relative filter
        only: the acquisition's relative orientation is too rough), then take their main direction if it
        is a single axis."""
        rows = self._window.rows
        rows = rows[rows[:, 0] > self._quick_from]
        if rows.shape[0] < 2:
            return
        self._quick_from = float(rows[-1, 0])
        if self.state[_STARTED] == 0:
            return
        rows = rows[np.all(np.isfinite(rows[:, 1:7]), axis=1) & np.all(np.isfinite(rows[:, 19:23]), axis=1)]
        rel = qt.normalize(rows[:, 19:23])
        wrel = qt.rotate(rel, rows[:, 4:7]) - rows[:, 1:4]
        if self._hint2 is not None:  # pronation turns about the forearm's long axis: not flexion
            b = qt.rotate(rel, np.tile(self._hint2, (rel.shape[0], 1)))
            wrel = wrel - np.sum(wrel * b, axis=1)[:, None] * b
        flexing = np.linalg.norm(wrel, axis=1) > QUICK_RATE
        if rows.shape[0] > 1:
            dt = float(np.median(np.diff(rows[:, 0])))
            self._quick += dt * wrel[flexing].T @ wrel[flexing]
            self._quick_time += dt * int(flexing.sum())
        if self._quick_time < QUICK_MOTION:
            return
        vals, vecs = np.linalg.eigh(self._quick)
        if vals[1] < QUICK_PLANAR * vals[2]:
            self.quick_axis = vecs[:, 2].copy()

    def _rows(self, rate: float) -> FloatArray:
        """The window's rows decimated to about ``rate`` Hz."""
        rows = self._window.rows
        if rows.shape[0] < 2:
            return rows
        period = float(np.median(np.diff(rows[:, 0])))
        return rows[:: max(1, round(1.0 / (rate * period))) if period > 0 else 1]

    def _fit_levers(self) -> None:
        rows = self._rows(FIT_RATE)
        rows = rows[np.all(np.isfinite(rows[:, 1:17]), axis=1)]
        if rows.shape[0] < 2:
            return
        w1, w2, a1, a2 = rows[:, 1:4], rows[:, 4:7], rows[:, 7:10], rows[:, 10:13]
        k1, k2 = _gamma(w1, rows[:, 13:16]), _gamma(w2, rows[:, 16:19])
        moving = np.linalg.norm(w1, axis=1) + np.linalg.norm(w2, axis=1) > 0.3
        period = float(np.median(np.diff(rows[:, 0])))
        if moving.sum() * period < FIT_MOTION:
            return
        x = None if not np.all(np.isfinite(self.lever)) else self.lever
        fit = fit_levers(a1[moving], k1[moving], a2[moving], k2[moving], x)
        if fit is not None:
            steady = x is not None and float(np.linalg.norm(fit - x)) < LEVER_STEADY
            self._gap = min(2.0 * self._gap, REFIT_MAX) if steady else REFIT
            self.lever = fit

    def _fit_axes(self) -> None:
        rows = self._rows(AXIS_RATE)
        rows = rows[np.all(np.isfinite(rows), axis=1)]
        if rows.shape[0] > AXIS_ROWS:
            rows = rows[np.linspace(0, rows.shape[0] - 1, AXIS_ROWS).astype(int)]
        if rows.shape[0] < 100:
            return
        if self.state[_STARTED] > 0:
            if math.isnan(self._started_at):
                self._started_at = float(rows[-1, 0])
            # the axes from the relative filter's own rows only: rows from the acquisition carry its
            # heading error, which axes fitted on them would hand back to the filter
            rows = rows[rows[:, 0] >= self._started_at]
            if rows.shape[0] < 100:
                return
        rel = qt.normalize(rows[:, 19:23])
        if self.state[_STARTED] == 0:  # acquiring: the axes may tell the heading the accelerations do not
            found = search_heading(rel, qt.normalize(rows[:, 23:27]), rows[:, 1:4], rows[:, 4:7], self.dof)
            if found is not None:
                turn, var = found
                _heading_measurement(self.state, turn, var)
                _heading_measurement(self.shadow, turn, var)
                rel = qt.multiply(qt.multiply(qt.conjugate(rows[:, 23:27]), qt.from_rotvec([0.0, 0.0, turn])),
                                  qt.multiply(rows[:, 23:27], rel))
        fit = fit_axes(rel, rows[:, 1:4], rows[:, 4:7], self.dof, self._warm, self._hint2)
        if fit is None:
            return
        a1, a2, c, self._warm = fit
        if np.all(np.isfinite(a1)):
            self.axis1, self.axis2, self.carrying = a1, a2, c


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
    """Both sensors' orientations in one earth frame, the orientation between them carried by the joint.

    ``t`` (N,) s, common to both sensors; ``gyr`` rad/s, ``acc`` m/s², ``mag`` in any unit or None (6D:
    without ``params``, the filters test the field's magnitude as a share, :func:`unit_free`). ``joint``
    is the joint's degrees of freedom: every joint has a centre (the acceleration constraint); a hinge
    (``"1d"``) and an elbow (``"2d"``) also have axes, fitted from the motion. Causal: AGOF per sensor, then
    :class:`JointTracker` over the samples in order."""
    if joint not in ("1d", "2d", "3d"):
        raise ValueError(f"joint must be '1d', '2d' or '3d', not {joint!r}")
    times = np.asarray(t, dtype=np.float64).reshape(-1)
    g1, a1, g2, a2 = (np.asarray(v, dtype=np.float64) for v in (gyr1, acc1, gyr2, acc2))
    p = params or AgofParams()
    if params is None and mag1 is not None and mag2 is not None:
        p = unit_free(p)
    r1 = agof_batch(times, g1, a1, mag1, p)
    r2 = agof_batch(times, g2, a2, mag2, p)
    q1 = np.where(r1.initialised[:, None], r1.quat, np.nan)
    q2 = np.where(r2.initialised[:, None], r2.quat, np.nan)
    tracker = JointTracker(joint, magnetometers=mag1 is not None and mag2 is not None)
    turn, var, levers, axes = tracker.update(times, g1 - r1.bias, a1, q1, g2 - r2.bias, a2, q2)
    return pair_result(r1.quat, r2.quat, turn, var, levers, axes)


EARTH_FIELD = 50.0
"""µT: a typical field strength, against which ``eps_mag`` is made a share (:func:`unit_free`)."""


def unit_free(params: AgofParams) -> AgofParams:
    """``params`` with the magnetometer's magnitude test as a share of the field at start (``eps_mag`` of
    a typical ``EARTH_FIELD``: 4 % for 2 µT) unless it already is one: a board's magnetometer in
    arbitrary units is then tested as one in µT."""
    if params.eps_mag_rel is not None:
        return params
    return dataclasses.replace(params, eps_mag_rel=params.eps_mag / EARTH_FIELD)


def joint_quat(q2: FloatArray, turn: FloatArray) -> FloatArray:
    """Sensor 2's orientation through the joint: the tracker's turn ⊗ its own q₂; one sample, for the live
    path (:func:`pair_result` is the same over arrays)."""
    return np.array(mul_s(float(turn[0]), float(turn[1]), float(turn[2]), float(turn[3]),
                          float(q2[0]), float(q2[1]), float(q2[2]), float(q2[3])))


def pair_result(q1: FloatArray, q2: FloatArray, turn: FloatArray, var: FloatArray, levers: FloatArray,
                axes: FloatArray) -> PairResult:
    """The :class:`PairResult` of the tracker's outputs (:meth:`JointTracker.update`) and both sensors' own
    orientations."""
    quat2 = qt.multiply(turn, q2)  # no sign change: an identity turn leaves q₂ exactly as it was
    offset = qt.twist_z(turn)
    sigma = np.sqrt(var)
    return PairResult(quat1=q1, quat2=quat2, heading_offset=offset, heading_sigma=sigma,
                      converged=sigma < CONVERGED_SIGMA, lever1=levers[:, :3], lever2=levers[:, 3:],
                      axis1=axes[:, :3], axis2=axes[:, 3:])


_compiled = threading.Event()
_compiling: threading.Thread | None = None
_compile_lock = threading.Lock()


def _compile() -> None:
    q = np.array([1.0, 0.0, 0.0, 0.0])
    g = np.array([0.0, 0.0, 9.81])
    tracker = JointTracker("2d")
    for k in range(3):
        tracker.step(0.01 * k, np.zeros(3), g, q, np.zeros(3), g, q)
    joint_quat(q, q)
    _compiled.set()


def compiled() -> threading.Event:
    """Set once the tracker's compiled kernel is loaded; the first call starts loading it in a background
    thread (on a fresh install numba compiles it, which takes tens of seconds; afterwards it loads from
    its cache in about a second). The live path tracks the pair only once it is set, so the app never
    waits for it."""
    global _compiling
    with _compile_lock:
        if _compiling is None:
            _compiling = threading.Thread(target=_compile, name="joints-compile", daemon=True)
            _compiling.start()
    return _compiled
