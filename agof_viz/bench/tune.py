"""Tune the recommended AGOF's gains and thresholds on BROAD-format recordings, scored on held-out groups.

A user tunes for their own sensor from their own recordings with ground truth (a folder of BROAD-format
trials, optionally with a ``trials.json``). Tuning on the trials it is then scored on only measures how
well it memorises them, so the score is leave-one-group-out: the trials are split into folds by their
level-2 group of category "motion" (undisturbed trials: rotation, translation, …) or "disturbance"
(disturbed trials: tapping, magnets, …), read from ``trials.json``; without it every trial is its own
fold. For each fold the parameters are tuned on the other folds and the result is scored on the fold.
Finally they are tuned once on all trials: the values a user would take, printed as ``AgofParams(...)``.

Search: coordinate descent from :class:`AgofParams` defaults (the recommended mode) over the fields of
:data:`SPACE`; each step tries the current value of one field times :data:`MULTIPLIERS` (log-scale, kept
inside the field's physical range) and moves to the best if it gains more than :data:`TOL` degrees.
Objective: the mean BROAD total RMSE (movement samples) over the training trials. Every (configuration,
trial) run is cached, so a configuration met again (by another fold, another pass) costs nothing; runs
are spread over a process pool whose workers load the trials once."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agof_viz.bench.broad import broad_errors, broad_trials, load_trial
from agof_viz.filters.agof import AgofParams, agof_batch
from agof_viz.recordings.raw import SensorArrays

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

SPACE: dict[str, tuple[float, float]] = {
    "k_tilt": (0.05, 10.0),  # 1/s: from a 20 s to a 0.1 s pull towards the accelerometer
    "k_heading": (0.005, 2.0),  # 1/s: heading from the field, 200 s to 0.5 s
    "beta": (0.005, 1.0),  # rad/s: the correction rate cap 2β, 0.6 °/s to 115 °/s
    "acc_lowpass": (0.05, 30.0),  # s: accelerometer low-pass time constant
    "eps_acc": (0.02, 4.0),  # m/s²: | ‖a‖ − g | accepted
    "eps_mag": (0.2, 30.0),  # µT: | ‖m‖ − ‖m₀‖ | accepted (earth field ≈ 25–65 µT)
    "eps_dip": (math.radians(0.5), math.radians(60.0)),  # rad: dip deviation accepted
    "rest_gyr": (math.radians(0.1), math.radians(20.0)),  # rad/s: gyro spread at rest
    "rest_acc": (0.02, 5.0),  # m/s²: accelerometer spread at rest
    "bias_tau": (0.05, 60.0),  # s: bias learning time constant at rest
}
"""The tuned fields and their physical ranges (a default outside its range widens it)."""
UNITS = {"k_tilt": "1/s", "k_heading": "1/s", "beta": "rad/s", "acc_lowpass": "s", "eps_acc": "m/s²",
         "eps_mag": "µT", "eps_dip": "rad", "rest_gyr": "rad/s", "rest_acc": "m/s²", "bias_tau": "s"}
MULTIPLIERS = (0.5, 0.7, 1.0, 1.4, 2.0)
"""Factors tried around the current value: about ×√2 apart, so two passes reach ×4 either way."""
TOL = 1e-3
"""Smallest gain (degrees of mean RMSE) for which a step moves: below it a move only follows noise."""
SIG_DIGITS = 3
"""Candidates are rounded to this many significant digits: readable values, stable cache keys."""

Config = tuple[tuple[str, float], ...]
"""A configuration: the (field, value) pairs that differ from ``AgofParams()``, sorted (a cache key)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--broad", type=Path, default=None,
                        help="folder of BROAD-format trials (.mat/.hdf5), optionally with trials.json")
    parser.add_argument("--trials", default="", help="only trials whose name contains one of these (comma)")
    parser.add_argument("--params", default=",".join(SPACE),
                        help=f"comma-separated fields to tune, from {', '.join(SPACE)} (default: all)")
    parser.add_argument("--passes", type=int, default=2, help="coordinate-descent passes (default 2)")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                        help="worker processes (default: CPU count)")
    parser.add_argument("--max-seconds", type=float, default=None, metavar="S",
                        help="use only the first S seconds of each trial (faster, less representative)")
    parser.add_argument("--json", metavar="FILE", help="write the folds, the held-out errors and the "
                        "parameters tuned on all trials")


