"""Joint-angle accuracy on the simulated arm: AGOF per sensor, N-pose calibration, ISB angles vs truth.

A 60 s scripted session of the simulator (default noise, gyro bias with drift, scale errors, jitter and
its magnetic-disturbance event on the forearm) goes through the offline path of the player and the
exporter (:mod:`agof_viz.offline`): filtered with AGOF in each mode, calibrated from the N-pose the
script holds at the start (1–3 s, facing the simulator's heading), decomposed into ISB angles.
RMSE against the simulator's ground truth, in degrees (shoulder plane and axial only where the ISB
sequence is not near its gimbal lock), and the RMS wrist-position error in cm."""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

from agof_viz import offline
from agof_viz.core import FORE, UPPER
from agof_viz.filters.agof import AgofParams
from agof_viz.limb import UpperLimb
from agof_viz.recordings.raw import Recording
from agof_viz.sources.simulator import Simulator

ANGLES = ("elbow_flexion", "elbow_pronation", "elbow_carrying", "shoulder_elevation", "shoulder_plane",
          "shoulder_axial", "shoulder_flexion", "shoulder_abduction")
TARGETS = {"elbow_flexion": 2.0, "elbow_pronation": 3.0, "shoulder_elevation": 2.0, "wrist_position_cm": 2.0}
CALIBRATION_WINDOW = (1.0, 3.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")
    parser.add_argument("--seconds", type=float, default=60.0, help="session length (default 60)")
    parser.add_argument("--json", metavar="FILE", help="write {angle_name: rmse_deg, wrist_position_cm}")


def evaluate(seed: int = 0, seconds: float = 60.0, params: AgofParams | None = None) -> dict[str, float]:
    """RMSE of each joint angle (degrees) and of the wrist position (cm) for one filter setting."""
    sim = Simulator(seed=seed)
    rec = sim.generate(seconds)
    trial = dataclasses.replace(offline.load(Recording(list(rec.samples()), "sim")),
                                npose_window=CALIBRATION_WINDOW)  # where the script holds the N-pose
    limb = UpperLimb(upper_arm_length=rec.lengths["upper_arm"], forearm_length=rec.lengths["forearm"],
                     hand_length=rec.lengths["hand"])
    res = offline.process(trial, params or AgofParams(), limb=limb, facing=sim.config.heading)
    if res.pose is None or res.npose is None or res.npose.rows is None:
        raise RuntimeError(f"the simulated arm was not calibrated: {'; '.join(res.notes)}")
    if not np.array_equal(res.aligned.t, rec.t):  # both sensors share the simulator's instants
        raise RuntimeError("the offline timeline is not the simulator's")
    est, w = res.pose, res.npose.rows
    truth = UpperLimb(upper_arm_length=limb.upper_arm_length, forearm_length=limb.forearm_length,
                      hand_length=limb.hand_length)
    truth.calibrate_static(rec.sensor_quat[UPPER][w], rec.sensor_quat[FORE][w], facing=sim.config.heading)
    # the true pose in the limb's definitions: clinical projections and where each angle is meaningful
    ref = truth.pose(rec.sensor_quat[0], rec.sensor_quat[1])
    out: dict[str, float] = {}
    for name in ANGLES:
        true = rec.angles.get(name, ref.angles[name])  # the simulator's own where it has them
        err = (est.angles[name] - true + 180.0) % 360.0 - 180.0
        if name in ref.unreliable:
            err = err[~ref.unreliable[name]]
        out[name] = float(np.sqrt(np.mean(err**2)))
    for joint in ("elbow", "wrist"):
        d = np.linalg.norm(est.positions[joint] - rec.positions[joint], axis=1)
        out[f"{joint}_position_cm"] = float(100.0 * np.sqrt(np.mean(d**2)))
    return out


def run(args: argparse.Namespace) -> int:
    results = {
        "recommended": evaluate(args.seed, args.seconds, AgofParams.recommended()),
        "paper": evaluate(args.seed, args.seconds, AgofParams.paper()),
    }
    print(f"Joint angles on the simulated arm, seed {args.seed}, {args.seconds:g} s, N-pose calibration "
          "(RMSE; degrees unless noted)")
    print(f"  {'':24s}{'recommended':>14s}{'paper':>10s}{'target':>10s}")
    for name in (*ANGLES, "elbow_position_cm", "wrist_position_cm"):
        target = TARGETS.get(name)
        rec, pap = results["recommended"][name], results["paper"][name]
        mark = "" if target is None else ("  ok" if rec <= target else "  MISSED")
        print(f"  {name:24s}{rec:14.2f}{pap:10.2f}{'' if target is None else f'{target:10.1f}'}{mark}")
    if args.json:
        payload: dict[str, object] = dict(results["recommended"])
        payload["paper"] = results["paper"]
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(payload, fh, indent=2)
    return 0
