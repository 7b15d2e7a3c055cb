"""The adaptive-gain orientation filter (AGOF) of Tian, Wei and Tan (IEEE TNSRE 2012).

One implementation: :func:`step` is a numba-compiled update over plain floats, a short sequence of
phases (time, validity, initialisation, selection, direction, bias, integration). :class:`Agof` calls it
once per sample (the live path) and :func:`agof_batch` loops it over arrays (the batch path), so both
always give the same numbers. Its parameters, state and scratch are flat arrays whose slots are declared
once (``PARAM_LAYOUT``, ``STATE_LAYOUT``, ``WORK_LAYOUT``). The algorithm, its errata (E1–E20) and the
fixes are restated in ``docs/filter.md``; a bare section number below (§2.3) is that page's, a Roman one
(§IV-D2) the paper's.

Two presets (:meth:`AgofParams.paper`, :meth:`AgofParams.recommended`) select the printed algorithm with
only the crash/divergence errata fixed, or the fixes of docs/filter.md §3 plus the mechanisms real recordings
need (``docs/recommended-mode.md``). Every option can also be set alone.

Conventions: quaternions ``[w, x, y, z]``; ``q`` rotates sensor vectors into the earth frame; the filter
works in ENU internally and rotates only its output into NED or NWU; rad/s, m/s², µT, seconds.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt
from numba import njit
from numba.core.cpu import CPUTargetOptions

from agof_viz.filters.layout import Layout, Slot
from agof_viz.quaternion import (
    exp_s,
    from_matrix_s,
    mul_s,
    normalize_s,
    rotate_inv_s,
    rotate_s,
)

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

Jacobian = Literal["paper", "homogeneous", "tangent"]
Solver = Literal["solve", "pinv", "lm"]
Init = Literal["identity", "tilt", "triad"]
Selection = Literal["off", "replace", "predicted"]
MagCorrection = Literal["full", "heading_only"]
MagRef = Literal["fixed", "dip_adaptive"]
Integrator = Literal["euler", "exp"]
UpdateRule = Literal["eq18", "eq17"]
Correction = Literal["fixed", "proportional"]
BiasRule = Literal["eq19", "rest"]
GravityRef = Literal["fixed", "initial"]
EarthFrame = Literal["ENU", "NED", "NWU"]

_CHOICES: dict[str, tuple[str, ...]] = {
    "jacobian": ("paper", "homogeneous", "tangent"),
    "solver": ("solve", "pinv", "lm"),
    "init": ("identity", "tilt", "triad"),
    "selection": ("off", "replace", "predicted"),
    "mag_correction": ("full", "heading_only"),
    "mag_ref": ("fixed", "dip_adaptive"),
    "integrator": ("euler", "exp"),
    "update_rule": ("eq18", "eq17"),
    "correction": ("fixed", "proportional"),
    "bias_rule": ("eq19", "rest"),
    "gravity_ref": ("fixed", "initial"),
    "frame": ("ENU", "NED", "NWU"),
}

# Rotation from ENU into each earth frame (v_frame = c ⊗ v_enu ⊗ c*).
_FRAME_QUAT: dict[str, tuple[float, float, float, float]] = {
    "ENU": (1.0, 0.0, 0.0, 0.0),
    "NED": (0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0),  # 180° about (1, 1, 0)/√2
    "NWU": (math.sqrt(0.5), 0.0, 0.0, -math.sqrt(0.5)),  # −90° about up
}


def enu_from(frame: str) -> FloatArray:
    """The rotation c from earth frame ``frame`` (ENU, NED, NWU) into ENU: ``q_enu = c ⊗ q_frame``, for
    outputs of this filter in another frame and for peers that work in one."""
    if frame not in _FRAME_QUAT:
        raise ValueError(f"unknown earth frame {frame!r}: use one of {', '.join(_FRAME_QUAT)}")
    w, x, y, z = _FRAME_QUAT[frame]
    return np.array([w, -x, -y, -z])

# Readings beyond these are not physical for any MARG board: treated as invalid, never as data.
GYR_LIMIT = 1e3  # rad/s
ACC_LIMIT = 1e4  # m/s²
MAG_LIMIT = 1e5  # µT
# Consecutive samples behind the last accepted time, increasing among themselves, after which the
# filter takes them as a restarted device clock instead of skipping everything that follows.
RESYNC_SAMPLES = 5
# Gyro saturation (AgofParams.gyr_range, sat_recovery).
SAT_LEVEL = 0.995  # a reading at this fraction of the range is saturated
SAT_INFER_MIN = 2.0  # rad/s: flat tops below this are not taken for a range
# Boards repeat readings (BROAD: runs of up to 6 identical ones at any level); a clipped gyro repeats its
# range, the very same reading on an axis and side every time: a flat top of SAT_INFER_RUN readings is the
# range once a second one has the identical reading, and at once when it lasts SAT_INFER_LONG readings.
SAT_INFER_RUN = 4
SAT_INFER_LONG = 8
RECOVERY_GAIN = 2.0  # 1/s: the tilt gain, at least, while recovering
RECOVERY_CAP = 10.0  # × the 2β cap while recovering
RECOVERY_ACC_TAU = 0.5  # s: the accelerometer low-pass while recovering
RECOVERY_SLOW = 1.0  # rad/s: recovery corrections wait until the rotation is slower than this
SAT_MAX_SPAN = 0.25  # s: a longer stretch is not a peak whose shape the entry tells; not reconstructed
# Bias learned in motion (AgofParams.bias_motion_tau): the uncertainty at rest, relative to bias_sigma,
# and the largest innovation taken from one sample, in bias_sigma.
BIAS_REST_SIGMA = 0.1
BIAS_INNOVATION_MAX = 3.0


@dataclass
class AgofParams:
    """Gains, thresholds and options of one AGOF.

    The defaults are the recommended mode (:meth:`recommended`) with the paper's gains; :meth:`paper`
    gives the printed algorithm. Units are in each field's comment.
    """

    beta: float = 0.0756
    """Correction rate β (rad/s): the vector observations turn the estimate by at most 2β rad/s.
    0.0756 = √(3/4)·5 °/s per axis (eq. 20, E15)."""
    zeta: float = 0.003
    """Gyro-bias learning rate ζ (rad/s²), eq. 19; 0.003 = √(3/4)·0.2 °/s² per axis (eq. 21)."""
    rho_acc: float = 1.0
    """Weight ρ_a of the accelerometer rows of ε (eq. 11)."""
    rho_mag: float = 1.0
    """Weight ρ_m of the magnetometer rows of ε (eq. 11)."""
    eps_acc: float = 1.0
    """ε_a (m/s²): the accelerometer is used only while | ‖a‖ − g | ≤ ε_a (§IV-D2). The paper's 0.25 is
    for a raw reading; the recommended mode tests the 3 s low-passed one, whose norm is off by the
    accelerometer's orientation-dependent scale errors and by centripetal acceleration that does not
    average out, where it is still the best tilt there is (dfjimu: 8–16 % of samples rejected at 0.25)."""
    eps_mag: float = 2.0
    """ε_m (µT; the paper's 0.02 gauss): the magnetometer is used only while | ‖m‖ − ‖m₀‖ | ≤ ε_m."""
    eps_mag_rel: float | None = None
    """ε_m as a fraction of ‖m₀‖ (for boards in arbitrary units); replaces ``eps_mag`` when set."""
    eps_dip: float | None = math.radians(5.0)
    """Dip-angle disturbance test (rad): also reject the magnetometer when its dip differs from the
    reference dip by more than this (docs/filter.md §3.5); ``None`` turns the test off."""
    gravity: float = 9.81
    """‖g‖ (m/s²) of the accelerometer test."""
    gravity_ref: GravityRef = "initial"
    """What ε_a compares ‖a‖ with: 'fixed', ``gravity`` (the paper); 'initial', ‖a₀‖, the norm the
    accelerometer reads at rest (like ‖m₀‖ for ε_m): the mean over the initial still window, then followed
    while the rest detector finds the sensor still. So a scale error of the accelerometer (1–3 % on
    uncalibrated boards, 0.1–0.3 m/s²) is not taken for acceleration. ``gravity`` until a still window
    or a rest is seen, and wherever the norm is more than 10 % off it."""

    jacobian: Jacobian = "tangent"
    """'paper': the 6×4 Jacobian of eq. 13 (entries E2–E4 corrected), singular at identity (E7);
    'homogeneous': the same with 1 = ‖q‖² written out; 'tangent': 3-parameter Gauss-Newton (§2.3)."""
    solver: Solver = "solve"
    """How the 4×4 forms solve JᵀJ Δ = Jᵀε: 'solve' (plain inverse, pseudo-inverse only when exactly
    singular), 'pinv' (relative cut-off ``rcond``), 'lm' (JᵀJ + μI, μ = ``lm_mu``)."""
    rcond: float = 1e-3
    """Relative eigenvalue cut-off of ``solver='pinv'``."""
    lm_mu: float = 1e-2
    """Damping μ of ``solver='lm'``."""
    selection: Selection = "replace"
    """Vector selection (§IV-D2, reconstructed in docs/filter.md §2.1): 'replace' substitutes a rejected
    vector by its prediction from the current estimate (the paper); 'predicted' keeps the trusted
    magnetic reference and predicts the measurement; 'off' always uses both sensors."""
    mag_correction: MagCorrection = "heading_only"
    """'full': the magnetometer rows act on all three axes (the paper); 'heading_only': they may
    only turn the estimate about the vertical, so tilt comes from the accelerometer alone (§3.3)."""
    mag_ref: MagRef = "dip_adaptive"
    """'fixed': the earth-frame reference ᵉz_m from initialisation (the paper); 'dip_adaptive': its
    horizontal direction from initialisation, its dip from the current sample (§3.3)."""
    delta_floor: float = math.radians(2.0)
    """Soft normalisation (rad): q̇_ε = Δ/max(‖Δ‖, floor/2), so errors below the floor are corrected
    proportionally instead of by a full step (§3.6); 0 gives the printed Δ/‖Δ‖."""
    bias_freeze: bool = True
    """Do not learn gyro bias on samples where a sensor is rejected (§3.7)."""
    bias_max: float = 0.2
    """Clamp of ‖ω_b‖ (rad/s); ``inf`` for none."""
    integrator: Integrator = "exp"
    """'euler': q + q̇Δt then normalise (eq. 18); 'exp': the exact rotation of the rate over Δt."""
    update_rule: UpdateRule = "eq18"
    """'eq18': the practical update; 'eq17': the literal blend with finite α, which scales the step by
    (1 − k_t) and so stops all correction at rest (E9)."""
    alpha: float = 10.0
    """α of eq. 16 (> 1), used for the gain k_t = β/(β + α‖q̇_ω‖) of eq. 17."""
    dt_max: float = 0.1
    """Longest Δt (s) applied to the β and ζ terms; longer gaps hold the gyro rate only (§3.9)."""
    dt_hold_max: float = 1.0
    """Longest Δt (s) over which the gyro rate is held and integrated; longer gaps are cut to this."""

    # Mechanisms for real recordings (docs/recommended-mode.md; broad-diagnosis.md).
    correction: Correction = "proportional"
    """'fixed': the paper's correction of fixed size 2β rad/s along q̇_ε/‖q̇_ε‖ (softened by
    ``delta_floor``); 'proportional': tilt corrected at ``k_tilt``·(tilt error) and heading at
    ``k_heading``·(heading error), each rate capped at the paper's 2β, so a small or undetected
    disturbance moves the estimate a little instead of a full step (needs ``jacobian='tangent'``)."""
    k_tilt: float = 1.0
    """Tilt gain (1/s) of ``correction='proportional'``: 1/τ of the pull towards the accelerometer."""
    k_heading: float = 1.0 / 9.0
    """Heading gain (1/s) of ``correction='proportional'``: slower, the field indoors is less trusted."""
    acc_lowpass: float = 3.0
    """Time constant (s) of a low-pass of the accelerometer in a gyro-propagated (almost inertial)
    frame; the filter uses and tests the low-passed vector, whose movement accelerations average out
    while gravity stays. 0 uses each raw sample (the paper)."""
    bias_rule: BiasRule = "rest"
    """'eq19': the paper's bias integrator (gated by ``bias_freeze``); 'rest': the bias is learned only
    while the sensor is at rest, from the low-passed gyro itself, where the reading is the bias."""
    bias_tau: float = 1.0
    """Time constant (s) with which ``bias_rule='rest'`` moves the bias towards the gyro at rest."""
    rest_gyr: float = math.radians(2.0)
    """Rest test (rad/s): ‖ω − ω̄‖ stays below this, ω̄ the gyro low-passed with ``rest_tau`` …"""
    rest_acc: float = 0.5
    """… and ‖a − ā‖ below this (m/s²) …"""
    rest_time: float = 1.5
    """… for at least this long (s)."""
    rest_tau: float = 0.5
    """Time constant (s) of the low-passes ω̄, ā of the rest test."""
    mag_clean_time: float = 0.0
    """Hysteresis (s) of the magnetometer tests: after a disturbance the field is trusted again only once
    it has passed them for this long, so a disturbed field that crosses the thresholds now and then does
    not pull the heading each time. 0 trusts every sample that passes (the paper)."""
    mag_test_tau: float = 0.0
    """Time constant (s) of a low-pass of ‖m‖ and of the dip before the ε_m and dip tests, so that sensor
    noise alone does not fail them while a field that swings with orientation (a magnet carried with
    the sensor) does. 0 tests each raw sample (the paper)."""
    bias_motion_tau: float = 20.0
    """Gyro bias learned in motion (s): the components of the bias the accelerometer (and a trusted
    magnetometer) make observable show up as the correction rate that holds the estimate; a Kalman-style
    gain with this time constant at the prior uncertainty ``bias_sigma`` moves the bias along them, and
    shrinks as the estimate becomes certain, so a bias learned at rest is kept. 0: off (the paper)."""
    bias_sigma: float = math.radians(0.5)
    """Prior uncertainty (rad/s) of each bias component: where learning in motion starts, and the level
    the uncertainty grows back to over ``bias_forget``."""
    bias_forget: float = 100.0
    """Time (s) in which a bias known from rest becomes as uncertain as the prior again (bias drift)."""
    gyr_range: float | None = None
    """Full scale (rad/s) of each gyro axis (8.73 = ±500 °/s): readings at 99.5 % of it are saturated.
    ``None``: inferred from flat tops of identical readings ≥ 2 rad/s (two of 4 at the very same reading, or
    one of 8)."""
    sat_recovery: float = 2.0
    """The response to a saturated gyro (s): the rotation lost above the range is reconstructed from the
    shape of the clipped peak and applied as the axis leaves saturation; then, for this long of samples
    with a usable accelerometer once the rotation has slowed below 1 rad/s, the tilt is pulled faster
    from a shorter low-pass of the accelerometer (what the reconstruction missed). 0: detect and flag
    only (the paper)."""

    predict_first: bool = True
    """Compare each sample's vectors with the estimate carried to that sample's time by its own gyro
    reading (predict, then correct), so that estimate and readings belong to the same instant. False: with
    the previous estimate, as the paper's eq. 18 does (E13, E17), which lags by one sample's rotation
    (0.55° of steady error at 1 rad/s and 100 Hz, and a correction a bias learned in motion would take
    for bias)."""

    init: Init = "triad"
    """Initial orientation from a still window: 'triad' (gravity + field, heading = magnetic north),
    'tilt' (gravity only, heading = the sensor's initial heading), 'identity' (the paper as printed:
    correct only for a level sensor facing the reference heading, E16)."""
    init_window: float = 1.0
    """Length (s) of the still window averaged for initialisation (§3.2); 0 uses the first sample."""
    init_timeout: float = 3.0
    """If no still window is found within this time (s), initialise from whatever was seen."""
    init_gyr_max: float = 0.2
    """A sample counts as still while ‖ω‖ ≤ this (rad/s)."""
    init_acc_max: float = 1.0
    """… and | ‖a‖ − g | ≤ this (m/s²)."""
    frame: EarthFrame = "ENU"
    """Earth frame of the output quaternion; the filter always works in ENU."""

    def __post_init__(self) -> None:
        for name, options in _CHOICES.items():
            if getattr(self, name) not in options:
                raise ValueError(f"{name} must be one of {options}, not {getattr(self, name)!r}")
        for name in _NUMBERS:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
                raise ValueError(f"{name} must be a number, not {value!r}")
            if value < 0:
                raise ValueError(f"{name} must be ≥ 0, got {value}")
        for name in _OPTIONAL_NUMBERS:
            value = getattr(self, name)
            if value is not None and (not isinstance(value, (int, float)) or not value >= 0):
                raise ValueError(f"{name} must be None or a number ≥ 0, got {value!r}")
        if self.mag_correction == "heading_only" and self.jacobian != "tangent":
            raise ValueError("mag_correction='heading_only' needs jacobian='tangent'")
        if self.correction == "proportional" and self.jacobian != "tangent":
            raise ValueError("correction='proportional' needs jacobian='tangent'")
        if self.gyr_range is not None and not self.gyr_range > 0:
            raise ValueError(f"gyr_range must be None or > 0 rad/s, got {self.gyr_range!r}")
        if self.dt_max <= 0 or self.dt_hold_max <= 0:
            raise ValueError("dt_max and dt_hold_max must be > 0")

    @classmethod
    def paper(cls, **changes: object) -> AgofParams:
        """The algorithm as printed, with only the errata fixed that make it diverge, crash or settle on
        a wrong attitude: sign of Δ (E6), operator order of (11) (E1), Jacobian entries (E2–E4),
        singular JᵀJ guard (E7), 0/0 guard (E14), normalisation (E12), initialisation from the first
        still window (E16), predictions from q̂_f,t (E11, E13, E17)."""
        base = dict(
            jacobian="paper", solver="solve", selection="replace", mag_correction="full",
            mag_ref="fixed", eps_dip=None, delta_floor=0.0, bias_freeze=False, bias_max=math.inf,
            integrator="euler", update_rule="eq18", dt_max=math.inf, correction="fixed", acc_lowpass=0.0,
            bias_rule="eq19", mag_clean_time=0.0, bias_motion_tau=0.0, sat_recovery=0.0, predict_first=False,
            gravity_ref="fixed", eps_acc=0.25,
        )
        base.update(changes)
        return cls(**base)  # type: ignore[arg-type]

    @classmethod
    def recommended(cls, **changes: object) -> AgofParams:
        """The project's best filter: the fixes of docs/filter.md §3 and the mechanisms for real recordings
        (proportional correction, accelerometer low-pass, bias learned at rest)."""
        return cls(**changes)  # type: ignore[arg-type]

    def replace(self, **changes: object) -> AgofParams:
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]

    def to_array(self) -> FloatArray:
        """The packed form the compiled kernel reads: one slot of :data:`PARAM_LAYOUT` per field."""
        p = np.zeros(PARAM_LAYOUT.size)
        for slot in PARAM_LAYOUT:
            p[slot.offset:slot.end] = _packed(slot, getattr(self, slot.name))
        return p


