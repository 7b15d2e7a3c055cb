"""Export a recording for other tools: OpenSense orientations (.sto), joint angles (.csv, .mot), BVH.

Why: OpenSim/OpenSense, spreadsheets and animation tools each want their own file, and each silently
misreads a wrong frame or unit, so every writer here follows ``docs/kinematics.md`` (§3 .sto,
§4 BVH), has a reader written to the same text, and the tests read each file back.

Frames and units:

* **Ground** (``.sto`` and ``.bvh``), Y up. With a limb calibration it is the body frame fixed at
  calibration: X the direction the subject faced, Y up, Z to the subject's right — OpenSim's ground
  convention (model facing +X), so IMUPlacer needs no heading correction and
  ``sensor_to_opensim_rotations`` stays ``0 0 0``. Without one: ENU turned by R_x(−90°) (X east, Y up,
  Z south), which is docs/kinematics.md §3's ``sensor_to_opensim_rotations = (−π/2, 0, 0)`` already applied.
  The rotation used is written in the ``.sto`` header (``ground_from_enu=w,x,y,z``) and given by
  :func:`ground_from_enu`, so ``q_enu = ground_from_enu* ⊗ q_file``.
* ``.sto``: one ``<body>_imu`` column per sensor (``humerus_r_imu`` for sensor 0, ``radius_r_imu`` for
  sensor 1, ``_l`` on a left arm; the forearm sensor sits at the wrist and turns with pronation, so it
  is the radius), cells ``w,x,y,z`` = sensor → ground. It starts at the limb calibration (the N-pose)
  when there is one, else where every filter is initialised: IMUPlacer registers the first row.
* Joint angles (``.csv``, ``.mot``): degrees, the names of ``UpperLimb.pose().angles`` (sequences in
  ``agof_viz.limb``); an angle that is not valid on a row (:mod:`agof_viz.validity`: searching, not
  converged, sensor lost, calibration not ready, gimbal lock) is an empty cell / ``nan``, and beside each
  angle ``<angle>_valid`` says why: the reason code in ``.csv`` (``ok`` when valid), 1 (valid) or 0 in
  ``.mot`` (OpenSim reads only numbers; its header explains the codes). ``.sto``: the header's
  ``invalid_stretches`` names each stretch a sensor sent nothing for longer than ``STALE_AFTER`` (its
  last orientation is held there, or the rows are missing).
* BVH: ROOT ``RightUpperArm`` (the shoulder, at the origin) → JOINT ``RightForeArm`` → End Site (the
  wrist); rest pose = N-pose (arm hanging along −Y); rotations ``Zrotation Xrotation Yrotation``
  (R = Rz·Rx·Ry, local, degrees; on a right arm the elbow's are the ISB elbow angles); m or cm.

Times: seconds since the recording's first sample (:attr:`agof_viz.offline.Trial.t0`), the timeline's 0,
as the session's own files count them; every header says so (``time_base``) and gives the source's clock
at that 0 (``source_t0``); a BVH's frame 0 is at the first row's time (the log says which). Every format
uses the one timeline of the offline path (:mod:`agof_viz.offline`: the forearm sensor's timestamps, the
upper arm's last sample at or before).

Where: ``exports/NAME.sto``, ``exports/NAME.joint-angles.csv``, ``exports/NAME.mot``, ``exports/NAME.bvh``
beside the recording (:meth:`agof_viz.recordings.format.SessionPaths.export`), never beside the session's own
``NAME.angles.csv``.

What is exported: a session's estimates **as recorded** (the timeline player shows the same ones), the
joint angles computed from them with the recorded limb calibration; a recording without estimates is
filtered here. ``refilter`` (``--refilter``) re-filters instead. Either way the log and, where the
format has a header (``.sto``, ``.mot``, ``.joint-angles.csv``), the file say where the estimates came from
and with which parameters (``estimates`` key).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from agof_viz import offline
from agof_viz import quaternion as qt
from agof_viz.core import FORE, UPPER
from agof_viz.filters.agof import AgofParams
from agof_viz.recordings.format import EXPORT_SUFFIXES, EXPORTS, SessionPaths, session_paths
from agof_viz.recordings.raw import BROAD_SUFFIXES
from agof_viz.validity import STALE_AFTER, TEXT, Reason, ReasonArray

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
Units = Literal["m", "cm"]
Log = Callable[[str], None]

FORMATS: tuple[str, ...] = ("sto", "csv", "mot", "bvh")
OUTPUT_SUFFIX = EXPORT_SUFFIXES
"""Output ``NAME`` + suffix, in ``exports/`` beside the recording by default (``.joint-angles.csv``: never
one character away from the session's own ``NAME.angles.csv``)."""
TIME_BASE = "seconds since the recording's first sample (the timeline's 0)"
"""What ``time`` is in every export (a session's own files count from the same sample)."""
STO_VERSION = 3
OPENSIM_VERSION = "4.6"
BVH_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")
JOINTS = ("shoulder", "elbow", "wrist", "hand")
ENU_TO_OPENSIM: FloatArray = qt.from_rotvec([-math.pi / 2.0, 0.0, 0.0])
"""R_x(−90°): ENU → Y-up ground with X east, Y up, Z south (docs/kinematics.md §3)."""


def ground_from_enu(body: npt.ArrayLike | None = None) -> FloatArray:
    """ENU → export ground: the calibration's body frame (``body`` = body → ENU) when known, else
    :data:`ENU_TO_OPENSIM`; both are Y up, the first also faces the model's +X."""
    if body is None:
        return ENU_TO_OPENSIM.copy()
    b = np.asarray(body, dtype=np.float64).reshape(4)
    return qt.canonical(qt.conjugate(b / np.linalg.norm(b)))


def _num(v: float) -> str:
    """Exact text for a float (``repr``), ``nan`` for a missing value (what OpenSim's stod accepts)."""
    return repr(float(v)) if math.isfinite(v) else "nan"


def _rate(t: FloatArray) -> float:
    dt = np.diff(t)
    dt = dt[dt > 0]
    return 1.0 / float(np.median(dt)) if dt.size else 0.0


def _check_time(t: npt.ArrayLike) -> FloatArray:
    arr = np.asarray(t, dtype=np.float64).reshape(-1)
    if arr.size == 0:
        raise ValueError("nothing to export: no rows")
    if not np.all(np.isfinite(arr)):
        raise ValueError("times must be finite")
    return arr


def _header_value(text: str) -> str:
    if any(c in text for c in "\r\n=") or not text.strip():
        raise ValueError(f"header value {text!r} must be one non-empty line without '='")
    return text


def _read_header(lines: list[str], path: Path) -> tuple[dict[str, str], int]:
    """OpenSim's header: ``key=value`` lines (split at the last ``=``, as its regex does) until
    ``endheader``; other lines are joined under ``header``. Returns the dict and the next line index."""
    header: dict[str, str] = {}
    free: list[str] = []
    for i, raw in enumerate(lines):
        line = raw.rstrip("\r")
        if line.strip() == "endheader":
            if free:
                header["header"] = "\n".join(free)
            return header, i + 1
        key, sep, value = line.rpartition("=")
        if sep and key and value:
            header[key.strip()] = value
        else:
            free.append(line)
    raise ValueError(f"{path}: no 'endheader' line")


# ---------------------------------------------------------------------------------------------------------
# OpenSense orientations (.sto)


def write_sto(path: str | Path, t: npt.ArrayLike, quats_by_body: Mapping[str, npt.ArrayLike], *,
              ground_from_enu: npt.ArrayLike | None = None, data_rate: float | None = None,
              metadata: Mapping[str, str] | None = None) -> Path:
    """Write an OpenSense orientation table (docs/kinematics.md §3): TAB-separated columns ``time`` and
    ``<body>_imu`` (a key already ending in ``_imu`` is kept), cells ``w,x,y,z``.

    ``quats_by_body``: (N, 4) sensor orientations per OpenSim body name. ``ground_from_enu``: when
    given, the quaternions are sensor → ENU and are turned into the ground frame here (and the
    rotation is recorded in the header); otherwise they are written as they are."""
    tt = _check_time(t)
    rot = None if ground_from_enu is None else np.asarray(ground_from_enu, np.float64).reshape(4)
    columns: list[tuple[str, FloatArray]] = []
    for body, q in quats_by_body.items():
        name = body if body.endswith("_imu") else f"{body}_imu"
        if not name or any(c.isspace() or c == "," for c in name):
            raise ValueError(f"column {name!r}: OpenSim labels have no spaces or commas")
        arr = np.asarray(q, dtype=np.float64).reshape(-1, 4)
        if arr.shape[0] != tt.size:
            raise ValueError(f"{name}: {arr.shape[0]} quaternions for {tt.size} times")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}: quaternions must be finite")
        columns.append((name, arr if rot is None else qt.multiply(rot, arr)))
    if not columns:
        raise ValueError("nothing to export: no sensor columns")
    rate = _rate(tt) if data_rate is None else float(data_rate)
    meta = {"DataRate": f"{rate:.6f}", "DataType": "Quaternion", "version": str(STO_VERSION),
            "OpenSimVersion": OPENSIM_VERSION, "inDegrees": "no"}
    if rot is not None:
        meta["ground_from_enu"] = ",".join(_num(v) for v in rot)
    for key, value in (metadata or {}).items():
        meta[_header_value(key)] = _header_value(value)
    out = Path(path)
    with open(out, "w", encoding="utf-8", newline="\n") as fh:
        fh.writelines(f"{k}={v}\n" for k, v in meta.items())
        fh.write("endheader\n")
        fh.write("\t".join(["time", *(name for name, _ in columns)]) + "\n")
        cells = [[",".join(_num(v) for v in row) for row in q.tolist()] for _, q in columns]
        for i, ti in enumerate(tt.tolist()):
            fh.write("\t".join([_num(ti), *(c[i] for c in cells)]) + "\n")
    return out


