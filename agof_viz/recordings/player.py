"""Replay with a timeline: a whole recording in memory, viewed at any time.

A live replay streams samples through the filters once; a timeline needs the estimate at *every* instant,
and a slider that moves must change all of them. So the player takes the recording through the offline
path (:mod:`agof_viz.offline`): a session shows the estimates it recorded, a recording without them is
filtered with the batch kernel (the same kernel the live path uses, so the numbers are the live ones),
and the limb's angles and positions are derived for every row of one timeline. When a slider moves, the
whole recording is re-filtered (an explicit request) and everything is rebuilt. Where the recording
carries ground truth (the simulator, BROAD), it also scores the current estimates against it, beside the
paper mode's score.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agof_viz import offline
from agof_viz import quaternion as qt
from agof_viz.filters.agof import AgofParams
from agof_viz.joints import Joint
from agof_viz.limb import LimbPose, SegmentCalibration, UpperLimb
from agof_viz.recordings.raw import Recording

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

__all__ = ["PAPER_TABLE_I", "SPEEDS", "SessionPlayer", "TimelineView", "Track"]

SPEEDS = (0.1, 0.25, 0.5, 1.0, 2.0, 4.0, 10.0)
# The paper's own RMS errors (Table I, AGOF): 0.23–0.95° over its static and dynamic tests.
PAPER_TABLE_I = (0.23, 0.95)


@dataclass
class Track:
    """One sensor's raw samples as arrays, and the current estimates for them (row for row)."""

    sensor: int
    name: str
    t: FloatArray
    gyr: FloatArray
    acc: FloatArray
    mag: FloatArray
    """(N, 3); a NaN row means no magnetometer reading on that sample."""
    truth: FloatArray | None
    """(N, 4) reference orientation (NaN rows where none), or None without ground truth."""
    scored: BoolArray | None
    """Samples the error is scored on (BROAD: its ``movement`` flag); None: every initialised one."""
    estimates: offline.SensorEstimates

    @property
    def quat(self) -> FloatArray:
        """(N, 4) sensor → ENU."""
        return self.estimates.quat

    @property
    def bias(self) -> FloatArray:
        return self.estimates.bias

    @property
    def acc_rejected(self) -> BoolArray:
        return self.estimates.acc_rejected

    @property
    def mag_rejected(self) -> BoolArray:
        return self.estimates.mag_rejected

    @property
    def initialised(self) -> BoolArray:
        return self.estimates.initialised

    def index(self, t: float) -> int:
        """The last sample at or before ``t`` (the first one before the start)."""
        return max(0, int(np.searchsorted(self.t, t, side="right")) - 1)

    def rmse(self, quat: FloatArray, initialised: BoolArray) -> float | None:
        """RMS angle (degrees) between ``quat`` and the truth on the scored, initialised samples."""
        if self.truth is None:
            return None
        ok = initialised & np.all(np.isfinite(self.truth), axis=1)
        if self.scored is not None:
            ok &= self.scored
        if not ok.any():
            return None
        err = qt.angle_between(quat[ok], self.truth[ok])
        return float(np.degrees(np.sqrt(np.mean(err**2))))


@dataclass(frozen=True)
class TimelineView:
    """What the timeline controls show."""

    path: str
    t: float
    """Current time from the recording's start (s)."""
    duration: float
    playing: bool
    speed: float
    rmse: dict[int, float]
    """Per sensor, RMSE (degrees) of the current estimates against the recording's truth."""
    paper_rmse: dict[int, float]
    """The same for the paper mode (the printed algorithm) on this recording."""
    refilter_seconds: float
    """How long the last re-filter of the whole recording took."""


def _track(trial: offline.Trial, est: offline.SensorEstimates) -> Track:
    sid = est.sensor
    a = trial.raw.get(sid)
    if a is None:  # estimates without raw samples: nothing to re-filter or score
        nan = np.full((est.t.size, 3), math.nan)
        return Track(sid, trial.names.get(sid, f"sensor {sid}"), est.t, nan, nan, nan, None, None, est)
    return Track(sid, trial.names.get(sid, f"sensor {sid}"), a.t, a.gyr, a.acc, a.mag, a.truth,
                 trial.scored.get(sid), est)


