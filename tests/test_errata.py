"""One test per erratum of the printed paper that applies to code (docs/filter.md §5, E1–E20).

E8 (the second equality of (14) is not an identity) and E5 (an OCR drop in the symbolic matrix) have
no code of their own: E5 is covered by the finite-difference check of all 24 entries in E2–E4."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agof_viz import quaternion as qt
from agof_viz.filters import kernel, linalg, params, state
from agof_viz.filters.agof import Agof, AgofParams, agof_batch
from agof_viz.synthetic import agof_scenario, earth_field

RNG = np.random.default_rng(7)
FIELD = earth_field(50.0, 60.0)
G = 9.81


def random_quats(n: int) -> np.ndarray:
    return qt.normalize(RNG.normal(size=(n, 4)))


def still(q: np.ndarray, seconds: float, rate: float = 100.0, t0: float = 0.0,
          gyr: np.ndarray | None = None, field: np.ndarray = FIELD, acc_norm: float = G):
    """Noise-free samples of a sensor held at orientation q."""
    n = round(seconds * rate)
    t = t0 + np.arange(1, n + 1) / rate
    acc = np.tile(qt.rotate_inverse(q, [0.0, 0.0, acc_norm]), (n, 1))
    mag = np.tile(qt.rotate_inverse(q, field), (n, 1))
    g = np.zeros((n, 3)) if gyr is None else np.tile(gyr, (n, 1))
    return t, g, acc, mag


def initialised_filter(params: AgofParams, q: np.ndarray) -> Agof:
    f = Agof(params)
    for row in zip(*still(q, 1.2), strict=True):
        f.update(*row)
    assert f.initialised
    return f


def feed(f: Agof, t, g, a, m):
    for row in zip(t, g, a, m, strict=True):
        f.update(*row)
    return f.quat


def run_packed(p: np.ndarray, t, gyr, acc, mag) -> np.ndarray:
    """The batch kernel with a hand-edited packed parameter array (to run the printed variants)."""
    n = t.shape[0]
    out = np.empty((n, 4))
    kernel.run_batch(state.new_state(), p, state.new_workspace(), t, gyr, acc, mag, out, np.empty((n, 3)),
                np.empty(n, dtype=np.int64), np.empty(n), np.empty(n))
    return out


def deg(a, b) -> float:
    return float(np.degrees(qt.angle_between(a, b)))


# ----------------------------------------------------------------------------------------------- E1
def test_e1_error_function_is_q_conj_d_q_not_printed_order():
    for q in random_quats(20):
        d = qt.normalize(RNG.normal(size=3))
        ours = np.array(linalg.half_form(*q, *d))
        assert np.allclose(ours, qt.rotate_inverse(q, d), atol=1e-12)  # q* ⊗ d ⊗ q
        ez = np.array(linalg.half_form(*q, 0.0, 0.0, 1.0))
        printed = qt.rotate(q, [0.0, 0.0, 1.0])  # q ⊗ d ⊗ q*, as (11) is printed
        q0, qx, qy, _ = q
        assert np.allclose(ez - printed, [-4 * q0 * qy, 4 * q0 * qx, 0.0], atol=1e-12)


# ---------------------------------------------------------------------------------------- E2–E5
def numeric_jacobian(fn, q: np.ndarray) -> np.ndarray:
    jac = np.empty((3, 4))
    for i in range(4):
        dq = np.zeros(4)
        dq[i] = 1e-6
        jac[:, i] = (np.array(fn(q + dq)) - np.array(fn(q - dq))) / 2e-6
    return jac


def printed_jacobian(q: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Eq. (13) exactly as printed (OCR), for the magnetometer block with reference d."""
    q0, _, qy, qz = q
    mx, my, mz = d
    out = np.empty((3, 4))
    linalg.half_form_jacobian(*q, *d, False, out, 0)
    out[1, 2] = 2 * mx * qz + 2 * mz * qz  # E3 as printed
    out[1, 3] = -2 * mx * q0 + 2 * my * qy + 2 * mz * qy  # E4 as printed
    return out