def read_sto(path: str | Path) -> tuple[dict[str, str], FloatArray, dict[str, FloatArray]]:
    """Read a quaternion ``.sto`` as OpenSim's STOFileAdapter does: header until ``endheader``
    (``DataType`` must be ``Quaternion``), first column ``time``, TAB between columns, commas between
    the four components, CRLF tolerated, reading stops at an empty line."""
    p = Path(path)
    lines = p.read_text(encoding="utf-8").split("\n")
    header, i = _read_header(lines, p)
    if header.get("DataType") != "Quaternion":
        raise ValueError(f"{p}: DataType is {header.get('DataType')!r}, expected 'Quaternion'")
    if i >= len(lines) or not lines[i].strip():
        raise ValueError(f"{p}: no column labels after endheader")
    labels = lines[i].rstrip("\r").split("\t")
    if labels[0] != "time":
        raise ValueError(f"{p}: first column is {labels[0]!r}, expected 'time'")
    times: list[float] = []
    rows: list[list[list[float]]] = []
    for n, raw in enumerate(lines[i + 1:], start=i + 2):
        line = raw.rstrip("\r")
        if not line:
            break
        cells = line.split("\t")
        if len(cells) != len(labels):
            raise ValueError(f"{p}:{n}: {len(cells) - 1} values for {len(labels) - 1} columns")
        comps = [c.split(",") for c in cells[1:]]
        if any(len(c) != 4 for c in comps):
            raise ValueError(f"{p}:{n}: a quaternion cell needs 4 comma-separated components")
        times.append(float(cells[0]))
        rows.append([[float(v) for v in c] for c in comps])
    data = np.array(rows, dtype=np.float64).reshape(len(rows), len(labels) - 1, 4)
    return header, np.array(times), {name: data[:, j, :] for j, name in enumerate(labels[1:])}


