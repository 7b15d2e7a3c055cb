"""The grid of the pair's kernel (:mod:`agof_viz.joints.kernel`): log-probabilities of every relative
heading δ between the two filters' earth frames, ``GRID_BINS`` bins in the state's ``S_GRID`` slots — a
Bayesian filter of the hypotheses the data has not ruled out. Each heading measurement carries an
``outlier`` share of uniform, so no single sample decides; the grid spreads with the frames' drift
(:func:`_grid_diffuse`) and is summarised as δ and its variance once per update (:func:`_grid_summary`).
It also judges the lock: how much likelier it finds the lock's heading than any other
(:func:`_lock_ratio`)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from agof_viz.joints.layout import *  # the slots and codes
from agof_viz.joints.linalg import _wrap


@njit(cache=True)
def _centre(k):
    """Bin ``k``'s heading (rad)."""
    return (k + 0.5) * (2.0 * math.pi / GRID_BINS) - math.pi


@njit(cache=True)
def _log_likelihoods(g, meas, v, out, weight, halves):
    """Adds ``weight`` × the log-likelihood of each bin's heading given a measurement ``meas`` (rad) of
    variance ``v``, a Gaussian mixed with ``out`` of uniform (``halves``: the heading half a turn away fits
    as well) to ``g``. Bins where the Gaussian is below what a double adds to the uniform part get the
    uniform's log without an exp and a log (most bins, for a narrow measurement)."""
    gauss = (1.0 - out) / math.sqrt(2.0 * math.pi * v)
    flat = out / (2.0 * math.pi)
    far = 2.0 * v * (math.log(gauss / flat) + 40.0) if flat > 0.0 else math.inf  # e² beyond: e^−40 × …
    log_flat = math.log(flat) if flat > 0.0 else -math.inf
    for k in range(GRID_BINS):
        e = _wrap(meas - _centre(k))
        if halves:
            e2 = _wrap(e + math.pi)
            if e * e > far and e2 * e2 > far:
                g[k] += weight * log_flat
            else:
                g[k] += weight * math.log(
                    0.5 * gauss * (math.exp(-0.5 * e * e / v) + math.exp(-0.5 * e2 * e2 / v)) + flat)
        elif e * e > far:
            g[k] += weight * log_flat
        else:
            g[k] += weight * math.log(gauss * math.exp(-0.5 * e * e / v) + flat)


@njit(cache=True)
def _normalise(s, p):
    """The grid's log-probabilities with their maximum at 0 and none below the floor, in place."""
    top = -math.inf
    for k in range(GRID_BINS):
        top = max(top, s[S_GRID + k])
    floor = p[P_GRID_FLOOR]
    for k in range(GRID_BINS):
        s[S_GRID + k] = max(s[S_GRID + k] - top, floor)


@njit(cache=True)
def _combined(s, p):
    """The grid's log-probabilities with the hinge axis's heading measurement (the last one only: it is
    the same fit's, placed by the current orientations, so it is not accumulated), max 0."""
    g = s[S_GRID:S_GRID + GRID_BINS].copy()
    v = s[S_AXV]
    if np.isfinite(v):
        _log_likelihoods(g, s[S_AXM], v + (2.0 * math.pi / GRID_BINS) ** 2 / 12.0, p[P_OUTLIER], 1.0,
                         s[S_AXH] > 0)  # the axis's signs unknown: half a turn away fits as well
        g -= np.max(g)
    return g


@njit(cache=True)
def _grid_summary(s, p):
    """δ and its variance from the grid (with the hinge axis's heading): the mean and spread around its
    most likely heading (±45°), the variance widened by the probability outside (a second candidate is
    not a known heading)."""
    g = _combined(s, p)
    k = int(np.argmax(g))
    width = 2.0 * math.pi / GRID_BINS
    near = GRID_BINS // 8
    total = np.sum(np.exp(g))
    mass = m1 = m2 = 0.0
    for j in range(-near, near + 1):
        q = math.exp(g[(k + j) % GRID_BINS])
        mass += q
        m1 += q * j * width
        m2 += q * (j * width) ** 2
    mean = m1 / mass
    s[S_DELTA] = _wrap((k + 0.5) * width - math.pi + mean)
    s[S_VAR] = m2 / mass - mean**2 + width**2 / 12.0 + (1.0 - mass / total) * p[P_OUTSIDE_VAR]