@pytest.mark.parametrize("homogeneous", [False, True])
def test_e2_e4_jacobian_matches_finite_differences(homogeneous):
    for q in random_quats(30):
        d = qt.normalize(RNG.normal(size=3))
        if homogeneous:
            fn = lambda x, d=d: np.array(linalg.half_form(*x, *d)) + d * (x @ x - 1.0)  # noqa: E731
        else:
            fn = lambda x, d=d: linalg.half_form(*x, *d)  # noqa: E731
        analytic = np.empty((3, 4))
        linalg.half_form_jacobian(*q, *d, homogeneous, analytic, 0)
        assert np.allclose(analytic, numeric_jacobian(fn, q), atol=1e-7)


def test_e2_printed_accelerometer_entry_is_wrong():
    q = random_quats(1)[0]
    fd = numeric_jacobian(lambda x: linalg.half_form(*x, 0.0, 0.0, 1.0), q)
    assert abs(fd[1, 1] - 2 * q[0]) < 1e-7  # corrected (2,2) = 2 q0
    assert abs(fd[1, 1] - 2 * q[1]) > 1e-3  # printed 2 qx


def test_e3_e4_printed_magnetometer_entries_are_wrong():
    q = random_quats(1)[0]
    d = qt.normalize(RNG.normal(size=3))
    fd = numeric_jacobian(lambda x: linalg.half_form(*x, *d), q)
    printed = printed_jacobian(q, d)
    assert abs(printed[1, 2] - fd[1, 2]) > 1e-3
    assert abs(printed[1, 3] - fd[1, 3]) > 1e-3


# ----------------------------------------------------------------------------------------------- E6
def test_e6_printed_sign_diverges_ours_converges():
    q_true = qt.from_euler_zyx(math.radians(30), 0.0, 0.0)
    q_wrong = qt.multiply(q_true, qt.from_rotvec([math.radians(20), 0.0, 0.0]))
    # 1 s still at q_wrong (the filter initialises there), then the sensor is at q_true: 20° error
    parts = [still(q_wrong, 1.2), still(q_true, 30.0, t0=1.2)]
    t, g, a, m = (np.concatenate(x) for x in zip(*parts, strict=True))
    p = AgofParams.paper().to_array()
    ours = run_packed(p, t, g, a, m)
    printed = p.copy()
    printed[params.P_BETA] *= -1.0  # Δ = −(JᵀJ)⁻¹Jᵀε flips q̇_ε, i.e. both the β and the ζ terms
    printed[params.P_ZETA] *= -1.0
    theirs = run_packed(printed, t, g, a, m)
    assert deg(ours[-1], q_true) < 0.5
    errors = np.degrees(qt.angle_between(theirs, np.tile(q_true, (len(t), 1))))
    assert errors[-1] > 40.0  # corrected uphill: more than twice the initial 20°


# ----------------------------------------------------------------------------------------------- E7
def test_e7_jtj_singular_at_identity_and_guarded():
    ident = np.array([1.0, 0.0, 0.0, 0.0])
    jac = np.empty((6, 4))
    linalg.half_form_jacobian(*ident, 0.0, 0.0, 1.0, False, jac, 0)
    linalg.half_form_jacobian(*ident, *(FIELD / 50.0), False, jac, 3)
    assert np.linalg.matrix_rank(jac) == 3
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.inv(jac.T @ jac)
    # the paper mode at exactly the identity (level, x east, noise-free) neither crashes nor moves
    t, g, a, m = still(ident, 5.0)
    res = agof_batch(t, g, a, m, AgofParams.paper())
    assert np.all(np.isfinite(res.quat))
    assert deg(res.quat[-1], ident) < 1e-6


def cond_paper(phi_deg: float) -> float:
    axis = qt.normalize(RNG.normal(size=3))
    q = qt.from_rotvec(math.radians(phi_deg) * axis)
    jac = np.empty((6, 4))
    linalg.half_form_jacobian(*q, 0.0, 0.0, 1.0, False, jac, 0)
    linalg.half_form_jacobian(*q, *(FIELD / 50.0), False, jac, 3)
    return float(np.linalg.cond(jac.T @ jac))


