"""The compiled AGOF update: :func:`step`, a short sequence of phases (time, validity, initialisation,
selection, direction, bias, integration; :mod:`agof_viz.filters.phases`, :mod:`agof_viz.filters.selection`),
and its two entry points, :func:`update_one` (the live path, one sample) and :func:`run_batch` (the batch
path, an array of samples), so both always give the same numbers.

At import, :func:`agof_viz.filters.jit.drop_stale` checks that numba's cache holds the kernel compiled from
the sources as they are (numba itself watches only each function's own file)."""

from __future__ import annotations

import math
import sys

from numba import njit

from agof_viz import quaternion
from agof_viz.filters import jit, layout, linalg, params, phases, selection, state
from agof_viz.filters.jit import KERNEL
from agof_viz.filters.params import (
    P_BIAS_FREEZE,
    P_DT_HOLD_MAX,
    P_DT_MAX,
    P_PREDICT_FIRST,
    P_RECOVERY_SLOW,
)
from agof_viz.filters.phases import (
    begin_sample,
    bias_phase,
    initialisation_phase,
    integration_phase,
    rest_step,
    saturation_phase,
    time_phase,
    validity_phase,
)
from agof_viz.filters.selection import acc_selection, direction_phase, mag_selection
from agof_viz.filters.state import (
    _TESTED_END,
    _TESTED_START,
    S_ACC_REJ,
    S_BIAS,
    S_CORR,
    S_HAS_T,
    S_INITIALISED,
    S_KT,
    S_MAG_REJ,
    S_OUT_Q,
    S_Q,
    S_RECOVER,
    S_RECOVERING,
    S_REST,
    S_SAT,
    S_T_PREV,
    S_USED,
)
from agof_viz.quaternion import exp_s, mul_s, normalize_s


@njit(**KERNEL)
def step(s, p, ws, t, gx, gy, gz, ax, ay, az, mx, my, mz, has_mag):
    """One AGOF update (docs/filter.md §2.7) of state ``s`` with packed parameters ``p``, phase by phase.

    ``has_mag`` False means the board sent no new magnetometer reading. Results are left in ``s``
    (``S_OUT_Q``, flags, ``S_CORR``, ``S_KT``, and what the disturbance tests tested in the ``S_TEST_…``
    slots); invalid input is counted there and never propagates."""
    begin_sample(s, has_mag)
    accepted, dt = time_phase(s, p, t)
    if not accepted:
        return
    gyr_ok, gnorm, an, acc_ok, mnorm, mag_ok = validity_phase(s, gx, gy, gz, ax, ay, az, mx, my, mz,
                                                              has_mag)
    if not gyr_ok:
        return
    dt_c, dt_i = min(dt, p[P_DT_MAX]), min(dt, p[P_DT_HOLD_MAX])  # Δt of the correction, of the gyro
    rest_step(s, p, dt_c, gx, gy, gz, ax, ay, az, acc_ok)  # rest detector: from the first sample on
    saturated = saturation_phase(s, p, t, dt_i, gx, gy, gz)
    s[S_T_PREV] = t
    if s[S_INITIALISED] == 0:
        s[S_HAS_T] = 1.0
        initialisation_phase(s, p, t, gnorm, ax, ay, az, acc_ok, mx, my, mz, mnorm, mag_ok, has_mag)
        return
    q0, qx, qy, qz = s[S_Q], s[S_Q + 1], s[S_Q + 2], s[S_Q + 3]
    dt_g = dt_i
    if p[P_PREDICT_FIRST] > 0:  # carry the estimate to this sample's time before comparing
        r = exp_s((gx - s[S_BIAS]) * dt_i, (gy - s[S_BIAS + 1]) * dt_i, (gz - s[S_BIAS + 2]) * dt_i)
        q0, qx, qy, qz = normalize_s(*mul_s(q0, qx, qy, qz, r[0], r[1], r[2], r[3]))
        dt_g = 0.0
    slow = ((gx - s[S_BIAS]) ** 2 + (gy - s[S_BIAS + 1]) ** 2 + (gz - s[S_BIAS + 2]) ** 2
            < p[P_RECOVERY_SLOW] ** 2)
    recovering = s[S_RECOVER] > 0 and slow and not saturated
    acc_used, Ax, Ay, Az, pax, pay, paz = acc_selection(s, p, dt_i, q0, qx, qy, qz, gx, gy, gz,
                                                         ax, ay, az, an, acc_ok, recovering)
    mag_used, mag_rows, Mx, My, Mz, rx, ry, rz = mag_selection(s, p, dt_c, q0, qx, qy, qz, pax, pay, paz,
                                                                mx, my, mz, mnorm, mag_ok, has_mag)
    have_dir, dq0, dqx, dqy, dqz, ex, ey, ez = direction_phase(s, p, ws, q0, qx, qy, qz, pax, pay, paz,
                                                                Ax, Ay, Az, mag_rows, Mx, My, Mz,
                                                                rx, ry, rz, recovering)
    if recovering:
        s[S_RECOVERING] = 1.0
        if acc_used:
            s[S_RECOVER] = max(0.0, s[S_RECOVER] - dt_c)
    elif s[S_RECOVER] > 0 and not saturated:  # a motion that never slows lets it lapse, 10× slower
        s[S_RECOVER] = max(0.0, s[S_RECOVER] - 0.1 * dt_c)
    frozen = p[P_BIAS_FREEZE] > 0 and (not acc_used or (has_mag and not mag_used))
    steady = not saturated and s[S_RECOVER] <= 0
    wx, wy, wz = bias_phase(s, p, dt_c, gx, gy, gz, have_dir, ex, ey, ez, frozen, q0, qx, qy, qz, acc_used,
                             mag_used, steady)
    integration_phase(s, p, dt_c, dt_i, q0, qx, qy, qz, wx, wy, wz, dq0, dqx, dqy, dqz, ex, ey, ez, dt_g)