# The numeric fields, by their annotation (the annotations are strings here: postponed evaluation).
_NUMBERS = tuple(f.name for f in dataclasses.fields(AgofParams) if f.type == "float")
_OPTIONAL_NUMBERS = tuple(f.name for f in dataclasses.fields(AgofParams) if f.type == "float | None")


def _packed(slot: Slot, value: object) -> float | tuple[float, ...]:
    """One field as the kernel reads it: None as the slot's stand-in, an option as its code, the frame as
    the rotation from ENU into it, a flag as 0/1."""
    if value is None:
        if slot.none is None:
            raise ValueError(f"{slot.name} may not be None")
        return slot.none
    if slot.name == "frame":
        return _FRAME_QUAT[value]  # type: ignore[index]
    if slot.name in _CHOICES:
        return _CHOICES[slot.name].index(value)  # type: ignore[arg-type]
    return float(value)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------------------
# Layouts of the kernel's flat arrays, each slot declared once (agof_viz.filters.layout): the offsets are
# plain module ints, which numba compiles in as constants. Adding a slot is one line.

# Parameters: one slot per AgofParams field, in field order; AgofParams.to_array packs by this list.
PARAM_LAYOUT = Layout("params")
_P = PARAM_LAYOUT.add
P_BETA = _P("beta")
P_ZETA = _P("zeta")
P_RHO_ACC = _P("rho_acc")
P_RHO_MAG = _P("rho_mag")
P_EPS_ACC = _P("eps_acc")
P_EPS_MAG = _P("eps_mag")
P_EPS_MAG_REL = _P("eps_mag_rel", none=math.nan)  # NaN: use eps_mag
P_EPS_DIP = _P("eps_dip", none=math.inf)  # inf: no dip test
P_GRAVITY = _P("gravity")
P_GRAVITY_REF = _P("gravity_ref")
P_JACOBIAN = _P("jacobian")  # options are packed as their index in _CHOICES
P_SOLVER = _P("solver")
P_RCOND = _P("rcond")
P_LM_MU = _P("lm_mu")
P_SELECTION = _P("selection")
P_MAG_CORRECTION = _P("mag_correction")
P_MAG_REF = _P("mag_ref")
P_DELTA_FLOOR = _P("delta_floor")
P_BIAS_FREEZE = _P("bias_freeze")  # 0 or 1
P_BIAS_MAX = _P("bias_max")
P_INTEGRATOR = _P("integrator")
P_UPDATE_RULE = _P("update_rule")
P_ALPHA = _P("alpha")
P_DT_MAX = _P("dt_max")
P_DT_HOLD_MAX = _P("dt_hold_max")
P_CORRECTION = _P("correction")
P_K_TILT = _P("k_tilt")
P_K_HEADING = _P("k_heading")
P_ACC_LOWPASS = _P("acc_lowpass")
P_BIAS_RULE = _P("bias_rule")
P_BIAS_TAU = _P("bias_tau")
P_REST_GYR = _P("rest_gyr")
P_REST_ACC = _P("rest_acc")
P_REST_TIME = _P("rest_time")
P_REST_TAU = _P("rest_tau")
P_MAG_CLEAN_TIME = _P("mag_clean_time")
P_MAG_TEST_TAU = _P("mag_test_tau")
P_BIAS_MOTION_TAU = _P("bias_motion_tau")
P_BIAS_SIGMA = _P("bias_sigma")
P_BIAS_FORGET = _P("bias_forget")
P_GYR_RANGE = _P("gyr_range", none=0.0)  # 0: infer the range from flat tops
P_SAT_RECOVERY = _P("sat_recovery")
P_PREDICT_FIRST = _P("predict_first")  # 0 or 1
P_INIT = _P("init")
P_INIT_WINDOW = _P("init_window")
P_INIT_TIMEOUT = _P("init_timeout")
P_INIT_GYR_MAX = _P("init_gyr_max")
P_INIT_ACC_MAX = _P("init_acc_max")
P_FRAME = _P("frame", 4)  # the rotation c from ENU into the output frame
_NP = PARAM_LAYOUT.size


