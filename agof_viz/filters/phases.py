"""The phases of one AGOF update other than the vector selection (:mod:`agof_viz.filters.selection`), in the
order :func:`agof_viz.filters.kernel.step` runs them: the sample's bookkeeping, time, validity,
initialisation, rest, gyro saturation, bias and integration. Each reads the packed parameters ``p`` and
writes the state ``s`` (slots of :mod:`agof_viz.filters.params` and :mod:`agof_viz.filters.state`)."""

from __future__ import annotations

import math

from numba import njit

from agof_viz.filters.jit import KERNEL, PHASE
from agof_viz.filters.linalg import tilt_quat, triad_quat
from agof_viz.filters.params import (
    BIAS_EQ19,
    BIAS_REST,
    G_INITIAL,
    INIT_IDENTITY,
    INIT_TRIAD,
    INT_EXP,
    P_ACC_LOWPASS,
    P_ALPHA,
    P_BETA,
    P_BIAS_FORGET,
    P_BIAS_INNOVATION_MAX,
    P_BIAS_MAX,
    P_BIAS_MOTION_TAU,
    P_BIAS_REST_SIGMA,
    P_BIAS_RULE,
    P_BIAS_SIGMA,
    P_BIAS_TAU,
    P_FRAME,
    P_GRAVITY,
    P_GRAVITY_REF,
    P_GYR_RANGE,
    P_INIT,
    P_INIT_ACC_MAX,
    P_INIT_GYR_MAX,
    P_INIT_TIMEOUT,
    P_INIT_WINDOW,
    P_INTEGRATOR,
    P_MAG_CLEAN_TIME,
    P_REST_ACC,
    P_REST_GYR,
    P_REST_NOISE_TAU,
    P_REST_TAU,
    P_REST_TIME,
    P_REST_TURN_MAX,
    P_RESYNC_SAMPLES,
    P_SAT_INFER_LONG,
    P_SAT_INFER_MIN,
    P_SAT_INFER_RUN,
    P_SAT_LEVEL,
    P_SAT_MAX_SPAN,
    P_SAT_RECOVERY,
    P_UPDATE_RULE,
    P_ZETA,
    RULE_EQ17,
)
from agof_viz.filters.state import (
    S_A0,
    S_ACC_REJ,
    S_ALP,
    S_BIAS,
    S_BIAS_P,
    S_BM_FILL,
    S_BM_FILL_M,
    S_BM_H,
    S_BM_Z,
    S_C_ACC_INVALID,
    S_C_BAD_GYR,
    S_C_BAD_TIME,
    S_C_GYR_SATURATED,
    S_C_MAG_INVALID,
    S_C_MAG_MISSING,
    S_C_SAMPLES,
    S_CORR,
    S_G_PREV,
    S_G_SLOPE,
    S_G_T_CHANGE,
    S_H,
    S_HAS_ALP,
    S_HAS_G_PREV,
    S_HAS_MREF,
    S_HAS_REST_LP,
    S_HAS_T,
    S_INIT_STARTED,
    S_INITIALISED,
    S_KT,
    S_M0,
    S_MAG_CLEAN_T,
    S_MAG_REJ,
    S_MREF,
    S_N_A,
    S_N_BACK,
    S_N_M,
    S_OUT_Q,
    S_Q,
    S_RECOVER,
    S_RECOVERING,
    S_REST,
    S_REST_A,
    S_REST_AF,
    S_REST_G,
    S_REST_GF,
    S_REST_T,
    S_SAT,
    S_SAT_ACTIVE,
    S_SAT_CANDIDATE,
    S_SAT_EXIT,
    S_SAT_RANGE,
    S_SAT_RUN,
    S_SAT_SIGN,
    S_SAT_SLOPE,
    S_SAT_T_EXIT,
    S_SAT_T_IN,
    S_SAT_TURN,
    S_SUM_A,
    S_SUM_AN,
    S_SUM_M,
    S_SUM_MN,
    S_T_BACK,
    S_T_FIRST,
    S_T_PREV,
    S_T_WIN,
    S_TEST_ACC_ERROR,
    S_TEST_DIP,
    S_TEST_DIP_REF,
    S_TEST_MAG_ERROR,
    S_TEST_MAG_THRESHOLD,
    S_USED,
)
from agof_viz.quaternion import exp_s, mul_s, normalize_s, rotate_inv_s, rotate_s

