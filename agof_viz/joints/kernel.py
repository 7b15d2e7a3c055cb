"""The per-sample kernel (numba) of a pair, over one flat state array (slots declared once in :data:`STATE`)
so that the live and the batch path carry it between calls alike.

Two estimators run side by side:

- **the grid** (:mod:`agof_viz.joints.grid`): log-probabilities of every relative heading δ between the
  two filters' earth frames (a Bayesian filter of the hypotheses the data has not ruled out). Heading
  measurements — the horizontal parts of one vector seen in both earth frames: the joint centre's
  acceleration (high-passed), and the rotation rate while the joint does not move — each carry an
  ``outlier`` share, so no single sample decides. It runs from the first sample to the last, also after
  the lock: it is what checks the lock.
- **the relative filter**: an error-state Kalman filter of the relative orientation rel (sensor 2 in
  sensor 1), which takes over from the grid once δ is known to ``acquired_sigma``: the gyros predict it,
  the joint's constraints (the joint-centre acceleration, rigid rates, the hinge's or elbow's axes, both
  verticals, and the norths once trusted) correct it.

The lock (the relative filter's heading) has a status (:data:`SEARCHING`, :data:`TRACKING`,
:data:`CONVERGED`, :data:`LOST`): it is *converged* only while its heading is certain
(``converged_sigma``, the σ widened by the innovations where they exceed their noise), the grid finds it
``confirm_ratio`` times likelier than any heading farther than ``confirm_width`` from it, enough
heading-informative motion has been seen since it was taken (``confirm_evidence``), the joint's recent
normalised innovations agree with it (``nis_confirm``) and, for a hinge or an elbow, no axis fit has
found rows that fit no such joint (before the axes are fitted the lock rests on the joint centre alone).
It stays converged while no other heading is much likelier. A lock the grid finds that much less likely
than another heading moves there; one whose innovations stop agreeing (``nis_limit``) is dropped (the
reason in :data:`WHY_OTHER_HEADING`, :data:`WHY_RESIDUALS`); a sensor without data for ``lost_after``
drops it too (:data:`WHY_GAP`): it is searched and confirmed again."""

from __future__ import annotations

import math
import sys

import numpy as np
import numpy.typing as npt
from numba import njit

from agof_viz.filters import jit
from agof_viz.joints import grid, hinge, layout, levers, linalg
from agof_viz.joints.grid import _grid_measure, _grid_rigid, _grid_summary, _heading, _lock_ratio
from agof_viz.joints.hinge import axis_heading
from agof_viz.joints.layout import *  # the slots and codes: the tracker and the tests read them here too
from agof_viz.joints.levers import rate_matrix
from agof_viz.joints.linalg import (
    _cross,
    _dot,
    _finite,
    _inv,
    _mat,
    _mv,
    _neg_skew,
    _qexp,
    _qmul,
    _sandwich,
    _unit4,
    _vmv,
    _wrap,
)

FloatArray = npt.NDArray[np.float64]

def new_state() -> FloatArray:
    """A pair's state before its first sample: no heading more likely than another (with magnetometers too:
    the two norths are trusted only once the joint alone has confirmed them)."""
    s = np.zeros(STATE_SIZE)
    s[S_DELTA], s[S_VAR] = 0.0, math.pi**2
    s[S_REL] = 1.0
    s[S_FRESH] = 1.0
    s[S_T] = math.nan
    s[S_TM] = math.nan
    s[S_LAST] = math.nan
    s[S_TG] = math.nan
    s[S_TC] = math.nan
    s[S_AXV] = math.inf
    return s


@njit(cache=True)
def _axis_residual(rel, w1, w2, a1, a2, c, dof, rate):
    """The joint's constraints on rel (0 for a perfect joint): a hinge's axis is one axis in both frames
    (j₁ × R j₂), its relative rate along it; an elbow keeps the angle between its axes (j₁·R j₂ − c) and its
    relative rate in their plane."""
    r = _mat(rel)
    b = _mv(r, a2)
    if dof == 1:
        return _cross(_mv(r, w2) - w1, a1) if rate else _cross(a1, b)
    out = np.zeros(3)
    if rate:
        nrm = _cross(a1, b)
        nn = math.sqrt(_dot(nrm, nrm))
        out[0] = _dot(nrm, _mv(r, w2) - w1) / max(nn, 1e-6)
    else:
        out[0] = _dot(a1, b) - c
    return out


