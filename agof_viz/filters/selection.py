"""Vector selection and the correction's direction (docs/filter.md §2.1–§2.3): which accelerometer and
magnetometer vectors enter the residual ε (measured, low-passed, or replaced by their prediction), and the
direction q̇_ε, ω_e the update corrects along, by the Jacobian and correction the options choose."""

from __future__ import annotations

import math

from numba import njit

from agof_viz.filters.jit import KERNEL, PHASE
from agof_viz.filters.linalg import cross, half_form, half_form_jacobian, lu_solve, sym_pinv_solve
from agof_viz.filters.params import (
    CORR_PROPORTIONAL,
    G_INITIAL,
    JAC_HOMOGENEOUS,
    JAC_TANGENT,
    LM,
    MAG_HEADING,
    P_ACC_LOWPASS,
    P_BETA,
    P_CORRECTION,
    P_DELTA_FLOOR,
    P_EPS_ACC,
    P_EPS_DIP,
    P_EPS_MAG,
    P_EPS_MAG_REL,
    P_GRAVITY,
    P_GRAVITY_REF,
    P_JACOBIAN,
    P_K_HEADING,
    P_K_TILT,
    P_LM_MU,
    P_MAG_CLEAN_TIME,
    P_MAG_CORRECTION,
    P_MAG_REF,
    P_MAG_TEST_TAU,
    P_RCOND,
    P_RECOVERY_ACC_TAU,
    P_RECOVERY_CAP,
    P_RECOVERY_GAIN,
    P_RHO_ACC,
    P_RHO_MAG,
    P_SELECTION,
    P_SOLVER,
    PINV,
    REF_DIP,
    SEL_OFF,
    SEL_PREDICTED,
)
from agof_viz.filters.phases import lowpass_gain, set_mag_reference
from agof_viz.filters.state import (
    _W_A,
    _W_A2,
    _W_B,
    _W_B2,
    _W_E,
    _W_J,
    _W_V,
    _W_X,
    S_A0,
    S_ACC_REJ,
    S_ALP,
    S_BIAS,
    S_C_ACC_REJECTED,
    S_C_MAG_REJECTED,
    S_CORR,
    S_DIP_LP,
    S_H,
    S_HAS_ALP,
    S_HAS_MLP,
    S_HAS_MREF,
    S_M0,
    S_MAG_CLEAN_T,
    S_MAG_REJ,
    S_MN_LP,
    S_MREF,
    S_TEST_ACC_ERROR,
    S_TEST_DIP,
    S_TEST_DIP_REF,
    S_TEST_MAG_ERROR,
    S_TEST_MAG_THRESHOLD,
)
from agof_viz.quaternion import exp_s, mul_s, rotate_inv_s, rotate_s


@njit(**KERNEL)
def _solve_normal(p, ws, n):
    """Solve the normal equations in the workspace (A n×n, b) into its x, as ``solver`` says."""
    a = ws[_W_A:_W_A + n * n].reshape((n, n))
    v = ws[_W_V:_W_V + n * n].reshape((n, n))
    a2 = ws[_W_A2:_W_A2 + n * n].reshape((n, n))
    b, b2, x = ws[_W_B:_W_B + n], ws[_W_B2:_W_B2 + n], ws[_W_X:_W_X + n]
    solver = int(p[P_SOLVER])
    if solver == LM:
        for i in range(n):
            a[i, i] += p[P_LM_MU]
        if not lu_solve(a, b, n, x):
            for i in range(n):
                x[i] = 0.0
    elif solver == PINV:
        sym_pinv_solve(a, b, n, p[P_RCOND], v, x)
    else:
        for i in range(n):  # keep a copy: lu_solve destroys a and b
            b2[i] = b[i]
            for j in range(n):
                a2[i, j] = a[i, j]
        if not lu_solve(a, b, n, x):
            sym_pinv_solve(a2, b2, n, 1e-15, v, x)