def _code(option: str, value: str) -> int:
    """The packed code of one option value (its index in ``_CHOICES``)."""
    return _CHOICES[option].index(value)


JAC_PAPER, JAC_HOMOGENEOUS, JAC_TANGENT = (_code("jacobian", v) for v in ("paper", "homogeneous", "tangent"))
SOLVE, PINV, LM = (_code("solver", v) for v in ("solve", "pinv", "lm"))
INIT_IDENTITY, INIT_TILT, INIT_TRIAD = (_code("init", v) for v in ("identity", "tilt", "triad"))
SEL_OFF, SEL_REPLACE, SEL_PREDICTED = (_code("selection", v) for v in ("off", "replace", "predicted"))
MAG_FULL, MAG_HEADING = (_code("mag_correction", v) for v in ("full", "heading_only"))
REF_FIXED, REF_DIP = (_code("mag_ref", v) for v in ("fixed", "dip_adaptive"))
INT_EULER, INT_EXP = (_code("integrator", v) for v in ("euler", "exp"))
RULE_EQ18, RULE_EQ17 = (_code("update_rule", v) for v in ("eq18", "eq17"))
CORR_FIXED, CORR_PROPORTIONAL = (_code("correction", v) for v in ("fixed", "proportional"))
BIAS_EQ19, BIAS_REST = (_code("bias_rule", v) for v in ("eq19", "rest"))
G_FIXED, G_INITIAL = (_code("gravity_ref", v) for v in ("fixed", "initial"))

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
del _P, _S, _W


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


