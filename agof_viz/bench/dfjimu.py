"""Two-sensor accuracy on the dfjimu recordings (``shared/data/dfjimu``): each sensor filtered on its own
(6D: no magnetometer), scored on the relative orientation of sensor 2 in sensor 1.

The metric of the data's README: each sensor's estimate has its heading aligned once to its reference at
5 s (a rotation about the vertical: a 6D heading is arbitrary), then the relative orientation
conj(q₁) ⊗ q₂ is compared with the reference's, RMSE in degrees over the samples after 5 s. The reader
(:func:`agof_viz.recordings.raw.read_joint_trial`) already pairs estimate[i + 1] with reference[i] and
drops the reference's isolated 180° flips.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.bench import shared_data
from agof_viz.filters import peers
from agof_viz.recordings.raw import JointTrial, read_joint_trial

FloatArray = npt.NDArray[np.float64]
ALIGN_AT = 5.0
"""Seconds: where each heading is aligned, and where scoring starts."""


def default_dfjimu() -> Path:
    return shared_data("dfjimu")


def joint_files(folder: Path) -> list[Path]:
    """The dfjimu ``.mat`` recordings in ``folder``, in name order."""
    return sorted(folder.glob("*.mat"))


def heading_aligned(est: FloatArray, ref: FloatArray, index: int) -> FloatArray:
    """``est`` turned about the vertical so that its heading equals ``ref``'s at sample ``index``."""
    offset = qt.multiply(est[index], qt.conjugate(ref[index]))  # est = offset ⊗ ref
    yaw = float(qt.twist_z(offset))
    return qt.multiply(qt.from_rotvec(np.array([0.0, 0.0, -yaw])), est)


def relative_errors(trial: JointTrial, q1: FloatArray, q2: FloatArray, align_at: float = ALIGN_AT,
                    align: bool = True) -> FloatArray:
    """Per sample, the angle (degrees) between the estimated and the reference relative orientation of
    sensor 2 in sensor 1, each heading aligned at ``align_at`` s (``align=False``: as estimated, for a
    method that carries the heading between the sensors itself); NaN before ``align_at`` and where the
    reference is missing."""
    s1, s2 = trial.sensors
    i0 = int(np.searchsorted(s1.t, align_at))
    while i0 < s1.t.shape[0] and not (np.isfinite(s1.truth[i0]).all() and np.isfinite(s2.truth[i0]).all()):
        i0 += 1  # type: ignore[index]
    if align:
        q1 = heading_aligned(q1, s1.truth, i0)  # type: ignore[arg-type]
        q2 = heading_aligned(q2, s2.truth, i0)  # type: ignore[arg-type]
    rel = qt.multiply(qt.conjugate(q1), q2)
    ref = qt.multiply(qt.conjugate(s1.truth), s2.truth)  # type: ignore[arg-type]
    err = np.degrees(qt.angle_between(rel, ref))
    err[:i0] = np.nan
    return err


def relative_rmse(trial: JointTrial, q1: FloatArray, q2: FloatArray, align_at: float = ALIGN_AT,
                  align: bool = True) -> float:
    """The dfjimu metric: RMSE (degrees) of :func:`relative_errors` over the scored samples."""
    return rmse(relative_errors(trial, q1, q2, align_at, align))


def rmse(err: FloatArray) -> float:
    """RMS of the finite entries (NaN when there are none)."""
    err = err[np.isfinite(err)]
    return float(np.sqrt(np.mean(err**2))) if err.size else math.nan


def print_table(title: str, results: dict[str, dict[str, float]], width: int = 12,
                extra: dict[str, str] | None = None) -> None:
    """Recordings down, methods across, and their mean; ``extra``: a last row, label → cells already
    formatted per method."""
    names = list(results)
    print(title)
    print(f"  {'recording':14s}" + "".join(f"{n[:width - 2]:>{width}s}" for n in names))
    for trial_name in results[names[0]]:
        print(f"  {trial_name:14s}" + "".join(f"{results[n][trial_name]:{width}.2f}" for n in names))
    print(f"  {'mean':14s}" + "".join(f"{np.mean(list(results[n].values())):{width}.2f}" for n in names))
    for label, cells in (extra or {}).items():
        print(f"  {label:14s}{cells}")


def run(names: list[str], folder: Path | None = None) -> dict[str, dict[str, float]] | None:
    """Every filter of ``names`` (from :data:`peers.RUNNERS`) on every recording, one table printed;
    None when no recording is found."""
    folder = folder or default_dfjimu()
    files = joint_files(folder)
    if not files:
        print(f"no dfjimu recordings found in {folder} (give --dfjimu DIR)", file=sys.stderr)
        return None
    results: dict[str, dict[str, float]] = {n: {} for n in names}
    for path in files:
        trial = read_joint_trial(path)
        for n in names:
            run_one = peers.RUNNERS[n][1]
            q1, q2 = (run_one(s.t, s.gyr, s.acc, s.mag) for s in trial.sensors)
            results[n][trial.name] = relative_rmse(trial, q1, q2)
    print_table(f"\ndfjimu ({folder}): relative orientation RMSE (degrees), each sensor 6D, heading aligned "
                f"at {ALIGN_AT:g} s", results)
    return results
