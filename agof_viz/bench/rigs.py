"""The joint tracker on random two-segment rigs: how often, how fast and how truly it converges.

``python -m agof_viz.bench rigs --n 200 --seed S [--joint 1d|2d|3d] [--mag] [--json FILE] [--workers K]``
draws rigs S, S+1, … per joint type (:func:`agof_viz.rigs.random_rig`), runs
:func:`agof_viz.joints.track_pair` on each (6D; with ``--mag`` also 9D on the same readings) and judges it
against the truth. ``--only SEED`` runs one rig and prints its timeline.

Definitions (per rig; error = the angle of rel_true* ⊗ rel_est, rel_est = quat1* ⊗ quat2, in degrees):

* *flagged* samples: ``PairResult.converged`` true (the tracker claims the relative heading);
* the convergence clock starts at the rig's *informative onset* (:func:`agof_viz.rigs.informative`: the
  first sample whose motion makes the relative heading observable without magnetometers; a vertical hinge
  on a still base or a ball joint whose centre does not move tells nothing, whatever moves); the literal
  clock from the motion onset is printed too;
* *convergence time* t_c: the first sample at or after the motion onset that is flagged and from which
  ≥ 50 % of the remaining samples are flagged (``STAYS``), at least ``TAIL`` s before the end;
* *converged within 10 s to < 3°*: t_c ≤ clock + 10 s and the RMSE over the flagged samples from t_c on
  (the rig's *RMSE after convergence*) < 3°;
* *> 5°, > 10°*: shares of all flagged samples (any time, all rigs): every claim counts;
* *3σ coverage*: the share of flagged samples whose full relative-orientation error angle is within
  3 × ``heading_sigma`` — conservative (the angle includes the relative tilt's error, which the heading's
  σ does not cover); the coverage of the heading error alone (the twist about the vertical of
  quat2 ⊗ (quat1 ⊗ rel_true)*) is printed beside it;
* 9D/6D: the ratio of the two runs' RMSE over all samples from clock + 10 s (or the last ``TAIL`` s),
  whatever the flags: a rig whose 6D run never converges has a ratio too.

Targets (issue 19): ≥ 98 % converge within 10 s to < 3°; no flagged sample > 10°; < 0.1 % > 5°; 3σ
coverage ≥ 95 %; with magnetometers no rig worse than 1.1× its 6D run.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import shlex
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.joints import PairResult, track_pair
from agof_viz.rigs import Rig, RigRecording, random_rig, simulate

FloatArray = npt.NDArray[np.float64]

JOINTS = ("1d", "2d", "3d")
WITHIN = 10.0
"""s after the clock's start by which a rig must have converged …"""
CONVERGED_ERROR = 3.0
"""… to an RMSE below this (degrees)."""
STAYS = 0.5
"""Share of the remaining samples that must stay flagged from the convergence time on ("mostly"): the
tracker's σ honestly grows where the motion tells nothing (on the simulator's arm, which it tracks to
≈ 1°, 76–89 % of the samples after its first claim are flagged), so its flag may drop for a while."""
TAIL = 5.0
"""s: a convergence time must leave at least this much of the recording."""
TIMELINE_STEP = 2.0
TARGETS = {"converge": 0.98, "over10": 0.0, "over5": 0.001, "coverage": 0.95, "mag_ratio": 1.1}
WORST = 8


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--n", type=int, default=200, help="rigs per joint type (default 200)")
    parser.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    parser.add_argument("--joint", choices=JOINTS, help="one joint type (default: all three)")
    parser.add_argument("--mag", action="store_true", help="also run 9D (magnetometers) on each rig")
    parser.add_argument("--json", metavar="FILE", help="write every rig's figures and the summaries")
    parser.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    parser.add_argument("--only", type=int, metavar="SEED", help="run this one rig and print its timeline")
    parser.add_argument("--duration", type=float, default=None,
                        help="cut each rig to this many seconds (a quick look; the default keeps 60–120 s)")


