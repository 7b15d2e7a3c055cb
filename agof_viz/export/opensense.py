"""The OpenSim bundle (``--to opensense``): a folder that OpenSense's IMUPlacer and IMU IK run as given.

Why a folder: the ``.sto`` alone left the user to write two setup files, find a model whose arm can
move, and get the frames, the time range and the heading right by hand; each mistake fails silently (a
wrong heading places the sensors on a rotated arm). The bundle holds:

* ``NAME.sto``: the orientations, as ``--to sto`` writes them (Y-up ground = the body frame of the limb
  calibration, so ``sensor_to_opensim_rotations`` is ``0 0 0``), from the N-pose on;
* ``NAME.calibration.sto``: one row at the N-pose (the first row of ``NAME.sto``) plus ``torso_imu``,
  the body frame the limb calibration fixed (the identity in this ground): IMUPlacer's base IMU, heading
  axis ``x``. Its heading correction is therefore exactly zero whatever the subject faced, because the
  facing is already in the ground; a heading taken from an arm sensor's axis would rotate the arm
  against the fixed trunk by that sensor's strap angle, and IMU IK applies no heading correction of its
  own, so any non-zero correction would skew the IK;
* the model: the project's own arm (:mod:`agof_viz.export.osim_model`, its default pose the arm's pose
  at the calibration row as ``limb.py`` reads it, so its IK coordinates are the project's ISB angles) or
  a copy of the user's model with the side's arm unlocked;
* ``imu_placer.xml``, ``imu_ik.xml`` (paths relative to the folder; run from inside it), ``README.txt``.

``--run`` runs both in a child process whose working folder is the bundle (OpenSim's ``opensim.log``
and every result land there, a crash of the native code cannot take the caller down).
"""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from agof_viz import offline
from agof_viz.core import UPPER
from agof_viz.export.common import TIME_BASE, Log, num
from agof_viz.export.osim_model import OWN_COORDINATES, ArmModel, ModelEdit, own_model_xml, suffix, unlock_arm
from agof_viz.export.sto import read_sto, write_sto
from agof_viz.filters.agof import AgofParams
from agof_viz.limb import UpperLimb
from agof_viz.validity import STALE_AFTER

PLACER_SETUP = "imu_placer.xml"
IK_SETUP = "imu_ik.xml"
README = "README.txt"
LOG = "opensim.log"
BASE_IMU = "torso_imu"
HEADING_AXIS = "x"
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
NO_OPENSIM = ("agof_viz.export: --run needs OpenSim's Python package (pip install 'agof-viz[opensim]' or "
              "pip install opensim); the bundle is written and runs in OpenSim as its README.txt says")


@dataclasses.dataclass(frozen=True)
class Bundle:
    """The files of a bundle (names relative to ``folder``) and what went into them."""

    folder: Path
    name: str
    side: str
    model: str
    placed_model: str
    orientations: str
    calibration: str
    motion: str
    time_range: tuple[float, float]
    facing: float | None
    """The compass bearing the subject faced at the limb calibration (None: no magnetometer reference)."""
    edit: ModelEdit | None
    """What was changed in a user's model (None: the project's own model)."""
    invalid_stretches: str = "none"
    """The orientations' stretches without data (the ``.sto`` header's ``invalid_stretches``)."""


def _xml(tag: str, fields: dict[str, str]) -> str:
    body = "".join(f"\t\t<{k}>{v}</{k}>\n" for k, v in fields.items())
    return (f'<?xml version="1.0" encoding="UTF-8" ?>\n<OpenSimDocument Version="40600">\n\t<{tag}>\n'
            f"{body}\t</{tag}>\n</OpenSimDocument>\n")


def placer_xml(b: Bundle) -> str:
    """IMUPlacer's setup: the calibration row, the base IMU and its heading axis, no further rotation."""
    return _xml("IMUPlacer", {"model_file": b.model, "base_imu_label": BASE_IMU,
                              "base_heading_axis": HEADING_AXIS, "sensor_to_opensim_rotations": "0 0 0",
                              "orientation_file_for_calibration": b.calibration,
                              "output_model_file": b.placed_model})


def ik_xml(b: Bundle) -> str:
    """IMU IK's setup: the placed model, the data's own time range (OpenSim's default stops at 2 s)."""
    t0, t1 = b.time_range
    return _xml("IMUInverseKinematicsTool", {
        "results_directory": ".", "model_file": b.placed_model, "constraint_weight": "Inf",
        "accuracy": "1e-06", "time_range": f"{num(t0)} {num(t1)}", "output_motion_file": b.motion,
        "report_errors": "true", "sensor_to_opensim_rotations": "0 0 0", "orientations_file": b.orientations})


