"""Why AGOF does what it does on one BROAD trial: its errors beside vqf's, rejections, bias and sensor norms.

Runs AGOF (recommended, or ``--paper``, with ``--params key=value`` overrides of :class:`AgofParams`) and
vqf on one trial, prints a short diagnosis (RMSE in BROAD's metric, share of the movement samples on
which each sensor was rejected, largest bias, error at the end) and with ``--plot`` draws the internal
states over time in stacked panels. AGOF's field reference ‖m₀‖ and its dip are not outputs of the
filter: they are reconstructed here from its initialisation window, so their bands are approximate."""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.bench.broad import broad_errors, broad_sample_errors, broad_trials, load_trial, pick_trial
from agof_viz.bench.plots import filter_colors, new_figure, plot_unavailable, shade
from agof_viz.filters import peers
from agof_viz.filters.agof import AgofParams, AgofResult, agof_batch
from agof_viz.recordings.raw import SensorArrays

if TYPE_CHECKING:
    from matplotlib.axes import Axes

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
ERRORS = ("total", "heading", "inclination")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trial", required=True, help="the BROAD trial (name or unique part, e.g. 28)")
    parser.add_argument("--broad", type=Path, default=None, help="folder of BROAD trials (.mat/.hdf5)")
    parser.add_argument("--params", nargs="+", default=[], metavar="KEY=VALUE",
                        help="AgofParams fields to change, e.g. beta=0.05 eps_acc=0.5 eps_dip=none")
    parser.add_argument("--paper", action="store_true", help="start from AgofParams.paper() instead of "
                        "the recommended mode")
    parser.add_argument("--max-seconds", type=float, default=None, metavar="S",
                        help="use only the first S seconds of the trial")
    parser.add_argument("--plot", type=Path, metavar="FILE.png", help="draw the panels (plot extra)")


def _parse_value(text: str, current: object) -> object:
    """``text`` as the type of the field's current value (bool, number, option name, or none)."""
    if text.lower() == "none":
        return None
    if isinstance(current, bool):
        if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
            raise ValueError(f"{text!r} is not a boolean (true/false)")
        return text.lower() in ("true", "1", "yes")
    if isinstance(current, str):
        return text
    return float(text)


def parse_params(items: list[str], paper: bool = False) -> AgofParams:
    """AgofParams from ``key=value`` strings; unknown keys and bad values raise ValueError with the reason
    (the dataclass validates ranges and options itself)."""
    preset = AgofParams.paper if paper else AgofParams.recommended
    base = preset()
    names = [f.name for f in dataclasses.fields(AgofParams)]
    changes: dict[str, object] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or key not in names:
            raise ValueError(f"--params takes KEY=VALUE with KEY one of: {', '.join(names)} (got {item!r})")
        try:
            changes[key] = _parse_value(text, getattr(base, key))
        except ValueError as exc:
            raise ValueError(f"--params {item}: {exc}") from exc
    return preset(**changes)


@dataclass
class Diagnosis:
    """Everything the text and the panels show, computed once."""

    name: str
    t: FloatArray
    movement: BoolArray
    agof: AgofResult
    errors: dict[str, dict[str, FloatArray]]
    """filter → BROAD per-sample error (degrees) by kind."""
    rmse: dict[str, dict[str, float]]
    acc_norm: FloatArray
    mag_norm: FloatArray
    dip: FloatArray
    """Field dip below AGOF's own horizontal (degrees): what AGOF's dip test compares."""
    m0: float
    dip0: float
    t_init: float
    vqf: dict[str, FloatArray] | None
    """vqf's batch outputs (bias, magDistDetected, …), None when vqf is not installed."""