# ---------------------------------------------------------------------------------------------------------
# Compiled kernel.

# The kernel allocates nothing and touches only arrays its caller holds for the whole call, so numba's
# reference counting (NRT) has nothing to protect here; left on, it costs an atomic incref/decref pair per
# array at every function boundary, ~10 % of a sample. The phases of ``step`` are inlined into it, as
# fast as one long function; as plain calls, which pass every array field by field, up to 20 % slower.
# ``_nrt`` is numba's own (underscored) target option; a numba without it just keeps NRT on.
_KERNEL: dict[str, object] = {"cache": True, **({"_nrt": False} if hasattr(CPUTargetOptions, "_nrt") else {})}
_PHASE = {**_KERNEL, "inline": "always"}


@njit(**_KERNEL)
def _cross(ax, ay, az, bx, by, bz):
    return (ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx)


@njit(**_KERNEL)
def half_form(q0, qx, qy, qz, dx, dy, dz):
    """The printed expansion of q* ⊗ d ⊗ q (eq. 11 rows, '½-form'), equal to R(q)ᵀd on ‖q‖ = 1 (E1)."""
    return (
        2 * dx * (0.5 - qy * qy - qz * qz) + 2 * dy * (q0 * qz + qx * qy) + 2 * dz * (qx * qz - q0 * qy),
        2 * dx * (qx * qy - q0 * qz) + 2 * dy * (0.5 - qx * qx - qz * qz) + 2 * dz * (q0 * qx + qy * qz),
        2 * dx * (q0 * qy + qx * qz) + 2 * dy * (qy * qz - q0 * qx) + 2 * dz * (0.5 - qx * qx - qy * qy),
    )


@njit(**_KERNEL)
def half_form_jacobian(q0, qx, qy, qz, dx, dy, dz, homogeneous, out, row):
    """3×4 Jacobian of :func:`half_form` w.r.t. q into ``out[row:row+3]`` (eq. 13 corrected, E2–E5).

    With ``homogeneous`` the constant ½ is written as ½‖q‖², which adds 2 d qᵀ (docs/filter.md §2.3)."""
    out[row, 0] = 2 * dy * qz - 2 * dz * qy
    out[row, 1] = 2 * dy * qy + 2 * dz * qz
    out[row, 2] = -4 * dx * qy + 2 * dy * qx - 2 * dz * q0
    out[row, 3] = -4 * dx * qz + 2 * dy * q0 + 2 * dz * qx
    out[row + 1, 0] = -2 * dx * qz + 2 * dz * qx
    out[row + 1, 1] = 2 * dx * qy - 4 * dy * qx + 2 * dz * q0
    out[row + 1, 2] = 2 * dx * qx + 2 * dz * qz
    out[row + 1, 3] = -2 * dx * q0 - 4 * dy * qz + 2 * dz * qy
    out[row + 2, 0] = 2 * dx * qy - 2 * dy * qx
    out[row + 2, 1] = 2 * dx * qz - 2 * dy * q0 - 4 * dz * qx
    out[row + 2, 2] = 2 * dx * q0 + 2 * dy * qz - 4 * dz * qy
    out[row + 2, 3] = 2 * dx * qx + 2 * dy * qy
    if homogeneous:
        d = (dx, dy, dz)
        q = (q0, qx, qy, qz)
        for i in range(3):
            for j in range(4):
                out[row + i, j] += 2.0 * d[i] * q[j]


@njit(**_KERNEL)
def sym_pinv_solve(a, b, n, rcond, v, x):
    """x = A⁺ b for symmetric A (n×n, overwritten) by cyclic Jacobi; eigenvalues below rcond·λ_max
    are dropped. ``v`` is n×n workspace."""
    for i in range(n):
        for j in range(n):
            v[i, j] = 1.0 if i == j else 0.0
    for _sweep in range(30):
        off = 0.0
        scale = 0.0
        for i in range(n):
            scale += a[i, i] * a[i, i]
            for j in range(i + 1, n):
                off += a[i, j] * a[i, j]
        if off <= 1e-30 * scale or off == 0.0:
            break
        for p in range(n - 1):
            for r in range(p + 1, n):
                if a[p, r] == 0.0:
                    continue
                theta = (a[r, r] - a[p, p]) / (2.0 * a[p, r])
                t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(n):
                    akp, akr = a[k, p], a[k, r]
                    a[k, p] = c * akp - s * akr
                    a[k, r] = s * akp + c * akr
                for k in range(n):
                    apk, ark = a[p, k], a[r, k]
                    a[p, k] = c * apk - s * ark
                    a[r, k] = s * apk + c * ark
                for k in range(n):
                    vkp, vkr = v[k, p], v[k, r]
                    v[k, p] = c * vkp - s * vkr
                    v[k, r] = s * vkp + c * vkr
    lam_max = 0.0
    for i in range(n):
        lam_max = max(lam_max, abs(a[i, i]))
    for i in range(n):
        x[i] = 0.0
    if lam_max == 0.0:
        return
    for k in range(n):
        lam = a[k, k]
        if abs(lam) <= rcond * lam_max:
            continue
        proj = 0.0
        for i in range(n):
            proj += v[i, k] * b[i]
        proj /= lam
        for i in range(n):
            x[i] += proj * v[i, k]


@njit(**_KERNEL)
def lu_solve(a, b, n, x):
    """x = A⁻¹ b by Gaussian elimination with partial pivoting (A, b overwritten). Returns False when A
    is singular to working precision, as ``np.linalg.inv`` would raise."""
    scale = 0.0
    for i in range(n):
        for j in range(n):
            scale = max(scale, abs(a[i, j]))
    if scale == 0.0:
        return False
    for col in range(n):
        piv = col
        for r in range(col + 1, n):
            if abs(a[r, col]) > abs(a[piv, col]):
                piv = r
        if abs(a[piv, col]) <= 1e-15 * scale:
            return False
        if piv != col:
            for k in range(n):
                a[col, k], a[piv, k] = a[piv, k], a[col, k]
            b[col], b[piv] = b[piv], b[col]
        for r in range(col + 1, n):
            f = a[r, col] / a[col, col]
            for k in range(col, n):
                a[r, k] -= f * a[col, k]
            b[r] -= f * b[col]
    for i in range(n - 1, -1, -1):
        acc = b[i]
        for k in range(i + 1, n):
            acc -= a[i, k] * x[k]
        x[i] = acc / a[i, i]
    return True


@njit(**_KERNEL)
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


@njit(**_KERNEL)
def _tilt_quat(ax, ay, az):
    """Orientation with yaw 0 whose predicted gravity is a (roll = atan2(a_y, a_z), docs/filter.md §2.0)."""
    roll = math.atan2(ay, az)
    pitch = math.atan2(-ax, math.sqrt(ay * ay + az * az))
    qy = exp_s(0.0, pitch, 0.0)
    qx = exp_s(roll, 0.0, 0.0)
    return mul_s(qy[0], qy[1], qy[2], qy[3], qx[0], qx[1], qx[2], qx[3])


