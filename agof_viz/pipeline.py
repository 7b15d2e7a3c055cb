"""The live pipeline: one background thread from the source to an immutable snapshot.

    source ──MargSample──▶ one AGOF per sensor ──▶ UpperLimb ──▶ Snapshot ──▶ viewer (≤ 60 Hz)
                                                        └──────────────────▶ recorder

The pipeline thread is the only writer of filter and limb state. The GUI never touches them: it posts
requests (new parameters, reset, calibrate, connect, record) that the thread applies between two
batches of samples, and it reads :meth:`Pipeline.snapshot`, a copy that nothing changes afterwards.
Nothing here waits on a serial port: sources read in their own threads.
"""

from __future__ import annotations

import collections
import math
import queue
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.calibration import (
    CalibrationError,
    GyroBiasEstimator,
    MagCalibrator,
    SensorCalibration,
    load_calibrations,
)
from agof_viz.filters.agof import Agof, AgofParams
from agof_viz.limb import UpperLimb, check_still
from agof_viz.player import SessionPlayer, TimelineView
from agof_viz.recording import RecordingInfo, SessionWriter, session_paths
from agof_viz.sources import open_source
from agof_viz.sources.base import MargSample
from agof_viz.sources.files import is_recording_path
from agof_viz.sources.source import SourceStats, ThreadedSource

FloatArray = npt.NDArray[np.float64]

HISTORY_SECONDS = 10.0
HISTORY_RATE = 100.0  # Hz: plots never need more, whatever the sensors' rate
UPPER, FORE = 0, 1  # sensor ids of the upper-arm and forearm sensors
SERIES = ("elbow_flexion", "shoulder_elevation", "shoulder_plane", "elbow_pronation")
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\- ]{0,99}$")


def recording_path(folder: Path, name: str) -> Path:
    """Where a recording called ``name`` goes (its raw ``.csv``; the session's other files sit beside it):
    always inside ``folder`` (or ValueError saying why)."""
    base = name.strip()
    if base.lower().endswith(".csv"):
        base = base[:-4]
    if not base or "/" in base or "\\" in base or ".." in base or not _SAFE_NAME.match(base):
        raise ValueError(f"file name {name!r} not allowed: use letters, digits, spaces, '-', '_' or '.', "
                         "no folders (recordings always go into the recordings folder)")
    if base.lower().endswith((".estimates", ".angles")):  # would read as another session's file
        raise ValueError(f"file name {name!r} not allowed: it ends like a session's own files "
                         "(.estimates, .angles)")
    path = (folder / f"{base}.csv").resolve()
    if path.parent != folder.resolve():
        raise ValueError(f"file name {name!r} would leave the recordings folder")
    return path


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
class Snapshot:
    """Everything the viewer shows at one instant; immutable (arrays are copies)."""

    seq: int
    t: float
    arrival_wall: float
    """``time.time()`` when the newest sample reached the pipeline (for end-to-end latency)."""
    sensors: dict[int, SensorView]
    calibrated: bool
    angles: dict[str, float]
    unreliable: dict[str, bool]
    positions: dict[str, FloatArray]
    """shoulder, elbow, wrist, hand (m, ENU, shoulder at the origin)."""
    segments: dict[str, FloatArray]
    """humerus and forearm orientations (→ ENU); before calibration the sensors' own."""
    truth_positions: dict[str, FloatArray] | None
    history: dict[str, FloatArray]
    """Last 10 s at ≤ 100 Hz: 't', the joint angles of ``SERIES``, per sensor 'roll_i', 'pitch_i',
    'yaw_i', 'bias_i' (norm, °/s), 'acc_rej_i', 'mag_rej_i'."""
    stats: SourceStats | None
    params: dict[int, AgofParams]
    recording: str | None
    processed: int
    messages: tuple[str, ...]
    calibration_state: str
    """'' or a human line such as 'N-pose in 2 s: stand still' or 'N-pose done'."""
    sensor_calibration_state: str = ""
    """Progress of a gyro-bias or magnetometer calibration (coverage, fit error, field), or its result."""
    calibrations: tuple[str, ...] = ()
    """Names of the sensor calibrations applied at the source edge."""
    timeline: TimelineView | None = None
    """The replayed recording's timeline (None for a live source)."""


