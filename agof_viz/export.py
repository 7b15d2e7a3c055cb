"""Export a recording for other tools: OpenSense orientations (.sto), joint angles (.csv, .mot), BVH.

Why: OpenSim/OpenSense, spreadsheets and animation tools each want their own file, and each silently
misreads a wrong frame or unit, so every writer here follows ``shared/docs/kinematics.md`` (§3.3 .sto,
§3.5 BVH), has a reader written to the same text, and the tests read each file back.

Frames and units:

* **Ground** (``.sto`` and ``.bvh``), Y up. With a limb calibration it is the body frame fixed at
  calibration: X the direction the subject faced, Y up, Z to the subject's right — OpenSim's ground
  convention (model facing +X), so IMUPlacer needs no heading correction and
  ``sensor_to_opensim_rotations`` stays ``0 0 0``. Without one: ENU turned by R_x(−90°) (X east, Y up,
  Z south), which is kinematics.md's ``sensor_to_opensim_rotations = (−π/2, 0, 0)`` already applied.
  The rotation used is written in the ``.sto`` header (``ground_from_enu=w,x,y,z``) and given by
  :func:`ground_from_enu`, so ``q_enu = ground_from_enu* ⊗ q_file``.
* ``.sto``: one ``<body>_imu`` column per sensor (``humerus_r_imu`` for sensor 0, ``radius_r_imu`` for
  sensor 1, ``_l`` on a left arm; the forearm sensor sits at the wrist and turns with pronation, so it
  is the radius), cells ``w,x,y,z`` = sensor → ground. It starts at the limb calibration (the N-pose)
  when there is one, else where every filter is initialised: IMUPlacer registers the first row.
* Joint angles (``.csv``, ``.mot``): degrees, the names of ``UpperLimb.pose().angles`` (sequences in
  ``agof_viz.limb``); an angle that is not meaningful on a row is an empty cell / ``nan``.
* BVH: ROOT ``RightUpperArm`` (the shoulder, at the origin) → JOINT ``RightForeArm`` → End Site (the
  wrist); rest pose = N-pose (arm hanging along −Y); rotations ``Zrotation Xrotation Yrotation``
  (R = Rz·Rx·Ry, local, degrees; on a right arm the elbow's are the ISB elbow angles); m or cm.

Times are the recording's own timestamps (s).

The session files (``docs/recording-format.md``) are read by :func:`agof_viz.recording.load_session`;
:func:`read_session_files` turns that into what the exporters need.
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

from agof_viz import quaternion as qt
from agof_viz.filters.agof import AgofParams, agof_batch, enu_from
from agof_viz.limb import UpperLimb, first_still_window
from agof_viz.recording import load_session, session_paths
from agof_viz.sources.files import Recording, sensor_arrays

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
Units = Literal["m", "cm"]
Log = Callable[[str], None]
FrameChanges = list[tuple[float, int | None, str]]

FORMATS: tuple[str, ...] = ("sto", "csv", "mot", "bvh")
OUTPUT_SUFFIX = {"sto": ".sto", "csv": "_angles.csv", "mot": ".mot", "bvh": ".bvh"}
"""Default output ``NAME`` + suffix, next to the recording (``_angles.csv`` so it never overwrites the
session's own ``NAME.angles.csv``)."""
UPPER, FORE = 0, 1  # sensor ids of the upper-arm and forearm sensors (as in the live pipeline)
STO_VERSION = 3
OPENSIM_VERSION = "4.6"
BVH_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")
JOINTS = ("shoulder", "elbow", "wrist", "hand")
ENU_TO_OPENSIM: FloatArray = qt.from_rotvec([-math.pi / 2.0, 0.0, 0.0])
"""R_x(−90°): ENU → Y-up ground with X east, Y up, Z south (kinematics.md §3.3)."""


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
    """Write an OpenSense orientation table (kinematics.md §3.3): TAB-separated columns ``time`` and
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


def write_angles_csv(path: str | Path, t: npt.ArrayLike, angles: Mapping[str, npt.ArrayLike]) -> Path:
    """Joint angles for spreadsheets: one ``#`` line saying units and sequences, then ``time`` and one
    column per angle (degrees); NaN (not meaningful on that row) is an empty cell."""
    tt, cols = _angle_columns(t, angles)
    out = Path(path)
    with open(out, "w", encoding="utf-8", newline="\n") as fh:
        fh.write("# agof-viz joint angles: time s, angles degrees; shoulder_plane/elevation/axial ISB "
                 "Y-X'-Y'', shoulder_xzy_* X-Z'-Y'', elbow_* ISB Z-X'-Y''; empty = not meaningful\n")
        fh.write(",".join(["time", *cols]) + "\n")
        values = [v.tolist() for v in cols.values()]
        for i, ti in enumerate(tt.tolist()):
            fh.write(",".join([_num(ti), *(repr(v[i]) if math.isfinite(v[i]) else "" for v in values)])
                     + "\n")
    return out


def read_angles_csv(path: str | Path) -> tuple[FloatArray, dict[str, FloatArray]]:
    """Read :func:`write_angles_csv`'s file back (``#`` lines skipped, empty cells → NaN)."""
    p = Path(path)
    lines = [ln for ln in p.read_text(encoding="utf-8").splitlines() if ln and not ln.startswith("#")]
    if not lines:
        raise ValueError(f"{p}: no header")
    labels = lines[0].split(",")
    if labels[0] != "time":
        raise ValueError(f"{p}: first column is {labels[0]!r}, expected 'time'")
    rows = [[float(c) if c else math.nan for c in ln.split(",")] for ln in lines[1:]]
    if any(len(r) != len(labels) for r in rows):
        raise ValueError(f"{p}: a row does not have {len(labels)} cells")
    data = np.array(rows, dtype=np.float64).reshape(len(rows), len(labels))
    return data[:, 0], {name: data[:, j] for j, name in enumerate(labels) if j}


def write_mot(path: str | Path, t: npt.ArrayLike, angles: Mapping[str, npt.ArrayLike], *,
              name: str = "agof-viz joint angles") -> Path:
    """An OpenSim motion file (the layout IMU IK writes): name line, ``version=1``, ``nRows``,
    ``nColumns`` (time included), ``inDegrees=yes``, ``endheader``, TAB-separated ``time`` and angle
    columns in degrees; ``nan`` where an angle is not meaningful."""
    tt, cols = _angle_columns(t, angles)
    out = Path(path)
    with open(out, "w", encoding="utf-8", newline="\n") as fh:
        fh.write(f"{_header_value(name)}\nversion=1\nnRows={tt.size}\nnColumns={len(cols) + 1}\n"
                 "inDegrees=yes\nendheader\n")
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
    return dt, grid, [_slerp_to(t, q, grid) for q in quats]


def write_bvh(path: str | Path, t: npt.ArrayLike, humerus: npt.ArrayLike, forearm: npt.ArrayLike,
              lengths: tuple[float, float], units: Units = "m", *, side: str = "right",
              ground_from_enu: npt.ArrayLike | None = None) -> Path:
    """The two-segment chain of kinematics.md §3.5: shoulder ROOT (position channels, zero) → elbow →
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
        with warnings.catch_warnings():  # "Gimbal lock detected": the rotation is still exact
            warnings.simplefilter("ignore", UserWarning)
            e = Rotation.from_quat(q, scalar_first=True).as_euler("ZXY", degrees=True)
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
# What the exporters take from a session (read by agof_viz.recording.load_session).


@dataclass
class AngleTable:
    """Joint angles and segments on one timeline (the session's ``NAME.angles.csv``, or computed)."""

    t: FloatArray
    angles: dict[str, FloatArray]
    """Degrees; NaN where not meaningful."""
    positions: dict[str, FloatArray]
    """(N, 3) m, ENU, shoulder at the origin."""
    humerus: FloatArray
    """(N, 4) segment → ENU."""
    forearm: FloatArray


@dataclass
class SessionData:
    """What the exporters need from a session (any part may be missing: a plain v1 CSV, a BROAD trial)."""

    base: Path
    """``NAME`` without suffix: outputs go next to it."""
    raw: Recording | None = None
    estimates: dict[int, tuple[FloatArray, FloatArray]] = field(default_factory=dict)
    """Per sensor: t (N,) and q (N, 4) sensor → ENU, as filtered live."""
    angles: AngleTable | None = None
    sidecar: dict[str, Any] = field(default_factory=dict)
    limb: UpperLimb | None = None
    """The recorded limb (side, lengths, calibration), when the sidecar has one."""
    frames: FrameChanges = field(default_factory=list)
    """Earth frame of the estimates from the params file: (t, sensor or None for all, frame) changes."""
    skipped: int = 0
    """Rows that could not be read (a line cut by a crash)."""
    notes: list[str] = field(default_factory=list)


def read_session_files(path: str | Path) -> SessionData:
    """What the exporters need from a session (any of its paths, or ``NAME``), a plain v1 CSV, a BROAD
    trial or a Fusion CSV, read by :func:`agof_viz.recording.load_session`."""
    try:
        session = load_session(path)
    except FileNotFoundError as exc:
        if str(exc).startswith("no such recording"):
            raise
        raise FileNotFoundError(f"no such recording: {path} ({exc})") from None
    data = SessionData(base=session.paths.base, sidecar=dict(session.info), limb=session.limb,
                       skipped=sum(session.skipped.values()), notes=list(session.notes))
    if session.samples:
        data.raw = Recording(list(session.samples), "session")
    data.estimates = {sid: (e.t, e.quat) for sid, e in session.estimates.items() if e.t.size}
    a = session.angles
    if len(a) and {"humerus", "forearm"} <= set(a.segments):
        ok = np.isfinite(a.t) & np.all(np.isfinite(np.hstack([a.segments["humerus"],
                                                               a.segments["forearm"]])), axis=1)
        data.skipped += int(np.count_nonzero(~ok))
        if ok.any():
            data.angles = AngleTable(a.t[ok], {k: v[ok] for k, v in a.angles.items()},
                                     {k: v[ok] for k, v in a.positions.items()},
                                     a.segments["humerus"][ok], a.segments["forearm"][ok])
    data.frames = [(c.t, c.sensor, c.params.frame) for c in session.params]
    return data


# ---------------------------------------------------------------------------------------------------------
# From a session to what each format needs


def _slerp_to(ts: FloatArray, q: FloatArray, t: FloatArray) -> FloatArray:
    """Orientations at times ``t`` by slerp between the samples around each (exact on a sample)."""
    if ts.size == 1:
        return np.repeat(q, t.size, axis=0)
    i = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, ts.size - 2)
    span = ts[i + 1] - ts[i]
    u = np.clip(np.divide(t - ts[i], span, out=np.zeros_like(t), where=span > 0), 0.0, 1.0)
    step = qt.to_rotvec(qt.multiply(qt.conjugate(q[i]), q[i + 1]))
    return qt.multiply(q[i], qt.from_rotvec(u[:, None] * step))


def _timeline(tracks: Sequence[tuple[FloatArray, FloatArray]]) -> tuple[FloatArray, list[FloatArray],
                                                                         list[npt.NDArray[np.intp]]]:
    """One time base for several sensors: the first sensor's times where all have data; the others
    slerped onto it (identical times stay exact). Also each sensor's last sample at or before."""
    start = max(float(t[0]) for t, _ in tracks)
    end = min(float(t[-1]) for t, _ in tracks)
    t0 = tracks[0][0]
    base = t0[(t0 >= start) & (t0 <= end)]
    if base.size == 0:
        raise ValueError("the sensors' recordings do not overlap in time")
    quats, index = [], []
    for ts, q in tracks:
        index.append(np.clip(np.searchsorted(ts, base, side="right") - 1, 0, ts.size - 1))
        quats.append(q[index[-1]] if ts is t0 else _slerp_to(ts, q, base))
    return base, quats, index


@dataclass
class _Filtered:
    t: FloatArray
    quat: FloatArray
    ready: BoolArray
    gyr: FloatArray


def _filter_raw(data: SessionData, log: Log) -> dict[int, _Filtered]:
    """AGOF (recommended mode) over each sensor of the raw samples, for recordings without estimates."""
    if data.raw is None or not data.raw.samples:
        raise ValueError(f"{data.base.name}: no raw samples to compute orientations from")
    out = {}
    for sid, a in sensor_arrays(data.raw.samples).items():
        res = agof_batch(a.t, a.gyr, a.acc, a.mag, AgofParams.recommended())
        out[sid] = _Filtered(a.t, res.quat, res.initialised, a.gyr)
    log(f"{data.base.name}: orientations computed from the raw samples with AGOF (recommended mode)")
    return out




def _to_enu(sid: int, t: FloatArray, q: FloatArray, changes: FrameChanges) -> FloatArray:
    """Estimates recorded in NED or NWU (``AgofParams.frame``) turned into ENU, change by change."""
    steps: list[tuple[float, str]] = []
    current = "ENU"
    for tc, sensor, frame in changes:  # a change for all sensors replaces each sensor's own
        if sensor is None or sensor == sid:
            current = frame
            steps.append((tc, current))
    if all(f == "ENU" for _, f in steps):
        return q
    starts = np.array([tc for tc, _ in steps])
    which = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(steps) - 1)
    out = q.copy()
    for k, (_, frame) in enumerate(steps):
        try:
            c = enu_from(frame)
        except ValueError as exc:
            raise ValueError(f"sensor {sid}: {exc} (in the params file)") from None
        rows = which == k
        if frame != "ENU" and rows.any():
            out[rows] = qt.canonical(qt.multiply(c, q[rows]))  # w ≥ 0, as the filter's
    return out