# --- folds --------------------------------------------------------------------------------------------


def folds_from_meta(meta: dict, names: Sequence[str]) -> dict[str, list[str]]:
    """Partition ``names`` by their level-2 group of category "motion" or "disturbance" (``trials.json``).

    Groups are taken from the file, in its order; a trial in several such groups goes to the first, one in
    none (or not listed) is a fold of its own, so every trial is in exactly one fold."""
    fold_groups = [g["name"] for g in meta.get("groups", [])
                   if g.get("level") == 2 and g.get("category") in ("motion", "disturbance")]
    info = meta.get("trials", {})
    folds: dict[str, list[str]] = {}
    for name in names:
        mine = set(info.get(name, {}).get("groups", []))
        group = next((g for g in fold_groups if g in mine), name)
        folds.setdefault(group, []).append(name)
    return folds


def make_folds(folder: Path, names: Sequence[str]) -> tuple[dict[str, list[str]], str]:
    """The folds of ``names`` and how they were formed: by group with ``trials.json``, else one per trial."""
    meta = folder / "trials.json"
    if meta.is_file():
        return folds_from_meta(json.loads(meta.read_text()), names), "leave one motion/disturbance group out"
    return {n: [n] for n in names}, "leave one trial out (no trials.json)"


# --- coordinate descent ---------------------------------------------------------------------------------


def round_sig(value: float, digits: int = SIG_DIGITS) -> float:
    """``value`` rounded to ``digits`` significant digits."""
    return float(f"{value:.{digits}g}") if value != 0 and math.isfinite(value) else value


@dataclass
class Descent:
    """Outcome of :func:`coordinate_descent`."""

    values: dict[str, float]
    score: float
    start_score: float
    passes_run: int
    steps: list[dict[str, object]] = field(default_factory=list)
    """Per step: pass, field, value before and after, score after."""


StepHook = Callable[[int, str, float, float, float], None]


def coordinate_descent(
    objective: Callable[[list[dict[str, float]]], list[float]],
    start: dict[str, float],
    bounds: dict[str, tuple[float, float]],
    passes: int,
    multipliers: Sequence[float] = MULTIPLIERS,
    tol: float = TOL,
    on_step: StepHook | None = None,
) -> Descent:
    """Minimise ``objective`` one field at a time, in the order of ``bounds``, from ``start``.

    ``objective`` scores a batch of configurations at once (so they can run in parallel); NaN counts as
    infinitely bad. Each step scores the current value times every multiplier (rounded, clipped to the
    bounds) and keeps the best if it beats the current score by more than ``tol``; ties go to the smaller
    value, so the result is deterministic. Stops after ``passes`` passes or a pass that moved nothing."""

    def scored(configs: list[dict[str, float]]) -> list[float]:
        return [s if s == s else math.inf for s in objective(configs)]

    current = dict(start)
    score = scored([current])[0]
    out = Descent(dict(current), score, score, 0)
    for p in range(passes):
        moved = False
        for name, (lo, hi) in bounds.items():
            old = current[name]
            candidates: list[float] = []
            for m in sorted(multipliers):
                v = min(max(round_sig(old * m), lo), hi)
                if v != old and v not in candidates:
                    candidates.append(v)
            trial = [{**current, name: v} for v in candidates]
            scores = scored(trial) if trial else []
            best = min(range(len(scores)), key=scores.__getitem__, default=None)
            if best is not None and scores[best] < score - tol:
                current, score, moved = trial[best], scores[best], True
            out.steps.append({"pass": p + 1, "param": name, "from": old, "to": current[name], "score": score})
            if on_step is not None:
                on_step(p, name, old, current[name], score)
        out.passes_run = p + 1
        if not moved:
            break
    out.values, out.score = current, score
    return out


