"""From a recording to an export: the offline path (:mod:`agof_viz.offline`) gives one timeline, the
estimates (as recorded, or re-filtered) and the joint angles; :func:`export_session` hands them to the
format's writer."""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from agof_viz import offline
from agof_viz.core import FORE, UPPER
from agof_viz.export.bvh import write_bvh
from agof_viz.export.common import TIME_BASE, Log, Units, ground_from_enu, num
from agof_viz.export.csv import write_angles_csv
from agof_viz.export.mot import write_mot
from agof_viz.export.sto import write_sto
from agof_viz.filters.agof import AgofParams
from agof_viz.limb import SegmentCalibration
from agof_viz.recordings.format import EXPORT_SUFFIXES, EXPORTS, SessionPaths, session_paths
from agof_viz.recordings.raw import BROAD_SUFFIXES
from agof_viz.validity import STALE_AFTER, Reason

FORMATS: tuple[str, ...] = ("sto", "csv", "mot", "bvh", "opensense")
OUTPUT_SUFFIX = EXPORT_SUFFIXES
"""Output ``NAME`` + suffix, in ``exports/`` beside the recording by default (``.joint-angles.csv``: never
one character away from the session's own ``NAME.angles.csv``)."""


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
    return t0, {"time_base": TIME_BASE, "source_t0": num(clock)}


def _stderr(text: str) -> None:
    print(f"note: {text}", file=sys.stderr)


def export_session(recording: str | Path, to: str, out: str | Path | None = None, units: Units = "m", *,
                   bodies: Mapping[int, str] | None = None, log: Log | None = None, refilter: bool = False,
                   params: AgofParams | None = None, model: str | Path | None = None, side: str | None = None,
                   run: bool = False) -> Path:
    """Export a recording as ``to`` (sto, csv, mot or bvh); returns the path written.

    A session's estimates are exported **as recorded** (their parameters named in the log and the file's
    header); a recording without estimates (a plain v1 CSV, a BROAD trial) is filtered here (recommended
    mode). ``refilter`` (or ``params``) re-filters every sensor instead — with ``params``, else the recorded
    parameters and their changes, else the recommended mode — and says so. The joint angles come from the
    offline path (:mod:`agof_viz.offline`): one timeline, the recorded limb calibration, else an N-pose on
    the first still second (``log`` says so; default: stderr). ``out``: a file or a folder (default:
    ``exports/`` beside the recording, :func:`default_output`); times count from the recording's first
    sample (:func:`time_origin`). ``bodies``: OpenSim body per sensor id (default humerus_r / radius_r,
    ``_l`` on a left arm). ``opensense``: the folder of :mod:`agof_viz.export.opensense` (``model``,
    ``side`` and ``run`` are its options; ``out`` is the folder)."""
    fmt = to.lower().lstrip(".")
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {to!r}: use one of {', '.join(FORMATS)}")
    if units not in ("m", "cm"):
        raise ValueError(f"units must be 'm' or 'cm', not {units!r}")
    say = log or _stderr
    if fmt == "opensense":
        from agof_viz.export.opensense import export_opensense

        return export_opensense(recording, out, model=model, side=side, run=run, log=say, refilter=refilter,
                                params=params)
    if model is not None or run or side is not None:
        raise ValueError("--model, --side and --run are options of --to opensense")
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
                t0: float, say: Log, *, side: str | None = None,
                calibration: SegmentCalibration | None = None) -> Path:
    """Every sensor's estimates on the one timeline, from the N-pose (or every filter initialised) on, in
    the Y-up ground of the recorded calibration (else ENU turned by R_x(−90°)). The OpenSim bundle passes
    its ``side`` and ``calibration`` (the recorded one, else the offline path's N-pose), so that its ground
    is always a body frame."""
    trial, a = res.trial, res.aligned
    keep = np.ones(a.t.size, bool)
    if res.start is not None and a.t[0] < res.start and np.any(a.t >= res.start):
        keep = a.t >= res.start
        say(f"{trial.name}: .sto starts at t = {a.t[keep][0] - t0:.3f} s, {res.start_why}: IMUPlacer takes "
            "the first row as the model's default pose")
    side = side or (trial.limb or res.limb).side
    suffix = "_l" if side == "left" else "_r"
    names = {UPPER: f"humerus{suffix}", FORE: f"radius{suffix}", **(bodies or {})}
    sensors = sorted(res.estimates)
    columns = {names.get(s, f"sensor{s}"): a.quat[s][keep] for s in sensors}
    if len(columns) != len(sensors):
        raise ValueError(f"two sensors map to the same body: {names}")
    recorded = calibration or (trial.limb.calibration if trial.limb is not None else None)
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
