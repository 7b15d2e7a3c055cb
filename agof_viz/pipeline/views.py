"""What readers of the pipeline get: immutable frames and snapshots, and the plots' history.

Why apart from the thread: these are the pipeline's *outputs* — values built by the pipeline thread (or
from a replay's arrays at the playhead) and never changed afterwards, so the viewer can read them from
any thread without a lock.
"""

from __future__ import annotations

import collections
import enum
import math
import operator
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.core import FORE, UPPER, MargSample
from agof_viz.filters.agof import Agof, AgofParams
from agof_viz.limb import LimbCalibration, LimbPose, UpperLimb
from agof_viz.recordings.player import TimelineView
from agof_viz.sources.source import SourceStats
from agof_viz.validity import Reason

FloatArray = npt.NDArray[np.float64]

HISTORY_SECONDS = 10.0
HISTORY_RATE = 100.0  # Hz: plots never need more, whatever the sensors' rate
SERIES = ("elbow_flexion", "shoulder_elevation", "shoulder_plane", "elbow_pronation")

@dataclass(frozen=True)
class SensorView:
    """One sensor's state for display."""

    sensor: int
    name: str
    t: float
    quat: FloatArray
    """(4,) sensor → ENU."""
    bias: FloatArray
    acc_rejected: bool
    mag_rejected: bool
    initialised: bool
    truth: FloatArray | None
    error_deg: float | None
    """Angle between estimate and the source's truth, when it has one."""
    compare: FloatArray | None = None
    """(4,) the A/B comparison filter's orientation of this sensor, when one runs."""
    compare_deg: float | None = None
    """Angle (°) between the two filters' estimates."""
    stale: bool = False
    """No sample for more than the pipeline's ``stale_after``: the sensor is lost (its rate means nothing)."""
    age: float = 0.0
    """s since its last sample: on sample time (the other sensor's newer samples) or, when no sample
    arrives at all, on the pipeline's clock."""
    at_rest: bool = False
    """The filter's rest detector says the sensor is still (it learns the gyro bias then)."""
    gyr_saturated: bool = False
    """A gyro axis is at its range on the newest sample (the filter's saturation response runs)."""


@dataclass(frozen=True)
class JointView:
    """The elbow constraint's state (:class:`agof_viz.joints.JointTracker`) at the newest forearm sample."""

    joint: str
    """'1d', '2d' (the elbow) or '3d'."""
    acquired: bool
    """The relative orientation filter has taken over from the heading search."""
    converged: bool
    sigma_deg: float
    """The relative heading's standard deviation (°): the certainty."""
    correction_deg: float
    """How far the constraint turns the forearm sensor's own estimate about the vertical (°)."""
    levers_found: bool
    axes_found: bool
    magnetometers: bool
    """Both sensors use their magnetometers; False: the arm's absolute heading drifts slowly."""
    quat: FloatArray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    """The forearm sensor's orientation through the constraint (→ the upper-arm sensor's earth frame)."""
    calibration_ready: bool = False
    """The limb calibration has been derived with the constraint once it took over and, without
    magnetometers, with the facing from the elbow's flexion axis (before, 6D angles are not right yet)."""
    sensor_lost: str = ""
    """The name of a sensor the constraint has no data from ('' when both send): then it is not
    ``converged`` (its state is as when the data stopped; it re-checks when the data comes back)."""


@dataclass(frozen=True)
class Frame:
    """What the 3D scene needs at one instant (built once per batch of samples; cheap to read 60×/s)."""

    seq: int
    run: int
    t: float
    arrival_wall: float
    """``time.time()`` when the newest sample reached the pipeline (for end-to-end latency)."""
    sensors: dict[int, SensorView]
    calibrated: bool
    positions: dict[str, FloatArray]
    """shoulder, elbow, wrist, hand (m, ENU, shoulder at the origin)."""
    segments: dict[str, FloatArray]
    """humerus and forearm orientations (→ ENU); before calibration the sensors' own."""
    truth_positions: dict[str, FloatArray] | None
    angles: dict[str, float]
    unreliable: dict[str, bool]
    """Per angle: not valid (any reason of ``validity``)."""
    compare_positions: dict[str, FloatArray] | None = None
    """The arm posed from the A/B comparison filter's estimates (None: no comparison or not calibrated)."""
    compare_segments: dict[str, FloatArray] | None = None
    compare_label: str = ""
    """What the comparison filter is, e.g. 'paper mode' ('' when none runs)."""
    facing: float | None = None
    """The compass bearing (°) the subject faced at the limb calibration (None before it)."""
    joint: JointView | None = None
    """The elbow constraint (None when off or before both sensors are tracked)."""
    validity: dict[str, Reason] = field(default_factory=dict)
    """Per angle, why it is not valid (``Reason.OK`` when it is): :func:`agof_viz.validity.combine`."""