def run_command() -> str:
    """The one command that runs a bundle, from inside its folder (OpenSim's Python package)."""
    return (f"python -c \"import opensim as o; o.IMUPlacer('{PLACER_SETUP}').run(False); "
            f"o.IMUInverseKinematicsTool('{IK_SETUP}').run(False)\"")


def _trust(b: Bundle) -> str:
    """What the bundle's README says of the rows that cannot be trusted, and why."""
    text = (f"Stretches where a sensor sent nothing for more than {STALE_AFTER:g} s: {b.invalid_stretches} "
            "(its last orientation is held there, and so are the angles IK finds). With the arm hanging "
            "the shoulder is at its gimbal lock: only the sum of its plane of elevation and axial rotation "
            "is defined, and as the arm leaves the side in another plane IK's elevation may lag for a moment "
            "(agof-viz's docs/kinematics.md section 6).")
    if b.facing is None:
        text += (" This recording has no magnetometer: each orientation is its own sensor's 6D filter's, "
                 "whose heading drifts with its gyro's bias, and the two drift apart, so the angles IK "
                 "finds drift with them over minutes. agof-viz's own joint angles (the angles file, --to "
                 "csv or mot) rest on the elbow constraint instead, with a validity column per angle.")
    return text


def readme_text(b: Bundle) -> str:
    """What each file is, the one command that runs it, what to expect."""
    s = suffix(b.side)
    if b.edit is None:
        model = (f"{b.model}: the project's own arm (agof-viz): torso welded to ground; shoulder{s} "
                 f"(shoulder_plane{s}, shoulder_elevation{s}, shoulder_axial{s}: ISB Y-X'-Y'' of the humerus "
                 f"relative to the torso, elevation negative when the arm is raised); elbow{s} "
                 f"(elbow_flex{s}, "
                 f"elbow_carrying{s} locked at the calibration's carrying angle, pro_sup{s}: ISB Z-X'-Y'' of "
                 "the forearm relative to the humerus, pronation positive, 0 = palm forward). Its IK "
                 "coordinates are agof-viz's joint angles of these orientations (its docs/kinematics.md "
                 "section 2). Its "
                 "default pose is the arm's pose at the calibration row.")
    else:
        e = b.edit
        model = (f"{b.model}: a copy of your model. Two sensors on one arm measure only that arm, so "
                 f"the {b.side} arm's coordinates are unlocked ({', '.join(e.unlocked)}) and every other "
                 f"one is locked at its default value ({len(e.locked)} coordinates"
                 + (f"; {', '.join(e.coupled)} follow their coupler constraints" if e.coupled else "")
                 + "); ranges widened so the "
                 "arm can move as recorded (shoulder flexion past 90 deg, supination past the N-pose): "
                 + ("; ".join(e.widened) if e.widened else "none needed") + ". IMUPlacer registers the "
                 "calibration row to this model's default pose, which should be the N-pose (arm hanging, "
                 "palm forward).")
    heading = ("the subject's facing at calibration is already applied (ground X = the direction faced"
               + (f", compass {b.facing:.0f} deg" if b.facing is not None else "") + ")")
    t0, t1 = b.time_range
    return f"""OpenSim bundle written by agof-viz ({b.name}, {b.side} arm)

Run it (from inside this folder; OpenSim 4.5 or later):

    {run_command()}

(python -m agof_viz.export <recording> --to opensense --run does the same, in this folder).

Files:
  {b.orientations}  sensor orientations (quaternions w,x,y,z, sensor -> ground), time {TIME_BASE};
      ground is Y up, X forward, Z right: {heading}, so sensor_to_opensim_rotations is 0 0 0.
  {b.calibration}  one row at the N-pose (the first row above) and {BASE_IMU}, the trunk frame
      the limb calibration fixed (the identity here): IMUPlacer's base IMU, heading axis {HEADING_AXIS}. Its
      heading correction is 0 by construction; an arm sensor's axis would rotate the arm against the trunk.
{_wrap(model)}
  {PLACER_SETUP}  IMUPlacer: places the IMU frames on the model from the calibration row,
      writes {b.placed_model}.
  {IK_SETUP}  IMU inverse kinematics over the whole recording ({num(t0)} to {num(t1)} s), writes
      {b.motion} (degrees) and the orientation errors (*_orientationErrors.sto).
  {LOG}  OpenSim's log (when run with --run).

What to expect: {b.motion} has one row per row of {b.orientations}. Two sensors measure the upper arm
and the forearm only: the trunk is taken as fixed at calibration, so trunk lean or turn afterwards
shows up as shoulder motion.

Which rows to trust ({b.motion} carries no validity of its own):
{_wrap(_trust(b))}
"""


def _wrap(text: str) -> str:
    import textwrap

    return textwrap.fill(text, width=100, initial_indent="  ", subsequent_indent="      ")