# --- evaluation in a process pool ------------------------------------------------------------------------

_TRIALS: dict[str, tuple[SensorArrays, BoolArray]] = {}  # the worker's trials, loaded once by _init_worker


def _init_worker(paths: Sequence[Path], max_seconds: float | None) -> None:
    """Load every trial into this process once, and the compiled kernel, so that tasks carry only params."""
    for path in paths:
        _TRIALS[path.stem] = load_trial(path, max_seconds)
    agof_batch(np.arange(3) / 100.0, np.zeros((3, 3)), np.tile([0.0, 0.0, 9.81], (3, 1)))


def score_trial(trial: tuple[SensorArrays, BoolArray], params: AgofParams) -> dict[str, float]:
    """BROAD's RMSEs of ``params`` on one trial (its sensor and movement flags, :func:`load_trial`); an
    estimate that is not finite where it is scored makes the error infinite (the metric alone would skip
    such samples and reward a diverging configuration)."""
    a, movement = trial
    truth: FloatArray = a.truth  # type: ignore[assignment]
    r = agof_batch(a.t, a.gyr, a.acc, a.mag, params)
    scored = movement & np.all(np.isfinite(truth), axis=1)
    if not np.all(np.isfinite(r.quat[scored])):
        return dict.fromkeys(("total", "heading", "inclination"), math.inf)
    return broad_errors(r.quat, truth, movement)


def _run_task(task: tuple[Config, str]) -> tuple[dict[str, float], float, int]:
    config, name = task
    trial = _TRIALS[name]
    start = time.perf_counter()
    errors = score_trial(trial, AgofParams().replace(**dict(config)))
    return errors, time.perf_counter() - start, int(trial[0].t.shape[0])


class Evaluator:
    """Per-trial errors of configurations, run in a process pool and cached by (configuration, trial)."""

    def __init__(self, paths: Sequence[Path], max_seconds: float | None, jobs: int) -> None:
        self.cache: dict[tuple[Config, str], dict[str, float]] = {}
        self.runs = 0
        self.samples = 0
        self.busy = 0.0  # seconds spent inside the runs, summed over the workers
        self._pool: Executor | None = None
        if jobs > 1:
            self._pool = ProcessPoolExecutor(jobs, initializer=_init_worker,
                                             initargs=(list(paths), max_seconds))
        else:
            _init_worker(paths, max_seconds)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()

    def fetch(self, configs: Iterable[Config], trials: Sequence[str]) -> None:
        """Run every (configuration, trial) pair not yet cached, all in one batch."""
        todo = [(c, t) for c in dict.fromkeys(configs) for t in trials if (c, t) not in self.cache]
        results = self._pool.map(_run_task, todo) if self._pool is not None else map(_run_task, todo)
        for task, (errors, seconds, n) in zip(todo, results, strict=True):
            self.cache[task] = errors
            self.runs += 1
            self.samples += n
            self.busy += seconds

    def errors(self, config: Config, trial: str) -> dict[str, float]:
        self.fetch([config], [trial])
        return self.cache[(config, trial)]

    def mean(self, config: Config, trials: Sequence[str]) -> float:
        """Mean total RMSE over ``trials`` (trials without a scored sample left out; NaN if none has one)."""
        self.fetch([config], trials)
        totals = [self.cache[(config, t)]["total"] for t in trials]
        finite = [v for v in totals if not math.isnan(v)]
        return float(np.mean(finite)) if finite else math.nan


# --- the command -------------------------------------------------------------------------------------------


def config_of(values: dict[str, float], default: dict[str, float]) -> Config:
    """The cache key of ``values``: only the fields that differ from the default, sorted."""
    return tuple(sorted((k, v) for k, v in values.items() if v != default[k]))