@njit(cache=True)
def _grid_diffuse(s, p):
    """Spread the grid by the heading's drift since the last measurement (``S_DIFFUSE``, rad²), in passes
    of a three-point blur (each adds half a bin's width squared)."""
    width = 2.0 * math.pi / GRID_BINS
    step = 0.5 * width**2
    passes = min(int(s[S_DIFFUSE] / step), GRID_BINS)
    if passes == 0:
        return
    s[S_DIFFUSE] -= passes * step
    q = np.exp(s[S_GRID:S_GRID + GRID_BINS])
    blurred = np.empty(GRID_BINS)
    for _ in range(passes):
        for k in range(GRID_BINS):
            blurred[k] = 0.5 * q[k] + 0.25 * (q[k - 1] + q[(k + 1) % GRID_BINS])
        q, blurred = blurred, q
    for k in range(GRID_BINS):
        s[S_GRID + k] = math.log(max(q[k], 1e-300))
    _normalise(s, p)


@njit(cache=True)
def _grid_measure(s, p, meas, var, counted):
    """The grid measures δ = ``meas`` (rad) with variance ``var``, one of ``counted`` correlated samples:
    its likelihood, a Gaussian mixed with ``outlier`` of uniform, tempered by ``counted``; it adds to the
    lock's evidence as much as it tells. δ and its variance follow at the next :func:`_grid_summary` (once
    per grid update, after all its measurements)."""
    _grid_diffuse(s, p)
    v = var + (2.0 * math.pi / GRID_BINS) ** 2 / 12.0
    _log_likelihoods(s[S_GRID:S_GRID + GRID_BINS], meas, v, p[P_OUTLIER], 1.0 / counted, False)
    _normalise(s, p)
    # the evidence: the time this measurement stands for, weighed by how much it tells (a measurement as
    # uncertain as the confirmation width counts fully; one three times as uncertain a ninth)
    s[S_EVIDENCE] += p[P_CORRELATION] / counted * min(1.0, p[P_CONFIRM_WIDTH] ** 2 / v)


@njit(cache=True)
def _heading(s, p, h1, h2, noise, counted):
    """The grid's measurement of the angle that turns h₂ onto h₁ (the horizontal parts of one vector in the
    two earth frames), of standard deviation ``noise``/‖h‖ (per axis)."""
    n1, n2 = math.sqrt(h1[0] ** 2 + h1[1] ** 2), math.sqrt(h2[0] ** 2 + h2[1] ** 2)
    meas = math.atan2(h2[0] * h1[1] - h2[1] * h1[0], h2[0] * h1[0] + h2[1] * h1[1])
    _grid_measure(s, p, meas, noise**2 / (n1 * n2), counted)


@njit(cache=True)
def _grid_rigid(s, p, e1, e2, noise, counted):
    """The grid's measurement from both rates in their own earth frames while the joint does not move;
    returns whether it measured."""
    if e1[0] ** 2 + e1[1] ** 2 > p[P_RIGID_RATE] ** 2 and e2[0] ** 2 + e2[1] ** 2 > p[P_RIGID_RATE] ** 2:
        _heading(s, p, e1[:2], e2[:2], noise, counted)
        return True
    return False


@njit(cache=True)
def _lock_ratio(s, p, delta):
    """How much likelier (log) the grid finds the lock's heading ``delta`` than any heading farther than
    ``confirm_width`` from it: the best bin within half the width, against the best beyond the width."""
    g = _combined(s, p)
    width = 2.0 * math.pi / GRID_BINS
    at = (delta + math.pi) / width - 0.5  # delta in bins (bin k's centre at k)
    half, full = 0.5 * p[P_CONFIRM_WIDTH] / width, p[P_CONFIRM_WIDTH] / width
    best_in = best_out = -1e300
    for k in range(GRID_BINS):
        e = abs(k - at) % GRID_BINS
        e = min(e, GRID_BINS - e)
        if e <= half:
            best_in = max(best_in, g[k])
        elif e > full:
            best_out = max(best_out, g[k])
    return best_in - best_out
