"""What readers of the pipeline get: immutable frames and snapshots, and the plots' history.

Why apart from the thread: these are the pipeline's *outputs* — values built by the pipeline thread (or
from a replay's arrays at the playhead) and never changed afterwards, so the viewer can read them from
any thread without a lock.
"""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.core import FORE, UPPER
from agof_viz.filters.agof import Agof, AgofParams
from agof_viz.limb import LimbPose, UpperLimb
from agof_viz.player import SessionPlayer, TimelineView
from agof_viz.sources.source import SourceStats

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


@dataclass(frozen=True)
class Snapshot:
    """Everything the viewer shows at one instant; immutable (arrays are copies)."""

    seq: int
    t: float
    arrival_wall: float
    sensors: dict[int, SensorView]
    calibrated: bool
    angles: dict[str, float]
    unreliable: dict[str, bool]
    positions: dict[str, FloatArray]
    segments: dict[str, FloatArray]
    truth_positions: dict[str, FloatArray] | None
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
    run: int = 0
    """The run this snapshot belongs to (a new source starts a new one)."""
    base_params: AgofParams = field(default_factory=AgofParams)
    """The shared parameters (what both sensors get unless one is tuned alone)."""
    applied_request: int = 0
    """Id of the last parameter request applied (the ids :meth:`Pipeline.change_params` returns)."""
    feedback: dict[str, str] = field(default_factory=dict)
    """The pipeline's answer to the last request of each topic ('source', 'filter', 'calibration',
    'recording', 'export')."""
    source_url: str = ""
    """What the run reads (a port, URL, recording, or two ports joined by ' + ')."""


class History:
    """The plots' last 10 s at ≤ 100 Hz of sample time: per sensor the raw state, turned into degrees and
    joint angles only when copied (4 times a second, in one vectorised call, not 100 times)."""

    def __init__(self) -> None:
        n = int(HISTORY_SECONDS * HISTORY_RATE)
        self.t: collections.deque[float] = collections.deque(maxlen=n)
        self.sensors: dict[int, dict[str, collections.deque[object]]] = {}
        self._n = n
        self.last_t = -math.inf

    def due(self, t: float) -> bool:
        return t - self.last_t >= 1.0 / HISTORY_RATE

    def add(self, t: float, filters: Mapping[int, Agof]) -> None:
        self.last_t = t
        self.t.append(t)
        for sid, f in filters.items():
            d = self.sensors.get(sid)
            if d is None:
                d = self.sensors[sid] = {k: collections.deque(maxlen=self._n)
                                         for k in ("quat", "bias", "acc", "mag")}
            d["quat"].append(f.quat)
            d["bias"].append(math.degrees(float(np.linalg.norm(f.bias))))
            d["acc"].append(float(f.acc_rejected))
            d["mag"].append(float(f.mag_rejected))

    def copy(self, limb: UpperLimb, calibrated_at: float | None) -> dict[str, FloatArray]:
        """The keys of ``Snapshot.history``; joint angles where the limb was calibrated (NaN before
        ``calibrated_at`` and where unreliable)."""
        t = np.array(self.t)
        out: dict[str, FloatArray] = {"t": t}
        n = t.size
        quats: dict[int, FloatArray] = {}
        for sid, d in self.sensors.items():
            q = np.full((n, 4), math.nan)
            m = min(n, len(d["quat"]))  # a sensor that appeared later: NaN before it
            if m:
                q[n - m:] = np.array(d["quat"])[-m:]
            quats[sid] = q
            ypr = np.degrees(qt.to_euler_zyx(q))
            out[f"yaw_{sid}"], out[f"pitch_{sid}"], out[f"roll_{sid}"] = ypr[:, 0], ypr[:, 1], ypr[:, 2]
            for key, name in (("bias", "bias"), ("acc", "acc_rej"), ("mag", "mag_rej")):
                col = np.full(n, math.nan)
                if m:
                    col[n - m:] = np.array(d[key])[-m:]
                out[f"{name}_{sid}"] = col
        for name in SERIES:
            out[name] = np.full(n, math.nan)
        if limb.calibration is None or calibrated_at is None or UPPER not in quats or FORE not in quats:
            return out
        ok = (t >= calibrated_at) & np.isfinite(quats[UPPER][:, 0]) & np.isfinite(quats[FORE][:, 0])
        if ok.any():
            pose = limb.pose(quats[UPPER][ok], quats[FORE][ok])
            for name in SERIES:
                out[name][ok] = np.where(pose.unreliable.get(name, np.zeros(int(ok.sum()), bool)), math.nan,
                                         pose.angles[name])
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


