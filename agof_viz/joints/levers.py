"""Lever arms from the joint centre's acceleration: both sensors feel the same acceleration there, so its
magnitude, which no orientation changes, fixes where the centre is in each sensor's frame (Seel, Schauer and
Raisch 2012)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from agof_viz.joints.params import LEVER_MAX

FloatArray = npt.NDArray[np.float64]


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

