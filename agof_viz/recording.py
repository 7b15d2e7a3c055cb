"""Session recordings (``docs/recording-format.md``): write a session as it happens, load it back exactly.

A session ``NAME`` is five plain files side by side: the raw samples (``NAME.csv``, the replayable v1
CSV), the estimates, the joint angles, the parameter changes and a JSON sidecar; its exports go into
``exports/`` beside them (:meth:`SessionPaths.export`). Every time in them is seconds since the session's
first sample (the timeline's 0); the sidecar keeps the source's clock there (``source_t0``). A session
never overwrites another: its files are created exclusively, and :func:`create_session` takes the next
free name (``NAME-2``, …) when asked to. Why plain append-only
text: a spreadsheet opens it, a crash (even SIGKILL) loses at most the last second, since every file
is flushed at least every :data:`FLUSH_INTERVAL` by a small thread of the writer, and a cut-short last
line is dropped on load. Floats are written with ``repr`` and read with ``float``, so they come back bit
for bit (``nan`` and ``inf`` included); JSON has no infinity, so a non-finite parameter is the string
``"inf"`` (``"-inf"``, ``"nan"``) and ``None`` is ``null``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import numpy.typing as npt

from agof_viz import __version__
from agof_viz.calibration import CalibrationError, SensorCalibration
from agof_viz.filters.agof import AgofParams
from agof_viz.filters.fields import params_from_dict, params_to_dict
from agof_viz.limb import LimbPose, SegmentCalibration, UpperLimb
from agof_viz.sources.base import MargSample
from agof_viz.sources.files import BROAD_SUFFIXES, CsvRecordingWriter, read_agof_csv, read_recording
from agof_viz.sources.files import MAGIC as RAW_MAGIC
from agof_viz.validity import Reason, ReasonArray, combine

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

__all__ = ["EXPORTS", "EXPORT_SUFFIXES", "FLUSH_INTERVAL", "PARTS", "TIME_BASE", "AngleSeries",
           "EstimateSeries", "ParamsChange", "RecordingInfo", "Session", "SessionExistsError", "SessionPaths",
           "SessionWriter", "create_session", "free_session", "load_session", "params_from_dict",
           "params_to_dict", "session_paths"]

FORMAT = "agof-viz session v1"
ESTIMATES_MAGIC = "# agof-viz estimates v1"
ANGLES_MAGIC = "# agof-viz joint angles v2"
ANGLES_MAGIC_V1 = "# agof-viz joint angles v1"
"""The angles file before each angle had its ``<angle>_valid`` column (still read)."""
VALID_SUFFIX = "_valid"
ESTIMATE_COLUMNS = ("sensor", "t", "qw", "qx", "qy", "qz", "bx", "by", "bz", "acc_rejected", "mag_rejected")
POSITIONS = ("shoulder", "elbow", "wrist", "hand")
SEGMENTS = ("humerus", "forearm")
POSITION_COLUMNS = tuple(f"{p}_{a}" for p in POSITIONS for a in "xyz")
SEGMENT_COLUMNS = tuple(f"{s}_q{c}" for s in SEGMENTS for c in "wxyz")
FLUSH_INTERVAL = 0.5
"""s between flushes (the format promises ≤ 1 s; the flusher thread wakes twice as often)."""
_SUFFIXES = (".estimates.csv", ".angles.csv", ".params.jsonl", ".json", ".csv")
TIME_BASE = "seconds since the session's first sample"
"""What ``t`` is in every file of a session and in every export (the timeline's 0 is that sample)."""
EXPORTS = "exports"
"""The folder beside a session that its exports go into (so an export never sits one character away from
the session's own files, and the recordings list shows recordings only)."""
EXPORT_SUFFIXES = {"sto": ".sto", "csv": ".joint-angles.csv", "mot": ".mot", "bvh": ".bvh"}
"""Export format → the suffix after ``NAME`` in :data:`EXPORTS` (``exports/NAME.joint-angles.csv``)."""
LEGACY_EXPORT_SUFFIXES = (".sto", "_angles.csv", ".mot", ".bvh")
"""Where exports went before :data:`EXPORTS` (beside the session: ``NAME_angles.csv``, ``NAME.sto``, …):
still part of the session when a name is checked for being free."""


def _utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _f(v: float) -> str:
    return repr(float(v))  # shortest repr: float() reads it back to the same bits


# --- paths ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SessionPaths:
    """The five files of session ``base`` (``base`` has no suffix)."""

    base: Path

    @property
    def raw(self) -> Path:
        return self.base.with_name(self.base.name + ".csv")

    @property
    def estimates(self) -> Path:
        return self.base.with_name(self.base.name + ".estimates.csv")

    @property
    def angles(self) -> Path:
        return self.base.with_name(self.base.name + ".angles.csv")

    @property
    def params(self) -> Path:
        return self.base.with_name(self.base.name + ".params.jsonl")

    @property
    def sidecar(self) -> Path:
        return self.base.with_name(self.base.name + ".json")

    def all(self) -> tuple[Path, Path, Path, Path, Path]:
        return (self.raw, self.estimates, self.angles, self.params, self.sidecar)

    def export(self, fmt: str) -> Path:
        """Where the session's export as ``fmt`` (sto, csv, mot, bvh) goes: ``exports/NAME<suffix>``."""
        return self.base.parent / EXPORTS / (self.base.name + EXPORT_SUFFIXES[fmt])

    def taken(self) -> list[Path]:
        """The files of this session that exist: its own five, its exports, and exports under the names
        used before the ``exports/`` folder. A name is free only when this is empty."""
        own = [*self.all(), *(self.export(f) for f in EXPORT_SUFFIXES),
               *(self.base.with_name(self.base.name + sfx) for sfx in LEGACY_EXPORT_SUFFIXES)]
        return [f for f in own if os.path.lexists(f)]

    def with_name(self, name: str) -> SessionPaths:
        return SessionPaths(self.base.with_name(name))


def session_paths(path: str | os.PathLike[str]) -> SessionPaths:
    """The session any of its files (or ``NAME`` alone) belongs to: known suffixes are stripped, any
    other dot stays part of the name (``trial.1`` → ``trial.1.csv``)."""
    p = Path(path)
    name = p.name
    for suffix in _SUFFIXES:
        if name.lower().endswith(suffix) and len(name) > len(suffix):
            name = name[: -len(suffix)]
            break
    return SessionPaths(p.with_name(name))


def free_session(path: str | os.PathLike[str]) -> SessionPaths:
    """The session ``path`` names (any of its files, or ``NAME``) if none of its files exist, else the first
    free one of ``NAME-2``, ``NAME-3``, … (a check, not a reservation: :func:`create_session` creates the
    files exclusively, so a race still cannot overwrite)."""
    wanted = paths = session_paths(path)
    k = 1
    while paths.taken():
        k += 1
        paths = wanted.with_name(f"{wanted.base.name}-{k}")
    return paths


class SessionExistsError(FileExistsError):
    """A session of that name exists (one of its files does): a recording never overwrites another."""


def create_session(path: str | os.PathLike[str], *, next_free: bool = True, **writer: Any) -> SessionWriter:
    """A new :class:`SessionWriter` for the session ``path``, never over an existing one: with
    ``next_free`` the first free name of ``NAME``, ``NAME-2``, … (the writer's ``paths`` say which);
    without, :class:`SessionExistsError` when ``NAME`` is taken. ``writer``: the writer's options."""
    wanted = session_paths(path)
    for _ in range(1000):
        paths = free_session(wanted.base) if next_free else wanted
        try:
            return SessionWriter(paths.base, **writer)
        except SessionExistsError:
            if not next_free:
                raise
    raise SessionExistsError(f"no free name for session {wanted.base.name} (tried {wanted.base.name}-2 to "
                             f"-1000)")


# --- sidecar parts (parameters: agof_viz.filters.fields, the one table of the filter's fields) ---------
def _limb_to_dict(limb: UpperLimb) -> dict[str, Any]:
    cal = limb.calibration
    return {
        "side": limb.side, "upper_arm_length": limb.upper_arm_length, "forearm_length": limb.forearm_length,
        "hand_length": limb.hand_length,
        "calibration": None if cal is None else {
            "body": np.asarray(cal.body, float).ravel().tolist(),
            "humerus_offset": np.asarray(cal.humerus_offset, float).ravel().tolist(),
            "forearm_offset": np.asarray(cal.forearm_offset, float).ravel().tolist(),
            "pose": cal.pose, "method": cal.method, "notes": list(cal.notes)},
    }


def _limb_from_dict(d: Mapping[str, Any]) -> UpperLimb:
    c = d.get("calibration")
    cal = None
    if c is not None:
        quats = {k: np.array(c[k], dtype=np.float64) for k in ("body", "humerus_offset", "forearm_offset")}
        if any(q.shape != (4,) for q in quats.values()):
            raise ValueError("limb calibration quaternions must have 4 components")
        cal = SegmentCalibration(**quats, pose=str(c.get("pose", "n_pose")),
                                 method=str(c.get("method", "static")),
                                 notes=tuple(str(n) for n in c.get("notes", ())))
    return UpperLimb(d.get("side", "right"), float(d["upper_arm_length"]), float(d["forearm_length"]),
                     float(d["hand_length"]), calibration=cal)


def _calibrations_to_dict(calibrations: Mapping[str, Any]) -> dict[str, Any]:
    return {name: cal.to_dict() for name, cal in calibrations.items() if hasattr(cal, "to_dict")}


@functools.cache
def default_angle_names() -> tuple[str, ...]:
    """The joint angles :meth:`UpperLimb.pose` reports, in its order (the angles file's columns)."""
    ident = np.array([1.0, 0.0, 0.0, 0.0])
    limb = UpperLimb(calibration=SegmentCalibration(ident, ident, ident))
    return tuple(limb.pose(ident, ident).angles)


def angle_columns(names: Sequence[str]) -> tuple[str, ...]:
    """The angles file's angle columns: each angle, then its ``<angle>_valid`` flag beside it."""
    return tuple(c for name in names for c in (name, name + VALID_SUFFIX))


# --- writing -------------------------------------------------------------------------------------------
def _open_text(path: Path, mode: str = "w") -> TextIO:
    """Every session file is opened here (one place, so a test can make writes fail like a full disk);
    ``mode="x"`` creates it and fails if it exists."""
    return open(path, mode, encoding="utf-8", newline="")


def _write_json_atomic(path: Path, data: Mapping[str, Any]) -> None:
    """Write to a temporary file beside ``path``, then rename over it: a reader (or a crash) sees the old
    sidecar or the new one, never half of one. On failure (full disk) the old one stays."""
    tmp = path.with_name(f".{path.name}.tmp")  # one writer per session: a fixed name is enough
    try:
        with _open_text(tmp) as fh:
            fh.write(json.dumps(data, indent=2, allow_nan=False) + "\n")
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


@dataclass(frozen=True)
class RecordingInfo:
    """What a session writer has written so far (for a status line or the command line's summary)."""

    paths: SessionPaths
    active: bool
    samples: dict[int, int]
    """Raw samples per sensor id."""
    names: dict[int, str]
    """Sensor names (as in the sidecar)."""
    estimates: int
    angles: int
    params: int
    t_first: float | None
    t_last: float | None
    error: str | None
    """Why the recording stopped early (e.g. a full disk), or None."""

    @property
    def seconds(self) -> float:
        """Sample time covered (s)."""
        return 0.0 if self.t_first is None or self.t_last is None else self.t_last - self.t_first


class SessionWriter:
    """Writes one session as the data arrives; thread-safe (the pipeline writes, a flusher thread flushes).

    Every ``write_*`` only formats a line into a buffer; the flusher thread hands the buffers to the OS
    at least every ``flush_interval`` s, so a killed process leaves files that load up to the last flush.
    A write error found by the flusher (ENOSPC) is raised by the next ``write_*``/``flush`` call, so the
    owner learns of it in its own thread. The sidecar is rewritten atomically by :meth:`update_sidecar`
    and by :meth:`close` (``"complete": true`` after a normal stop).

    Times: every ``t`` given is the source's clock; every ``t`` written is seconds since the first row (the
    session's first sample, when the live recorder writes it), see :attr:`t0`. Never over another session:
    :class:`SessionExistsError` when any of its files exist (:meth:`SessionPaths.taken`), and each file is
    created exclusively; :func:`create_session` picks a free name instead."""

    def __init__(self, path: str | os.PathLike[str], *, source: str = "",
                 sensors: Mapping[int, str] | None = None,
                 calibrations: Mapping[str, SensorCalibration] | None = None, limb: UpperLimb | None = None,
                 angle_names: Sequence[str] | None = None, flush_interval: float = FLUSH_INTERVAL) -> None:
        self.paths = session_paths(path)
        self.path = self.paths.raw
        """The raw samples' file (what the GUI shows as the recording's name)."""
        self.angle_names = tuple(angle_names) if angle_names is not None else default_angle_names()
        if not flush_interval > 0:
            raise ValueError(f"flush_interval must be > 0 s, got {flush_interval}")
        self.flush_interval = float(flush_interval)
        self._lock = threading.Lock()
        self._samples: dict[int, int] = {}
        self._n_est = self._n_ang = self._n_par = 0
        self._t_first: float | None = None
        self._t_last: float | None = None
        self._error: BaseException | None = None
        self._dirty = False
        self._closed = threading.Event()
        self.sensor_ids: frozenset[int] = frozenset()
        """Sensors the sidecar names (checked per sample, so a set, not the sidecar's dict)."""
        self._sidecar: dict[str, Any] = {
            "format": FORMAT, "software_version": __version__, "start_time": _utc_now(), "source": source,
            "sensors": {}, "calibrations": {}, "limb": None, "complete": False,
        }
        self._set_sidecar(sensors, calibrations, limb)
        self.t0: float | None = None
        """The source's clock at the session's first row (s; None before it): every ``t`` written is
        seconds since then (:data:`TIME_BASE`), and the sidecar keeps it as ``source_t0``."""
        taken = self.paths.taken()
        if taken:
            raise SessionExistsError(f"session {self.paths.base.name} exists ({taken[0].name}): a recording "
                                     "never overwrites another")
        time_note = f"t = {TIME_BASE} (the source's clock there: source_t0 in {self.paths.sidecar.name})"
        opened: list[TextIO] = []
        created: list[Path] = []

        def create(path: Path) -> TextIO:
            try:
                fh = _open_text(path, "x")  # exclusive: a race with another writer cannot overwrite
            except FileExistsError:
                raise SessionExistsError(f"session {self.paths.base.name} exists ({path.name}): a recording "
                                         "never overwrites another") from None
            created.append(path)
            opened.append(fh)
            return fh

        try:
            raw = create(self.paths.raw)
            self._raw = CsvRecordingWriter(self.paths.raw, {"t": time_note, "source": source,
                                                            "session": self.paths.sidecar.name}, file=raw)
            self._est = create(self.paths.estimates)
            self._est.write(ESTIMATES_MAGIC + f"\n# {time_note}\n"
                            "# q = estimate sensor->earth frame of the params in force [w x y z]; "
                            "bias rad/s; flags 0/1\n" + ",".join(ESTIMATE_COLUMNS) + "\n")
            self._ang = create(self.paths.angles)
            self._ang.write(ANGLES_MAGIC + f"\n# {time_note}\n# angles deg (empty = not meaningful), "
                            "<angle>_valid = ok or why not ("
                            + " ".join(r.value for r in Reason if r != Reason.OK) + "), "
                            "positions m ENU (shoulder at the origin), q segment->ENU [w x y z]\n"
                            + ",".join(("t", *angle_columns(self.angle_names), *POSITION_COLUMNS,
                                        *SEGMENT_COLUMNS)) + "\n")
            self._par = create(self.paths.params)
            for fh in opened:  # headers on disk at once: a session killed now is still recognised
                fh.flush()
            create(self.paths.sidecar).close()  # claimed exclusively; its content is written atomically
            _write_json_atomic(self.paths.sidecar, self._sidecar)
        except BaseException:
            for fh in opened:
                try:
                    fh.close()
                except OSError:
                    pass
            for f in created:  # only what this writer made: nothing of another session is touched
                try:
                    f.unlink()
                except OSError:
                    pass
            raise
        self._last_flush = time.monotonic()
        self._flusher = threading.Thread(target=self._flush_loop, name=f"flush {self.path.name}", daemon=True)
        self._flusher.start()

    # --- rows ------------------------------------------------------------------------------------------
    def _check(self) -> None:
        if self._error is not None:
            raise self._error
        if self._closed.is_set():
            raise ValueError(f"session {self.paths.base.name} is closed")

    def _put(self, fh: TextIO, line: str) -> None:
        try:  # a full buffer is handed to the OS right here, so a full disk can show up in any write
            fh.write(line)
        except (OSError, ValueError) as exc:
            self._error = self._error or exc
            raise
        self._dirty = True

    def _rel(self, t: float) -> float:
        """``t`` (the source's clock) as seconds since the session's first row; the first row sets the
        origin, which goes into the sidecar at once (``source_t0``), so a crash keeps it."""
        t0 = self.t0
        if t0 is None:  # only the owner's thread writes rows, so only it sets the origin
            with self._lock:
                self._check()
                self.t0 = t0 = float(t)
                self._sidecar.update(time_base=TIME_BASE, source_t0=t0, first_sample_time=_utc_now())
                _write_json_atomic(self.paths.sidecar, self._sidecar)
        return float(t) - t0

    def write_sample(self, s: MargSample) -> None:
        """One raw sample (v1 CSV row, the file any replay reads alone), its time made the session's."""
        s = dataclasses.replace(s, t=self._rel(s.t))
        with self._lock:
            self._check()
            try:
                self._raw.write(s)
            except (OSError, ValueError) as exc:
                self._error = self._error or exc
                raise
            self._samples[s.sensor] = self._samples.get(s.sensor, 0) + 1
            if self._t_first is None:
                self._t_first = s.t
            self._t_last = s.t
            self._dirty = True

    def write_estimate(self, sensor: int, t: float, quat: npt.ArrayLike, bias: npt.ArrayLike,
                       acc_rejected: bool, mag_rejected: bool) -> None:
        """The filter's output after one sample: orientation [w, x, y, z], gyro bias (rad/s), rejections."""
        q = np.asarray(quat, dtype=np.float64).tolist()
        b = np.asarray(bias, dtype=np.float64).tolist()
        line = ",".join((str(int(sensor)), _f(self._rel(t)), *map(_f, q), *map(_f, b),
                         "1" if acc_rejected else "0", "1" if mag_rejected else "0"))
        with self._lock:
            self._check()
            self._put(self._est, line + "\n")
            self._n_est += 1

    def write_angles(self, t: float, angles: Mapping[str, float] | LimbPose,
                     unreliable: Mapping[str, bool] | None = None,
                     positions: Mapping[str, npt.ArrayLike] | None = None,
                     segments: Mapping[str, npt.ArrayLike] | None = None,
                     validity: Mapping[str, Reason] | None = None) -> None:
        """One limb update: angles (degrees), positions (m) and segment orientations, as plain dicts (the
        pipeline's) or a one-row :class:`LimbPose`, and each angle's :class:`~agof_viz.validity.Reason`
        (default: from ``unreliable`` alone, i.e. the gimbal lock). Unreliable angles become empty cells
        (not meaningful there); missing names are empty too."""
        if isinstance(angles, LimbPose):
            pose = angles
            angles = {k: float(np.ravel(v)[0]) for k, v in pose.angles.items()}
            unreliable = {k: bool(np.ravel(v)[0]) for k, v in pose.unreliable.items()}
            positions = {k: np.asarray(v).reshape(-1, 3)[0] for k, v in pose.positions.items()}
            segments = {"humerus": np.asarray(pose.humerus).reshape(-1, 4)[0],
                        "forearm": np.asarray(pose.forearm).reshape(-1, 4)[0]}
        unrel = unreliable or {}
        if validity is None:
            validity = {k: v[0] for k, v in combine(self.angle_names, 1, gimbal=unrel).items()}
        cells = [_f(self._rel(t))]
        for name in self.angle_names:
            v = angles.get(name)
            cells.append("" if v is None or unrel.get(name, False) else _f(v))
            cells.append(Reason(validity.get(name, Reason.OK)).value)
        for group, names, n in ((positions or {}, POSITIONS, 3), (segments or {}, SEGMENTS, 4)):
            for name in names:
                v = group.get(name)
                cells.extend(("",) * n if v is None else map(_f, np.asarray(v, dtype=np.float64).tolist()))
        with self._lock:
            self._check()
            self._put(self._ang, ",".join(cells) + "\n")
            self._n_ang += 1

    def write_params(self, t: float, sensor: int | None, params: AgofParams) -> None:
        """The parameters in force for ``sensor`` (None: all) from sample time ``t`` on (the source's clock,
        written as the session's time, as every ``t`` here)."""
        line = json.dumps({"t": self._rel(t), "sensor": sensor, "params": params_to_dict(params)},
                          allow_nan=False)
        with self._lock:
            self._check()
            self._put(self._par, line + "\n")
            self._n_par += 1

    # --- sidecar ---------------------------------------------------------------------------------------
    def _set_sidecar(self, sensors: Mapping[int, str] | None, calibrations: Mapping[str, Any] | None,
                     limb: UpperLimb | None, **extra: Any) -> None:
        if sensors is not None:
            self._sidecar["sensors"] = {str(k): str(v) for k, v in sorted(sensors.items())}
            self.sensor_ids = frozenset(int(k) for k in sensors)
        if calibrations is not None:
            self._sidecar["calibrations"] = _calibrations_to_dict(calibrations)
        if limb is not None:
            self._sidecar["limb"] = _limb_to_dict(limb)
        self._sidecar.update(extra)

    def update_sidecar(self, *, sensors: Mapping[int, str] | None = None,
                       calibrations: Mapping[str, SensorCalibration] | None = None,
                       limb: UpperLimb | None = None, **extra: Any) -> None:
        """Replace the given parts of the sidecar (and JSON-ready ``extra`` keys); rewritten atomically."""
        with self._lock:
            self._set_sidecar(sensors, calibrations, limb, **extra)
            _write_json_atomic(self.paths.sidecar, self._sidecar)

    @property
    def sensors(self) -> dict[int, str]:
        """Sensor names the sidecar lists now."""
        return {int(k): v for k, v in self._sidecar["sensors"].items()}

    # --- flushing and closing --------------------------------------------------------------------------
    def _flush_locked(self) -> None:
        first: BaseException | None = None
        for fh in (self._raw, self._est, self._ang, self._par):
            try:  # every file gets its chance, so what can still be saved is
                fh.flush()
            except (OSError, ValueError) as exc:
                first = first or exc
        self._dirty = False
        self._last_flush = time.monotonic()
        if first is not None:
            self._error = self._error or first
            raise first

    def _flush_loop(self) -> None:
        while not self._closed.wait(self.flush_interval / 2):
            with self._lock:
                if self._closed.is_set() or self._error is not None:
                    return
                if self._dirty and time.monotonic() - self._last_flush >= self.flush_interval:
                    try:
                        self._flush_locked()
                    except (OSError, ValueError):
                        return  # kept in self._error: the next write raises it in the owner's thread

    def flush(self) -> None:
        """Hand everything written so far to the OS now."""
        with self._lock:
            self._check()
            self._flush_locked()

    @property
    def error(self) -> BaseException | None:
        """The write error that stopped this session (full disk…), if any."""
        return self._error

    def info(self) -> RecordingInfo:
        with self._lock:
            return RecordingInfo(self.paths, not self._closed.is_set(), dict(self._samples), self.sensors,
                                 self._n_est,
                                 self._n_ang, self._n_par, self._t_first, self._t_last,
                                 None if self._error is None else str(self._error))

    def close(self, *, sensors: Mapping[int, str] | None = None,
              calibrations: Mapping[str, SensorCalibration] | None = None, limb: UpperLimb | None = None,
              error: str | None = None) -> None:
        """Flush and close every file, then write the final sidecar: ``"complete": true`` with
        ``end_time`` and the sample counts, or ``false`` with ``error`` when the session stopped because of
        one. Everything is attempted; the first error is raised at the end (unless one was known already:
        closing after a full disk is best effort)."""
        with self._lock:
            if self._closed.is_set():
                return
            self._closed.set()
            known = self._error
            first: BaseException | None = None
            for fh in (self._raw, self._est, self._ang, self._par):
                try:
                    fh.close()
                except (OSError, ValueError) as exc:
                    first = first or exc
            if error is None and (known or first) is not None:
                error = str(known or first)
            self._set_sidecar(sensors, calibrations, limb, complete=error is None, end_time=_utc_now(),
                              samples={str(k): v for k, v in sorted(self._samples.items())})
            if error is not None:
                self._sidecar["error"] = error
            try:
                _write_json_atomic(self.paths.sidecar, self._sidecar)
            except OSError as exc:
                first = first or exc
        self._flusher.join(timeout=1.0)
        if first is not None and known is None:
            self._error = first
            raise first

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- loading -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EstimateSeries:
    """One sensor's estimates, one row per filtered sample."""

    t: FloatArray
    quat: FloatArray
    """(N, 4) sensor → earth frame of the params in force (ENU by default)."""
    bias: FloatArray
    """(N, 3) rad/s."""
    acc_rejected: BoolArray
    mag_rejected: BoolArray


@dataclass(frozen=True)
class AngleSeries:
    """Joint angles, positions and segment orientations, one row per limb update (≤ 100 Hz)."""

    t: FloatArray
    angles: dict[str, FloatArray]
    """Degrees; NaN where the angle was not meaningful (an empty cell)."""
    positions: dict[str, FloatArray]
    """(N, 3) m, ENU, shoulder at the origin."""
    segments: dict[str, FloatArray]
    """'humerus', 'forearm': (N, 4) segment → ENU."""
    validity: dict[str, ReasonArray] = field(default_factory=dict)
    """Per angle, its :class:`~agof_viz.validity.Reason` on each row (empty for a v1 file, which has no
    ``_valid`` columns)."""

    def __len__(self) -> int:
        return int(self.t.shape[0])


@dataclass(frozen=True)
class ParamsChange:
    """Parameters that took effect at sample time ``t`` for ``sensor`` (None: every sensor)."""

    t: float
    sensor: int | None
    params: AgofParams


def _empty_angles() -> AngleSeries:
    return AngleSeries(np.empty(0), {}, {}, {})


@dataclass
class Session:
    """Everything :func:`load_session` found; a missing file leaves its part empty."""

    paths: SessionPaths
    samples: list[MargSample] = field(default_factory=list)
    estimates: dict[int, EstimateSeries] = field(default_factory=dict)
    angles: AngleSeries = field(default_factory=_empty_angles)
    params: list[ParamsChange] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)
    """The sidecar as stored ({} when there is none)."""
    sensors: dict[int, str] = field(default_factory=dict)
    calibrations: dict[str, SensorCalibration] = field(default_factory=dict)
    limb: UpperLimb | None = None
    """Segment lengths and the sensor-to-segment calibration (rebuilt), when the sidecar has them."""
    skipped: dict[str, int] = field(default_factory=dict)
    """Rows that could not be read, per file name (a line cut short by a crash counts here)."""
    notes: list[str] = field(default_factory=list)
    """What else the loader noticed (unreadable parts, unknown parameter fields)."""

    @property
    def complete(self) -> bool:
        """True when the recording was stopped normally (False after a crash or a full disk)."""
        return bool(self.info.get("complete", False))

    @property
    def source_t0(self) -> float | None:
        """The source's clock (s) at the session's t = 0, its first sample (None when not recorded: a session
        of an older version, whose times are the source's own, or a plain recording)."""
        v = self.info.get("source_t0")
        return float(v) if isinstance(v, int | float) else None

    def samples_of(self, sensor: int) -> list[MargSample]:
        return [s for s in self.samples if s.sensor == sensor]

    def params_at(self, t: float, sensor: int) -> AgofParams | None:
        """The parameters in force for ``sensor`` at sample time ``t`` (those recorded at the start for any
        earlier time; None without a params file). A change for all sensors replaces every sensor's own."""
        if not self.params:
            return None
        t = max(t, self.params[0].t)
        shared: AgofParams | None = None
        own: dict[int, AgofParams] = {}
        for c in self.params:
            if c.t > t:
                break
            if c.sensor is None:
                shared, own = c.params, {}
            else:
                own[c.sensor] = c.params
        return own.get(sensor, shared)


