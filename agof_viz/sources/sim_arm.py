"""The simulated arm itself: its frames and joint angles, the scripted motion, and the sensors' mounting.

Why apart: the motion and its geometry are the simulator's ground truth, which the sensor model
(:mod:`agof_viz.sources.sim_sensors`) only reads; :mod:`agof_viz.sources.simulator` puts the two together.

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
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.limb import body_frame, forearm_from_angles, humerus_from_angles

FloatArray = npt.NDArray[np.float64]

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