# Readings beyond these are not physical for any MARG board: treated as invalid, never as data.
GYR_LIMIT = 1e3  # rad/s
ACC_LIMIT = 1e4  # m/s²
MAG_LIMIT = 1e5  # µT


@njit(**KERNEL)
def set_mag_reference(s, mx, my, mz, mnorm):
    """ᵉz_m = q̂ ⊗ M ⊗ q̂* (E16) and its magnitude, dip and horizontal direction."""
    q0, qx, qy, qz = s[S_Q], s[S_Q + 1], s[S_Q + 2], s[S_Q + 3]
    rx, ry, rz = rotate_s(q0, qx, qy, qz, mx / mnorm, my / mnorm, mz / mnorm)
    rn = math.sqrt(rx * rx + ry * ry + rz * rz)
    s[S_MREF], s[S_MREF + 1], s[S_MREF + 2] = rx / rn, ry / rn, rz / rn
    h = math.sqrt(rx * rx + ry * ry)
    if h > 1e-9:
        s[S_H], s[S_H + 1] = rx / h, ry / h
    else:
        s[S_H], s[S_H + 1] = 0.0, 1.0
    s[S_M0] = mnorm
    s[S_HAS_MREF] = 1.0
    s[S_TEST_DIP_REF] = -math.asin(max(-1.0, min(1.0, s[S_MREF + 2])))  # what the dip test compares with


@njit(**KERNEL)
def write_output(s, p):
    c0, c1, c2, c3 = p[P_FRAME], p[P_FRAME + 1], p[P_FRAME + 2], p[P_FRAME + 3]
    w, x, y, z = mul_s(c0, c1, c2, c3, s[S_Q], s[S_Q + 1], s[S_Q + 2], s[S_Q + 3])
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s[S_OUT_Q], s[S_OUT_Q + 1], s[S_OUT_Q + 2], s[S_OUT_Q + 3] = w, x, y, z


@njit(**KERNEL)
def lowpass_gain(dt, tau):
    return 1.0 if tau <= 0.0 else 1.0 - math.exp(-dt / tau)


@njit(**PHASE)
def begin_sample(s, has_mag):
    """Count the sample and mark it skipped with both sensors rejected, so that a phase that ends the
    update early leaves consistent flags; the phases that run clear them."""
    s[S_C_SAMPLES] += 1.0
    s[S_USED] = 0.0
    s[S_ACC_REJ] = 1.0
    s[S_MAG_REJ] = 1.0 if has_mag else 0.0
    s[S_CORR] = 0.0
    s[S_KT] = 0.0
    s[S_SAT] = 0.0
    s[S_RECOVERING] = 0.0
    s[S_TEST_ACC_ERROR] = math.nan  # the tests that run fill these in
    s[S_TEST_MAG_ERROR] = math.nan
    s[S_TEST_MAG_THRESHOLD] = math.nan
    s[S_TEST_DIP] = math.nan


@njit(**PHASE)
def time_phase(s, p, t):
    """Δt from timestamps only (§3.9). A repeated or backwards timestamp is skipped and counted, but a run
    of ``resync_samples`` increasing ones behind the last accepted time is a restarted device clock and is
    followed, so one reset does not stop the filter for good. Returns (accepted, Δt; 0 on the first)."""
    if not math.isfinite(t):
        s[S_C_BAD_TIME] += 1.0
        return False, 0.0
    dt = 0.0
    if s[S_HAS_T] > 0:
        dt = t - s[S_T_PREV]
        if not (dt > 0.0):
            s[S_C_BAD_TIME] += 1.0
            if s[S_N_BACK] > 0 and t > s[S_T_BACK]:
                s[S_N_BACK] += 1.0
            else:
                s[S_N_BACK] = 1.0
            s[S_T_BACK] = t
            if s[S_N_BACK] >= p[P_RESYNC_SAMPLES]:
                s[S_T_PREV] = t
                s[S_N_BACK] = 0.0
            return False, dt
    s[S_N_BACK] = 0.0
    return True, dt