@njit(**_KERNEL)
def _triad_quat(ax, ay, az, mx, my, mz):
    """ENU orientation from gravity and field (TRIAD): up from a, east = m × up, north = up × east."""
    an = math.sqrt(ax * ax + ay * ay + az * az)
    ux, uy, uz = ax / an, ay / an, az / an
    ex, ey, ez = _cross(mx, my, mz, ux, uy, uz)
    en = math.sqrt(ex * ex + ey * ey + ez * ez)
    mn = math.sqrt(mx * mx + my * my + mz * mz)
    if not (en > 1e-3 * mn):  # field parallel to gravity: no heading information
        return _tilt_quat(ax, ay, az)
    ex, ey, ez = ex / en, ey / en, ez / en
    nx, ny, nz = _cross(ux, uy, uz, ex, ey, ez)
    # rows of R (sensor → earth) are the earth axes written in the sensor frame
    return from_matrix_s(ex, ey, ez, nx, ny, nz, ux, uy, uz)


@njit(**_KERNEL)
def _set_mag_reference(s, mx, my, mz, mnorm):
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


@njit(**_KERNEL)
def _write_output(s, p):
    c0, c1, c2, c3 = p[P_FRAME], p[P_FRAME + 1], p[P_FRAME + 2], p[P_FRAME + 3]
    w, x, y, z = mul_s(c0, c1, c2, c3, s[S_Q], s[S_Q + 1], s[S_Q + 2], s[S_Q + 3])
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s[S_OUT_Q], s[S_OUT_Q + 1], s[S_OUT_Q + 2], s[S_OUT_Q + 3] = w, x, y, z


@njit(**_KERNEL)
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
            q = _tilt_quat(ax, ay, az)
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
        q = _triad_quat(a0, a1, a2, m0, m1, m2)
    else:
        q = _tilt_quat(a0, a1, a2)
    s[S_Q], s[S_Q + 1], s[S_Q + 2], s[S_Q + 3] = q
    if t - s[S_T_WIN] >= p[P_INIT_WINDOW] or timed_out:
        s[S_ALP], s[S_ALP + 1], s[S_ALP + 2] = a0, a1, a2
        s[S_HAS_ALP] = 1.0
        if have_m:
            mean_norm = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
            if mean_norm > 0:
                _set_mag_reference(s, m0, m1, m2, mean_norm)
                s[S_M0] = s[S_SUM_MN] / s[S_N_M]
        s[S_MAG_CLEAN_T] = p[P_MAG_CLEAN_TIME]  # the window's field is the reference: trusted
        a_norm = s[S_SUM_AN] / s[S_N_A]
        s[S_A0] = p[P_GRAVITY]
        if int(p[P_GRAVITY_REF]) == G_INITIAL and still and abs(a_norm - p[P_GRAVITY]) <= 0.1 * p[P_GRAVITY]:
            s[S_A0] = a_norm
        for i in range(3):
            s[S_BIAS_P + 4 * i] = p[P_BIAS_SIGMA] ** 2
        s[S_INITIALISED] = 1.0


@njit(**_KERNEL)
def _lowpass_gain(dt, tau):
    return 1.0 if tau <= 0.0 else 1.0 - math.exp(-dt / tau)


@njit(**_KERNEL)
def _rest_step(s, p, dt, gx, gy, gz, ax, ay, az, acc_ok):
    """Rest detection (deviation of ω and a from their low-passes, held for ``rest_time``) and, with
    ``bias_rule='rest'``, bias learning from the low-passed gyro while at rest."""
    if s[S_HAS_REST_LP] == 0:
        if not acc_ok:
            return
        s[S_REST_G], s[S_REST_G + 1], s[S_REST_G + 2] = gx, gy, gz
        s[S_REST_A], s[S_REST_A + 1], s[S_REST_A + 2] = ax, ay, az
        s[S_HAS_REST_LP] = 1.0
        return
    k = _lowpass_gain(dt, p[P_REST_TAU])
    g = (gx, gy, gz)
    a = (ax, ay, az)
    dev_g, dev_a = 0.0, 0.0
    for i in range(3):
        s[S_REST_G + i] += k * (g[i] - s[S_REST_G + i])
        dev_g += (g[i] - s[S_REST_G + i]) ** 2
        if acc_ok:
            s[S_REST_A + i] += k * (a[i] - s[S_REST_A + i])
            dev_a += (a[i] - s[S_REST_A + i]) ** 2
    still = acc_ok and dev_g <= p[P_REST_GYR] ** 2 and dev_a <= p[P_REST_ACC] ** 2
    s[S_REST_T] = s[S_REST_T] + dt if still else 0.0
    s[S_REST] = 1.0 if still and s[S_REST_T] >= p[P_REST_TIME] else 0.0
    if s[S_REST] > 0 and s[S_INITIALISED] > 0 and int(p[P_GRAVITY_REF]) == G_INITIAL:
        an = math.sqrt(s[S_REST_A] ** 2 + s[S_REST_A + 1] ** 2 + s[S_REST_A + 2] ** 2)
        if abs(an - p[P_GRAVITY]) <= 0.1 * p[P_GRAVITY]:  # ‖a₀‖: what the accelerometer reads at rest
            s[S_A0] += _lowpass_gain(dt, p[P_BIAS_TAU]) * (an - s[S_A0])
    if s[S_REST] > 0 and int(p[P_BIAS_RULE]) == BIAS_REST:
        kb = _lowpass_gain(dt, p[P_BIAS_TAU])
        bn = 0.0
        for i in range(3):
            s[S_BIAS + i] += kb * (s[S_REST_G + i] - s[S_BIAS + i])
            bn += s[S_BIAS + i] ** 2
        bn = math.sqrt(bn)
        if bn > p[P_BIAS_MAX]:
            for i in range(3):
                s[S_BIAS + i] *= p[P_BIAS_MAX] / bn
        p_rest = (BIAS_REST_SIGMA * p[P_BIAS_SIGMA]) ** 2  # the rest estimate is the better one
        for i in range(9):
            s[S_BIAS_P + i] += kb * ((p_rest if i % 4 == 0 else 0.0) - s[S_BIAS_P + i])


@njit(**_KERNEL)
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
    k = _lowpass_gain(dt, tau)
    s[S_ALP] += k * (ax - s[S_ALP])
    s[S_ALP + 1] += k * (ay - s[S_ALP + 1])
    s[S_ALP + 2] += k * (az - s[S_ALP + 2])


@njit(**_KERNEL)
def _proportional_rate(p, pax, pay, paz, Ax, Ay, Az, mag_rows, pmx, pmy, pmz, Mx, My, Mz, recovering):
    """Correction rate c (rad/s, sensor frame; the estimate turns by −c): tilt error × ``k_tilt`` about
    pa × A and heading error × ``k_heading`` (about up, or about pm × M for the full magnetometer), each
    capped at 2β; while ``recovering`` from a gyro saturation, the tilt at a gain of at least
    ``RECOVERY_GAIN`` under a cap ``RECOVERY_CAP`` times higher (not the heading: a field that passes the
    tests can still be off, and pulling it harder costs more than it repairs). Also returns the total
    error angle (rad)."""
    cap = 2.0 * p[P_BETA]
    k_tilt, k_heading, cap_tilt = p[P_K_TILT], p[P_K_HEADING], cap
    if recovering:
        k_tilt, cap_tilt = max(k_tilt, RECOVERY_GAIN), cap * RECOVERY_CAP
    cx, cy, cz = 0.0, 0.0, 0.0
    gax, gay, gaz = _cross(pax, pay, paz, Ax, Ay, Az)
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
                gx, gy, gz = _cross(hmx, hmy, hmz, hMx, hMy, hMz)
                heading = math.atan2(pax * gx + pay * gy + paz * gz, hmx * hMx + hmy * hMy + hmz * hMz)
                rate = min(p[P_RHO_MAG] * k_heading * abs(heading), cap)
                rate = rate if heading > 0 else -rate
                cx, cy, cz = cx + rate * pax, cy + rate * pay, cz + rate * paz
        else:
            gmx, gmy, gmz = _cross(pmx, pmy, pmz, Mx, My, Mz)
            sm = math.sqrt(gmx * gmx + gmy * gmy + gmz * gmz)
            heading = math.atan2(sm, pmx * Mx + pmy * My + pmz * Mz)
            if sm > 1e-12:
                rate = min(p[P_RHO_MAG] * k_heading * heading, cap) / sm
                cx, cy, cz = cx + gmx * rate, cy + gmy * rate, cz + gmz * rate
    return cx, cy, cz, math.sqrt(tilt * tilt + heading * heading)