def _estimates(data: SessionData, log: Log) -> tuple[dict[int, tuple[FloatArray, FloatArray]], float | None,
                                                      str]:
    """Each sensor's recorded estimates (sensor → ENU), or the raw samples filtered here; and from when
    they are worth exporting (IMUPlacer registers the first row to the model's default pose, so it
    should be the N-pose with every filter initialised): the recorded limb calibration (first joint-angle
    row), or the first sample at which every filter here is initialised."""
    if data.estimates:
        est = {sid: (t, _to_enu(sid, t, q, data.frames)) for sid, (t, q) in data.estimates.items()}
        if data.angles is not None:
            return est, float(data.angles.t[0]), "the limb calibration (N-pose)"
        return est, None, ""
    tracks = _filter_raw(data, log)
    firsts = [f.t[np.argmax(f.ready)] for f in tracks.values() if f.ready.any()]
    start = max(firsts) if len(firsts) == len(tracks) else None
    return {sid: (f.t, f.quat) for sid, f in tracks.items()}, start, "every filter initialised"


def _limb(data: SessionData) -> UpperLimb:
    """The recorded limb, or a right arm with Winter's lengths for 1.75 m when the session has none."""
    return data.limb if data.limb is not None else UpperLimb()


def _need_two(data: SessionData, sensors: Sequence[int]) -> None:
    if UPPER not in sensors or FORE not in sensors:
        raise ValueError(f"{data.base.name} has sensor(s) {sorted(sensors)}: joint angles and BVH need the "
                         f"upper-arm ({UPPER}) and forearm ({FORE}) sensors; export --to sto instead")