@njit(**PHASE)
def validity_phase(s, gx, gy, gz, ax, ay, az, mx, my, mz, has_mag):
    """Readings that are NaN, inf, zero or beyond any board's range are counted and never used (§3.10).
    The gyro drives the update, so without it the sample is skipped; a bad accelerometer or magnetometer
    only drops that sensor. Returns (gyro usable, ‖ω‖, ‖a‖, acc usable, ‖m‖, mag usable)."""
    gnorm = math.sqrt(gx * gx + gy * gy + gz * gz)
    if not (gnorm <= GYR_LIMIT):
        s[S_C_BAD_GYR] += 1.0
        return False, gnorm, 0.0, False, 0.0, False
    an = math.sqrt(ax * ax + ay * ay + az * az)
    acc_ok = an > 1e-9 and an <= ACC_LIMIT
    mnorm = 0.0
    mag_ok = False
    if has_mag:
        mnorm = math.sqrt(mx * mx + my * my + mz * mz)
        mag_ok = mnorm > 1e-9 and mnorm <= MAG_LIMIT
    else:
        s[S_C_MAG_MISSING] += 1.0
    if not acc_ok:
        s[S_C_ACC_INVALID] += 1.0
    if has_mag and not mag_ok:
        s[S_C_MAG_INVALID] += 1.0
    return True, gnorm, an, acc_ok, mnorm, mag_ok


@njit(**KERNEL)
def _initialise_step(s, p, t, gnorm, ax, ay, az, acc_ok, mx, my, mz, mnorm, mag_ok):
    """Accumulate the first still window; initialise from its means when it is long enough (§2.0)."""
    if s[S_INIT_STARTED] == 0:
        s[S_INIT_STARTED] = 1.0
        s[S_T_FIRST] = t
        s[S_T_WIN] = t
    an = math.sqrt(ax * ax + ay * ay + az * az) if acc_ok else 0.0
    still = acc_ok and gnorm <= p[P_INIT_GYR_MAX] and abs(an - p[P_GRAVITY]) <= p[P_INIT_ACC_MAX]
    timed_out = t - s[S_T_FIRST] >= p[P_INIT_TIMEOUT]
    if not still and not timed_out:
        for i in range(3):
            s[S_SUM_A + i] = 0.0
            s[S_SUM_M + i] = 0.0
        s[S_N_A] = 0.0
        s[S_SUM_AN] = 0.0
        s[S_N_M] = 0.0
        s[S_SUM_MN] = 0.0
        s[S_T_WIN] = t
        if acc_ok:  # show the provisional tilt while waiting
            q = tilt_quat(ax, ay, az)
            s[S_Q], s[S_Q + 1], s[S_Q + 2], s[S_Q + 3] = q
        return
    if acc_ok:
        s[S_SUM_A] += ax
        s[S_SUM_A + 1] += ay
        s[S_SUM_A + 2] += az
        s[S_SUM_AN] += an
        s[S_N_A] += 1.0
    if mag_ok:
        s[S_SUM_M] += mx
        s[S_SUM_M + 1] += my
        s[S_SUM_M + 2] += mz
        s[S_SUM_MN] += mnorm
        s[S_N_M] += 1.0
    if s[S_N_A] == 0:
        return
    a0, a1, a2 = s[S_SUM_A] / s[S_N_A], s[S_SUM_A + 1] / s[S_N_A], s[S_SUM_A + 2] / s[S_N_A]
    have_m = s[S_N_M] > 0
    m0, m1, m2 = 0.0, 0.0, 0.0
    if have_m:
        m0, m1, m2 = s[S_SUM_M] / s[S_N_M], s[S_SUM_M + 1] / s[S_N_M], s[S_SUM_M + 2] / s[S_N_M]
    mode = int(p[P_INIT])
    if mode == INIT_IDENTITY:
        q = (1.0, 0.0, 0.0, 0.0)
    elif mode == INIT_TRIAD and have_m:
        q = triad_quat(a0, a1, a2, m0, m1, m2)
    else:
        q = tilt_quat(a0, a1, a2)
    s[S_Q], s[S_Q + 1], s[S_Q + 2], s[S_Q + 3] = q
    if t - s[S_T_WIN] >= p[P_INIT_WINDOW] or timed_out:
        s[S_ALP], s[S_ALP + 1], s[S_ALP + 2] = a0, a1, a2
        s[S_HAS_ALP] = 1.0
        if have_m:
            mean_norm = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
            if mean_norm > 0:
                set_mag_reference(s, m0, m1, m2, mean_norm)
                s[S_M0] = s[S_SUM_MN] / s[S_N_M]
        s[S_MAG_CLEAN_T] = p[P_MAG_CLEAN_TIME]  # the window's field is the reference: trusted
        a_norm = s[S_SUM_AN] / s[S_N_A]
        s[S_A0] = p[P_GRAVITY]
        if int(p[P_GRAVITY_REF]) == G_INITIAL and still and abs(a_norm - p[P_GRAVITY]) <= 0.1 * p[P_GRAVITY]:
            s[S_A0] = a_norm
        for i in range(3):
            s[S_BIAS_P + 4 * i] = p[P_BIAS_SIGMA] ** 2
        s[S_INITIALISED] = 1.0