@njit(**KERNEL)
def _lowpass_acc(s, dt, wx, wy, wz, ax, ay, az, acc_ok, tau):
    """Carry the low-passed accelerometer along with the gyro rotation of this sample (so it stays fixed
    in an almost inertial frame), then blend in the new reading."""
    if s[S_HAS_ALP] > 0:
        r = exp_s(wx * dt, wy * dt, wz * dt)
        s[S_ALP], s[S_ALP + 1], s[S_ALP + 2] = rotate_inv_s(r[0], r[1], r[2], r[3], s[S_ALP],
                                                            s[S_ALP + 1], s[S_ALP + 2])
    if not acc_ok:
        return
    if s[S_HAS_ALP] == 0:
        s[S_ALP], s[S_ALP + 1], s[S_ALP + 2] = ax, ay, az
        s[S_HAS_ALP] = 1.0
        return
    k = lowpass_gain(dt, tau)
    s[S_ALP] += k * (ax - s[S_ALP])
    s[S_ALP + 1] += k * (ay - s[S_ALP + 1])
    s[S_ALP + 2] += k * (az - s[S_ALP + 2])


@njit(**KERNEL)
def _proportional_rate(p, pax, pay, paz, Ax, Ay, Az, mag_rows, pmx, pmy, pmz, Mx, My, Mz, recovering):
    """Correction rate c (rad/s, sensor frame; the estimate turns by −c): tilt error × ``k_tilt`` about
    pa × A and heading error × ``k_heading`` (about up, or about pm × M for the full magnetometer), each
    capped at 2β; while ``recovering`` from a gyro saturation, the tilt at a gain of at least
    ``recovery_gain`` under a cap ``recovery_cap`` times higher (not the heading: a field that passes the
    tests can still be off, and pulling it harder costs more than it repairs). Also returns the total
    error angle (rad)."""
    cap = 2.0 * p[P_BETA]
    k_tilt, k_heading, cap_tilt = p[P_K_TILT], p[P_K_HEADING], cap
    if recovering:
        k_tilt, cap_tilt = max(k_tilt, p[P_RECOVERY_GAIN]), cap * p[P_RECOVERY_CAP]
    cx, cy, cz = 0.0, 0.0, 0.0
    gax, gay, gaz = cross(pax, pay, paz, Ax, Ay, Az)
    sa = math.sqrt(gax * gax + gay * gay + gaz * gaz)
    tilt = math.atan2(sa, pax * Ax + pay * Ay + paz * Az)
    if sa > 1e-12:
        rate = min(p[P_RHO_ACC] * k_tilt * tilt, cap_tilt) / sa
        cx, cy, cz = gax * rate, gay * rate, gaz * rate
    heading = 0.0
    if mag_rows:
        if int(p[P_MAG_CORRECTION]) == MAG_HEADING:
            cm = pmx * pax + pmy * pay + pmz * paz
            hmx, hmy, hmz = pmx - cm * pax, pmy - cm * pay, pmz - cm * paz
            cM = Mx * pax + My * pay + Mz * paz
            hMx, hMy, hMz = Mx - cM * pax, My - cM * pay, Mz - cM * paz
            if hmx * hmx + hmy * hmy + hmz * hmz > 1e-6 and hMx * hMx + hMy * hMy + hMz * hMz > 1e-6:
                gx, gy, gz = cross(hmx, hmy, hmz, hMx, hMy, hMz)
                heading = math.atan2(pax * gx + pay * gy + paz * gz, hmx * hMx + hmy * hMy + hmz * hMz)
                rate = min(p[P_RHO_MAG] * k_heading * abs(heading), cap)
                rate = rate if heading > 0 else -rate
                cx, cy, cz = cx + rate * pax, cy + rate * pay, cz + rate * paz
        else:
            gmx, gmy, gmz = cross(pmx, pmy, pmz, Mx, My, Mz)
            sm = math.sqrt(gmx * gmx + gmy * gmy + gmz * gmz)
            heading = math.atan2(sm, pmx * Mx + pmy * My + pmz * Mz)
            if sm > 1e-12:
                rate = min(p[P_RHO_MAG] * k_heading * heading, cap) / sm
                cx, cy, cz = cx + gmx * rate, cy + gmy * rate, cz + gmz * rate
    return cx, cy, cz, math.sqrt(tilt * tilt + heading * heading)