def _angle_table(data: SessionData, limb: UpperLimb, log: Log) -> AngleTable:
    """The recorded joint angles, or angles computed from the raw samples (filtered here) and the
    sidecar's calibration, else an N-pose on the first still second (the live app's automatic step)."""
    if data.angles is not None:
        return data.angles
    if data.raw is None:
        _need_two(data, list(data.estimates))
        raise ValueError(f"{data.base.name}: no joint angles and no raw samples to compute them from")
    sensors = sorted({s.sensor for s in data.raw.samples})
    _need_two(data, sensors)
    tracks = _filter_raw(data, log)
    up, fore = tracks[UPPER], tracks[FORE]
    t, (q_u, q_f), (i_u, i_f) = _timeline([(up.t, up.quat), (fore.t, fore.quat)])
    ready = up.ready[i_u] & fore.ready[i_f]
    if limb.calibration is None:
        window = first_still_window(t, ready, up.gyr[i_u], fore.gyr[i_f])
        if window is None:
            raise ValueError(f"{data.base.name}: no limb calibration and no still second with both sensors "
                             "ready to take as the N-pose")
        limb.calibrate_static(q_u[window], q_f[window], facing=0.0)
        log(f"{data.base.name}: no limb calibration recorded; calibrated as an N-pose (arm hanging, elbow "
            f"extended, palm forward) on the first still second, t = {t[window[0]]:.2f}–"
            f"{t[window[-1]]:.2f} s, assuming the subject faced north (compass 0°)")
    pose = limb.pose(q_u[ready], q_f[ready])
    angles = {k: np.where(pose.unreliable[k], math.nan, v) if k in pose.unreliable else v
              for k, v in pose.angles.items()}
    return AngleTable(t[ready], angles, dict(pose.positions), pose.humerus, pose.forearm)