def _limb_for(res: offline.Offline, side: str | None, say: Log) -> UpperLimb:
    limb = res.limb
    if res.npose is None or limb.calibration is None:
        raise ValueError(f"{res.trial.name}: the arm could not be calibrated (no N-pose; see the notes "
                         "above), so there is no body frame to place the sensors in; export --to sto still "
                         "works")
    if side is not None and side != limb.side:
        say(f"{res.trial.name}: recorded as a {limb.side} arm; exported as a {side} arm as asked (--side)")
        limb = dataclasses.replace(limb, side=side)  # type: ignore[arg-type]
    return limb


def default_pose(limb: UpperLimb, upper: np.ndarray, fore: np.ndarray) -> dict[str, float]:
    """The own model's default pose: the angles ``limb.py`` reads on the calibration row (``upper[0]``,
    ``fore[0]``, sensor → the bundle's ground). In the N-pose the shoulder is at its gimbal lock, where
    only plane + axial is defined; the split is taken from the first row the arm is raised out of the lock
    (its plane of elevation), so that IK, which follows the motion continuously from this pose, leaves
    the lock on ISB's branch (elevation ≤ 0) instead of the equivalent (plane + 180°, −elevation,
    axial + 180°)."""
    from agof_viz.export.osim_model import ANGLE_OF
    from agof_viz.limb import GIMBAL_MARGIN

    at = UpperLimb(limb.side, limb.upper_arm_length, limb.forearm_length, limb.hand_length,
                   dataclasses.replace(limb.calibration, body=IDENTITY)).pose(upper, fore).angles  # type: ignore[arg-type]
    default = {c: float(at[ANGLE_OF[c]][0]) for c in OWN_COORDINATES}
    out = np.flatnonzero(np.abs(at["shoulder_elevation"]) > GIMBAL_MARGIN)
    if abs(default["shoulder_elevation"]) < GIMBAL_MARGIN and out.size:
        turn = default["shoulder_plane"] + default["shoulder_axial"]
        plane = float(at["shoulder_plane"][out[0]])
        default["shoulder_plane"] = plane
        default["shoulder_axial"] = (turn - plane + 180.0) % 360.0 - 180.0
    return default


def write_bundle(recording: str | Path, dest: Path, *, model: str | Path | None = None,
                 side: str | None = None,
                 log: Log, refilter: bool = False, params: AgofParams | None = None) -> Bundle:
    """Write the bundle for ``recording`` into the folder ``dest`` (made if need be); returns what it
    wrote. ``model``: a user's ``.osim`` to copy with the arm unlocked (default: the project's own)."""
    from agof_viz.export.session import _export_sto, _need_two, _where_from, time_origin

    if side is not None:
        suffix(side)  # checked before the work
    if model is not None and not Path(model).is_file():
        raise ValueError(f"--model {model}: no such file")
    trial = offline.load(recording)
    for note in trial.notes:
        log(note)
    _need_two(trial)
    res = offline.process(trial, params, refilter=refilter or params is not None, facing=0.0, pose=True,
                          joint=None)  # each sensor's own estimates, as the .sto carries them
    where = _where_from(res)
    log(f"{trial.name}: orientations {where}")
    limb = _limb_for(res, side, log)
    cal = limb.calibration
    assert cal is not None
    dest.mkdir(parents=True, exist_ok=True)
    name = trial.name
    t0, time_meta = time_origin(trial)
    sto = _export_sto(res, dest / f"{name}.sto", None, {"estimates": where, **time_meta}, t0, log,
                      side=limb.side, calibration=cal)
    header, t, quats = read_sto(sto)
    s = suffix(limb.side)
    upper, fore = quats[f"humerus{s}_imu"], quats[f"radius{s}_imu"]
    calibration = f"{name}.calibration.sto"
    write_sto(dest / calibration, t[:1], {**{k: v[:1] for k, v in quats.items()}, BASE_IMU: IDENTITY[None]},
              metadata={k: header[k] for k in ("ground", "time_base", "source_t0") if k in header}
              | {"calibration": f"the first row of {sto.name} (the N-pose); {BASE_IMU} is the trunk frame "
                                "fixed at the limb calibration"})
    mag = bool(np.isfinite(trial.raw[UPPER].mag).any()) if UPPER in trial.raw else False
    facing = None
    if mag:
        from agof_viz.limb import facing_of

        facing = facing_of(cal.body)
    if model is None:
        # the segments in this ground are the sensors times the offsets (the ground is the body frame)
        default = default_pose(limb, upper, fore)
        model_name, edit = f"{name}.arm{s}.osim", None
        arm = ArmModel(limb.side, limb.upper_arm_length, limb.forearm_length, default)
        (dest / model_name).write_text(own_model_xml(arm), encoding="utf-8")
        log(f"{name}: the project's own arm model, carrying angle {default['elbow_carrying']:.2f}°")
    else:
        model_name = f"{Path(model).stem}.{limb.side}-arm.osim"
        edit = unlock_arm(model, dest / model_name, limb.side)
        log(f"{name}: {model_name}: unlocked {', '.join(edit.unlocked)}; locked {len(edit.locked)} others"
            + (f"; widened {'; '.join(edit.widened)}" if edit.widened else ""))
    stem = Path(model_name).stem
    b = Bundle(dest, name, limb.side, model_name, f"{stem}.placed.osim", sto.name, calibration,
               f"{name}.ik.mot", (float(t[0]), float(t[-1])), facing, edit,
               header.get("invalid_stretches", "none"))
    (dest / PLACER_SETUP).write_text(placer_xml(b), encoding="utf-8")
    (dest / IK_SETUP).write_text(ik_xml(b), encoding="utf-8")
    (dest / README).write_text(readme_text(b), encoding="utf-8")
    return b


