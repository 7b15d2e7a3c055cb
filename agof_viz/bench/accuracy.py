"""Accuracy on real recordings: BROAD trials, AGOF beside vqf, offline vqf, imufusion and ahrs.

BROAD's own metric and its trials: :mod:`agof_viz.bench.broad`. Every filter runs over the whole trial
and initialises from the data only. Speed is µs per sample of each filter's batch call, same run.
``--plot`` draws the per-trial RMSEs and one trial's error over time (needs the ``plot`` extra).

Beside BROAD, in the same run: the dfjimu two-sensor recordings (:mod:`agof_viz.bench.dfjimu`, 6D,
relative orientation) and gyro saturation (:mod:`agof_viz.bench.saturation`, a synthetic flick and BROAD
trials clipped to a range); ``--sections`` picks them."""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agof_viz.bench.broad import (
    broad_errors,
    broad_sample_errors,
    broad_trials,
    load_trial,
    pick_trial,
    progress,
)
from agof_viz.bench.plots import filter_colors, new_figure, plot_unavailable, shade
from agof_viz.filters import peers

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
DEFAULT_FILTERS = ("agof-paper", "agof", "vqf", "vqf-offline", "imufusion", "madgwick", "mahony")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--broad", type=Path, default=None, help="folder of BROAD trials (.mat/.hdf5)")
    parser.add_argument("--filters", default=",".join(DEFAULT_FILTERS),
                        help=f"comma-separated, from {', '.join(peers.RUNNERS)}")
    parser.add_argument("--trials", default="", help="only trials whose name contains one of these (comma)")
    parser.add_argument("--json", metavar="FILE", help='write {filter: {trial: {"total", "heading", '
                        '"inclination"}}} in degrees')
    parser.add_argument("--max-seconds", type=float, default=None, metavar="S",
                        help="use only the first S seconds of each trial (quick looks, tests)")
    parser.add_argument("--plot", type=Path, metavar="FILE.png",
                        help="draw per-trial total RMSE bars and one trial's error over time (plot extra)")
    parser.add_argument("--sections", default="broad,dfjimu,saturation",
                        help="comma-separated, from broad, dfjimu, saturation")
    parser.add_argument("--dfjimu", type=Path, default=None, help="folder of dfjimu recordings (.mat)")
    parser.add_argument("--plot-trial", metavar="NAME",
                        help="the trial of the error-over-time panel (name or unique part of it; default: "
                        "where agof is worst relative to vqf)")


@dataclass
class TrialTrace:
    """Per-sample total errors of every filter on one trial: all the plot keeps, never every trial's."""

    name: str
    t: FloatArray
    movement: BoolArray
    total: dict[str, FloatArray]


def _agof_vs_vqf(results: dict[str, dict[str, dict[str, float]]], trial: str) -> float:
    """How much worse agof is than vqf on ``trial`` (ratio of total RMSE); −inf when not measurable."""
    if "agof" not in results or "vqf" not in results:
        return -np.inf
    ratio = results["agof"][trial]["total"] / max(results["vqf"][trial]["total"], 1e-9)
    return float(ratio) if np.isfinite(ratio) else -np.inf


def run(args: argparse.Namespace) -> int:
    sections = {s for s in args.sections.split(",") if s}
    if sections - {"broad", "dfjimu", "saturation"}:
        print(f"unknown sections {sorted(sections - {'broad', 'dfjimu', 'saturation'})}")
        return 2
    code = run_broad(args) if "broad" in sections else 0
    if "dfjimu" in sections:
        from agof_viz.bench import dfjimu

        names = [n for n in args.filters.split(",") if n in peers.RUNNERS and peers.available(n)]
        if dfjimu.run(names, args.dfjimu) is None and args.dfjimu is not None:
            code = code or 1  # asked for and not found; the default folder may simply be absent
    if "saturation" in sections:
        from agof_viz.bench import saturation

        saturation.report(broad_trials(args))
    return code


def run_broad(args: argparse.Namespace) -> int:
    files = broad_trials(args)
    if not files:
        return 1
    folder = files[0].parent
    groups_of: dict[str, list[str]] = {}
    meta = folder / "trials.json"
    if meta.is_file():
        for name, info in json.loads(meta.read_text())["trials"].items():
            groups_of[name] = info["groups"]
    names = [n for n in args.filters.split(",") if n]
    unknown = [n for n in names if n not in peers.RUNNERS]
    if unknown:
        print(f"unknown filters {unknown}; choose from {', '.join(peers.RUNNERS)}")
        return 2
    plot_only: Path | None = None
    if args.plot:
        if (why := plot_unavailable()) is not None:
            print(why)
            return 2
        if args.plot_trial:
            try:
                plot_only = pick_trial(files, args.plot_trial)
            except ValueError as exc:
                print(exc)
                return 2
    skipped = [n for n in names if not peers.available(n)]
    names = [n for n in names if n not in skipped]
    results: dict[str, dict[str, dict[str, float]]] = {n: {} for n in names}
    seconds: dict[str, float] = dict.fromkeys(names, 0.0)
    samples = 0
    trace: TrialTrace | None = None
    started = time.perf_counter()
    unscored: list[str] = []
    for k, path in enumerate(files, 1):
        progress(k - 1, len(files), path.stem, started)
        a, movement = load_trial(path, args.max_seconds)
        truth: FloatArray = a.truth  # type: ignore[assignment]
        samples += a.t.shape[0]
        if not (movement & np.all(np.isfinite(truth), axis=1)).any():
            unscored.append(path.stem)
        keep = args.plot is not None and (plot_only is None or path == plot_only)
        totals: dict[str, FloatArray] = {}
        for n in names:
            start = time.perf_counter()
            q = peers.RUNNERS[n][1](a.t, a.gyr, a.acc, a.mag)
            seconds[n] += time.perf_counter() - start
            results[n][path.stem] = broad_errors(q, truth, movement)
            if keep:
                totals[n] = broad_sample_errors(q, truth)["total"]
        worse = trace is None or _agof_vs_vqf(results, path.stem) > _agof_vs_vqf(results, trace.name)
        if keep and (plot_only is not None or worse):
            trace = TrialTrace(path.stem, a.t, movement, totals)
    progress(len(files), len(files), "done", started)
    print_tables(results, groups_of, names)
    if unscored:
        print()
    for name in unscored:
        where = f"in the first {args.max_seconds:g} s" if args.max_seconds is not None else "with a reference"
        print(f"  nan for every filter on {name}: no movement samples {where} (BROAD scores only the "
              "movement phases, which start later; give a longer --max-seconds)")
    print("\nSpeed (µs per sample, batch call, same run; includes numba/ahrs start-up on the first trial):")
    for n in names:
        print(f"  {n:12s} {seconds[n] / samples * 1e6:9.3f}")
    if "agof" in seconds and "vqf" in seconds and seconds["vqf"] > 0:
        print(f"  agof / vqf  {seconds['agof'] / seconds['vqf']:9.2f}")
    for n in skipped:
        print(f"  {n}: skipped (install the 'peers' extra)")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    if args.plot and trace is not None:
        plot_accuracy(args.plot, results, names, trace)
        print(f"\nplot written to {args.plot} (error over time: {trace.name})")
    return 0