@njit(**PHASE)
def acc_selection(s, p, dt_i, q0, qx, qy, qz, gx, gy, gz, ax, ay, az, an, acc_ok, recovering):
    """The accelerometer vector A of ε (§2.1): the low-passed vector when ``acc_lowpass`` is on (it is
    also the one ε_a tests), else the raw one; a rejected A is replaced by the prediction from q̂_f,t (E17).
    Predictions go through :func:`half_form`, as the residual does, so a replaced vector gives a residual
    of exactly 0 (a rounding-level one would be normalised into a full step in a random direction).
    While ``recovering`` from a gyro saturation the low-pass is short (``recovery_acc_tau``), so that the
    tilt the clipped gyro carried into the low-passed vector is replaced within a fraction of a second.
    Returns (used, A, predicted up pa)."""
    if p[P_ACC_LOWPASS] > 0:
        tau = min(p[P_ACC_LOWPASS], p[P_RECOVERY_ACC_TAU]) if recovering else p[P_ACC_LOWPASS]
        _lowpass_acc(s, dt_i, gx - s[S_BIAS], gy - s[S_BIAS + 1], gz - s[S_BIAS + 2], ax, ay, az, acc_ok, tau)
        if acc_ok:
            ax, ay, az = s[S_ALP], s[S_ALP + 1], s[S_ALP + 2]
            an = math.sqrt(ax * ax + ay * ay + az * az)
    pax, pay, paz = half_form(q0, qx, qy, qz, 0.0, 0.0, 1.0)  # predicted up, sensor frame
    acc_used = False
    if acc_ok:  # the ε_a test, on the number exposed as acc_error (reported but ignored with selection off)
        err = abs(an - (s[S_A0] if int(p[P_GRAVITY_REF]) == G_INITIAL else p[P_GRAVITY]))
        s[S_TEST_ACC_ERROR] = err
        acc_used = int(p[P_SELECTION]) == SEL_OFF or err <= p[P_EPS_ACC]
    if acc_used:
        Ax, Ay, Az = ax / an, ay / an, az / an
    else:
        Ax, Ay, Az = pax, pay, paz
    s[S_ACC_REJ] = 0.0 if acc_used else 1.0
    if not acc_used:
        s[S_C_ACC_REJECTED] += 1.0
    return acc_used, Ax, Ay, Az, pax, pay, paz


@njit(**PHASE)
def _mag_disturbed(s, p, dt_c, mnorm, up_m):
    """The magnetometer's disturbance tests: | ‖m‖ − ‖m₀‖ | > ε_m (§IV-D2) and, with ``eps_dip``, the dip
    off the reference dip (§3.5); optionally on low-passed values (``mag_test_tau``) so noise alone does
    not fail them, and with hysteresis (``mag_clean_time``) so a field crossing them now and then is not
    trusted each time."""
    eps_m = p[P_EPS_MAG]
    if math.isfinite(p[P_EPS_MAG_REL]):
        eps_m = p[P_EPS_MAG_REL] * s[S_M0]
    tested_norm, tested_dip = mnorm, math.asin(up_m)
    if p[P_MAG_TEST_TAU] > 0:
        if s[S_HAS_MLP] == 0:
            s[S_MN_LP], s[S_DIP_LP], s[S_HAS_MLP] = tested_norm, tested_dip, 1.0
        k_lp = lowpass_gain(dt_c, p[P_MAG_TEST_TAU])
        s[S_MN_LP] += k_lp * (tested_norm - s[S_MN_LP])
        s[S_DIP_LP] += k_lp * (tested_dip - s[S_DIP_LP])
        tested_norm, tested_dip = s[S_MN_LP], s[S_DIP_LP]
    # the tests compare the numbers they expose (test_… slots); the dip is stored positive below the
    # horizon, −asin(up · M), which changes no difference's magnitude
    err = abs(tested_norm - s[S_M0])
    s[S_TEST_MAG_ERROR], s[S_TEST_MAG_THRESHOLD] = err, eps_m
    disturbed = err > eps_m
    if math.isfinite(p[P_EPS_DIP]):
        s[S_TEST_DIP] = -tested_dip
        if abs(s[S_TEST_DIP] - s[S_TEST_DIP_REF]) > p[P_EPS_DIP]:
            disturbed = True
    s[S_MAG_CLEAN_T] = 0.0 if disturbed else s[S_MAG_CLEAN_T] + dt_c
    if p[P_MAG_CLEAN_TIME] > 0 and s[S_MAG_CLEAN_T] < p[P_MAG_CLEAN_TIME]:
        disturbed = True
    return disturbed


