"""Replay with a timeline: a whole recording in memory, filtered with the batch kernel, viewed at any time.

A live replay streams samples through the filters once; a timeline needs the estimate at *every* instant,
and a slider that moves must change all of them. So the player keeps each sensor's raw samples as arrays,
runs :func:`agof_batch` over the whole recording whenever the parameters change (the same kernel the live
path uses, so the numbers are the live ones), derives the limb's angles and positions for every sample,
and answers "what did the arm look like at time t" by index. Where the recording carries ground truth
(the simulator, BROAD), it also scores the current settings against it, beside the paper mode's score.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.calibration import CalibrationError
from agof_viz.filters.agof import AgofParams, agof_batch
from agof_viz.limb import STILL_WINDOW, LimbPose, SegmentCalibration, UpperLimb, first_still_window
from agof_viz.recording import load_session
from agof_viz.sources.base import MargSample
from agof_viz.sources.files import Recording, sensor_arrays

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

UPPER, FORE = 0, 1
SPEEDS = (0.1, 0.25, 0.5, 1.0, 2.0, 4.0, 10.0)
# The paper's own RMS errors (Table I, AGOF): 0.23–0.95° over its static and dynamic tests.
PAPER_TABLE_I = (0.23, 0.95)


@dataclass
class Track:
    """One sensor's raw samples as arrays, and the current estimates for them."""

    sensor: int
    name: str
    t: FloatArray
    gyr: FloatArray
    acc: FloatArray
    mag: FloatArray
    """(N, 3); a NaN row means no magnetometer reading on that sample."""
    truth: FloatArray | None
    """(N, 4) reference orientation (NaN rows where none), or None without ground truth."""
    scored: BoolArray | None = None
    """Samples the error is scored on (BROAD: its ``movement`` flag); None: every initialised one."""
    quat: FloatArray = field(default_factory=lambda: np.empty((0, 4)))
    bias: FloatArray = field(default_factory=lambda: np.empty((0, 3)))
    acc_rejected: BoolArray = field(default_factory=lambda: np.empty(0, bool))
    mag_rejected: BoolArray = field(default_factory=lambda: np.empty(0, bool))
    initialised: BoolArray = field(default_factory=lambda: np.empty(0, bool))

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
    """Per sensor, RMSE (degrees) of the current settings against the recording's truth."""
    paper_rmse: dict[int, float]
    """The same for the paper mode (the printed algorithm) on this recording."""
    refilter_seconds: float
    """How long the last re-filter of the whole recording took."""


def _tracks(samples: list[MargSample], names: dict[int, str]) -> dict[int, Track]:
    return {sid: Track(sid, names.get(sid, f"sensor {sid}"), a.t, a.gyr, a.acc, a.mag, a.truth)
            for sid, a in sensor_arrays(samples).items()}