# --- the phases of one update, in the order step() runs them ------------------------------------------


@njit(**_PHASE)
def _begin_sample(s, has_mag):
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


@njit(**_PHASE)
def _time_phase(s, t):
    """Δt from timestamps only (§3.9). A repeated or backwards timestamp is skipped and counted, but a run
    of ``RESYNC_SAMPLES`` increasing ones behind the last accepted time is a restarted device clock and is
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
            if s[S_N_BACK] >= RESYNC_SAMPLES:
                s[S_T_PREV] = t
                s[S_N_BACK] = 0.0
            return False, dt
    s[S_N_BACK] = 0.0
    return True, dt


@njit(**_PHASE)
def _validity_phase(s, gx, gy, gz, ax, ay, az, mx, my, mz, has_mag):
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


@njit(**_PHASE)
def _initialisation_phase(s, p, t, gnorm, ax, ay, az, acc_ok, mx, my, mz, mnorm, mag_ok, has_mag):
    """Until the first still window is complete (E16, §2.0) a sample only feeds that window: there is no
    estimate to correct yet, and the one shown is the window's provisional attitude."""
    _initialise_step(s, p, t, gnorm, ax, ay, az, acc_ok, mx, my, mz, mnorm, mag_ok)
    s[S_USED] = 1.0
    s[S_ACC_REJ] = 0.0 if acc_ok else 1.0
    s[S_MAG_REJ] = 1.0 if has_mag and not mag_ok else 0.0
    _write_output(s, p)


@njit(**_KERNEL)
def _reconstruct(s, p, i, rng, s_out, dt):
    """Apply the rotation axis ``i`` lost above the range in the stretch that has just ended (see
    :func:`_saturation_phase`); ``s_out`` the slope (rad/s²) with which the reading left the range, 0 if
    unknown (then the entry slope stands for both)."""
    s_in = s[S_SAT_SLOPE + i]
    if not s_out > 0:
        s_out = s_in
    lag = (SAT_LEVEL * rng - s[S_SAT_EXIT + i]) / s_out if s_out > 0 else 0.0
    t_out = s[S_SAT_T_EXIT + i] - max(0.0, min(dt, lag))  # when the true rate came back below the range
    span = max(0.0, t_out - s[S_SAT_T_IN + i])
    s[S_SAT_EXIT + i] = 0.0
    if not (p[P_SAT_RECOVERY] > 0 and s[S_INITIALISED] > 0 and span <= SAT_MAX_SPAN):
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


@njit(**_PHASE)
def _saturation_phase(s, p, t, dt, gx, gy, gz):
    """Gyro saturation: an axis at ``SAT_LEVEL`` of the range (``gyr_range``, or inferred from flat tops of
    identical readings ≥ ``SAT_INFER_MIN``: two at one level, or one long one) is saturated, and its
    reading is short of the true rate. A range is inferred only once (the first), and only where none
    is given.

    With ``sat_recovery`` > 0, the rotation lost above the range is reconstructed per axis and stretch from
    the time T the true rate stayed above it (crossings interpolated) and the slopes s_in, s_out with which
    the reading arrived and left: the excess is taken as a parabola, area (s_in + s_out)/2·T²/6 (94 % of
    a clipped sine peak at 1.7× the range), at most that of an excess as high as the range, and only for
    stretches up to ``SAT_MAX_SPAN`` (a longer one is no peak whose shape the slopes tell). It is applied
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
        flat = s[S_HAS_G_PREV] > 0 and v == prev and a >= SAT_INFER_MIN
        s[S_SAT_RUN + i] = s[S_SAT_RUN + i] + 1.0 if flat else 0.0
        inferred = False
        run = s[S_SAT_RUN + i] + 1.0  # identical readings so far
        if p[P_GYR_RANGE] <= 0 and s[S_SAT_RANGE] == 0 and run >= SAT_INFER_RUN:
            if run >= SAT_INFER_LONG or (run == SAT_INFER_RUN and v == s[S_SAT_CANDIDATE + i]):
                s[S_SAT_RANGE] = a  # the flat top is the range (its stretch began at the last change)
                inferred = True
            elif run == SAT_INFER_RUN:
                s[S_SAT_CANDIDATE + i] = v
        rng = s[S_SAT_RANGE]
        sat = rng > 0 and a >= SAT_LEVEL * rng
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
                lead = (SAT_LEVEL * rng - abs(prev)) / slope if slope > 0 else 0.5 * dt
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


@njit(**_PHASE)
def _acc_selection(s, p, dt_i, q0, qx, qy, qz, gx, gy, gz, ax, ay, az, an, acc_ok, recovering):
    """The accelerometer vector A of ε (§2.1): the low-passed vector when ``acc_lowpass`` is on (it is
    also the one ε_a tests), else the raw one; a rejected A is replaced by the prediction from q̂_f,t (E17).
    Predictions go through :func:`half_form`, as the residual does, so a replaced vector gives a residual
    of exactly 0 (a rounding-level one would be normalised into a full step in a random direction).
    While ``recovering`` from a gyro saturation the low-pass is short (``RECOVERY_ACC_TAU``), so that the
    tilt the clipped gyro carried into the low-passed vector is replaced within a fraction of a second.
    Returns (used, A, predicted up pa)."""
    if p[P_ACC_LOWPASS] > 0:
        tau = min(p[P_ACC_LOWPASS], RECOVERY_ACC_TAU) if recovering else p[P_ACC_LOWPASS]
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


@njit(**_PHASE)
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
        k_lp = _lowpass_gain(dt_c, p[P_MAG_TEST_TAU])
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


@njit(**_PHASE)
def _mag_selection(s, p, dt_c, q0, qx, qy, qz, pax, pay, paz, mx, my, mz, mnorm, mag_ok, has_mag):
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
            _set_mag_reference(s, mx, my, mz, mnorm)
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


@njit(**_PHASE)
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


@njit(**_PHASE)
def _tangent_step(p, ws, q0, qx, qy, qz, pax, pay, paz, Ax, Ay, Az, mag_rows, pmx, pmy, pmz, Mx, My, Mz):
    """Gauss-Newton in the 3-parameter tangent space (§2.3), which has no singular JᵀJ at the identity
    (E7). 'heading_only' lets the magnetometer turn the estimate about the predicted up only (§3.3), so
    tilt comes from the accelerometer alone. Returns Δq = ½ q̂ ⊗ [0 u] (ascent sense, E6)."""
    rho_a, rho_m = p[P_RHO_ACC], p[P_RHO_MAG]
    gax, gay, gaz = _cross(pax, pay, paz, Ax, Ay, Az)
    if int(p[P_MAG_CORRECTION]) == MAG_HEADING:
        ux, uy, uz = 0.0, 0.0, 0.0
        if rho_a > 0:
            ux, uy, uz = gax, gay, gaz
        if mag_rows and rho_m > 0:
            cpa = pax * pmx + pay * pmy + paz * pmz
            s2 = 1.0 - cpa * cpa
            if s2 > 1e-6:
                gmx, gmy, gmz = _cross(pmx, pmy, pmz, Mx, My, Mz)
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
        gmx, gmy, gmz = _cross(pmx, pmy, pmz, Mx, My, Mz)
        b[0] = ra2 * gax + rm2 * gmx
        b[1] = ra2 * gay + rm2 * gmy
        b[2] = ra2 * gaz + rm2 * gmz
        _solve_normal(p, ws, 3)
        ux, uy, uz = ws[_W_X], ws[_W_X + 1], ws[_W_X + 2]
    return mul_s(q0, qx, qy, qz, 0.0, 0.5 * ux, 0.5 * uy, 0.5 * uz)  # q ⊗ exp(u/2) − q ≈ ½ q ⊗ [0 u]


@njit(**_PHASE)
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


@njit(**_PHASE)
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


@njit(**_PHASE)
def _direction_phase(s, p, ws, q0, qx, qy, qz, pax, pay, paz, Ax, Ay, Az, mag_rows, Mx, My, Mz, rx, ry, rz,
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


@njit(**_KERNEL)
def _bias_observe(s, p, dt, ux, uy, uz, z):
    """One scalar Kalman update of the bias along the unit vector u (sensor frame) from the innovation
    ``z`` (rad/s), with the noise that gives the gain 1/``bias_motion_tau`` at the prior uncertainty."""
    r = p[P_BIAS_SIGMA] ** 2 * p[P_BIAS_MOTION_TAU] / dt
    lim = BIAS_INNOVATION_MAX * p[P_BIAS_SIGMA]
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


@njit(**_PHASE)
def _bias_phase(s, p, dt_c, gx, gy, gz, have_dir, ex, ey, ez, frozen, q0, qx, qy, qz, acc_used, mag_used,
                steady):
    """Gyro bias by eq. 19: ω_b moves along ω_e at rate ζ, clamped to ``bias_max``; not on samples where
    a sensor was rejected with ``bias_freeze`` (§3.7), whose ω_e then says nothing about the bias.
    (``bias_rule='rest'`` learns it in :func:`_rest_step` instead.)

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
            k = _lowpass_gain(dt_c, tau)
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