@njit(**PHASE)
def initialisation_phase(s, p, t, gnorm, ax, ay, az, acc_ok, mx, my, mz, mnorm, mag_ok, has_mag):
    """Until the first still window is complete (E16, §2.0) a sample only feeds that window: there is no
    estimate to correct yet, and the one shown is the window's provisional attitude."""
    _initialise_step(s, p, t, gnorm, ax, ay, az, acc_ok, mx, my, mz, mnorm, mag_ok)
    s[S_USED] = 1.0
    s[S_ACC_REJ] = 0.0 if acc_ok else 1.0
    s[S_MAG_REJ] = 1.0 if has_mag and not mag_ok else 0.0
    write_output(s, p)


REST_JUMP = 3.0
"""A raw reading this many times ``rest_gyr`` (``rest_acc``) from ω̄ (ā) is motion whatever the noise (a
board's gyro noise is ≈ 1 °/s per axis at worst): it ends a rest at once."""


@njit(**KERNEL)
def rest_step(s, p, dt, gx, gy, gz, ax, ay, az, acc_ok):
    """Rest detection (deviation of ω and a, low-passed against their noise, from their slower low-passes,
    held for ``rest_time``, while ω̄ is no turn) and, with
    ``bias_rule='rest'``, bias learning from the low-passed gyro while at rest."""
    if s[S_HAS_REST_LP] == 0:
        if not acc_ok:
            return
        s[S_REST_G], s[S_REST_G + 1], s[S_REST_G + 2] = gx, gy, gz
        s[S_REST_A], s[S_REST_A + 1], s[S_REST_A + 2] = ax, ay, az
        s[S_REST_GF], s[S_REST_GF + 1], s[S_REST_GF + 2] = gx, gy, gz
        s[S_REST_AF], s[S_REST_AF + 1], s[S_REST_AF + 2] = ax, ay, az
        s[S_HAS_REST_LP] = 1.0
        return
    k = lowpass_gain(dt, p[P_REST_TAU])
    kf = lowpass_gain(dt, p[P_REST_NOISE_TAU]) if p[P_REST_NOISE_TAU] > 0 else 1.0
    g = (gx, gy, gz)
    a = (ax, ay, az)
    dev_g, dev_a, jump_g, jump_a, turn = 0.0, 0.0, 0.0, 0.0, 0.0
    for i in range(3):
        s[S_REST_G + i] += k * (g[i] - s[S_REST_G + i])
        s[S_REST_GF + i] += kf * (g[i] - s[S_REST_GF + i])
        dev_g += (s[S_REST_GF + i] - s[S_REST_G + i]) ** 2
        jump_g += (g[i] - s[S_REST_G + i]) ** 2
        turn += s[S_REST_G + i] ** 2
        if acc_ok:
            s[S_REST_A + i] += k * (a[i] - s[S_REST_A + i])
            s[S_REST_AF + i] += kf * (a[i] - s[S_REST_AF + i])
            dev_a += (s[S_REST_AF + i] - s[S_REST_A + i]) ** 2
            jump_a += (a[i] - s[S_REST_A + i]) ** 2
    # judged on the readings low-passed against their noise, but broken at once by a raw reading no noise
    # explains (a jolt must not feed the rest's estimates while the low-pass catches up)
    jump = REST_JUMP**2
    still = (acc_ok and dev_g <= p[P_REST_GYR] ** 2 and dev_a <= p[P_REST_ACC] ** 2
             and jump_g <= jump * p[P_REST_GYR] ** 2 and jump_a <= jump * p[P_REST_ACC] ** 2
             and turn <= p[P_REST_TURN_MAX] ** 2)
    s[S_REST_T] = s[S_REST_T] + dt if still else 0.0
    s[S_REST] = 1.0 if still and s[S_REST_T] >= p[P_REST_TIME] else 0.0
    if s[S_REST] > 0 and s[S_INITIALISED] > 0 and int(p[P_GRAVITY_REF]) == G_INITIAL:
        an = math.sqrt(s[S_REST_A] ** 2 + s[S_REST_A + 1] ** 2 + s[S_REST_A + 2] ** 2)
        if abs(an - p[P_GRAVITY]) <= 0.1 * p[P_GRAVITY]:  # ‖a₀‖: what the accelerometer reads at rest
            s[S_A0] += lowpass_gain(dt, p[P_BIAS_TAU]) * (an - s[S_A0])
    if s[S_REST] > 0 and int(p[P_BIAS_RULE]) == BIAS_REST:
        kb = lowpass_gain(dt, p[P_BIAS_TAU])
        bn = 0.0
        for i in range(3):
            s[S_BIAS + i] += kb * (s[S_REST_G + i] - s[S_BIAS + i])
            bn += s[S_BIAS + i] ** 2
        bn = math.sqrt(bn)
        if bn > p[P_BIAS_MAX]:
            for i in range(3):
                s[S_BIAS + i] *= p[P_BIAS_MAX] / bn
        p_rest = (p[P_BIAS_REST_SIGMA] * p[P_BIAS_SIGMA]) ** 2  # the rest estimate is the better one
        for i in range(9):
            s[S_BIAS_P + i] += kb * ((p_rest if i % 4 == 0 else 0.0) - s[S_BIAS_P + i])


