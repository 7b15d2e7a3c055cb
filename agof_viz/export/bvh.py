"""The arm as BVH (docs/kinematics.md §4): shoulder ROOT → elbow → End Site at the wrist, ``Zrotation
Xrotation Yrotation`` in degrees. (The reader and forward kinematics the tests check it with live in
``tests/bvh_reader.py``.)"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.export.common import FloatArray, Units, check_time, sample_rate

BVH_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")


def _uniform(t: FloatArray, *quats: FloatArray) -> tuple[float, FloatArray, list[FloatArray]]:
    """BVH has one frame time: keep evenly spaced rows as they are, else slerp onto an even grid."""
    if t.size < 2:
        return 0.0, t, list(quats)
    dt = 1.0 / sample_rate(t)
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
    tt = check_time(t)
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