# ---------------------------------------------------------------------------------------------------------
# Joint angles (.csv, .mot)


VALID_SUFFIX = "_valid"
MOT_VALIDITY = ("each <angle>_valid column: 1 the angle is valid on that row, 0 it is not and its value is "
                "nan; why not: " + "; ".join(f"{r.value} ({TEXT[r]})" for r in Reason if r != Reason.OK)
                + " (the reason per row is in the _angles.csv export)")
"""The ``.mot`` header's ``validity`` line."""


def _validity_columns(n: int, names: Sequence[str],
                      validity: Mapping[str, npt.ArrayLike] | None) -> dict[str, ReasonArray] | None:
    if validity is None:
        return None
    out = {}
    for name in names:
        codes = np.empty(n, dtype=object)
        codes[:] = [Reason(c) for c in np.asarray(validity.get(name, [Reason.OK] * n), dtype=object)]
        out[name] = codes
    return out


def _angle_columns(t: npt.ArrayLike, angles: Mapping[str, npt.ArrayLike]) -> tuple[FloatArray,
                                                                                    dict[str, FloatArray]]:
    tt = _check_time(t)
    cols = {name: np.asarray(v, dtype=np.float64).reshape(-1) for name, v in angles.items()}
    for name, v in cols.items():
        if v.size != tt.size:
            raise ValueError(f"{name}: {v.size} values for {tt.size} times")
        if not name or any(c.isspace() or c in ",\"" for c in name):
            raise ValueError(f"column {name!r}: no spaces, commas or quotes")
    if not cols:
        raise ValueError("nothing to export: no angle columns")
    return tt, cols


def write_angles_csv(path: str | Path, t: npt.ArrayLike, angles: Mapping[str, npt.ArrayLike], *,
                     metadata: Mapping[str, str] | None = None,
                     validity: Mapping[str, npt.ArrayLike] | None = None) -> Path:
    """Joint angles for spreadsheets: one ``#`` line saying units and sequences (and one ``# key: value``
    line per ``metadata`` item), then ``time`` and one column per angle (degrees); NaN (not valid on
    that row) is an empty cell. With ``validity`` (per angle, a reason code per row: ``Reason``) each
    angle has its ``<angle>_valid`` column beside it."""
    tt, cols = _angle_columns(t, angles)
    flags = _validity_columns(tt.size, list(cols), validity)
    out = Path(path)
    with open(out, "w", encoding="utf-8", newline="\n") as fh:
        fh.write("# agof-viz joint angles: time s (see time_base), angles degrees; "
                 "shoulder_plane/elevation/axial ISB Y-X'-Y'', shoulder_xzy_* X-Z'-Y'', "
                 "elbow_* ISB Z-X'-Y''; empty = not valid"
                 + ("" if flags is None else f"; <angle>{VALID_SUFFIX} = ok or why not ("
                    + " ".join(r.value for r in Reason if r != Reason.OK) + ")") + "\n")
        fh.writelines(f"# {_header_value(k)}: {_header_value(v)}\n" for k, v in (metadata or {}).items())
        labels = [c for name in cols for c in ((name,) if flags is None else (name, name + VALID_SUFFIX))]
        fh.write(",".join(["time", *labels]) + "\n")
        values = [v.tolist() for v in cols.values()]
        codes = [] if flags is None else [[r.value for r in f] for f in flags.values()]
        for i, ti in enumerate(tt.tolist()):
            cells = [repr(v[i]) if math.isfinite(v[i]) else "" for v in values]
            if codes:
                cells = [c for pair in zip(cells, (f[i] for f in codes), strict=True) for c in pair]
            fh.write(",".join([_num(ti), *cells]) + "\n")
    return out