# ---------------------------------------------------------------------------------------------------------
# One rig


def errors(rec: RigRecording, res: PairResult) -> tuple[FloatArray, FloatArray]:
    """Per sample the relative-orientation error angle and the relative heading's error (both in degrees,
    NaN estimates as 180°)."""
    rel_est = qt.multiply(qt.conjugate(res.quat1), res.quat2)
    err = np.degrees(qt.angle_between(rel_est, rec.rel))
    implied = qt.multiply(res.quat1, rec.rel)  # sensor 2 where the truth puts it, in the estimate's frame
    heading = np.degrees(np.abs(qt.twist_z(qt.multiply(res.quat2, qt.conjugate(implied)))))
    return np.where(np.isfinite(err), err, 180.0), np.where(np.isfinite(heading), heading, 180.0)


def convergence_index(t: FloatArray, flag: npt.NDArray[np.bool_], onset: float) -> int | None:
    """The first sample at or after ``onset`` that is flagged, from which ≥ ``STAYS`` of the rest stay
    flagged, at least ``TAIL`` s before the end (None if none)."""
    n = t.shape[0]
    rest_flagged = np.cumsum(flag[::-1])[::-1]
    share = rest_flagged / (n - np.arange(n))
    ok = flag & (share >= STAYS) & (t >= onset) & (t <= t[-1] - TAIL)
    idx = np.flatnonzero(ok)
    return int(idx[0]) if idx.size else None


def _rms(x: FloatArray) -> float:
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan


def judge(rig: Rig, rec: RigRecording, res: PairResult) -> dict[str, Any]:
    """One run's figures (see the module's definitions)."""
    err, heading = errors(rec, res)
    sigma3 = 3.0 * np.degrees(res.heading_sigma)
    flag = np.asarray(res.converged, dtype=bool) & np.isfinite(sigma3)
    clock = rec.informative_onset
    k = convergence_index(rec.t, flag, rig.motion_onset)
    t_c = math.inf if k is None else float(rec.t[k])
    after = flag & (np.arange(flag.shape[0]) >= (k if k is not None else flag.shape[0]))
    rmse = _rms(err[after])
    tail_from = min((clock if math.isfinite(clock) else rig.motion_onset) + WITHIN, float(rec.t[-1]) - TAIL)
    return {
        "t_converged": t_c,
        "since_clock": t_c - clock,
        "since_motion": t_c - rig.motion_onset,
        "rmse_converged": rmse,
        "flagged_share_after": float(np.mean(flag[k:])) if k is not None else 0.0,
        "converged_in_time": bool(t_c - clock <= WITHIN and rmse < CONVERGED_ERROR),
        "converged_in_time_from_motion": bool(t_c - rig.motion_onset <= WITHIN and rmse < CONVERGED_ERROR),
        "rmse_tail": _rms(err[rec.t >= tail_from]),
        "flagged": int(flag.sum()),
        "max_flagged_error": float(err[flag].max()) if flag.any() else 0.0,
        "over5": int(np.sum(err[flag] > 5.0)),
        "over10": int(np.sum(err[flag] > 10.0)),
        "covered": int(np.sum(err[flag] <= sigma3[flag])),
        "covered_heading": int(np.sum(heading[flag] <= sigma3[flag])),
    }


def _cut(rig: Rig, duration: float | None) -> Rig:
    import dataclasses

    return rig if duration is None else dataclasses.replace(rig, duration=min(rig.duration, duration))


def _pair(rec: RigRecording, joint: str, mag: bool) -> PairResult:
    return track_pair(rec.t, rec.gyr1, rec.acc1, rec.mag1 if mag else None, rec.gyr2, rec.acc2,
                      rec.mag2 if mag else None, joint=joint)  # type: ignore[arg-type]


