"""The live pipeline: one background thread from the source to immutable snapshots.

    source ──MargSample──▶ one AGOF per sensor ──▶ UpperLimb ──▶ Frame (60 Hz) / Snapshot (≤ 10 Hz)
                                                        └──────────────────▶ recorder

One owner: the pipeline thread is the only writer of filter, limb and calibration state, and it writes
every file the live app writes (recordings, sensor calibrations, exports). The GUI posts requests
(parameters, connect, calibrate, record, save, export) that the thread applies between two batches of
samples, and reads immutable copies: :meth:`Pipeline.frame` (poses and a few numbers, built once per
batch, for the 60 Hz scene), :meth:`Pipeline.snapshot` (everything the panels show) and
:meth:`Pipeline.history` (the plots' last 10 s, copied only when asked).

A *run* starts with every source (board, simulator, replay): filters, limb calibration, history, the
recorder's time base and the timeline begin together, and every frame and snapshot carries the run's
id. Nothing of an earlier run leaks into a later one unless the user keeps it on purpose
(``connect(…, keep_calibration=True)``, or the sensor calibrations saved in the calibrations folder).
"""

from __future__ import annotations

import collections
import dataclasses
import math
import queue
import re
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from agof_viz import offline, validity
from agof_viz import quaternion as qt
from agof_viz.calibration import CalibrationError, SensorCalibration, load_calibrations
from agof_viz.core import FORE, UPPER, MargSample, sensor_name
from agof_viz.filters.agof import Agof, AgofParams
from agof_viz.filters.fields import describe
from agof_viz.filters.streaming import PEERS, StreamingFilter, available_peers
from agof_viz.joints import (
    ACQUIRED_SIGMA,
    CONVERGED,
    HEADING_DRIFT,
    Joint,
    JointTracker,
    joint_quat,
)
from agof_viz.joints import compiled as joints_compiled
from agof_viz.limb import UpperLimb, calibrate_through_joint, facing_of
from agof_viz.pipeline.jobs import NPoseJob, SensorCalibrationJob, SensorCalibrationKind, compose
from agof_viz.pipeline.recorder import LiveRecorder
from agof_viz.pipeline.views import (
    HISTORY_RATE,
    HISTORY_SECONDS,
    SERIES,
    Frame,
    History,
    JointView,
    SensorView,
    Snapshot,
    frame_of_player,
    player_history,
    pose_row,
    uncalibrated_arm,
)
from agof_viz.player import SessionPlayer
from agof_viz.recording import EXPORTS, RecordingInfo, free_session, session_paths
from agof_viz.sources import is_simulator_url, open_source
from agof_viz.sources.files import is_recording_path
from agof_viz.sources.source import ThreadedSource
from agof_viz.validity import STALE_AFTER, Reason

if TYPE_CHECKING:
    from agof_viz.sources.simulator import Disturbances

__all__ = ["COMPARE_LABELS", "COMPARE_MODES", "FORE", "HISTORY_RATE", "HISTORY_SECONDS", "SERIES", "UPPER",
           "Frame", "Pipeline", "SensorView", "Snapshot", "compare_choices", "recording_path"]

FloatArray = npt.NDArray[np.float64]
Clock = Callable[[], float]
SourceUrl = str | Sequence[str]

NAMES_REFRESH = 1.0  # s of clock time between two reads of the source's sensor names
STALE_REFRESH = 0.1
"""s of clock time between two frames while a sensor sends nothing (its age, and the angles' validity, move
on without samples)."""
NPOSE_BETTER = 0.8
"""The N-pose is derived again with the elbow constraint's turn whenever it knows the relative heading
of the N-pose's instant this much better (a factor on the standard deviation) …"""
NPOSE_AXIS_MOVED = math.radians(1.0)
"""… and, without magnetometers, whenever the elbow's flexion axis (the facing) moved this far …"""
NPOSE_FACING_AGAIN = 30.0
"""… or this many seconds after the last time (which way the elbow flexes, forward or backward, is told
again on the motion since)."""
COMPARE_MODES: dict[str, Callable[[], StreamingFilter]] = {k: p.make for k, p in PEERS.items()}
"""Filters the A/B comparison can run beside the one being tuned (installed or not: see
:func:`compare_choices`): AGOF's paper mode, vqf and Madgwick (``agof_viz.filters.streaming``)."""
COMPARE_LABELS = {k: p.label for k, p in PEERS.items()}
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\- ]{0,99}$")


def _check_stem(stem: str, name: str) -> None:
    """The one rule for a file name the GUI gives: a safe stem (letters, digits, spaces, '-', '_', '.'; no
    folders, no '..') that does not end like a session's own files; ValueError naming ``name`` if not."""
    if not stem or "/" in stem or "\\" in stem or ".." in stem or not _SAFE_NAME.match(stem):
        raise ValueError(f"file name {name!r} not allowed: use letters, digits, spaces, '-', '_' or '.', "
                         "no folders (recordings always go into the recordings folder)")
    if stem.lower().endswith((".estimates", ".angles")):  # would read as another session's file
        raise ValueError(f"file name {name!r} not allowed: it ends like a session's own files "
                         "(.estimates, .angles)")


def recording_path(folder: Path, name: str) -> Path:
    """Where a recording called ``name`` goes (its raw ``.csv``; the session's other files sit beside it):
    always inside ``folder`` (or ValueError saying why)."""
    base = name.strip()
    if base.lower().endswith(".csv"):
        base = base[:-4]
    _check_stem(base, name)
    path = (folder / f"{base}.csv").resolve()
    if path.parent != folder.resolve():
        raise ValueError(f"file name {name!r} would leave the recordings folder")
    return path


UPLOAD_MAX = 50 * 1024 * 1024
"""Bytes: the largest recording the viewer takes as an upload (a browser upload is for small files)."""
UPLOAD_SUFFIXES = (".csv", ".mat", ".hdf5", ".h5")


def upload_path(folder: Path, name: str) -> Path:
    """Where an uploaded recording called ``name`` goes: inside ``folder``, under the name's own safe stem
    and suffix (one of ``UPLOAD_SUFFIXES``), never over an existing file (``name-1.csv``, … instead); a
    ValueError says why a name is refused."""
    base = Path(name.strip().replace("\\", "/")).name  # a browser may send a path: keep the file name
    stem, suffix = Path(base).stem, Path(base).suffix.lower()
    if suffix not in UPLOAD_SUFFIXES:
        raise ValueError(f"{name!r} is not a recording ({', '.join(UPLOAD_SUFFIXES)})")
    _check_stem(stem, name)
    root = folder.resolve()
    path, k = root / f"{stem}{suffix}", 0
    while path.exists():
        k += 1
        path = root / f"{stem}-{k}{suffix}"
    if path.parent != root:
        raise ValueError(f"file name {name!r} would leave the recordings folder")
    return path


def compare_choices() -> dict[str, str]:
    """The comparisons on offer, mode → label: those of :data:`COMPARE_MODES` whose package is installed
    (vqf and Madgwick come from the ``peers`` extra)."""
    return {k: p.label for k, p in available_peers().items()}


def _url_text(url: SourceUrl) -> str:
    return url if isinstance(url, str) else " + ".join(url)