def _read_angles_csv(path: str | Path) -> tuple[FloatArray, dict[str, FloatArray], dict[str, ReasonArray]]:
    p = Path(path)
    lines = [ln for ln in p.read_text(encoding="utf-8").splitlines() if ln and not ln.startswith("#")]
    if not lines:
        raise ValueError(f"{p}: no header")
    labels = lines[0].split(",")
    if labels[0] != "time":
        raise ValueError(f"{p}: first column is {labels[0]!r}, expected 'time'")
    flag = [name.endswith(VALID_SUFFIX) and name[:-len(VALID_SUFFIX)] in labels for name in labels]
    cells = [ln.split(",") for ln in lines[1:]]
    if any(len(r) != len(labels) for r in cells):
        raise ValueError(f"{p}: a row does not have {len(labels)} cells")
    try:
        rows = [[float(c) if c else math.nan for c, f in zip(r, flag, strict=True) if not f] for r in cells]
        codes = [[Reason(c) for c, f in zip(r, flag, strict=True) if f] for r in cells]
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from None
    numeric = [name for name, f in zip(labels, flag, strict=True) if not f]
    data = np.array(rows, dtype=np.float64).reshape(len(rows), len(numeric))
    flags = [name[:-len(VALID_SUFFIX)] for name, f in zip(labels, flag, strict=True) if f]
    c = np.empty((len(codes), len(flags)), dtype=object)
    if codes and flags:
        c[:] = codes
    return (data[:, 0], {name: data[:, j] for j, name in enumerate(numeric) if j},
            {name: c[:, k] for k, name in enumerate(flags)})


def read_angles_csv(path: str | Path) -> tuple[FloatArray, dict[str, FloatArray]]:
    """Read :func:`write_angles_csv`'s file back (``#`` lines skipped, empty cells → NaN): time and the
    angles (:func:`read_angles_validity` gives the ``_valid`` columns)."""
    t, angles, _ = _read_angles_csv(path)
    return t, angles


def read_angles_validity(path: str | Path) -> dict[str, ReasonArray]:
    """The ``<angle>_valid`` columns of :func:`write_angles_csv`'s file, per angle ({} when it has none);
    ValueError for a code that is not a ``Reason``."""
    return _read_angles_csv(path)[2]


def write_mot(path: str | Path, t: npt.ArrayLike, angles: Mapping[str, npt.ArrayLike], *,
              name: str = "agof-viz joint angles", metadata: Mapping[str, str] | None = None,
              validity: Mapping[str, npt.ArrayLike] | None = None) -> Path:
    """An OpenSim motion file (the layout IMU IK writes): name line, ``version=1``, ``nRows``,
    ``nColumns`` (time included), ``inDegrees=yes``, any ``metadata`` as more ``key=value`` lines,
    ``endheader``, TAB-separated ``time`` and angle columns in degrees; ``nan`` where an angle is not
    valid. With ``validity`` (per angle, a reason code per row) each angle has a numeric
    ``<angle>_valid`` column beside it (1 valid, 0 not: OpenSim reads numbers only) and the header a
    ``validity`` line explaining the codes."""
    tt, cols = _angle_columns(t, angles)
    flags = _validity_columns(tt.size, list(cols), validity)
    if flags is not None:
        cols = {k: c for name, v in cols.items()
                for k, c in ((name, v), (name + VALID_SUFFIX, (flags[name] == Reason.OK).astype(float)))}
        metadata = {**(metadata or {}), "validity": MOT_VALIDITY}
    out = Path(path)
    with open(out, "w", encoding="utf-8", newline="\n") as fh:
        fh.write(f"{_header_value(name)}\nversion=1\nnRows={tt.size}\nnColumns={len(cols) + 1}\n"
                 "inDegrees=yes\n")
        fh.writelines(f"{_header_value(k)}={_header_value(v)}\n" for k, v in (metadata or {}).items())
        fh.write("endheader\n")
        fh.write("\t".join(["time", *cols]) + "\n")
        values = [v.tolist() for v in cols.values()]
        for i, ti in enumerate(tt.tolist()):
            fh.write("\t".join([_num(ti), *(_num(v[i]) for v in values)]) + "\n")
    return out


def read_mot(path: str | Path) -> tuple[dict[str, str], FloatArray, dict[str, FloatArray]]:
    """Read an OpenSim ``.mot``/double ``.sto``: header until ``endheader`` (the name line under
    ``header``), then ``time`` and value columns (TABs, or whitespace in hand-written files)."""
    p = Path(path)
    lines = p.read_text(encoding="utf-8").split("\n")
    header, i = _read_header(lines, p)

    def split(line: str) -> list[str]:
        return line.split("\t") if "\t" in line else line.split()

    labels = split(lines[i].rstrip("\r")) if i < len(lines) else []
    if not labels or labels[0] != "time":
        raise ValueError(f"{p}: first column must be 'time'")
    rows = []
    for raw in lines[i + 1:]:
        line = raw.rstrip("\r")
        if not line.strip():
            break
        cells = split(line)
        if len(cells) != len(labels):
            raise ValueError(f"{p}: a row has {len(cells)} cells for {len(labels)} columns")
        rows.append([float(c) for c in cells])
    data = np.array(rows, dtype=np.float64).reshape(len(rows), len(labels))
    return header, data[:, 0], {name: data[:, j] for j, name in enumerate(labels) if j}


# ---------------------------------------------------------------------------------------------------------
# BVH


@dataclass(frozen=True)
class BvhJoint:
    """One node of a BVH hierarchy; an End Site is named ``<parent>_end`` and has no channels."""

    name: str
    parent: int
    """Index of the parent joint, −1 for the root."""
    offset: FloatArray
    channels: tuple[str, ...]
    end_site: bool = False


