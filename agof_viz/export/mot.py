"""Joint angles for OpenSim (.mot): degrees, ``nan`` where not valid, and a 1/0 validity column per angle."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agof_viz.export.common import (
    VALID_SUFFIX,
    FloatArray,
    angle_columns,
    header_value,
    num,
    read_header,
    validity_columns,
)
from agof_viz.validity import TEXT, Reason

MOT_VALIDITY = ("each <angle>_valid column: 1 the angle is valid on that row, 0 it is not and its value is "
                "nan; why not: " + "; ".join(f"{r.value} ({TEXT[r]})" for r in Reason if r != Reason.OK)
                + " (the reason per row is in the _angles.csv export)")
"""The ``.mot`` header's ``validity`` line."""


def write_mot(path: str | Path, t: npt.ArrayLike, angles: Mapping[str, npt.ArrayLike], *,
              name: str = "agof-viz joint angles", metadata: Mapping[str, str] | None = None,
              validity: Mapping[str, npt.ArrayLike] | None = None) -> Path:
    """An OpenSim motion file (the layout IMU IK writes): name line, ``version=1``, ``nRows``,
    ``nColumns`` (time included), ``inDegrees=yes``, any ``metadata`` as more ``key=value`` lines,
    ``endheader``, TAB-separated ``time`` and angle columns in degrees; ``nan`` where an angle is not
    valid. With ``validity`` (per angle, a reason code per row) each angle has a numeric
    ``<angle>_valid`` column beside it (1 valid, 0 not: OpenSim reads numbers only) and the header a
    ``validity`` line explaining the codes."""
    tt, cols = angle_columns(t, angles)
    flags = validity_columns(tt.size, list(cols), validity)
    if flags is not None:
        cols = {k: c for name, v in cols.items()
                for k, c in ((name, v), (name + VALID_SUFFIX, (flags[name] == Reason.OK).astype(float)))}
        metadata = {**(metadata or {}), "validity": MOT_VALIDITY}
    out = Path(path)
    with open(out, "w", encoding="utf-8", newline="\n") as fh:
        fh.write(f"{header_value(name)}\nversion=1\nnRows={tt.size}\nnColumns={len(cols) + 1}\n"
                 "inDegrees=yes\n")
        fh.writelines(f"{header_value(k)}={header_value(v)}\n" for k, v in (metadata or {}).items())
        fh.write("endheader\n")
        fh.write("\t".join(["time", *cols]) + "\n")
        values = [v.tolist() for v in cols.values()]
        for i, ti in enumerate(tt.tolist()):
            fh.write("\t".join([num(ti), *(num(v[i]) for v in values)]) + "\n")
    return out


def read_mot(path: str | Path) -> tuple[dict[str, str], FloatArray, dict[str, FloatArray]]:
    """Read an OpenSim ``.mot``/double ``.sto``: header until ``endheader`` (the name line under
    ``header``), then ``time`` and value columns (TABs, or whitespace in hand-written files)."""
    p = Path(path)
    lines = p.read_text(encoding="utf-8").split("\n")
    header, i = read_header(lines, p)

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