def diagnose(name: str, trial: tuple[SensorArrays, BoolArray], params: AgofParams) -> Diagnosis:
    """Run AGOF and vqf on a trial (its sensor and movement flags, :func:`load_trial`) and derive the
    quantities AGOF's tests look at."""
    if params.frame != "ENU":
        raise ValueError("BROAD's references are in ENU: leave frame at 'ENU'")
    a, movement = trial
    t, gyr, acc, mag = a.t, a.gyr, a.acc, a.mag
    truth: FloatArray = a.truth  # type: ignore[assignment]
    res = agof_batch(t, gyr, acc, mag, params)
    estimates = {"agof": res.quat}
    vqf_out = None
    if peers.available("vqf"):
        vqf_out = peers.vqf_batch(t, gyr, acc, mag)
        estimates["vqf"] = vqf_out["quat9D"]
    errors = {n: broad_sample_errors(q, truth) for n, q in estimates.items()}
    rmse = {n: broad_errors(q, truth, movement) for n, q in estimates.items()}
    mag_norm = np.linalg.norm(mag, axis=1)
    up = qt.rotate(res.quat, mag / np.maximum(mag_norm, 1e-12)[:, None])[:, 2]
    dip = -np.degrees(np.arcsin(np.clip(up, -1.0, 1.0)))
    # The reference comes from the still window that ends where AGOF reports itself initialised.
    i0 = int(np.argmax(res.initialised)) if res.initialised.any() else 0
    window = (t > t[i0] - getattr(params, "init_window", 1.0) - 1e-9) & (t <= t[i0]) & np.isfinite(mag_norm)
    window[i0] |= not window.any()
    mean_m = np.nanmean(mag[window], axis=0)
    m0 = float(np.nanmean(mag_norm[window]))
    up0 = qt.rotate(res.quat[i0], mean_m / np.linalg.norm(mean_m))[2]
    dip0 = -math.degrees(math.asin(max(-1.0, min(1.0, float(up0)))))
    return Diagnosis(name, t, movement, res, errors, rmse, np.linalg.norm(acc, axis=1), mag_norm, dip,
                     m0, dip0, float(t[i0]), vqf_out)


def _mag_band(params: AgofParams, m0: float) -> float:
    rel = getattr(params, "eps_mag_rel", None)
    return float(rel * m0) if rel is not None else float(params.eps_mag)


def _longest(mask: BoolArray, t: FloatArray) -> tuple[float, float]:
    """Longest run of ``mask`` (duration s, start s); (0, nan) when there is none."""
    if not mask.any():
        return 0.0, math.nan
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    k = int(np.argmax(t[ends] - t[starts]))
    return float(t[ends[k]] - t[starts[k]]), float(t[starts[k]])


