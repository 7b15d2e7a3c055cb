"""A run: everything that begins with a source and ends with it.

Every Connect (a board, the simulator, a replay) makes a new run: the filters, the elbow constraint, the
limb calibration, the plots' history and the time base are the run's, so a new source starts them all
afresh by making a new object instead of resetting fields. What outlasts a run (the parameters, the
sensor calibrations, the recorder, the user's choices of joint, comparison and magnetometers) is in the
:class:`RunContext` every run reads.

Two kinds share one interface, :class:`Run`: a :class:`LiveRun` filters samples as they come (this
module); a :class:`~agof_viz.pipeline.timeline.TimelineRun` shows a recording on a timeline. The pipeline
asks the run, never which kind it is.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agof_viz.calibration import CalibrationError
from agof_viz.core import MargSample, sensor_name
from agof_viz.filters.agof import AgofParams
from agof_viz.filters.streaming import PEERS, StreamingFilter
from agof_viz.joints import Joint
from agof_viz.limb import LimbCalibration, UpperLimb
from agof_viz.pipeline.calibrations import CalibrationStore
from agof_viz.pipeline.jobs import SensorCalibrationJob
from agof_viz.pipeline.params import ParamStore
from agof_viz.pipeline.views import Frame, Outcome
from agof_viz.recordings.live_recorder import LiveRecorder
from agof_viz.recordings.player import TimelineView
from agof_viz.recordings.writer import RecordingInfo
from agof_viz.sources.source import SourceStats

FloatArray = npt.NDArray[np.float64]
Clock = Callable[[], float]

COMPARE_MODES: dict[str, Callable[[], StreamingFilter]] = {k: p.make for k, p in PEERS.items()}
"""Filters the A/B comparison can run beside the one being tuned (installed or not: see
:func:`agof_viz.pipeline.compare_choices`): AGOF's paper mode, vqf and Madgwick
(``agof_viz.filters.streaming``)."""
COMPARE_LABELS = {k: p.label for k, p in PEERS.items()}


@dataclass
class RunContext:
    """What every run reads from the pipeline: the settings that outlast a run (the pipeline thread writes
    them), the stores, the recorder, the clock and the lines a run says."""

    params: ParamStore
    calibrations: CalibrationStore
    recorder: LiveRecorder
    arm: UpperLimb
    """Side and lengths of the arm (calibrated per run)."""
    facing: float
    joint: Joint | None
    """The elbow constraint (None: off)."""
    compare: str | None
    """The A/B comparison filter (None: none)."""
    use_mag: bool
    stale_after: float
    clock: Clock
    lock: threading.RLock
    """The readers' lock: the pipeline thread holds it while it changes what they read."""
    joint_ready: threading.Event
    say: Callable[[str], None]
    """A line among the messages."""
    reply: Callable[[str, Outcome, str], None]
    """The answer to the last request of a topic: its outcome and its sentence."""
    changed: Callable[[], None]
    """What readers see has changed (a new ``seq``)."""


class TimeBase:
    """A run's sample time: its first sample, and the requests due at a time counted from it."""

    def __init__(self) -> None:
        self.t0: float | None = None
        self._due: list[tuple[float, int, Callable[[], None]]] = []

    def at(self, t: float, apply: Callable[[], None]) -> None:
        """Run ``apply`` just before the first sample ``t`` s or more after the run's first."""
        self._due.append((t, len(self._due), apply))
        self._due.sort(key=lambda item: item[:2])

    def sample(self, t: float) -> None:
        """A sample at ``t``: the requests due by then, in their order."""
        if self.t0 is None:
            self.t0 = t
        while self._due and t - self.t0 >= self._due[0][0]:
            self._due.pop(0)[2]()