def _table(path: Path, magic: str | tuple[str, ...]) -> tuple[list[str], list[list[str]], int]:
    """Header and rows of a session CSV (its first line one of ``magic``); a last line without its newline
    (cut short) is dropped."""
    text = path.read_text(encoding="utf-8", errors="replace")
    if not text:  # killed before its header reached the disk
        return [], [], 0
    lines = text.split("\n")
    cut = 0 if lines[-1] == "" else 1  # after a final newline split() leaves ""
    lines = lines[:-1]
    magics = (magic,) if isinstance(magic, str) else magic
    if not lines or lines[0].strip() not in magics:
        raise ValueError(f"{path.name}: first line is not {' or '.join(map(repr, magics))}")
    body = [ln for ln in lines[1:] if ln and not ln.startswith("#")]
    if not body:
        return [], [], cut
    return body[0].split(","), [ln.split(",") for ln in body[1:]], cut


def _load_estimates(path: Path) -> tuple[dict[int, EstimateSeries], int]:
    header, rows, skipped = _table(path, ESTIMATES_MAGIC)
    if header and tuple(header) != ESTIMATE_COLUMNS:
        raise ValueError(f"{path.name}: unexpected columns {header}")
    by: dict[int, list[tuple[float, ...]]] = {}
    for row in rows:
        try:
            if len(row) != len(ESTIMATE_COLUMNS) or row[9] not in ("0", "1") or row[10] not in ("0", "1"):
                raise ValueError("bad row")
            by.setdefault(int(row[0]), []).append(tuple(float(c) for c in row[1:]))
        except ValueError:
            skipped += 1
    out = {}
    for sid, vals in sorted(by.items()):
        a = np.array(vals, dtype=np.float64).reshape(-1, 10)
        out[sid] = EstimateSeries(a[:, 0].copy(), a[:, 1:5].copy(), a[:, 5:8].copy(), a[:, 8] == 1.0,
                                  a[:, 9] == 1.0)
    return out, skipped