# ---------------------------------------------------------------------------------------------------------
# Running it


def opensim_available() -> bool:
    """Whether ``import opensim`` works here (checked without importing it into this process)."""
    import importlib.util

    return importlib.util.find_spec("opensim") is not None


_CHILD = """
import sys, opensim as o
o.Logger.removeFileSink()
o.Logger.addFileSink({log!r})
o.Logger.setLevelString("info")
o.IMUPlacer({placer!r}).run(False)
o.IMUInverseKinematicsTool({ik!r}).run(False)
"""


@dataclasses.dataclass(frozen=True)
class RunResult:
    """An OpenSim run of a bundle: the motion it wrote and how long it took (s)."""

    motion: Path
    seconds: float


def run_bundle(folder: str | Path, motion: str, timeout: float = 1800.0) -> RunResult:
    """IMUPlacer then IMU IK in a child Python whose working folder is the bundle; OpenSim logs to the
    bundle's ``opensim.log`` only (its console output is kept from the caller's). RuntimeError with the
    log's last lines when OpenSim fails; the ``.mot`` named ``motion`` must exist afterwards."""
    d = Path(folder).resolve()
    code = _CHILD.format(log=str(d / LOG), placer=PLACER_SETUP, ik=IK_SETUP)
    start = time.perf_counter()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run([sys.executable, "-c", code], cwd=d, capture_output=True, text=True,
                          timeout=timeout, env=env, check=False)
    seconds = time.perf_counter() - start
    out = d / motion
    if proc.returncode != 0 or not out.is_file():
        tail = "\n".join((proc.stderr or proc.stdout or "").strip().splitlines()[-5:])
        raise RuntimeError(f"OpenSim failed (exit {proc.returncode}) in {d}; see {d / LOG}: {tail}")
    return RunResult(out, seconds)


def export_opensense(recording: str | Path, out: str | Path | None, *, model: str | Path | None = None,
                     side: str | None = None, run: bool = False, log: Log, refilter: bool = False,
                     params: AgofParams | None = None) -> Path:
    """``--to opensense``: the bundle folder (``out``, default ``exports/NAME.opensense`` beside the
    recording); with ``run``, OpenSim runs it there. ValueError (exit 2) for ``run`` without OpenSim,
    checked before anything is written."""
    from agof_viz.export.session import default_output

    if run and not opensim_available():
        raise ValueError(NO_OPENSIM.removeprefix("agof_viz.export: "))
    dest = Path(out) if out is not None else default_output(recording, "opensense")
    if dest.exists() and not dest.is_dir():
        raise ValueError(f"{dest} is a file: the OpenSim bundle is a folder")
    b = write_bundle(recording, dest, model=model, side=side, log=log, refilter=refilter, params=params)
    for stale in (b.motion, b.motion + "_orientationErrors.sto"):  # an earlier run's: not of these files
        (dest / stale).unlink(missing_ok=True)
    log(f"{b.name}: OpenSim bundle in {dest}: {', '.join(sorted(p.name for p in dest.iterdir()))}")
    if run:
        r = run_bundle(dest, b.motion)
        log(f"{b.name}: OpenSim ran IMUPlacer and IMU IK in {r.seconds:.1f} s: {r.motion}")
    return dest


def rms(a: np.ndarray, b: np.ndarray) -> float:
    """Root-mean-square difference (degrees in, degrees out), angles wrapped to ±180° first."""
    d = (np.asarray(a, float) - np.asarray(b, float) + 180.0) % 360.0 - 180.0
    d = d[np.isfinite(d)]
    return float(math.sqrt(float(np.mean(d * d)))) if d.size else math.nan


__all__ = [
    "BASE_IMU",
    "HEADING_AXIS",
    "IK_SETUP",
    "NO_OPENSIM",
    "PLACER_SETUP",
    "README",
    "Bundle",
    "RunResult",
    "export_opensense",
    "ik_xml",
    "opensim_available",
    "placer_xml",
    "readme_text",
    "run_bundle",
    "write_bundle",
]
