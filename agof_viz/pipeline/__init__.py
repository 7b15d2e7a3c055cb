"""The live pipeline: one background thread from the source to immutable snapshots.

    source ──MargSample──▶ one AGOF per sensor ──▶ elbow ──▶ limb ──▶ Frame (60 Hz) / Snapshot (≤ 10 Hz)
                                                                  └──────────────▶ recorder

One owner: the pipeline thread is the only writer of filter, limb and calibration state, and it writes
every file the live app writes (recordings, sensor calibrations, exports). The GUI posts requests
(parameters, connect, calibrate, record, save, export) that the thread applies between two batches of
samples, and reads immutable copies: :meth:`Pipeline.frame` (poses and a few numbers, built once per
batch, for the 60 Hz scene), :meth:`Pipeline.snapshot` (everything the panels show) and
:meth:`Pipeline.history` (the plots' last 10 s, copied only when asked).

The rooms (each its own module): :class:`Pipeline` keeps the thread, the request queue and the
snapshots; a *run* (:mod:`.run`: :class:`~.live.LiveRun` for a source, :class:`~.timeline.TimelineRun`
for a recording on the timeline) holds what begins with a source: filters, elbow constraint
(:mod:`.elbow`), limb calibration, history, time base — every Connect makes a new one, and every frame
and snapshot carries its id; :class:`~.params.ParamStore` the filter parameters (live and timeline
slots); :class:`~.calibrations.CalibrationStore` the sensor calibrations and the one place they reach the
source; :class:`~.session_io.SessionIO` recording, export and upload. Nothing of an earlier run leaks into
a later one unless the user keeps it on purpose (``connect(…, keep_calibration=True)``, or the sensor
calibrations saved in the calibrations folder).
"""

from __future__ import annotations

import collections
import dataclasses
import operator
import queue
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from agof_viz.calibration import CalibrationError, SensorCalibration
from agof_viz.core import FORE, UPPER
from agof_viz.filters.agof import AgofParams
from agof_viz.filters.fields import describe
from agof_viz.filters.streaming import PEERS, available_peers
from agof_viz.joints import Joint
from agof_viz.joints import compiled as joints_compiled
from agof_viz.limb import LimbCalibration, UpperLimb
from agof_viz.pipeline.calibrations import CalibrationStore
from agof_viz.pipeline.jobs import SensorCalibrationJob, SensorCalibrationKind
from agof_viz.pipeline.live import LiveRun
from agof_viz.pipeline.params import ParamStore
from agof_viz.pipeline.run import COMPARE_LABELS, COMPARE_MODES, Run, RunContext
from agof_viz.pipeline.session_io import UPLOAD_MAX, SessionIO, recording_path, upload_path
from agof_viz.pipeline.timeline import TimelineRun
from agof_viz.pipeline.views import (
    HISTORY_RATE,
    HISTORY_SECONDS,
    SERIES,
    Frame,
    Outcome,
    SensorView,
    Snapshot,
)
from agof_viz.recordings.live_recorder import LiveRecorder
from agof_viz.recordings.player import SessionPlayer
from agof_viz.recordings.raw import is_recording_path
from agof_viz.recordings.writer import RecordingInfo
from agof_viz.sources import is_simulator_url, open_source
from agof_viz.sources.source import ThreadedSource
from agof_viz.validity import STALE_AFTER

if TYPE_CHECKING:
    from agof_viz.sources.simulator import Disturbances

__all__ = ["COMPARE_LABELS", "COMPARE_MODES", "FORE", "HISTORY_RATE", "HISTORY_SECONDS", "SERIES",
           "UPLOAD_MAX", "UPPER", "Frame", "Outcome", "Pipeline", "SensorView", "Snapshot", "compare_choices",
           "recording_path", "upload_path"]

FloatArray = npt.NDArray[np.float64]
Clock = Callable[[], float]
SourceUrl = str | Sequence[str]


def compare_choices() -> dict[str, str]:
    """The comparisons on offer, mode → label: those of :data:`COMPARE_MODES` whose package is installed
    (vqf and Madgwick come from the ``peers`` extra)."""
    return {k: p.label for k, p in available_peers().items()}


def _read_only(path: str, doc: str) -> property:
    """A setting of the pipeline read from any thread (the pipeline thread alone changes it)."""
    return property(operator.attrgetter(path), doc=doc)


