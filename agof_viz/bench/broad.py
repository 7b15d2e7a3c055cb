"""BROAD (the Berlin Robust Orientation Estimation Assessment Dataset): its trials and its metric, for every
bench that scores on it (accuracy, saturation, tune, mechanisms, diagnose).

BROAD's own metric (``shared/data/broad/README.md``): per sample the earth-frame error
``q_err = q_est ⊗ q_ref⁻¹``; total ``2·acos|w|``, heading ``2·atan|z/w|``, inclination
``2·acos√(w² + z²)``; RMSE over the samples with ``movement == 1`` (NaN references ignored), no heading
offset removed; a group's figure is the plain mean of its trials."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agof_viz import offline
from agof_viz import quaternion as qt
from agof_viz.bench import shared_data
from agof_viz.recordings.raw import SensorArrays

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def default_broad() -> Path:
    return shared_data("broad")


def progress(done: int, total: int, what: str, started: float) -> None:
    """One progress bar line on stderr: ``[#####·····]  5/12  34 s  <what is running now>``."""
    width = 20
    filled = round(width * done / max(total, 1))
    elapsed = time.perf_counter() - started
    print(f"[{'#' * filled}{'·' * (width - filled)}] {done:>3}/{total}  {elapsed:5.0f} s  {what}",
          file=sys.stderr, flush=True)


def trial_files(folder: Path, only: str = "") -> list[Path]:
    """The BROAD trials in ``folder``, in name order (.mat as here, .hdf5 as the dataset publishes);
    ``only``: comma-separated parts of names, keep the trials whose name contains one of them."""
    files = sorted(p for p in folder.glob("*") if p.suffix.lower() in (".mat", ".hdf5", ".h5"))
    keys = [k for k in only.split(",") if k]
    return [p for p in files if any(k in p.stem for k in keys)] if keys else files


def broad_trials(args: argparse.Namespace) -> list[Path]:
    """The trials a bench's ``--broad`` and ``--trials`` name (all in one folder); says so when none."""
    folder = args.broad or default_broad()
    files = trial_files(folder, getattr(args, "trials", ""))
    if not files:
        print(f"no BROAD trials found in {folder} (give --broad DIR)", file=sys.stderr)
    return files


def pick_trial(files: list[Path], name: str) -> Path:
    """The trial called ``name``, or the only one whose name contains it (so ``28`` is enough)."""
    exact = [p for p in files if p.stem == name]
    matches = exact or [p for p in files if name in p.stem]
    if len(matches) != 1:
        found = ", ".join(p.stem for p in matches) if matches else "none"
        raise ValueError(f"--trial/--plot-trial {name!r} must name one trial (matches: {found})")
    return matches[0]


def load_trial(path: Path, max_seconds: float | None = None) -> tuple[SensorArrays, BoolArray]:
    """A BROAD trial's one sensor (``truth`` = the optical reference) and its movement flags, optionally only
    its first ``max_seconds``: the offline path's :func:`agof_viz.offline.load` (BROAD's one reader)."""
    trial = offline.load(path, max_seconds=max_seconds)
    a = trial.raw[0]
    if a.truth is None:
        raise ValueError(f"{path}: no reference orientation to score against")
    return a, trial.scored[0]


def broad_sample_errors(q_est: FloatArray, q_ref: FloatArray) -> dict[str, FloatArray]:
    """BROAD's per-sample total, heading and inclination error (degrees), NaN where either quaternion is
    missing: the one definition behind both the RMSE and the error-over-time plots."""
    n = q_ref.shape[0]
    out = {k: np.full(n, np.nan) for k in ("total", "heading", "inclination")}
    ok = np.all(np.isfinite(q_ref), axis=1) & np.all(np.isfinite(q_est), axis=1)
    e = qt.multiply(q_est[ok], qt.conjugate(q_ref[ok]))
    w = np.abs(e[:, 0])
    out["total"][ok] = np.degrees(2.0 * np.arccos(np.clip(w, 0.0, 1.0)))
    out["heading"][ok] = np.degrees(2.0 * np.arctan(np.abs(e[:, 3]) / np.maximum(w, 1e-300)))
    out["inclination"][ok] = np.degrees(
        2.0 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + e[:, 3] ** 2), 0.0, 1.0)))
    return out


def broad_errors(q_est: FloatArray, q_ref: FloatArray, movement: BoolArray) -> dict[str, float]:
    """BROAD's RMSE (degrees) of total, heading and inclination error over the movement samples
    (NaN when no movement sample has a reference, e.g. a trial cut before it moves)."""
    err = broad_sample_errors(q_est, q_ref)
    ok = movement & np.isfinite(err["total"])
    if not ok.any():
        return dict.fromkeys(err, float("nan"))
    return {k: float(np.sqrt(np.mean(v[ok] ** 2))) for k, v in err.items()}