@njit(**_PHASE)
def _integration_phase(s, p, dt_c, dt_i, q0, qx, qy, qz, wx, wy, wz, dq0, dqx, dqy, dqz, ex, ey, ez, dt_g):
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
    _write_output(s, p)


@njit(**_KERNEL)
def step(s, p, ws, t, gx, gy, gz, ax, ay, az, mx, my, mz, has_mag):
    """One AGOF update (docs/filter.md §2.7) of state ``s`` with packed parameters ``p``, phase by phase.

    ``has_mag`` False means the board sent no new magnetometer reading. Results are left in ``s``
    (``S_OUT_Q``, flags, ``S_CORR``, ``S_KT``, and what the disturbance tests tested in the ``S_TEST_…``
    slots); invalid input is counted there and never propagates."""
    _begin_sample(s, has_mag)
    accepted, dt = _time_phase(s, t)
    if not accepted:
        return
    gyr_ok, gnorm, an, acc_ok, mnorm, mag_ok = _validity_phase(s, gx, gy, gz, ax, ay, az, mx, my, mz,
                                                              has_mag)
    if not gyr_ok:
        return
    dt_c, dt_i = min(dt, p[P_DT_MAX]), min(dt, p[P_DT_HOLD_MAX])  # Δt of the correction, of the gyro
    _rest_step(s, p, dt_c, gx, gy, gz, ax, ay, az, acc_ok)  # rest detector: from the first sample on
    saturated = _saturation_phase(s, p, t, dt_i, gx, gy, gz)
    s[S_T_PREV] = t
    if s[S_INITIALISED] == 0:
        s[S_HAS_T] = 1.0
        _initialisation_phase(s, p, t, gnorm, ax, ay, az, acc_ok, mx, my, mz, mnorm, mag_ok, has_mag)
        return
    q0, qx, qy, qz = s[S_Q], s[S_Q + 1], s[S_Q + 2], s[S_Q + 3]
    dt_g = dt_i
    if p[P_PREDICT_FIRST] > 0:  # carry the estimate to this sample's time before comparing
        r = exp_s((gx - s[S_BIAS]) * dt_i, (gy - s[S_BIAS + 1]) * dt_i, (gz - s[S_BIAS + 2]) * dt_i)
        q0, qx, qy, qz = normalize_s(*mul_s(q0, qx, qy, qz, r[0], r[1], r[2], r[3]))
        dt_g = 0.0
    slow = (gx - s[S_BIAS]) ** 2 + (gy - s[S_BIAS + 1]) ** 2 + (gz - s[S_BIAS + 2]) ** 2 < RECOVERY_SLOW ** 2
    recovering = s[S_RECOVER] > 0 and slow and not saturated
    acc_used, Ax, Ay, Az, pax, pay, paz = _acc_selection(s, p, dt_i, q0, qx, qy, qz, gx, gy, gz,
                                                         ax, ay, az, an, acc_ok, recovering)
    mag_used, mag_rows, Mx, My, Mz, rx, ry, rz = _mag_selection(s, p, dt_c, q0, qx, qy, qz, pax, pay, paz,
                                                                mx, my, mz, mnorm, mag_ok, has_mag)
    have_dir, dq0, dqx, dqy, dqz, ex, ey, ez = _direction_phase(s, p, ws, q0, qx, qy, qz, pax, pay, paz,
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
    wx, wy, wz = _bias_phase(s, p, dt_c, gx, gy, gz, have_dir, ex, ey, ez, frozen, q0, qx, qy, qz, acc_used,
                             mag_used, steady)
    _integration_phase(s, p, dt_c, dt_i, q0, qx, qy, qz, wx, wy, wz, dq0, dqx, dqy, dqz, ex, ey, ez, dt_g)


@njit(**_KERNEL)
def update_one(s, p, ws, t, gx, gy, gz, ax, ay, az, mx, my, mz, has_mag):
    """Compiled entry point of the live path (scalars in, so the call from Python stays cheap)."""
    step(s, p, ws, t, gx, gy, gz, ax, ay, az, mx, my, mz, has_mag)


@njit(**_KERNEL)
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


# ---------------------------------------------------------------------------------------------------------
# Python API.


@dataclass(frozen=True)
class AgofResult:
    """Outputs of :func:`agof_batch`, one row per input sample (internal states as Fusion exposes them)."""

    quat: FloatArray
    """(N, 4) orientation, sensor → earth frame of ``params.frame``, w ≥ 0."""
    bias: FloatArray
    """(N, 3) gyro-bias estimate ˢω_b (rad/s)."""
    acc_rejected: BoolArray
    """(N,) the accelerometer was not used (disturbed or invalid)."""
    mag_rejected: BoolArray
    """(N,) a magnetometer reading was present but not used (disturbed or invalid)."""
    correction: FloatArray
    """(N,) ‖Δq‖ of the Gauss-Newton step (≈ half its rotation angle, rad)."""
    k_t: FloatArray
    """(N,) implicit gain k_t of eq. 17."""
    initialised: BoolArray
    """(N,) the initial still window was complete."""
    applied: BoolArray
    """(N,) the sample was applied (False: skipped for a bad timestamp or gyro reading)."""
    rest: BoolArray
    """(N,) the rest detector found the sensor at rest."""
    gyr_saturated: BoolArray
    """(N,) a gyro axis was at its range (``gyr_range``, or a flat top): the reading is short of the rate."""
    recovering: BoolArray
    """(N,) corrected with the recovery gains after a saturation (``sat_recovery``)."""
    # What the disturbance tests tested, the kernel's own numbers (for plots against the thresholds). NaN
    # on samples where the test did not run: skipped samples (bad time or gyro) and samples before
    # ``initialised`` for all of them; an invalid accelerometer for acc_error; no or an invalid
    # magnetometer reading for mag_error, mag_threshold and dip. With ``selection='off'`` they are
    # computed but reject nothing.
    acc_error: FloatArray
    """(N,) | ‖a‖ − g | (m/s²) of the vector the ε_a test tested: the low-passed accelerometer with
    ``acc_lowpass`` > 0 (the recommended mode), else the raw one. Rejected when > ``eps_acc``."""
    mag_error: FloatArray
    """(N,) | ‖m‖ − ‖m₀‖ | (µT, the magnetometer's units) tested, with ‖m‖ low-passed when
    ``mag_test_tau`` > 0. Disturbed when > ``mag_threshold``."""
    mag_threshold: FloatArray
    """(N,) ε_m in force (µT): ``eps_mag``, or ``eps_mag_rel``·‖m₀‖ when that is set."""
    dip: FloatArray
    """(N,) dip of the field tested (rad, positive below the filter's horizontal; low-passed when
    ``mag_test_tau`` > 0); also NaN while the dip test is off (``eps_dip=None``). Disturbed when
    | dip − dip_ref | > ``eps_dip``."""
    dip_ref: FloatArray
    """(N,) dip of the magnetic reference ᵉz_m (rad, positive below the horizontal), the value the dip test
    compares with; NaN until the filter has a magnetic reference (initialisation, or the first field reading
    after a start without one), given from then on, whether or not that sample was tested."""
    counts: dict[str, int] = field(default_factory=dict)
    """Totals: samples, bad_time, bad_gyr, acc_invalid, mag_invalid, acc_rejected, mag_rejected,
    mag_missing, gyr_saturated."""


def _as_rows(name: str, values: npt.ArrayLike, n: int) -> FloatArray:
    arr = np.ascontiguousarray(np.asarray(values, dtype=np.float64))
    if arr.shape != (n, 3):
        raise ValueError(f"{name} must have shape ({n}, 3), got {arr.shape}")
    return arr


def agof_batch(
    t: npt.ArrayLike,
    gyr: npt.ArrayLike,
    acc: npt.ArrayLike,
    mag: npt.ArrayLike | None = None,
    params: AgofParams | None = None,
) -> AgofResult:
    """Run one AGOF over a whole recording.

    ``t`` (N,) in s, ``gyr`` (N, 3) rad/s, ``acc`` (N, 3) m/s², ``mag`` (N, 3) µT or ``None`` (a row of
    NaN means no reading on that sample). Same kernel as :meth:`Agof.update`, so the result equals a
    per-sample loop exactly."""
    times = np.ascontiguousarray(np.asarray(t, dtype=np.float64).reshape(-1))
    n = times.shape[0]
    g = _as_rows("gyr", gyr, n)
    a = _as_rows("acc", acc, n)
    m = np.full((n, 3), np.nan) if mag is None else _as_rows("mag", mag, n)
    p = (params or AgofParams()).to_array()
    s = new_state()
    out_q = np.empty((n, 4))
    out_b = np.empty((n, 3))
    flags = np.empty(n, dtype=np.int64)
    corr = np.empty(n)
    kt = np.empty(n)
    tested = np.empty((len(TESTED), n))
    run_batch(s, p, new_workspace(), times, g, a, m, out_q, out_b, flags, corr, kt, tested)
    rows = {name: tested[k] for k, name in enumerate(TESTED)}
    return AgofResult(
        quat=out_q, bias=out_b, acc_rejected=(flags & 1) > 0, mag_rejected=(flags & 2) > 0,
        correction=corr, k_t=kt, initialised=(flags & 4) > 0, applied=(flags & 8) > 0,
        rest=(flags & 16) > 0, gyr_saturated=(flags & 32) > 0, recovering=(flags & 64) > 0,
        acc_error=rows["acc_error"], mag_error=rows["mag_error"],
        mag_threshold=rows["mag_threshold"], dip=rows["dip"], dip_ref=rows["dip_ref"],
        counts={name: int(s[i]) for name, i in COUNTERS.items()},
    )


class Agof:
    """One AGOF for one sensor, updated sample by sample (the live path).

    ``params`` may be replaced between two samples: the state (orientation, bias, references) is kept.
    """

    def __init__(self, params: AgofParams | None = None) -> None:
        self._params = params or AgofParams()
        self._packed = self._params.to_array()
        self._state = new_state()
        self._ws = new_workspace()

    @property
    def params(self) -> AgofParams:
        """The parameters in force."""
        return self._params

    @params.setter
    def params(self, value: AgofParams) -> None:
        if not isinstance(value, AgofParams):
            raise TypeError("params must be an AgofParams")
        self._packed = value.to_array()
        self._params = value

    def reset(self) -> None:
        """Forget everything: the next samples initialise the filter again."""
        self._state = new_state()

    def update(
        self,
        t: float,
        gyr: npt.ArrayLike,
        acc: npt.ArrayLike,
        mag: npt.ArrayLike | None = None,
    ) -> FloatArray:
        """Apply one sample (t in s, gyr rad/s, acc m/s², mag µT or None) and return the orientation."""
        g, a = gyr, acc  # sequences of three floats (lists, tuples or arrays)
        if mag is None:
            mx = my = mz = math.nan
        else:
            mx, my, mz = float(mag[0]), float(mag[1]), float(mag[2])  # type: ignore[index]
        has_mag = not (mx != mx and my != my and mz != mz)  # all NaN: no reading
        update_one(self._state, self._packed, self._ws, float(t), float(g[0]), float(g[1]),  # type: ignore[index]
                   float(g[2]), float(a[0]), float(a[1]), float(a[2]), mx, my, mz, has_mag)  # type: ignore[index]
        return self._state[S_OUT_Q:S_OUT_Q + 4].copy()

    @property
    def quat(self) -> FloatArray:
        """Orientation [w, x, y, z], sensor → earth frame of ``params.frame``, w ≥ 0."""
        return self._state[S_OUT_Q:S_OUT_Q + 4].copy()

    @property
    def bias(self) -> FloatArray:
        """Gyro-bias estimate ˢω_b (rad/s)."""
        return self._state[S_BIAS:S_BIAS + 3].copy()

    @property
    def acc_rejected(self) -> bool:
        """The last sample's accelerometer was not used."""
        return bool(self._state[S_ACC_REJ])

    @property
    def mag_rejected(self) -> bool:
        """The last sample had a magnetometer reading that was not used."""
        return bool(self._state[S_MAG_REJ])

    @property
    def correction(self) -> float:
        """‖Δq‖ of the last Gauss-Newton step."""
        return float(self._state[S_CORR])

    @property
    def k_t(self) -> float:
        """Implicit gain k_t of eq. 17 on the last sample."""
        return float(self._state[S_KT])

    @property
    def at_rest(self) -> bool:
        """The rest detector finds the sensor at rest."""
        return bool(self._state[S_REST])

    @property
    def gyr_saturated(self) -> bool:
        """The last sample had a gyro axis at its range (``gyr_range``, or an inferred flat top)."""
        return bool(self._state[S_SAT])

    @property
    def recovering(self) -> bool:
        """The last sample was corrected with the recovery gains after a gyro saturation."""
        return bool(self._state[S_RECOVERING])

    @property
    def gyr_range(self) -> float | None:
        """The gyro range in force (rad/s): ``params.gyr_range``, or the level of a flat top seen so far."""
        r = float(self._state[S_SAT_RANGE])
        return r if r > 0 else None

    @property
    def initialised(self) -> bool:
        """The initial still window is complete (until then the tests below are NaN)."""
        return bool(self._state[S_INITIALISED])

    # What the last sample's disturbance tests tested (NaN rules: AgofResult.acc_error and following).

    @property
    def acc_error(self) -> float:
        """| ‖a‖ − g | (m/s²) the ε_a test tested on the last sample (the low-passed vector if on)."""
        return float(self._state[S_TEST_ACC_ERROR])

    @property
    def mag_error(self) -> float:
        """| ‖m‖ − ‖m₀‖ | (µT) the ε_m test tested on the last sample."""
        return float(self._state[S_TEST_MAG_ERROR])

    @property
    def mag_threshold(self) -> float:
        """ε_m (µT) in force on the last sample (``eps_mag``, or ``eps_mag_rel``·‖m₀‖)."""
        return float(self._state[S_TEST_MAG_THRESHOLD])

    @property
    def dip(self) -> float:
        """Dip (rad, positive below the horizontal) the dip test tested on the last sample."""
        return float(self._state[S_TEST_DIP])

    @property
    def dip_ref(self) -> float:
        """Dip (rad, positive below the horizontal) of the magnetic reference the dip test compares with."""
        return float(self._state[S_TEST_DIP_REF])

    @property
    def counts(self) -> dict[str, int]:
        """Totals since the last reset (see :attr:`AgofResult.counts`)."""
        return {name: int(self._state[i]) for name, i in COUNTERS.items()}
