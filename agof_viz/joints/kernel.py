"""The per-sample kernel (numba) of a pair: the acquisition's grid over the relative heading and the
error-state Kalman filter of the relative orientation, over one flat state array so that the live and the
batch path carry it between calls alike."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from numba import njit

from agof_viz.joints.params import (
    ACC_NOISE,
    ACQUIRED_SIGMA,
    AXIS_NOISE,
    AXIS_RATE_NOISE,
    CORRELATION,
    GAP_RATE,
    GATE,
    HEADING_DRIFT,
    HIGH_PASS,
    JOINT_NOISE,
    MAG_PRIOR,
    MEASURE_PERIOD,
    MIN_HORIZONTAL,
    NORTH_TRUST,
    NORTH_WINDOW,
    OWN_HEADING_NOISE,
    OWN_TILT_NOISE,
    REL_DRIFT,
    RIGID_LAG,
    RIGID_NOISE,
    RIGID_RATE,
    RIGID_SHARE,
    RIGID_TOL,
    TILT_SIGMA,
)
from agof_viz.quaternion import exp_s, mul_s

FloatArray = npt.NDArray[np.float64]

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



def _heading_measurement(s: FloatArray, turn: float, var: float) -> None:
    """The acquisition measures δ turned by ``turn`` with variance ``var``."""
    _grid_measure(s, float(s[_DELTA]) + turn, var, 1.0)