@dataclass
class _Calibrating:
    start: float  # when the window starts (after the countdown), on the clock below
    duration: float
    facing: float
    sample_clock: bool = False
    """Time the window by sample timestamps (the automatic calibration: a file replayed flat out has
    seconds of data in milliseconds) instead of the host clock (a person counting down)."""
    q: dict[int, list[FloatArray]] = field(default_factory=lambda: {UPPER: [], FORE: []})
    g: dict[int, list[FloatArray]] = field(default_factory=lambda: {UPPER: [], FORE: []})


class Pipeline:
    """Source → filters → limb → snapshot, in one background thread.

    ``auto_calibrate`` does the N-pose calibration by itself in the first still seconds (for the
    simulator, whose script starts in the N-pose)."""

    def __init__(self, source_url: str = "sim://arm", *, params: AgofParams | None = None,
                 limb: UpperLimb | None = None, recordings: str | Path = "recordings",
                 calibrations: str | Path = "calibration",
                 auto_calibrate: bool | None = None, facing: float = 0.0, timeline: bool = True,
                 open_fn: Callable[..., ThreadedSource] = open_source, **source_options: object) -> None:
        self._open = open_fn
        self._source_options = dict(source_options)
        self._url = source_url
        self._base_params = params or AgofParams.recommended()
        self._params: dict[int, AgofParams] = {}
        self._filters: dict[int, Agof] = {}
        self.limb = limb or UpperLimb()
        self.facing = facing
        self.recordings = Path(recordings)
        self.calibrations_dir = Path(calibrations)
        self._calibrations: dict[str, SensorCalibration] = {}
        if self.calibrations_dir.is_dir():  # saved calibrations are loaded at start
            self._calibrations = dict(load_calibrations(self.calibrations_dir, strict=False))
        self._sensor_cal: tuple[str, int, GyroBiasEstimator | MagCalibrator] | None = None
        self._sensor_cal_state = ""
        self._sensor_cal_shown = 0.0
        self._auto = source_url.startswith("sim") if auto_calibrate is None else auto_calibrate
        self._requests: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self._lock = threading.RLock()  # the pipeline thread holds it per batch; snapshots take it
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pipeline", daemon=True)
        self._source: ThreadedSource | None = None
        self.timeline = timeline  # recordings open on a timeline (else they stream like a board)
        self._player: SessionPlayer | None = None
        self._latest: dict[int, MargSample] = {}
        self._seq = 0
        self._processed = 0
        self._arrival_wall = 0.0
        self._messages: collections.deque[str] = collections.deque(maxlen=8)
        self._cal: _Calibrating | None = None
        self._cal_state = ""
        self._writer: SessionWriter | None = None
        self._last_writer: SessionWriter | None = None
        self._rec_start: float | None = None  # sample time of the session's first sample
        self._rec_seconds: float | None = None  # stop by itself after this much sample time
        n = int(HISTORY_SECONDS * HISTORY_RATE)
        self._hist: dict[str, collections.deque[float]] = collections.defaultdict(
            lambda: collections.deque(maxlen=n))
        self._last_hist_t = -math.inf
        self.cpu_seconds = 0.0
        self._started_wall = 0.0

    # --- life cycle -------------------------------------------------------------------------------
    def start(self) -> Pipeline:
        self._started_wall = time.monotonic()
        self._connect(self._url)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        if self._source is not None:
            self._source.close()
        self._stop_recording()

    # --- requests from the GUI (any thread) ------------------------------------------------------------
    def set_params(self, params: AgofParams, sensor: int | None = None) -> None:
        """New parameters for one sensor, or for all (``None``), from the next sample on; state is kept."""
        if not isinstance(params, AgofParams):
            raise TypeError("params must be an AgofParams")

        def apply() -> None:
            targets = list(self._filters) if sensor is None else [sensor]
            if sensor is None:
                self._base_params = params
            for sid in targets:
                self._params[sid] = params
                if sid in self._filters:
                    self._filters[sid].params = params
            self._record_params(params, sensor)
            if self._player is not None:
                with self._lock:
                    seconds = self._player.refilter(params, sensor)
                    self._seq += 1
                self._message(f"re-filtered the whole recording in {seconds:.2f} s")

        self._requests.put(apply)

    def params(self, sensor: int | None = None) -> AgofParams:
        """Parameters in force for ``sensor`` (or the shared ones)."""
        with self._lock:
            return self._params.get(sensor, self._base_params) if sensor is not None else self._base_params

    def reset_filters(self) -> None:
        self._requests.put(lambda: [f.reset() for f in self._filters.values()])

    def connect(self, url: str, **options: object) -> None:
        """Replace the source (a port, URL, recording or sim://); errors show in the snapshot."""
        def apply() -> None:
            self._source_options = dict(options)
            self._connect(url)

        self._requests.put(apply)

    def disconnect(self) -> None:
        def apply() -> None:
            with self._lock:
                if self._source is not None:
                    self._source.close()
                    self._message(f"disconnected from {self._source.url}")
                if self._player is not None:
                    self._message(f"closed {self._player.path.name}")
                self._source = self._player = None

        self._requests.put(apply)

    # --- the timeline of a replayed recording ------------------------------------------------------
    def seek(self, position: float) -> None:
        """Move the replay's playhead to ``position`` s from the recording's start."""
        self._requests.put(lambda: self._on_player(lambda pl: pl.seek(position)))

    def play(self, playing: bool = True) -> None:
        self._requests.put(lambda: self._on_player(lambda pl: pl.play(playing)))

    def set_speed(self, speed: float) -> None:
        self._requests.put(lambda: self._on_player(lambda pl: pl.set_speed(speed)))

    def _on_player(self, action: Callable[[SessionPlayer], None]) -> None:
        with self._lock:
            if self._player is None:
                return
            action(self._player)
            self._seq += 1

    def calibrate_npose(self, countdown: float = 3.0, duration: float = 2.0,
                        facing: float | None = None) -> None:
        """Start an N-pose calibration: ``countdown`` s to get into the pose, then ``duration`` s still."""
        def apply() -> None:
            if self._player is not None:
                self._message("N-pose is for a live source: a replayed recording is calibrated on its "
                              "recorded N-pose (or its first still second)")
                return
            self._cal = _Calibrating(time.monotonic() + countdown, duration,
                                     self.facing if facing is None else facing)

        self._requests.put(apply)

    def set_calibrations(self, calibrations: dict[str, SensorCalibration]) -> None:
        """Apply sensor calibrations (by sensor name) from now on; the filters restart, so a bias they had
        learned is not subtracted twice."""
        def apply() -> None:
            self._calibrations = dict(calibrations)
            if self._source is not None:
                self._source.set_calibrations(dict(calibrations))
            for f in self._filters.values():
                f.reset()
            self._message(f"calibrations applied: {', '.join(sorted(calibrations)) or 'none'}")

        self._requests.put(apply)

    def start_sensor_calibration(self, kind: str, sensor: int) -> None:
        """Collect raw samples of ``sensor`` for a 'gyro_bias' (hold still; finishes by itself) or a
        'magnetometer' fit (rotate in every direction, then :meth:`finish_sensor_calibration`)."""
        if kind not in ("gyro_bias", "magnetometer"):
            raise ValueError(f"unknown sensor calibration {kind!r} (gyro_bias or magnetometer)")

        def apply() -> None:
            est = GyroBiasEstimator() if kind == "gyro_bias" else MagCalibrator()
            self._sensor_cal = (kind, sensor, est)
            self._sensor_cal_state = ("hold the sensor still…" if kind == "gyro_bias"
                                      else "rotate the sensor slowly through every direction…")

        self._requests.put(apply)

    def finish_sensor_calibration(self, cancel: bool = False) -> None:
        """Fit and save the magnetometer calibration being collected (or drop it with ``cancel``)."""
        def apply() -> None:
            job = self._sensor_cal
            self._sensor_cal = None
            if job is None:
                return
            if cancel:
                self._sensor_cal_state = "sensor calibration cancelled"
                return
            _, sid, est = job
            if isinstance(est, MagCalibrator):
                try:
                    self._save_sensor_calibration(sid, mag=est.fit())
                except CalibrationError as exc:
                    self._sensor_cal_state = "magnetometer fit refused: " + "; ".join(exc.reasons)
            else:
                self._sensor_cal_state = "gyro bias not finished: hold still for the whole window"

        self._requests.put(apply)

    def _sensor_name(self, sid: int) -> str:
        src = self._source
        if src is not None and sid in src.stats.sensors:
            return src.stats.sensors[sid].name
        return f"sensor {sid}"

    def _save_sensor_calibration(self, sid: int, gyr_bias: FloatArray | None = None,
                                 mag: object = None) -> None:
        """Compose the new result with what is already applied at the source edge, save, and apply."""
        name = self._sensor_name(sid)
        base = self._calibrations.get(name) or SensorCalibration.identity(name, sid)
        if gyr_bias is not None:  # measured on already-corrected rates: a residual
            cal = base.with_gyr_bias(np.asarray(base.gyr_bias) + gyr_bias)
        else:  # fitted on already-calibrated fields: m = W_new (W_old (m − h_old) − h_new)
            w_old, h_old = np.asarray(base.mag_W), np.asarray(base.mag_h)
            cal = replace(base, mag_W=np.asarray(mag.W) @ w_old,  # type: ignore[attr-defined]
                          mag_h=h_old + np.linalg.solve(w_old, np.asarray(mag.h)),  # type: ignore[attr-defined]
                          mag_field=float(mag.B))  # type: ignore[attr-defined]
        try:
            path = cal.save(self.calibrations_dir)
        except (CalibrationError, OSError) as exc:
            self._sensor_cal_state = f"calibration not saved: {exc}"
            return
        self._calibrations[name] = cal
        if self._source is not None:
            self._source.set_calibrations(dict(self._calibrations))
        if sid in self._filters:
            self._filters[sid].reset()
        what = "gyro bias" if gyr_bias is not None else "magnetometer"
        self._sensor_cal_state = f"{what} calibration of {name} saved to {path.name} and applied"
        self._message(self._sensor_cal_state)

    def _sensor_calibration_sample(self, s: MargSample) -> None:
        _, sid, est = self._sensor_cal  # type: ignore[misc]
        if isinstance(est, GyroBiasEstimator):
            progress = est.add(s)
            self._sensor_cal_state = progress.message
            if progress.complete:
                self._sensor_cal = None
                self._save_sensor_calibration(sid, gyr_bias=np.asarray(est.result()))
            return
        if s.mag is not None:
            est.add_sample(s)
        now = time.monotonic()
        if now - self._sensor_cal_shown >= 0.5:  # a fit per half second is plenty for the GUI
            self._sensor_cal_shown = now
            st = est.status()
            self._sensor_cal_state = (f"magnetometer: {st.n_points} points, coverage "
                                      f"{st.coverage_pct:.0f} %, {st.message}")

    def start_recording(self, name: str) -> Path:
        """Start the session ``recordings/<name>`` (docs/recording-format.md) and return its raw ``.csv``
        (ValueError for a bad name: what the GUI names never lands outside the recordings folder)."""
        path = recording_path(self.recordings, name)
        self._request_recording(path, mkdir=True)
        return path

    def record_to(self, path: str | Path, *, seconds: float | None = None) -> Path:
        """Start a session at any ``path`` (``NAME`` or one of its files; the folder must exist) and return
        its raw ``.csv``: for the command line, whose user names the files. The GUI goes through
        :meth:`start_recording`'s name check instead. ``seconds``: stop by itself after this much sample
        time from the session's first sample."""
        if seconds is not None and not seconds > 0:
            raise ValueError(f"seconds must be > 0, got {seconds}")
        raw = session_paths(Path(path).expanduser().absolute()).raw
        self._request_recording(raw, seconds=seconds)
        return raw

    def _request_recording(self, path: Path, *, mkdir: bool = False, seconds: float | None = None) -> None:
        def apply() -> None:
            self._stop_recording()
            if self._player is not None:  # a replayed recording is already on disk
                self._message("not recording: a replayed recording is already saved; export it instead")
                return
            try:
                if mkdir:
                    self.recordings.mkdir(parents=True, exist_ok=True)
                self._writer = SessionWriter(path, source=self._url, sensors=self._sensor_names(),
                                             calibrations=self._calibrations, limb=self.limb)
                self._rec_start, self._rec_seconds = None, seconds
                self._message(f"recording to {path.name}")
            except Exception as exc:  # OSError mostly; the recorder never stops tracking
                self._writer = None
                self._message(f"cannot record: {exc}")

        self._requests.put(apply)

    def stop_recording(self) -> None:
        self._requests.put(self._stop_recording)

    def recording_info(self) -> RecordingInfo | None:
        """What the session being recorded, or else the last one, has written (None before any)."""
        with self._lock:
            w = self._writer or self._last_writer
            return None if w is None else w.info()

    def note(self, text: str) -> None:
        """Show a line among the GUI's messages (from any thread)."""
        self._message(text)

    # --- the thread --------------------------------------------------------------------------------
    def _message(self, text: str) -> None:
        with self._lock:
            self._messages.append(text)

    def _connect(self, url: str) -> None:
        with self._lock:  # a snapshot never sees the half-swapped state
            if self._source is not None:
                self._source.close()
                self._source = None
            self._player = None
            if self.timeline and is_recording_path(url):
                self._open_player(url)
                return
            options = dict(self._source_options)
            if self._calibrations:
                options.setdefault("calibrations", dict(self._calibrations))
            try:
                self._source = self._open(url, **options)
                self._url = url
                self._message(f"reading {url}")
            except (ValueError, OSError) as exc:
                self._message(f"cannot open {url}: {exc}")

    def _open_player(self, url: str) -> None:
        """A recording on the timeline: filtered whole with the parameters in force, paused at 0."""
        try:
            limb = UpperLimb(self.limb.side, self.limb.upper_arm_length, self.limb.forearm_length,
                             self.limb.hand_length)
            self._player = SessionPlayer(url, self._base_params, limb, self.facing)
        except (ValueError, OSError) as exc:
            self._message(f"cannot open {url}: {exc}")
            return
        self._url = url
        pl = self._player
        self._params = dict(pl.params)
        self._seq += 1
        self._message(f"opened {pl.path.name} on the timeline: {pl.duration:.1f} s, "
                      f"{len(pl.tracks)} sensor(s), filtered in {pl.refilter_seconds:.2f} s")
        for note in pl.notes:
            self._message(note)

    def _run(self) -> None:
        cpu0 = time.thread_time()
        last = time.monotonic()
        while not self._stop.is_set():
            while True:
                try:
                    req = self._requests.get_nowait()
                except queue.Empty:
                    break
                try:
                    req()
                except Exception as exc:  # a bad request must not stop tracking
                    self._message(f"error: {exc}")
            now = time.monotonic()
            wall, last = now - last, now
            if self._player is not None:
                with self._lock:
                    if self._player.playing:
                        self._player.advance(wall)
                        self._seq += 1
                self._stop.wait(1.0 / 120.0)
                continue
            src = self._source
            if src is None:
                self._stop.wait(0.05)
                continue
            batch = src.read(timeout=0.02)
            if batch:
                self._process(batch)
            self.cpu_seconds = time.thread_time() - cpu0

    def _process(self, batch: list[MargSample]) -> None:
        with self._lock:
            self._process_locked(batch)

    def _process_locked(self, batch: list[MargSample]) -> None:
        wall = time.time()
        for s in batch:
            f = self._filters.get(s.sensor)
            if f is None:
                p = self._params.setdefault(s.sensor, self._base_params)
                f = self._filters[s.sensor] = Agof(p)
            f.update(s.t, s.gyr, s.acc, s.mag)
            self._latest[s.sensor] = s
            if self._writer is not None:
                self._record(s)
            if self._auto and self._cal is None:
                self._auto_calibration(s.t)
            if self._cal is not None and s.sensor in (UPPER, FORE):
                self._calibration_sample(s)
            if self._sensor_cal is not None and s.sensor == self._sensor_cal[1]:
                self._sensor_calibration_sample(s)
            if s.t - self._last_hist_t >= 1.0 / HISTORY_RATE and s.sensor == max(self._latest):
                self._last_hist_t = s.t
                self._history(s.t)
        with self._lock:
            self._processed += len(batch)
            self._arrival_wall = wall
            self._seq += 1

    def _auto_calibration(self, t: float) -> None:
        """Start the automatic N-pose (simulator, recorder) as soon as both filters are initialised: per
        sample, because a file replayed flat out arrives in one batch."""
        f0, f1 = self._filters.get(UPPER), self._filters.get(FORE)
        if self.limb.calibration is None and f0 is not None and f1 is not None and f0.initialised \
                and f1.initialised:
            self._cal = _Calibrating(t, 1.0, self.facing, sample_clock=True)
            self._auto = False

    def _sensor_names(self) -> dict[int, str]:
        src = self._source
        return {} if src is None else {sid: st.name for sid, st in src.stats.sensors.items()}

    def _record(self, s: MargSample) -> None:
        """The raw sample and the filter's estimate after it (the writer flushes by itself)."""
        w = self._writer
        if w is None:
            return
        try:
            if self._rec_start is None:  # the session's first sample: the parameters in force now
                self._rec_start = s.t
                w.write_params(s.t, None, self._base_params)
                for sid, p in sorted(self._params.items()):
                    if p != self._base_params:
                        w.write_params(s.t, sid, p)
            elif self._rec_seconds is not None and s.t - self._rec_start > self._rec_seconds:
                self._stop_recording()
                return
            if s.sensor not in w.sensor_ids:  # a new sensor: name it in the sidecar
                w.update_sidecar(sensors={**w.sensors, **self._sensor_names(),
                                          s.sensor: self._sensor_name(s.sensor)})
            w.write_sample(s)
            f = self._filters[s.sensor]
            w.write_estimate(s.sensor, s.t, f.quat, f.bias, f.acc_rejected, f.mag_rejected)
        except Exception as exc:
            self._recording_failed(exc)

    def _record_angles(self, t: float, angles: dict[str, float], unrel: dict[str, bool],
                       pos: dict[str, FloatArray], seg: dict[str, FloatArray]) -> None:
        if self._writer is None or self._rec_start is None or self.limb.calibration is None:
            return
        try:
            self._writer.write_angles(t, angles, unrel, pos, seg)
        except Exception as exc:
            self._recording_failed(exc)

    def _record_params(self, params: AgofParams, sensor: int | None) -> None:
        """A parameter change, at the latest sample time (it applies from the next sample on)."""
        if self._writer is None or self._rec_start is None or not self._latest:
            return  # before the first sample: written with it, as the parameters in force
        try:
            self._writer.write_params(max(s.t for s in self._latest.values()), sensor, params)
        except Exception as exc:
            self._recording_failed(exc)

    def _record_sidecar(self) -> None:
        if self._writer is None:
            return
        try:
            self._writer.update_sidecar(sensors={**self._writer.sensors, **self._sensor_names()},
                                        calibrations=self._calibrations, limb=self.limb)
        except Exception as exc:
            self._recording_failed(exc)

    def _recording_failed(self, exc: Exception) -> None:
        """A full disk (or any recorder error) stops the recording, never the tracking; what reached the
        disk stays loadable."""
        w = self._writer
        if w is not None:
            self._last_writer = w  # before clearing: recording_info() always finds one
        self._writer = None
        text = str(exc) if isinstance(exc, OSError) else f"{type(exc).__name__}: {exc}"
        self._message(f"recording stopped: {text}")
        if w is not None:
            try:
                w.close(error=text)
            except Exception:
                pass  # best effort: the disk is known to fail
            self._message(f"kept what was written: {w.path.name} ({sum(w.info().samples.values())} samples)")

    def _stop_recording(self) -> None:
        w = self._writer
        if w is None:
            return
        self._last_writer = w  # before clearing: recording_info() always finds one
        self._writer = None
        try:
            w.close(sensors={**w.sensors, **self._sensor_names()}, calibrations=self._calibrations,
                    limb=self.limb)
            self._message(f"recording saved: {w.path.name} ({sum(w.info().samples.values())} samples)")
        except Exception as exc:
            self._message(f"recording closed with an error: {exc}")

    def _calibration_sample(self, s: MargSample) -> None:
        cal = self._cal
        now = s.t if cal.sample_clock else time.monotonic()  # type: ignore[union-attr]
        if now < cal.start:  # type: ignore[union-attr]
            self._cal_state = f"N-pose in {cal.start - now:.0f} s: stand still, arm hanging, palm forward"  # type: ignore[union-attr]
            return
        cal.q[s.sensor].append(self._filters[s.sensor].quat)  # type: ignore[union-attr]
        cal.g[s.sensor].append(np.asarray(s.gyr))  # type: ignore[union-attr]
        self._cal_state = "N-pose: hold still…"
        if now - cal.start < cal.duration:  # type: ignore[union-attr]
            return
        self._cal = None
        try:
            if not cal.q[UPPER] or not cal.q[FORE]:  # type: ignore[union-attr]
                raise CalibrationError("no samples from both sensors during the N-pose")
            for g in cal.g.values():  # type: ignore[union-attr]
                check_still(np.array(g))
            self.limb.calibrate_static(np.array(cal.q[UPPER]), np.array(cal.q[FORE]), facing=cal.facing)  # type: ignore[union-attr]
            self._cal_state = "N-pose calibration done"
            self._record_sidecar()
        except CalibrationError as exc:
            self._cal_state = f"N-pose failed: {exc}"
        self._message(self._cal_state)

    def _limb_now(self) -> tuple[dict[str, float], dict[str, bool], dict[str, FloatArray],
                                 dict[str, FloatArray]]:
        f0, f1 = self._filters.get(UPPER), self._filters.get(FORE)
        if f0 is None or f1 is None:
            return {}, {}, {}, {}
        q0, q1 = f0.quat, f1.quat
        if self.limb.calibration is None:
            return {}, {}, *_uncalibrated_arm(self.limb, q0, q1)
        pose = self.limb.pose(q0, q1)
        angles = {k: float(v[0]) for k, v in pose.angles.items()}
        unrel = {k: bool(v[0]) for k, v in pose.unreliable.items()}
        pos = {k: v[0].copy() for k, v in pose.positions.items()}
        return angles, unrel, pos, {"humerus": pose.humerus[0], "forearm": pose.forearm[0]}

    def _history(self, t: float) -> None:
        h = self._hist
        angles, unrel, pos, seg = self._limb_now()
        self._record_angles(t, angles, unrel, pos, seg)
        with self._lock:
            h["t"].append(t)
            for name in SERIES:
                h[name].append(angles.get(name, math.nan) if not unrel.get(name, False) else math.nan)
            for sid, f in self._filters.items():
                yaw, pitch, roll = np.degrees(qt.to_euler_zyx(f.quat))
                h[f"roll_{sid}"].append(roll)
                h[f"pitch_{sid}"].append(pitch)
                h[f"yaw_{sid}"].append(yaw)
                h[f"bias_{sid}"].append(math.degrees(float(np.linalg.norm(f.bias))))
                h[f"acc_rej_{sid}"].append(float(f.acc_rejected))
                h[f"mag_rej_{sid}"].append(float(f.mag_rejected))

    # --- reading (any thread) --------------------------------------------------------------------------
    def snapshot(self) -> Snapshot:
        """A consistent copy of the current state (cheap enough for 60 calls a second)."""
        with self._lock:
            if self._player is not None:
                return self._player_snapshot(self._player)
            angles, unrel, pos, seg = self._limb_now()
            sensors = {}
            for sid, f in sorted(self._filters.items()):
                s = self._latest.get(sid)
                truth = None if s is None or s.truth is None else np.asarray(s.truth, float)
                q = f.quat
                err = (None if truth is None or not f.initialised
                       else math.degrees(float(qt.angle_between(q, truth))))
                name = self._source.stats.sensors[sid].name if (
                    self._source is not None and sid in self._source.stats.sensors) else f"sensor {sid}"
                sensors[sid] = SensorView(sid, name, s.t if s else math.nan, q, f.bias, f.acc_rejected,
                                          f.mag_rejected, f.initialised, truth, err)
            truth_pos = None
            t0 = sensors.get(UPPER).truth if UPPER in sensors else None
            t1 = sensors.get(FORE).truth if FORE in sensors else None
            if t0 is not None and t1 is not None and self.limb.calibration is not None:
                tp = self.limb.pose(t0, t1)
                truth_pos = {k: v[0].copy() for k, v in tp.positions.items()}
            history = {k: np.array(v) for k, v in self._hist.items()}
            latest_t = max((s.t for s in self._latest.values()), default=math.nan)
            return Snapshot(
                seq=self._seq, t=latest_t, arrival_wall=self._arrival_wall, sensors=sensors,
                calibrated=self.limb.calibration is not None, angles=angles, unreliable=unrel,
                positions=pos, segments=seg, truth_positions=truth_pos, history=history,
                stats=self._source.stats if self._source is not None else None,
                params={sid: p for sid, p in self._params.items()},
                recording=self._writer.path.name if self._writer is not None else None,
                processed=self._processed, messages=tuple(self._messages), calibration_state=self._cal_state,
                sensor_calibration_state=self._sensor_cal_state,
                calibrations=tuple(sorted(self._calibrations)),
            )

    def _player_snapshot(self, pl: SessionPlayer) -> Snapshot:
        """The replayed recording at its playhead, in the same form as a live snapshot."""
        sensors = {}
        for sid, tr in pl.tracks.items():
            i = tr.index(pl.t)
            truth = tr.truth[i].copy() if tr.truth is not None and np.all(np.isfinite(tr.truth[i])) else None
            q = tr.quat[i].copy()
            err = (None if truth is None or not tr.initialised[i]
                   else math.degrees(float(qt.angle_between(q, truth))))
            sensors[sid] = SensorView(sid, tr.name, float(tr.t[i]), q, tr.bias[i].copy(),
                                      bool(tr.acc_rejected[i]), bool(tr.mag_rejected[i]),
                                      bool(tr.initialised[i]), truth, err)
        angles: dict[str, float] = {}
        unrel: dict[str, bool] = {}
        pos: dict[str, FloatArray] = {}
        seg: dict[str, FloatArray] = {}
        truth_pos = None
        j = pl.limb_index()
        if j is not None and pl.pose is not None:
            angles = {k: float(v[j]) for k, v in pl.pose.angles.items()}
            unrel = {k: bool(v[j]) for k, v in pl.pose.unreliable.items()}
            pos = {k: v[j].copy() for k, v in pl.pose.positions.items()}
            seg = {"humerus": pl.pose.humerus[j].copy(), "forearm": pl.pose.forearm[j].copy()}
            t_up, t_fore = sensors[UPPER].truth, sensors[FORE].truth
            if t_up is not None and t_fore is not None:
                truth_pos = {k: v[0].copy() for k, v in pl.limb.pose(t_up, t_fore).positions.items()}
        elif UPPER in sensors and FORE in sensors:
            pos, seg = _uncalibrated_arm(pl.limb, sensors[UPPER].quat, sensors[FORE].quat)
        return Snapshot(
            seq=self._seq, t=pl.t, arrival_wall=time.time(), sensors=sensors,
            calibrated=pl.pose is not None, angles=angles, unreliable=unrel, positions=pos, segments=seg,
            truth_positions=truth_pos, history=_player_history(pl), stats=None,
            params=dict(pl.params), recording=None, processed=sum(tr.t.size for tr in pl.tracks.values()),
            messages=tuple(self._messages), calibration_state="", timeline=pl.timeline(),
        )


def _uncalibrated_arm(limb: UpperLimb, q0: FloatArray, q1: FloatArray) -> tuple[dict[str, FloatArray],
                                                                                dict[str, FloatArray]]:
    """Before calibration the arm hangs from the sensors' own orientations (−Y down each segment)."""
    y = np.array([0.0, 1.0, 0.0])
    elbow = -limb.upper_arm_length * qt.rotate(q0, y)
    wrist = elbow - limb.forearm_length * qt.rotate(q1, y)
    pos = {"shoulder": np.zeros(3), "elbow": elbow, "wrist": wrist,
           "hand": wrist - limb.hand_length * qt.rotate(q1, y)}
    return pos, {"humerus": q0, "forearm": q1}


def _player_history(pl: SessionPlayer) -> dict[str, FloatArray]:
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