def test_e7_conditioning_paper_vs_tangent():
    assert np.median([cond_paper(1.0) for _ in range(50)]) > 1e6
    assert np.median([cond_paper(90.0) for _ in range(50)]) < 100
    # the tangent Hessian ρa²(I − p_a p_aᵀ) + ρm²(I − p_m p_mᵀ) does not depend on q: cond 14.9 at 60° dip
    for q in random_quats(5):
        pa = qt.rotate_inverse(q, [0.0, 0.0, 1.0])
        pm = qt.rotate_inverse(q, FIELD / 50.0)
        h = 2 * np.eye(3) - np.outer(pa, pa) - np.outer(pm, pm)
        assert abs(np.linalg.cond(h) - 14.93) < 0.05


def test_e7_regularised_forms_agree_and_paper_form_loses_its_step_near_identity():
    sc = agof_scenario(3, duration=40.0)
    tangent = agof_batch(sc.t, sc.gyr, sc.acc, sc.mag, AgofParams.paper(jacobian="tangent"))
    homog = agof_batch(sc.t, sc.gyr, sc.acc, sc.mag, AgofParams.paper(jacobian="homogeneous"))
    assert np.max(qt.angle_between(tangent.quat, homog.quat)) < math.radians(1e-4)
    # near identity the normalised paper Δ is almost all radial: the correction is lost
    shares = []
    for _ in range(50):
        q = qt.from_rotvec(math.radians(3.0) * qt.normalize(RNG.normal(size=3)))
        jac = np.empty((6, 4))
        linalg.half_form_jacobian(*q, 0.0, 0.0, 1.0, False, jac, 0)
        linalg.half_form_jacobian(*q, *(FIELD / 50.0), False, jac, 3)
        eps = np.r_[np.array(linalg.half_form(*q, 0, 0, 1)) - [0, 0, 1],
                    np.array(linalg.half_form(*q, *(FIELD / 50.0))) - FIELD / 50.0]
        delta = np.linalg.solve(jac.T @ jac, jac.T @ eps)
        shares.append(abs(q @ delta) / np.linalg.norm(delta))
    assert np.median(shares) > 0.9


# ----------------------------------------------------------------------------------------------- E9
def test_e9_literal_eq17_gives_no_correction_at_rest():
    q_true = qt.from_euler_zyx(0.5, 0.1, -0.2)
    q_wrong = qt.multiply(q_true, qt.from_rotvec([0.0, math.radians(10), 0.0]))
    results = {}
    for rule in ("eq17", "eq18"):
        f = initialised_filter(AgofParams.paper(update_rule=rule, zeta=0.0), q_wrong)
        results[rule] = feed(f, *still(q_true, 10.0, t0=1.2))
        assert (f.k_t == 1.0) if rule == "eq17" else True  # λ = 0 at rest → k_t = 1
    assert deg(results["eq17"], q_true) > 9.9
    assert deg(results["eq18"], q_true) < 0.5


def test_e9_k_t_formula_during_motion():
    f = initialised_filter(AgofParams.paper(zeta=0.0, alpha=10.0), qt.from_rotvec([0, 0, 0.3]))
    f.update(1.3, [0.0, 0.0, 2.0], [0.0, 0.0, 9.81], None)
    assert abs(f.k_t - 0.0756 / (0.0756 + 10.0 * 0.5 * 2.0)) < 1e-12


# ------------------------------------------------------------------------------------- E10 – E12
@pytest.mark.parametrize("integrator", ["euler", "exp"])
def test_e10_e12_estimate_stays_unit_norm(integrator):
    rng = np.random.default_rng(0)
    n = 20_000
    t = np.arange(n) / 100.0
    gyr = rng.normal(0, 10.0, (n, 3))
    acc = rng.normal(0, 9.81, (n, 3))
    mag = rng.normal(0, 50.0, (n, 3))
    res = agof_batch(t, gyr, acc, mag, AgofParams.paper(integrator=integrator))
    assert np.allclose(np.linalg.norm(res.quat, axis=1), 1.0, atol=1e-12)