@njit(**PHASE)
def mag_selection(s, p, dt_c, q0, qx, qy, qz, pax, pay, paz, mx, my, mz, mnorm, mag_ok, has_mag):
    """The magnetometer vector M of ε and the reference ᵉz_m,t it is compared with (§2.1, §3.3). The
    reference is fixed at initialisation ('fixed') or takes its dip from this sample ('dip_adaptive'). A
    rejected M is replaced by its prediction from the adaptive reference q̂ ⊗ M ⊗ q̂* ('replace', the paper)
    or the trusted reference is predicted ('predicted'); either way its residual is 0. Returns (used,
    rows in ε, M, ᵉz_m,t)."""
    mag_used = False
    mag_rows = False
    Mx, My, Mz = 0.0, 0.0, 0.0
    rx, ry, rz = 0.0, 0.0, 0.0
    if mag_ok:
        selection = int(p[P_SELECTION])
        Mx, My, Mz = mx / mnorm, my / mnorm, mz / mnorm
        if s[S_HAS_MREF] == 0:  # first field reading after a mag-less start
            set_mag_reference(s, mx, my, mz, mnorm)
        up_m = max(-1.0, min(1.0, pax * Mx + pay * My + paz * Mz))  # sin of −dip, measured
        if int(p[P_MAG_REF]) == REF_DIP:
            c = math.sqrt(1.0 - up_m * up_m)
            rx, ry, rz = s[S_H] * c, s[S_H + 1] * c, up_m
        else:
            rx, ry, rz = s[S_MREF], s[S_MREF + 1], s[S_MREF + 2]
        disturbed = _mag_disturbed(s, p, dt_c, mnorm, up_m)
        mag_used = selection == SEL_OFF or not disturbed
        mag_rows = True
        if not mag_used:
            if selection == SEL_PREDICTED:
                Mx, My, Mz = half_form(q0, qx, qy, qz, rx, ry, rz)
            else:
                rx, ry, rz = rotate_s(q0, qx, qy, qz, Mx, My, Mz)
                Mx, My, Mz = half_form(q0, qx, qy, qz, rx, ry, rz)
    s[S_MAG_REJ] = 1.0 if has_mag and not mag_used else 0.0
    if has_mag and not mag_used:
        s[S_C_MAG_REJECTED] += 1.0
    return mag_used, mag_rows, Mx, My, Mz, rx, ry, rz


@njit(**PHASE)
def _proportional_direction(s, p, q0, qx, qy, qz, pax, pay, paz, Ax, Ay, Az, mag_rows, pmx, pmy, pmz,
                            Mx, My, Mz, recovering):
    """``correction='proportional'``: the rate c of :func:`_proportional_rate`, written as the fixed-size
    correction's ω_e = c/β and q̇_ε = ½ q̂ ⊗ [0 ω_e], so that the update's β ω_e is c. Reports half the
    error angle as the correction size. Returns (have a direction, q̇_ε, ω_e)."""
    cx, cy, cz, angle = _proportional_rate(p, pax, pay, paz, Ax, Ay, Az, mag_rows, pmx, pmy, pmz, Mx, My, Mz,
                                           recovering)
    s[S_CORR] = 0.5 * angle
    if p[P_BETA] > 0 and (cx != 0.0 or cy != 0.0 or cz != 0.0):
        ex, ey, ez = cx / p[P_BETA], cy / p[P_BETA], cz / p[P_BETA]
        dq0, dqx, dqy, dqz = mul_s(q0, qx, qy, qz, 0.0, 0.5 * ex, 0.5 * ey, 0.5 * ez)
        return True, dq0, dqx, dqy, dqz, ex, ey, ez
    return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0