@dataclass(frozen=True)
class Bvh:
    """A parsed BVH file: hierarchy (parents before children), frame time and channel values."""

    joints: tuple[BvhJoint, ...]
    frame_time: float
    motion: FloatArray
    """(frames, channels) in hierarchy order."""

    def joint(self, name: str) -> BvhJoint:
        return next(j for j in self.joints if j.name == name)


def _uniform(t: FloatArray, *quats: FloatArray) -> tuple[float, FloatArray, list[FloatArray]]:
    """BVH has one frame time: keep evenly spaced rows as they are, else slerp onto an even grid."""
    if t.size < 2:
        return 0.0, t, list(quats)
    dt = 1.0 / _rate(t)
    steps = np.diff(t)
    if np.all(np.abs(steps - dt) <= 1e-3 * dt):
        return dt, t, list(quats)
    dt = float(f"{dt:.6f}") or dt  # the grid uses the frame time the file states
    grid = t[0] + dt * np.arange(math.floor((t[-1] - t[0]) / dt + 1e-9) + 1)
    return dt, grid, [qt.slerp_series(t, q, grid) for q in quats]


def write_bvh(path: str | Path, t: npt.ArrayLike, humerus: npt.ArrayLike, forearm: npt.ArrayLike,
              lengths: tuple[float, float], units: Units = "m", *, side: str = "right",
              ground_from_enu: npt.ArrayLike | None = None) -> Path:
    """The two-segment chain of docs/kinematics.md §4: shoulder ROOT (position channels, zero) → elbow →
    End Site at the wrist, ``Zrotation Xrotation Yrotation`` in degrees, unwrapped across ±180°.

    ``humerus``/``forearm``: (N, 4) segment orientations in the Y-up ground, or → ENU when
    ``ground_from_enu`` is given. ``lengths``: upper arm and forearm (m); ``units`` scales the offsets.
    Unevenly spaced rows are slerped onto an even grid (BVH has a single frame time)."""
    if units not in ("m", "cm"):
        raise ValueError(f"units must be 'm' or 'cm', not {units!r}")
    tt = _check_time(t)
    hum = np.asarray(humerus, dtype=np.float64).reshape(-1, 4)
    fore = np.asarray(forearm, dtype=np.float64).reshape(-1, 4)
    if hum.shape[0] != tt.size or fore.shape[0] != tt.size:
        raise ValueError(f"{hum.shape[0]} humerus and {fore.shape[0]} forearm rows for {tt.size} times")
    if not (np.all(np.isfinite(hum)) and np.all(np.isfinite(fore))):
        raise ValueError("segment orientations must be finite")
    if ground_from_enu is not None:
        rot = np.asarray(ground_from_enu, dtype=np.float64).reshape(4)
        hum, fore = qt.multiply(rot, hum), qt.multiply(rot, fore)
    dt, _, (hum, fore) = _uniform(tt, hum, fore)
    scale = 100.0 if units == "cm" else 1.0
    upper, lower = (float(v) * scale for v in lengths)
    prefix = {"right": "Right", "left": "Left"}.get(side)
    if prefix is None:
        raise ValueError(f"side must be 'right' or 'left', not {side!r}")

    def euler(q: FloatArray) -> FloatArray:
        e = qt.to_euler(q, "ZXY", degrees=True)  # quiet at the gimbal lock: the rotation is still exact
        return np.unwrap(np.atleast_2d(e), period=360.0, axis=0)

    root = euler(hum)
    elbow = euler(qt.multiply(qt.conjugate(hum), fore))
    frames = np.hstack([np.zeros((root.shape[0], 3)), root, elbow])
    ch = " ".join(BVH_CHANNELS)
    out = Path(path)
    with open(out, "w", encoding="utf-8", newline="\n") as fh:
        fh.write(f"HIERARCHY\nROOT {prefix}UpperArm\n{{\n\tOFFSET 0.0 0.0 0.0\n"
                 f"\tCHANNELS 6 Xposition Yposition Zposition {ch}\n"
                 f"\tJOINT {prefix}ForeArm\n\t{{\n\t\tOFFSET 0.0 {-upper:.10g} 0.0\n\t\tCHANNELS 3 {ch}\n"
                 f"\t\tEnd Site\n\t\t{{\n\t\t\tOFFSET 0.0 {-lower:.10g} 0.0\n\t\t}}\n\t}}\n}}\n")
        fh.write(f"MOTION\nFrames: {frames.shape[0]}\nFrame Time: {dt:.6f}\n")
        for row in frames.tolist():
            fh.write(" ".join(f"{v:.6f}" for v in row) + "\n")
    return out