def report(dg: Diagnosis, params: AgofParams, label: str) -> str:
    """The text diagnosis: the figures that say where AGOF's error comes from."""
    mv = dg.movement
    n_mv = max(int(mv.sum()), 1)
    pct = lambda mask: 100.0 * float((mask & mv).sum()) / n_mv  # noqa: E731
    lines = [f"{dg.name}: {dg.t[-1] - dg.t[0]:.1f} s, {dg.t.shape[0]} samples, "
             f"{100.0 * mv.mean():.1f} % movement; AGOF {label}",
             f"\nRMSE over movement samples (deg)  {'total':>8s} {'heading':>8s} {'inclination':>12s}"]
    for n, e in dg.rmse.items():
        lines.append(f"  {n:32s} {e['total']:8.2f} {e['heading']:8.2f} {e['inclination']:12.2f}")
    if dg.vqf is None:
        lines.append("  vqf: not installed (the peers extra)")
    eps_m = _mag_band(params, dg.m0)
    outside_norm = np.abs(dg.mag_norm - dg.m0) > eps_m
    eps_dip = getattr(params, "eps_dip", None)
    lines.append("\nMovement samples with a sensor rejected:")
    lines.append(f"  AGOF acc rejected {pct(dg.agof.acc_rejected):5.1f} %  "
                 f"(raw | ‖a‖ − g | > {params.eps_acc:g} m/s² on "
                 f"{pct(np.abs(dg.acc_norm - params.gravity) > params.eps_acc):.1f} %)")
    why = f"| ‖m‖ − ‖m₀‖ | > {eps_m:.2f} µT on {pct(outside_norm):.1f} %"
    if eps_dip is not None:
        off = np.abs(dg.dip - dg.dip0) > math.degrees(eps_dip)
        why += f", dip off by > {math.degrees(eps_dip):.1f}° on {pct(off):.1f} %"
    lines.append(f"  AGOF mag rejected {pct(dg.agof.mag_rejected):5.1f} %  ({why}; reconstructed)")
    length, start = _longest(dg.agof.mag_rejected & mv, dg.t)
    lines.append(f"  longest AGOF mag rejection in movement: {length:.1f} s from t = {start:.1f} s")
    if dg.vqf is not None:
        lines.append(f"  vqf magnetic disturbance detected {pct(dg.vqf['magDistDetected'] > 0):5.1f} %")
    bias = np.degrees(np.linalg.norm(dg.agof.bias, axis=1))
    k = int(np.argmax(bias))
    line = f"\nMax ‖bias‖: AGOF {bias[k]:.3f} °/s at t = {dg.t[k]:.1f} s"
    if dg.vqf is not None:
        vb = np.degrees(np.linalg.norm(dg.vqf["bias"], axis=1))
        line += f"; vqf {vb.max():.3f} °/s"
    lines.append(line)
    ends = np.flatnonzero(np.isfinite(dg.errors["agof"]["total"]))
    if ends.size:
        i = int(ends[-1])
        lines.append(f"Error at the end (t = {dg.t[i]:.1f} s, last sample with a reference):")
        for n, e in dg.errors.items():
            lines.append(f"  {n:6s} total {e['total'][i]:6.2f}°  heading {e['heading'][i]:6.2f}°  "
                         f"inclination {e['inclination'][i]:6.2f}°")
    lines.append(f"AGOF initialised at t = {dg.t_init:.2f} s; reference ‖m₀‖ ≈ {dg.m0:.1f} µT, "
                 f"dip ≈ {dg.dip0:.1f}° (from its initialisation window)")
    return "\n".join(lines)