@njit(cache=True)
def _correct(s, y, h, var):
    """One Kalman correction of the relative orientation in the state: residual y ≈ H δθ (one or three
    rows), noise var. Written out on the state's own covariance: the matrix helpers' temporaries and
    views cost more than the arithmetic."""
    m = y.shape[0]
    pht = np.empty((3, m))  # P Hᵀ
    for i in range(3):
        for r in range(m):
            pht[i, r] = (s[S_P + 3 * i] * h[r, 0] + s[S_P + 3 * i + 1] * h[r, 1]
                         + s[S_P + 3 * i + 2] * h[r, 2])
    innov = np.empty((m, m))  # H P Hᵀ + var I
    for r in range(m):
        for q in range(m):
            innov[r, q] = h[r, 0] * pht[0, q] + h[r, 1] * pht[1, q] + h[r, 2] * pht[2, q] \
                + (var if r == q else 0.0)
    inv = _inv(innov)
    k = np.empty((3, m))  # P Hᵀ S⁻¹
    for i in range(3):
        for q in range(m):
            acc = 0.0
            for r in range(m):
                acc += pht[i, r] * inv[r, q]
            k[i, q] = acc
    dx = np.zeros(3)
    for i in range(3):
        for r in range(m):
            dx[i] += k[i, r] * y[r]
    s[S_REL:S_REL + 4] = _unit4(_qmul(_qexp(dx), s[S_REL:S_REL + 4]))
    new = np.empty((3, 3))  # P − K H P, H P = (P Hᵀ)ᵀ
    for i in range(3):
        for j in range(3):
            acc = s[S_P + 3 * i + j]
            for r in range(m):
                acc -= k[i, r] * pht[j, r]
            new[i, j] = acc
    for i in range(3):
        for j in range(3):
            s[S_P + 3 * i + j] = 0.5 * (new[i, j] + new[j, i])


@njit(cache=True)
def _axis_jacobian(rel, w1, w2, a1, a2, c, dof, rate):
    """:func:`_axis_residual` and its derivative by a small turn δθ of rel (rel ← exp(δθ) ⊗ rel moves
    u = R v to u + δθ × u), written out (a finite difference took four residuals and their temporaries
    per update)."""
    r = _mat(rel)
    b = _mv(r, a2)
    u = _mv(r, w2)
    h = np.zeros((3, 3))
    if dof == 1:  # e = (u − w₁) × a₁ or a₁ × b: [a₁]×[u]× δθ or −[a₁]×[b]× δθ, [a]×[v]× = v aᵀ − (a·v) I
        v, sign = (u, 1.0) if rate else (b, -1.0)
        av = _dot(a1, v)
        for j in range(3):
            for k in range(3):
                h[j, k] = sign * (v[j] * a1[k] - (av if j == k else 0.0))
        return (_cross(u - w1, a1) if rate else _cross(a1, b)), h
    out = np.zeros(3)
    if rate:  # e = n·x / ‖n‖, n = a₁ × b, x = u − w₁
        n = _cross(a1, b)
        x = u - w1
        nn = math.sqrt(_dot(n, n))
        big = nn > 1e-6
        norm = nn if big else 1e-6
        top = _dot(n, x)
        out[0] = top / norm
        g = (_cross(b, _cross(x, a1)) + _cross(u, n)) / norm  # dn·x + n·dx
        if big:  # − n·x (n·dn) / ‖n‖³
            g -= top / nn**3 * _cross(b, _cross(n, a1))
    else:  # e = a₁·b − c: δθ·(b × a₁)
        out[0] = _dot(a1, b) - c
        g = _cross(b, a1)
    h[0] = g
    return out, h


@njit(cache=True)
def _axis_update(s, w1, w2, a1, a2, c, dof, rate, var, vert, heading):
    """The joint's constraint on rel; ``heading`` False: on its tilt only. An elbow's axes fitted on the
    relative orientations carry those rows' heading: while sensor 1 only turns about the vertical (its
    vertical fixed in its frame), a heading off by Δ and the first axis turned by −Δ about that vertical
    fit alike, so the constraint would only confirm whatever heading the filter holds."""
    e0, h = _axis_jacobian(s[S_REL:S_REL + 4].copy(), w1, w2, a1, a2, c, dof, rate)
    m = 3 if dof == 1 else 1
    if not heading:
        for j in range(m):
            along = _dot(h[j], vert)
            for k in range(3):
                h[j, k] -= along * vert[k]
    _correct(s, -e0[:m], h[:m].copy(), var)


