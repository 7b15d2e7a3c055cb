"""Accuracy on real recordings: BROAD trials, AGOF beside vqf, offline vqf, imufusion and ahrs.

BROAD's own metric (``shared/data/broad/README.md``): per sample the earth-frame error
``q_err = q_est ⊗ q_ref⁻¹``; total ``2·acos|w|``, heading ``2·atan|z/w|``, inclination
``2·acos√(w² + z²)``; RMSE over the samples with ``movement == 1`` (NaN references ignored), no heading
offset removed; a group's figure is the plain mean of its trials. Every filter runs over the whole trial
and initialises from the data only. Speed is µs per sample of each filter's batch call, same run."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.filters import peers

FloatArray = npt.NDArray[np.float64]
DEFAULT_FILTERS = ("agof-paper", "agof", "vqf", "vqf-offline", "imufusion", "madgwick", "mahony")


def default_broad() -> Path:
    for base in (Path.cwd(), Path(__file__).resolve().parents[2]):
        candidate = base.parent / "shared" / "data" / "broad"
        if candidate.is_dir():
            return candidate
    return Path("../shared/data/broad")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--broad", type=Path, default=None, help="folder of BROAD trials (.mat/.hdf5)")
    parser.add_argument("--filters", default=",".join(DEFAULT_FILTERS),
                        help=f"comma-separated, from {', '.join(peers.RUNNERS)}")
    parser.add_argument("--trials", default="", help="only trials whose name contains one of these (comma)")
    parser.add_argument("--json", metavar="FILE", help='write {filter: {trial: {"total", "heading", '
                        '"inclination"}}} in degrees')


def load_trial(path: Path) -> dict[str, FloatArray]:
    """A BROAD trial's arrays (the fields of its README)."""
    if path.suffix.lower() == ".mat":
        from scipy.io import loadmat

        d = loadmat(path)
    else:
        import h5py

        with h5py.File(path, "r") as f:
            d = {k: np.asarray(f[k]) for k in f}
    out = {k: np.asarray(d[k], dtype=float) for k in ("imu_gyr", "imu_acc", "imu_mag", "opt_quat")}
    out["movement"] = np.asarray(d["movement"]).astype(bool).ravel()
    rate = float(np.ravel(d["sampling_rate"])[0])
    out["t"] = np.arange(out["imu_gyr"].shape[0]) / rate
    return out


def broad_errors(q_est: FloatArray, q_ref: FloatArray, movement: npt.NDArray[np.bool_]) -> dict[str, float]:
    """BROAD's RMSE (degrees) of total, heading and inclination error over the movement samples."""
    ok = movement & np.all(np.isfinite(q_ref), axis=1) & np.all(np.isfinite(q_est), axis=1)
    e = qt.multiply(q_est[ok], qt.conjugate(q_ref[ok]))
    w = np.abs(e[:, 0])
    total = 2.0 * np.arccos(np.clip(w, 0.0, 1.0))
    heading = 2.0 * np.arctan(np.abs(e[:, 3]) / np.maximum(w, 1e-300))
    incl = 2.0 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + e[:, 3] ** 2), 0.0, 1.0))
    rms = lambda x: float(np.degrees(np.sqrt(np.mean(x**2))))  # noqa: E731
    return {"total": rms(total), "heading": rms(heading), "inclination": rms(incl)}


def run(args: argparse.Namespace) -> int:
    folder = args.broad or default_broad()
    files = sorted(p for p in folder.glob("*") if p.suffix.lower() in (".mat", ".hdf5", ".h5"))
    if args.trials:
        keys = [k for k in args.trials.split(",") if k]
        files = [p for p in files if any(k in p.stem for k in keys)]
    if not files:
        print(f"no BROAD trials found in {folder} (give --broad DIR)")
        return 1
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
    skipped = [n for n in names if not peers.available(n)]
    names = [n for n in names if n not in skipped]
    results: dict[str, dict[str, dict[str, float]]] = {n: {} for n in names}
    seconds: dict[str, float] = dict.fromkeys(names, 0.0)
    samples = 0
    for k, path in enumerate(files, 1):
        print(f"[{k}/{len(files)}] {path.stem}", file=sys.stderr, flush=True)
        d = load_trial(path)
        samples += d["t"].shape[0]
        for n in names:
            start = time.perf_counter()
            q = peers.RUNNERS[n][1](d["t"], d["imu_gyr"], d["imu_acc"], d["imu_mag"])
            seconds[n] += time.perf_counter() - start
            results[n][path.stem] = broad_errors(q, d["opt_quat"], d["movement"])
    print_tables(results, groups_of, names)
    print("\nSpeed (µs per sample, batch call, same run; includes numba/ahrs start-up on the first trial):")
    for n in names:
        print(f"  {n:12s} {seconds[n] / samples * 1e6:9.3f}")
    if "agof" in seconds and "vqf" in seconds and seconds["vqf"] > 0:
        print(f"  agof / vqf  {seconds['agof'] / seconds['vqf']:9.2f}")
    for n in skipped:
        print(f"  {n}: skipped (install the 'peers' extra)")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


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