def frame_of_player(pl: SessionPlayer, seq: int, run: int) -> Frame:
    """The replayed recording at its playhead, in the same form as a live frame."""
    sensors = {}
    for sid, tr in pl.tracks.items():
        i = tr.index(pl.t)
        truth = tr.truth[i].copy() if tr.truth is not None and np.all(np.isfinite(tr.truth[i])) else None
        q = tr.quat[i].copy()
        err = (None if truth is None or not tr.initialised[i]
               else math.degrees(float(qt.angle_between(q, truth))))
        sensors[sid] = SensorView(sid, tr.name, float(tr.t[i]), q, tr.bias[i].copy(),
                                  bool(tr.acc_rejected[i]), bool(tr.mag_rejected[i]), bool(tr.initialised[i]),
                                  truth, err)
    angles: dict[str, float] = {}
    unrel: dict[str, bool] = {}
    pos: dict[str, FloatArray] = {}
    seg: dict[str, FloatArray] = {}
    truth_pos = None
    j = pl.limb_index()
    if j is not None and pl.pose is not None:
        angles, unrel, pos, seg = pose_row(pl.pose, j)
        t_up, t_fore = sensors[UPPER].truth, sensors[FORE].truth
        if t_up is not None and t_fore is not None:
            truth_pos = {k: v[0].copy() for k, v in pl.limb.pose(t_up, t_fore).positions.items()}
    elif UPPER in sensors and FORE in sensors:
        pos, seg = uncalibrated_arm(pl.limb, sensors[UPPER].quat, sensors[FORE].quat)
    return Frame(seq, run, pl.t, time.time(), sensors, pl.pose is not None, pos, seg, truth_pos, angles,
                 unrel)


def player_history(pl: SessionPlayer) -> dict[str, FloatArray]:
    """The plots' last 10 s before the playhead, at ≤ 100 Hz, with the keys of a live history."""
    out: dict[str, FloatArray] = {}
    ref = pl.tracks.get(FORE) or next(iter(pl.tracks.values()))
    end = ref.index(pl.t) + 1
    start = int(np.searchsorted(ref.t, pl.t - HISTORY_SECONDS, side="left"))
    period = float(np.median(np.diff(ref.t))) if ref.t.size > 1 else 1.0
    idx = np.arange(start, end, max(1, round(1.0 / (HISTORY_RATE * max(period, 1e-9)))))
    if not idx.size:
        return out
    t = ref.t[idx]
    out["t"] = t
    j = pl.limb_index()
    for name in SERIES:
        values = np.full(idx.size, math.nan)
        if j is not None and pl.pose is not None:
            rows = np.clip(np.searchsorted(pl.pose_t, t, side="right") - 1, 0, pl.pose_t.size - 1)
            values = np.where(pl.pose.unreliable.get(name, np.zeros(pl.pose_t.size, bool))[rows], math.nan,
                              pl.pose.angles[name][rows])
        out[name] = values
    for sid, tr in pl.tracks.items():
        rows = np.clip(np.searchsorted(tr.t, t, side="right") - 1, 0, tr.t.size - 1)
        ypr = np.degrees(qt.to_euler_zyx(tr.quat[rows]))
        out[f"yaw_{sid}"], out[f"pitch_{sid}"], out[f"roll_{sid}"] = ypr[:, 0], ypr[:, 1], ypr[:, 2]
        out[f"bias_{sid}"] = np.degrees(np.linalg.norm(tr.bias[rows], axis=1))
        out[f"acc_rej_{sid}"] = tr.acc_rejected[rows].astype(float)
        out[f"mag_rej_{sid}"] = tr.mag_rejected[rows].astype(float)
    return out