class SessionPlayer:
    """A recording on a timeline: ``refilter`` with new parameters, ``seek``/``play``/``pause``,
    ``view_at`` the current time. Not thread-safe by itself: the pipeline thread owns it.

    ``params``: what a recording without recorded estimates is filtered with (default: the recommended
    mode); ``limb`` and ``facing``: the arm and heading for a recording that does not record its own;
    ``joint``: the elbow constraint (None: each sensor alone)."""

    def __init__(self, path: str | Path | Recording, params: AgofParams | None = None,
                 limb: UpperLimb | None = None, facing: float = 0.0, joint: Joint | None = "2d") -> None:
        start = time.perf_counter()
        self.trial = offline.load(path)
        self.path = self.trial.path
        self._limb_in = limb
        self.facing = facing
        self.joint = joint
        """The elbow constraint the arm rests on, as live (:func:`agof_viz.offline.track_joint`)."""
        estimates = offline.estimate(self.trial, params)
        self.params: dict[int, AgofParams] = {sid: e.params or params or AgofParams()
                                              for sid, e in estimates.items()}
        self.tracks = {sid: _track(self.trial, e) for sid, e in estimates.items()}
        self.t0 = min(float(tr.t[0]) for tr in self.tracks.values())
        self.duration = max(float(tr.t[-1]) for tr in self.tracks.values()) - self.t0
        self.position = 0.0
        self.playing = False
        self.speed = 1.0
        self.notes: list[str] = []
        self.rmse: dict[int, float] = {}
        self.paper_rmse = self._score(AgofParams.paper())
        self.compare_mode: str | None = None
        """The A/B comparison shown beside the estimates (a mode of ``agof_viz.filters.streaming.PEERS``)."""
        self.compare: dict[int, offline.SensorEstimates] = {}
        """Its estimates over the whole recording, row for row with the tracks (``offline.estimate_peer``);
        they do not depend on the sliders, so a re-filter keeps them."""
        self._rebuild()
        self._note(f"replay: estimates {offline.describe(estimates)}")
        self.refilter_seconds = time.perf_counter() - start

    def _score(self, params: AgofParams) -> dict[int, float]:
        out = {}
        for sid, tr in self.tracks.items():
            if tr.truth is None or sid not in self.trial.raw:
                continue
            r = offline.filter_sensor(sid, self.trial.raw[sid], params)
            score = tr.rmse(r.quat, r.initialised)
            if score is not None:
                out[sid] = score
        return out

    # --- filtering ------------------------------------------------------------------------------------
    def refilter(self, params: AgofParams | None = None, sensor: int | None = None) -> float:
        """Re-filter the whole recording with new parameters (for one sensor or all; without ``params``,
        with the current ones) and rebuild the limb; returns the seconds it took."""
        start = time.perf_counter()
        targets = [s for s in ([sensor] if sensor is not None else list(self.tracks)) if s in self.tracks]
        if params is not None:
            for sid in targets:
                self.params[sid] = params
        fresh = offline.estimate(self.trial, {sid: self.params[sid] for sid in targets}, refilter=True,
                                 sensors=targets)
        for sid, e in fresh.items():
            self.tracks[sid].estimates = e
        self._rebuild()
        self.refilter_seconds = time.perf_counter() - start
        return self.refilter_seconds

    def set_joint(self, joint: Joint | None) -> None:
        """Rest the arm on this elbow constraint (None: each sensor alone) over the whole recording."""
        self.joint = joint
        self._rebuild()

    def _rebuild(self) -> None:
        """The offline path from the current estimates on: one timeline, the N-pose (the recorded one,
        else its window, else the first still second), angles and positions on every row."""
        for sid, tr in self.tracks.items():
            score = tr.rmse(tr.quat, tr.initialised)
            if score is not None:
                self.rmse[sid] = score
        self.offline = offline.assemble(self.trial, {sid: tr.estimates for sid, tr in self.tracks.items()},
                                        limb=self._limb_in, facing=self.facing, joint=self.joint)
        self.limb = self.offline.limb
        for note in self.offline.notes:
            self._note(f"replay: {note}")

    @property
    def pose(self) -> LimbPose | None:
        """The arm on every row of :attr:`pose_t` (None without two sensors or a calibration)."""
        return self.offline.pose

    @property
    def pose_t(self) -> FloatArray:
        return self.offline.aligned.t if self.offline.pose is not None else np.empty(0)

    @property
    def estimates(self) -> Mapping[int, offline.SensorEstimates]:
        return {sid: tr.estimates for sid, tr in self.tracks.items()}

    def _note(self, text: str) -> None:
        if text not in self.notes:
            self.notes.append(text)

    @property
    def calibration(self) -> SegmentCalibration | None:
        return self.limb.calibration if self.pose is not None else None

    def set_compare(self, mode: str | None,
                    estimates: Mapping[int, offline.SensorEstimates] | None = None) -> None:
        """Show ``mode``'s ``estimates`` (``offline.estimate_peer`` over this recording) beside the current
        ones; ``None`` for none. Computed apart, since a peer in Python may take seconds on a long one."""
        self.compare_mode = None if mode is None or estimates is None else mode
        self.compare = dict(estimates) if self.compare_mode is not None else {}

    def compare_at(self, sensor: int) -> FloatArray | None:
        """The comparison's orientation of ``sensor`` at the playhead (None: none, or not initialised)."""
        e, tr = self.compare.get(sensor), self.tracks.get(sensor)
        if e is None or tr is None or e.t.size != tr.t.size:
            return None
        i = tr.index(self.t)
        return e.quat[i].copy() if e.initialised[i] and np.all(np.isfinite(e.quat[i])) else None

    # --- timeline ---------------------------------------------------------------------------------------
    def seek(self, position: float) -> None:
        """Jump to ``position`` seconds from the start (clamped to the recording)."""
        self.position = min(max(float(position), 0.0), self.duration)

    def play(self, playing: bool = True) -> None:
        if playing and self.position >= self.duration:
            self.position = 0.0
        self.playing = playing

    def set_speed(self, speed: float) -> None:
        if not (isinstance(speed, (int, float)) and 0.0 < speed <= 100.0):
            raise ValueError(f"speed must be in (0, 100], got {speed!r}")
        self.speed = float(speed)

    def advance(self, wall_seconds: float) -> None:
        """Move the playhead by ``wall_seconds`` × speed while playing; stop at the end."""
        if not self.playing:
            return
        self.position += wall_seconds * self.speed
        if self.position >= self.duration:
            self.position = self.duration
            self.playing = False

    @property
    def t(self) -> float:
        """The playhead as a recording timestamp."""
        return self.t0 + self.position

    def timeline(self) -> TimelineView:
        return TimelineView(str(self.path), self.position, self.duration, self.playing, self.speed,
                            dict(self.rmse), dict(self.paper_rmse), self.refilter_seconds)

    def limb_index(self) -> int | None:
        """The limb row at the playhead, or None before calibration / without two sensors."""
        if self.pose is None or not self.pose_t.size:
            return None
        return max(0, int(np.searchsorted(self.pose_t, self.t, side="right")) - 1)