@njit(**KERNEL)
def _reconstruct(s, p, i, rng, s_out, dt):
    """Apply the rotation axis ``i`` lost above the range in the stretch that has just ended (see
    :func:`saturation_phase`); ``s_out`` the slope (rad/s²) with which the reading left the range, 0 if
    unknown (then the entry slope stands for both)."""
    s_in = s[S_SAT_SLOPE + i]
    if not s_out > 0:
        s_out = s_in
    lag = (p[P_SAT_LEVEL] * rng - s[S_SAT_EXIT + i]) / s_out if s_out > 0 else 0.0
    t_out = s[S_SAT_T_EXIT + i] - max(0.0, min(dt, lag))  # when the true rate came back below the range
    span = max(0.0, t_out - s[S_SAT_T_IN + i])
    s[S_SAT_EXIT + i] = 0.0
    if not (p[P_SAT_RECOVERY] > 0 and s[S_INITIALISED] > 0 and span <= p[P_SAT_MAX_SPAN]):
        return
    area = s[S_SAT_SIGN + i] * min(0.5 * (s_in + s_out) * span * span / 6.0, 2.0 / 3.0 * rng * span)
    # about the axis as it was halfway through the stretch, written in today's sensor frame
    d = S_SAT_TURN + 4 * i
    half = math.acos(max(-1.0, min(1.0, s[d])))  # half the stretch's turn angle, as its rotation vector:
    sn = math.sin(half)  # axis · half = v · half / sin(half), v the quaternion's vector part
    f = half / sn if sn > 1e-12 else 1.0
    hq = exp_s(f * s[d + 1], f * s[d + 2], f * s[d + 3])
    mx, my, mz = rotate_inv_s(hq[0], hq[1], hq[2], hq[3], area if i == 0 else 0.0, area if i == 1 else 0.0,
                              area if i == 2 else 0.0)
    m = exp_s(mx, my, mz)
    s[S_Q], s[S_Q + 1], s[S_Q + 2], s[S_Q + 3] = normalize_s(*mul_s(s[S_Q], s[S_Q + 1], s[S_Q + 2],
                                                                   s[S_Q + 3], m[0], m[1], m[2], m[3]))
    s[S_ALP], s[S_ALP + 1], s[S_ALP + 2] = rotate_inv_s(m[0], m[1], m[2], m[3], s[S_ALP], s[S_ALP + 1],
                                                        s[S_ALP + 2])


