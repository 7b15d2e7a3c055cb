"""A simulated right arm (upper arm + forearm) wearing two MARG sensors, with ground truth.

Why: the live app, the filters and the joint-angle code need a source whose truth is known exactly:
segment and sensor orientations, ISB joint angles and joint positions, at the instants the sensors sample.

Frames and angles (the later angle decomposition must use exactly these)
-------------------------------------------------------------------------
* World: ENU (x east, y north, z up); gravity ``g`` along −z, so a still accelerometer reads +g·up.
* Thorax (ISB): X anterior (the facing direction), Y superior (= world up), Z to the subject's right.
  ``heading`` is the compass bearing of the facing direction in degrees, clockwise from north
  (0 = north, 90 = east), so ``R_world←thorax = [fwd | up | right]`` with fwd = (sin ψ, cos ψ, 0),
  right = (cos ψ, −sin ψ, 0). The shoulder (GH) centre is the world origin; the trunk never moves.
* Humerus: Y from the elbow centre up to the GH centre; forearm: Y from the wrist up to the elbow. X
  anterior and Z lateral (right) in the anatomical pose, where both segment frames equal the thorax.
* Shoulder, ISB Y-X′-Y″ (intrinsic, right-handed rotations, no sign flips needed):
  ``R_world←humerus = R_world←thorax · R_Y(shoulder_plane) · R_X(shoulder_elevation) · R_Y(shoulder_axial)``.
  The arm direction (shoulder → elbow) in the thorax frame is then
  ``(−sin β sin α, −cos β, −sin β cos α)`` (α plane, β elevation), so

  - elevation is **negative when the arm is raised** (ISB sign): β = −90° puts the arm horizontal;
  - plane 0° = abduction in the frontal plane (arm goes to +Z, the subject's right);
  - plane 90° = forward flexion in the sagittal plane (arm goes to +X, anterior);
  - axial rotation positive = internal (a hand in front of the belly moves medially, to −Z).

  Pure forward flexion by θ is therefore (plane, elevation, axial) = (90, −θ, −90): the −90° axial
  reading is the known ISB artefact (docs/kinematics.md §2), not a twist. With the arm hanging
  (elevation 0) plane and axial are not separable (only plane + axial matters); the script changes
  them together during rests (plane + axial constant), so the orientation does not move there.
* Elbow, ISB Z-X′-Y″: ``R_world←forearm = R_world←humerus · R_Z(elbow_flexion) · R_X(elbow_carrying) ·
  R_Y(elbow_pronation)``. Flexion positive brings the hand forward/up (forearm direction in the humerus
  frame (sin φ, −cos φ, 0)); pronation positive turns the palm from anterior towards medial (90° =
  thumb forward, palm facing the thigh); 0 = palm forward. A positive carrying angle tilts the extended
  forearm medially (−Z), so the anatomical valgus would be negative; the default script keeps it 0.
* Positions: elbow = shoulder − L_upper·Y_humerus, wrist = elbow − L_forearm·Y_forearm; lengths from
  body height by Winter (0.186 H, 0.146 H, hand 0.108 H) unless given.
* Sensors: ``R_world←sensor = R_world←segment · R_segment←sensor`` (the mounting, not the identity).
  Sensor 0 sits laterally on the upper arm (60 % down, 4 cm lateral, board z out of the skin, x
  distal); sensor 1 dorsally near the wrist (80 % down, 3 cm dorsal, z out of the skin, x distal), each
  with a few degrees of strap misalignment.

The script (:func:`arm_script`, loops every 60 s; see its docstring for the timeline) is a function of
continuous time with minimum-jerk transitions (C²), so rates and linear accelerations are continuous.
The first 4 s are the anatomical pose (arm hanging, elbow extended, palm forward, all angles 0), which
is the N-pose a calibration should assume for this source.

Sensor errors are drawn per sample index from counter-based generators (seed, block), and the gyro
bias drift is a random walk on a fixed knot grid, so any window (batch or streamed chunks) gives the
same values for the same seed.

As a source (``sim://arm?…``, any ``SimConfig`` field as a query option) the stream is paced by
``speed``: 1 real time (the default), 2 twice as fast, 0 flat out, as fast as the consumer reads, with
a bounded queue in between and nothing dropped. The timestamps are sample time at the nominal rate at
any speed, so everything downstream runs on sample time; ``seconds=N`` makes the stream N seconds long,
after which the source is "finished" (``sim://arm?speed=0&seconds=30``: 30 s of data in a fraction of
that).

Switchable disturbances (:class:`Disturbances`, all off by default) for tuning a filter against: a magnet
on a table near the forearm (``magnet`` µT at the sensor, ``magnet_distance`` m), a shaking translation of
the arm (``shake`` m/s², ``shake_hz`` Hz), a gyro-bias step (``bias_step`` rad/s) and gyro saturation
(``gyr_range`` rad/s), e.g. ``sim://arm?magnet=60&magnet_distance=0.05&shake=5&shake_hz=3&bias_step=0.02&
gyr_range=8.7``. While the stream runs, :meth:`Simulator.set_disturbances` (also on the source that
``open_source("sim://arm")`` returns, with the ``disturbances`` read-back) changes them from the next block
of 0.05 s of sample time. The truth stays the undisturbed arm's.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.limb import body_frame, forearm_from_angles, humerus_from_angles
from agof_viz.sources.base import MargSample
from agof_viz.synthetic import MU0_OVER_4PI_UT, dipole_field, earth_field, marg_from_motion

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

ANGLE_NAMES: tuple[str, ...] = (
    "shoulder_plane",
    "shoulder_elevation",
    "shoulder_axial",
    "elbow_flexion",
    "elbow_carrying",
    "elbow_pronation",
)
"""Ground-truth joint angles (degrees), ISB shoulder Y-X′-Y″ then elbow Z-X′-Y″."""

WINTER_FRACTIONS: Mapping[str, float] = {"upper_arm": 0.186, "forearm": 0.146, "hand": 0.108}

_BLOCK = 1024
"""Samples per noise block: the unit of the counter-based generators (fixed, or the data would change)."""
_KNOT_BLOCK = 1024
"""Bias-drift knots per block."""


# ---------------------------------------------------------------------------------------------------------
# Script


def minimum_jerk(u: npt.ArrayLike) -> FloatArray:
    """10u³ − 15u⁴ + 6u⁵ on [0, 1], clamped: zero velocity and acceleration at both ends (C²)."""
    u = np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


@dataclass(frozen=True)
class Move:
    """One joint angle going to ``target`` (degrees) between ``t0`` and ``t1`` (s, within the loop)."""

    angle: str
    t0: float
    t1: float
    target: float


@dataclass(frozen=True)
class Phase:
    """A labelled stretch of the script, for plots and the UI."""

    t0: float
    t1: float
    label: str


@dataclass(frozen=True)
class Script:
    """Joint angles as minimum-jerk moves that repeat every ``period`` seconds.

    Every angle starts at 0 (the anatomical pose) and must end at 0, so the loop is C² at its seam."""

    period: float
    moves: tuple[Move, ...]
    phases: tuple[Phase, ...] = ()
    _steps: tuple[tuple[str, float, float, float], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        unknown = {m.angle for m in self.moves} - set(ANGLE_NAMES)
        if unknown:
            raise ValueError(f"unknown angles {sorted(unknown)}; use {ANGLE_NAMES}")
        steps = []
        for name in ANGLE_NAMES:
            value, end = 0.0, -math.inf
            for m in sorted((m for m in self.moves if m.angle == name), key=lambda m: m.t0):
                if not (0.0 <= m.t0 < m.t1 <= self.period):
                    raise ValueError(f"move {m} outside [0, {self.period}] or empty")
                if m.t0 < end:
                    raise ValueError(f"move {m} overlaps the previous {name} move")
                steps.append((name, m.t0, m.t1, m.target - value))
                value, end = m.target, m.t1
            if value != 0.0:
                raise ValueError(f"{name} ends at {value}°: a looping script must return to 0")
        object.__setattr__(self, "_steps", tuple(steps))

    def angles(self, t: npt.ArrayLike) -> dict[str, FloatArray]:
        """Joint angles (degrees) at times ``t`` (s, any real time: the script loops)."""
        tl = np.mod(np.asarray(t, dtype=np.float64), self.period)
        out = {name: np.zeros_like(tl) for name in ANGLE_NAMES}
        for name, t0, t1, delta in self._steps:
            out[name] += delta * minimum_jerk((tl - t0) / (t1 - t0))
        return out

    def phase(self, t: float) -> str:
        """Label of the phase at time ``t`` ('' between labelled phases)."""
        tl = t % self.period
        return next((p.label for p in self.phases if p.t0 <= tl < p.t1), "")


def arm_script() -> Script:
    """The default 60 s loop (times in s within the loop; angles in degrees).

    ====== ===================================================================================
     0–4   rest, anatomical pose = N-pose (arm hanging, elbow extended, palm forward; all 0)
           (3–4: plane 0→90 with axial 0→−90, invisible at elevation 0)
     4–10  forward flexion: elevation 0→−90 (4–6.5), hold 6.5–7.5, back 7.5–10
    10–12  rest (10.5–11.5: plane 90→0, axial −90→0)
    12–18  abduction: elevation 0→−80 (12–14.5), hold 14.5–15.5, back 15.5–18
    18–20  rest
    20–25  elbow flexion 0→120 (20–22), hold 22–23, back 23–25
    25–26  rest
    26–37  elbow 0→90 (26–27.5); pronation 0→60→−60→60→−60→0 (27.5–35.5); elbow 90→0 (35.5–37)
    37–39  rest (37.5–38.5: plane 0→90, axial 0→−90)
    39–50  reaching: shoulder flexion 60 with elbow 90 (39–41); elbow 90→20 (41–42.5), hold, 20→90
           (43–44.5); again 44.5–46, hold, 46.5–48; shoulder and elbow back to 0 (48–50)
    50–60  rest (51–52: plane 90→0, axial −90→0)
    ====== ===================================================================================

    The default magnetic disturbance (:func:`default_disturbances`) is at 30–35 s, during
    pronation/supination, on the forearm sensor."""

    def m(angle: str, t0: float, t1: float, target: float) -> Move:
        return Move(angle, t0, t1, target)

    def relabel(t0: float, t1: float, plane: float) -> list[Move]:
        return [m("shoulder_plane", t0, t1, plane), m("shoulder_axial", t0, t1, -plane)]

    moves = [
        *relabel(3.0, 4.0, 90.0),
        m("shoulder_elevation", 4.0, 6.5, -90.0),
        m("shoulder_elevation", 7.5, 10.0, 0.0),
        *relabel(10.5, 11.5, 0.0),
        m("shoulder_elevation", 12.0, 14.5, -80.0),
        m("shoulder_elevation", 15.5, 18.0, 0.0),
        m("elbow_flexion", 20.0, 22.0, 120.0),
        m("elbow_flexion", 23.0, 25.0, 0.0),
        m("elbow_flexion", 26.0, 27.5, 90.0),
        m("elbow_pronation", 27.5, 28.5, 60.0),
        m("elbow_pronation", 28.5, 30.5, -60.0),
        m("elbow_pronation", 30.5, 32.5, 60.0),
        m("elbow_pronation", 32.5, 34.5, -60.0),
        m("elbow_pronation", 34.5, 35.5, 0.0),
        m("elbow_flexion", 35.5, 37.0, 0.0),
        *relabel(37.5, 38.5, 90.0),
        m("shoulder_elevation", 39.0, 41.0, -60.0),
        m("elbow_flexion", 39.0, 41.0, 90.0),
        m("elbow_flexion", 41.0, 42.5, 20.0),
        m("elbow_flexion", 43.0, 44.5, 90.0),
        m("elbow_flexion", 44.5, 46.0, 20.0),
        m("elbow_flexion", 46.5, 48.0, 90.0),
        m("shoulder_elevation", 48.0, 50.0, 0.0),
        m("elbow_flexion", 48.0, 50.0, 0.0),
        *relabel(51.0, 52.0, 0.0),
    ]
    phases = (
        Phase(0.0, 4.0, "rest (N-pose)"),
        Phase(4.0, 10.0, "shoulder forward flexion"),
        Phase(10.0, 12.0, "rest"),
        Phase(12.0, 18.0, "shoulder abduction"),
        Phase(18.0, 20.0, "rest"),
        Phase(20.0, 25.0, "elbow flexion"),
        Phase(25.0, 26.0, "rest"),
        Phase(26.0, 37.0, "pronation/supination"),
        Phase(37.0, 39.0, "rest"),
        Phase(39.0, 50.0, "reaching"),
        Phase(50.0, 60.0, "rest"),
    )
    return Script(period=60.0, moves=tuple(moves), phases=phases)


@dataclass(frozen=True)
class MagDisturbance:
    """A magnet near one sensor: a world-frame field of up to ``peak`` µT whose direction turns slowly.

    Active from ``t0`` for ``duration`` s within every script loop, with a sin² envelope."""

    t0: float
    duration: float
    peak: float = 20.0
    sensor: int = 1
    azimuth: float = 30.0
    """Initial horizontal direction of the added field (degrees from east towards north)."""

    def field(self, t_loop: FloatArray) -> FloatArray:
        """Added field (N, 3) µT in ENU at loop times ``t_loop``."""
        s = t_loop - self.t0
        inside = (s >= 0.0) & (s < self.duration)
        env = np.where(inside, self.peak * np.sin(np.pi * s / self.duration) ** 2, 0.0)
        az = math.radians(self.azimuth) + 2.0 * np.pi * 0.2 * s
        el = 0.6 * np.sin(2.0 * np.pi * 0.15 * s)
        d = np.stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)], axis=-1)
        return env[:, None] * d


def default_disturbances() -> tuple[MagDisturbance, ...]:
    """One 5 s magnet event per loop on the forearm sensor, during pronation/supination."""
    return (MagDisturbance(t0=30.0, duration=5.0, peak=20.0, sensor=1),)


MAGNET_POSE_TIME = 27.5
"""Loop time (s) of the pose that places the switchable magnet (:class:`Disturbances`): elbow at 90°, forearm
horizontal and pointing forward, palm up, so the dorsal forearm sensor is on the underside; the start of
the pronation/supination phase, where the scripted magnet event (:func:`default_disturbances`) is too."""
SHAKE_DIRECTION = (1.0 / math.sqrt(2.09), 0.3 / math.sqrt(2.09), 1.0 / math.sqrt(2.09))
"""World (ENU) direction of the shake: the shaking burst's of :func:`agof_viz.synthetic.agof_scenario`."""


