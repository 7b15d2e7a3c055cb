"""The session format (``docs/recording-format.md``): a session's files, their names and headers, and the
sidecar's parts; what the writer writes and the reader reads.

A session ``NAME`` is five plain files side by side: the raw samples (``NAME.csv``, the replayable v1
CSV of :mod:`agof_viz.recordings.raw`), the estimates, the joint angles, the parameter changes and a JSON
sidecar; its exports go into ``exports/`` beside them (:meth:`SessionPaths.export`). Every time in them is
seconds since the session's first sample (the timeline's 0); the sidecar keeps the source's clock there
(``source_t0``). Floats are written with ``repr`` and read with ``float``, so they come back bit for bit
(``nan`` and ``inf`` included); JSON has no infinity, so a non-finite parameter is the string ``"inf"``
(``"-inf"``, ``"nan"``) and ``None`` is ``null``.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from agof_viz.filters.fields import params_from_dict, params_to_dict
from agof_viz.limb import SegmentCalibration, UpperLimb

__all__ = ["EXPORTS", "EXPORT_SUFFIXES", "FLUSH_INTERVAL", "TIME_BASE", "SessionPaths", "free_session",
           "params_from_dict", "params_to_dict", "session_paths"]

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
EXPORT_SUFFIXES = {"sto": ".sto", "csv": ".joint-angles.csv", "mot": ".mot", "bvh": ".bvh",
                   "opensense": ".opensense"}
"""Export format → the suffix after ``NAME`` in :data:`EXPORTS` (``exports/NAME.joint-angles.csv``;
``exports/NAME.opensense`` is a folder: the OpenSim bundle of :mod:`agof_viz.export.opensense`)."""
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
    free one of ``NAME-2``, ``NAME-3``, … (a check, not a reservation:
    :func:`agof_viz.recordings.writer.create_session` creates the files exclusively, so a race still cannot
    overwrite)."""
    wanted = paths = session_paths(path)
    k = 1
    while paths.taken():
        k += 1
        paths = wanted.with_name(f"{wanted.base.name}-{k}")
    return paths


# --- sidecar parts (parameters: agof_viz.filters.fields, the one table of the filter's fields) ---------
def limb_to_dict(limb: UpperLimb) -> dict[str, Any]:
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


def limb_from_dict(d: Mapping[str, Any]) -> UpperLimb:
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


def calibrations_to_dict(calibrations: Mapping[str, Any]) -> dict[str, Any]:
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
