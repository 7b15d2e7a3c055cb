"""The session being recorded from the live run: the glue between the pipeline's samples and a
:class:`~agof_viz.recordings.writer.SessionWriter`.

Why apart: a recording has its own life (a time base from its first sample, an optional length in
sample time, the parameters in force written with the first sample, a full disk that stops it without
stopping the tracking), and the pipeline thread should only say "this sample, this estimate, these
angles". Every method is called by the pipeline thread alone.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agof_viz.calibration import SensorCalibration
from agof_viz.core import MargSample
from agof_viz.filters.agof import AgofParams
from agof_viz.limb import LimbCalibration, LimbPose, UpperLimb
from agof_viz.recordings.format import session_paths
from agof_viz.recordings.writer import RecordingInfo, SessionWriter, create_session
from agof_viz.validity import ReasonArray, combine

FloatArray = npt.NDArray[np.float64]
RowState = tuple[bool, tuple[bool, bool] | None, bool]
"""What an angle row's validity depends on besides the pose (:func:`agof_viz.validity.combine`): the
upper-arm sensor lost, the elbow constraint's (acquired, converged) or None when off, and the limb
calibration ready."""
ALL_VALID: RowState = (False, None, True)


class LiveRecorder:
    """At most one session at a time; ``say`` shows a line among the GUI's messages."""

    def __init__(self, say: Callable[[str], None]) -> None:
        self._say = say
        self.writer: SessionWriter | None = None
        self.last: SessionWriter | None = None
        """The session recorded before (what Export uses once a recording has stopped)."""
        self.t_start: float | None = None
        """Sample time of the session's first sample (None before it)."""
        self._seconds: float | None = None
        self._limb: UpperLimb | None = None
        """The arm as last written to the sidecar (a value the pipeline never changes afterwards)."""
        self._arm: list[tuple[float, FloatArray, FloatArray, RowState, LimbCalibration]] = []  # not posed yet
    def sensors(self) -> dict[int, str]:
        """The sensors the session in progress names (none without one)."""
        return dict(self.writer.sensors) if self.writer is not None else {}

    @property
    def active(self) -> bool:
        return self.writer is not None

    @property
    def started(self) -> bool:
        """A session is open and has its first sample (angles and parameter changes go in from now on)."""
        return self.writer is not None and self.t_start is not None

    def start(self, path: Path, *, source: str, sensors: Mapping[int, str],
              calibrations: Mapping[str, SensorCalibration], limb: UpperLimb,
              seconds: float | None = None, next_free: bool = True) -> str:
        """Open a new session (stopping one in progress), never over another: under the next free name
        (``NAME-2``, …) with ``next_free``, else refused; returns the line to show (it names the file)."""
        self.stop(sensors=sensors, calibrations=calibrations, limb=limb)
        try:
            self.writer = create_session(path, next_free=next_free, source=source, sensors=sensors,
                                         calibrations=calibrations, limb=limb)
        except Exception as exc:  # OSError mostly; the recorder never stops tracking
            self.writer = None
            return f"cannot record: {exc}"
        self.t_start, self._seconds, self._limb, self._arm = None, seconds, limb, []
        wanted = session_paths(path).raw
        if self.writer.path != wanted:
            return (f"recording to {self.writer.path.name} ({wanted.name} exists: a recording never "
                    "overwrites another)")
        return f"recording to {self.writer.path.name}"

    def sample(self, s: MargSample, quat: FloatArray, bias: FloatArray, acc_rejected: bool,
               mag_rejected: bool, params: Callable[[], tuple[AgofParams, dict[int, AgofParams]]],
               names: Callable[[], dict[int, str]]) -> None:
        """The raw sample and the filter's estimate after it; the parameters in force with the first."""
        w = self.writer
        if w is None:
            return
        try:
            if self.t_start is None:
                self.t_start = s.t
                base, per_sensor = params()
                w.write_params(s.t, None, base)
                for sid, p in sorted(per_sensor.items()):
                    if p != base:
                        w.write_params(s.t, sid, p)
            elif s.t < self.t_start:
                return  # another board's sample from before the session's first: not part of it (t ≥ 0)
            elif self._seconds is not None and s.t - self.t_start > self._seconds:
                self.stop(sensors=names(), limb=self._limb)
                return
            if s.sensor not in w.sensor_ids:  # a new sensor: name it in the sidecar
                w.update_sidecar(sensors={**w.sensors, **names()})
            w.write_sample(s)
            w.write_estimate(s.sensor, s.t, quat, bias, acc_rejected, mag_rejected)
        except Exception as exc:
            self.failed(exc)

    def arm(self, t: float, q_upper: FloatArray, q_forearm: FloatArray, calibration: LimbCalibration,
            state: RowState = ALL_VALID) -> None:
        """An arm sample (the sensors' orientations after a forearm sample, the limb calibration in force
        then, and what its angles' validity depends on then) for an angle row; posed in one call per batch
        and calibration (:meth:`pose_arm`), not one call per sample."""
        if self.started and t >= self.t_start:  # type: ignore[operator]
            self._arm.append((t, q_upper, q_forearm, state, calibration))

    def pose_arm(self) -> None:
        """Write the angle rows of the arm samples gathered so far, each posed with its own calibration."""
        rows, self._arm = self._arm, []
        start = 0
        for end in range(1, len(rows) + 1):
            if end == len(rows) or rows[end][4] is not rows[start][4]:
                self._pose_rows(rows[start:end])
                start = end

    def _pose_rows(self, rows: list[tuple[float, FloatArray, FloatArray, RowState, LimbCalibration]]) -> None:
        """Angle rows of arm samples that share one calibration."""
        pose = rows[0][4].pose(np.array([r[1] for r in rows]), np.array([r[2] for r in rows]))
        joints = [r[3][1] for r in rows]  # (acquired, converged) per row; None: the constraint was off
        joint = None if all(j is None for j in joints) else tuple(
            np.array([j is None or j[k] for j in joints]) for k in (0, 1))
        valid = combine(pose.angles, len(rows), gimbal=pose.unreliable,
                        upper_lost=np.array([r[3][0] for r in rows]), joint=joint,  # type: ignore[arg-type]
                        calibration_ready=np.array([r[3][2] for r in rows]))
        self.angles(np.array([r[0] for r in rows]), pose, valid)

    def angles(self, t: FloatArray, pose: LimbPose, valid: dict[str, ReasonArray] | None = None) -> None:
        """One angle row per arm sample (``t`` and every row of ``pose``), with each angle's validity."""
        w = self.writer
        if w is None or self.t_start is None:
            return
        try:
            for i in range(t.size):
                w.write_angles(float(t[i]), {k: float(v[i]) for k, v in pose.angles.items()},
                               {k: bool(v[i]) for k, v in pose.unreliable.items()},
                               {k: v[i] for k, v in pose.positions.items()},
                               {"humerus": pose.humerus[i], "forearm": pose.forearm[i]},
                               None if valid is None else {k: v[i] for k, v in valid.items()})
        except Exception as exc:
            self.failed(exc)

    def params_changed(self, t: float, sensor: int | None, params: AgofParams) -> None:
        """A parameter change at sample time ``t`` (before the first sample it goes in with it)."""
        if not self.started:
            return
        try:
            self.writer.write_params(t, sensor, params)  # type: ignore[union-attr]
        except Exception as exc:
            self.failed(exc)

    def sidecar(self, **fields: object) -> None:
        if isinstance(fields.get("limb"), UpperLimb):
            self._limb = fields["limb"]  # type: ignore[assignment]
        if self.writer is None:
            return
        try:
            self.writer.update_sidecar(**fields)  # type: ignore[arg-type]
        except Exception as exc:
            self.failed(exc)

    def failed(self, exc: Exception) -> None:
        """A full disk (or any recorder error) stops the recording, never the tracking; what reached the
        disk stays loadable."""
        w, self.writer, self._arm = self.writer, None, []
        if w is not None:
            self.last = w
        text = str(exc) if isinstance(exc, OSError) else f"{type(exc).__name__}: {exc}"
        self._say(f"recording stopped: {text}")
        if w is not None:
            try:
                w.close(error=text)
            except Exception:
                pass  # best effort: the disk is known to fail
            self._say(f"kept what was written: {w.path.name} ({sum(w.info().samples.values())} samples)")

    def stop(self, reason: str = "", **sidecar: object) -> bool:
        """Close the session in progress (False when there was none), with its last angle rows."""
        if self.writer is None:
            return False
        self.pose_arm()
        w, self.writer = self.writer, None
        if w is None:  # the last rows failed to write: failed() closed it
            return True
        self.last = w
        try:
            w.close(**sidecar)  # type: ignore[arg-type]
            self._say(f"recording saved: {w.path.name} ({sum(w.info().samples.values())} samples)"
                      + (f" — {reason}" if reason else ""))
        except Exception as exc:
            self._say(f"recording closed with an error: {exc}")
        return True

    def info(self) -> RecordingInfo | None:
        w = self.writer or self.last
        return None if w is None else w.info()
