"""The AGOF's state and scratch: the flat float64 arrays the compiled kernel reads and writes, their slots
declared once each (:class:`~agof_viz.filters.layout.Layout`); the offsets are plain module ints, which
numba compiles in as constants. Adding a slot is one line.

:data:`COUNTERS` (the ``c_…`` slots) and :data:`TESTED` (the ``test_…`` slots) are what
:class:`~agof_viz.filters.agof.AgofResult` and :class:`~agof_viz.filters.agof.Agof` expose by name.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from agof_viz.filters.layout import Layout

FloatArray = npt.NDArray[np.float64]

# State: one float64 array per filter; the kernel is its only writer.
STATE_LAYOUT = Layout("state")
_S = STATE_LAYOUT.add
S_Q = _S("q", 4)  # internal estimate q̂_f (ENU)
S_BIAS = _S("bias", 3)  # ˢω_b
S_MREF = _S("mref", 3)  # ᵉz_m (unit)
S_H = _S("h", 2)  # horizontal direction of ᵉz_m (unit, ENU x/y)
S_M0 = _S("m0")  # ‖m₀‖
S_A0 = _S("a0")  # ‖a₀‖: the norm ε_a compares with (gravity, or the initial window's mean norm)
S_SUM_AN = _S("sum_an")  # sum of ‖a‖ over the still window
S_HAS_MREF = _S("has_mref")
S_T_PREV = _S("t_prev")  # last accepted timestamp
S_HAS_T = _S("has_t")
S_INITIALISED = _S("initialised")
S_T_FIRST = _S("t_first")  # first timestamp of the initialisation
S_T_WIN = _S("t_win")  # start of the current still window
S_SUM_A = _S("sum_a", 3)  # sums over the still window
S_N_A = _S("n_a")
S_SUM_M = _S("sum_m", 3)
S_SUM_MN = _S("sum_mn")
S_N_M = _S("n_m")
S_T_BACK = _S("t_back")  # last timestamp seen behind S_T_PREV
S_N_BACK = _S("n_back")  # how many consecutive such samples
S_OUT_Q = _S("out_q", 4)  # output quaternion (output frame, w ≥ 0)
S_ACC_REJ = _S("acc_rej")  # flags and values of the last sample
S_MAG_REJ = _S("mag_rej")
S_CORR = _S("corr")
S_KT = _S("kt")
S_USED = _S("used")  # 1 when the last sample was applied, 0 when skipped
S_C_SAMPLES = _S("c_samples")  # counters "c_…": AgofResult.counts
S_C_BAD_TIME = _S("c_bad_time")
S_C_BAD_GYR = _S("c_bad_gyr")
S_C_ACC_INVALID = _S("c_acc_invalid")
S_C_MAG_INVALID = _S("c_mag_invalid")
S_C_ACC_REJECTED = _S("c_acc_rejected")
S_C_MAG_REJECTED = _S("c_mag_rejected")
S_C_MAG_MISSING = _S("c_mag_missing")
S_C_GYR_SATURATED = _S("c_gyr_saturated")
S_INIT_STARTED = _S("init_started")
S_ALP = _S("alp", 3)  # low-passed accelerometer, sensor frame (gyro-propagated)
S_HAS_ALP = _S("has_alp")
S_REST_G = _S("rest_g", 3)  # ω̄ of the rest test
S_REST_A = _S("rest_a", 3)  # ā of the rest test
S_REST_GF = _S("rest_gf", 3)  # ω and a low-passed against their noise (rest test)
S_REST_AF = _S("rest_af", 3)
S_REST_T = _S("rest_t")  # how long the rest conditions have held (s)
S_REST = _S("rest")  # 1 while at rest
S_HAS_REST_LP = _S("has_rest_lp")
S_MAG_CLEAN_T = _S("mag_clean_t")  # how long the magnetometer tests have passed without a break (s)
S_MN_LP = _S("mn_lp")  # low-passed ‖m‖ of the tests
S_DIP_LP = _S("dip_lp")  # low-passed asin(up · M) of the tests
S_HAS_MLP = _S("has_mlp")
S_BIAS_P = _S("bias_p", 9)  # covariance (3×3, row-major) of the bias learned in motion, (rad/s)²
S_BM_H = _S("bm_h", 9)  # low-passed rows of R (sensor → earth): what the low-passed correction observes
S_BM_Z = _S("bm_z", 3)  # low-passed correction rate, earth frame (rad/s)
S_BM_FILL = _S("bm_fill")  # how long (s) the low-passes have been fed without a break (accelerometer)
S_BM_FILL_M = _S("bm_fill_m")  # … and with the magnetometer used
S_SAT = _S("sat")  # 1 when the last sample had a saturated gyro axis
S_SAT_RANGE = _S("sat_range")  # the gyro range in force: given, or inferred from a flat top (0: unknown)
S_SAT_ACTIVE = _S("sat_active", 3)  # per axis: inside a saturated stretch
S_SAT_SIGN = _S("sat_sign", 3)  # its sign
S_SAT_T_IN = _S("sat_t_in", 3)  # when the reading crossed the range
S_SAT_SLOPE = _S("sat_slope", 3)  # |dω/dt| as it crossed (rad/s²)
S_SAT_TURN = _S("sat_turn", 12)  # per axis: the rotation (quaternion) measured since the stretch began
S_SAT_EXIT = _S("sat_exit", 3)  # per axis: |ω| of the first reading below the range (0: no stretch ending)
S_SAT_T_EXIT = _S("sat_t_exit", 3)  # … its time
S_SAT_RUN = _S("sat_run", 3)  # identical readings in a row (flat-top inference)
S_SAT_CANDIDATE = _S("sat_candidate", 3)  # per axis: a flat top's reading not yet confirmed (0: none)
S_RECOVER = _S("recover")  # seconds of recovery left after a saturation
S_RECOVERING = _S("recovering")  # 1 when the last sample was corrected with the recovery gains
S_G_PREV = _S("g_prev", 3)  # previous raw gyro reading
S_G_SLOPE = _S("g_slope", 6)  # per axis: the last two slopes between differing unsaturated readings
S_G_T_CHANGE = _S("g_t_change", 3)  # when the reading last changed
S_HAS_G_PREV = _S("has_g_prev")
# What the disturbance tests tested on the last sample, "test_…": the kernel compares these very numbers
# with the thresholds, and AgofResult/Agof expose them (the viewer's threshold plots). NaN where not
# computed on that sample; dip_ref is state (the reference's dip), NaN until there is a reference.
S_TEST_ACC_ERROR = _S("test_acc_error")  # | ‖a‖ − g | of the vector tested (the low-passed one if on), m/s²
S_TEST_MAG_ERROR = _S("test_mag_error")  # | ‖m‖ − ‖m₀‖ | tested (low-passed ‖m‖ with mag_test_tau), µT
S_TEST_MAG_THRESHOLD = _S("test_mag_threshold")  # ε_m in force (eps_mag, or eps_mag_rel·‖m₀‖), µT
S_TEST_DIP = _S("test_dip")  # dip tested (rad, positive below the horizon), NaN without the dip test
S_TEST_DIP_REF = _S("test_dip_ref")  # dip of the reference ᵉz_m (rad, positive below the horizon)
_NS = STATE_LAYOUT.size
COUNTERS = STATE_LAYOUT.group("c_")
TESTED = STATE_LAYOUT.group("test_")
_TESTED_START, _TESTED_END = STATE_LAYOUT.span("test_")  # run_batch copies this block per row

# Scratch of the linear solves: one flat workspace, allocated once per filter or batch.
WORK_LAYOUT = Layout("workspace")
_W = WORK_LAYOUT.add
_W_J = _W("j", 24)  # 6×4 Jacobian
_W_E = _W("e", 6)  # residual ε
_W_A = _W("a", 16)  # JᵀJ (n×n, n ≤ 4)
_W_B = _W("b", 4)  # Jᵀε
_W_X = _W("x", 4)  # solution
_W_V = _W("v", 16)  # eigenvectors of the Jacobi sweep
_W_A2 = _W("a2", 16)  # copies kept for the pseudo-inverse fallback
_W_B2 = _W("b2", 4)
_NW = WORK_LAYOUT.size
del _S, _W


def new_state() -> FloatArray:
    """A fresh, uninitialised filter state."""
    s = np.zeros(_NS)
    s[S_Q] = 1.0
    s[S_OUT_Q] = 1.0
    s[_TESTED_START:_TESTED_END] = math.nan  # nothing tested yet, no reference
    return s


def new_workspace() -> FloatArray:
    """Scratch space for :func:`step` (allocated once per filter or per batch, never per sample)."""
    return np.zeros(_NW)