@njit(cache=True)
def _rigid(p, w1, w2, r1, r2):
    """The two segments turn as one (the joint does not move), by what does not depend on the orientation
    between them: both rates are as fast, with the same vertical part in their own earth frames."""
    n1 = math.sqrt(_dot(w1, w1))
    n2 = math.sqrt(_dot(w2, w2))
    tol = p[P_RIGID_TOL] + p[P_RIGID_SHARE] * max(n1, n2)
    return abs(n1 - n2) < tol and abs(_dot(r1[2], w1) - _dot(r2[2], w2)) < tol


@njit(cache=True)
def _lever_var(w, dw, cov):
    """m²/s⁴ per axis: what a lever arm of covariance ``cov`` puts into its centre acceleration,
    tr(K Σ Kᵀ)/3 with K the rate matrix (:func:`~agof_viz.joints.levers.rate_matrix`)."""
    k = rate_matrix(w, dw)
    return (_vmv(k[0], cov, k[0]) + _vmv(k[1], cov, k[1]) + _vmv(k[2], cov, k[2])) / 3.0


@njit(cache=True)
def _grid_joint(s, p, e1, e2, dtm, counted, due, lever_var):
    """The grid's measurement (when ``due``) from the joint-centre accelerations in their own earth frames,
    high-passed (a tilt error's gravity leak varies slowly; the high-pass runs at every measurement).
    Returns whether it measured."""
    if s[S_FRESH] > 0:
        s[S_LP1:S_LP1 + 2] = e1[:2]
        s[S_LP2:S_LP2 + 2] = e2[:2]
        s[S_FRESH] = 0.0
    else:
        k = 1.0 - math.exp(-dtm / p[P_HIGH_PASS])
        s[S_LP1:S_LP1 + 2] += k * (e1[:2] - s[S_LP1:S_LP1 + 2])
        s[S_LP2:S_LP2 + 2] += k * (e2[:2] - s[S_LP2:S_LP2 + 2])
    h1 = e1[:2] - s[S_LP1:S_LP1 + 2]
    h2 = e2[:2] - s[S_LP2:S_LP2 + 2]
    lim = p[P_MIN_HORIZONTAL] ** 2
    if due and h1[0] ** 2 + h1[1] ** 2 > lim and h2[0] ** 2 + h2[1] ** 2 > lim:
        _heading(s, p, h1, h2, math.sqrt(max(p[P_ACC_NOISE] ** 2, lever_var)), counted)
        return True
    return False


@njit(cache=True)
def _grid_hinge(s, p, r1, r2, ax1, ax2, hinge_sigma, counted):
    """The hinge axis's heading measurement (replacing the last): the axis fitted in both sensor frames,
    placed in both earth frames by the current orientations (:func:`axis_heading`); none without such
    axes or while the axis is near the vertical. Returns whether it measured. It adds nothing to a lock's
    evidence: it is one fit, placed anew at each sample, not motion seen since the lock (counted as
    evidence, a fit 9° off confirmed a lock 13° off within a grid period, rig 1d/176)."""
    s[S_AXV] = math.inf
    if not (np.isfinite(hinge_sigma[0]) and np.isfinite(ax1[0])):
        return False
    floor = p[P_HINGE_FLOOR]
    e1, e2 = _mv(r1, ax1), _mv(r2, ax2)
    n1 = e1[0] ** 2 + e1[1] ** 2
    n2 = e2[0] ** 2 + e2[1] ** 2
    meas = axis_heading(e1, e2)
    if not np.isfinite(meas):
        return False
    s[S_AXM] = meas
    s[S_AXV] = max(hinge_sigma[0], floor) ** 2 / n1 + max(hinge_sigma[1], floor) ** 2 / n2
    s[S_AXH] = hinge_sigma[2]
    return True