def test_e11_gyro_term_uses_fused_estimate_and_compensated_rate():
    """With both sensors unusable the update is exactly q̂_f,t ⊗ exp((ω − ω_b)Δt)."""
    # raw accelerometer (no low-pass), so that ‖a‖ = 30 is rejected on this very sample
    f = initialised_filter(AgofParams.recommended(acc_lowpass=0.0), qt.from_rotvec([0.2, -0.1, 0.7]))
    f.bias = [0.01, -0.02, 0.03]
    q_before = f.quat
    omega = np.array([0.4, 1.0, -0.3])
    f.update(1.21, omega, [0.0, 0.0, 30.0], None)  # ‖a‖ far from g: rejected; no magnetometer
    expected = qt.multiply(q_before, qt.from_rotvec((omega - [0.01, -0.02, 0.03]) * 0.01))
    assert deg(f.quat, expected) < 1e-9
    assert f.acc_rejected and f.correction == 0.0


# ---------------------------------------------------------------------------------------------- E13
def test_e13_bias_step_uses_current_estimate():
    params = AgofParams.paper(jacobian="tangent")
    q_true = qt.from_euler_zyx(1.0, 0.2, 0.1)
    f = initialised_filter(params, q_true)
    f.quat = qt.multiply(q_true, qt.from_rotvec([0.05, -0.03, 0.08]))
    q_t = f.quat
    b_before = f.bias
    t, g, a, m = still(q_true, 0.01, t0=1.2)
    f.update(t[0], g[0], a[0], m[0])
    # expected direction from q̂_f,t: u = H⁻¹ g (docs/filter.md §2.3), ω_e = 2u/‖u‖
    A = a[0] / np.linalg.norm(a[0])
    M = m[0] / np.linalg.norm(m[0])
    pa = qt.rotate_inverse(q_t, [0.0, 0.0, 1.0])
    pm = qt.rotate_inverse(q_t, f.state[state.S_MREF:state.S_MREF + 3])
    h = 2 * np.eye(3) - np.outer(pa, pa) - np.outer(pm, pm)
    u = np.linalg.solve(h, np.cross(pa, A) + np.cross(pm, M))
    expected = b_before + params.zeta * 0.01 * 2 * u / np.linalg.norm(u)
    assert np.allclose(f.bias, expected, atol=1e-12)


# ---------------------------------------------------------------------------------------------- E14
def test_e14_both_sensors_rejected_no_nan_no_bias_change():
    q = qt.from_rotvec([0.3, 0.2, 0.1])
    f = initialised_filter(AgofParams.paper(), q)
    bias = f.bias
    field = FIELD * 1.3  # magnitude off by 15 µT: rejected
    t, g, a, m = still(q, 2.0, t0=1.2, field=field, acc_norm=15.0)
    out = feed(f, t, g, a, m)
    assert np.all(np.isfinite(out))
    assert np.array_equal(f.bias, bias)
    assert f.correction == 0.0 and f.acc_rejected and f.mag_rejected
    assert deg(out, q) < 1e-6


# ---------------------------------------------------------------------------------------------- E15
def test_e15_gain_units_and_maximum_correction_rate():
    assert abs(AgofParams().beta - math.sqrt(0.75) * math.radians(5.0)) < 1e-4
    assert abs(AgofParams().zeta - math.sqrt(0.75) * math.radians(0.2)) < 1e-4
    q_true = qt.from_euler_zyx(0.4, 0.0, 0.0)
    q_wrong = qt.multiply(q_true, qt.from_rotvec([math.radians(30), 0.0, 0.0]))
    f = initialised_filter(AgofParams.paper(jacobian="tangent", integrator="exp", zeta=0.0), q_wrong)
    before = f.quat
    t, g, a, m = still(q_true, 0.01, t0=1.2)
    f.update(t[0], g[0], a[0], m[0])
    assert abs(math.radians(deg(f.quat, before)) - 2 * 0.0756 * 0.01) < 1e-9


