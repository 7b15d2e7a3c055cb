"""The session writer: a session written as it happens, never over another (``docs/recording-format.md``).

A session never overwrites another: its files are created exclusively, and :func:`create_session` takes
the next free name (``NAME-2``, …) when asked to. Why plain append-only text: a spreadsheet opens it, a
crash (even SIGKILL) loses at most the last second, since every file is flushed at least every
:data:`~agof_viz.recordings.format.FLUSH_INTERVAL` by a small thread of the writer, and a cut-short last line
is dropped on load (:mod:`agof_viz.recordings.reader`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import numpy.typing as npt

from agof_viz import __version__
from agof_viz.calibration import SensorCalibration
from agof_viz.core import MargSample
from agof_viz.filters.agof import AgofParams
from agof_viz.limb import LimbPose, UpperLimb
from agof_viz.recordings.format import (
    ANGLES_MAGIC,
    ESTIMATE_COLUMNS,
    ESTIMATES_MAGIC,
    FLUSH_INTERVAL,
    FORMAT,
    POSITION_COLUMNS,
    POSITIONS,
    SEGMENT_COLUMNS,
    SEGMENTS,
    TIME_BASE,
    SessionPaths,
    _f,
    _utc_now,
    angle_columns,
    calibrations_to_dict,
    default_angle_names,
    free_session,
    limb_to_dict,
    params_to_dict,
    session_paths,
)
from agof_viz.recordings.raw import CsvRecordingWriter
from agof_viz.validity import Reason, combine

__all__ = ["RecordingInfo", "SessionExistsError", "SessionWriter", "create_session"]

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


@dataclass
class _Rows:
    """What a session writer has written: raw samples per sensor, their time span, and the other rows."""

    samples: dict[int, int] = field(default_factory=dict)
    t_first: float | None = None
    t_last: float | None = None
    estimates: int = 0
    angles: int = 0
    params: int = 0

    def sample(self, sensor: int, t: float) -> None:
        self.samples[sensor] = self.samples.get(sensor, 0) + 1
        if self.t_first is None:
            self.t_first = t
        self.t_last = t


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
        self._rows = _Rows()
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
            self._rows.sample(s.sensor, s.t)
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
            self._rows.estimates += 1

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
            self._rows.angles += 1

    def write_params(self, t: float, sensor: int | None, params: AgofParams) -> None:
        """The parameters in force for ``sensor`` (None: all) from sample time ``t`` on (the source's clock,
        written as the session's time, as every ``t`` here)."""
        line = json.dumps({"t": self._rel(t), "sensor": sensor, "params": params_to_dict(params)},
                          allow_nan=False)
        with self._lock:
            self._check()
            self._put(self._par, line + "\n")
            self._rows.params += 1

    # --- sidecar ---------------------------------------------------------------------------------------
    def _set_sidecar(self, sensors: Mapping[int, str] | None, calibrations: Mapping[str, Any] | None,
                     limb: UpperLimb | None, **extra: Any) -> None:
        if sensors is not None:
            self._sidecar["sensors"] = {str(k): str(v) for k, v in sorted(sensors.items())}
            self.sensor_ids = frozenset(int(k) for k in sensors)
        if calibrations is not None:
            self._sidecar["calibrations"] = calibrations_to_dict(calibrations)
        if limb is not None:
            self._sidecar["limb"] = limb_to_dict(limb)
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
            r = self._rows
            return RecordingInfo(self.paths, not self._closed.is_set(), dict(r.samples), self.sensors,
                                 r.estimates, r.angles, r.params, r.t_first, r.t_last,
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
                              samples={str(k): v for k, v in sorted(self._rows.samples.items())})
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
