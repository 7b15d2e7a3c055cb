"""A 30-line Madgwick MARG filter (IMU+magnetometer gradient descent, no bias learning) as a baseline.

Written in ENU: the field reference is b = [0, b_h, b_z] (north along +y), re-fitted every sample."""

from __future__ import annotations

import numpy as np

from agof_viz import quaternion as qt


def madgwick(t: np.ndarray, gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray, beta: float,
             q0: np.ndarray) -> np.ndarray:
    q = np.array(q0, float)
    out = np.empty((t.shape[0], 4))
    out[0] = q
    for k in range(1, t.shape[0]):
        dt = t[k] - t[k - 1]
        a = acc[k] / np.linalg.norm(acc[k])
        m = mag[k] / np.linalg.norm(mag[k])
        h = qt.rotate(q, m)
        b = np.array([0.0, np.hypot(h[0], h[1]), h[2]])
        grad = np.zeros(4)
        for ref, meas in ((np.array([0.0, 0.0, 1.0]), a), (b, m)):
            # f = R(q)ᵀ ref − meas; ∇ = Jᵀ f with the Jacobian by central differences (exact enough)
            f = qt.rotate_inverse(q, ref) - meas
            jac = np.empty((3, 4))
            for i in range(4):
                dq = np.zeros(4)
                dq[i] = 1e-6
                jac[:, i] = (qt.rotate_inverse(q + dq, ref) - qt.rotate_inverse(q - dq, ref)) / 2e-6
            grad += jac.T @ f
        qdot = 0.5 * qt.multiply(q, np.r_[0.0, gyr[k]])
        norm = np.linalg.norm(grad)
        if norm > 0:
            qdot -= beta * grad / norm
        q = q + qdot * dt
        q /= np.linalg.norm(q)
        out[k] = q
    return out
