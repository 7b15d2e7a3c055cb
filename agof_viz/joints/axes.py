"""A hinge's axis or an elbow's flexion and pronation axes from the relative rate, and, while the relative
heading is not known, the heading that makes the relative rate fit the joint best (:func:`search_heading`)."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from numba import njit

from agof_viz import quaternion as qt
from agof_viz.joints.params import AXIS_EVALS, AXIS_PLANAR
from agof_viz.quaternion import rotate_s

FloatArray = npt.NDArray[np.float64]


def _sph(x: FloatArray) -> FloatArray:
    return np.array([math.cos(x[0]) * math.cos(x[1]), math.cos(x[0]) * math.sin(x[1]), math.sin(x[0])])


AxisFit = tuple[FloatArray, FloatArray, float, FloatArray | None]


@njit(cache=True)
def _residual(p, rel, wrel, scale, out):
    """:func:`_elbow_residual` into ``out`` (n rows of rate, then n of angle when ``scale`` > 0)."""
    n = rel.shape[0]
    c0, c1 = math.cos(p[0]), math.cos(p[2])
    a1x, a1y, a1z = c0 * math.cos(p[1]), c0 * math.sin(p[1]), math.sin(p[0])
    a2x, a2y, a2z = c1 * math.cos(p[3]), c1 * math.sin(p[3]), math.sin(p[2])
    mean = 0.0
    for i in range(n):
        bx, by, bz = rotate_s(rel[i, 0], rel[i, 1], rel[i, 2], rel[i, 3], a2x, a2y, a2z)
        nx, ny, nz = a1y * bz - a1z * by, a1z * bx - a1x * bz, a1x * by - a1y * bx
        out[i] = (nx * wrel[i, 0] + ny * wrel[i, 1] + nz * wrel[i, 2]) / max(math.sqrt(nx * nx + ny * ny
                                                                                      + nz * nz), 1e-6)
        if scale != 0.0:
            d = bx * a1x + by * a1y + bz * a1z
            out[n + i] = d
            mean += d
    if scale != 0.0:
        mean /= n
        for i in range(n):
            out[n + i] = scale * (out[n + i] - mean)


def _elbow_residual(p: FloatArray, rel: FloatArray, wrel: FloatArray, scale: float) -> FloatArray:
    """An elbow's residuals for axes p (j₁, j₂ in spherical angles): per row the relative rate off the
    plane of j₁ and R(rel) j₂, then (weighted by ``scale``, rad/s) how far the angle between the axes
    strays from its mean. The rate alone also fits other pairs of axes on some motions (the two long axes
    of an arm that flexes and turns in phases); only the true pair keeps its angle."""
    out = np.empty(rel.shape[0] * (1 if scale == 0.0 else 2))
    _residual(np.asarray(p, dtype=np.float64), np.ascontiguousarray(rel), np.ascontiguousarray(wrel),
              float(scale), out)
    return out


ELBOW_STARTS = tuple(np.array([a, b, -a, b + 1.0]) for a in (0.3, -0.3) for b in (0.0, 1.5, 3.0, -1.5))
"""Cold starts of an elbow fit (spherical angles of j₁, j₂): the axes are not known in either frame."""
HUBER_SCALE = 0.1
"""rad/s: residuals beyond this count linearly in an elbow fit (Huber's loss)."""
_EPS = float(np.finfo(np.float64).eps)


@njit(cache=True)
def _huber(f, fs, rho0, rho1, rho2):
    """Huber's ρ(z), ρ'(z), ρ''(z) of z = (f/fs)², scaled as scipy's ``least_squares`` does; the cost."""
    total = 0.0
    for i in range(f.shape[0]):
        z = (f[i] / fs) ** 2
        if z <= 1.0:
            rho0[i], rho1[i], rho2[i] = z * fs * fs, 1.0, 0.0
        else:
            r = math.sqrt(z)
            rho0[i], rho1[i], rho2[i] = (2.0 * r - 1.0) * fs * fs, 1.0 / r, -0.5 / (z * r) / (fs * fs)
        total += rho0[i]
    return 0.5 * total


@njit(cache=True)
def _jacobian(x, f, rel, wrel, scale, jac, work):
    """Forward differences of the residuals at x (``f``), with scipy's steps (√ε · max(1, |x|))."""
    h = math.sqrt(_EPS)
    for j in range(x.shape[0]):
        x1 = x.copy()
        step = h * (1.0 if x[j] >= 0 else -1.0) * max(1.0, abs(x[j]))
        x1[j] = x[j] + step
        _residual(x1, rel, wrel, scale, work)
        dx = x1[j] - x[j]
        for i in range(f.shape[0]):
            jac[i, j] = (work[i] - f[i]) / dx


@njit(cache=True)
def _robust(jac, f, rho1, rho2):
    """Jacobian and residuals scaled for the robust loss (scipy's ``scale_for_robust_loss_function``)."""
    for i in range(f.shape[0]):
        s = rho1[i] + 2.0 * rho2[i] * f[i] ** 2
        s = math.sqrt(max(s, _EPS))
        f[i] *= rho1[i] / s
        for j in range(jac.shape[1]):
            jac[i, j] *= s


@njit(cache=True)
def _trust_step(suf, s2, v, m, delta, alpha):
    """The trust-region step of scipy's ``solve_lsq_trust_region`` (Moré's method) from the eigen-
    decomposition of JᵀJ = V diag(s²) Vᵀ (s², descending; suf = Vᵀ Jᵀ f = s Uᵀ f) instead of J's SVD (the
    same numbers for a well-conditioned J, without the m × 4 SVD): the step and its Levenberg-Marquardt
    parameter."""
    n = s2.shape[0]
    full_rank = m >= n and s2[-1] > 0.0 and math.sqrt(s2[-1]) > _EPS * m * math.sqrt(max(s2[0], 0.0))
    if full_rank:
        p = -v @ (suf / s2)
        if math.sqrt(np.sum(p * p)) <= delta:
            return p, 0.0
    upper = math.sqrt(np.sum(suf * suf)) / delta
    lower = 0.0
    if full_rank:
        pn = math.sqrt(np.sum(suf**2 / s2**2))
        lower = -(pn - delta) / (-np.sum(suf**2 / s2**3) / pn)
    if not full_rank and alpha == 0:
        alpha = max(0.001 * upper, math.sqrt(lower * upper))
    for _ in range(10):
        if alpha < lower or alpha > upper:
            alpha = max(0.001 * upper, math.sqrt(lower * upper))
        denom = s2 + alpha
        pn = math.sqrt(np.sum((suf / denom) ** 2))
        phi = pn - delta
        dphi = -np.sum(suf**2 / denom**3) / pn
        if phi < 0:
            upper = alpha
        ratio = phi / dphi
        lower = max(lower, alpha - ratio)
        alpha -= (phi + delta) * ratio / delta
        if abs(phi) < 0.01 * delta:
            break
    p = -v @ (suf / (s2 + alpha))
    p *= delta / math.sqrt(np.sum(p * p))
    return p, alpha


@njit(cache=True)
def _normal(jac, f, a, g):
    """a = JᵀJ and g = Jᵀf (the gradient), in place."""
    n = jac.shape[1]
    a[:, :] = 0.0
    g[:] = 0.0
    for i in range(f.shape[0]):
        for r in range(n):
            g[r] += jac[i, r] * f[i]
            for c in range(r, n):
                a[r, c] += jac[i, r] * jac[i, c]
    for r in range(n):
        for c in range(r):
            a[r, c] = a[c, r]


@njit(cache=True)
def _least_squares(x0, rel, wrel, scale, max_nfev):
    """scipy's ``least_squares(method="trf", loss="huber", f_scale=HUBER_SCALE)`` (forward-difference
    Jacobian, exact trust-region solver, tolerances 1e-8) of :func:`_residual`, compiled: the same steps,
    so the same answers (costs within 1e-12 of scipy's). Returns the axes' spherical angles and the robust
    cost."""
    tol = 1e-8
    fs = HUBER_SCALE
    m = rel.shape[0] * (1 if scale == 0.0 else 2)
    f, f_new, work = np.empty(m), np.empty(m), np.empty(m)
    rho0, rho1, rho2 = np.empty(m), np.empty(m), np.empty(m)
    jac = np.empty((m, x0.shape[0]))
    x = x0.copy()
    _residual(x, rel, wrel, scale, f)
    nfev = 1
    _jacobian(x, f, rel, wrel, scale, jac, work)
    cost = _huber(f, fs, rho0, rho1, rho2)
    _robust(jac, f, rho1, rho2)
    a, g = np.empty((x0.shape[0], x0.shape[0])), np.empty(x0.shape[0])
    _normal(jac, f, a, g)
    delta = math.sqrt(np.sum(x0 * x0))
    if delta == 0:
        delta = 1.0
    alpha = 0.0
    done = False
    while True:
        if np.max(np.abs(g)) < tol:
            done = True
        if done or nfev == max_nfev:
            break
        lam, vec = np.linalg.eigh(a)
        s2, v = lam[::-1].copy(), vec[:, ::-1].copy()  # descending, as an SVD's
        suf = v.T @ g
        reduction = -1.0
        cost_new = cost
        x_new = x
        while reduction <= 0 and nfev < max_nfev:
            step, alpha = _trust_step(suf, s2, v, m, delta, alpha)
            predicted = -(0.5 * (step @ (a @ step)) + np.sum(step * g))
            x_new = x + step
            _residual(x_new, rel, wrel, scale, f_new)
            nfev += 1
            step_norm = math.sqrt(np.sum(step * step))
            if not np.all(np.isfinite(f_new)):
                delta = 0.25 * step_norm
                continue
            cost_new = _huber(f_new, fs, work, rho1, rho2)
            reduction = cost - cost_new
            if predicted > 0:
                ratio = reduction / predicted
            elif predicted == 0 and reduction == 0:
                ratio = 1.0
            else:
                ratio = 0.0
            delta_new = delta
            if ratio < 0.25:
                delta_new = 0.25 * step_norm
            elif ratio > 0.75 and step_norm > 0.95 * delta:
                delta_new = 2.0 * delta
            ftol_ok = reduction < tol * cost and ratio > 0.25
            xtol_ok = step_norm < tol * (tol + math.sqrt(np.sum(x * x)))
            if ftol_ok or xtol_ok:
                done = True
                break
            alpha *= delta / delta_new
            delta = delta_new
        if reduction > 0:
            x = x_new
            f[:] = f_new
            cost = cost_new
            _jacobian(x, f, rel, wrel, scale, jac, work)
            _huber(f, fs, rho0, rho1, rho2)
            _robust(jac, f, rho1, rho2)
            _normal(jac, f, a, g)
    return x, cost


@njit(cache=True)
def _elbow_fits(rel, wrel, starts, max_nfev):
    """One elbow fit per row of ``starts``: (k, 4) answers and (k,) costs."""
    scale = math.sqrt(np.sum(wrel * wrel) / wrel.shape[0])
    xs = np.empty_like(starts)
    costs = np.empty(starts.shape[0])
    for k in range(starts.shape[0]):
        x, c = _least_squares(starts[k], rel, wrel, scale, max_nfev)
        xs[k] = x
        costs[k] = c
    return xs, costs


def _fit_elbow(rel: FloatArray, wrel: FloatArray, starts: list[FloatArray] | tuple[FloatArray, ...],
               max_nfev: int | None = None) -> tuple[FloatArray, FloatArray]:
    """Least-squares fits of an elbow's axes to these relative orientations and rates (Huber, residuals
    of :func:`_elbow_residual`), one per start: the answers (k, 4) and their costs (k,)."""
    rel, wrel = (np.ascontiguousarray(v, dtype=np.float64) for v in (rel, wrel))
    return _elbow_fits(rel, wrel, np.array(starts, dtype=np.float64), 400 if max_nfev is None else max_nfev)


@njit(cache=True)
def finite_rows(rows: FloatArray) -> FloatArray:
    """The rows of ``rows`` without a NaN (a copy)."""
    keep = np.empty(rows.shape[0], dtype=np.bool_)
    for i in range(rows.shape[0]):
        keep[i] = np.all(np.isfinite(rows[i]))
    return rows[keep]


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
    axes (the carrying angle's complement), held by the joint; NaN axes when the rows do not fit the joint
    (``AXIS_PLANAR``) or two pairs of axes fit them alike, with the warm start still returned through the
    last element when there was one; None when too few rows move.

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
        if sv[1] >= AXIS_PLANAR * sv[0]:  # the relative rate turns about more than one axis: no hinge's
            return np.full(3, np.nan), np.full(3, np.nan), math.nan, None
        a1 = vt[0]
        in2 = qt.rotate_inverse(rel, np.tile(a1, (rel.shape[0], 1)))
        a2 = in2.mean(axis=0)
        return a1, a2 / np.linalg.norm(a2), 1.0, None

    # without a warm start the fit searches from several starts (the tracker gives none until its lock is
    # confirmed: a first fit on motion that moved one degree of freedom at a time can land in another
    # minimum, 72° off on rig 2d/196, which fits started only from it would keep)
    starts = [warm] if warm is not None else list(ELBOW_STARTS)
    if warm is None and hint2 is not None:
        h = _sph_of(hint2 / np.linalg.norm(hint2))
        starts += [np.array([x[0], x[1], h[0], h[1]]) for x in ELBOW_STARTS]
    # a warm start is near its answer: a few evaluations do (the fit runs in the pipeline thread)
    xs, costs = _fit_elbow(rel, wrel, starts, AXIS_EVALS if warm is not None else None)
    best = int(np.argmin(costs))
    tied = [k for k in range(costs.size) if costs[k] <= HINT_TIE * costs[best]]
    if hint2 is not None:
        best = max(tied, key=lambda k: abs(float(_sph(xs[k, 2:]) @ hint2)))
    elif any(min(abs(float(_sph(xs[k, :2]) @ _sph(xs[best, :2]))),
                 abs(float(_sph(xs[k, 2:]) @ _sph(xs[best, 2:])))) < math.cos(AXES_APART) for k in tied):
        # another pair of axes fits as well and nothing tells them apart: neither is the joint's (yet)
        return np.full(3, np.nan), np.full(3, np.nan), math.nan, xs[best].copy()
    x = xs[best].copy()
    rms = float(np.sqrt(np.mean(_elbow_residual(x, rel, wrel, 0.0) ** 2)))
    a1, a2 = _sph(x[:2]), _sph(x[2:])
    if rms >= AXIS_PLANAR * float(np.sqrt(np.mean(np.sum(wrel**2, axis=1)))):
        return np.full(3, np.nan), np.full(3, np.nan), math.nan, x
    c = float(np.median(qt.rotate(rel, np.tile(a2, (rel.shape[0], 1))) @ a1))
    return a1, a2, c, x


AXES_APART = math.radians(20.0)
"""rad: two fits whose flexion or pronation axes are this far apart (sign aside) are different answers."""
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
            xs, fit_costs = _fit_elbow(r, qt.rotate(r, w2) - w1, starts, 40)
            warm = xs[int(np.argmin(fit_costs))].copy()
            costs[k] = float(np.min(fit_costs))
    best = int(np.argmin(costs))
    if not np.isfinite(costs[best]):
        return None
    # every heading farther than 30° must fit clearly worse: a joint's rate constraint also fits the heading
    # half a turn away in part (an axis taken the other way round), a weak motion fits many, and where the
    # motion does not tell the heading at all (the proximal segment still: every trial heading fits a hinge
    # alike) the costs are nearly flat, their one shallow minimum saying nothing
    n = costs.size
    far = [costs[k] for k in range(n) if min(abs(k - best), n - abs(k - best)) * HEADING_SEARCH > 30.0]
    if not far or costs[best] * SEARCH_SHARP > min(far):
        return None
    # the minimum's neighbourhood: a parabola through the three trials around it
    lo, hi = costs[best - 1], costs[(best + 1) % costs.size]
    curv = lo + hi - 2.0 * costs[best]
    shift = 0.5 * (lo - hi) / curv if curv > 0 else 0.0
    turn = float(turns[best]) + math.radians(HEADING_SEARCH) * float(np.clip(shift, -0.5, 0.5))
    return math.atan2(math.sin(turn), math.cos(turn)), SEARCH_SIGMA**2