def run_rig(task: tuple[int, str, bool, float | None]) -> dict[str, Any]:
    """Simulate rig (seed, joint), track it 6D (and 9D), judge each run."""
    seed, joint, mag, duration = task
    rig = _cut(random_rig(seed, joint), duration)
    rec = simulate(rig)
    out: dict[str, Any] = {"seed": seed, "joint": joint, "rig": rig.describe(), "samples": int(rec.t.size),
                           "motion_onset": rig.motion_onset, "informative_onset": rec.informative_onset,
                           "hinge_class": rig.hinge_class, "style": rig.style, "first": rig.first,
                           "time_offset_ms": 1e3 * rig.time_offset,
                           "acc_scale_pct": [100.0 * (s - 1.0) for s in rig.acc_scale]}
    start = time.perf_counter()
    out["6d"] = judge(rig, rec, _pair(rec, joint, False))
    if mag:
        out["9d"] = judge(rig, rec, _pair(rec, joint, True))
        a, b = out["9d"]["rmse_tail"], out["6d"]["rmse_tail"]
        out["mag_ratio"] = a / b if b > 0 else math.nan
    out["seconds"] = time.perf_counter() - start
    return out


# ---------------------------------------------------------------------------------------------------------
# Summaries


def _share(num: float, den: float) -> float:
    return num / den if den else math.nan


def summarise(rows: list[dict[str, Any]], mode: str) -> dict[str, Any]:
    """The figures over rigs of one joint type for one mode ('6d' or '9d')."""
    runs = [r[mode] for r in rows]
    observable = [r for r in rows if math.isfinite(r["informative_onset"])]
    rmse = np.array([x["rmse_converged"] for x in runs if math.isfinite(x["t_converged"])])
    flagged = sum(x["flagged"] for x in runs)
    out: dict[str, Any] = {
        "rigs": len(rows),
        "observable": len(observable),
        "converged_in_time": _share(sum(r[mode]["converged_in_time"] for r in observable), len(observable)),
        "converged_in_time_from_motion": _share(sum(x["converged_in_time_from_motion"] for x in runs),
                                                len(runs)),
        "converged_ever": _share(int(rmse.size), len(runs)),
        "rmse_median": float(np.median(rmse)) if rmse.size else math.nan,
        "rmse_p95": float(np.percentile(rmse, 95)) if rmse.size else math.nan,
        "rmse_max": float(rmse.max()) if rmse.size else math.nan,
        "flagged_samples": flagged,
        "over5": _share(sum(x["over5"] for x in runs), flagged),
        "over10": _share(sum(x["over10"] for x in runs), flagged),
        "coverage": _share(sum(x["covered"] for x in runs), flagged),
        "coverage_heading": _share(sum(x["covered_heading"] for x in runs), flagged),
    }
    if mode == "9d":
        ratio = np.array([r["mag_ratio"] for r in rows])
        out["mag_ratio_max"] = float(np.nanmax(ratio)) if np.isfinite(ratio).any() else math.nan
        out["mag_ratio_over"] = int(np.sum(ratio > TARGETS["mag_ratio"]))
    return out


def targets(summary: dict[str, Any], mode: str) -> dict[str, bool]:
    """Each of the issue's targets met (True) or not."""
    out = {
        f"≥ {TARGETS['converge']:.0%} converge within {WITHIN:g} s to < {CONVERGED_ERROR:g}°":
            summary["converged_in_time"] >= TARGETS["converge"],
        "no flagged sample > 10°": summary["over10"] == 0.0,
        f"< {TARGETS['over5']:.1%} flagged > 5°": summary["over5"] < TARGETS["over5"],
        f"3σ coverage ≥ {TARGETS['coverage']:.0%}": summary["coverage"] >= TARGETS["coverage"],
    }
    if mode == "9d":
        out[f"no rig 9D > {TARGETS['mag_ratio']:g}× 6D"] = summary["mag_ratio_over"] == 0
    return out


