"""Calibration jobs the pipeline thread runs sample by sample: the N-pose, and a sensor's gyro bias or
magnetometer fit.

Why apart from the thread's loop: each job is a small state machine (collect, check, finish) with its
own messages; the pipeline feeds it samples and applies what it returns, so the loop stays readable and
the pipeline stays the only owner of the limb and of the calibrations.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.calibration import (
    CalibrationError,
    GyroBiasEstimator,
    MagCalibrator,
    SensorCalibration,
)
from agof_viz.core import FORE, UPPER, MargSample
from agof_viz.limb import UpperLimb, check_still

FloatArray = npt.NDArray[np.float64]
SensorCalibrationKind = Literal["gyro_bias", "magnetometer"]


@dataclass
class NPoseJob:
    """Collect both sensors' orientations while the subject holds the N-pose, then calibrate the limb.

    ``start`` is on the pipeline's clock (a person counting down), or in sample time when
    ``sample_clock`` (the automatic calibration: a file replayed flat out has seconds of data in
    milliseconds)."""

    start: float
    duration: float
    facing: float
    sample_clock: bool = False
    q: dict[int, list[FloatArray]] = field(default_factory=lambda: {UPPER: [], FORE: []})
    g: dict[int, list[FloatArray]] = field(default_factory=lambda: {UPPER: [], FORE: []})

    def add(self, s: MargSample, quat: FloatArray, now: float) -> tuple[str, bool]:
        """Take one sample of the upper-arm or forearm sensor; returns (state line, window complete)."""
        t = s.t if self.sample_clock else now
        if t < self.start:
            return f"N-pose in {self.start - t:.0f} s: stand still, arm hanging, palm forward", False
        self.q[s.sensor].append(quat)
        self.g[s.sensor].append(np.asarray(s.gyr))
        return "N-pose: hold still…", t - self.start >= self.duration

    def means(self) -> tuple[FloatArray, FloatArray, float]:
        """Both sensors' mean orientations over the window, and the facing given."""
        return qt.mean(np.array(self.q[UPPER])), qt.mean(np.array(self.q[FORE])), self.facing

    def finish(self, limb: UpperLimb) -> str:
        """Calibrate ``limb`` on the collected window (CalibrationError says why it cannot)."""
        if not self.q[UPPER] or not self.q[FORE]:
            raise CalibrationError("no samples from both sensors during the N-pose")
        for g in self.g.values():
            check_still(np.array(g))
        limb.calibrate_static(np.array(self.q[UPPER]), np.array(self.q[FORE]), facing=self.facing)
        return "N-pose calibration done"


@dataclass
class SensorCalibrationJob:
    """Raw samples of one sensor for a gyro-bias window (finishes by itself) or a magnetometer fit
    (finished on request)."""

    kind: SensorCalibrationKind
    sensor: int
    estimator: GyroBiasEstimator | MagCalibrator
    shown: float = -1e9
    """Clock time the state line was last recomputed (a fit per half second is plenty for the GUI)."""

    @classmethod
    def start(cls, kind: SensorCalibrationKind, sensor: int) -> SensorCalibrationJob:
        if kind not in ("gyro_bias", "magnetometer"):
            raise ValueError(f"unknown sensor calibration {kind!r} (gyro_bias or magnetometer)")
        return cls(kind, sensor, GyroBiasEstimator() if kind == "gyro_bias" else MagCalibrator())

    @property
    def first_state(self) -> str:
        return ("hold the sensor still…" if self.kind == "gyro_bias"
                else "rotate the sensor slowly through every direction…")

    def add(self, s: MargSample, now: float) -> tuple[str | None, FloatArray | None]:
        """One raw sample; returns (new state line or None, the gyro bias once its window is complete)."""
        est = self.estimator
        if isinstance(est, GyroBiasEstimator):
            progress = est.add(s)
            return progress.message, (np.asarray(est.result()) if progress.complete else None)
        if s.mag is not None:
            est.add_sample(s)
        if now - self.shown < 0.5:
            return None, None
        self.shown = now
        st = est.status()
        return f"magnetometer: {st.n_points} points, coverage {st.coverage_pct:.0f} %, {st.message}", None


def compose(base: SensorCalibration, *, gyr_bias: npt.ArrayLike | None = None,
            mag: object = None) -> SensorCalibration:
    """A new result on top of what is already applied at the source edge (it was measured on corrected
    samples): a gyro bias adds to the applied one; a magnetometer fit composes with the applied model,
    m = W_new (W_old (m − h_old) − h_new). Everything else of ``base`` (the other sensor's model) stays."""
    if gyr_bias is not None:
        return base.with_gyr_bias(np.asarray(base.gyr_bias) + np.asarray(gyr_bias))
    w_old, h_old = np.asarray(base.mag_W), np.asarray(base.mag_h)
    return replace(base, mag_W=np.asarray(mag.W) @ w_old,  # type: ignore[attr-defined]
                   mag_h=h_old + np.linalg.solve(w_old, np.asarray(mag.h)),  # type: ignore[attr-defined]
                   mag_field=float(mag.B))  # type: ignore[attr-defined]
