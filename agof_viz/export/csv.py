"""Joint angles for spreadsheets (.joint-angles.csv): degrees, empty cells where not valid, and each angle's
reason code beside it."""

from __future__ import annotations

import math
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
    validity_columns,
)
from agof_viz.validity import Reason, ReasonArray


def write_angles_csv(path: str | Path, t: npt.ArrayLike, angles: Mapping[str, npt.ArrayLike], *,
                     metadata: Mapping[str, str] | None = None,
                     validity: Mapping[str, npt.ArrayLike] | None = None) -> Path:
    """Joint angles for spreadsheets: one ``#`` line saying units and sequences (and one ``# key: value``
    line per ``metadata`` item), then ``time`` and one column per angle (degrees); NaN (not valid on
    that row) is an empty cell. With ``validity`` (per angle, a reason code per row: ``Reason``) each
    angle has its ``<angle>_valid`` column beside it."""
    tt, cols = angle_columns(t, angles)
    flags = validity_columns(tt.size, list(cols), validity)
    out = Path(path)
    with open(out, "w", encoding="utf-8", newline="\n") as fh:
        fh.write("# agof-viz joint angles: time s (see time_base), angles degrees; "
                 "shoulder_plane/elevation/axial ISB Y-X'-Y'', shoulder_xzy_* X-Z'-Y'', "
                 "elbow_* ISB Z-X'-Y''; empty = not valid"
                 + ("" if flags is None else f"; <angle>{VALID_SUFFIX} = ok or why not ("
                    + " ".join(r.value for r in Reason if r != Reason.OK) + ")") + "\n")
        fh.writelines(f"# {header_value(k)}: {header_value(v)}\n" for k, v in (metadata or {}).items())
        labels = [c for name in cols for c in ((name,) if flags is None else (name, name + VALID_SUFFIX))]
        fh.write(",".join(["time", *labels]) + "\n")
        values = [v.tolist() for v in cols.values()]
        codes = [] if flags is None else [[r.value for r in f] for f in flags.values()]
        for i, ti in enumerate(tt.tolist()):
            cells = [repr(v[i]) if math.isfinite(v[i]) else "" for v in values]
            if codes:
                cells = [c for pair in zip(cells, (f[i] for f in codes), strict=True) for c in pair]
            fh.write(",".join([num(ti), *cells]) + "\n")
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
