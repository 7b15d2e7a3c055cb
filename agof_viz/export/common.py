"""What the export formats share: the Y-up ground, exact numbers, checked times and OpenSim-style
headers, the angle and validity columns of the joint-angle tables."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.validity import Reason, ReasonArray

FloatArray = npt.NDArray[np.float64]
Units = Literal["m", "cm"]
Log = Callable[[str], None]

TIME_BASE = "seconds since the recording's first sample (the timeline's 0)"
"""What ``time`` is in every export (a session's own files count from the same sample)."""
ENU_TO_OPENSIM: FloatArray = qt.from_rotvec([-math.pi / 2.0, 0.0, 0.0])
"""R_x(−90°): ENU → Y-up ground with X east, Y up, Z south (docs/kinematics.md §3)."""


def ground_from_enu(body: npt.ArrayLike | None = None) -> FloatArray:
    """ENU → export ground: the calibration's body frame (``body`` = body → ENU) when known, else
    :data:`ENU_TO_OPENSIM`; both are Y up, the first also faces the model's +X."""
    if body is None:
        return ENU_TO_OPENSIM.copy()
    b = np.asarray(body, dtype=np.float64).reshape(4)
    return qt.canonical(qt.conjugate(b / np.linalg.norm(b)))


def num(v: float) -> str:
    """Exact text for a float (``repr``), ``nan`` for a missing value (what OpenSim's stod accepts)."""
    return repr(float(v)) if math.isfinite(v) else "nan"


def sample_rate(t: FloatArray) -> float:
    dt = np.diff(t)
    dt = dt[dt > 0]
    return 1.0 / float(np.median(dt)) if dt.size else 0.0


def check_time(t: npt.ArrayLike) -> FloatArray:
    arr = np.asarray(t, dtype=np.float64).reshape(-1)
    if arr.size == 0:
        raise ValueError("nothing to export: no rows")
    if not np.all(np.isfinite(arr)):
        raise ValueError("times must be finite")
    return arr


def header_value(text: str) -> str:
    if any(c in text for c in "\r\n=") or not text.strip():
        raise ValueError(f"header value {text!r} must be one non-empty line without '='")
    return text


def read_header(lines: list[str], path: Path) -> tuple[dict[str, str], int]:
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


VALID_SUFFIX = "_valid"


def validity_columns(n: int, names: Sequence[str],
                      validity: Mapping[str, npt.ArrayLike] | None) -> dict[str, ReasonArray] | None:
    if validity is None:
        return None
    out = {}
    for name in names:
        codes = np.empty(n, dtype=object)
        codes[:] = [Reason(c) for c in np.asarray(validity.get(name, [Reason.OK] * n), dtype=object)]
        out[name] = codes
    return out


def angle_columns(t: npt.ArrayLike, angles: Mapping[str, npt.ArrayLike]) -> tuple[FloatArray,
                                                                                    dict[str, FloatArray]]:
    tt = check_time(t)
    cols = {name: np.asarray(v, dtype=np.float64).reshape(-1) for name, v in angles.items()}
    for name, v in cols.items():
        if v.size != tt.size:
            raise ValueError(f"{name}: {v.size} values for {tt.size} times")
        if not name or any(c.isspace() or c in ",\"" for c in name):
            raise ValueError(f"column {name!r}: no spaces, commas or quotes")
    if not cols:
        raise ValueError("nothing to export: no angle columns")
    return tt, cols