def _parse_hierarchy(tokens: list[str]) -> list[dict[str, Any]]:
    """ROOT/JOINT/End Site nodes with their OFFSET and CHANNELS, parents before children."""
    joints: list[dict[str, Any]] = []
    stack: list[int] = []
    k = 1
    while k < len(tokens):
        tok = tokens[k]
        if tok in ("ROOT", "JOINT"):
            joints.append({"name": tokens[k + 1], "parent": stack[-1] if stack else -1, "end": False,
                           "offset": np.zeros(3), "channels": ()})
            k += 2
        elif tok == "End" and k + 1 < len(tokens) and tokens[k + 1] == "Site":
            parent = stack[-1]
            joints.append({"name": f"{joints[parent]['name']}_end", "parent": parent, "end": True,
                           "offset": np.zeros(3), "channels": ()})
            k += 2
        elif tok == "{":
            stack.append(len(joints) - 1)
            k += 1
        elif tok == "}":
            stack.pop()
            k += 1
        elif tok == "OFFSET":
            joints[stack[-1]]["offset"] = np.array([float(v) for v in tokens[k + 1:k + 4]], dtype=np.float64)
            k += 4
        elif tok == "CHANNELS":
            n = int(tokens[k + 1])
            joints[stack[-1]]["channels"] = tuple(tokens[k + 2:k + 2 + n])
            k += 2 + n
        else:
            raise ValueError(f"unexpected token {tok!r}")
    if stack:
        raise ValueError("unbalanced braces")
    return joints


def read_bvh(path: str | Path) -> Bvh:
    """Parse a BVH file (HIERARCHY of ROOT/JOINT/End Site with OFFSET and CHANNELS, then MOTION)."""
    p = Path(path)
    head, sep, motion_text = p.read_text(encoding="utf-8").partition("MOTION")
    tokens = head.split()
    if not sep or not tokens or tokens[0] != "HIERARCHY":
        raise ValueError(f"{p}: not a BVH file (HIERARCHY, then MOTION)")
    try:
        joints = _parse_hierarchy(tokens)
    except (IndexError, ValueError) as exc:
        raise ValueError(f"{p}: HIERARCHY not readable ({exc or 'it ends too early'})") from None
    lines = [ln.strip() for ln in motion_text.strip().splitlines()]
    try:
        n_frames = int(lines[0].split(":", 1)[1])
        frame_time = float(lines[1].split(":", 1)[1])
    except (IndexError, ValueError) as exc:
        raise ValueError(f"{p}: MOTION needs 'Frames:' and 'Frame Time:' lines") from exc
    n_ch = sum(len(j["channels"]) for j in joints)
    rows = [[float(v) for v in ln.split()] for ln in lines[2:2 + n_frames] if ln]
    if len(rows) != n_frames or any(len(r) != n_ch for r in rows):
        raise ValueError(f"{p}: expected {n_frames} frames of {n_ch} values")
    bj = tuple(BvhJoint(j["name"], j["parent"], j["offset"], j["channels"], j["end"]) for j in joints)
    return Bvh(bj, frame_time, np.array(rows, dtype=np.float64).reshape(n_frames, n_ch))


def _axis_matrices(axis: str, deg: FloatArray) -> FloatArray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    one, zero = np.ones_like(a), np.zeros_like(a)
    rows = {"X": [[one, zero, zero], [zero, c, -s], [zero, s, c]],
            "Y": [[c, zero, s], [zero, one, zero], [-s, zero, c]],
            "Z": [[c, -s, zero], [s, c, zero], [zero, zero, one]]}[axis]
    return np.moveaxis(np.array(rows), -1, 0)


def forward_kinematics(bvh: Bvh) -> dict[str, FloatArray]:
    """World position (frames, 3) of every joint and End Site, in the file's units: each joint's
    rotation is the product of its rotation channels in the order listed (R = R₁·R₂·R₃, local), its
    position = parent position + parent rotation · (OFFSET + position channels)."""
    n = bvh.motion.shape[0]
    rot: list[FloatArray] = []
    pos: dict[str, FloatArray] = {}
    col = 0
    for j in bvh.joints:
        r = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        local = np.broadcast_to(j.offset, (n, 3)).copy()
        for ch in j.channels:
            v = bvh.motion[:, col]
            col += 1
            axis, kind = ch[0].upper(), ch[1:].lower()
            if kind == "position":
                local[:, "XYZ".index(axis)] += v
            elif kind == "rotation":
                r = r @ _axis_matrices(axis, v)
            else:
                raise ValueError(f"unknown BVH channel {ch!r}")
        if j.parent < 0:
            world_r, world_p = r, local
        else:
            parent_r, parent_p = rot[j.parent], pos[bvh.joints[j.parent].name]
            world_r, world_p = parent_r @ r, parent_p + np.einsum("nij,nj->ni", parent_r, local)
        rot.append(world_r)
        pos[j.name] = world_p
    return pos


# ---------------------------------------------------------------------------------------------------------
# From a recording to what each format needs: the offline path (agof_viz.offline)


def _need_two(trial: offline.Trial) -> None:
    sensors = trial.sensors
    if UPPER not in sensors or FORE not in sensors:
        raise ValueError(f"{trial.name} has sensor(s) {sensors}: joint angles and BVH need the upper-arm "
                         f"({UPPER}) and forearm ({FORE}) sensors; export --to sto instead")


def _where_from(res: offline.Offline) -> str:
    """What the estimates are, for the log and the file's header (one line, no '=')."""
    said = res.described
    if any(e.recorded for e in res.estimates.values()):
        return said
    if res.trial.recorded:
        return said.replace("filtered here", "re-filtered here, not the recorded estimates")
    return f"{said}: the recording has no estimates"