def _load_angles(path: Path) -> tuple[AngleSeries, int]:
    header, rows, skipped = _table(path, (ANGLES_MAGIC, ANGLES_MAGIC_V1))
    if not header:
        return _empty_angles(), skipped
    if header[0] != "t":
        raise ValueError(f"{path.name}: first column must be 't', not {header[0]!r}")
    flags = [i for i, name in enumerate(header)
             if name.endswith(VALID_SUFFIX) and name[:-len(VALID_SUFFIX)] in header]
    numbers = [i for i in range(len(header)) if i not in set(flags)]
    codes = {r.value: r for r in Reason}
    good, good_flags = [], []
    for row in rows:
        try:
            if len(row) != len(header):
                raise ValueError("wrong number of cells")
            values = [math.nan if row[i] == "" else float(row[i]) for i in numbers]
            good_flags.append([codes[row[i]] for i in flags])  # KeyError: not a reason code
            good.append(values)
        except (ValueError, KeyError):
            skipped += 1
    a = np.array(good, dtype=np.float64).reshape(-1, len(numbers))
    col = {header[i]: a[:, k].copy() for k, i in enumerate(numbers)}
    f = np.empty((len(good_flags), len(flags)), dtype=object)
    if flags and good_flags:
        f[:] = good_flags
    validity = {header[i][:-len(VALID_SUFFIX)]: f[:, k].copy() for k, i in enumerate(flags)}
    stacked = lambda names: np.column_stack([col.get(n, np.full(a.shape[0], math.nan)) for n in names])  # noqa: E731
    positions = {p: stacked([f"{p}_{x}" for x in "xyz"]) for p in POSITIONS}
    segments = {s: stacked([f"{s}_q{c}" for c in "wxyz"]) for s in SEGMENTS}
    other = {"t", *POSITION_COLUMNS, *SEGMENT_COLUMNS}
    angles = {name: col[name] for name in col if name not in other}
    return AngleSeries(col["t"], angles, positions, segments, validity), skipped