@njit(**PHASE)
def saturation_phase(s, p, t, dt, gx, gy, gz):
    """Gyro saturation: an axis at ``sat_level`` of the range (``gyr_range``, or inferred from flat tops of
    identical readings ≥ ``sat_infer_min``: two at one level, or one long one) is saturated, and its
    reading is short of the true rate. A range is inferred only once (the first), and only where none
    is given.

    With ``sat_recovery`` > 0, the rotation lost above the range is reconstructed per axis and stretch from
    the time T the true rate stayed above it (crossings interpolated) and the slopes s_in, s_out with which
    the reading arrived and left: the excess is taken as a parabola, area (s_in + s_out)/2·T²/6 (94 % of
    a clipped sine peak at 1.7× the range), at most that of an excess as high as the range, and only for
    stretches up to ``sat_max_span`` (a longer one is no peak whose shape the slopes tell). It is applied
    one sample after the axis leaves saturation (when s_out is known), to the estimate and the low-passed
    accelerometer alike, about that axis as it was halfway through the stretch. Returns whether this
    sample is saturated."""
    if p[P_GYR_RANGE] > 0:
        s[S_SAT_RANGE] = p[P_GYR_RANGE]
    g = (gx, gy, gz)
    r = (1.0, 0.0, 0.0, 0.0)  # this sample's turn, computed only inside a stretch
    have_r = False
    saturated = False
    for i in range(3):
        v, prev = g[i], s[S_G_PREV + i]
        a = abs(v)
        flat = s[S_HAS_G_PREV] > 0 and v == prev and a >= p[P_SAT_INFER_MIN]
        s[S_SAT_RUN + i] = s[S_SAT_RUN + i] + 1.0 if flat else 0.0
        inferred = False
        run = s[S_SAT_RUN + i] + 1.0  # identical readings so far
        if p[P_GYR_RANGE] <= 0 and s[S_SAT_RANGE] == 0 and run >= p[P_SAT_INFER_RUN]:
            if run >= p[P_SAT_INFER_LONG] or (run == p[P_SAT_INFER_RUN] and v == s[S_SAT_CANDIDATE + i]):
                s[S_SAT_RANGE] = a  # the flat top is the range (its stretch began at the last change)
                inferred = True
            elif run == p[P_SAT_INFER_RUN]:
                s[S_SAT_CANDIDATE + i] = v
        rng = s[S_SAT_RANGE]
        sat = rng > 0 and a >= p[P_SAT_LEVEL] * rng
        d = S_SAT_TURN + 4 * i
        if s[S_SAT_EXIT + i] > 0:  # a stretch ended on the previous sample: now its exit slope is known
            s_out = (s[S_SAT_EXIT + i] - a) / dt if not sat and dt > 0 else 0.0
            _reconstruct(s, p, i, rng, s_out, dt)
        if sat and s[S_SAT_ACTIVE + i] == 0:
            s[S_SAT_ACTIVE + i] = 1.0
            s[S_SAT_SIGN + i] = 1.0 if v > 0 else -1.0
            if inferred:  # the flat top began when the reading last changed
                s[S_SAT_T_IN + i] = s[S_G_T_CHANGE + i] - 0.5 * dt
                s[S_SAT_SLOPE + i] = abs(s[S_G_SLOPE + 2 * i])
            else:  # crossed the range between the previous reading and this one
                slope = abs(s[S_G_SLOPE + 2 * i + 1])
                lead = (p[P_SAT_LEVEL] * rng - abs(prev)) / slope if slope > 0 else 0.5 * dt
                s[S_SAT_T_IN + i] = t - dt + max(0.0, min(dt, lead))
                s[S_SAT_SLOPE + i] = slope
            s[d], s[d + 1], s[d + 2], s[d + 3] = 1.0, 0.0, 0.0, 0.0
        if s[S_SAT_ACTIVE + i] > 0:
            if not have_r:
                r = exp_s((gx - s[S_BIAS]) * dt, (gy - s[S_BIAS + 1]) * dt, (gz - s[S_BIAS + 2]) * dt)
                have_r = True
            s[d], s[d + 1], s[d + 2], s[d + 3] = normalize_s(*mul_s(s[d], s[d + 1], s[d + 2], s[d + 3],
                                                                   r[0], r[1], r[2], r[3]))
        if not sat and s[S_SAT_ACTIVE + i] > 0:
            s[S_SAT_ACTIVE + i] = 0.0
            s[S_SAT_EXIT + i], s[S_SAT_T_EXIT + i] = max(a, 1e-9), t
        if not sat and s[S_HAS_G_PREV] > 0 and v != prev and dt > 0:
            s[S_G_SLOPE + 2 * i] = s[S_G_SLOPE + 2 * i + 1]
            s[S_G_SLOPE + 2 * i + 1] = (v - prev) / dt
            s[S_G_T_CHANGE + i] = t
        s[S_G_PREV + i] = v
        saturated = saturated or sat
    s[S_HAS_G_PREV] = 1.0
    s[S_SAT] = 1.0 if saturated else 0.0
    if saturated:
        s[S_C_GYR_SATURATED] += 1.0
        s[S_RECOVER] = p[P_SAT_RECOVERY]
    return saturated