def _url_text(url: SourceUrl) -> str:
    return url if isinstance(url, str) else " + ".join(url)


class Pipeline:
    """Source → filters → limb → frames and snapshots, in one background thread.

    ``auto_calibrate`` does the N-pose calibration by itself in the first still second of each run
    (default: for the simulator, whose script starts in the N-pose). ``clock`` is the monotonic clock of
    countdowns, replay speed and a silent sensor's age (injectable, so tests run on their own time).
    ``stale_after``: s without a sample before a sensor is lost (:mod:`agof_viz.validity`): its rate is
    not shown, the angles that depend on it are invalid, and the elbow constraint takes the silence as a
    gap. ``mappings`` (in ``source_options``): per sensor id, a name, axis remaps and a calibration that
    wins over the calibrations folder's (:mod:`agof_viz.pipeline.calibrations`)."""

    def __init__(self, source_url: SourceUrl = "sim://arm", *, params: AgofParams | None = None,
                 limb: UpperLimb | None = None, recordings: str | Path = "recordings",
                 calibrations: str | Path = "calibration",
                 auto_calibrate: bool | None = None, facing: float = 0.0, timeline: bool = True,
                 open_fn: Callable[..., ThreadedSource] = open_source, clock: Clock = time.monotonic,
                 joint: Joint | None = "2d", use_magnetometer: bool = True,
                 stale_after: float = STALE_AFTER, **source_options: object) -> None:
        if not stale_after > 0:
            raise ValueError(f"stale_after must be > 0 s, got {stale_after}")
        self._lock = threading.RLock()  # the pipeline thread holds it per batch; readers take it
        self._ctx = RunContext(
            params=ParamStore(params or AgofParams.recommended()),
            calibrations=CalibrationStore(calibrations),
            recorder=LiveRecorder(self._message), arm=(limb or UpperLimb()).uncalibrated(), facing=facing,
            joint=joint, compare=None, use_mag=use_magnetometer, stale_after=float(stale_after), clock=clock,
            lock=self._lock, joint_ready=joints_compiled(), say=self._message, reply=self._reply,
            changed=self._changed)
        self._io = SessionIO(self._ctx, recordings)
        self._open = open_fn
        self._source_options = dict(source_options)
        self._url: SourceUrl = source_url
        self._auto_setting = auto_calibrate
        self.timeline = timeline  # recordings open on a timeline (else they stream like a board)
        self._requests: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="pipeline", daemon=True)
        self._messages: collections.deque[str] = collections.deque(maxlen=8)
        self._feedback: dict[str, str] = {}
        self._outcomes: dict[str, Outcome] = {}
        self._request_id = self._applied_request = 0
        self._id_lock = threading.Lock()
        self._seq = 0
        self.cpu_seconds = 0.0
        self.run: Run = LiveRun(self._ctx, 0, None, self._calibrates_itself())
        """The run in progress (the pipeline thread makes a new one at every connect; readers take the
        lock, or go through :meth:`frame`, :meth:`snapshot` and :meth:`history`)."""

    # --- settings read from any thread -----------------------------------------------------------------
    stale_after = _read_only("_ctx.stale_after", "s without a sample before a sensor is lost.")
    facing = _read_only("_ctx.facing", "The compass bearing (°) the N-pose assumes unless told another.")
    recordings = _read_only("_io.recordings", "The recordings folder (every file the GUI names goes there).")
    calibrations_dir = _read_only("_ctx.calibrations.folder", "The sensor calibrations' folder.")
    joint = _read_only("_ctx.joint", "The elbow constraint in use: '2d' (the elbow's flexion and "
                       "pronation), '1d', '3d', or None.")
    use_magnetometer = _read_only("_ctx.use_mag", "The filters use the magnetometers (9D).")

    @property
    def limb(self) -> UpperLimb:
        """The arm with the run's limb calibration (a copy: the pipeline alone calibrates)."""
        with self._lock:
            return self.run.limb()

    @property
    def limb_calibration(self) -> LimbCalibration | None:
        """The run's limb calibration in force (an immutable value)."""
        with self._lock:
            return self.run.calibration()

    @property
    def joint_ready(self) -> bool:
        """The elbow constraint's compiled kernel is loaded (see :func:`agof_viz.joints.compiled`)."""
        return self._ctx.joint_ready.is_set()

    # --- life cycle -------------------------------------------------------------------------------
    def start(self) -> Pipeline:
        self._connect(self._url)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.run.close()
        self._io.stop(self.run, "the app closed")

    # --- requests from the GUI (any thread) ------------------------------------------------------------
    def _next_id(self) -> int:
        with self._id_lock:
            self._request_id += 1
            return self._request_id

    def _post(self, apply: Callable[[], None], at: float | None = None) -> None:
        """Hand ``apply`` to the thread: between two batches, or (``at``, s of sample time since this run's
        first sample) just before the first sample at or after that time (a scripted session, a test on
        sample time)."""
        if at is None:
            self._requests.put(apply)
        else:
            self._requests.put(lambda: self.run.post_at(at, apply))

    def set_params(self, params: AgofParams, sensor: int | None = None, *, origin: str = "") -> int:
        """New parameters for one sensor, or for both (``None``), from the next sample on; the filters keep
        their state. Returns the request's id (``Snapshot.applied_request`` reaches it once applied)."""
        if not isinstance(params, AgofParams):
            raise TypeError("params must be an AgofParams")
        rid = self._next_id()
        self._post(lambda: self._apply_params(lambda _old: params, sensor, rid, {}, origin))
        return rid

    def change_params(self, changes: Mapping[str, object], sensor: int | None = None, *,
                      origin: str = "") -> int:
        """Change some fields of the parameters in force (for ``sensor``, or for both with ``None``), as the
        pipeline has them when it applies the request; the answer is in ``Snapshot.feedback['filter']``,
        naming ``origin`` (e.g. the browser tab) when given: every tab shows who changed what."""
        rid = self._next_id()
        wanted = dict(changes)
        self._post(lambda: self._apply_params(lambda old: old.replace(**wanted), sensor, rid, wanted, origin))
        return rid

    def _apply_params(self, make: Callable[[AgofParams], AgofParams], sensor: int | None, rid: int,
                      changes: Mapping[str, object], origin: str = "") -> None:
        store = self._ctx.params
        try:
            try:
                new = make(store.current.of(sensor))
            except (ValueError, TypeError) as exc:
                self._reply("filter", Outcome.REFUSED, f"Not applied: {exc}")
                return
            with self._lock:
                store.set(new, sensor)
                self._changed()
            what = "both sensors" if sensor is None else self.run.sensor_name(sensor)
            self._reply("filter", Outcome.DONE,
                        f"Applied to {what}" + (f": {describe(changes)}" if changes else "")
                        + (f" (set from {origin})" if origin else ""))
            self.run.params_changed(new, sensor)
        finally:
            self._applied_request = max(self._applied_request, rid)

    def params(self, sensor: int | None = None) -> AgofParams:
        """Parameters in force for ``sensor`` (or the shared ones)."""
        with self._lock:
            return self._ctx.params.current.of(sensor)

    def set_joint(self, joint: Joint | None) -> None:
        """Track the upper-arm/forearm pair with this joint constraint from now on (None: each sensor
        alone); the constraint starts afresh."""
        if joint not in (None, "1d", "2d", "3d"):
            raise ValueError(f"joint must be '1d', '2d', '3d' or None, not {joint!r}")

        def apply() -> None:
            self._ctx.joint = joint
            self.run.set_joint(joint)
            self._changed()
            self._message("elbow constraint " + ("off" if joint is None else f"on ({joint})"))

        self._post(apply)

    def set_use_magnetometer(self, use: bool, at: float | None = None) -> None:
        """Use the magnetometers (9D) or not (6D: indoors, near iron), now or ``at`` a sample time. Off:
        each filter goes on from its orientation without them (its earth frame continues and drifts
        slowly about the vertical), so the limb calibration stands; the constraint stops trusting the
        norths. On: the filters restart referenced to north (their frames turn), so the arm needs a new
        N-pose (taken by itself where the run calibrates itself)."""
        def apply() -> None:
            use_mag = bool(use)
            if use_mag == self._ctx.use_mag:
                return
            self._ctx.use_mag = use_mag
            self._changed()
            self.run.set_use_magnetometer(use_mag)
            self._message("magnetometers on: the filters restart referenced to north; take the N-pose again"
                          if use_mag else "magnetometers off: the arm's heading drifts slowly; the joint "
                          "angles stay right with the elbow constraint")

        self._post(apply, at)

    def reset_filters(self) -> None:
        def apply() -> None:
            self.run.restart_filters()
            self._reply("filter", Outcome.DONE,
                        "Filters reset: they initialise again from the next still second.")

        self._post(apply)

    def connect(self, url: SourceUrl, *, keep_calibration: bool = False, **options: object) -> None:
        """Start a new run on ``url`` (a port, URL, recording, sim://, or two ports for two boards: upper
        arm first); errors show in the snapshot. ``keep_calibration`` carries the limb calibration over
        (said in the messages); otherwise the new run is calibrated anew."""
        def apply() -> None:
            self._source_options = dict(options)
            self._connect(url, keep_calibration=keep_calibration)

        self._post(apply)

    def disconnect(self) -> None:
        def apply() -> None:
            with self._lock:
                what = self.run.what()
                rid, kept = self._end_run()
                self.run = LiveRun(self._ctx, rid, None, self._calibrates_itself(), kept)
            text = f"disconnected from {what}" if what else "nothing to disconnect"
            self._message(text)
            self._reply("source", Outcome.DONE if what else Outcome.REFUSED, text)

        self._post(apply)

    def set_disturbances(self, **changes: object) -> None:
        """Switch the simulator's disturbances (magnet, shake, bias step, gyro range; see
        ``agof_viz.sources.simulator.Disturbances``) while it runs; the answer is in
        ``feedback['disturbances']``."""
        def apply() -> None:
            control = getattr(self.run.source, "set_disturbances", None)
            if control is None:
                self._reply("disturbances", Outcome.REFUSED,
                            "Disturbances are for the simulator: this source is a real one.")
                return
            try:
                now = control(**changes)
            except (TypeError, ValueError) as exc:
                self._reply("disturbances", Outcome.REFUSED, f"Not applied: {exc}")
                return
            on = [f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}"
                  for k, v in dataclasses.asdict(now).items()
                  if v not in (0, 0.0, None, (0.0, 0.0, 0.0)) and k not in ("magnet_distance", "shake_hz")]
            self._reply("disturbances", Outcome.DONE,
                        "Simulator disturbances: " + (", ".join(on) if on else "none"))

        self._post(apply)

    def set_compare(self, mode: str | None) -> None:
        """Run a second filter on the same samples for an A/B comparison (``None``: none), drawn as a
        second ghost arm: live, it starts with the next sample; on a replayed recording it is computed over
        the whole recording in the background and shown at the playhead. Modes: :func:`compare_choices`
        (ValueError for an unknown one, or one whose package is not installed)."""
        if mode is not None and mode not in COMPARE_MODES:
            raise ValueError(f"unknown comparison {mode!r}: one of {', '.join(COMPARE_MODES)} or None")
        if mode is not None and mode not in compare_choices():
            raise ValueError(f"the {COMPARE_LABELS[mode]} comparison needs the package "
                             f"{PEERS[mode].runner!r}: pip install -e '.[peers]'")

        def apply() -> None:
            with self._lock:
                self._ctx.compare = mode
                self._changed()
                self.run.set_compare(mode)

        self._post(apply)

    def disturbances(self) -> Disturbances | None:
        """The simulator's disturbances in force (None for other sources)."""
        return getattr(self.run.source, "disturbances", None)

    # --- the timeline of a replayed recording ------------------------------------------------------
    def seek(self, position: float) -> None:
        """Move the replay's playhead to ``position`` s from the recording's start."""
        self._on_player(lambda pl: pl.seek(position))

    def play(self, playing: bool = True) -> None:
        self._on_player(lambda pl: pl.play(playing))

    def set_speed(self, speed: float) -> None:
        self._on_player(lambda pl: pl.set_speed(speed))

    def _on_player(self, action: Callable[[SessionPlayer], None]) -> None:
        def apply() -> None:
            with self._lock:
                if self.run.timeline_action(action):  # type: ignore[arg-type]
                    self._changed()

        self._post(apply)

    # --- calibrations -------------------------------------------------------------------------------------
    def calibrate_npose(self, countdown: float = 3.0, duration: float = 2.0,
                        facing: float | None = None, at: float | None = None) -> None:
        """Start an N-pose calibration: ``countdown`` s to get into the pose, then ``duration`` s still; now
        (on the pipeline's clock), or ``at`` s of sample time into the run (``launch.py --npose-after``: the
        countdown and the hold then run on sample time too)."""
        self._post(lambda: self.run.calibrate_npose(countdown, duration,
                                                    self._ctx.facing if facing is None else facing, at), at)

    def _calibrations_changed(self, text: str, sensor: int | None = None) -> None:
        """The one place new sensor calibrations take effect: at the source edge from its next sample, and
        the filters (of ``sensor``, or all) restart so a bias they had learned is not subtracted twice."""
        self.run.apply_calibrations(sensor)
        self._reply("calibration", Outcome.DONE, text)
        self._message(text)

    def set_calibrations(self, calibrations: Mapping[str, SensorCalibration]) -> None:
        """Apply sensor calibrations (by sensor name) from now on; the filters restart, so a bias they had
        learned is not subtracted twice."""
        cals = dict(calibrations)

        def apply() -> None:
            with self._lock:
                self._ctx.calibrations.replace_all(cals)
            self._calibrations_changed(f"calibrations applied: {', '.join(sorted(cals)) or 'none'} "
                                       "(the filters restart)")

        self._post(apply)

    def load_calibrations(self) -> None:
        """Read the calibrations folder and apply what it holds (by sensor name)."""
        def apply() -> None:
            store = self._ctx.calibrations
            try:
                loaded = store.load()
            except CalibrationError as exc:
                self._reply("calibration", Outcome.FAILED, "Not loaded: " + "; ".join(exc.reasons))
                return
            if not loaded:
                self._reply("calibration", Outcome.REFUSED, f"No calibration files in {store.folder}.")
                return
            with self._lock:
                store.replace_all(loaded)
            self._calibrations_changed(f"loaded and applied: {', '.join(sorted(loaded))} "
                                       "(the filters restart)")

        self._post(apply)

    def save_learned_bias(self) -> None:
        """Save the gyro bias each filter has learned, on top of the calibration already applied (whose
        magnetometer model is kept), one JSON per sensor in the calibrations folder, and apply it."""
        def apply() -> None:
            store = self._ctx.calibrations
            saved, problems = [], []
            for sid, bias in self.run.learned_biases().items():
                name = self.run.sensor_name(sid)
                if bias is None:
                    problems.append(f"{name}: filter not initialised yet")
                    continue
                try:
                    saved.append(store.save(name, sid, gyr_bias=bias, note="AGOF estimate").name)
                except (CalibrationError, OSError) as exc:
                    problems.append(f"{name}: not saved: {exc}")
            text = (f"Saved {', '.join(saved)} in {store.folder} and applied (the filters restart)."
                    if saved else "Nothing saved.")
            if problems:
                text += " " + "; ".join(problems)
            if saved:
                self._calibrations_changed(text)
            else:
                self._reply("calibration", Outcome.FAILED if problems else Outcome.REFUSED, text)
                self._message(text)

        self._post(apply)

    def start_sensor_calibration(self, kind: SensorCalibrationKind, sensor: int) -> None:
        """Collect raw samples of ``sensor`` for a 'gyro_bias' (hold still; finishes by itself) or a
        'magnetometer' fit (rotate in every direction, then :meth:`finish_sensor_calibration`)."""
        job = SensorCalibrationJob.start(kind, sensor)  # ValueError at once for an unknown kind

        def apply() -> None:
            self.run.sensor_job = job
            self.run.sensor_state = job.first_state
            self._reply("sensor_calibration", Outcome.WORKING, job.first_state)

        self._post(apply)

    def finish_sensor_calibration(self, cancel: bool = False) -> None:
        """Fit and save the magnetometer calibration being collected (or drop it with ``cancel``)."""
        def apply() -> None:
            run = self.run
            job, run.sensor_job = run.sensor_job, None
            if job is None:  # nothing under way: say so (a button that does nothing says nothing)
                run.sensor_state = (
                    "nothing to cancel: no sensor calibration is under way" if cancel else
                    "nothing to fit: press “Magnetometer: collect” first, then rotate the sensor slowly "
                    "through every direction")
                self._reply("sensor_calibration", Outcome.REFUSED, run.sensor_state)
                return
            if cancel:
                run.sensor_state = "sensor calibration cancelled"
                self._reply("sensor_calibration", Outcome.DONE, run.sensor_state)
            elif job.kind == "magnetometer":
                try:
                    run.save_sensor_calibration(job.sensor, mag=job.estimator.fit())  # type: ignore[union-attr]
                except CalibrationError as exc:
                    run.sensor_state = "magnetometer fit refused: " + "; ".join(exc.reasons)
                    self._reply("sensor_calibration", Outcome.REFUSED, run.sensor_state)
            else:
                run.sensor_state = "gyro bias not finished: hold still for the whole window"
                self._reply("sensor_calibration", Outcome.REFUSED, run.sensor_state)

        self._post(apply)

    def calibrations(self) -> dict[str, SensorCalibration]:
        """The sensor calibrations in force (a copy)."""
        with self._lock:
            return self._ctx.calibrations.copy()

    # --- recording and export ---------------------------------------------------------------------------
    def upload_recording(self, name: str, content: bytes) -> None:
        """Save a recording uploaded from the browser into the recordings folder (the GUI writes nowhere
        else), so that it can be chosen and replayed; the answer ("source" feedback) names the file. Too
        large, a bad name or a full disk is refused with the reason and leaves nothing behind. Written
        beside the pipeline thread, as an export is: up to ``UPLOAD_MAX`` bytes must not stall the samples;
        one upload at a time, so two of one name never pick the same free name."""
        self._io.upload(name, content)

    def uploaded(self) -> str | None:
        """The file name of the last upload saved (None before one)."""
        return self._io.uploaded()

    def start_recording(self, name: str) -> Path:
        """Start the session ``recordings/<name>`` (docs/recording-format.md) and return its raw ``.csv``
        (ValueError for a bad name: what the GUI names never lands outside the recordings folder). Never
        over another session: a name that is taken becomes the next free one (``name-2``, …), which is
        returned and said in the answer."""
        path = self._io.start_path(name)
        self._post(lambda: self._io.record(self.run, path, _url_text(self._url), mkdir=True))
        return self._io.free(path)

    def record_to(self, path: str | Path, *, seconds: float | None = None, next_free: bool = True) -> Path:
        """Start a session at any ``path`` (``NAME`` or one of its files; the folder must exist) and return
        its raw ``.csv``: for the command line, whose user names the files. The GUI goes through
        :meth:`start_recording`'s name check instead. ``seconds``: stop by itself after this much sample
        time from the session's first sample. Never over another session: the next free name with
        ``next_free`` (returned), else refused ("cannot record: …")."""
        if seconds is not None and not seconds > 0:
            raise ValueError(f"seconds must be > 0, got {seconds}")
        raw = self._io.raw_path(path)
        self._post(lambda: self._io.record(self.run, raw, _url_text(self._url), seconds=seconds,
                                           next_free=next_free))
        return self._io.free(raw) if next_free else raw

    def stop_recording(self) -> None:
        def apply() -> None:
            if not self._io.stop(self.run):
                self._reply("recording", Outcome.REFUSED, "Nothing was recording.")

        self._post(apply)

    def recording_info(self) -> RecordingInfo | None:
        """What the session being recorded, or else the last one, has written (None before any)."""
        with self._lock:
            return self._io.info()

    def export(self, to: str, units: str = "m") -> None:
        """Export the recording on the timeline, else the last one recorded, as ``to`` (``agof_viz.export
        .FORMATS``) into the recordings folder; runs beside the pipeline thread, answers in
        ``Snapshot.feedback['export']``."""
        self._post(lambda: self._io.export(self.run, to, units))

    def note(self, text: str) -> None:
        """Show a line among the GUI's messages (from any thread)."""
        self._message(text)

    # --- runs ---------------------------------------------------------------------------------------------
    def _message(self, text: str) -> None:
        with self._lock:
            self._messages.append(text)

    def _reply(self, topic: str, outcome: Outcome, text: str) -> None:
        """The answer to the last request of ``topic``: its outcome (for programs) and a sentence (shown
        next to its controls)."""
        with self._lock:
            self._feedback[topic] = text
            self._outcomes[topic] = outcome

    def _changed(self) -> None:
        self._seq += 1

    def _calibrates_itself(self) -> bool:
        """This run takes the N-pose by itself (the simulator's, unless told otherwise)."""
        simulated = isinstance(self._url, str) and is_simulator_url(self._url)
        return simulated if self._auto_setting is None else self._auto_setting

    def _end_run(self, keep_calibration: bool = False) -> tuple[int, LimbCalibration | None]:
        """End the run in progress (its source closed, its recording saved and closed); the next run's id
        and the limb calibration it carries over (with ``keep_calibration``). The next run is a new object:
        filters, limb calibration, history, recorder and timeline begin together."""
        old = self.run
        old.close()
        self._io.stop(old, "a new source started a new run")
        kept = old.calibration() if keep_calibration else None
        self._changed()
        if kept is not None:
            self._message("kept the limb calibration of the previous run")
        return old.id + 1, None if kept is None else kept.carried_over()

    def _connect(self, url: SourceUrl, keep_calibration: bool = False) -> None:
        with self._lock:  # a reader never sees the half-swapped state
            rid, kept = self._end_run(keep_calibration)
            self._url = url
            auto = self._calibrates_itself()
            text = _url_text(url)
            if self.timeline and isinstance(url, str) and is_recording_path(url):
                self.run = self._open_timeline(rid, url, auto, kept)
                return
            options = self._ctx.calibrations.source_options(self._source_options)
            try:
                source: ThreadedSource | None = self._open(url, **options)
                line = f"reading {text}"
            except (ValueError, OSError) as exc:
                source, line = None, f"cannot open {text}: {exc}"
            self.run = LiveRun(self._ctx, rid, source, auto, kept)
        self._message(line)
        self._reply("source", Outcome.FAILED if source is None else Outcome.DONE, line)
        hidden = self._ctx.calibrations.hidden(self._source_options.get("mappings"))
        if hidden and source is not None:
            self._message(f"the setup's own calibration of {', '.join(hidden)} is applied, not the one in "
                          f"{self.calibrations_dir}")

    def _open_timeline(self, run_id: int, url: str, auto: bool, kept: LimbCalibration | None) -> Run:
        """A recording on the timeline, else (it cannot be read) a run without a source, saying why."""
        try:
            return TimelineRun.open(self._ctx, run_id, url, self._requests.put, kept)
        except (ValueError, OSError) as exc:
            line = f"cannot open {url}: {exc}"
            self._message(line)
            self._reply("source", Outcome.FAILED, line)
            return LiveRun(self._ctx, run_id, None, auto, kept)

    # --- the thread --------------------------------------------------------------------------------
    def _loop(self) -> None:
        cpu0 = time.thread_time()
        last = self._ctx.clock()
        while not self._stop.is_set():
            while True:
                try:
                    req = self._requests.get_nowait()
                except queue.Empty:
                    break
                try:
                    req()
                except Exception as exc:  # a bad request must not stop tracking
                    self._message(f"error: {type(exc).__name__}: {exc}")
            now = self._ctx.clock()
            elapsed, last = now - last, now
            self.run.step(elapsed, self._stop)
            self.cpu_seconds = time.thread_time() - cpu0

    # --- reading (any thread) --------------------------------------------------------------------------
    def frame(self) -> Frame:
        """The newest frame (built once per batch; a replay's at its playhead)."""
        with self._lock:
            return self.run.frame(self._seq)

    def history(self) -> dict[str, FloatArray]:
        """A copy of the plots' last 10 s (see ``Snapshot.history``); call it when the plots refresh."""
        with self._lock:
            return self.run.history()

    def snapshot(self, history: bool = True) -> Snapshot:
        """A consistent copy of the current state; ``history=False`` leaves the plots' data out (the panels
        refresh 10 times a second, the plots read :meth:`history` 4 times)."""
        with self._lock:
            run = self.run
            fr = run.frame(self._seq)
            wall = run.arrival_wall(fr)
            stats, processed = run.stats()
            params = self._ctx.params.current
            w = self._ctx.recorder.writer
            return Snapshot(
                frame=fr if wall == fr.arrival_wall else replace(fr, arrival_wall=wall),
                history=run.history() if history else {}, stats=stats,
                params={sid: params.of(sid) for sid in run.sensor_ids()},
                recording=w.path.name if w is not None else None, processed=processed,
                messages=tuple(self._messages), calibration_state=run.calibration_state,
                sensor_calibration_state=run.sensor_state, calibrations=self._ctx.calibrations.names(),
                timeline=run.timeline(), base_params=params.base, applied_request=self._applied_request,
                feedback=dict(self._feedback), outcomes=dict(self._outcomes), source_url=_url_text(self._url))
