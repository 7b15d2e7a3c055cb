"""A hinge's axis or an elbow's flexion and pronation axes from the relative rate, and, while the relative
heading is not known, the heading that makes the relative rate fit the joint best (:func:`search_heading`)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.joints.params import AXIS_EVALS, AXIS_PLANAR

FloatArray = npt.NDArray[np.float64]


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
