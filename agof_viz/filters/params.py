"""The AGOF's parameters: :class:`AgofParams` (gains, thresholds, options, tunables) and its packed form,
the flat array the compiled kernel reads (:data:`PARAM_LAYOUT`, one slot per field, and the option codes).

The option lists are the ``Literal`` annotations of the fields: :data:`CHOICES` is read from them, an
option's packed code is its index there (:func:`code`), so a value is written once.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from agof_viz.filters.layout import Layout, Slot

FloatArray = npt.NDArray[np.float64]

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
    """Rest test (rad/s): ‖ω − ω̄‖ stays below this, ω̄ the gyro low-passed with ``rest_tau`` (ω itself
    low-passed with ``rest_noise_tau``) …"""
    rest_acc: float = 0.5
    """… and ‖a − ā‖ below this (m/s²) …"""
    rest_time: float = 1.5
    """… for at least this long (s)."""
    rest_tau: float = 0.5
    """Time constant (s) of the low-passes ω̄, ā of the rest test."""
    rest_noise_tau: float = 0.05
    """Time constant (s) of a short low-pass of ω and a before they are compared with ω̄, ā: a sample's
    own noise (≈ 1 °/s per axis on a noisy board) is not motion, and against the raw reading it broke
    every rest before ``rest_time``; the low-pass cuts the noise by √(2τ/Δt) (2.2× at 50 Hz, 4.5× at
    200 Hz) and keeps a slow motion's changes of rate, which longer ones smooth into a false rest (0: the
    raw reading)."""
    rest_turn_max: float = math.radians(2.0)
    """rad/s: a sensor whose ω̄ reads more than this is turning, not at rest — a slow turn at constant speed
    passes the deviation tests, and learning it as the bias would take the turn away (vqf's bias clip)."""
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

    # Fine settings of the mechanisms above, the same in both presets (docs/recommended-mode.md).
    resync_samples: int = 5
    """Consecutive samples behind the last accepted time, increasing among themselves, after which the
    filter takes them as a restarted device clock instead of skipping everything that follows."""
    sat_level: float = 0.995
    """A gyro reading at this fraction of the range is saturated (``gyr_range``)."""
    sat_infer_min: float = 2.0
    """Flat tops below this (rad/s) are not taken for a range."""
    sat_infer_run: int = 4
    """Boards repeat readings (BROAD: runs of up to 6 identical ones at any level); a clipped gyro repeats
    its range, the very same reading on an axis and side every time: a flat top of this many readings is the
    range once a second one has the identical reading …"""
    sat_infer_long: int = 8
    """… and at once when it lasts this many readings."""
    recovery_gain: float = 2.0
    """The tilt gain (1/s), at least, while recovering from a saturation (``sat_recovery``)."""
    recovery_cap: float = 10.0
    """The 2β cap of the tilt correction is this many times higher while recovering."""
    recovery_acc_tau: float = 0.5
    """The accelerometer low-pass (s) while recovering."""
    recovery_slow: float = 1.0
    """Recovery corrections wait until the rotation is slower than this (rad/s)."""
    sat_max_span: float = 0.25
    """A saturated stretch longer than this (s) is not a peak whose shape the entry tells: not
    reconstructed."""
    bias_rest_sigma: float = 0.1
    """Bias learned in motion (``bias_motion_tau``): the uncertainty at rest, relative to ``bias_sigma`` …"""
    bias_innovation_max: float = 3.0
    """… and the largest innovation taken from one sample, in ``bias_sigma``."""

    frame: EarthFrame = "ENU"
    """Earth frame of the output quaternion; the filter always works in ENU."""

    def __post_init__(self) -> None:
        for name, options in CHOICES.items():
            if getattr(self, name) not in options:
                raise ValueError(f"{name} must be one of {options}, not {getattr(self, name)!r}")
        for name in _NUMBERS:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
                raise ValueError(f"{name} must be a number, not {value!r}")
            if value < 0:
                raise ValueError(f"{name} must be ≥ 0, got {value}")
        for name in _COUNTS:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a whole number ≥ 1, not {value!r}")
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
        if not 0 < self.sat_level <= 1:
            raise ValueError(f"sat_level must be in (0, 1], got {self.sat_level!r}")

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


# The fields by kind, from their annotations (strings here: postponed evaluation).
_NUMBERS = tuple(f.name for f in dataclasses.fields(AgofParams) if f.type == "float")
_OPTIONAL_NUMBERS = tuple(f.name for f in dataclasses.fields(AgofParams) if f.type == "float | None")
_COUNTS = tuple(f.name for f in dataclasses.fields(AgofParams) if f.type == "int")
CHOICES: dict[str, tuple[str, ...]] = {
    name: typing.get_args(hint) for name, hint in typing.get_type_hints(AgofParams).items()
    if typing.get_origin(hint) is Literal}
"""The options of each option field, in the order of its ``Literal``: the packed code is the index."""


def code(option: str, value: str) -> int:
    """The packed code of one option value (the kernel compares ``int(p[P_OPTION])`` with it)."""
    return CHOICES[option].index(value)


def _packed(slot: Slot, value: object) -> float | tuple[float, ...]:
    """One field as the kernel reads it: None as the slot's stand-in, an option as its code, the frame as
    the rotation from ENU into it, a flag as 0/1."""
    if value is None:
        if slot.none is None:
            raise ValueError(f"{slot.name} may not be None")
        return slot.none
    if slot.name == "frame":
        return _FRAME_QUAT[value]  # type: ignore[index]
    if slot.name in CHOICES:
        return code(slot.name, value)  # type: ignore[arg-type]
    return float(value)  # type: ignore[arg-type]


# What stands for None in the packed form of an optional field, and the fields wider than one slot.
_STAND_INS = {
    "eps_mag_rel": math.nan,  # NaN: use eps_mag
    "eps_dip": math.inf,  # inf: no dip test
    "gyr_range": 0.0,  # 0: infer the range from flat tops
}
_WIDTHS = {"frame": 4}  # the rotation c from ENU into the output frame

PARAM_LAYOUT = Layout("params")
"""The packed parameters: one slot per AgofParams field, in field order (options as their :func:`code`,
flags as 0/1, None as its stand-in); :meth:`AgofParams.to_array` packs by it."""
for _field in dataclasses.fields(AgofParams):
    PARAM_LAYOUT.add(_field.name, _WIDTHS.get(_field.name, 1), none=_STAND_INS.get(_field.name))
# P_<FIELD> (P_BETA, P_EPS_DIP, …, P_FRAME): each field's offset, a plain module int numba compiles in.
globals().update(PARAM_LAYOUT.constants("P_"))
_NP = PARAM_LAYOUT.size
del _field

# The option codes the kernel compares with.
JAC_HOMOGENEOUS = code("jacobian", "homogeneous")
JAC_TANGENT = code("jacobian", "tangent")
PINV = code("solver", "pinv")
LM = code("solver", "lm")
INIT_IDENTITY = code("init", "identity")
INIT_TRIAD = code("init", "triad")
SEL_OFF = code("selection", "off")
SEL_PREDICTED = code("selection", "predicted")
MAG_HEADING = code("mag_correction", "heading_only")
REF_DIP = code("mag_ref", "dip_adaptive")
INT_EXP = code("integrator", "exp")
RULE_EQ17 = code("update_rule", "eq17")
CORR_PROPORTIONAL = code("correction", "proportional")
BIAS_EQ19 = code("bias_rule", "eq19")
BIAS_REST = code("bias_rule", "rest")
G_INITIAL = code("gravity_ref", "initial")