def _fmt(x: float, spec: str = ".2f") -> str:
    """``x`` formatted, or a dash as wide for inf and NaN."""
    width = int(spec.split(".")[0] or 0)
    return "—".rjust(width) if not math.isfinite(x) else format(x, spec)


def print_summary(joint: str, rows: list[dict[str, Any]], modes: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for mode in modes:
        s = summarise(rows, mode)
        passed = targets(s, mode)
        out[mode] = {"summary": s, "targets": passed}
        print(f"\n{joint} joint, {mode.upper()}: {s['rigs']} rigs ({s['observable']} observable without "
              f"magnetometers)")
        print(f"  converged within {WITHIN:g} s of informative motion to < {CONVERGED_ERROR:g}°: "
              f"{_fmt(100 * s['converged_in_time'], '.1f')} % (from the motion onset: "
              f"{_fmt(100 * s['converged_in_time_from_motion'], '.1f')} %; converged at all: "
              f"{_fmt(100 * s['converged_ever'], '.1f')} %)")
        print(f"  RMSE after convergence (per rig, °): median {_fmt(s['rmse_median'])}, p95 "
              f"{_fmt(s['rmse_p95'])}, max {_fmt(s['rmse_max'])}")
        print(f"  flagged samples {s['flagged_samples']}: > 5° {_fmt(100 * s['over5'], '.3f')} %, > 10° "
              f"{_fmt(100 * s['over10'], '.3f')} %; 3σ coverage {_fmt(100 * s['coverage'], '.1f')} % "
              f"(heading error alone {_fmt(100 * s['coverage_heading'], '.1f')} %)")
        if mode == "9d":
            print(f"  9D/6D RMSE ratio: max {_fmt(s['mag_ratio_max'])}, rigs > {TARGETS['mag_ratio']:g}×: "
                  f"{s['mag_ratio_over']}")
        print("  targets: " + "; ".join(f"{name} {'PASS' if ok else 'FAIL'}" for name, ok in passed.items()))
        worst = sorted(rows, key=lambda r: (-r[mode]["max_flagged_error"] if r[mode]["flagged"] else 0.0,
                                            -(r[mode]["rmse_tail"] if math.isfinite(r[mode]["rmse_tail"])
                                              else 0.0)))
        failed = [r["seed"] for r in rows if math.isfinite(r["informative_onset"])
                  and not r[mode]["converged_in_time"]]
        more = " …" if len(failed) > 40 else ""
        print(f"  not converged in time ({len(failed)}): seeds {failed[:40]}{more}")
        print(f"  worst by the largest flagged error (rerun one: --joint {joint} --only SEED"
              f"{' --mag' if mode == '9d' else ''}):")
        print(f"    {'seed':>5} {'t_c−clock':>9} {'RMSE conv':>9} {'max flag':>8} {'>5° %':>6} {'tail':>6}"
              "  rig")
        for r in worst[:WORST]:
            x = r[mode]
            over5 = 100 * x["over5"] / x["flagged"] if x["flagged"] else 0.0
            print(f"    {r['seed']:5d} {_fmt(x['since_clock'], '9.1f')} {_fmt(x['rmse_converged'], '9.2f')} "
                  f"{x['max_flagged_error']:8.1f} {over5:6.1f} {_fmt(x['rmse_tail'], '6.2f')}  {r['rig']}")
    return out


# ---------------------------------------------------------------------------------------------------------
# One rig's timeline


def timeline(seed: int, joint: str, mag: bool, duration: float | None) -> None:
    """Print rig ``seed``'s description and, every ``TIMELINE_STEP`` s, the error, the heading error, 3σ,
    the flag, the share of informative samples and the lever arms' and axis' errors."""
    rig = _cut(random_rig(seed, joint), duration)
    rec = simulate(rig)
    print(f"rig {seed} ({joint}): {rig.describe()}")
    print(f"  motion onset {rig.motion_onset:.1f} s, informative onset {rec.informative_onset:.1f} s; "
          f"true levers {np.round(100 * rec.lever1, 1)} / {np.round(100 * rec.lever2, 1)} cm")
    for mode in (["6d", "9d"] if mag else ["6d"]):
        res = _pair(rec, joint, mode == "9d")
        figures = judge(rig, rec, res)
        err, heading = errors(rec, res)
        sigma3 = 3.0 * np.degrees(res.heading_sigma)
        print(f"\n  {mode.upper()}: converged at {_fmt(figures['t_converged'], '.1f')} s, RMSE after "
              f"{_fmt(figures['rmse_converged'])}°, max flagged error {figures['max_flagged_error']:.1f}°, "
              f"tail RMSE {_fmt(figures['rmse_tail'])}°")
        print(f"  {'t':>6} {'err°':>7} {'head°':>7} {'3σ°':>7} {'flag':>5} {'info':>5} {'Δl1 cm':>7} "
              f"{'Δl2 cm':>7} {'axis1°':>7}")
        for t0 in np.arange(0.0, rec.t[-1], TIMELINE_STEP):
            sel = (rec.t >= t0) & (rec.t < t0 + TIMELINE_STEP)
            k = int(np.flatnonzero(sel)[-1])
            dl1 = 100 * np.linalg.norm(res.lever1[k] - rec.lever1)
            dl2 = 100 * np.linalg.norm(res.lever2[k] - rec.lever2)
            dax = math.degrees(math.acos(min(1.0, abs(float(np.dot(res.axis1[k], rec.axis1))))))\
                if np.all(np.isfinite(res.axis1[k])) and np.all(np.isfinite(rec.axis1)) else math.nan
            print(f"  {rec.t[k]:6.1f} {err[k]:7.2f} {heading[k]:7.2f} {sigma3[k]:7.2f} "
                  f"{'yes' if res.converged[k] else 'no':>5} {np.mean(rec.informative[sel]):5.2f} "
                  f"{_fmt(dl1, '7.1f')} {_fmt(dl2, '7.1f')} {_fmt(dax, '7.1f')}")


# ---------------------------------------------------------------------------------------------------------


def _finite(x: Any) -> Any:
    """JSON without inf/NaN: those become null."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite(v) for v in x]
    return x


def run(args: argparse.Namespace) -> int:
    joints = [args.joint] if args.joint else list(JOINTS)
    command = "python -m agof_viz.bench " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    if args.only is not None:
        for joint in joints:
            timeline(args.only, joint, args.mag, args.duration)
        return 0
    start = time.perf_counter()
    tasks = [(args.seed + i, joint, bool(args.mag), args.duration) for joint in joints for i in range(args.n)]
    rows: list[dict[str, Any]] = []

    def progress(row: dict[str, Any]) -> None:
        rows.append(row)
        if len(rows) % max(1, len(tasks) // 10) == 0:
            print(f"  {len(rows)}/{len(tasks)} rigs, {time.perf_counter() - start:.0f} s", file=sys.stderr)

    if args.workers > 1:
        with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            for row in pool.map(run_rig, tasks):
                progress(row)
    else:
        for task in tasks:
            progress(run_rig(task))
    wall = time.perf_counter() - start
    modes = ["6d", "9d"] if args.mag else ["6d"]
    report: dict[str, Any] = {"command": command, "wall_seconds": wall, "joints": {}}
    samples = sum(r["samples"] for r in rows)
    for joint in joints:
        mine = [r for r in rows if r["joint"] == joint]
        report["joints"][joint] = {**print_summary(joint, mine, modes), "rigs": mine}
    tracked = sum(r["seconds"] for r in rows)
    print(f"\n{len(rows)} rigs, {samples} sample pairs, wall {wall:.0f} s with {args.workers} workers "
          f"(track_pair {1e6 * tracked / samples / len(modes):.0f} µs per sample pair and run)")
    print(f"command: {command}")
    if args.json:
        Path(args.json).write_text(json.dumps(_finite(report), indent=1))
    return 0