@njit(cache=True)
def _match(s, p, v1, v2, var, counted, integrity):
    """The relative filter's correction by one vector seen by both sensors: v₁ = R(rel) v₂, of noise
    ``var`` per sample (× ``counted``: one independent per ``correlation``), Huber-gated at ``gate``
    standard deviations. ``integrity``: its normalised innovation (per degree of freedom, against the
    per-sample noise) joins the lock's recent average."""
    v = _mv(_mat(s[S_REL:S_REL + 4]), v2)
    y = v1 - v
    h = _neg_skew(v)
    cov = s[S_P:S_P + 9].reshape(3, 3)
    hph = _sandwich(h, cov)
    s_full = hph.copy()
    for j in range(3):
        s_full[j, j] += var * counted
    m2 = _vmv(y, _inv(s_full), y)
    if integrity:
        # only the part across v tells of rel (a turn moves v across itself): the part along v is the two
        # magnitudes' difference (accelerometer scale errors, lever-arm error), no sign of a wrong lock
        n2 = max(_dot(v, v), 1e-12)
        across = y - (_dot(y, v) / n2) * v
        for j in range(3):
            hph[j, j] += var
        nis = min(_vmv(across, _inv(hph), across) / 2.0, p[P_NIS_CAP])
        dt = p[P_CORRELATION] / counted  # the time this measurement stands for
        s[S_NIS] += (1.0 - math.exp(-dt / p[P_NIS_WINDOW])) * (nis - s[S_NIS])
        s[S_NIS_TIME] += dt
    gate = p[P_GATE]
    if m2 > gate**2:
        y = y * (gate / math.sqrt(m2))
    _correct(s, y, h, var * counted)


@njit(cache=True)
def _turn_heading(q1, rel, q2):
    """The heading δ (rad) that the relative orientation puts between the two filters' earth frames: the
    twist about the vertical of q₁ ⊗ rel ⊗ q₂*."""
    turn = _qmul(_qmul(q1, rel), np.array([q2[0], -q2[1], -q2[2], -q2[3]]))
    return _wrap(2.0 * math.atan2(turn[3], turn[0]))


@njit(cache=True)
def _take_lock(s, p, q1, q2, vert):
    """The relative filter takes over at the grid's δ: rel from both filters' orientations, its tilt as
    uncertain as theirs, its heading as uncertain as the grid's."""
    hd = 0.5 * s[S_DELTA]
    turn = np.array([math.cos(hd), 0.0, 0.0, math.sin(hd)])
    c1 = np.array([q1[0], -q1[1], -q1[2], -q1[3]])
    rel = _qmul(_qmul(c1, turn), q2)
    s[S_REL:S_REL + 4] = rel / math.sqrt(np.sum(rel * rel))
    ts = p[P_TILT_SIGMA] ** 2
    s[S_P:S_P + 9] = (np.eye(3) * ts + (s[S_VAR] - ts) * np.outer(vert, vert)).ravel()
    s[S_STARTED] = 1.0
    s[S_STATUS] = TRACKING
    s[S_EVIDENCE] = 0.0
    s[S_NIS] = 0.0
    s[S_NIS_TIME] = 0.0


@njit(cache=True)
def _drop_lock(s, why):
    """The lock is dropped (``why``): the grid looks on, from what it has seen, but its confidence in the
    heading it shared with the lock is cut (it has to be earned again)."""
    s[S_STARTED] = 0.0
    s[S_STATUS] = SEARCHING
    s[S_WHY] = why
    s[S_EVIDENCE] = 0.0
    s[S_NIS] = 0.0
    s[S_NIS_TIME] = 0.0
    if why == WHY_RESIDUALS:  # the grid agreed with a lock the data refuted: temper what it believed
        s[S_GRID:S_GRID + GRID_BINS] *= 0.1


@njit(cache=True)
def _heading_var(s, vert):
    """The relative heading's variance (rad²) about ``vert`` (the vertical in sensor 1's frame): the
    filter's own, widened by the joint's recent normalised innovations where they exceed what its noise
    explains (a model that fits the data worse than it assumes is trusted the less), and never below the
    hinge axis's heading measurement's: the filter meets the same fitted axes at every sample, so its own
    variance shrinks past what their error allows."""
    cov = s[S_P:S_P + 9].reshape(3, 3)
    var = _vmv(vert, cov, vert) * max(1.0, s[S_NIS])
    return max(var, s[S_AXV]) if np.isfinite(s[S_AXV]) else var


KEEP_SIGMA = 1.2
"""A converged lock stays so while its heading's σ is below this many times ``converged_sigma`` (so that
it does not flicker as σ breathes with the motion)."""