def paste_line(config: Config) -> str:
    """``config`` as a line to paste into code."""
    return "AgofParams(" + ", ".join(f"{k}={v!r}" for k, v in config) + ")"


def _show(config: Config, default: dict[str, float]) -> str:
    if not config:
        return "(defaults kept)"
    parts = []
    for k, v in config:
        deg = ""
        if UNITS[k].startswith("rad"):  # angles are set in rad, read in degrees
            deg = f" = {math.degrees(v):.3g}°" + UNITS[k][3:]
        parts.append(f"{k} {round_sig(default[k]):g} → {v:g} {UNITS[k]}{deg}")
    return ", ".join(parts)


def _passes(n: int) -> str:
    return f"{n} pass" + ("es" if n != 1 else "")


def run(args: argparse.Namespace) -> int:
    files = broad_trials(args)
    if not files:
        return 1
    folder = files[0].parent
    tuned = [n for n in args.params.split(",") if n]
    unknown = [n for n in tuned if n not in SPACE]
    if unknown or not tuned:
        print(f"unknown or no --params {unknown}; choose from {', '.join(SPACE)}")
        return 2
    if args.passes < 1 or args.jobs < 1:
        print("--passes and --jobs must be ≥ 1")
        return 2
    base = AgofParams()
    skipped = [n for n in tuned if getattr(base, n) is None]  # a test the defaults turn off stays off
    tuned = [n for n in tuned if n not in skipped]
    default = {n: float(getattr(base, n)) for n in tuned}
    bounds = {n: (min(SPACE[n][0], default[n]), max(SPACE[n][1], default[n])) for n in tuned}
    names = [p.stem for p in files]
    folds, how = make_folds(folder, names)
    fold_of = {t: f for f, members in folds.items() for t in members}

    print(f"AGOF tuning on {len(names)} trials of {folder}: {len(folds)} folds, {how}")
    off = f" (skipped, off by default: {', '.join(skipped)})" if skipped else ""
    print(f"  tuned: {', '.join(tuned)}{off}")
    grid = " ×".join(f"{m:g}" for m in MULTIPLIERS)
    cut = f"; first {args.max_seconds:g} s of each trial" if args.max_seconds else ""
    print(f"  coordinate descent from AgofParams(), ≤ {_passes(args.passes)}, ×{grid} per step; objective: "
          f"mean total RMSE (°, BROAD metric, movement samples) of the training trials{cut}")

    start = time.perf_counter()
    total_steps = (len(folds) + 1 if len(folds) > 1 else 1) * args.passes * len(tuned)
    done = [0]

    def tune(label: str, train: list[str], ev: Evaluator) -> Descent:
        def objective(batch: list[dict[str, float]]) -> list[float]:
            configs = [config_of(v, default) for v in batch]
            ev.fetch(configs, train)
            return [ev.mean(c, train) for c in configs]

        def on_step(p: int, name: str, old: float, new: float, score: float) -> None:
            done[0] += 1
            move = f"{old:g} → {new:g}" if new != old else f"{old:g} kept"
            print(f"[{done[0]}/{total_steps} {time.perf_counter() - start:5.0f} s] {label}: pass {p + 1} "
                  f"{name} {move}, train {score:.3f}°", file=sys.stderr, flush=True)

        result = coordinate_descent(objective, default, bounds, args.passes, on_step=on_step)
        done[0] += (args.passes - result.passes_run) * len(tuned)  # passes not needed: converged
        return result

    ev = Evaluator(files, args.max_seconds, min(args.jobs, len(names) * len(MULTIPLIERS)))
    try:
        ev.fetch([()], names)  # the default on every trial: each fold's baseline
        fold_reports: list[dict[str, object]] = []
        held_tuned: dict[str, Config] = {}
        if len(folds) > 1:
            for k, (fold, held) in enumerate(folds.items(), 1):
                train = [t for t in names if fold_of[t] != fold]
                res = tune(f"fold {k}/{len(folds)} {fold}", train, ev)
                config = config_of(res.values, default)
                for t in held:
                    held_tuned[t] = config
                fold_reports.append({
                    "fold": fold, "held_out": held, "tuned": dict(config), "passes_run": res.passes_run,
                    "train_error": {"default": res.start_score, "tuned": res.score},
                    "held_out_error": {"default": ev.mean((), held), "tuned": ev.mean(config, held)},
                    "held_out_trials": {t: {"default": ev.errors((), t), "tuned": ev.errors(config, t)}
                                        for t in held},
                })
        res_all = tune("all trials", names, ev)
        config_all = config_of(res_all.values, default)
        ev.fetch([config_all], names)
    finally:
        ev.close()
    wall = time.perf_counter() - start

    for rep in fold_reports:
        print(f"\nfold {rep['fold']}: held out {', '.join(rep['held_out'])}")  # type: ignore[arg-type]
        print(f"  tuned     {_show(tuple(sorted(rep['tuned'].items())), default)}")  # type: ignore[attr-defined]
        tr, ho = rep["train_error"], rep["held_out_error"]
        print(f"  train     {tr['default']:.3f}° → {tr['tuned']:.3f}°")  # type: ignore[index]
        print(f"  held out  {ho['default']:.3f}° → {ho['tuned']:.3f}°")  # type: ignore[index]

    summary: dict[str, float] = {}
    if held_tuned:
        print("\nTotal RMSE per trial (°): default; tuned without the trial's fold (held out); tuned on all "
              "trials (in-sample)")
        print(f"  {'trial':44s} {'fold':18s} {'default':>8s} {'held out':>9s} {'all':>8s}")
        for t in names:
            print(f"  {t:44s} {fold_of[t]:18s} {ev.cache[((), t)]['total']:8.3f} "
                  f"{ev.cache[(held_tuned[t], t)]['total']:9.3f} {ev.cache[(config_all, t)]['total']:8.3f}")
        summary = {"default": ev.mean((), names), "tuned": float(np.nanmean(
            [ev.cache[(held_tuned[t], t)]["total"] for t in names]))}
        print(f"  {'mean':63s} {summary['default']:8.3f} {summary['tuned']:9.3f} {res_all.score:8.3f}")
        print(f"\nHeld-out mean total RMSE over all {len(names)} trials: default {summary['default']:.3f}° → "
              f"tuned {summary['tuned']:.3f}° ({summary['tuned'] - summary['default']:+.3f}°)")
    else:
        print("\nonly one fold: nothing held out, the tuning below is in-sample only")
    print(f"\nTuned on all {len(names)} trials (train {res_all.start_score:.3f}° → {res_all.score:.3f}°, "
          f"{_passes(res_all.passes_run)}): {_show(config_all, default)}")
    print(f"  {paste_line(config_all)}")
    us = wall / ev.samples * 1e6 if ev.samples else math.nan
    busy = ev.busy / ev.samples * 1e6 if ev.samples else math.nan
    print(f"\nSweep: {wall:.1f} s wall, {ev.runs} filter runs over {ev.samples / 1e6:.1f} M samples, "
          f"{len({c for c, _ in ev.cache})} configurations; {us:.3f} µs/sample wall with {args.jobs} jobs, "
          f"{busy:.3f} µs/sample per run (filter + metric)")

    if args.json:
        out = {
            "folder": str(folder), "trials": names, "fold_method": how, "params": tuned,
            "passes": args.passes, "multipliers": list(MULTIPLIERS), "max_seconds": args.max_seconds,
            "default": default, "folds": fold_reports, "held_out_mean": summary,
            "all": {"tuned": dict(config_all), "agof_params": paste_line(config_all),
                    "passes_run": res_all.passes_run, "steps": res_all.steps,
                    "train_error": {"default": res_all.start_score, "tuned": res_all.score},
                    "trials": {t: ev.cache[(config_all, t)] for t in names}},
            "wall_seconds": wall, "runs": ev.runs, "samples": ev.samples, "us_per_sample_wall": us,
            "us_per_sample_run": busy,
        }
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0