def _lengths(data: SessionData, limb: UpperLimb, table: AngleTable, log: Log) -> tuple[float, float]:
    """Upper arm and forearm (m): the sidecar's, else measured on the recorded joint positions (so the
    BVH still reproduces them), else the defaults."""
    meta = data.sidecar.get("limb")
    recorded = isinstance(meta, dict) and "upper_arm_length" in meta and "forearm_length" in meta
    if recorded or table is not data.angles:  # computed here: with the limb's own lengths
        return limb.upper_arm_length, limb.forearm_length
    p = table.positions
    if all(j in p for j in ("shoulder", "elbow", "wrist")):
        upper = np.linalg.norm(p["elbow"] - p["shoulder"], axis=1)
        lower = np.linalg.norm(p["wrist"] - p["elbow"], axis=1)
        ok = np.isfinite(upper) & np.isfinite(lower)
        if ok.any():
            log(f"{data.base.name}: segment lengths measured on the recorded joint positions")
            return float(np.median(upper[ok])), float(np.median(lower[ok]))
    log(f"{data.base.name}: no segment lengths recorded: Winter's for 1.75 m "
        f"({limb.upper_arm_length:.3f} m, {limb.forearm_length:.3f} m)")
    return limb.upper_arm_length, limb.forearm_length


def default_output(recording: str | Path, to: str) -> Path:
    """Where an export goes by default: next to the recording, ``NAME.sto``, ``NAME_angles.csv``,
    ``NAME.mot``, ``NAME.bvh``."""
    p = Path(recording)
    base = p.with_suffix("") if p.suffix.lower() in (".mat", ".hdf5", ".h5") else session_paths(p).base
    return base.with_name(base.name + OUTPUT_SUFFIX[to])