def plot(path: Path, dg: Diagnosis, params: AgofParams, label: str) -> None:
    """Stacked panels sharing the time axis; movement (the scored samples) shaded grey in each."""
    filters = list(dg.errors)
    colors = filter_colors(filters)
    fig = new_figure(14.0, 18.0)
    axes = fig.subplots(9, 1, sharex=True, height_ratios=[1.2, 1.2, 1.2, 0.8, 1, 1, 1, 1, 0.5])
    t, mv = dg.t, dg.movement
    for ax, kind in zip(axes[:3], ERRORS, strict=True):
        for n in filters:
            ax.plot(t, dg.errors[n][kind], lw=0.8, color=colors[n], label=f"{n} ({dg.rmse[n][kind]:.2f}°)")
        ax.set_ylabel(f"{kind} error (°)")
        ax.set_ylim(bottom=0.0)
    axes[0].set_title(f"{dg.name}: AGOF {label} beside vqf")

    flags = axes[3]
    rows: list[tuple[str, BoolArray, str]] = [("AGOF acc rej.", dg.agof.acc_rejected, "C3"),
                                              ("AGOF mag rej.", dg.agof.mag_rejected, "C4")]
    if dg.vqf is not None:
        rows.append(("vqf mag dist.", dg.vqf["magDistDetected"] > 0, colors["vqf"]))
    for k, (_, mask, color) in enumerate(rows):
        flags.fill_between(t, k + 0.1, k + 0.9, where=mask, step="post", color=color, linewidth=0.0)
    flags.set_yticks(np.arange(len(rows)) + 0.5, [r[0] for r in rows], fontsize=8)
    flags.set_ylim(0.0, len(rows))

    bias = axes[4]
    for i, (axis, color) in enumerate(zip("xyz", ("tab:red", "tab:green", "tab:blue"), strict=True)):
        bias.plot(t, np.degrees(dg.agof.bias[:, i]), lw=0.9, color=color, label=f"AGOF {axis}")
        if dg.vqf is not None:
            bias.plot(t, np.degrees(dg.vqf["bias"][:, i]), lw=0.8, ls="--", color=color, label=f"vqf {axis}")
    bias.set_ylabel("gyro bias (°/s)")

    acc = axes[5]
    g, eps_a = params.gravity, params.eps_acc
    acc.plot(t, dg.acc_norm, lw=0.5, color="0.2", label="‖a‖ (raw)")
    acc.axhspan(g - eps_a, g + eps_a, color="C2", alpha=0.3, label=f"g ± ε_a ({eps_a:g})")
    _limit(acc, dg.acc_norm, g - eps_a, g + eps_a)
    acc.set_ylabel("‖a‖ (m/s²)")

    mag = axes[6]
    eps_m = _mag_band(params, dg.m0)
    mag.plot(t, dg.mag_norm, lw=0.6, color="0.2", label="‖m‖")
    mag.axhspan(dg.m0 - eps_m, dg.m0 + eps_m, color="C2", alpha=0.3, label=f"‖m₀‖ ± ε_m ({eps_m:.2f} µT)")
    _limit(mag, dg.mag_norm, dg.m0 - eps_m, dg.m0 + eps_m)
    mag.set_ylabel("‖m‖ (µT)")

    dip = axes[7]
    dip.plot(t, dg.dip, lw=0.6, color="0.2", label="dip below AGOF's horizontal")
    eps_dip = getattr(params, "eps_dip", None)
    if eps_dip is not None:
        e = math.degrees(eps_dip)
        dip.axhspan(dg.dip0 - e, dg.dip0 + e, color="C2", alpha=0.3, label=f"reference ± ε_dip ({e:.1f}°)")
    else:
        dip.axhline(dg.dip0, color="C2", label="reference (no dip test)")
    _limit(dip, dg.dip, dg.dip0 - 5.0, dg.dip0 + 5.0)
    dip.set_ylabel("field dip (°)")

    moving = axes[8]
    moving.fill_between(t, 0.0, 1.0, where=mv, step="post", color="0.4", linewidth=0.0)
    moving.set_yticks([0.5], ["movement"], fontsize=8)
    moving.set_ylim(0.0, 1.0)
    moving.set_xlabel("time (s)")
    moving.set_xlim(t[0], t[-1])

    for ax in axes:
        if ax is not moving:
            shade(ax, t, mv, label=None)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="upper left", ncols=6)
    fig.savefig(path)


def _limit(ax: Axes, values: FloatArray, low: float, high: float) -> None:
    """y-range over the band and the bulk of the values, so rare spikes do not flatten the rest."""
    finite = values[np.isfinite(values)]
    lo, hi = (np.percentile(finite, [0.5, 99.5]) if finite.size else (low, high))
    lo, hi = min(lo, low), max(hi, high)
    pad = 0.08 * (hi - lo)
    ax.set_ylim(lo - pad, hi + pad)


def run(args: argparse.Namespace) -> int:
    if args.plot and (why := plot_unavailable()) is not None:
        print(why)
        return 2
    files = broad_trials(args)
    if not files:
        return 1
    try:
        path = pick_trial(files, args.trial)
        params = parse_params(args.params, args.paper)
        label = ("paper" if args.paper else "recommended") + (f" with {' '.join(args.params)}"
                                                              if args.params else "")
        dg = diagnose(path.stem, load_trial(path, args.max_seconds), params)
    except ValueError as exc:
        print(exc)
        return 2
    print(report(dg, params, label))
    if args.plot:
        plot(args.plot, dg, params, label)
        print(f"\nplot written to {args.plot}")
    return 0