@njit(cache=True)
def _check_lock(s, p, q1, q2, vert):
    """After each measurement: confirm, keep, move or drop the lock (see the module's docstring). Only
    while the joint's model is not refuted (``S_REFUTED``): a lock rests on the joint's centre (every joint
    has one, and a ball joint's lock on it alone) and on a hinge's or an elbow's axes once fitted; a refit
    that finds the rows fit no such joint, or two pairs of axes alike, drops the axes, and until a fit
    holds again no lock can be confirmed or stay so."""
    delta = _turn_heading(q1, s[S_REL:S_REL + 4], q2)
    ratio = _lock_ratio(s, p, delta)
    s[S_RATIO] = ratio
    need = math.log(p[P_CONFIRM_RATIO])
    nis_bad = s[S_NIS] > p[P_NIS_LIMIT] and s[S_NIS_TIME] >= p[P_NIS_WINDOW]
    if nis_bad:
        _drop_lock(s, WHY_RESIDUALS)
        return
    if ratio < -need:  # another heading explains the data far better: the lock moves there
        _drop_lock(s, WHY_OTHER_HEADING)
        if s[S_VAR] < p[P_ACQUIRED_SIGMA] ** 2:
            _take_lock(s, p, q1, q2, vert)
            s[S_WHY] = WHY_OTHER_HEADING
        return
    var = _heading_var(s, vert)
    sig = p[P_CONVERGED_SIGMA]
    modelled = s[S_REFUTED] == 0
    # confirmed while the grid rules out every other heading; kept while no other is much likelier (a grid
    # that stops telling headings apart, its measurements spread by the frames' drift, is no evidence
    # against the lock)
    if s[S_STATUS] == CONVERGED:  # hysteresis: a converged lock stays so until clearly not
        keep = (modelled and var < (KEEP_SIGMA * sig) ** 2 and ratio >= -0.5 * need
                and s[S_NIS] <= 1.5 * p[P_NIS_CONFIRM])
        s[S_STATUS] = CONVERGED if keep else TRACKING
    elif (modelled and var < sig**2 and ratio >= need
          and s[S_EVIDENCE] >= p[P_CONFIRM_EVIDENCE]
          and s[S_NIS_TIME] >= p[P_CONFIRM_EVIDENCE] and s[S_NIS] <= p[P_NIS_CONFIRM]):
        s[S_STATUS] = CONVERGED


