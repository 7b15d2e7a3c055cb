"""The session reader: a session loaded back exactly, whatever of it a crash left
(``docs/recording-format.md``)."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from agof_viz.calibration import CalibrationError, SensorCalibration
from agof_viz.core import MargSample
from agof_viz.filters.agof import AgofParams
from agof_viz.limb import UpperLimb
from agof_viz.recordings.format import (
    ANGLES_MAGIC,
    ANGLES_MAGIC_V1,
    ESTIMATE_COLUMNS,
    ESTIMATES_MAGIC,
    FORMAT,
    POSITION_COLUMNS,
    POSITIONS,
    SEGMENT_COLUMNS,
    SEGMENTS,
    VALID_SUFFIX,
    SessionPaths,
    limb_from_dict,
    params_from_dict,
    session_paths,
)
from agof_viz.recordings.raw import BROAD_SUFFIXES, read_agof_csv, read_recording
from agof_viz.recordings.raw import MAGIC as RAW_MAGIC
from agof_viz.validity import Reason, ReasonArray

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

__all__ = ["PARTS", "AngleSeries", "EstimateSeries", "ParamsChange", "Session", "load_session"]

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
            session.limb = limb_from_dict(info["limb"])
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
