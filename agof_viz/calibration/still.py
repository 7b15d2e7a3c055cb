"""Stillness test shared by the gyro-bias and accelerometer helpers: a window of samples that must all
look static, with running statistics (:class:`_StillWindow`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agof_viz.core import MargSample


@dataclass(frozen=True)
class _StillLimits:
    """What a still window tolerates (see :class:`_StillWindow`)."""

    gyr_std_max: float
    gyr_dev_max: float
    gyr_abs_max: float | None
    acc_tolerance: float
    acc_dev_max: float
    mag_dev_max: float | None
    mag_drift_max: float | None
    max_gap: float
    gravity: float


class _StillWindow:
    """Running statistics of a window of samples that must all look static.

    A sample is refused (and the caller restarts) when it is not finite, when ``|acc|`` is outside
    ``g (1 ± acc_tolerance)``, when ``|w|`` exceeds ``gyr_abs_max``, when gyro, acc or mag deviate
    from the window mean by more than ``gyr_dev_max`` / ``acc_dev_max`` / ``mag_dev_max``, when the
    per-axis gyro std exceeds ``gyr_std_max`` (after 10 samples), when the linear trend of mag over
    the window changes it by more than ``mag_drift_max`` (and by more than 4 standard errors, so
    noise alone never trips it), or on a time step that goes back or is longer than ``max_gap``.
    The deviation tests catch motion at once; the std test catches jitter; the acc and mag tests
    catch a slow steady rotation, whose gyro reading is as constant as a bias."""

    def __init__(self, *, gyr_std_max: float, gyr_dev_max: float, gyr_abs_max: float | None,
                 acc_tolerance: float, acc_dev_max: float, mag_dev_max: float | None,
                 mag_drift_max: float | None, max_gap: float, gravity: float) -> None:
        self.limits = _StillLimits(gyr_std_max, gyr_dev_max, gyr_abs_max, acc_tolerance, acc_dev_max,
                                   mag_dev_max, mag_drift_max, max_gap, gravity)
        self.reset()

    def reset(self) -> None:
        self.n = 0
        self.t0 = self.t_last = 0.0
        self.gyr_mean = np.zeros(3)
        self.gyr_m2 = np.zeros(3)
        self.acc_mean = np.zeros(3)
        # mag: mean and the co-moments of (t, m) for the trend
        self.mag_n = 0
        self.mag_mean = np.zeros(3)
        self.mag_tmean = 0.0
        self.mag_ctt = 0.0
        self.mag_ctm = np.zeros(3)
        self.mag_cmm = np.zeros(3)

    @property
    def elapsed(self) -> float:
        return self.t_last - self.t0 if self.n else 0.0

    def offer(self, s: MargSample) -> str | None:
        """Add the sample if the window stays static; else return why not (the window is unchanged)."""
        g = np.asarray(s.gyr, dtype=np.float64)
        a = np.asarray(s.acc, dtype=np.float64)
        m = None if s.mag is None else np.asarray(s.mag, dtype=np.float64)
        if not (np.all(np.isfinite(g)) and np.all(np.isfinite(a)) and math.isfinite(s.t)):
            return "invalid sample"
        if m is not None and not np.all(np.isfinite(m)):
            m = None
        an = float(np.linalg.norm(a))
        if abs(an - self.limits.gravity) > self.limits.acc_tolerance * self.limits.gravity:
            return f"|acc| {an / self.limits.gravity:.2f} g outside 1 ± {self.limits.acc_tolerance:.2f} g"
        if self.limits.gyr_abs_max is not None and np.linalg.norm(g) > self.limits.gyr_abs_max:
            return f"turning at {math.degrees(float(np.linalg.norm(g))):.0f} °/s"
        if self.n:
            dt = s.t - self.t_last
            if dt < 0 or dt > self.limits.max_gap:
                return f"time step {dt:+.3f} s"
            if np.linalg.norm(g - self.gyr_mean) > self.limits.gyr_dev_max:
                return "gyro changed"
            if np.linalg.norm(a - self.acc_mean) > self.limits.acc_dev_max * self.limits.gravity:
                return "tilted or accelerated"
            if (m is not None and self.mag_n and self.limits.mag_dev_max is not None
                    and np.linalg.norm(m - self.mag_mean) > self.limits.mag_dev_max):
                return "heading changed"
        n = self.n + 1
        d = g - self.gyr_mean
        gyr_mean = self.gyr_mean + d / n
        gyr_m2 = self.gyr_m2 + d * (g - gyr_mean)
        if n >= 10 and float(np.max(np.sqrt(gyr_m2 / (n - 1)))) > self.limits.gyr_std_max:
            return "gyro noisy (std)"
        t0 = s.t if self.n == 0 else self.t0
        mag_state = None
        if m is not None:
            k = self.mag_n + 1
            tr = s.t - t0
            dtm = tr - self.mag_tmean
            dm = m - self.mag_mean
            tmean, mmean = self.mag_tmean + dtm / k, self.mag_mean + dm / k
            ctt = self.mag_ctt + dtm * (tr - tmean)
            ctm = self.mag_ctm + dtm * (m - mmean)
            cmm = self.mag_cmm + dm * (m - mmean)
            mag_state = (k, tmean, mmean, ctt, ctm, cmm)
            if self.limits.mag_drift_max is not None and k >= 10 and ctt > 0:
                slope = ctm / ctt
                span = s.t - t0
                resid = np.maximum(cmm - slope * ctm, 0.0) / (k - 2)
                se = np.sqrt(resid / ctt) * span
                drift = float(np.linalg.norm(slope)) * span
                if drift > self.limits.mag_drift_max and drift > 4.0 * float(np.linalg.norm(se)):
                    return f"heading drifting ({drift:.1f} µT: a slow turn)"
        self.n, self.t0, self.t_last, self.gyr_mean, self.gyr_m2 = n, t0, s.t, gyr_mean, gyr_m2
        self.acc_mean = self.acc_mean + (a - self.acc_mean) / n
        if mag_state is not None:
            (self.mag_n, self.mag_tmean, self.mag_mean, self.mag_ctt, self.mag_ctm,
             self.mag_cmm) = mag_state
        return None