class Outcome(enum.StrEnum):
    """What became of a request (``Snapshot.outcomes[topic]``, beside its sentence in ``feedback``)."""

    DONE = "done"
    """Carried out."""
    WORKING = "working"
    """Under way (an export, a comparison computed over a recording): another answer follows."""
    REFUSED = "refused"
    """Not carried out because of what was asked or the state it was asked in (a bad value, nothing to
    stop, not for this source); nothing changed."""
    FAILED = "failed"
    """Tried, and it went wrong (a file that cannot be read or written, a port that cannot be opened)."""


@dataclass(frozen=True)
class Snapshot:
    """Everything the viewer shows at one instant; immutable (arrays are copies). The 3D part is the
    :class:`Frame` of that instant (``frame``); its fields read through (``snap.angles`` is
    ``snap.frame.angles``: see :data:`FRAME_FIELDS`)."""

    frame: Frame
    history: dict[str, FloatArray]
    """Last 10 s at ≤ 100 Hz (empty with ``snapshot(history=False)``): 't', the joint angles of
    ``SERIES``, per sensor 'roll_i', 'pitch_i', 'yaw_i' (z-y′-x″), 'bias_i' (norm, °/s), 'acc_rej_i',
    'mag_rej_i'."""
    stats: SourceStats | None
    params: dict[int, AgofParams]
    """Per sensor, the parameters in force."""
    recording: str | None
    processed: int
    """Samples processed in this run."""
    messages: tuple[str, ...]
    calibration_state: str
    """'' or a human line such as 'N-pose in 2 s: stand still' or 'N-pose done'."""
    sensor_calibration_state: str = ""
    """Progress of a gyro-bias or magnetometer calibration (coverage, fit error, field), or its result."""
    calibrations: tuple[str, ...] = ()
    """Names of the sensor calibrations applied at the source edge."""
    timeline: TimelineView | None = None
    """The replayed recording's timeline (None for a live source)."""
    base_params: AgofParams = field(default_factory=AgofParams)
    """The shared parameters (what both sensors get unless one is tuned alone)."""
    applied_request: int = 0
    """Id of the last parameter request applied (the ids :meth:`Pipeline.change_params` returns)."""
    feedback: dict[str, str] = field(default_factory=dict)
    """The pipeline's answer to the last request of each topic ('source', 'filter', 'calibration',
    'sensor_calibration', 'recording', 'export', 'disturbances'), a sentence for people."""
    outcomes: dict[str, Outcome] = field(default_factory=dict)
    """What became of that request, per topic: the code programs and tests compare (the sentence may
    change)."""
    source_url: str = ""
    """What the run reads (a port, URL, recording, or two ports joined by ' + ')."""


FRAME_FIELDS = ("seq", "run", "t", "arrival_wall", "sensors", "calibrated", "positions", "segments",
                "truth_positions", "angles", "unreliable", "facing", "joint", "validity")
"""The :class:`Frame` fields a :class:`Snapshot` reads through (``run``: the run this snapshot belongs
to, a new source starts a new one)."""
for _name in FRAME_FIELDS:
    setattr(Snapshot, _name, property(operator.attrgetter(f"frame.{_name}"), doc=f"``frame.{_name}``."))


