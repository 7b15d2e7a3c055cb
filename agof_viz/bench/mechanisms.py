"""What each mechanism of the recommended mode is worth on BROAD and dfjimu: one change at a time, both ways.

Adds each mechanism alone to the paper mode, removes each one alone from the recommended mode, tries the
options it leaves off on top of it, and prints the mean total RMSE over the BROAD trials (BROAD metric,
as in ``accuracy``), the worst trial and the worst ratio to vqf from the same run, and the mean relative
orientation RMSE over the dfjimu recordings (6D, each heading aligned at 5 s, as in ``accuracy``; vqf 6D
in the same run). The figures of ``docs/recommended-mode.md`` come from here."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from agof_viz.bench.broad import broad_errors, broad_trials, load_trial, progress
from agof_viz.filters import peers
from agof_viz.filters.agof import AgofParams, agof_batch

# name → (changes that add it to the paper mode, changes that remove it from the recommended mode)
MECHANISMS: dict[str, tuple[dict[str, object], dict[str, object]]] = {
    "proportional correction (tilt 1/s, heading 1/9 s, ≤ 2β)":
        ({"jacobian": "tangent", "correction": "proportional"}, {"correction": "fixed"}),
    "accelerometer low-pass 3 s in a gyro frame": ({"acc_lowpass": 3.0}, {"acc_lowpass": 0.0}),
    "bias learned only at rest": ({"bias_rule": "rest"}, {"bias_rule": "eq19", "bias_freeze": False}),
    "heading-only magnetometer":
        ({"jacobian": "tangent", "mag_correction": "heading_only"}, {"mag_correction": "full"}),
    "dip test 5°": ({"eps_dip": AgofParams().eps_dip}, {"eps_dip": None}),
    "dip-adaptive magnetic reference": ({"mag_ref": "dip_adaptive"}, {"mag_ref": "fixed"}),
    "vector selection (ε_a, ε_m tests)": ({}, {"selection": "off"}),
    "exact (exp) integrator, Δt cap": ({"integrator": "exp", "dt_max": 0.1},
                                       {"integrator": "euler", "dt_max": float("inf")}),
    "bias freeze while rejected (eq. 19 only)": ({"bias_freeze": True}, {}),
    "predict, then correct": ({"predict_first": True}, {"predict_first": False}),
    "ε_a 1 m/s² (paper: 0.25)": ({"eps_acc": 1.0}, {"eps_acc": 0.25}),
    "ε_a from the norm at rest": ({"gravity_ref": "initial"}, {"gravity_ref": "fixed"}),
    "bias learned in motion (τ 20 s)": ({"bias_motion_tau": 20.0}, {"bias_motion_tau": 0.0}),
    "gyro saturation response": ({"sat_recovery": 2.0}, {"sat_recovery": 0.0}),
}
# Options the recommended mode leaves off, tried on top of it.
EXTRAS: dict[str, dict[str, object]] = {
    "magnetometer hysteresis 0.5 s": {"mag_clean_time": 0.5},
    "magnetometer hysteresis 0.5 s, ε_m 4 µT": {"mag_clean_time": 0.5, "eps_mag": 4.0},
    "low-passed field tests (0.3 s)": {"mag_test_tau": 0.3},
    "low-passed field tests (0.3 s), ε_m 3 µT": {"mag_test_tau": 0.3, "eps_mag": 3.0},
    "looser ε_m (6 µT)": {"eps_mag": 6.0},
    "no accelerometer test (ε_a = ∞)": {"eps_acc": float("inf")},
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--broad", type=Path, default=None, help="folder of BROAD trials (.mat/.hdf5)")
    parser.add_argument("--trials", default="", help="only trials whose name contains one of these (comma)")
    parser.add_argument("--dfjimu", type=Path, default=None, help="folder of dfjimu recordings (.mat)")
    parser.add_argument("--json", metavar="FILE", help="write {config: {trial: total RMSE}} in degrees")


def configs() -> dict[str, AgofParams]:
    """The configurations compared, by label."""
    out = {"paper": AgofParams.paper(), "recommended": AgofParams()}
    for name, (add, remove) in MECHANISMS.items():
        if add:
            out[f"paper + {name}"] = AgofParams.paper(**add)
        if remove:
            out[f"recommended − {name}"] = AgofParams(**remove)
    for name, changes in EXTRAS.items():
        out[f"recommended + {name}"] = AgofParams(**changes)
    return out


def run(args: argparse.Namespace) -> int:
    files = broad_trials(args)
    if not files:
        return 1
    cases = configs()
    have_vqf = peers.available("vqf")
    results: dict[str, dict[str, float]] = {name: {} for name in cases}
    vqf: dict[str, float] = {}
    started = time.perf_counter()
    for i, path in enumerate(files, 1):
        progress(i - 1, len(files), path.stem, started)
        a, movement = load_trial(path)
        for name, params in cases.items():
            q = agof_batch(a.t, a.gyr, a.acc, a.mag, params).quat
            results[name][path.stem] = broad_errors(q, a.truth, movement)["total"]  # type: ignore[arg-type]
        if have_vqf:
            q = peers.RUNNERS["vqf"][1](a.t, a.gyr, a.acc, a.mag)
            vqf[path.stem] = broad_errors(q, a.truth, movement)["total"]  # type: ignore[arg-type]
    joint = _dfjimu(cases, args.dfjimu, have_vqf)
    print(f"\nMean total RMSE over {len(files)} BROAD trials (degrees), one change at a time; dfjimu: mean "
          f"relative RMSE over {len(next(iter(joint.values()), {}))} recordings (6D)")
    print(f"  {'configuration':72s} {'mean':>6s} {'worst':>6s} {'÷vqf':>6s} {'dfjimu':>7s}")
    rows = list(results.items()) + ([("vqf (same run)", vqf)] if vqf else [])
    for name, per_trial in rows:
        values = np.array(list(per_trial.values()))
        ratio = max(per_trial[k] / vqf[k] for k in per_trial) if vqf else float("nan")
        jm = np.mean(list(joint[name].values())) if joint.get(name) else float("nan")
        print(f"  {name:72s} {values.mean():6.2f} {values.max():6.2f} {ratio:6.2f} {jm:7.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps({**results, **({"vqf": vqf} if vqf else {}),
                                               "dfjimu": joint}, indent=1))
    return 0


def _dfjimu(cases: dict[str, AgofParams], folder: Path | None, have_vqf: bool) -> dict[str, dict[str, float]]:
    """Each configuration (and vqf 6D) on the dfjimu recordings: {config: {recording: relative RMSE}};
    empty where the recordings are absent."""
    from agof_viz.bench import dfjimu
    from agof_viz.recordings.raw import read_joint_trial

    out: dict[str, dict[str, float]] = {name: {} for name in cases}
    if have_vqf:
        out["vqf (same run)"] = {}
    for path in dfjimu.joint_files(folder or dfjimu.default_dfjimu()):
        trial = read_joint_trial(path)
        for name, params in cases.items():
            q1, q2 = (agof_batch(s.t, s.gyr, s.acc, None, params).quat for s in trial.sensors)
            out[name][trial.name] = dfjimu.relative_rmse(trial, q1, q2)
        if have_vqf:
            q1, q2 = (peers.run_vqf(s.t, s.gyr, s.acc, s.mag) for s in trial.sensors)
            out["vqf (same run)"][trial.name] = dfjimu.relative_rmse(trial, q1, q2)
    return out