class Pipeline:
    """Source → filters → limb → frames and snapshots, in one background thread.

    ``auto_calibrate`` does the N-pose calibration by itself in the first still second of each run
    (default: for the simulator, whose script starts in the N-pose). ``clock`` is the monotonic clock of
    countdowns, replay speed and a silent sensor's age (injectable, so tests run on their own time).
    ``stale_after``: s without a sample before a sensor is lost (:mod:`agof_viz.validity`): its rate is
    not shown, the angles that depend on it are invalid, and the elbow constraint takes the silence as a
    gap."""

    def __init__(self, source_url: SourceUrl = "sim://arm", *, params: AgofParams | None = None,
                 limb: UpperLimb | None = None, recordings: str | Path = "recordings",
                 calibrations: str | Path = "calibration",
                 auto_calibrate: bool | None = None, facing: float = 0.0, timeline: bool = True,
                 open_fn: Callable[..., ThreadedSource] = open_source, clock: Clock = time.monotonic,
                 joint: Joint | None = "2d", use_magnetometer: bool = True,
                 stale_after: float = STALE_AFTER, **source_options: object) -> None:
        if not stale_after > 0:
            raise ValueError(f"stale_after must be > 0 s, got {stale_after}")
        self.stale_after = float(stale_after)
        self._open = open_fn
        self._clock = clock
        self._source_options = dict(source_options)
        self._url: SourceUrl = source_url
        self._base_params = params or AgofParams.recommended()
        self._params: dict[int, AgofParams] = {}  # per sensor, where one is tuned alone
        self.limb = limb or UpperLimb()
        self.facing = facing
        self.recordings = Path(recordings)
        self._uploaded: str | None = None
        self._upload_lock = threading.Lock()
        self.calibrations_dir = Path(calibrations)
        self._calibrations: dict[str, SensorCalibration] = {}
        if self.calibrations_dir.is_dir():  # saved calibrations are loaded at start
            self._calibrations = dict(load_calibrations(self.calibrations_dir, strict=False))
        self._auto_setting = auto_calibrate
        self._auto = False  # this run calibrates itself (set per run)
        self._live_params: tuple[AgofParams, dict[int, AgofParams]] | None = None
        self._compare_mode: str | None = None  # the A/B comparison filter (a setting: kept across runs)
        self._joint_mode: Joint | None = joint  # the elbow constraint (a setting); None: off
        self._joint_ready = joints_compiled()  # its kernel loads beside the app, never in the way
        self._use_mag = use_magnetometer
        self.timeline = timeline  # recordings open on a timeline (else they stream like a board)
        self._requests: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self._lock = threading.RLock()  # the pipeline thread holds it per batch; readers take it
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pipeline", daemon=True)
        self._messages: collections.deque[str] = collections.deque(maxlen=8)
        self._feedback: dict[str, str] = {}
        self._recorder = LiveRecorder(self._message)
        self._request_id = 0
        self._applied_request = 0
        self._id_lock = threading.Lock()
        self._seq = 0
        self._run_id = 0
        self.cpu_seconds = 0.0
        self._source: ThreadedSource | None = None
        self._player: SessionPlayer | None = None
        self._reset_run_state()

    def _reset_run_state(self) -> None:
        """Everything a run owns, new."""
        self._filters: dict[int, Agof] = {}
        self._compare: dict[int, StreamingFilter] = {}  # the A/B comparison per sensor, same samples
        self._latest: dict[int, MargSample] = {}
        self._arrived: dict[int, float] = {}  # per sensor, the clock when its last sample was processed
        self._upper_held = False  # the elbow constraint's last step had the upper arm's sample held (stale)
        self._stale_shown = -math.inf  # the clock when a frame last showed a silent sensor's age
        self._mag_seen: set[int] = set()  # sensors that gave a magnetometer reading this run
        self._timed: list[tuple[float, int, Callable[[], None]]] = []  # requests due at a sample time
        self._t0: float | None = None  # the run's first sample time (what those times count from)
        self._norths_trusted = True  # the constraint's view of the norths, as last said
        self._tracker: JointTracker | None = None  # the elbow constraint of this run's pair
        self._joint_q: FloatArray | None = None  # the forearm orientation it gives (None: none yet)
        self._joint_view: JointView | None = None  # built from the two below when read
        self._joint_var = math.inf
        self._joint_turn: FloatArray | None = None  # what the constraint does to the forearm's own filter
        self._npose_basis: tuple[FloatArray, FloatArray, float, float] | None = None
        """The last N-pose: both sensors' own mean orientations, the facing given and its sample time."""
        self._npose_turn: FloatArray | None = None
        """The constraint's turn the limb calibration was derived with (None: not yet) …"""
        self._npose_var = math.inf
        """… what it told of the N-pose's relative heading (rad²) …"""
        self._npose_axis: FloatArray | None = None
        """… and, without magnetometers, the elbow's flexion axis its facing came from …"""
        self._npose_at = -math.inf
        """… at this sample time."""
        self._names: dict[int, str] = {}
        self._names_read = -math.inf
        self._hist = History()
        self._processed = 0
        self._arrival_wall = 0.0
        self._cal: NPoseJob | None = None
        self._cal_state = ""
        self._sensor_cal: SensorCalibrationJob | None = None
        self._sensor_cal_state = ""
        self._frame: Frame | None = None
        self._calibrated_at: float | None = None
        """Sample time from which the limb calibration holds (-inf: kept from the previous run)."""
        self._player_frame: tuple[int, Frame] | None = None

    # --- life cycle -------------------------------------------------------------------------------
    def start(self) -> Pipeline:
        self._connect(self._url)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        if self._source is not None:
            self._source.close()
        self._stop_recording("the app closed")

    # --- requests from the GUI (any thread) ------------------------------------------------------------
    def _next_id(self) -> int:
        with self._id_lock:
            self._request_id += 1
            return self._request_id

    def set_params(self, params: AgofParams, sensor: int | None = None, *, origin: str = "") -> int:
        """New parameters for one sensor, or for both (``None``), from the next sample on; the filters keep
        their state. Returns the request's id (``Snapshot.applied_request`` reaches it once applied)."""
        if not isinstance(params, AgofParams):
            raise TypeError("params must be an AgofParams")
        rid = self._next_id()
        self._requests.put(lambda: self._apply_params(lambda _old: params, sensor, rid, {}, origin))
        return rid

    def change_params(self, changes: Mapping[str, object], sensor: int | None = None, *,
                      origin: str = "") -> int:
        """Change some fields of the parameters in force (for ``sensor``, or for both with ``None``), as the
        pipeline has them when it applies the request; the answer is in ``Snapshot.feedback['filter']``,
        naming ``origin`` (e.g. the browser tab) when given: every tab shows who changed what."""
        rid = self._next_id()
        wanted = dict(changes)
        self._requests.put(lambda: self._apply_params(lambda old: old.replace(**wanted), sensor, rid, wanted,
                                                      origin))
        return rid

    def _apply_params(self, make: Callable[[AgofParams], AgofParams], sensor: int | None, rid: int,
                      changes: Mapping[str, object], origin: str = "") -> None:
        try:
            current = self._base_params if sensor is None else self._params.get(sensor, self._base_params)
            try:
                new = make(current)
            except (ValueError, TypeError) as exc:
                self._reply("filter", f"Not applied: {exc}")
                return
            with self._lock:
                if sensor is None:
                    self._base_params = new
                    self._params.clear()
                    targets = list(self._filters)
                else:
                    self._params[sensor] = new
                    targets = [sensor]
                for sid in targets:
                    if sid in self._filters:
                        self._filters[sid].params = new
                self._seq += 1
            t = max((s.t for s in self._latest.values()), default=None)
            if t is not None:
                self._recorder.params_changed(t, sensor, new)
            what = "both sensors" if sensor is None else self._sensor_name(sensor)
            self._reply("filter", f"Applied to {what}" + (f": {describe(changes)}" if changes else "")
                        + (f" (set from {origin})" if origin else ""))
            if self._player is not None:
                with self._lock:  # the message with the new estimates: a reader never sees one alone
                    seconds = self._player.refilter(new, sensor)
                    self._seq += 1
                    self._message(f"re-filtered the whole recording in {seconds:.2f} s")
        finally:
            self._applied_request = max(self._applied_request, rid)

    def params(self, sensor: int | None = None) -> AgofParams:
        """Parameters in force for ``sensor`` (or the shared ones)."""
        with self._lock:
            return self._base_params if sensor is None else self._params.get(sensor, self._base_params)

    @property
    def joint(self) -> Joint | None:
        """The elbow constraint in use: '2d' (the elbow's flexion and pronation), '1d', '3d', or None."""
        return self._joint_mode

    @property
    def use_magnetometer(self) -> bool:
        return self._use_mag

    @property
    def joint_ready(self) -> bool:
        """The elbow constraint's compiled kernel is loaded (see :func:`agof_viz.joints.compiled`)."""
        return self._joint_ready.is_set()

    def set_joint(self, joint: Joint | None) -> None:
        """Track the upper-arm/forearm pair with this joint constraint from now on (None: each sensor
        alone); the constraint starts afresh."""
        if joint not in (None, "1d", "2d", "3d"):
            raise ValueError(f"joint must be '1d', '2d', '3d' or None, not {joint!r}")

        def apply() -> None:
            self._joint_mode = joint
            self._tracker, self._joint_q, self._joint_view = None, None, None
            if self._player is not None:
                self._player.set_joint(joint)
            elif joint is None and self._npose_basis is not None and self._npose_turn is not None:
                # the arm goes back to the forearm's own filter: the N-pose as it was taken, unturned
                q_u, q_f, facing, _ = self._npose_basis
                self.limb.calibrate_static(q_u, q_f, facing=facing)
                self._recorder.sidecar(limb=self.limb)
            self._npose_turn, self._npose_var, self._npose_axis = None, math.inf, None
            self._seq += 1
            self._message("elbow constraint " + ("off" if joint is None else f"on ({joint})"))

        self._requests.put(apply)

    def _post(self, apply: Callable[[], None], at: float | None = None) -> None:
        """Hand ``apply`` to the thread: between two batches, or (``at``, s of sample time since this run's
        first sample) just before the first sample at or after that time (a scripted session, a test on
        sample time)."""
        if at is None:
            self._requests.put(apply)
        else:
            def schedule() -> None:
                self._timed.append((at, len(self._timed), apply))
                self._timed.sort(key=lambda item: item[:2])

            self._requests.put(schedule)

    def set_use_magnetometer(self, use: bool, at: float | None = None) -> None:
        """Use the magnetometers (9D) or not (6D: indoors, near iron), now or ``at`` a sample time. Off:
        each filter goes on from its orientation without them (its earth frame continues and drifts
        slowly about the vertical), so the limb calibration stands; the constraint stops trusting the
        norths. On: the filters restart referenced to north (their frames turn), so the arm needs a new
        N-pose (taken by itself where the run calibrates itself)."""
        def apply() -> None:
            use_mag = bool(use)
            if use_mag == self._use_mag:
                return
            self._use_mag = use_mag
            self._seq += 1
            if not use_mag:
                if self._tracker is not None:
                    self._tracker.magnetometers = False
                self._joint_view = None
                self._message("magnetometers off: the arm's heading drifts slowly; the joint angles stay "
                              "right with the elbow constraint")
                return
            for f in self._filters.values():
                f.reset()
            self._tracker, self._joint_q, self._joint_view = None, None, None
            if self.limb.calibration is not None:
                self._recorder.pose_arm()  # the angle rows so far are the old calibration's
                self.limb.calibration = None
                self._npose_basis, self._npose_turn, self._npose_axis = None, None, None
                self._npose_var = math.inf
                self._auto = self._calibrates_itself()
            self._message("magnetometers on: the filters restart referenced to north; take the N-pose again")

        self._post(apply, at)

    def reset_filters(self) -> None:
        def apply() -> None:
            for f in self._filters.values():
                f.reset()
            self._compare = {}  # the comparison restarts with them
            self._reply("filter", "Filters reset: they initialise again from the next still second.")

        self._requests.put(apply)

    def connect(self, url: SourceUrl, *, keep_calibration: bool = False, **options: object) -> None:
        """Start a new run on ``url`` (a port, URL, recording, sim://, or two ports for two boards: upper
        arm first); errors show in the snapshot. ``keep_calibration`` carries the limb calibration over
        (said in the messages); otherwise the new run is calibrated anew."""
        def apply() -> None:
            self._source_options = dict(options)
            self._connect(url, keep_calibration=keep_calibration)

        self._requests.put(apply)

    def disconnect(self) -> None:
        def apply() -> None:
            with self._lock:
                what = (self._source.url if self._source is not None
                        else self._player.path.name if self._player is not None else None)
                self._close_source()
                self._new_run()
            text = f"disconnected from {what}" if what else "nothing to disconnect"
            self._message(text)
            self._reply("source", text)

        self._requests.put(apply)

    def set_disturbances(self, **changes: object) -> None:
        """Switch the simulator's disturbances (magnet, shake, bias step, gyro range; see
        ``agof_viz.sources.simulator.Disturbances``) while it runs; the answer is in
        ``feedback['disturbances']``."""
        def apply() -> None:
            control = getattr(self._source, "set_disturbances", None)
            if control is None:
                self._reply("disturbances", "Disturbances are for the simulator: this source is a real one.")
                return
            try:
                now = control(**changes)
            except (TypeError, ValueError) as exc:
                self._reply("disturbances", f"Not applied: {exc}")
                return
            on = [f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}"
                  for k, v in dataclasses.asdict(now).items()
                  if v not in (0, 0.0, None, (0.0, 0.0, 0.0)) and k not in ("magnet_distance", "shake_hz")]
            self._reply("disturbances", "Simulator disturbances: " + (", ".join(on) if on else "none"))

        self._requests.put(apply)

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
                self._compare_mode, self._compare = mode, {}
                self._frame = None
                self._seq += 1
            if self._player is not None:
                self._player_compare(mode)
            else:
                self._reply("filter", f"A/B comparison: {COMPARE_LABELS[mode]}" if mode
                            else "A/B comparison off")

        self._requests.put(apply)

    def _player_compare(self, mode: str | None) -> None:
        """The comparison over the whole replayed recording, in batch (``offline.estimate_peer``), beside
        the pipeline thread (Madgwick in Python takes ≈ 0.1 ms a sample); attached by a request once done,
        if the recording and the choice are still the same."""
        pl = self._player
        if pl is None:
            return
        with self._lock:
            pl.set_compare(None)
            self._seq += 1
        if mode is None:
            self._reply("filter", "A/B comparison off")
            return
        label = COMPARE_LABELS[mode]
        self._reply("filter", f"A/B comparison: computing {label} over the recording…")

        def job() -> None:
            start = time.perf_counter()
            try:
                estimates = offline.estimate_peer(pl.trial, mode)
            except Exception as exc:  # whatever went wrong, the answer must not stay "computing…"
                self._reply("filter", f"A/B comparison not computed: {exc}")
                return
            seconds = time.perf_counter() - start

            def attach() -> None:
                if self._player is not pl or self._compare_mode != mode:
                    return  # another recording or another choice since
                with self._lock:
                    pl.set_compare(mode, estimates)
                    self._seq += 1
                self._reply("filter", f"A/B comparison: {label} over the whole recording "
                                      f"(computed in {seconds:.2f} s)")

            self._requests.put(attach)

        threading.Thread(target=job, name="compare", daemon=True).start()

    def disturbances(self) -> Disturbances | None:
        """The simulator's disturbances in force (None for other sources)."""
        return getattr(self._source, "disturbances", None)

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

    # --- calibrations -------------------------------------------------------------------------------------
    def calibrate_npose(self, countdown: float = 3.0, duration: float = 2.0,
                        facing: float | None = None, at: float | None = None) -> None:
        """Start an N-pose calibration: ``countdown`` s to get into the pose, then ``duration`` s still; now
        (on the pipeline's clock), or ``at`` s of sample time into the run (``launch.py --npose-after``: the
        countdown and the hold then run on sample time too)."""
        def apply() -> None:
            if self._player is not None:
                self._cal_state = ("N-pose is for a live source: a replayed recording is calibrated on its "
                                   "recorded N-pose (or its first still second)")
                self._message(self._cal_state)
                return
            facing_deg = self.facing if facing is None else facing
            if at is None:
                self._cal = NPoseJob(self._clock() + countdown, duration, facing_deg)
            else:
                start = (self._t0 or 0.0) + at + countdown
                self._cal = NPoseJob(start, duration, facing_deg, sample_clock=True)
            self._cal_state = f"N-pose in {countdown:.0f} s: get into the pose"
            self._message(self._cal_state)

        self._post(apply, at)

    def set_calibrations(self, calibrations: Mapping[str, SensorCalibration]) -> None:
        """Apply sensor calibrations (by sensor name) from now on; the filters restart, so a bias they had
        learned is not subtracted twice."""
        self._requests.put(lambda: self._apply_calibrations(dict(calibrations), "calibrations applied"))

    def load_calibrations(self) -> None:
        """Read the calibrations folder and apply what it holds (by sensor name)."""
        def apply() -> None:
            try:
                loaded = load_calibrations(self.calibrations_dir) if self.calibrations_dir.is_dir() else {}
            except CalibrationError as exc:
                self._reply("calibration", "Not loaded: " + "; ".join(exc.reasons))
                return
            if not loaded:
                self._reply("calibration", f"No calibration files in {self.calibrations_dir}.")
                return
            self._apply_calibrations(dict(loaded), "loaded and applied")

        self._requests.put(apply)

    def _apply_calibrations(self, calibrations: dict[str, SensorCalibration], what: str) -> None:
        with self._lock:
            self._calibrations = calibrations
            if self._source is not None:
                self._source.set_calibrations(dict(calibrations))
            for f in self._filters.values():
                f.reset()
            self._compare = {}  # the comparison restarts with them
        text = f"{what}: {', '.join(sorted(calibrations)) or 'none'} (the filters restart)"
        self._reply("calibration", text)
        self._message(text)

    def save_learned_bias(self) -> None:
        """Save the gyro bias each filter has learned, on top of the calibration already applied (whose
        magnetometer model is kept), one JSON per sensor in the calibrations folder, and apply it."""
        def apply() -> None:
            saved, problems = [], []
            for sid, f in sorted(self._filters.items()):
                name = self._sensor_name(sid)
                if not f.initialised:
                    problems.append(f"{name}: filter not initialised yet")
                    continue
                base = self._calibrations.get(name) or SensorCalibration.identity(name, sid)
                cal = compose(base, gyr_bias=f.bias)
                cal = replace(cal, quality={**cal.quality, "gyr_bias_from": "AGOF estimate"})
                try:
                    path = cal.save(self.calibrations_dir)
                except (CalibrationError, OSError) as exc:
                    problems.append(f"{name}: not saved: {exc}")
                    continue
                self._calibrations[name] = cal
                saved.append(path.name)
            if saved:
                with self._lock:
                    if self._source is not None:
                        self._source.set_calibrations(dict(self._calibrations))
                    for f in self._filters.values():
                        f.reset()
                    self._compare = {}  # the comparison restarts with them
            text = (f"Saved {', '.join(saved)} in {self.calibrations_dir} and applied (the filters restart)."
                    if saved else "Nothing saved.")
            if problems:
                text += " " + "; ".join(problems)
            self._reply("calibration", text)
            self._message(text)

        self._requests.put(apply)

    def start_sensor_calibration(self, kind: SensorCalibrationKind, sensor: int) -> None:
        """Collect raw samples of ``sensor`` for a 'gyro_bias' (hold still; finishes by itself) or a
        'magnetometer' fit (rotate in every direction, then :meth:`finish_sensor_calibration`)."""
        job = SensorCalibrationJob.start(kind, sensor)  # ValueError at once for an unknown kind

        def apply() -> None:
            self._sensor_cal = job
            self._sensor_cal_state = job.first_state

        self._requests.put(apply)

    def finish_sensor_calibration(self, cancel: bool = False) -> None:
        """Fit and save the magnetometer calibration being collected (or drop it with ``cancel``)."""
        def apply() -> None:
            job, self._sensor_cal = self._sensor_cal, None
            if job is None:  # nothing under way: say so (a button that does nothing says nothing)
                self._sensor_cal_state = (
                    "nothing to cancel: no sensor calibration is under way" if cancel else
                    "nothing to fit: press “Magnetometer: collect” first, then rotate the sensor slowly "
                    "through every direction")
                return
            if cancel:
                self._sensor_cal_state = "sensor calibration cancelled"
            elif job.kind == "magnetometer":
                try:
                    self._save_sensor_calibration(job.sensor, mag=job.estimator.fit())  # type: ignore[union-attr]
                except CalibrationError as exc:
                    self._sensor_cal_state = "magnetometer fit refused: " + "; ".join(exc.reasons)
            else:
                self._sensor_cal_state = "gyro bias not finished: hold still for the whole window"

        self._requests.put(apply)

    def _save_sensor_calibration(self, sid: int, gyr_bias: FloatArray | None = None,
                                 mag: object = None) -> None:
        """Compose the new result with what is already applied at the source edge, save, and apply."""
        name = self._sensor_name(sid)
        base = self._calibrations.get(name) or SensorCalibration.identity(name, sid)
        cal = compose(base, gyr_bias=gyr_bias, mag=mag)
        try:
            path = cal.save(self.calibrations_dir)
        except (CalibrationError, OSError) as exc:
            self._sensor_cal_state = f"calibration not saved: {exc}"
            return
        with self._lock:
            self._calibrations[name] = cal
            if self._source is not None:
                self._source.set_calibrations(dict(self._calibrations))
            if sid in self._filters:
                self._filters[sid].reset()
                self._compare.pop(sid, None)
        what = "gyro bias" if gyr_bias is not None else "magnetometer"
        self._sensor_cal_state = f"{what} calibration of {name} saved to {path.name} and applied"
        self._message(self._sensor_cal_state)

    def calibrations(self) -> dict[str, SensorCalibration]:
        """The sensor calibrations in force (a copy)."""
        with self._lock:
            return dict(self._calibrations)

    # --- recording and export ---------------------------------------------------------------------------
    def upload_recording(self, name: str, content: bytes) -> None:
        """Save a recording uploaded from the browser into the recordings folder (the GUI writes nowhere
        else), so that it can be chosen and replayed; the answer ("source" feedback) names the file. Too
        large, a bad name or a full disk is refused with the reason and leaves nothing behind. Written
        beside the pipeline thread, as an export is: up to ``UPLOAD_MAX`` bytes must not stall the samples;
        one upload at a time, so two of one name never pick the same free name."""
        def job() -> None:
            try:
                if len(content) > UPLOAD_MAX:
                    raise ValueError(f"{len(content) / 1e6:.1f} MB is more than an upload takes "
                                     f"({UPLOAD_MAX / 1e6:.0f} MB): copy it into {self.recordings}")
                if not content:
                    raise ValueError("the file is empty")
                with self._upload_lock:
                    self.recordings.mkdir(parents=True, exist_ok=True)
                    path = upload_path(self.recordings, name)
                    part = path.with_name(path.name + ".part")
                    try:
                        part.write_bytes(content)
                        part.replace(path)
                    finally:
                        part.unlink(missing_ok=True)
            except (ValueError, OSError) as exc:
                self._reply("source", f"Upload refused: {exc}")
                return
            self._reply("source", f"Uploaded {path.name} ({len(content) / 1e3:.0f} kB) to the recordings "
                                  "folder: Connect to replay it")
            with self._lock:
                self._uploaded = path.name

        threading.Thread(target=job, name="upload", daemon=True).start()

    def uploaded(self) -> str | None:
        """The file name of the last upload saved (None before one)."""
        with self._lock:
            return self._uploaded

    def start_recording(self, name: str) -> Path:
        """Start the session ``recordings/<name>`` (docs/recording-format.md) and return its raw ``.csv``
        (ValueError for a bad name: what the GUI names never lands outside the recordings folder). Never
        over another session: a name that is taken becomes the next free one (``name-2``, …), which is
        returned and said in the answer."""
        path = recording_path(self.recordings, name)
        self._request_recording(path, mkdir=True)
        return free_session(path).raw

    def record_to(self, path: str | Path, *, seconds: float | None = None, next_free: bool = True) -> Path:
        """Start a session at any ``path`` (``NAME`` or one of its files; the folder must exist) and return
        its raw ``.csv``: for the command line, whose user names the files. The GUI goes through
        :meth:`start_recording`'s name check instead. ``seconds``: stop by itself after this much sample
        time from the session's first sample. Never over another session: the next free name with
        ``next_free`` (returned), else refused ("cannot record: …")."""
        if seconds is not None and not seconds > 0:
            raise ValueError(f"seconds must be > 0, got {seconds}")
        raw = session_paths(Path(path).expanduser().absolute()).raw
        self._request_recording(raw, seconds=seconds, next_free=next_free)
        return free_session(raw).raw if next_free else raw

    def _request_recording(self, path: Path, *, mkdir: bool = False, seconds: float | None = None,
                           next_free: bool = True) -> None:
        def apply() -> None:
            if self._player is not None:  # a replayed recording is already on disk
                text = "not recording: a replayed recording is already saved; export it instead"
            else:
                try:
                    if mkdir:
                        self.recordings.mkdir(parents=True, exist_ok=True)
                    text = self._recorder.start(path, source=_url_text(self._url),
                                                sensors=self._sensor_names(), calibrations=self._calibrations,
                                                limb=self.limb, seconds=seconds, next_free=next_free)
                except OSError as exc:
                    text = f"cannot record: {exc}"
            self._reply("recording", text)
            self._message(text)

        self._requests.put(apply)

    def stop_recording(self) -> None:
        def apply() -> None:
            if not self._stop_recording():
                self._reply("recording", "Nothing was recording.")

        self._requests.put(apply)

    def _stop_recording(self, reason: str = "") -> bool:
        stopped = self._recorder.stop(reason, sensors={**self._recorder_sensors(), **self._sensor_names()},
                                      calibrations=self._calibrations, limb=self.limb)
        if stopped:
            info = self._recorder.info()
            self._reply("recording", (f"Saved {info.paths.raw.name}" if info is not None else "Saved.") + (
                f" ({reason})" if reason else ""))
        return stopped

    def _recorder_sensors(self) -> dict[int, str]:
        w = self._recorder.writer
        return dict(w.sensors) if w is not None else {}

    def recording_info(self) -> RecordingInfo | None:
        """What the session being recorded, or else the last one, has written (None before any)."""
        with self._lock:
            return self._recorder.info()

    def export(self, to: str, units: str = "m") -> None:
        """Export the recording on the timeline, else the last one recorded, as ``to`` (``agof_viz.export
        .FORMATS``) into the recordings folder; runs beside the pipeline thread, answers in
        ``Snapshot.feedback['export']``."""
        def apply() -> None:
            from agof_viz.export import export_session

            info = self._recorder.info()
            if self._player is not None:
                source: Path | None = self._player.path
            elif info is not None and not info.active:
                source = info.paths.raw
            elif info is not None:
                self._reply("export", "Not exported: stop the recording first.")
                return
            else:
                source = None
            if source is None:
                self._reply("export", ("Nothing to export: record a session or open one on the timeline "
                                            "first."))
                return
            folder = self.recordings.resolve()
            out = None if source.resolve().parent == folder else folder / EXPORTS  # exports/ beside it
            options: dict[str, object] = {}
            shown = list(self._player.params.values()) if self._player is not None else []
            if self._player is not None and shown and all(p == shown[0] for p in shown) and not all(
                    e.recorded for e in self._player.estimates.values()):
                options["params"] = shown[0]  # what the timeline shows, not what was recorded
            self._reply("export", f"Exporting {source.name} as {to}…")

            def job() -> None:
                notes: list[str] = []
                try:
                    (folder / EXPORTS).mkdir(parents=True, exist_ok=True)
                    path = export_session(source, to, out, units=units, log=notes.append,  # type: ignore[arg-type]
                                          **options)  # type: ignore[arg-type]
                except Exception as exc:  # whatever went wrong, the answer must not stay "Exporting…"
                    self._reply("export", f"Not exported: {exc}")
                    return
                self._reply("export", f"Exported {path.name} into {path.parent}." + "".join(
                    f" {n}" for n in notes[-3:]))

            threading.Thread(target=job, name="export", daemon=True).start()

        self._requests.put(apply)

    def note(self, text: str) -> None:
        """Show a line among the GUI's messages (from any thread)."""
        self._message(text)

    # --- runs ---------------------------------------------------------------------------------------------
    def _message(self, text: str) -> None:
        with self._lock:
            self._messages.append(text)

    def _reply(self, topic: str, text: str) -> None:
        """The answer to the last request of ``topic`` (shown next to its controls)."""
        with self._lock:
            self._feedback[topic] = text

    def _close_source(self) -> None:
        if self._source is not None:
            self._source.close()
        if self._player is not None and self._live_params is not None:  # back to the live settings
            self._base_params, self._params = self._live_params
            self._live_params = None
        self._source = self._player = None

    def _new_run(self, keep_calibration: bool = False) -> None:
        """A new run: filters, limb calibration, history, recorder and timeline begin together."""
        self._stop_recording("a new source started a new run")
        kept = self.limb.calibration if keep_calibration else None
        self.limb.calibration = kept
        self._reset_run_state()
        if kept is not None:
            self._calibrated_at = -math.inf
        self._run_id += 1
        self._seq += 1
        self._auto = self._calibrates_itself()
        if kept is not None:
            self._message("kept the limb calibration of the previous run")

    def _calibrates_itself(self) -> bool:
        """This run takes the N-pose by itself (the simulator's, unless told otherwise)."""
        simulated = isinstance(self._url, str) and is_simulator_url(self._url)
        return simulated if self._auto_setting is None else self._auto_setting

    def _connect(self, url: SourceUrl, keep_calibration: bool = False) -> None:
        with self._lock:  # a reader never sees the half-swapped state
            self._close_source()
            self._url = url
            self._new_run(keep_calibration)
            text = _url_text(url)
            if self.timeline and isinstance(url, str) and is_recording_path(url):
                self._open_player(url)
                return
            options = dict(self._source_options)
            if self._calibrations:
                options.setdefault("calibrations", dict(self._calibrations))
            try:
                self._source = self._open(url, **options)
                line = f"reading {text}"
            except (ValueError, OSError) as exc:
                line = f"cannot open {text}: {exc}"
        self._message(line)
        self._reply("source", line)

    def _open_player(self, url: str) -> None:
        """A recording on the timeline, paused at 0: its recorded estimates, else filtered whole with the
        parameters in force."""
        try:
            limb = UpperLimb(self.limb.side, self.limb.upper_arm_length, self.limb.forearm_length,
                             self.limb.hand_length)
            pl = SessionPlayer(url, self._base_params, limb, self.facing, self._joint_mode)
        except (ValueError, OSError) as exc:
            line = f"cannot open {url}: {exc}"
            self._message(line)
            self._reply("source", line)
            return
        self._player = pl
        # The sliders show (and change) the recording's own parameters while it is on the timeline; the
        # live settings come back with the next source.
        self._live_params = (self._base_params, dict(self._params))
        recorded = list(pl.params.values())
        if recorded and all(p == recorded[0] for p in recorded):
            self._base_params, self._params = recorded[0], {}
        else:
            self._params = dict(pl.params)
        line = (f"opened {pl.path.name} on the timeline: {pl.duration:.1f} s, {len(pl.tracks)} sensor(s), "
                f"ready in {pl.refilter_seconds:.2f} s")
        self._message(line)
        self._reply("source", line)
        for n in pl.notes:
            self._message(n)
        if self._compare_mode is not None:
            self._player_compare(self._compare_mode)

    # --- the thread --------------------------------------------------------------------------------
    def _run(self) -> None:
        cpu0 = time.thread_time()
        last = self._clock()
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
            now = self._clock()
            elapsed, last = now - last, now
            if self._player is not None:
                with self._lock:
                    if self._player.playing:
                        self._player.advance(elapsed)
                        self._seq += 1
                self._stop.wait(1.0 / 120.0)
            elif self._source is None:
                self._stop.wait(0.05)
            else:
                batch = self._source.read(timeout=0.02)
                if batch:
                    with self._lock:
                        self._process(batch)
                else:
                    self._silent(self._clock())
            self.cpu_seconds = time.thread_time() - cpu0

    def _sensor_name(self, sid: int) -> str:
        return self._names.get(sid) or sensor_name(sid)

    def _sensor_names(self) -> dict[int, str]:
        src = self._source
        if src is not None:
            self._names.update({sid: st.name for sid, st in src.stats.sensors.items()})
            self._names_read = self._clock()
        return dict(self._names)

    def _clock_ages(self) -> bool:
        """A silent sensor ages on the clock only while more may come (not once a file or a finite
        simulator has ended: its last samples are the data, not a lost sensor)."""
        src = self._source
        return src is not None and src.stats.state not in ("finished", "closed")

    def _ages(self, now: float) -> dict[int, float]:
        """Per sensor, s since its last sample: on sample time, how far the newest sample of any sensor is
        ahead of it; on the clock, how long ago its last sample came (when no sample comes at all)."""
        newest = max((s.t for s in self._latest.values()), default=math.nan)
        clock = self._clock_ages()
        out = {}
        for sid, s in self._latest.items():
            age = newest - s.t
            if clock and sid in self._arrived:
                age = max(age, now - self._arrived[sid])
            out[sid] = age
        return out

    def _silent(self, now: float) -> None:
        """No batch: while a sensor is silent for longer than ``stale_after``, a new frame every
        :data:`STALE_REFRESH` s (its age grows, its angles go invalid without a sample to trigger it)."""
        if now - self._stale_shown < STALE_REFRESH or not self._arrived or not self._clock_ages():
            return
        if any(now - t > self.stale_after for t in self._arrived.values()):
            with self._lock:
                self._stale_shown = now
                self._frame = None
                self._seq += 1

    def _joint_flags(self) -> tuple[bool, bool] | None:
        """The elbow constraint's (acquired, converged) for the angles' validity; None when it is off.
        While it is on but not tracking yet (a filter initialising, its kernel loading) it searches."""
        if self._joint_mode is None:
            return None
        tr = self._tracker
        if tr is None or self._joint_q is None:
            return False, False
        return tr.locked, tr.status == CONVERGED

    def _calibration_waits(self) -> bool:
        """6D: the limb calibration rests on the constraint (its turn, and the facing from the elbow's
        axis) and is not there yet: two own headings and a facing a 6D filter cannot know."""
        return self._tracker is not None and not self._tracker.magnetometers and not self._calibration_ready()

    def _params_in_force(self) -> tuple[AgofParams, dict[int, AgofParams]]:
        return self._base_params, dict(self._params)

    def _process(self, batch: list[MargSample]) -> None:
        """Filter every sample, pose the arm once per forearm sample (vectorised over the batch), record,
        and build the frame the scene reads."""
        wall = time.time()
        now = self._clock()
        if any(s.sensor not in self._names for s in batch) or now - self._names_read > NAMES_REFRESH:
            self._sensor_names()
        rec = self._recorder
        for s in batch:
            if self._t0 is None:
                self._t0 = s.t
            while self._timed and s.t - self._t0 >= self._timed[0][0]:
                self._timed.pop(0)[2]()
            prev = self._latest.get(s.sensor)
            f = self._filters.get(s.sensor)
            if f is None:
                f = self._filters[s.sensor] = Agof(self._params.get(s.sensor, self._base_params))
            mag = s.mag if self._use_mag else None
            if mag is not None:
                self._mag_seen.add(s.sensor)
            f.update(s.t, s.gyr, s.acc, mag)
            if self._compare_mode is not None:
                c = self._compare.get(s.sensor)
                if c is None:
                    c = self._compare[s.sensor] = COMPARE_MODES[self._compare_mode]()
                c.update(s.t, s.gyr, s.acc, mag)
            self._latest[s.sensor] = s
            q_arm = f.quat
            if s.sensor == FORE:
                q_arm = self._joint_sample(s, f, prev is not None and s.t - prev.t > self.stale_after)
            if rec.active:
                rec.sample(s, f.quat, f.bias, f.acc_rejected, f.mag_rejected, self._params_in_force,
                           self._sensor_names)
            if self._auto and self._cal is None:
                self._auto_calibration(s.t)
            if self._cal is not None and s.sensor in (UPPER, FORE):
                self._npose_sample(s, f.quat, now)
            if self._sensor_cal is not None and s.sensor == self._sensor_cal.sensor:
                self._sensor_calibration_sample(s, now)
            if s.sensor == FORE and rec.started and self.limb.calibration is not None \
                    and UPPER in self._filters:
                upper_lost = s.t - self._latest[UPPER].t > self.stale_after
                rec.arm(s.t, self._filters[UPPER].quat, q_arm,
                        (upper_lost, self._joint_flags(), not self._calibration_waits()))
            if self._hist.due(s.t) and s.sensor == max(self._latest):
                jv = self._joint_state()
                row = None if jv is None else (*q_arm.tolist(), math.radians(jv.sigma_deg),
                                               math.radians(jv.correction_deg))
                self._hist.add(s.t, self._filters, self._latest, row)
        self._processed += len(batch)
        self._arrival_wall = wall
        self._arrived.update(dict.fromkeys({s.sensor for s in batch}, now))
        rec.pose_arm()  # one angle row per forearm sample of the session, posed in one call per batch
        self._seq += 1
        self._frame = None  # built when the scene asks, ≤ 60 times a second

    def _joint_sample(self, s: MargSample, fore: Agof, gap: bool = False) -> FloatArray:
        """The forearm's orientation for the arm: through the elbow constraint from the upper arm's newest
        sample and this forearm sample (the tracker of :mod:`agof_viz.joints`, as offline), or the forearm
        filter's own while the constraint is off or either filter is still starting. ``gap``: the forearm
        sent nothing for longer than ``stale_after`` before this sample; that sample, any while the upper
        arm's newest is that old, and the first after it is fresh again reach the tracker as a gap (NaN
        rates, as offline: :meth:`agof_viz.offline.Aligned.gaps`): it does not predict across the
        silence, its uncertainty grows by what may have happened unseen, and it says converged again only
        once its measurements have brought that back down."""
        up, su = self._filters.get(UPPER), self._latest.get(UPPER)
        if self._joint_mode is None or up is None or su is None or not (up.initialised and fore.initialised) \
                or not self._joint_ready.is_set():
            self._joint_q = self._joint_view = None
            return fore.quat
        if self._tracker is None:
            both = self._use_mag and {UPPER, FORE} <= self._mag_seen
            self._tracker = JointTracker(self._joint_mode, magnetometers=both)
            self._npose_turn, self._npose_var, self._npose_axis = None, math.inf, None  # derive it again
            self._axis_hint()
        w_up = np.asarray(su.gyr) - up.bias
        held = s.t - su.t > self.stale_after
        if gap or held or self._upper_held:
            w_up = np.full(3, math.nan)
        self._upper_held = held
        turn, var = self._tracker.step(s.t, w_up, su.acc, up.quat, np.asarray(s.gyr) - fore.bias, s.acc,
                                       fore.quat)
        q = joint_quat(fore.quat, turn)
        if self._tracker.magnetometers and self._tracker.status == CONVERGED \
                and self._tracker.norths_trusted != self._norths_trusted:
            self._norths_trusted = not self._norths_trusted
            off = math.degrees(self._tracker.north_disagreement)
            self._message("the two magnetometers' norths agree with the elbow again: used"
                          if self._norths_trusted else
                          f"the two magnetometers' norths disagree with the elbow by {off:.0f}° (the field "
                          "differs between the sensors): the elbow carries the heading alone")
        self._joint_q = q
        self._joint_view = None  # built when read (frame, history), not per sample
        self._joint_var, self._joint_turn = var, turn
        if self._npose_basis is not None:
            self._follow_npose(s.t)
        # the arm rests on the constraint's forearm once the limb calibration does too
        return q if self._npose_turn is not None or self.limb.calibration is None else fore.quat

    def _npose_heading_var(self, t: float) -> float:
        """What the constraint now tells of the relative heading at the N-pose's instant (rad²): its own
        variance, plus the drift of the two filters' headings since (unseen: the N-pose is past)."""
        t_npose = self._npose_basis[3]  # type: ignore[index]
        return self._joint_var + HEADING_DRIFT**2 * max(t - t_npose, 0.0)

    def _follow_npose(self, t: float) -> None:
        """Derive the last N-pose again when the constraint knows more of it: its relative heading then
        (:data:`NPOSE_BETTER`), or, without magnetometers, the elbow's flexion axis the facing comes from
        (:data:`NPOSE_AXIS_MOVED`)."""
        tr = self._tracker
        var = self._npose_heading_var(t)
        better = self._npose_turn is None or var < NPOSE_BETTER**2 * self._npose_var
        moved = False
        if tr is not None and tr.dof == 2:
            axis = tr.flexion_axis()
            moved = axis is not None and (self._npose_axis is None or t - self._npose_at > NPOSE_FACING_AGAIN
                                          or abs(float(axis @ self._npose_axis)) < math.cos(NPOSE_AXIS_MOVED))
        if better or moved:
            self._rederive_npose(var if better else None)
            self._npose_at = t

    def _rederive_npose(self, var: float | None) -> None:
        """The last N-pose again, with the forearm as the elbow constraint has it: its own orientation then,
        turned as the constraint turns it (with ``var``, the variance :meth:`_npose_heading_var` gave:
        as it turns it now; None: as when last derived), and, without magnetometers, the facing from the
        elbow's flexion axis (a 6D filter's heading is its own, so the compass bearing given means nothing
        in it; until the elbow has flexed the angles are marked); the elbow's axes then refine the
        segments (:meth:`UpperLimb.refine_with_axes`), so a facing a little off does not skew the elbow."""
        tr, basis = self._tracker, self._npose_basis
        if tr is None or basis is None or self._joint_turn is None:
            return
        q_u, q_f, facing, _ = basis
        self._recorder.pose_arm()  # the angle rows so far are the old calibration's
        var_before = self._npose_var
        if var is not None or self._npose_turn is None:
            self._npose_turn, self._npose_var = self._joint_turn.copy(), math.inf if var is None else var
        q_f = joint_quat(q_f, self._npose_turn)
        axis = tr.flexion_axis()
        before = self.limb.calibration
        was_ready = self._calibration_ready()
        recent = tr.window_rows() if axis is not None and not tr.magnetometers else None  # for the facing
        try:
            done = calibrate_through_joint(self.limb, q_u, q_f, facing, axis,
                                           tr.axis2 if np.isfinite(tr.axis1).all() else None, recent)
        except CalibrationError as exc:  # once: this N-pose is not tried again (a new one is)
            self._npose_basis = None
            self._message(f"N-pose not re-derived: {exc}")
            return
        if axis is not None:
            self._npose_axis = axis.copy()
        self._recorder.sidecar(limb=self.limb)  # a replay calibrates with the latest, the best one
        # said when it becomes ready, then when the heading's σ halves (16°, 8°, 4°, … crossed), the facing
        # turns or the axes' source changes (not per re-check)
        cal = self.limb.calibration
        assert cal is not None
        halved = var is not None and _octave(self._npose_var) < _octave(var_before)
        news = not was_ready or halved or before is None or cal.notes[-1:] != before.notes[-1:] \
            or not abs((facing_of(cal.body) - facing_of(before.body) + 180.0) % 360.0 - 180.0) <= 2.0
        if self._calibration_ready() and news:
            how = ", ".join(["heading from the elbow constraint", *done])
            self._message(f"N-pose re-derived: {how} (± {math.degrees(math.sqrt(self._npose_var)):.1f}°)")

    def _calibration_ready(self) -> bool:
        """The limb calibration is as good as the constraint makes it: derived with its turn once it has
        taken over and, without magnetometers, with the facing from the elbow's flexion axis."""
        tr = self._tracker
        return (tr is not None and self._npose_turn is not None and self._npose_var < ACQUIRED_SIGMA**2
                and (tr.magnetometers or self._npose_axis is not None))

    def _axis_hint(self) -> None:
        """Give the elbow's tracker the forearm's long axis from the limb calibration (see
        :func:`agof_viz.joints.fit_axes`: it tells flexion and pronation apart)."""
        cal = self.limb.calibration
        if self._tracker is not None and cal is not None and self._tracker.joint == "2d":
            self._tracker.set_axis_hint(cal.forearm_axis())

    def _joint_state(self) -> JointView | None:
        """The constraint's view at the newest forearm sample (None: off or not started)."""
        tr, q = self._tracker, self._joint_q
        if tr is None or q is None:
            return None
        if self._joint_view is None:
            correction = math.degrees(float(qt.twist_z(self._joint_turn)))
            sigma = math.sqrt(max(self._joint_var, 0.0))
            self._joint_view = JointView(
                tr.joint, tr.locked, tr.status == CONVERGED, math.degrees(sigma),
                correction, bool(np.isfinite(tr.lever).all()), bool(np.isfinite(tr.axis1).all()),
                tr.magnetometers, q.copy(), self._calibration_ready())
        return self._joint_view

    def _auto_calibration(self, t: float) -> None:
        """Start the automatic N-pose (simulator, recorder) as soon as both filters are initialised: per
        sample, because a file replayed flat out arrives in one batch."""
        f0, f1 = self._filters.get(UPPER), self._filters.get(FORE)
        if self.limb.calibration is None and f0 is not None and f1 is not None and f0.initialised \
                and f1.initialised:
            self._cal = NPoseJob(t, 1.0, self.facing, sample_clock=True)
            self._auto = False

    def _npose_sample(self, s: MargSample, quat: FloatArray, now: float) -> None:
        job = self._cal
        state, complete = job.add(s, quat, now)  # type: ignore[union-attr]
        self._cal_state = state
        if not complete:
            return
        self._cal = None
        self._recorder.pose_arm()  # the angle rows so far are the old calibration's
        try:
            self._cal_state = job.finish(self.limb)  # type: ignore[union-attr]
            self._calibrated_at = s.t
            self._npose_basis = (*job.means(), s.t)  # type: ignore[union-attr]
            self._npose_turn, self._npose_var, self._npose_axis = None, math.inf, None
            self._axis_hint()
            self._recorder.sidecar(sensors={**self._recorder_sensors(), **self._names},
                                   calibrations=self._calibrations, limb=self.limb)
        except CalibrationError as exc:
            self._cal_state = f"N-pose failed: {exc}"
        self._message(self._cal_state)

    def _sensor_calibration_sample(self, s: MargSample, now: float) -> None:
        job = self._sensor_cal
        state, bias = job.add(s, now)  # type: ignore[union-attr]
        if state is not None:
            self._sensor_cal_state = state
        if bias is not None:
            self._sensor_cal = None
            self._save_sensor_calibration(job.sensor, gyr_bias=bias)  # type: ignore[union-attr]

    # --- reading (any thread) --------------------------------------------------------------------------
    def _build_frame(self) -> Frame:
        """The scene's view of the newest sample: the limb posed once (and the truth's, where known), each
        angle's validity (:func:`agof_viz.validity.combine`) and each sensor's age."""
        ages = self._ages(self._clock())
        sensors = {}
        for sid, f in sorted(self._filters.items()):
            s = self._latest.get(sid)
            truth = None if s is None or s.truth is None else np.asarray(s.truth, float)
            q = f.quat
            err = (None if truth is None or not f.initialised
                   else math.degrees(float(qt.angle_between(q, truth))))
            c = self._compare.get(sid) if self._compare_mode is not None else None
            cq = c.quat if c is not None and c.initialised else None
            c_deg = None if cq is None else math.degrees(float(qt.angle_between(q, cq)))
            age = ages.get(sid, 0.0)
            sensors[sid] = SensorView(sid, self._sensor_name(sid), s.t if s else math.nan, q, f.bias,
                                      f.acc_rejected, f.mag_rejected, f.initialised, truth, err, cq, c_deg,
                                      age > self.stale_after, age, bool(f.at_rest), bool(f.gyr_saturated))
        angles: dict[str, float] = {}
        unrel: dict[str, bool] = {}
        pos: dict[str, FloatArray] = {}
        seg: dict[str, FloatArray] = {}
        truth_pos = None
        compare_pos = compare_seg = None
        valid: dict[str, Reason] = {}
        joint = self._joint_state()
        lost = [v.name for sid, v in sensors.items() if v.stale and sid in (UPPER, FORE)]
        if joint is not None and lost:  # its state is as when the data stopped: no claim about now
            joint = replace(joint, converged=False, sensor_lost=" and ".join(lost))
        if UPPER in sensors and FORE in sensors:
            q_up = sensors[UPPER].quat
            q_fore = self._joint_q if joint is not None else sensors[FORE].quat
            c_up, c_fore = sensors[UPPER].compare, sensors[FORE].compare
            if self.limb.calibration is not None and c_up is not None and c_fore is not None:
                _, _, compare_pos, compare_seg = pose_row(self.limb.pose(c_up, c_fore), 0)
            if self.limb.calibration is None:
                pos, seg = uncalibrated_arm(self.limb, q_up, q_fore)
            else:
                angles, unrel, pos, seg = pose_row(self.limb.pose(q_up, q_fore), 0)
                codes = validity.combine(angles, 1, gimbal=unrel, upper_lost=sensors[UPPER].stale,
                                         fore_lost=sensors[FORE].stale, joint=self._joint_flags(),
                                         calibration_ready=not self._calibration_waits())
                valid = {k: v[0] for k, v in codes.items()}
                unrel = {k: v != Reason.OK for k, v in valid.items()}
                t_up, t_fore = sensors[UPPER].truth, sensors[FORE].truth
                if t_up is not None and t_fore is not None:
                    truth_pos = {k: v[0].copy() for k, v in self.limb.pose(t_up, t_fore).positions.items()}
        return Frame(self._seq, self._run_id, max((s.t for s in self._latest.values()), default=math.nan),
                     self._arrival_wall, sensors, self.limb.calibration is not None, pos, seg,
                     truth_pos, angles, unrel, compare_pos, compare_seg,
                     COMPARE_LABELS.get(self._compare_mode or "", ""),
                     None if self.limb.calibration is None else facing_of(self.limb.calibration.body),
                     joint, valid)

    def frame(self) -> Frame:
        """The newest frame (built once per batch; a replay's at its playhead)."""
        with self._lock:
            if self._player is not None:
                if self._player_frame is None or self._player_frame[0] != self._seq:
                    fr = _with_player_compare(frame_of_player(self._player, self._seq, self._run_id),
                                              self._player)
                    self._player_frame = (self._seq, fr)
                return self._player_frame[1]
            if self._frame is None:
                self._frame = self._build_frame()
            return self._frame

    def history(self) -> dict[str, FloatArray]:
        """A copy of the plots' last 10 s (see ``Snapshot.history``); call it when the plots refresh."""
        with self._lock:
            if self._player is not None:
                return player_history(self._player)
            return self._hist.copy(self.limb, self._calibrated_at)

    def snapshot(self, history: bool = True) -> Snapshot:
        """A consistent copy of the current state; ``history=False`` leaves the plots' data out (the panels
        refresh 10 times a second, the plots read :meth:`history` 4 times)."""
        with self._lock:
            fr = self.frame()
            pl = self._player
            if pl is not None:
                params = dict(pl.params)
                stats, processed = None, sum(tr.t.size for tr in pl.tracks.values())
            else:
                params = {sid: self._params.get(sid, self._base_params) for sid in self._filters}
                stats, processed = (self._source.stats if self._source is not None else None), self._processed
            w = self._recorder.writer
            return Snapshot(
                seq=fr.seq, t=fr.t, arrival_wall=fr.arrival_wall if pl is None else time.time(),
                sensors=fr.sensors, calibrated=fr.calibrated, angles=fr.angles, unreliable=fr.unreliable,
                positions=fr.positions, segments=fr.segments, truth_positions=fr.truth_positions,
                history=self.history() if history else {}, stats=stats, params=params,
                recording=w.path.name if w is not None else None, processed=processed,
                messages=tuple(self._messages), calibration_state=self._cal_state,
                sensor_calibration_state=self._sensor_cal_state,
                calibrations=tuple(sorted(self._calibrations)),
                timeline=pl.timeline() if pl is not None else None, run=self._run_id,
                base_params=self._base_params, applied_request=self._applied_request,
                feedback=dict(self._feedback), source_url=_url_text(self._url), facing=fr.facing,
                joint=fr.joint, validity=fr.validity,
            )