# ---------------------------------------------------------------------------------------------- E16
def test_e16_tilted_start_needs_initial_attitude():
    sc = agof_scenario(0, start=(20.0, -15.0, 130.0))
    literal = agof_batch(sc.t, sc.gyr, sc.acc, sc.mag, AgofParams.paper(init="identity"))
    fixed = agof_batch(sc.t, sc.gyr, sc.acc, sc.mag, AgofParams.paper())
    assert sc.rmse_deg(literal.quat) > 20.0
    assert sc.rmse_deg(fixed.quat) < 2.5
    # the reference is consistent at t = 0: the first estimate after the window is already right
    first = np.argmax(fixed.initialised)
    assert deg(fixed.quat[first], sc.quat[first]) < 1.0


# ---------------------------------------------------------------------------------------------- E17
def test_e17_rejected_vectors_are_predicted_from_current_estimate():
    """While rotating with both sensors rejected, the estimate is exactly gyro integration: no spurious
    β step along the motion (which a prediction from the gyro-propagated q̂_ω would add)."""
    q0 = qt.from_rotvec([0.1, 0.2, 0.3])
    f = initialised_filter(AgofParams.paper(integrator="exp"), q0)
    omega = np.array([0.0, 0.5, 1.0])
    q = f.quat
    bias = f.bias
    for i in range(200):
        q = qt.multiply(q, qt.from_rotvec((omega - bias) * 0.01))
        a = qt.rotate_inverse(q, [0.0, 0.0, 12.0])  # ‖a‖ 12: rejected
        m = qt.rotate_inverse(q, FIELD * 0.8)  # 10 µT weaker: rejected
        f.update(1.21 + i * 0.01, omega, a, m)
    assert deg(f.quat, q) < 1e-8


# ---------------------------------------------------------------------------------------------- E18
@pytest.mark.parametrize(("offset", "rejected"), [(1.9, False), (2.1, True)])
def test_e18_eps_mag_is_in_microtesla(offset, rejected):
    q = qt.from_rotvec([0.0, 0.0, 0.5])
    f = initialised_filter(AgofParams.paper(), q)
    t, g, a, m = still(q, 0.01, t0=1.2, field=FIELD * (50.0 + offset) / 50.0)
    f.update(t[0], g[0], a[0], m[0])
    assert f.mag_rejected is rejected


@pytest.mark.parametrize(("offset", "rejected"), [(0.24, False), (0.26, True)])
def test_e18_eps_acc_is_in_metres_per_second_squared(offset, rejected):
    q = qt.from_rotvec([0.0, 0.0, 0.5])
    f = initialised_filter(AgofParams.paper(), q)
    t, g, a, m = still(q, 0.01, t0=1.2, acc_norm=G + offset)
    f.update(t[0], g[0], a[0], m[0])
    assert f.acc_rejected is rejected


# ---------------------------------------------------------------------------------------------- E19
def test_e19_output_rotates_sensor_vectors_into_enu():
    for q in random_quats(5):
        t, g, a, m = still(q, 3.0)
        res = agof_batch(t, g, a, m)
        up = qt.rotate(res.quat[-1], a[-1])
        north = qt.rotate(res.quat[-1], m[-1])
        assert np.allclose(up, [0.0, 0.0, G], atol=1e-6)
        assert np.allclose(north, FIELD, atol=1e-5)  # magnetic north along +y, field pointing down


# ---------------------------------------------------------------------------------------------- E20
def test_e20_specific_force_up_means_level():
    level = agof_batch(*still(np.array([1.0, 0, 0, 0]), 2.0))
    assert deg(level.quat[-1], [1.0, 0, 0, 0]) < 1e-6
    upside_down = qt.from_rotvec([math.pi, 0.0, 0.0])
    t, g, a, m = still(upside_down, 2.0)
    assert a[0, 2] < 0  # a sensor lying on its face reads −g on its own z
    res = agof_batch(t, g, a, m)
    assert deg(res.quat[-1], upside_down) < 1e-6