def _load_params(path: Path, notes: list[str]) -> tuple[list[ParamsChange], int]:
    text = path.read_text(encoding="utf-8", errors="replace")
    lines = text.split("\n")
    skipped = 0 if lines[-1] == "" else 1
    out, unknown = [], []
    for line in lines[:-1]:
        if not line.strip():
            continue
        try:
            d = json.loads(line)
            sensor = d["sensor"]
            out.append(ParamsChange(float(d["t"]), None if sensor is None else int(sensor),
                                    params_from_dict(d["params"], unknown)))
        except (ValueError, TypeError, KeyError, AttributeError):
            skipped += 1
    if unknown:
        notes.append(f"{path.name}: parameter fields this version does not know, ignored: "
                     f"{', '.join(sorted(set(unknown)))}")
    return out, skipped


def _apply_sidecar(session: Session, info: Mapping[str, Any]) -> None:
    name = session.paths.sidecar.name
    try:
        session.sensors = {int(k): str(v) for k, v in dict(info.get("sensors") or {}).items()}
    except (TypeError, ValueError) as exc:
        session.notes.append(f"{name}: sensors unreadable ({exc})")
    for cal_name, d in dict(info.get("calibrations") or {}).items():
        try:
            session.calibrations[cal_name] = SensorCalibration.from_dict(d, f"{name}: {cal_name}")
        except CalibrationError as exc:
            session.notes.append(str(exc))
    if isinstance(info.get("limb"), Mapping):
        try:
            session.limb = _limb_from_dict(info["limb"])
        except (KeyError, TypeError, ValueError) as exc:
            session.notes.append(f"{name}: limb unreadable ({exc})")