@njit(**KERNEL)
def update_one(s, p, ws, t, gx, gy, gz, ax, ay, az, mx, my, mz, has_mag):
    """Compiled entry point of the live path (scalars in, so the call from Python stays cheap)."""
    step(s, p, ws, t, gx, gy, gz, ax, ay, az, mx, my, mz, has_mag)


@njit(**KERNEL)
def run_batch(s, p, ws, t, gyr, acc, mag, out_q, out_bias, out_flags, out_corr, out_kt, out_tested=None):
    """The batch path: :func:`step` over every row. A mag row that is all NaN means "no reading".

    ``out_flags`` bits: 1 acc rejected, 2 mag rejected, 4 initialised, 8 sample applied, 16 at rest,
    32 gyro saturated, 64 recovering from a saturation.
    ``out_tested`` (optional, (len(TESTED), N)): row k gets the k-th ``test_…`` slot of each sample."""
    for i in range(t.shape[0]):
        has_mag = not (math.isnan(mag[i, 0]) and math.isnan(mag[i, 1]) and math.isnan(mag[i, 2]))
        step(s, p, ws, t[i], gyr[i, 0], gyr[i, 1], gyr[i, 2], acc[i, 0], acc[i, 1], acc[i, 2],
             mag[i, 0], mag[i, 1], mag[i, 2], has_mag)
        for k in range(4):
            out_q[i, k] = s[S_OUT_Q + k]
        for k in range(3):
            out_bias[i, k] = s[S_BIAS + k]
        out_flags[i] = (int(s[S_ACC_REJ]) | (int(s[S_MAG_REJ]) << 1) | (int(s[S_INITIALISED]) << 2)
                        | (int(s[S_USED]) << 3) | (int(s[S_REST]) << 4) | (int(s[S_SAT]) << 5)
                        | (int(s[S_RECOVERING]) << 6))
        out_corr[i] = s[S_CORR]
        out_kt[i] = s[S_KT]
        if out_tested is not None:  # pruned at compile time when omitted
            for k in range(_TESTED_END - _TESTED_START):
                out_tested[k, i] = s[_TESTED_START + k]


# The modules whose code or constants the kernel compiles in, this one included.
SOURCES = (quaternion, layout, jit, params, state, linalg, phases, selection, sys.modules[__name__])
SOURCES_STAMP = jit.sources_stamp(SOURCES)


jit.drop_stale("agof-kernel", SOURCES_STAMP, (linalg, phases, selection, sys.modules[__name__]))