@njit(**KERNEL)
def _bias_observe(s, p, dt, ux, uy, uz, z):
    """One scalar Kalman update of the bias along the unit vector u (sensor frame) from the innovation
    ``z`` (rad/s), with the noise that gives the gain 1/``bias_motion_tau`` at the prior uncertainty."""
    r = p[P_BIAS_SIGMA] ** 2 * p[P_BIAS_MOTION_TAU] / dt
    lim = p[P_BIAS_INNOVATION_MAX] * p[P_BIAS_SIGMA]
    z = max(-lim, min(lim, z))
    u = (ux, uy, uz)
    pu0, pu1, pu2 = 0.0, 0.0, 0.0
    for j in range(3):
        pu0 += s[S_BIAS_P + j] * u[j]
        pu1 += s[S_BIAS_P + 3 + j] * u[j]
        pu2 += s[S_BIAS_P + 6 + j] * u[j]
    upu = ux * pu0 + uy * pu1 + uz * pu2
    if not upu > 0.0:
        return
    inv = 1.0 / (upu + r)
    pu = (pu0, pu1, pu2)
    for i in range(3):
        s[S_BIAS + i] += pu[i] * inv * z
        for j in range(3):
            s[S_BIAS_P + 3 * i + j] -= pu[i] * pu[j] * inv


@njit(**PHASE)
def bias_phase(s, p, dt_c, gx, gy, gz, have_dir, ex, ey, ez, frozen, q0, qx, qy, qz, acc_used, mag_used,
                steady):
    """Gyro bias by eq. 19: ω_b moves along ω_e at rate ζ, clamped to ``bias_max``; not on samples where
    a sensor was rejected with ``bias_freeze`` (§3.7), whose ω_e then says nothing about the bias.
    (``bias_rule='rest'`` learns it in :func:`rest_step` instead.)

    Learned in motion (``bias_motion_tau``): a bias error turns the estimate away from the vectors at
    its own rate, so the correction rate c = β ω_e that holds it settles, with the lag of the accelerometer
    low-pass, at the error's horizontal components (earth frame) and, while the magnetometer is used, at
    its vertical one. So c in the earth frame and the rows of R that map the bias into it are low-passed
    alike, and each row is one scalar Kalman update. Without the field the update is kept off the current
    vertical, whose bias turns the heading, which nothing observes then (the covariance is not; a
    simplification). The uncertainty grows back over ``bias_forget`` and shrinks at rest. Only on
    ``steady`` samples with a usable accelerometer: not at rest, not saturated or recovering. Returns the
    rate ω − ω_b."""
    if have_dir and not frozen and int(p[P_BIAS_RULE]) == BIAS_EQ19:
        zdt = p[P_ZETA] * dt_c
        s[S_BIAS] += zdt * ex
        s[S_BIAS + 1] += zdt * ey
        s[S_BIAS + 2] += zdt * ez
    if p[P_BIAS_MOTION_TAU] > 0 and dt_c > 0:
        grow = p[P_BIAS_SIGMA] ** 2 / max(p[P_BIAS_FORGET], 1e-9) * dt_c
        for i in range(3):
            if s[S_BIAS_P + 4 * i] < p[P_BIAS_SIGMA] ** 2:
                s[S_BIAS_P + 4 * i] += grow
        if not (have_dir and steady and acc_used and s[S_REST] == 0):
            s[S_BM_FILL], s[S_BM_FILL_M] = 0.0, 0.0  # the low-passes start again
        else:
            tau = p[P_ACC_LOWPASS] if p[P_ACC_LOWPASS] > 0 else 1.0
            k = lowpass_gain(dt_c, tau)
            if s[S_BM_FILL] == 0:
                k = 1.0
            beta = p[P_BETA]
            # R (sensor → earth) from q; its row j is earth axis j in the sensor frame
            m = (1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy - q0 * qz), 2.0 * (qx * qz + q0 * qy),
                 2.0 * (qx * qy + q0 * qz), 1.0 - 2.0 * (qx * qx + qz * qz), 2.0 * (qy * qz - q0 * qx),
                 2.0 * (qx * qz - q0 * qy), 2.0 * (qy * qz + q0 * qx), 1.0 - 2.0 * (qx * qx + qy * qy))
            for j in range(3):
                cj = beta * (m[3 * j] * ex + m[3 * j + 1] * ey + m[3 * j + 2] * ez)  # (R c)_j
                for i in range(3):
                    s[S_BM_H + 3 * j + i] += k * (m[3 * j + i] - s[S_BM_H + 3 * j + i])
                s[S_BM_Z + j] += k * (cj - s[S_BM_Z + j])
            s[S_BM_FILL] += dt_c
            s[S_BM_FILL_M] = s[S_BM_FILL_M] + dt_c if mag_used else 0.0
            rows = 2 if s[S_BM_FILL_M] < tau else 3  # the vertical only while the field is trusted
            if s[S_BM_FILL] >= tau:
                b0x, b0y, b0z = s[S_BIAS], s[S_BIAS + 1], s[S_BIAS + 2]
                for j in range(rows):
                    _bias_observe(s, p, dt_c, s[S_BM_H + 3 * j], s[S_BM_H + 3 * j + 1], s[S_BM_H + 3 * j + 2],
                                  s[S_BM_Z + j])
                if rows == 2:  # without the field, leave the heading rate alone
                    ux, uy, uz = rotate_inv_s(q0, qx, qy, qz, 0.0, 0.0, 1.0)
                    dx, dy, dz = s[S_BIAS] - b0x, s[S_BIAS + 1] - b0y, s[S_BIAS + 2] - b0z
                    du = dx * ux + dy * uy + dz * uz
                    s[S_BIAS] -= du * ux
                    s[S_BIAS + 1] -= du * uy
                    s[S_BIAS + 2] -= du * uz
    bx, by, bz = s[S_BIAS], s[S_BIAS + 1], s[S_BIAS + 2]
    bn = math.sqrt(bx * bx + by * by + bz * bz)
    if bn > p[P_BIAS_MAX]:
        f = p[P_BIAS_MAX] / bn
        bx, by, bz = bx * f, by * f, bz * f
        s[S_BIAS], s[S_BIAS + 1], s[S_BIAS + 2] = bx, by, bz
    return gx - bx, gy - by, gz - bz