def _lengths(res: offline.Offline, log: Log) -> tuple[float, float]:
    """Upper arm and forearm (m): the recorded arm's, else Winter's for 1.75 m (said so)."""
    limb = res.limb
    if res.trial.limb is None:
        log(f"{res.trial.name}: no segment lengths recorded: Winter's for 1.75 m "
            f"({limb.upper_arm_length:.3f} m, {limb.forearm_length:.3f} m)")
    return limb.upper_arm_length, limb.forearm_length


def default_output(recording: str | Path, to: str) -> Path:
    """Where an export goes by default: into ``exports/`` beside the recording, ``NAME.sto``,
    ``NAME.joint-angles.csv``, ``NAME.mot``, ``NAME.bvh``."""
    p = Path(recording)
    paths = SessionPaths(p.with_suffix("")) if p.suffix.lower() in BROAD_SUFFIXES else session_paths(p)
    return paths.export(to)


def time_origin(trial: offline.Trial) -> tuple[float, dict[str, str]]:
    """The exports' time origin (the trial's first sample, the timeline's 0) and the header lines that name
    it: ``time_base`` and ``source_t0``, the source's clock there (a session's sidecar keeps it)."""
    t0 = trial.t0
    recorded = trial.sidecar.get("source_t0")
    clock = t0 + float(recorded) if isinstance(recorded, int | float) else t0
    return t0, {"time_base": TIME_BASE, "source_t0": _num(clock)}


def _stderr(text: str) -> None:
    print(f"note: {text}", file=sys.stderr)


def export_session(recording: str | Path, to: str, out: str | Path | None = None, units: Units = "m", *,
                   bodies: Mapping[int, str] | None = None, log: Log | None = None, refilter: bool = False,
                   params: AgofParams | None = None) -> Path:
    """Export a recording as ``to`` (sto, csv, mot or bvh); returns the path written.

    A session's estimates are exported **as recorded** (their parameters named in the log and the file's
    header); a recording without estimates (a plain v1 CSV, a BROAD trial) is filtered here (recommended
    mode). ``refilter`` (or ``params``) re-filters every sensor instead — with ``params``, else the recorded
    parameters and their changes, else the recommended mode — and says so. The joint angles come from the
    offline path (:mod:`agof_viz.offline`): one timeline, the recorded limb calibration, else an N-pose on
    the first still second (``log`` says so; default: stderr). ``out``: a file or a folder (default:
    ``exports/`` beside the recording, :func:`default_output`); times count from the recording's first
    sample (:func:`time_origin`). ``bodies``: OpenSim body per sensor id (default humerus_r / radius_r,
    ``_l`` on a left arm)."""
    fmt = to.lower().lstrip(".")
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {to!r}: use one of {', '.join(FORMATS)}")
    if units not in ("m", "cm"):
        raise ValueError(f"units must be 'm' or 'cm', not {units!r}")
    say = log or _stderr
    trial = offline.load(recording)
    for note in trial.notes:
        say(note)
    if trial.skipped:
        say(f"{trial.name}: {trial.skipped} unreadable row(s) ignored (e.g. a line cut by a crash)")
    if fmt != "sto":
        _need_two(trial)
    dest = Path(out) if out is not None else default_output(trial.base, fmt)
    if out is None:
        if dest.parent.name == EXPORTS:  # exports/ beside the recording, made if need be
            dest.parent.mkdir(exist_ok=True)
    elif str(out).endswith(("/", "\\")):  # "out/": a folder, made if need be
        dest.mkdir(parents=True, exist_ok=True)
    if dest.is_dir():
        dest = dest / (trial.name + OUTPUT_SUFFIX[fmt])
    refilter = refilter or params is not None
    # .sto carries each sensor's own estimates (OpenSense's IMU placer puts them on the model itself); the
    # angle exports rest on the elbow constraint's forearm, as the viewer's arm does
    res = offline.process(trial, params, refilter=refilter, facing=0.0, pose=fmt != "sto",
                          joint=None if fmt == "sto" else "2d")
    where = _where_from(res)
    say(f"{trial.name}: orientations {where}")
    for note in res.notes:
        say(note)
    t0, time_meta = time_origin(trial)
    meta = {"estimates": where, **time_meta}
    if fmt == "sto":
        return _export_sto(res, dest, bodies, meta, t0, say)
    if res.pose is None:
        raise ValueError(f"{trial.name}: the arm could not be calibrated, so there are no joint angles "
                         "(see the notes above); export --to sto still works")
    rows = res.rows()
    if not rows.any():
        raise ValueError(f"{trial.name}: no row with both filters initialised to export")
    t = res.aligned.t[rows] - t0
    pose = res.pose
    if fmt in ("csv", "mot"):
        valid = {k: v[rows] for k, v in res.validity.items()}  # type: ignore[union-attr]
        angles = {k: np.where(valid[k] == Reason.OK, v[rows], math.nan) for k, v in pose.angles.items()}
        if fmt == "csv":
            return write_angles_csv(dest, t, angles, metadata=meta, validity=valid)
        return write_mot(dest, t, angles, name=f"{trial.name} joint angles (agof-viz)", metadata=meta,
                         validity=valid)
    body = res.limb.calibration.body  # type: ignore[union-attr]
    say(f"{trial.name}: BVH frame 0 is at t = {t[0]:.3f} s, {TIME_BASE}")
    return write_bvh(dest, t, pose.humerus[rows], pose.forearm[rows], _lengths(res, say), units,
                     side=res.limb.side, ground_from_enu=ground_from_enu(body))