class SessionPlayer:
    """A recording on a timeline: ``refilter`` with new parameters, ``seek``/``play``/``pause``,
    ``view_at`` the current time. Not thread-safe by itself: the pipeline thread owns it."""

    def __init__(self, path: str | Path | Recording, params: AgofParams | None = None,
                 limb: UpperLimb | None = None, facing: float = 0.0) -> None:
        self.limb = limb or UpperLimb()
        self.facing = facing
        self._calibrated_at: float | None = None  # when the recorded session's limb was calibrated
        if isinstance(path, Recording):  # samples already in memory (tests, benchmarks)
            self.path = Path(path.metadata.get("path", "recording"))
            samples, names = path.samples, {}
        else:
            self.path = Path(path)
            session = load_session(self.path)
            samples, names = session.samples, session.sensors
            if len(session.angles):
                self._calibrated_at = float(session.angles.t[0])
            if session.limb is not None:  # the recorded subject's arm, and where they faced
                recorded = session.limb
                self.limb = UpperLimb(recorded.side, recorded.upper_arm_length, recorded.forearm_length,
                                      recorded.hand_length)
                if recorded.calibration is not None:
                    forward = qt.rotate(recorded.calibration.body, [1.0, 0.0, 0.0])
                    self.facing = math.degrees(math.atan2(float(forward[0]), float(forward[1]))) % 360.0
        if not samples:
            raise ValueError(f"{self.path}: no samples")
        self.tracks = _tracks(samples, names)
        if self.path.suffix.lower() in (".mat", ".hdf5", ".h5"):
            self._broad_movement()
        self.t0 = min(float(tr.t[0]) for tr in self.tracks.values())
        self.duration = max(float(tr.t[-1]) for tr in self.tracks.values()) - self.t0
        self.position = 0.0
        self.playing = False
        self.speed = 1.0
        self.params: dict[int, AgofParams] = {sid: params or AgofParams() for sid in self.tracks}
        self.pose: LimbPose | None = None
        self.pose_t = np.empty(0)
        self.notes: list[str] = []
        self.refilter_seconds = 0.0
        self.rmse: dict[int, float] = {}
        self.paper_rmse = self._score(AgofParams.paper())
        self.refilter()

    def _broad_movement(self) -> None:
        from agof_viz.bench.accuracy import load_trial

        try:
            movement = load_trial(self.path)["movement"]
        except (KeyError, OSError, ValueError):
            return
        track = self.tracks[0]
        if movement.shape[0] == track.t.shape[0]:
            track.scored = movement

    def _score(self, params: AgofParams) -> dict[int, float]:
        out = {}
        for sid, tr in self.tracks.items():
            if tr.truth is None:
                continue
            r = agof_batch(tr.t, tr.gyr, tr.acc, tr.mag, params)
            score = tr.rmse(r.quat, r.initialised)
            if score is not None:
                out[sid] = score
        return out

    # --- filtering ------------------------------------------------------------------------------------
    def refilter(self, params: AgofParams | None = None, sensor: int | None = None) -> float:
        """Run the filter over the whole recording with new parameters (for one sensor or all) and rebuild
        the limb; returns the seconds it took."""
        start = time.perf_counter()
        if params is not None:
            for sid in ([sensor] if sensor is not None else list(self.tracks)):
                if sid in self.tracks:
                    self.params[sid] = params
        for sid, tr in self.tracks.items():
            if params is not None and sensor is not None and sid != sensor and tr.quat.shape[0]:
                continue
            r = agof_batch(tr.t, tr.gyr, tr.acc, tr.mag, self.params[sid])
            tr.quat, tr.bias, tr.initialised = r.quat, r.bias, r.initialised
            tr.acc_rejected, tr.mag_rejected = r.acc_rejected, r.mag_rejected
            score = tr.rmse(tr.quat, tr.initialised)
            if score is not None:
                self.rmse[sid] = score
        self._rebuild_limb()
        self.refilter_seconds = time.perf_counter() - start
        return self.refilter_seconds

    def _rebuild_limb(self) -> None:
        """Calibrate the limb on the re-filtered estimates (the recorded N-pose window, else the first
        still second) and compute angles and positions on the forearm sensor's timeline."""
        self.pose, self.pose_t = None, np.empty(0)
        up, fore = self.tracks.get(UPPER), self.tracks.get(FORE)
        if up is None or fore is None:
            return
        idx_up = np.clip(np.searchsorted(up.t, fore.t, side="right") - 1, 0, up.t.size - 1)
        q_up, q_fore = up.quat[idx_up], fore.quat
        ready = up.initialised[idx_up] & fore.initialised
        window = self._calibration_window(fore.t, ready, up.gyr[idx_up], fore.gyr)
        if window is None:
            self._note("replay: no still second with both sensors ready, so the arm is not calibrated")
            return
        try:
            self.limb.calibrate_static(q_up[window], q_fore[window], facing=self.facing)
        except CalibrationError as exc:
            self._note(f"replay: calibration failed: {exc}")
            return
        self.pose = self.limb.pose(q_up, q_fore)
        self.pose_t = fore.t

    def _calibration_window(self, t: FloatArray, ready: BoolArray, g_up: FloatArray,
                            g_fore: FloatArray) -> npt.NDArray[np.intp] | None:
        if self._calibrated_at is not None:
            sel = np.flatnonzero(ready & (t > self._calibrated_at - STILL_WINDOW)
                                 & (t <= self._calibrated_at))
            if sel.size:
                return sel
        sel = first_still_window(t, ready, g_up, g_fore)
        if sel is not None and self._calibrated_at is None:
            self._note(f"replay: the arm is calibrated as an N-pose at {t[sel[0]] - self.t0:.1f} s "
                       "(the first still second)")
        return sel

    def _note(self, text: str) -> None:
        if text not in self.notes:
            self.notes.append(text)

    @property
    def calibration(self) -> SegmentCalibration | None:
        return self.limb.calibration if self.pose is not None else None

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
