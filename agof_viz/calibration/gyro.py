"""Gyro bias at rest: the mean gyro reading over a still window that restarts when the user moves
(:class:`GyroBiasEstimator`, with :class:`GyroBiasProgress` for the "hold still" ring)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agof_viz.calibration.base import STANDARD_GRAVITY, FloatArray
from agof_viz.calibration.still import _StillWindow
from agof_viz.core import MargSample


@dataclass(frozen=True, slots=True)
class GyroBiasProgress:
    """What the "hold still" ring shows after each sample.

    ``progress`` 0..1 of the window; ``still`` whether this sample passed the motion test;
    ``restarted`` whether this sample discarded a started window; ``complete`` once the bias is known;
    ``reason`` the failed test (empty when still)."""

    progress: float
    still: bool
    restarted: bool
    complete: bool
    elapsed: float
    message: str
    reason: str = ""


class GyroBiasEstimator:
    """Gyro bias (rad/s) as the mean gyro reading over ``duration`` seconds of stillness.

    Motion thresholds (any failure restarts the window):

    * gyro std per axis < ``gyr_std_max`` (0.5 °/s) and each reading within ``gyr_dev_max`` (3 °/s,
      Fusion's stationary threshold) of the window mean, and ``|w|`` < ``gyr_abs_max`` (20 °/s, above
      the zero-rate spec of common MEMS gyros; ``None`` disables it), so a steady turn is not taken
      for bias;
    * ``|acc|`` within ``1 ± acc_tolerance`` g (0.03 g) and acc within ``acc_dev_max`` g (0.05 g,
      about 3° of tilt) of the window mean;
    * mag (when present): its linear trend over the window below ``mag_drift_max`` µT (1 µT, about
      3° of a 20 µT horizontal field) unless within 4 standard errors of noise: the only test that
      sees a slow steady turn about the vertical (in a 3 s window: ≳ 1 °/s with a 100 Hz, 0.4 µT
      magnetometer; ≳ 5 °/s with a 10 Hz, 0.8 µT one).
      ``mag_dev_max`` (µT, off by default) also limits each reading's distance from the window
      mean; it is off because magnetometer noise (0.4–1.5 µT per axis) makes any tight per-sample
      limit trip, and fast turns already show in the gyro;
    * no gap longer than ``max_gap`` s and at least ``min_samples`` samples.

    Samples of sensors other than ``sensor`` (default: the first one seen) are ignored. Once complete
    the result is frozen; :meth:`reset` measures again."""

    def __init__(self, duration: float = 3.0, *, gyr_std_max: float = math.radians(0.5),
                 gyr_dev_max: float = math.radians(3.0), gyr_abs_max: float | None = math.radians(20.0),
                 acc_tolerance: float = 0.03, acc_dev_max: float = 0.05, mag_dev_max: float | None = None,
                 mag_drift_max: float | None = 1.0, max_gap: float = 0.25, min_samples: int = 10,
                 gravity: float = STANDARD_GRAVITY, sensor: int | None = None) -> None:
        if not duration > 0:
            raise ValueError("duration must be positive")
        self.duration = float(duration)
        self.min_samples = int(min_samples)
        self.sensor = sensor
        self._win = _StillWindow(gyr_std_max=gyr_std_max, gyr_dev_max=gyr_dev_max, gyr_abs_max=gyr_abs_max,
                                 acc_tolerance=acc_tolerance, acc_dev_max=acc_dev_max,
                                 mag_dev_max=mag_dev_max, mag_drift_max=mag_drift_max, max_gap=max_gap,
                                 gravity=gravity)
        self._result: FloatArray | None = None
        self._last = GyroBiasProgress(0.0, False, False, False, 0.0, self._holding(0.0))

    def _holding(self, elapsed: float) -> str:
        return f"hold still… {elapsed:.1f} / {self.duration:.1f} s"

    def reset(self) -> None:
        self._win.reset()
        self._result = None
        self._last = GyroBiasProgress(0.0, False, False, False, 0.0, self._holding(0.0))

    @property
    def progress(self) -> GyroBiasProgress:
        return self._last

    def add(self, sample: MargSample) -> GyroBiasProgress:
        if self.sensor is None:
            self.sensor = sample.sensor
        if sample.sensor != self.sensor or self._result is not None:
            return self._last
        win = self._win
        reason = win.offer(sample)
        restarted = False
        if reason is not None:
            restarted = win.n > 0
            win.reset()
            # the sample that broke the window may itself be static (e.g. after a jump): start anew from it
            win.offer(sample)
        elapsed = win.elapsed
        if win.n >= self.min_samples and elapsed >= self.duration * (1 - 1e-9):
            self._result = win.gyr_mean.copy()
            self._result.setflags(write=False)
            b = np.degrees(self._result)
            msg = f"done: bias ({b[0]:+.2f}, {b[1]:+.2f}, {b[2]:+.2f}) °/s"
            self._last = GyroBiasProgress(1.0, True, restarted, True, elapsed, msg)
        elif reason is not None:
            msg = f"moved: restarting ({reason})" if restarted else f"hold still ({reason})"
            self._last = GyroBiasProgress(min(elapsed / self.duration, 1.0), False, restarted, False,
                                          elapsed, msg, reason)
        else:
            self._last = GyroBiasProgress(min(elapsed / self.duration, 1.0), True, False, False, elapsed,
                                          self._holding(elapsed))
        return self._last

    def result(self) -> FloatArray | None:
        """The bias (rad/s, read-only) once a full still window was seen, else ``None``."""
        return self._result
