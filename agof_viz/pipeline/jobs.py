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


NPOSE_PATIENCE = 30.0
"""Seconds (sample time) the N-pose waits for the wearer to hold still before it gives up."""
STILL_CHECK_EVERY = 0.1
"""Seconds (sample time) between two stillness checks of the window (not at every sample)."""


def gyro_peak(gyr: FloatArray) -> float:
    """The largest turn rate (rad/s) about the window's median: what :func:`check_still` tests."""
    return float(np.max(np.linalg.norm(gyr - np.median(gyr, axis=0), axis=1))) if len(gyr) else 0.0


@dataclass
class NPoseJob:
    """Wait until the subject holds the N-pose still, then calibrate the limb on that window.

    ``start`` (the end of the countdown) is on the pipeline's clock (a person counting down), or in sample
    time when ``sample_clock`` (the automatic calibration: a file replayed flat out has seconds of data in
    milliseconds). From then on the job keeps each sensor's last ``duration`` s of samples (sample time)
    and completes as soon as both windows pass :func:`check_still`; while the wearer moves it says "hold
    still…" (with the peak turn rate) and waits, for up to ``patience`` s of samples, instead of failing
    at the first motion."""

    start: float
    duration: float
    facing: float
    sample_clock: bool = False
    patience: float = NPOSE_PATIENCE
    t: dict[int, list[float]] = field(default_factory=lambda: {UPPER: [], FORE: []})
    q: dict[int, list[FloatArray]] = field(default_factory=lambda: {UPPER: [], FORE: []})
    g: dict[int, list[FloatArray]] = field(default_factory=lambda: {UPPER: [], FORE: []})
    held_from: dict[int, float] = field(default_factory=dict)
    """Per sensor: the sample time its hold began (the first sample after the countdown)."""
    checked: float = -np.inf
    moving: str = ""
    """Why the last window was not still ('' before the first check, or when it was)."""
    gave_up: bool = False

    def add(self, s: MargSample, quat: FloatArray, now: float) -> tuple[str, bool]:
        """Take one sample of the upper-arm or forearm sensor; returns (state line, job complete)."""
        t = s.t if self.sample_clock else now
        if t < self.start:
            return f"N-pose in {self.start - t:.0f} s: stand still, arm hanging, palm forward", False
        sid = s.sensor
        begun = self.held_from.setdefault(sid, s.t)
        ts, qs, gs = self.t[sid], self.q[sid], self.g[sid]
        ts.append(s.t)
        qs.append(quat)
        gs.append(np.asarray(s.gyr, dtype=np.float64))
        drop = 0
        while drop < len(ts) and ts[-1] - ts[drop] > self.duration:
            drop += 1
        if drop > 1:  # keep one sample older than the window, so that the window spans ``duration``
            del ts[:drop - 1], qs[:drop - 1], gs[:drop - 1]
        full = all(len(w) > 1 and w[-1] - w[0] >= self.duration for w in (self.t[UPPER], self.t[FORE]))
        if full and s.t - self.checked >= STILL_CHECK_EVERY:
            self.checked = s.t
            try:
                for k in (UPPER, FORE):
                    check_still(np.array(self.g[k]))
            except CalibrationError:
                peak = max(gyro_peak(np.array(self.g[k])) for k in (UPPER, FORE))
                self.moving = f"moving ({np.degrees(peak):.0f} °/s)"
            else:
                return "N-pose: still, calibrating", True
        if s.t - begun > self.patience:
            self.gave_up = True
            return "N-pose: not still", True
        return "N-pose: hold still…" + (f" {self.moving}" if self.moving else ""), False

    def means(self) -> tuple[FloatArray, FloatArray, float]:
        """Both sensors' mean orientations over the still window, and the facing given."""
        return qt.mean(np.array(self.q[UPPER])), qt.mean(np.array(self.q[FORE])), self.facing

    def finish(self, limb: UpperLimb) -> str:
        """Calibrate ``limb`` on the still window (CalibrationError says why it cannot)."""
        if not self.q[UPPER] or not self.q[FORE]:
            raise CalibrationError("no samples from both sensors during the N-pose")
        if self.gave_up:
            raise CalibrationError(f"not still for {self.duration:g} s within {self.patience:.0f} s"
                                   f"{' (' + self.moving + ')' if self.moving else ''}: hold the pose still "
                                   "and try again")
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