class Run:
    """The interface of a run, with what both kinds share: the sensor calibration job, the sensors' names.
    Each method is called by the pipeline thread; the defaults are what a run does that cannot."""

    def __init__(self, ctx: RunContext, run_id: int) -> None:
        self.ctx = ctx
        self.id = run_id
        self.names: dict[int, str] = {}
        self.sensor_job: SensorCalibrationJob | None = None
        self.sensor_state = ""
        """A gyro-bias or magnetometer calibration's progress or result."""

    # --- what it is ---------------------------------------------------------------------------------
    def what(self) -> str | None:
        """What the run reads, for "disconnected from …" (None: nothing)."""
        return None

    @property
    def source(self) -> object:
        """The live source (None for a timeline)."""
        return None

    def sensor_name(self, sid: int) -> str:
        return self.names.get(sid) or sensor_name(sid)

    def sensor_names(self) -> dict[int, str]:
        return dict(self.names)

    # --- the thread's turn ---------------------------------------------------------------------------
    def step(self, elapsed: float, stop: threading.Event) -> None:
        """One turn of the pipeline thread (samples, or the playhead); ``elapsed``: s of clock since the
        last."""
        raise NotImplementedError

    def close(self) -> None:
        """The run ends."""

    # --- requests -------------------------------------------------------------------------------------
    def params_changed(self, params: AgofParams, sensor: int | None) -> None:
        """New parameters are in the store for ``sensor`` (or all)."""

    def set_joint(self, joint: Joint | None) -> None:
        """The elbow constraint changed (already in the context)."""

    def set_use_magnetometer(self, use: bool) -> None:
        """The magnetometers on or off (already in the context)."""

    def set_compare(self, mode: str | None) -> None:
        """The comparison changed (already in the context): say so."""
        self.ctx.reply("filter", Outcome.DONE,
                       f"A/B comparison: {COMPARE_LABELS[mode]}" if mode else "A/B comparison off")

    def restart_filters(self, sensor: int | None = None) -> None:
        """The filters of ``sensor`` (or all) begin again (new calibrations, a reset)."""

    def apply_calibrations(self, sensor: int | None = None) -> None:
        """The one place new sensor calibrations take effect: at the source edge from its next sample, and
        the filters (of ``sensor``, or all) restart so that a bias they had learned is not subtracted
        twice."""
        with self.ctx.lock:
            self.ctx.calibrations.apply(self.source)  # type: ignore[arg-type]
            self.restart_filters(sensor)

    def timeline_action(self, action: Callable[[object], None]) -> bool:
        """Apply a seek/play/speed action to the timeline (False: there is none)."""
        return False

    def calibrate_npose(self, countdown: float, duration: float, facing: float, at: float | None) -> None:
        """Start an N-pose (``at``: counted on sample time from the run's first sample)."""

    def recording_refused(self) -> str | None:
        """Why this run cannot be recorded (None: it can)."""
        return None

    def export_source(self, info: RecordingInfo | None) -> tuple[Path | None, dict[str, object], str]:
        """What Export writes: the recording, its options, or why not (the third item, else '')."""
        if info is not None and not info.active:
            return info.paths.raw, {}, ""
        if info is not None:
            return None, {}, "Not exported: stop the recording first."
        return None, {}, "Nothing to export: record a session or open one on the timeline first."

    def learned_biases(self) -> dict[int, FloatArray | None]:
        """Per sensor, the gyro bias its filter has learned (None: not initialised yet)."""
        return {}

    def post_at(self, at: float, apply: Callable[[], None]) -> None:
        """``apply`` at ``at`` s of sample time into the run (a timeline has none: never)."""

    # --- what readers get -----------------------------------------------------------------------------
    def frame(self, seq: int) -> Frame:
        raise NotImplementedError

    def history(self) -> dict[str, FloatArray]:
        return {}

    def calibration(self) -> LimbCalibration | None:
        """The limb calibration in force."""
        return None

    def limb(self) -> UpperLimb:
        """The arm with the calibration in force (a new object)."""
        cal = self.calibration()
        return cal.limb() if cal is not None else self.ctx.arm.uncalibrated()

    @property
    def calibration_state(self) -> str:
        return ""

    def sensor_ids(self) -> list[int]:
        return []

    def stats(self) -> tuple[SourceStats | None, int]:
        """The source's health and the samples processed in this run."""
        return None, 0

    def timeline(self) -> TimelineView | None:
        return None

    def arrival_wall(self, frame: Frame) -> float:
        """``time.time()`` of the newest sample shown (a timeline's: now)."""
        return frame.arrival_wall

    # --- the sensor calibration job (both kinds: a timeline simply feeds it no samples) ----------------
    def save_sensor_calibration(self, sid: int, gyr_bias: FloatArray | None = None,
                                mag: object = None) -> None:
        """Compose the new result with what is already applied at the source edge, save, and apply."""
        name = self.sensor_name(sid)
        try:
            path = self.ctx.calibrations.save(name, sid, gyr_bias=gyr_bias, mag=mag)
        except (CalibrationError, OSError) as exc:
            self.sensor_state = f"calibration not saved: {exc}"
            self.ctx.reply("sensor_calibration", Outcome.FAILED, self.sensor_state)
            return
        self.apply_calibrations(sid)
        what = "gyro bias" if gyr_bias is not None else "magnetometer"
        self.sensor_state = f"{what} calibration of {name} saved to {path.name} and applied"
        self.ctx.say(self.sensor_state)
        self.ctx.reply("sensor_calibration", Outcome.DONE, self.sensor_state)

    def sensor_calibration_sample(self, s: MargSample, now: float) -> None:
        job = self.sensor_job
        assert job is not None
        state, bias = job.add(s, now)
        if state is not None:
            self.sensor_state = state
        if bias is not None:
            self.sensor_job = None
            self.save_sensor_calibration(job.sensor, gyr_bias=bias)