def _export_sto(res: offline.Offline, dest: Path, bodies: Mapping[int, str] | None, meta: dict[str, str],
                t0: float, say: Log) -> Path:
    """Every sensor's estimates on the one timeline, from the N-pose (or every filter initialised) on, in
    the Y-up ground of the recorded calibration (else ENU turned by R_x(−90°))."""
    trial, a = res.trial, res.aligned
    keep = np.ones(a.t.size, bool)
    if res.start is not None and a.t[0] < res.start and np.any(a.t >= res.start):
        keep = a.t >= res.start
        say(f"{trial.name}: .sto starts at t = {a.t[keep][0] - t0:.3f} s, {res.start_why}: IMUPlacer takes "
            "the first row as the model's default pose")
    side = (trial.limb or res.limb).side
    suffix = "_l" if side == "left" else "_r"
    names = {UPPER: f"humerus{suffix}", FORE: f"radius{suffix}", **(bodies or {})}
    sensors = sorted(res.estimates)
    columns = {names.get(s, f"sensor{s}"): a.quat[s][keep] for s in sensors}
    if len(columns) != len(sensors):
        raise ValueError(f"two sensors map to the same body: {names}")
    recorded = trial.limb.calibration if trial.limb is not None else None
    body = recorded.body if recorded is not None else None
    if body is None:
        say(f"{trial.name}: no limb calibration, so the subject's heading is unknown: ground is X east, "
            "Y up, Z south (ENU turned by R_x(-90°))")
    ground = ("X forward as the subject faced at calibration, Y up, Z right; sensor_to_opensim_rotations "
              "0 0 0" if body is not None else "X east, Y up, Z south (ENU turned by R_x(-90 deg))")
    lost = []  # where a sensor sent nothing for longer than STALE_AFTER: held, or no rows
    for s, column in zip(sensors, columns, strict=True):
        own = res.estimates[s].t
        own = own[(own >= a.t[keep][0]) & (own <= a.t[keep][-1])]
        for k in np.flatnonzero(np.diff(own) > STALE_AFTER).tolist():
            label = column if column.endswith("_imu") else f"{column}_imu"
            lost.append(f"{label} {Reason.SENSOR_LOST.value} {own[k] - t0:.3f}-{own[k + 1] - t0:.3f} s")
    if lost:
        say(f"{trial.name}: no data for more than {STALE_AFTER:g} s: {'; '.join(lost)}")
    note = (f"invalid_stretches lists each stretch a sensor sent nothing for longer than {STALE_AFTER:g} s "
            "(its last orientation is held there, or the rows are missing)")
    return write_sto(dest, a.t[keep] - t0, columns, ground_from_enu=ground_from_enu(body),
                     metadata={"ground": ground, **meta, "validity": note,
                               "invalid_stretches": "; ".join(lost) if lost else "none"})


# ---------------------------------------------------------------------------------------------------------
# Command line


def _parse_bodies(text: str) -> dict[int, str]:
    out = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        sid, sep, name = item.partition("=")
        if not sep or not sid.strip().isdigit() or not name.strip():
            raise argparse.ArgumentTypeError(f"--bodies: {item!r} is not SENSOR=BODY (e.g. 1=ulna_r)")
        out[int(sid)] = name.strip()
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m agof_viz.export RECORDING --to sto|csv|mot|bvh [-o PATH] [--units m|cm] [--refilter]``.

    Exit codes (as ``python -m agof_viz.recordings``): 0 written; 2 a bad option, a missing or unreadable
    recording, or nothing to export, with a one-line reason on stderr (``agof_viz.export: …``)."""
    parser = argparse.ArgumentParser(
        prog="python -m agof_viz.export",
        description="Export a recording: OpenSense orientations (.sto), joint angles (.csv, .mot) or BVH. "
                    "A session's estimates are exported as recorded; --refilter computes them again.")
    parser.add_argument("recording", help="NAME.csv (or any file of the session, or NAME), BROAD .mat/.hdf5")
    parser.add_argument("--to", required=True, choices=FORMATS, help="output format")
    parser.add_argument("-o", "--out", help="output file or folder (default: exports/ beside the recording)")
    parser.add_argument("--units", choices=("m", "cm"), default="m", help="BVH lengths (default m)")
    parser.add_argument("--bodies", type=_parse_bodies, default=None,
                        help="OpenSim body per sensor for .sto, e.g. 0=humerus_r,1=ulna_r")
    parser.add_argument("--refilter", action="store_true",
                        help="re-filter the raw samples instead of exporting the recorded estimates (with "
                             "the recorded parameters, or --mode); the output says so")
    parser.add_argument("--mode", choices=("recommended", "paper"), default=None,
                        help="re-filter with this AGOF mode (implies --refilter)")
    args = parser.parse_args(argv)
    params = None if args.mode is None else (AgofParams.paper() if args.mode == "paper"
                                             else AgofParams.recommended())
    try:
        path = export_session(args.recording, args.to, args.out, args.units, bodies=args.bodies,
                              refilter=args.refilter, params=params)
    except (OSError, ValueError) as exc:
        print(f"agof_viz.export: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