def _axes3(value: object, name: str) -> tuple[float, float, float]:
    """A number (the same on each axis), three numbers, or their text ``"0.01,0,-0.02"``, as a 3-tuple."""
    if isinstance(value, str):
        value = [float(v) for v in value.replace(";", ",").split(",") if v.strip()]
    if isinstance(value, bool):
        raise ValueError(f"{name} must be a number or three numbers, not {value!r}")
    if isinstance(value, (int, float)):
        value = (value, value, value)
    out = tuple(float(v) for v in value)  # type: ignore[union-attr]
    if len(out) != 3 or not all(math.isfinite(v) for v in out):
        raise ValueError(f"{name} must be a finite number or three finite numbers, got {value!r}")
    return out  # type: ignore[return-value]


@dataclass(frozen=True)
class Disturbances:
    """Disturbances a user switches on (URL options of ``sim://arm`` or :meth:`Simulator.set_disturbances`
    while it runs); all off by default. They act on the readings only: the truth (sensor orientations,
    angles, positions) stays the undisturbed arm, and ``noise=False`` does not turn them off (they are
    the environment or a fault, not the sensors' ordinary errors).

    * **magnet**: a bar magnet lying still in the world (on a table under the hand), ``magnet_distance``
      m in front of the forearm sensor (along the facing direction) as the sensor is at loop time
      :data:`MAGNET_POSE_TIME` (elbow at 90°, forearm forward, palm up), its dipole moment horizontal
      along the subject's right; ``magnet`` is the field (µT) it adds at the sensor in that pose, so the
      moment is |m| = magnet · distance³ / 0.1 A·m² (the equatorial field of a point dipole,
      :func:`agof_viz.synthetic.dipole_field`; 60 µT at 5 cm is 0.075 A·m², a small magnet). The field at
      each sensor follows the sensor's position (1/r³) and is seen in its turning frame, so ‖m‖ and the
      dip change as the arm moves: strong while the forearm is over the magnet (elbow flexion,
      pronation/supination, 20–37 s of the loop), a fraction of a µT with the arm hanging (the N-pose,
      so the filters initialise undisturbed) and at the upper-arm sensor.
    * **shake**: the whole arm translated back and forth, a world-frame acceleration ``shake`` ·
      sin(2π · ``shake_hz`` · t) (m/s², Hz) along :data:`SHAKE_DIRECTION`, the same at both sensors; it
      adds to the accelerometers only (a translation does not rotate: gyro and field unchanged).
    * **bias_step**: a step in the gyro bias (rad/s) of both sensors while it is on (from the moment it
      is switched on): a number is that much on each axis, or three numbers per axis
      (``bias_step=0.02,0,-0.01`` in a URL). Included in the recording's ``gyr_bias``.
    * **gyr_range**: the gyros saturate, each axis clipped to ±``gyr_range`` rad/s (8.73 = ±500 °/s);
      None or 0 = no clipping. Applied last, to the reading with its bias and noise.
    """

    magnet: float = 0.0
    """Field (µT) the magnet adds at the forearm sensor in the magnet's pose; 0 = no magnet."""
    magnet_distance: float = 0.05
    """Distance (m) from the magnet to the forearm sensor in the magnet's pose."""
    shake: float = 0.0
    """Amplitude (m/s²) of the shaking acceleration; 0 = none."""
    shake_hz: float = 3.0
    """Frequency (Hz) of the shake."""
    bias_step: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Gyro-bias step (rad/s per axis)."""
    gyr_range: float | None = None
    """Gyro range (rad/s per axis); None = unlimited."""

    def __post_init__(self) -> None:
        def number(name: str, low: float, *, strict: bool = False) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (
                    v <= low if strict else v < low):
                raise ValueError(f"{name} must be a finite number {'>' if strict else '≥'} {low}, got {v!r}")
            object.__setattr__(self, name, float(v))

        number("magnet", 0.0)
        number("magnet_distance", 0.0, strict=True)
        number("shake", 0.0)
        number("shake_hz", 0.0, strict=True)
        object.__setattr__(self, "bias_step", _axes3(self.bias_step, "bias_step"))
        r = self.gyr_range
        if isinstance(r, str) and r.strip().lower() in ("", "none", "off", "inf"):
            r = None
        if r is False or r == 0 or (isinstance(r, (int, float)) and r == math.inf):
            r = None
        if r is not None and (isinstance(r, bool) or not isinstance(r, (int, float)) or not r > 0):
            raise ValueError(f"gyr_range must be a positive number of rad/s (None or 0: none), got {r!r}")
        object.__setattr__(self, "gyr_range", None if r is None else float(r))

    @property
    def active(self) -> bool:
        """Whether any disturbance is on."""
        return bool(self.magnet or self.shake or any(self.bias_step) or self.gyr_range is not None)

    def replace(self, **changes: object) -> Disturbances:
        """A copy with ``changes`` (field names as above); unknown names raise ``ValueError``."""
        unknown = set(changes) - set(DISTURBANCE_FIELDS)
        if unknown:
            raise ValueError(f"unknown disturbances {sorted(unknown)}; use {DISTURBANCE_FIELDS}")
        return replace(self, **changes)  # type: ignore[arg-type]


DISTURBANCE_FIELDS: tuple[str, ...] = (
    "magnet", "magnet_distance", "shake", "shake_hz", "bias_step", "gyr_range",
)
"""The :class:`Disturbances` fields, which are also :class:`SimConfig` fields (and ``sim://arm`` options)."""

EMIT_BLOCK = 0.05
"""Sample time (s) per block to which :meth:`Simulator.stream` applies the disturbances in force: a change
shows in the stream at most this much sample time after the samples already handed out."""


# ---------------------------------------------------------------------------------------------------------
# Kinematics


# The frames and angle sequences are the limb model's (agof_viz.limb): the simulator composes segments
# exactly as the limb decomposes them.
thorax_quat = body_frame
compose_humerus = humerus_from_angles
compose_forearm = forearm_from_angles


def default_mounting() -> FloatArray:
    """Segment ← sensor rotations (2, 4) of two strapped boards: z out of the skin, x distal, misaligned.

    Upper arm (lateral): x = −Y, y = X, z = Z; forearm (dorsal): x = −Y, y = Z, z = −X; then a few
    degrees of strap error each, as a real fitting would have."""
    upper = qt.from_matrix(np.column_stack([(0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)]))
    fore = qt.from_matrix(np.column_stack([(0.0, -1.0, 0.0), (0.0, 0.0, 1.0), (-1.0, 0.0, 0.0)]))
    tilt_u = qt.from_euler_zyx(math.radians(8.0), math.radians(-5.0), math.radians(4.0))
    tilt_f = qt.from_euler_zyx(math.radians(-6.0), math.radians(3.0), math.radians(-7.0))
    return np.stack([qt.multiply(upper, tilt_u), qt.multiply(fore, tilt_f)])


# ---------------------------------------------------------------------------------------------------------
# Configuration and recording


@dataclass
class SimConfig:
    """Everything the simulated arm and its sensors depend on; ``noise=False`` gives ideal sensors."""

    rate: float = 100.0
    """Nominal sample rate (Hz)."""
    seed: int = 0
    height: float = 1.75
    """Body height (m) for Winter's segment lengths."""
    upper_arm: float | None = None
    """Shoulder–elbow length (m); None = 0.186 · height."""
    forearm: float | None = None
    """Elbow–wrist length (m); None = 0.146 · height."""
    hand: float | None = None
    """Hand length (m), for drawing only; None = 0.108 · height."""
    heading: float = 0.0
    """Compass bearing the subject faces (degrees clockwise from north)."""
    gravity: float = 9.81
    field_strength: float = 50.0
    """Earth field (µT)."""
    dip: float = 60.0
    """Magnetic dip (degrees, field pointing down)."""
    noise: bool = True
    """Master switch: False turns every sensor error off (noise, bias, drift, scale, jitter)."""
    gyr_noise: float = 0.005
    """White noise std (rad/s)."""
    acc_noise: float = 0.05
    """White noise std (m/s²)."""
    mag_noise: float = 0.3
    """White noise std (µT)."""
    gyr_bias: float = math.radians(0.3)
    """Std (rad/s) of the initial gyro bias, drawn per sensor and axis from the seed."""
    gyr_bias_drift: float = math.radians(0.002)
    """Random-walk intensity of the bias (rad/s per √s)."""
    drift_interval: float = 1.0
    """Knot spacing (s) of the bias random walk (linear between knots)."""
    scale_error: float = 0.005
    """Std of the per-axis scale errors (fraction), drawn per sensor, signal and axis."""
    jitter: float | None = None
    """Half-width (s) of the uniform jitter of the sampling instants; must stay below half a period.
    None: 0.5 ms, or a tenth of the sample period at rates above 200 Hz."""
    disturbances: bool | tuple[MagDisturbance, ...] = True
    """True = :func:`default_disturbances`, False = none, or explicit events."""
    mounting: tuple[Quat, Quat] | None = None
    """Segment ← sensor rotations; None = :func:`default_mounting`."""
    sensor_offsets: tuple[Vec3, Vec3] | None = None
    """Sensor positions (m) in the segment frame from the proximal joint; None = 60 % down the upper
    arm 4 cm lateral (+Z), 80 % down the forearm 3 cm dorsal (−X)."""
    script: Script = field(default_factory=arm_script)
    accel_step: float = 1e-3
    """Step h (s) of the central second difference giving the linear acceleration."""
    magnetometer: bool = True
    """False: a 6D board, whose samples carry no magnetometer reading (``sim://arm?magnetometer=false``)."""
    wobble: float = 0.0
    """Soft-tissue wobble (rad): each sensor turns on its segment by up to this much, a few hertz, as
    skin and muscle carry it when the segment accelerates (scaled by the sensor's linear acceleration,
    full at 5 m/s²); the truth (``sensor_quat``) includes it, the segments and joint angles do not."""
    wobble_hz: float = 6.0
    """Centre frequency (Hz) of the wobble (three components at 0.7, 1 and 1.3 times it)."""
    seconds: float | None = None
    """Length (s of sample time) of :meth:`Simulator.stream`, which then ends (a source reports
    "finished"); None = endless. ``sim://arm?seconds=30&speed=0`` is a finite stream delivered flat out."""
    # Switchable disturbances (see :class:`Disturbances` for the models; all off by default)
    magnet: float = 0.0
    """Field (µT) a magnet on the table adds at the forearm sensor in the elbow-90° pose; 0 = none."""
    magnet_distance: float = 0.05
    """Distance (m) from that magnet to the forearm sensor in that pose."""
    shake: float = 0.0
    """Amplitude (m/s²) of a shaking translation of the arm; 0 = none."""
    shake_hz: float = 3.0
    """Frequency (Hz) of the shake."""
    bias_step: float | tuple[float, float, float] | str = 0.0
    """Gyro-bias step (rad/s): one number for each axis, or three (``"0.02,0,-0.01"`` in a URL)."""
    gyr_range: float | None = None
    """Gyro saturation (rad/s per axis, e.g. 8.73 = ±500 °/s); None or 0 = unlimited."""


@dataclass(frozen=True)
class SimRecording:
    """A window of simulated data with its ground truth (sensor index 0 = upper arm, 1 = forearm)."""

    t: FloatArray
    """(N,) s, the actual (jittered) sampling instants, shared by both sensors."""
    gyr: FloatArray
    """(2, N, 3) rad/s, sensor frame."""
    acc: FloatArray
    """(2, N, 3) m/s², specific force in the sensor frame."""
    mag: FloatArray
    """(2, N, 3) µT, sensor frame."""
    sensor_quat: FloatArray
    """(2, N, 4) truth, sensor → ENU."""
    segment_quat: FloatArray
    """(2, N, 4) truth, humerus and forearm → ENU."""
    thorax_quat: FloatArray
    """(4,) thorax → ENU."""
    angles: dict[str, FloatArray]
    """Degrees, (N,) each, see :data:`ANGLE_NAMES`."""
    positions: dict[str, FloatArray]
    """Metres, (N, 3) each: shoulder, elbow, wrist, upper_arm_sensor, forearm_sensor."""
    mounting: FloatArray
    """(2, 4) segment ← sensor."""
    lengths: dict[str, float]
    """upper_arm, forearm, hand (m)."""
    gyr_bias: FloatArray
    """(2, N, 3) rad/s, the true bias at each sample."""
    mag_disturbance: FloatArray
    """(2, N, 3) µT, the world-frame field added to the earth field at each sensor."""
    scale_error: dict[str, FloatArray]
    """gyr, acc, mag: (2, 3) true per-axis scale errors (fraction)."""
    shake_acc: FloatArray | None = None
    """(2, N, 3) m/s², the world-frame shaking acceleration added at each sensor (None: none)."""
    disturbances: Disturbances = field(default_factory=lambda: Disturbances())
    """The switchable disturbances applied to this window (:meth:`Simulator.generate`: those in force)."""

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def samples(self) -> list[MargSample]:
        """Time-ordered samples, sensor 0 then 1 at each instant, with the true orientation."""
        t = self.t.tolist()
        gyr, acc, mag, quat = (a.tolist() for a in (self.gyr, self.acc, self.mag, self.sensor_quat))
        return [
            MargSample(s, t[k], tuple(gyr[s][k]), tuple(acc[s][k]),
                       None if mag[s][k][0] != mag[s][k][0] else tuple(mag[s][k]), tuple(quat[s][k]))
            for k in range(len(t))
            for s in (0, 1)
        ]


# ---------------------------------------------------------------------------------------------------------
# Simulator


@dataclass(frozen=True)
class _Errors:
    """The error parameters in force (all zero when ``noise`` is off)."""

    gyr_noise: float
    acc_noise: float
    mag_noise: float
    gyr_bias: float
    gyr_bias_drift: float
    scale_error: float
    jitter: float

    @classmethod
    def of(cls, c: SimConfig) -> _Errors:
        if not c.noise:
            return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        jitter = min(0.0005, 0.1 / c.rate) if c.jitter is None else c.jitter
        return cls(c.gyr_noise, c.acc_noise, c.mag_noise, c.gyr_bias, c.gyr_bias_drift, c.scale_error, jitter)


class Simulator:
    """Two MARG sensors on a scripted right arm; deterministic for a given seed, in batch or streamed.

    ``events`` are the scripted magnetic events (``SimConfig.disturbances``); ``disturbances`` are the
    switchable ones in force (:class:`Disturbances`), changed with :meth:`set_disturbances`."""

    SENSOR_NAMES = ("upper_arm", "forearm")

    def __init__(self, config: SimConfig | None = None, **overrides: object) -> None:
        cfg = replace(config if config is not None else SimConfig(), **overrides)  # a private copy
        if cfg.rate <= 0:
            raise ValueError("rate must be positive")
        self.config = cfg
        self.errors = _Errors.of(cfg)
        if not 0.0 <= self.errors.jitter < 0.5 / cfg.rate:
            raise ValueError("jitter must be below half a sample period, or timestamps could reorder")
        if cfg.seconds is not None and not (cfg.seconds > 0 and math.isfinite(cfg.seconds)):
            raise ValueError(f"seconds must be positive (None: endless), got {cfg.seconds}")
        self.lengths: dict[str, float] = {
            name: float(getattr(cfg, name) if getattr(cfg, name) is not None else frac * cfg.height)
            for name, frac in WINTER_FRACTIONS.items()
        }
        self.thorax = thorax_quat(cfg.heading)
        self.mounting = (
            default_mounting() if cfg.mounting is None else qt.normalize(np.asarray(cfg.mounting, float))
        )
        if cfg.sensor_offsets is None:
            lu, lf = self.lengths["upper_arm"], self.lengths["forearm"]
            self.offsets = np.array([[0.0, -0.6 * lu, 0.04], [-0.03, -0.8 * lf, 0.0]])
        else:
            self.offsets = np.asarray(cfg.sensor_offsets, dtype=np.float64).reshape(2, 3)
        if cfg.disturbances is True:
            self.events = default_disturbances()
        elif cfg.disturbances is False:
            self.events = ()
        else:
            self.events = tuple(cfg.disturbances)
        """The scripted magnetic events (``SimConfig.disturbances``), part of the script's environment."""
        self._lock = threading.Lock()
        self._disturbances = Disturbances(**{name: getattr(cfg, name) for name in DISTURBANCE_FIELDS})
        pos = self.kinematics([MAGNET_POSE_TIME])[2]
        self._magnet_pose = (pos["forearm_sensor"][0].copy(), qt.rotate(self.thorax, [1.0, 0.0, 0.0]),
                             qt.rotate(self.thorax, [0.0, 0.0, 1.0]))
        """Forearm sensor position (m) in the magnet's pose, the thorax's forward axis (where the magnet
        lies from there) and its right axis (the moment's direction), in ENU."""
        self.field = earth_field(cfg.field_strength, cfg.dip)
        # per-seed constants; standard normals scaled afterwards, so a changed std keeps the draw
        const = np.random.default_rng([cfg.seed, 0])
        self.bias0 = self.errors.gyr_bias * const.standard_normal((2, 3))
        scales = self.errors.scale_error * const.standard_normal((3, 2, 3))
        self.scale_error = {"gyr": scales[0], "acc": scales[1], "mag": scales[2]}
        # the wobble's components: per sensor, axis and component a weight and a phase (fixed per seed)
        wob = np.random.default_rng([cfg.seed, 3])
        self._wobble_weight = wob.uniform(0.3, 1.0, (2, 3, 3)) / 3.0
        self._wobble_phase = wob.uniform(0.0, 2.0 * math.pi, (2, 3, 3))
        self._drift_prefix: list[FloatArray] = [np.zeros((2, 3))]
        """W at the start of knot block b (grown on demand; a cache, not state that changes data)."""

    @property
    def script(self) -> Script:
        return self.config.script

    # --- switchable disturbances ------------------------------------------------------------------------

    @property
    def disturbances(self) -> Disturbances:
        """The switchable disturbances in force now (a frozen :class:`Disturbances`)."""
        with self._lock:
            return self._disturbances

    @disturbances.setter
    def disturbances(self, value: Disturbances) -> None:
        if not isinstance(value, Disturbances):
            raise TypeError(f"need a Disturbances, got {type(value).__name__}")
        with self._lock:
            self._disturbances = value

    def set_disturbances(self, **changes: object) -> Disturbances:
        """Change some disturbances (``magnet=60``, ``shake=0``, ``gyr_range=None``, …; the field names of
        :class:`Disturbances`) and return those now in force. Thread-safe: call it from any thread while
        :meth:`stream` runs. A change applies to every sample produced after it: :meth:`stream` takes the
        disturbances in force for each block of :data:`EMIT_BLOCK` (0.05 s) of sample time as it hands
        the block out, so a change shows in the stream at most 0.05 s of sample time after the samples
        already handed out (plus what a reader has queued: nothing at speed 1, where a PacedSource
        hands samples on as they fall due, so within 0.05 s of real time). An invalid value raises
        ``ValueError`` and changes nothing."""
        with self._lock:
            self._disturbances = self._disturbances.replace(**changes)
            return self._disturbances

    def magnet_moment(self, d: Disturbances | None = None) -> FloatArray:
        """The magnet's dipole moment (A·m², ENU) for ``d`` (default: those in force); zero without one."""
        d = self.disturbances if d is None else d
        return (d.magnet * d.magnet_distance**3 / MU0_OVER_4PI_UT) * self._magnet_pose[2]

    def magnet_position(self, d: Disturbances | None = None) -> FloatArray:
        """Where the magnet lies (m, ENU, shoulder at the origin): ``magnet_distance`` in front of the
        forearm sensor (along the facing direction, towards the hand) in the magnet's pose
        (:data:`MAGNET_POSE_TIME`)."""
        d = self.disturbances if d is None else d
        return self._magnet_pose[0] + d.magnet_distance * self._magnet_pose[1]

    # --- public -----------------------------------------------------------------------------------------

    def generate(self, duration: float, start: float = 0.0) -> SimRecording:
        """Samples whose nominal instants k/rate lie in [start, start + duration)."""
        if duration <= 0 or start < 0:
            raise ValueError("need duration > 0 and start ≥ 0")
        base = self._window(self._index(start), self._index(start + duration))
        return self._disturb(base, self.disturbances)

    def stream(self, chunk: float = 1.0, start: float = 0.0) -> Iterator[MargSample]:
        """Time-ordered samples from ``start``, generated ``chunk`` seconds at a time, endless or for
        ``config.seconds`` (then exactly :meth:`generate`'s samples of that span).

        Nothing here paces them: the consumer does (a ``PacedSource`` in real time, scaled, or flat out
        with ``speed=0``), and a lazy generator is bounded by construction — a window is computed only
        when the previous one has been taken, so a slow reader holds back production instead of
        queuing it. The timestamps are sample time at the nominal rate whatever the pace.

        The switchable disturbances (:meth:`set_disturbances`) in force are taken for each block of
        :data:`EMIT_BLOCK` s of sample time as it is handed out, so a change shows within that much
        sample time; with the disturbances unchanged the samples are :meth:`generate`'s."""
        n = max(1, round(chunk * self.config.rate))
        block = max(1, round(EMIT_BLOCK * self.config.rate))
        k = self._index(start)
        end = math.inf if self.config.seconds is None else self._index(start + self.config.seconds)
        while k < end:
            k1 = int(min(k + n, end))
            base = self._window(k, k1)
            for a in range(0, k1 - k, block):
                part = _slice(base, a, min(a + block, k1 - k))
                yield from self._disturb(part, self.disturbances).samples()
            k = k1

    def kinematics(self, t: npt.ArrayLike) -> tuple[dict[str, FloatArray], FloatArray, dict[str, FloatArray]]:
        """Truth at arbitrary times: angles (degrees), segment quats (2, N, 4), positions (N, 3) each."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        ang = self.script.angles(t)
        hum = compose_humerus(
            self.thorax, ang["shoulder_plane"], ang["shoulder_elevation"], ang["shoulder_axial"]
        )
        fore = compose_forearm(hum, ang["elbow_flexion"], ang["elbow_carrying"], ang["elbow_pronation"])
        y = np.array([0.0, 1.0, 0.0])
        shoulder = np.zeros((t.shape[0], 3))
        elbow = shoulder - self.lengths["upper_arm"] * qt.rotate(hum, y)
        wrist = elbow - self.lengths["forearm"] * qt.rotate(fore, y)
        pos = {
            "shoulder": shoulder,
            "elbow": elbow,
            "wrist": wrist,
            "upper_arm_sensor": shoulder + qt.rotate(hum, self.offsets[0]),
            "forearm_sensor": elbow + qt.rotate(fore, self.offsets[1]),
        }
        return ang, np.stack([hum, fore]), pos

    # --- internals --------------------------------------------------------------------------------------

    def _index(self, time: float) -> int:
        """First sample index whose nominal instant is at or after ``time``."""
        return math.ceil(time * self.config.rate - 1e-9)

    def _sensor_positions(self, t: FloatArray) -> FloatArray:
        pos = self.kinematics(t)[2]
        return np.stack([pos["upper_arm_sensor"], pos["forearm_sensor"]])

    def _draws(self, k: IntArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Standard draws per sample index: jitter U(−1, 1) (n,), gyr/acc/mag normals (2, n, 3) each."""
        n = k.shape[0]
        jit, gyr, acc, mag = np.zeros(n), np.zeros((2, n, 3)), np.zeros((2, n, 3)), np.zeros((2, n, 3))
        blocks = k // _BLOCK
        for b in np.unique(blocks[k >= 0]):
            rng = np.random.default_rng([self.config.seed, 1, int(b)])
            u = rng.uniform(-1.0, 1.0, _BLOCK)
            g, a, m = (rng.standard_normal((2, _BLOCK, 3)) for _ in range(3))
            sel = blocks == b
            pos = k[sel] - b * _BLOCK
            jit[sel], gyr[:, sel], acc[:, sel], mag[:, sel] = u[pos], g[:, pos], a[:, pos], m[:, pos]
        return jit, gyr, acc, mag

    def _wobble(self, t: FloatArray, lin: FloatArray, s: int) -> FloatArray:
        """Sensor ← its place on the segment (N, 4): a few-hertz turn that grows with the linear
        acceleration, a function of time alone (any window of the timeline gives the same values)."""
        amp = self.config.wobble
        if amp == 0.0:
            out = np.zeros((t.shape[0], 4))
            out[:, 0] = 1.0
            return out
        freq = self.config.wobble_hz * np.array([0.7, 1.0, 1.3])
        waves = np.sin(2.0 * math.pi * freq[None, None, :] * t[:, None, None] + self._wobble_phase[s][None])
        turn = np.sum(self._wobble_weight[s][None] * waves, axis=2)  # (N, 3), |·| ≤ 1 per axis
        drive = np.minimum(1.0, np.linalg.norm(lin, axis=1) / 5.0)
        return qt.from_rotvec(amp * drive[:, None] * turn)

    def _knot_increments(self, b: int) -> FloatArray:
        """Unit random-walk increments of knot block b (KB, 2, 3); W_0 = 0 (the bias starts at bias0)."""
        inc = np.random.default_rng([self.config.seed, 2, b]).standard_normal((_KNOT_BLOCK, 2, 3))
        if b == 0:
            inc[0] = 0.0
        return inc

    def _knot_block(self, b: int) -> FloatArray:
        """Random-walk values W at the knots of block b (KB, 2, 3)."""
        while len(self._drift_prefix) <= b:
            i = len(self._drift_prefix) - 1
            self._drift_prefix.append(self._drift_prefix[i] + self._knot_increments(i).sum(axis=0))
        return self._drift_prefix[b] + np.cumsum(self._knot_increments(b), axis=0)

    def _bias(self, t: FloatArray) -> FloatArray:
        """True gyro bias (2, n, 3) at times t: initial value plus a random walk, linear between knots."""
        n = t.shape[0]
        out = np.broadcast_to(self.bias0[:, None, :], (2, n, 3)).copy()
        sigma = self.errors.gyr_bias_drift
        if sigma == 0.0 or n == 0:
            return out
        step = self.config.drift_interval
        x = np.maximum(t, 0.0) / step
        j = np.floor(x).astype(np.int64)
        frac = x - j
        w = {}
        for b in range(int(j.min()) // _KNOT_BLOCK, int(j.max() + 1) // _KNOT_BLOCK + 1):
            w[b] = self._knot_block(b)

        def at(idx: IntArray) -> FloatArray:
            blk = idx // _KNOT_BLOCK
            vals = np.empty((idx.shape[0], 2, 3))
            for b in np.unique(blk):
                sel = blk == b
                vals[sel] = w[int(b)][idx[sel] - b * _KNOT_BLOCK]
            return vals

        walk = at(j) + frac[:, None, None] * (at(j + 1) - at(j))
        return out + sigma * math.sqrt(step) * np.moveaxis(walk, 0, 1)

    def _disturb(self, rec: SimRecording, d: Disturbances) -> SimRecording:
        """``rec`` with the switchable disturbances ``d`` added to its readings (the truth unchanged).

        Each one is linear in the ideal signal, so adding it after the window's noise is the same as
        simulating it with the physics: the magnet's and the shake's world-frame vectors are rotated
        into each sensor frame and scaled by that sensor's scale errors, the bias step is added, and
        the saturation clips the final reading."""
        if not d.active:
            return rec if rec.disturbances == d else replace(rec, disturbances=d)
        gyr, acc, mag, bias, dist = rec.gyr, rec.acc, rec.mag, rec.gyr_bias, rec.mag_disturbance
        sc = rec.scale_error
        shake_acc = rec.shake_acc
        if d.magnet > 0.0:
            where = np.stack([rec.positions["upper_arm_sensor"], rec.positions["forearm_sensor"]])
            added = dipole_field(self.magnet_moment(d), where - self.magnet_position(d))
            dist = dist + added
            mag = mag + np.stack([qt.rotate_inverse(rec.sensor_quat[s], added[s]) for s in (0, 1)]) * (
                1.0 + sc["mag"][:, None, :])
        if d.shake > 0.0:
            wave = d.shake * np.sin(2.0 * math.pi * d.shake_hz * rec.t)
            lin = np.broadcast_to(wave[:, None] * np.asarray(SHAKE_DIRECTION), (2, len(rec), 3))
            shake_acc = lin if shake_acc is None else shake_acc + lin
            acc = acc + np.stack([qt.rotate_inverse(rec.sensor_quat[s], lin[s]) for s in (0, 1)]) * (
                1.0 + sc["acc"][:, None, :])
        if any(d.bias_step):
            step = np.asarray(d.bias_step)
            gyr = gyr + step
            bias = bias + step
        if d.gyr_range is not None:
            gyr = np.clip(gyr, -d.gyr_range, d.gyr_range)
        return replace(rec, gyr=gyr, acc=acc, mag=mag, gyr_bias=bias, mag_disturbance=dist,
                       shake_acc=None if shake_acc is None else np.array(shake_acc), disturbances=d)

    def _window(self, k0: int, k1: int) -> SimRecording:
        """Samples k0 ≤ k < k1; index k0 − 1 is evaluated too, for the gyro's first interval."""
        cfg, err = self.config, self.errors
        k = np.arange(k0 - 1, k1, dtype=np.int64)
        jit, n_gyr, n_acc, n_mag = self._draws(k)
        t = k / cfg.rate + err.jitter * jit
        if k0 == 0:
            t[1] = max(t[1], 0.0)  # the first instant is not before the clock starts
        ang, seg, pos = self.kinematics(t)
        # linear acceleration: central second difference of the continuous script, not of the grid
        h = cfg.accel_step
        here = np.stack([pos["upper_arm_sensor"], pos["forearm_sensor"]])
        lin = (self._sensor_positions(t + h) - 2.0 * here + self._sensor_positions(t - h)) / (h * h)
        sensor = np.stack([qt.multiply(qt.multiply(seg[s], self.mounting[s]), self._wobble(t, lin[s], s))
                           for s in (0, 1)])
        t_loop = np.mod(t, self.script.period)
        dist = np.zeros((2, t.shape[0], 3))
        for ev in self.events:
            dist[ev.sensor] += ev.field(t_loop)
        # The physics is synthetic.marg_from_motion's, noise-free; errors are added below per sample
        # index so that a window's values do not depend on how the timeline was cut into windows.
        quiet = np.random.default_rng(0)
        ideal = [
            marg_from_motion(t, sensor[s], rng=quiet, lin_acc=lin[s], field_enu=self.field,
                             mag_disturbance=dist[s], gyr_noise=0.0, acc_noise=0.0, mag_noise=0.0,
                             gravity=cfg.gravity)
            for s in (0, 1)
        ]
        gyr, acc, mag = (np.stack([ideal[s][i] for s in (0, 1)])[:, 1:] for i in range(3))
        bias = self._bias(t[1:])
        sc = self.scale_error
        gyr = gyr * (1.0 + sc["gyr"][:, None, :]) + bias + err.gyr_noise * n_gyr[:, 1:]
        acc = acc * (1.0 + sc["acc"][:, None, :]) + err.acc_noise * n_acc[:, 1:]
        mag = mag * (1.0 + sc["mag"][:, None, :]) + err.mag_noise * n_mag[:, 1:]
        if not cfg.magnetometer:
            mag = np.full_like(mag, np.nan)  # a 6D board: no reading (a NaN row, as the kernel reads it)
        return SimRecording(
            t=t[1:],
            gyr=gyr,
            acc=acc,
            mag=mag,
            sensor_quat=sensor[:, 1:],
            segment_quat=seg[:, 1:],
            thorax_quat=self.thorax.copy(),
            angles={name: a[1:] for name, a in ang.items()},
            positions={name: p[1:] for name, p in pos.items()},
            mounting=self.mounting.copy(),
            lengths=dict(self.lengths),
            gyr_bias=bias,
            mag_disturbance=dist[:, 1:],
            scale_error={name: s.copy() for name, s in sc.items()},
        )


def _slice(rec: SimRecording, a: int, b: int) -> SimRecording:
    """Samples a ≤ i < b of a window (views, not copies)."""
    return replace(
        rec, t=rec.t[a:b], gyr=rec.gyr[:, a:b], acc=rec.acc[:, a:b], mag=rec.mag[:, a:b],
        sensor_quat=rec.sensor_quat[:, a:b], segment_quat=rec.segment_quat[:, a:b],
        angles={name: v[a:b] for name, v in rec.angles.items()},
        positions={name: v[a:b] for name, v in rec.positions.items()},
        gyr_bias=rec.gyr_bias[:, a:b], mag_disturbance=rec.mag_disturbance[:, a:b],
        shake_acc=None if rec.shake_acc is None else rec.shake_acc[:, a:b],
    )