@njit(cache=True)
def _track(t, w1, a1, q1, w2, a2, q2, f1, f2, lever, lever_cov, acc_scale, ax1, ax2, c, hinge_sigma, dof,
           magnetometers, magnetic_frames, orient, p, s,
           out_turn, out_rel, out_var, out_status, out_dw, north):
    """Advance the pair's state ``s`` over these samples (lever arms and axes fixed over them; NaN when
    not known yet; ``hinge_sigma``: a hinge's axes fitted without the relative orientation, their σ (rad)
    and 1 where their signs are unknown, NaN σ otherwise; ``p`` the packed
    :class:`~agof_viz.joints.params.JointParams`). Writes per sample the
    turn it applies to sensor 2's own orientation (N, 4), the relative orientation in use (N, 4), the
    relative heading's variance, the lock's status and ω̇ of both sensors (N, 6, for the fits). A sample
    with a NaN leaves the estimate where it was (its uncertainty grows). ``orient``: apply the axes' angle
    constraint and the norths (the shadow filter, whose rows the axes are fitted on, does neither).

    ``q1``, ``q2``: the sensors' own orientations the joint works in; ``f1``, ``f2``: the same sensors'
    orientations the output turn applies to and whose norths are measured (with magnetometers: their
    9D filters'). ``magnetic_frames``: q1, q2 are those 9D ones (their heading between them wanders
    with the two fields); otherwise q1, q2 are 6D (drifting only with the gyros' biases) and the joint
    alone is the same run as without magnetometers."""
    have_lever = np.isfinite(lever[0])
    have_axes = dof > 0 and np.isfinite(ax1[0])
    drift = p[P_MAG_HEADING_DRIFT] if magnetic_frames else p[P_HEADING_DRIFT]
    vert = np.zeros(3)
    r1, r2 = np.eye(3), np.eye(3)
    n1, n2 = np.zeros(3), np.zeros(3)  # north in each sensor's frame (f1, f2)
    for i in range(t.shape[0]):
        gyro_ok = _finite(w1[i]) and _finite(w2[i]) and np.isfinite(t[i])
        meas_ok = _finite(a1[i]) and _finite(a2[i]) and _finite(q1[i]) and _finite(q2[i])
        north_ok = magnetometers and _finite(f1[i]) and _finite(f2[i])
        out_dw[i] = np.nan
        if np.isfinite(t[i]) and np.isfinite(s[S_LAST]) and t[i] - s[S_LAST] > p[P_LOST_AFTER] \
                and s[S_STATUS] != LOST:
            # a sensor without data this long: what the joint did meanwhile is unknown (a sensor's own
            # heading too, in 6D), so the lock goes and is searched again once both are back; the grid
            # keeps what it knew, spread by the gap (GAP_RATE)
            _drop_lock(s, WHY_GAP)
            s[S_STATUS] = LOST
        if not gyro_ok:  # rel cannot be predicted: it stays, and ω̇ restarts after the gap
            s[S_HAVE_PREV] = 0.0
            s[S_FRESH] = 1.0
            if s[S_STATUS] != LOST:
                s[S_WHY] = WHY_GAP
            s[S_STATUS] = LOST
        else:
            if s[S_STATUS] == LOST:
                s[S_STATUS] = TRACKING if s[S_STARTED] > 0 else SEARCHING
            s[S_LAST] = t[i]
            dt = max(t[i] - s[S_T], 0.0) if np.isfinite(s[S_T]) else 0.0
            if dt > p[P_LOST_AFTER]:  # rows missing (not NaN): a gap all the same
                s[S_HAVE_PREV] = 0.0
                s[S_FRESH] = 1.0
            if s[S_HAVE_PREV] == 0:  # after a gap (or at the start): what happened unseen is uncertain
                gap = (p[P_GAP_RATE] * dt) ** 2
                s[S_VAR] += gap
                s[S_DIFFUSE] += gap
                s[S_P] += gap
                s[S_P + 4] += gap
                s[S_P + 8] += gap
            else:
                s[S_VAR] += drift**2 * dt
                s[S_DIFFUSE] += drift**2 * dt
                if s[S_STARTED] > 0 and dt > 0:  # both gyros predict rel: rel ← Δq₁* ⊗ rel ⊗ Δq₂
                    d1 = _qexp(s[S_W1:S_W1 + 3] * dt)
                    d2 = _qexp(s[S_W2:S_W2 + 3] * dt)
                    back1 = np.array([d1[0], -d1[1], -d1[2], -d1[3]])  # Δq₁*
                    rel = _qmul(_qmul(back1, s[S_REL:S_REL + 4]), d2)
                    s[S_REL:S_REL + 4] = _unit4(rel)
                    # the error turns with sensor 1's frame: P ← Aᵀ P A, A = R(Δq₁), Aᵀ = R(Δq₁*)
                    new = _sandwich(_mat(back1), s[S_P:S_P + 9].reshape(3, 3))
                    q_drift = p[P_REL_DRIFT] ** 2 * dt
                    for r in range(3):
                        for c_ in range(3):
                            s[S_P + 3 * r + c_] = new[r, c_] + (q_drift if r == c_ else 0.0)
            fresh = s[S_HAVE_PREV] == 0 or dt <= 0
            dw1 = np.zeros(3) if fresh else (w1[i] - s[S_W1:S_W1 + 3]) / dt
            dw2 = np.zeros(3) if fresh else (w2[i] - s[S_W2:S_W2 + 3]) / dt
            if not fresh:
                out_dw[i, :3], out_dw[i, 3:] = dw1, dw2
            # measured at most every measure_period: at 1 kHz successive samples say the same (their errors
            # are correlated over correlation anyway), and the corrections are most of the cost
            dtm = t[i] - s[S_TM] if np.isfinite(s[S_TM]) else dt
            measure = not np.isfinite(s[S_TM]) or dtm >= p[P_MEASURE_PERIOD]
            counted = max(1.0, p[P_CORRELATION] / max(dtm, 1e-9))  # one independent per correlation
            if measure and not fresh and np.isfinite(s[S_TM]) and dtm > dt:
                # ω̇ over the whole interval since the last measurement: at 1 kHz a one-sample difference of
                # the gyro is mostly its noise
                dw1 = (w1[i] - s[S_WM1:S_WM1 + 3]) / dtm
                dw2 = (w2[i] - s[S_WM2:S_WM2 + 3]) / dtm
            if measure or fresh:  # the next interval starts here (after a gap: afresh)
                s[S_TM] = t[i]
                s[S_WM1:S_WM1 + 3] = w1[i]
                s[S_WM2:S_WM2 + 3] = w2[i]
            if meas_ok and measure:  # both filters' orientations, for every measurement below
                r1[:, :] = _mat(q1[i])
                r2[:, :] = _mat(q2[i])
                if north_ok:
                    n1[:] = _mat(f1[i])[0]
                    n2[:] = _mat(f2[i])[0]
                vert[:] = r1[2]  # the vertical in sensor 1's frame
            if not meas_ok:
                s[S_FRESH] = 1.0
            elif measure and not fresh:
                # the joint does not move: both gyros see one rotation (its heading between the frames)
                rigid = _rigid(p, w1[i], w2[i], r1, r2)
                # while the rate changes fast, samples a little apart in time differ by ω̇·rigid_lag
                lag = p[P_RIGID_LAG] * max(math.sqrt(_dot(dw1, dw1)), math.sqrt(_dot(dw2, dw2)))
                rigid_noise = math.sqrt(p[P_RIGID_NOISE] ** 2 + lag**2)
                # the grid measures at most every grid_period (it counts one independent measurement per
                # correlation anyway), each measurement standing for the time since the last
                since = t[i] - s[S_TG] if np.isfinite(s[S_TG]) else math.inf
                due = since >= p[P_GRID_PERIOD]
                counted_g = max(1.0, p[P_CORRELATION] / min(since, max(dtm, p[P_GRID_PERIOD])))
                measured = False
                if rigid and due:
                    measured = _grid_rigid(s, p, _mv(r1, w1[i]), _mv(r2, w2[i]), rigid_noise, counted_g)
                j1, j2 = a1[i], a2[i]
                e1 = _mv(r1, w1[i])
                tilting = e1[0] ** 2 + e1[1] ** 2 >= p[P_JOINT_TILT_RATE] ** 2
                if have_lever:
                    # a lever arm off by Δ puts (ω × ω × + ω̇ ×) Δ into that centre acceleration
                    lever_var = _lever_var(w1[i], dw1, lever_cov[0]) + _lever_var(w2[i], dw2, lever_cov[1])
                    j1 = a1[i] + _cross(w1[i], _cross(w1[i], lever[:3])) + _cross(dw1, lever[:3])
                    j2 = acc_scale * a2[i] + _cross(w2[i], _cross(w2[i], lever[3:])) + _cross(dw2, lever[3:])
                    measured |= _grid_joint(s, p, _mv(r1, j1), _mv(r2, j2), dtm, counted_g, due and tilting,
                                            lever_var)
                if due and dof == 1:
                    measured |= _grid_hinge(s, p, r1, r2, ax1, ax2, hinge_sigma, counted_g)
                if measured or (due and dof == 1):  # δ and its variance from all of the update at once
                    _grid_summary(s, p)
                if measured:
                    s[S_TG] = t[i]
                if s[S_STARTED] == 0 and s[S_VAR] < p[P_ACQUIRED_SIGMA] ** 2:  # the relative filter locks
                    _take_lock(s, p, q1[i], q2[i], vert)
                if s[S_STARTED] > 0 and have_lever and tilting:  # j₁ = R(rel) j₂
                    _match(s, p, j1, j2, max(p[P_JOINT_NOISE] ** 2, lever_var), counted, True)
                if s[S_STARTED] > 0 and rigid:  # ω₁ = R(rel) ω₂
                    _match(s, p, w1[i], w2[i], rigid_noise**2, counted, True)
            if s[S_STARTED] > 0 and meas_ok and measure:  # the own filters' verticals (and norths) agree
                for axis in range(2 if north_ok else 1):
                    row = 2 - 2 * axis  # the vertical (row 2), then north (row 0)
                    v = _mv(_mat(s[S_REL:S_REL + 4]), r2[row] if row == 2 else n2)
                    h = _neg_skew(v)
                    y = (r1[row] if row == 2 else n1) - v
                    if row == 2:
                        _correct(s, y, h, p[P_OWN_TILT_NOISE] ** 2 * counted)
                    elif not orient:  # the shadow (the joint alone): how far the norths disagree with it,
                        # beyond what its own uncertainty explains
                        k = 1.0 - math.exp(-dtm / p[P_NORTH_WINDOW])
                        s[S_NORTH] += k * (_dot(y, y) - s[S_NORTH])
                        cov = s[S_P:S_P + 9].reshape(3, 3)
                        north[i] = max(s[S_NORTH] - _vmv(r1[2], cov, r1[2]), 0.0)
                        s[S_NORTH_EXCESS] = north[i]
                    elif np.isfinite(north[i]) and s[S_STATUS] == CONVERGED \
                            and north[i] < p[P_NORTH_REJECT] ** 2:
                        # the norths, once the joint alone has confirmed the lock, as far as they have lately
                        # agreed with it
                        var = max(p[P_OWN_HEADING_NOISE] ** 2, p[P_NORTH_TRUST] ** 2 * north[i])
                        # their disagreement is the fields', which changes only as the arm moves through
                        # them: one independent north per north_correlation, not per sample
                        var *= max(counted, p[P_NORTH_CORRELATION] / max(dtm, 1e-9))
                        _correct(s, y, h, var)
            if s[S_STARTED] > 0 and have_axes and measure:
                e1 = _mv(r1, w1[i])
                heading = dof == 1 or e1[0] ** 2 + e1[1] ** 2 >= p[P_JOINT_TILT_RATE] ** 2
                if orient:
                    _axis_update(s, w1[i], w2[i], ax1, ax2, c, dof, False, p[P_AXIS_NOISE] ** 2 * counted,
                                 vert, heading)
                _axis_update(s, w1[i], w2[i], ax1, ax2, c, dof, True, p[P_AXIS_RATE_NOISE] ** 2 * counted,
                             vert, heading)
            if s[S_STARTED] > 0 and meas_ok and measure and not fresh \
                    and not t[i] - s[S_TC] < p[P_GRID_PERIOD]:  # at the grid's rate
                s[S_TC] = t[i]
                _check_lock(s, p, q1[i], q2[i], vert)
            s[S_W1:S_W1 + 3] = w1[i]
            s[S_W2:S_W2 + 3] = w2[i]
            s[S_T] = t[i]
            s[S_HAVE_PREV] = 1.0
        out_status[i] = s[S_STATUS]
        c1 = np.array([q1[i, 0], -q1[i, 1], -q1[i, 2], -q1[i, 3]])
        if s[S_STARTED] > 0:  # the turn: what rel does to sensor 2's own orientation, f₁ ⊗ rel ⊗ f₂*
            out_rel[i] = s[S_REL:S_REL + 4]
            c2 = np.array([f2[i, 0], -f2[i, 1], -f2[i, 2], -f2[i, 3]])
            out_turn[i] = _qmul(_qmul(f1[i], out_rel[i]), c2)
            if _finite(q1[i]):
                vert[:] = _mat(q1[i])[2]
            out_var[i] = _heading_var(s, vert)
        else:  # searching: sensor 2's filter turned by the grid's δ; with magnetometers, as its own north
            # says (the grid's δ is only its likeliest bin: with nothing measured yet, the first, half a turn
            # off)
            hd = 0.5 * s[S_DELTA]
            out_rel[i] = _qmul(_qmul(c1, np.array([math.cos(hd), 0.0, 0.0, math.sin(hd)])), q2[i])
            if magnetometers:
                out_turn[i] = np.array([1.0, 0.0, 0.0, 0.0])
            else:
                out_turn[i] = np.array([math.cos(hd), 0.0, 0.0, math.sin(hd)])
            out_var[i] = s[S_VAR]
        if not gyro_ok and np.isfinite(s[S_T]) and np.isfinite(t[i]):  # a gap: what may have happened unseen
            out_var[i] += (p[P_GAP_RATE] * max(t[i] - s[S_T], 0.0)) ** 2


def heading_measurement(s: FloatArray, p: FloatArray, turn: float, var: float) -> None:
    """The grid measures δ turned by ``turn`` (rad) with variance ``var`` (the axes' heading search: a fit
    over many seconds, so it adds nothing to a lock's evidence, which counts the motion seen since)."""
    evidence = s[S_EVIDENCE]
    _grid_measure(s, p, float(s[S_DELTA]) + turn, var, 1.0)
    _grid_summary(s, p)
    s[S_EVIDENCE] = evidence


# The modules whose code or constants the kernel compiles in, this one included: numba's cache follows each
# function's own file, so an edit in any of them empties the cache of all (see agof_viz.filters.jit).
SOURCES = (layout, linalg, grid, hinge, levers, sys.modules[__name__])
SOURCES_STAMP = jit.sources_stamp(SOURCES)


jit.drop_stale("joint-kernel", SOURCES_STAMP, (linalg, grid, hinge, levers, sys.modules[__name__]))