@njit(**PHASE)
def integration_phase(s, p, dt_c, dt_i, q0, qx, qy, qz, wx, wy, wz, dq0, dqx, dqy, dqz, ex, ey, ez, dt_g):
    """The update (eq. 18, E9–E12): the gyro rate held over Δt_i, the correction −β over Δt_c (so a long
    gap does not apply a long correction, §3.9), by Euler then normalisation or by the exact rotation
    ('exp'). Also the implicit gain k_t of eq. 17, which scales the step by 1 − k_t only under the literal
    'eq17' rule (E9). ``dt_g`` is the Δt of the gyro term: 0 when ``predict_first`` has applied it."""
    beta = p[P_BETA]
    qdot_w = 0.5 * math.sqrt(wx * wx + wy * wy + wz * wz)
    denom_k = beta + p[P_ALPHA] * qdot_w
    k_t = beta / denom_k if denom_k > 0 else 1.0
    s[S_KT] = k_t
    scale = 1.0 - k_t if int(p[P_UPDATE_RULE]) == RULE_EQ17 else 1.0
    if int(p[P_INTEGRATOR]) == INT_EXP:
        r = exp_s(scale * (wx * dt_g - beta * dt_c * ex),
                  scale * (wy * dt_g - beta * dt_c * ey),
                  scale * (wz * dt_g - beta * dt_c * ez))
        n = mul_s(q0, qx, qy, qz, r[0], r[1], r[2], r[3])
    else:
        w = mul_s(q0, qx, qy, qz, 0.0, 0.5 * wx, 0.5 * wy, 0.5 * wz)
        n = (q0 + scale * (w[0] * dt_g - beta * dq0 * dt_c),
             qx + scale * (w[1] * dt_g - beta * dqx * dt_c),
             qy + scale * (w[2] * dt_g - beta * dqy * dt_c),
             qz + scale * (w[3] * dt_g - beta * dqz * dt_c))
    n = normalize_s(n[0], n[1], n[2], n[3])
    s[S_Q], s[S_Q + 1], s[S_Q + 2], s[S_Q + 3] = n
    s[S_USED] = 1.0
    write_output(s, p)