class History:
    """The plots' last 10 s at ≤ 100 Hz of sample time: per sensor one row of the filter's state and of what
    its tests tested (the kernel's own numbers), and the raw sample; turned into degrees and joint angles
    only when copied (4 times a second, in one vectorised call, not 100 times)."""

    COLUMNS = ("qw", "qx", "qy", "qz", "bx", "by", "bz", "acc_rej", "mag_rej", "rest", "init", "gyr_sat",
               "acc_error",
               "eps_acc", "mag_error", "eps_mag", "dip", "dip_ref", "eps_dip",
               "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz")

    def __init__(self) -> None:
        n = int(HISTORY_SECONDS * HISTORY_RATE)
        self.t: collections.deque[float] = collections.deque(maxlen=n)
        self.joint: collections.deque[tuple[float, ...]] = collections.deque(maxlen=n)
        """Per row: the forearm orientation the elbow constraint gives (4), its σ and correction (rad)."""
        self.sensors: dict[int, collections.deque[tuple[float, ...]]] = {}
        self._n = n
        self.last_t = -math.inf

    def due(self, t: float) -> bool:
        return t - self.last_t >= 1.0 / HISTORY_RATE

    def add(self, t: float, filters: Mapping[int, Agof], latest: Mapping[int, MargSample],
            joint: tuple[float, ...] | None = None) -> None:
        self.last_t = t
        self.t.append(t)
        self.joint.append(joint if joint is not None else (math.nan,) * 6)
        nan3 = (math.nan,) * 3
        for sid, f in filters.items():
            rows = self.sensors.get(sid)
            if rows is None:
                rows = self.sensors[sid] = collections.deque(maxlen=self._n)
            s = latest.get(sid)
            p = f.params
            rows.append((*f.quat.tolist(), *f.bias.tolist(), float(f.acc_rejected), float(f.mag_rejected),
                         float(f.at_rest), float(not f.initialised), float(f.gyr_saturated), f.acc_error,
                         p.eps_acc, f.mag_error,
                         f.mag_threshold, f.dip, f.dip_ref, math.nan if p.eps_dip is None else p.eps_dip,
                         *(s.gyr if s is not None else nan3), *(s.acc if s is not None else nan3),
                         *(s.mag if s is not None and s.mag is not None else nan3)))

    def copy(self, calibration: LimbCalibration | None) -> dict[str, FloatArray]:
        """The keys of ``Snapshot.history``; joint angles where the limb was calibrated (NaN before the
        calibration's ``calibrated_at`` and where unreliable)."""
        t = np.array(self.t)
        out: dict[str, FloatArray] = {"t": t}
        n = t.size
        quats: dict[int, FloatArray] = {}
        for sid, rows in self.sensors.items():
            a = np.full((n, len(self.COLUMNS)), math.nan)
            m = min(n, len(rows))  # a sensor that appeared later: NaN before it
            if m:
                a[n - m:] = np.array(rows)[-m:]
            c = {name: a[:, k] for k, name in enumerate(self.COLUMNS)}
            quats[sid] = a[:, 0:4]
            out.update(sensor_series(sid, a[:, 0:4], a[:, 4:7], c))
        j = np.full((n, 6), math.nan)
        m = min(n, len(self.joint))
        if m:
            j[n - m:] = np.array(self.joint)[-m:]
        out["joint_sigma"], out["joint_correction"] = np.degrees(j[:, 4]), np.degrees(j[:, 5])
        if FORE in quats:  # the arm is posed with the constraint's forearm where it has one
            quats[FORE] = np.where(np.isfinite(j[:, :1]), j[:, :4], quats[FORE])
        for name in SERIES:
            out[name] = np.full(n, math.nan)
        if calibration is None or UPPER not in quats or FORE not in quats:
            return out
        ok = (t >= calibration.calibrated_at) & np.isfinite(quats[UPPER][:, 0]) \
            & np.isfinite(quats[FORE][:, 0])
        if ok.any():
            pose = calibration.pose(quats[UPPER][ok], quats[FORE][ok])
            for name in SERIES:
                out[name][ok] = np.where(pose.unreliable.get(name, np.zeros(int(ok.sum()), bool)), math.nan,
                                         pose.angles[name])
        return out


def sensor_series(sid: int, quat: FloatArray, bias: FloatArray,
                  c: Mapping[str, FloatArray]) -> dict[str, FloatArray]:
    """One sensor's plot series (``Snapshot.history`` keys ending in ``_<sid>``), in display units."""
    out: dict[str, FloatArray] = {}
    ypr = np.degrees(qt.to_euler_zyx(quat))
    out[f"yaw_{sid}"], out[f"pitch_{sid}"], out[f"roll_{sid}"] = ypr[:, 0], ypr[:, 1], ypr[:, 2]
    out[f"bias_{sid}"] = np.degrees(np.linalg.norm(bias, axis=1))
    for k, axis in enumerate("xyz"):
        out[f"bias_{axis}_{sid}"] = np.degrees(bias[:, k])
    for key in ("acc_rej", "mag_rej", "rest", "init", "gyr_sat", "acc_error", "eps_acc", "mag_error",
                "eps_mag"):
        if key in c:
            out[f"{key}_{sid}"] = c[key]
    if "dip" in c:
        dip, ref, eps = (np.degrees(c[k]) for k in ("dip", "dip_ref", "eps_dip"))
        out[f"dip_{sid}"], out[f"dip_ref_{sid}"] = dip, ref
        out[f"dip_lo_{sid}"], out[f"dip_hi_{sid}"] = ref - eps, ref + eps
    for prefix, cols, scale in (("gyr", "gx gy gz", 180.0 / math.pi), ("acc", "ax ay az", 1.0),
                                ("mag", "mx my mz", 1.0)):
        for axis, col in zip("xyz", cols.split(), strict=True):
            if col in c:
                out[f"{prefix}_{axis}_{sid}"] = c[col] * scale
    return out


def uncalibrated_arm(limb: UpperLimb, q0: FloatArray, q1: FloatArray) -> tuple[dict[str, FloatArray],
                                                                                dict[str, FloatArray]]:
    """Before calibration the arm hangs from the sensors' own orientations (−Y down each segment)."""
    y = np.array([0.0, 1.0, 0.0])
    elbow = -limb.upper_arm_length * qt.rotate(q0, y)
    wrist = elbow - limb.forearm_length * qt.rotate(q1, y)
    pos = {"shoulder": np.zeros(3), "elbow": elbow, "wrist": wrist,
           "hand": wrist - limb.hand_length * qt.rotate(q1, y)}
    return pos, {"humerus": q0, "forearm": q1}


def pose_row(pose: LimbPose, i: int) -> tuple[dict[str, float], dict[str, bool], dict[str, FloatArray],
                                               dict[str, FloatArray]]:
    return ({k: float(v[i]) for k, v in pose.angles.items()},
            {k: bool(v[i]) for k, v in pose.unreliable.items()},
            {k: v[i].copy() for k, v in pose.positions.items()},
            {"humerus": pose.humerus[i].copy(), "forearm": pose.forearm[i].copy()})