@njit(**PHASE)
def _tangent_step(p, ws, q0, qx, qy, qz, pax, pay, paz, Ax, Ay, Az, mag_rows, pmx, pmy, pmz, Mx, My, Mz):
    """Gauss-Newton in the 3-parameter tangent space (§2.3), which has no singular JᵀJ at the identity
    (E7). 'heading_only' lets the magnetometer turn the estimate about the predicted up only (§3.3), so
    tilt comes from the accelerometer alone. Returns Δq = ½ q̂ ⊗ [0 u] (ascent sense, E6)."""
    rho_a, rho_m = p[P_RHO_ACC], p[P_RHO_MAG]
    gax, gay, gaz = cross(pax, pay, paz, Ax, Ay, Az)
    if int(p[P_MAG_CORRECTION]) == MAG_HEADING:
        ux, uy, uz = 0.0, 0.0, 0.0
        if rho_a > 0:
            ux, uy, uz = gax, gay, gaz
        if mag_rows and rho_m > 0:
            cpa = pax * pmx + pay * pmy + paz * pmz
            s2 = 1.0 - cpa * cpa
            if s2 > 1e-6:
                gmx, gmy, gmz = cross(pmx, pmy, pmz, Mx, My, Mz)
                k = (pax * gmx + pay * gmy + paz * gmz) / s2
                ux += k * pax
                uy += k * pay
                uz += k * paz
    else:
        a = ws[_W_A:_W_A + 9].reshape((3, 3))
        b = ws[_W_B:_W_B + 3]
        ra2, rm2 = rho_a * rho_a, (rho_m * rho_m if mag_rows else 0.0)
        pa = (pax, pay, paz)
        pm = (pmx, pmy, pmz)
        for i in range(3):
            for j in range(3):
                a[i, j] = (ra2 + rm2 if i == j else 0.0) - ra2 * pa[i] * pa[j] - rm2 * pm[i] * pm[j]
        gmx, gmy, gmz = cross(pmx, pmy, pmz, Mx, My, Mz)
        b[0] = ra2 * gax + rm2 * gmx
        b[1] = ra2 * gay + rm2 * gmy
        b[2] = ra2 * gaz + rm2 * gmz
        _solve_normal(p, ws, 3)
        ux, uy, uz = ws[_W_X], ws[_W_X + 1], ws[_W_X + 2]
    return mul_s(q0, qx, qy, qz, 0.0, 0.5 * ux, 0.5 * uy, 0.5 * uz)  # q ⊗ exp(u/2) − q ≈ ½ q ⊗ [0 u]