PARTS = ("raw", "estimates", "angles", "params", "sidecar")


def load_session(path: str | os.PathLike[str], parts: Sequence[str] = PARTS) -> Session:
    """A session from any of its files or ``NAME``: all five parts if present (a plain v1 CSV, a Fusion
    CSV or a BROAD trial gives its samples alone), or only those named in ``parts`` (of :data:`PARTS`).
    A crash leaves at most a cut-short last line per file, which is dropped; unreadable rows are counted
    in ``skipped``. FileNotFoundError when nothing is there."""
    unknown = set(parts) - set(PARTS)
    if unknown:
        raise ValueError(f"unknown session parts {sorted(unknown)}: choose from {', '.join(PARTS)}")
    p = Path(path)
    if p.suffix.lower() in BROAD_SUFFIXES:  # a BROAD trial: samples only
        if not p.is_file():
            raise FileNotFoundError(f"no such recording: {p}")
        return Session(SessionPaths(p.with_suffix("")), samples=read_recording(p).samples if "raw" in parts
                       else [])
    paths = session_paths(p)
    if not any(f.is_file() for f in paths.all()):
        raise FileNotFoundError(f"no session {paths.base} (none of {', '.join(f.name for f in paths.all())})")
    s = Session(paths)

    def part(file: Path, load: Any) -> None:
        if not file.is_file():
            return
        try:
            load()
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            s.notes.append(f"{file.name}: not read ({exc})")

    def raw() -> None:
        with open(paths.raw, encoding="utf-8", errors="replace") as fh:
            first = fh.readline().strip()
        rec = read_agof_csv(paths.raw, exact=True) if first == RAW_MAGIC else read_recording(paths.raw)
        s.samples = rec.samples
        s.skipped[paths.raw.name] = rec.skipped_rows

    def estimates() -> None:
        s.estimates, s.skipped[paths.estimates.name] = _load_estimates(paths.estimates)

    def angles() -> None:
        s.angles, s.skipped[paths.angles.name] = _load_angles(paths.angles)

    def params() -> None:
        s.params, s.skipped[paths.params.name] = _load_params(paths.params, s.notes)

    def sidecar() -> None:
        info = json.loads(paths.sidecar.read_text(encoding="utf-8"))
        if not isinstance(info, dict) or info.get("format") != FORMAT:
            raise ValueError(f"not an {FORMAT!r} sidecar")
        s.info = info
        _apply_sidecar(s, info)

    for name, file, load in (("raw", paths.raw, raw), ("estimates", paths.estimates, estimates),
                             ("angles", paths.angles, angles), ("params", paths.params, params),
                             ("sidecar", paths.sidecar, sidecar)):
        if name in parts:
            part(file, load)
    return s