def _stderr(text: str) -> None:
    print(f"note: {text}", file=sys.stderr)


def export_session(recording: str | Path, to: str, out: str | Path | None = None, units: Units = "m", *,
                   bodies: Mapping[int, str] | None = None, log: Log | None = None) -> Path:
    """Export a recording as ``to`` (sto, csv, mot or bvh); returns the path written.

    Uses the session's estimates (``.sto``) or joint angles (the others); a recording without them is
    filtered here and, without a recorded limb calibration, calibrated as an N-pose on its first still
    second (``log`` says so; default: stderr). ``out``: a file or a folder (default: next to the
    recording). ``bodies``: OpenSim body per sensor id (default humerus_r / radius_r, ``_l`` on a left
    arm)."""
    fmt = to.lower().lstrip(".")
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {to!r}: use one of {', '.join(FORMATS)}")
    if units not in ("m", "cm"):
        raise ValueError(f"units must be 'm' or 'cm', not {units!r}")
    say = log or _stderr
    data = read_session_files(recording)
    for note in data.notes:
        say(note)
    if data.skipped:
        say(f"{data.base.name}: {data.skipped} unreadable row(s) ignored (e.g. a line cut by a crash)")
    dest = Path(out) if out is not None else default_output(data.base, fmt)
    if out is not None and str(out).endswith(("/", "\\")):  # "out/": a folder, made if need be
        dest.mkdir(parents=True, exist_ok=True)
    if dest.is_dir():
        dest = dest / (data.base.name + OUTPUT_SUFFIX[fmt])
    limb = _limb(data)
    body = limb.calibration.body if limb.calibration is not None else None
    if fmt == "sto":
        est, start, why = _estimates(data, say)
        sensors = sorted(est)
        t, quats, _ = _timeline([est[s] for s in sensors])
        if start is not None and t[0] < start and np.any(t >= start):
            keep = t >= start
            t, quats = t[keep], [q[keep] for q in quats]
            say(f"{data.base.name}: .sto starts at t = {t[0]:.3f} s, {why}: IMUPlacer takes the first row "
                "as the model's default pose")
        suffix = "_l" if limb.side == "left" else "_r"
        names = {UPPER: f"humerus{suffix}", FORE: f"radius{suffix}", **(bodies or {})}
        columns = {names.get(s, f"sensor{s}"): q for s, q in zip(sensors, quats, strict=True)}
        if len(columns) != len(sensors):
            raise ValueError(f"two sensors map to the same body: {names}")
        if body is None:
            say(f"{data.base.name}: no limb calibration, so the subject's heading is unknown: ground is "
                "X east, Y up, Z south (ENU turned by R_x(-90°))")
        ground = ("X forward as the subject faced at calibration, Y up, Z right; sensor_to_opensim_rotations "
                  "0 0 0" if body is not None else "X east, Y up, Z south (ENU turned by R_x(-90 deg))")
        return write_sto(dest, t, columns, ground_from_enu=ground_from_enu(body), metadata={"ground": ground})
    table = _angle_table(data, limb, say)
    body = limb.calibration.body if limb.calibration is not None else None
    if fmt == "csv":
        return write_angles_csv(dest, table.t, table.angles)
    if fmt == "mot":
        return write_mot(dest, table.t, table.angles, name=f"{data.base.name} joint angles (agof-viz)")
    if body is None:
        say(f"{data.base.name}: no limb calibration recorded with the joint angles: BVH ground is X east, "
            "Y up, Z south")
    return write_bvh(dest, table.t, table.humerus, table.forearm, _lengths(data, limb, table, say), units,
                     side=limb.side, ground_from_enu=ground_from_enu(body))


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
    """``python -m agof_viz.export RECORDING --to sto|csv|mot|bvh [-o PATH] [--units m|cm]``."""
    parser = argparse.ArgumentParser(
        prog="python -m agof_viz.export",
        description="Export a recording: OpenSense orientations (.sto), joint angles (.csv, .mot) or BVH.")
    parser.add_argument("recording", help="NAME.csv (or any file of the session, or NAME), BROAD .mat/.hdf5")
    parser.add_argument("--to", required=True, choices=FORMATS, help="output format")
    parser.add_argument("-o", "--out", help="output file or folder (default: next to the recording)")
    parser.add_argument("--units", choices=("m", "cm"), default="m", help="BVH lengths (default m)")
    parser.add_argument("--bodies", type=_parse_bodies, default=None,
                        help="OpenSim body per sensor for .sto, e.g. 0=humerus_r,1=ulna_r")
    args = parser.parse_args(argv)
    try:
        path = export_session(args.recording, args.to, args.out, args.units, bodies=args.bodies)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