@njit(**PHASE)
def _quaternion_step(p, ws, q0, qx, qy, qz, Ax, Ay, Az, mag_rows, Mx, My, Mz, rx, ry, rz, homogeneous):
    """Gauss-Newton over the 4 quaternion components, as printed (eqs. 11–15 with E1–E5): JᵀJ Δq = Jᵀε,
    ρ-weighted rows, solved as ``solver`` says (the paper form's JᵀJ is singular at the identity, E7).
    Returns Δq."""
    rho_a, rho_m = p[P_RHO_ACC], p[P_RHO_MAG]
    jm = ws[_W_J:_W_J + 24].reshape((6, 4))
    e = ws[_W_E:_W_E + 6]
    a = ws[_W_A:_W_A + 16].reshape((4, 4))
    b = ws[_W_B:_W_B + 4]
    half_form_jacobian(q0, qx, qy, qz, 0.0, 0.0, 1.0, homogeneous, jm, 0)
    fa = half_form(q0, qx, qy, qz, 0.0, 0.0, 1.0)
    e[0], e[1], e[2] = fa[0] - Ax, fa[1] - Ay, fa[2] - Az
    rows = 3
    if mag_rows:
        half_form_jacobian(q0, qx, qy, qz, rx, ry, rz, homogeneous, jm, 3)
        fm = half_form(q0, qx, qy, qz, rx, ry, rz)
        e[3], e[4], e[5] = fm[0] - Mx, fm[1] - My, fm[2] - Mz
        rows = 6
    for i in range(4):
        b[i] = 0.0
        for j in range(4):
            a[i, j] = 0.0
    for r in range(rows):
        w2 = rho_a * rho_a if r < 3 else rho_m * rho_m
        for i in range(4):
            b[i] += w2 * jm[r, i] * e[r]
            for j in range(4):
                a[i, j] += w2 * jm[r, i] * jm[r, j]
    _solve_normal(p, ws, 4)
    return ws[_W_X], ws[_W_X + 1], ws[_W_X + 2], ws[_W_X + 3]


@njit(**PHASE)
def _unit_direction(s, p, q0, qx, qy, qz, dq0, dqx, dqy, dqz):
    """q̇_ε = Δq/‖Δq‖ (eq. 18; softened to Δq/max(‖Δq‖, floor/2), §3.6) and ω_e = 2 (q̂_f,t* ⊗ q̇_ε)_vec
    (E13), with the 0/0 guard (E14): no direction when both sensors were replaced by their predictions.
    Reports ‖Δq‖ as the correction size. Returns (have a direction, q̇_ε, ω_e)."""
    dnorm = math.sqrt(dq0 * dq0 + dqx * dqx + dqy * dqy + dqz * dqz)
    s[S_CORR] = dnorm
    if not (math.isfinite(dnorm) and dnorm > 1e-12):
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    den = max(dnorm, 0.5 * p[P_DELTA_FLOOR])
    dq0, dqx, dqy, dqz = dq0 / den, dqx / den, dqy / den, dqz / den
    we = mul_s(q0, -qx, -qy, -qz, dq0, dqx, dqy, dqz)
    return True, dq0, dqx, dqy, dqz, 2.0 * we[1], 2.0 * we[2], 2.0 * we[3]


@njit(**PHASE)
def direction_phase(s, p, ws, q0, qx, qy, qz, pax, pay, paz, Ax, Ay, Az, mag_rows, Mx, My, Mz, rx, ry, rz,
                     recovering):
    """The correction's direction q̇_ε and ω_e (the update turns by −β ω_e) from the residual between the
    predicted and the selected vectors, by the Jacobian and correction the options choose. Returns (have
    a direction, q̇_ε, ω_e)."""
    jac = int(p[P_JACOBIAN])
    if jac == JAC_TANGENT:
        pmx, pmy, pmz = 0.0, 0.0, 0.0  # predicted field direction
        if mag_rows:
            pmx, pmy, pmz = half_form(q0, qx, qy, qz, rx, ry, rz)
        if int(p[P_CORRECTION]) == CORR_PROPORTIONAL:
            return _proportional_direction(s, p, q0, qx, qy, qz, pax, pay, paz, Ax, Ay, Az, mag_rows,
                                           pmx, pmy, pmz, Mx, My, Mz, recovering)
        dq0, dqx, dqy, dqz = _tangent_step(p, ws, q0, qx, qy, qz, pax, pay, paz, Ax, Ay, Az, mag_rows,
                                           pmx, pmy, pmz, Mx, My, Mz)
    else:
        dq0, dqx, dqy, dqz = _quaternion_step(p, ws, q0, qx, qy, qz, Ax, Ay, Az, mag_rows, Mx, My, Mz,
                                              rx, ry, rz, jac == JAC_HOMOGENEOUS)
    return _unit_direction(s, p, q0, qx, qy, qz, dq0, dqx, dqy, dqz)
