"""OpenSense orientations (.sto): one ``<body>_imu`` column of ``w,x,y,z`` per sensor
(docs/kinematics.md §3)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.export.common import FloatArray, check_time, header_value, num, read_header, sample_rate

STO_VERSION = 3
OPENSIM_VERSION = "4.6"


def write_sto(path: str | Path, t: npt.ArrayLike, quats_by_body: Mapping[str, npt.ArrayLike], *,
              ground_from_enu: npt.ArrayLike | None = None, data_rate: float | None = None,
              metadata: Mapping[str, str] | None = None) -> Path:
    """Write an OpenSense orientation table (docs/kinematics.md §3): TAB-separated columns ``time`` and
    ``<body>_imu`` (a key already ending in ``_imu`` is kept), cells ``w,x,y,z``.

    ``quats_by_body``: (N, 4) sensor orientations per OpenSim body name. ``ground_from_enu``: when
    given, the quaternions are sensor → ENU and are turned into the ground frame here (and the
    rotation is recorded in the header); otherwise they are written as they are."""
    tt = check_time(t)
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
    rate = sample_rate(tt) if data_rate is None else float(data_rate)
    meta = {"DataRate": f"{rate:.6f}", "DataType": "Quaternion", "version": str(STO_VERSION),
            "OpenSimVersion": OPENSIM_VERSION, "inDegrees": "no"}
    if rot is not None:
        meta["ground_from_enu"] = ",".join(num(v) for v in rot)
    for key, value in (metadata or {}).items():
        meta[header_value(key)] = header_value(value)
    out = Path(path)
    with open(out, "w", encoding="utf-8", newline="\n") as fh:
        fh.writelines(f"{k}={v}\n" for k, v in meta.items())
        fh.write("endheader\n")
        fh.write("\t".join(["time", *(name for name, _ in columns)]) + "\n")
        cells = [[",".join(num(v) for v in row) for row in q.tolist()] for _, q in columns]
        for i, ti in enumerate(tt.tolist()):
            fh.write("\t".join([num(ti), *(c[i] for c in cells)]) + "\n")
    return out


def read_sto(path: str | Path) -> tuple[dict[str, str], FloatArray, dict[str, FloatArray]]:
    """Read a quaternion ``.sto`` as OpenSim's STOFileAdapter does: header until ``endheader``
    (``DataType`` must be ``Quaternion``), first column ``time``, TAB between columns, commas between
    the four components, CRLF tolerated, reading stops at an empty line."""
    p = Path(path)
    lines = p.read_text(encoding="utf-8").split("\n")
    header, i = read_header(lines, p)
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