def _octave(var: float) -> float:
    """Which power of two (in degrees) the standard deviation of ``var`` (rad²) lies under (∞ for ∞)."""
    return math.ceil(math.log2(max(math.degrees(math.sqrt(var)), 1e-3))) if math.isfinite(var) else math.inf


def _with_player_compare(fr: Frame, pl: SessionPlayer) -> Frame:
    """A replay's frame with the comparison computed over the recording (``SessionPlayer.compare``) at
    the playhead, in the fields a live comparison fills; the arm posed with the recording's calibration."""
    if pl.compare_mode is None:
        return fr
    sensors = dict(fr.sensors)
    quats: dict[int, FloatArray] = {}
    for sid, v in fr.sensors.items():
        q = pl.compare_at(sid)
        if q is None:
            continue
        quats[sid] = q
        sensors[sid] = replace(v, compare=q, compare_deg=math.degrees(float(qt.angle_between(v.quat, q))))
    pos = seg = None
    if fr.calibrated and UPPER in quats and FORE in quats:
        _, _, pos, seg = pose_row(pl.limb.pose(quats[UPPER], quats[FORE]), 0)
    return replace(fr, sensors=sensors, compare_positions=pos, compare_segments=seg,
                   compare_label=COMPARE_LABELS[pl.compare_mode])