def plot_accuracy(path: Path, results: dict[str, dict[str, dict[str, float]]], names: list[str],
                  trace: TrialTrace) -> None:
    """(a) total RMSE per trial and filter as grouped bars (log scale: the peers span 0.5° to 40°, and
    ratios are what matter); (b) every filter's total error over time on ``trace``'s trial, agof and vqf
    drawn on top and the axis cut where far worse peers would flatten them."""
    from matplotlib.ticker import FixedLocator, NullFormatter

    trials = list(results[names[0]])
    colors = filter_colors(names)
    fig = new_figure(max(12.0, 1.0 + 0.9 * len(trials)), 10.0)
    bars, over_time = fig.subplots(2, 1, height_ratios=[1.1, 1.0])
    width = 0.8 / len(names)
    x = np.arange(len(trials))
    for i, n in enumerate(names):
        values = [results[n][tr]["total"] for tr in trials]
        bars.bar(x + (i - (len(names) - 1) / 2) * width, values, width, label=n, color=colors[n])
    bars.set_yscale("log")
    bars.yaxis.set_major_locator(FixedLocator([0.1, 0.2, 0.5, 1, 2, 3, 5, 10, 20, 30, 50, 100, 200]))
    bars.yaxis.set_major_formatter(lambda v, _: f"{v:g}")
    bars.yaxis.set_minor_formatter(NullFormatter())
    bars.set_xticks(x, trials, rotation=25, ha="right", fontsize=8)
    bars.set_ylabel("total RMSE (°, log scale)")
    bars.set_title("BROAD total RMSE per trial (movement samples)")
    bars.grid(axis="y", which="both", alpha=0.3)
    bars.legend(ncols=min(len(names), 7), fontsize=8, loc="upper left")
    focus = [n for n in ("agof", "vqf") if n in names]
    for n in names:
        rmse = results[n][trace.name]["total"]
        style = dict(lw=1.1, zorder=3) if n in focus else dict(lw=0.6, alpha=0.7, zorder=2)
        over_time.plot(trace.t, trace.total[n], color=colors[n], label=f"{n} ({rmse:.2f}°)", **style)
    shade(over_time, trace.t, trace.movement)
    over_time.set_xlim(trace.t[0], trace.t[-1])
    highest = max(float(np.nanmax(e, initial=0.0)) for e in trace.total.values())
    scored = [trace.total[n][trace.movement] for n in focus]
    cut = 3.0 * max((float(np.nanpercentile(e, 99)) for e in scored if np.isfinite(e).any()), default=0.0)
    clipped = 0.0 < cut < highest
    over_time.set_ylim(0.0, cut if clipped else None)
    over_time.set_xlabel("time (s)")
    over_time.set_ylabel(f"total error (°, cut at {cut:.0f}°)" if clipped else "total error (°)")
    over_time.set_title(f"{trace.name}: total error over time (shaded: movement, the scored samples)")
    over_time.grid(alpha=0.3)
    over_time.legend(ncols=4, fontsize=8, loc="upper left")
    fig.savefig(path)


def print_tables(results: dict[str, dict[str, dict[str, float]]], groups_of: dict[str, list[str]],
                 names: list[str]) -> None:
    trials = list(next(iter(results.values())).keys()) if results else []
    print("\nTotal RMSE per trial (degrees, BROAD metric; heading / inclination in the JSON)")
    print(f"  {'trial':44s}" + "".join(f"{n:>12s}" for n in names))
    for tr in trials:
        print(f"  {tr:44s}" + "".join(f"{results[n][tr]['total']:12.2f}" for n in names))
    order = ["all_trials", "undisturbed", "disturbed"]
    seen = sorted({g for gs in groups_of.values() for g in gs} - set(order))
    print(f"\n  {'group (mean of trials)':44s}" + "".join(f"{n:>12s}" for n in names))
    for g in order + seen:
        members = [tr for tr in trials if g in groups_of.get(tr, ["all_trials"])]
        if not members:
            continue
        label = f"{g} ({len(members)})"
        print(f"  {label:44s}" + "".join(
            f"{np.mean([results[n][tr]['total'] for tr in members]):12.2f}" for n in names))
