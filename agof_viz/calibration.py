"""Sensor calibration as MotionCal / x-IMU3 / Fusion users expect it (protocols.md §2), as pure library code.

Why here: a GUI wizard drives the streaming helpers and the source edge applies the saved result, so the
algorithms, their gates and the file format live in one place without any GUI.

* :class:`GyroBiasEstimator`: gyro bias as the mean over a still window (default 3 s) that restarts
  when the user moves.
* :class:`AccelSixPosition` and :func:`fit_accel_linear`: accelerometer bias/scale from the six faces,
  or the full linear model from ≥ 9 static orientations.
* :func:`ellipsoid_fit` (Li & Griffiths 2004), :func:`fit_mag` (with MotionCal's acceptance gates) and
  the streaming :class:`MagCalibrator`: magnetometer hard + soft iron, coverage of 100 equal-area
  sphere regions (:func:`sphere_regions`), fit error and field strength.
* :class:`SensorCalibration`: one JSON file per sensor that carries the formulas it was made for
  (:data:`MODEL`), because the tools disagree on conventions (Fusion ``S (u - h)``, the x-IMU3 manual
  ``S u - h``, MotionCal ``invW (m - V)``); a file written for another formula is refused on load.

Units are the canonical ones of :class:`~agof_viz.sources.base.MargSample`: rad/s, m/s² (specific
force, +g on the up axis at rest), µT, seconds.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import tempfile
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import numpy.typing as npt

from agof_viz.sources.base import MargSample

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

STANDARD_GRAVITY = 9.80665
"""m/s² (the conversion constant the parsers use)."""

MOTIONCAL_FIELD_RANGE = (22.0, 67.0)
"""µT: MotionCal accepts a fit only if the field strength B lies in this range (Earth's field is
~25–65 µT; outside it something near the sensor distorts the field)."""

N_REGIONS = 100
"""Number of equal-area sphere regions used for the coverage figure (MotionCal's layout)."""

MODEL: Mapping[str, str] = MappingProxyType({
    "gyr": "w_c = w - b_g  (rad/s)",
    "acc": "a_c = K (a - b_a)  (m/s^2)",
    "mag": "m_c = W (m - h)  (uT)",
})
"""The formulas this module applies, written into every calibration file and checked on load."""

FILE_FORMAT = "agof_viz.calibration"
FILE_VERSION = 1
_FACES = ("+x", "-x", "+y", "-y", "+z", "-z")


class CalibrationError(ValueError):
    """A calibration could not be computed, was refused by a quality gate, or a file is unusable.

    ``reasons`` lists every gate that failed (the message joins them), so a GUI can show them one per
    line."""

    def __init__(self, message: str, reasons: Sequence[str] = ()) -> None:
        super().__init__(message)
        self.reasons: tuple[str, ...] = tuple(reasons) if reasons else (message,)


def _utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


def _readonly(a: npt.ArrayLike, shape: tuple[int, ...], what: str) -> FloatArray:
    try:
        arr = np.array(a, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{what}: not a numeric array ({exc})") from None
    if arr.shape != shape:
        raise CalibrationError(f"{what}: shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{what}: contains NaN or infinity")
    arr.setflags(write=False)
    return arr


def _sqrtm_spd(A: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Symmetric square root of a symmetric positive-definite matrix, and its eigenvalues."""
    lam, V = np.linalg.eigh(0.5 * (A + A.T))
    return (V * np.sqrt(lam)) @ V.T, lam


# ---------------------------------------------------------------------------------------------------------
# Stillness test shared by the gyro-bias and accelerometer helpers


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
        self.gyr_std_max, self.gyr_dev_max, self.gyr_abs_max = gyr_std_max, gyr_dev_max, gyr_abs_max
        self.acc_tolerance, self.acc_dev_max, self.mag_dev_max = acc_tolerance, acc_dev_max, mag_dev_max
        self.mag_drift_max = mag_drift_max
        self.max_gap, self.gravity = max_gap, gravity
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
        if abs(an - self.gravity) > self.acc_tolerance * self.gravity:
            return f"|acc| {an / self.gravity:.2f} g outside 1 ± {self.acc_tolerance:.2f} g"
        if self.gyr_abs_max is not None and np.linalg.norm(g) > self.gyr_abs_max:
            return f"turning at {math.degrees(float(np.linalg.norm(g))):.0f} °/s"
        if self.n:
            dt = s.t - self.t_last
            if dt < 0 or dt > self.max_gap:
                return f"time step {dt:+.3f} s"
            if np.linalg.norm(g - self.gyr_mean) > self.gyr_dev_max:
                return "gyro changed"
            if np.linalg.norm(a - self.acc_mean) > self.acc_dev_max * self.gravity:
                return "tilted or accelerated"
            if (m is not None and self.mag_n and self.mag_dev_max is not None
                    and np.linalg.norm(m - self.mag_mean) > self.mag_dev_max):
                return "heading changed"
        n = self.n + 1
        d = g - self.gyr_mean
        gyr_mean = self.gyr_mean + d / n
        gyr_m2 = self.gyr_m2 + d * (g - gyr_mean)
        if n >= 10 and float(np.max(np.sqrt(gyr_m2 / (n - 1)))) > self.gyr_std_max:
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
            if self.mag_drift_max is not None and k >= 10 and ctt > 0:
                slope = ctm / ctt
                span = s.t - t0
                resid = np.maximum(cmm - slope * ctm, 0.0) / (k - 2)
                se = np.sqrt(resid / ctt) * span
                drift = float(np.linalg.norm(slope)) * span
                if drift > self.mag_drift_max and drift > 4.0 * float(np.linalg.norm(se)):
                    return f"heading drifting ({drift:.1f} µT: a slow turn)"
        self.n, self.t0, self.t_last, self.gyr_mean, self.gyr_m2 = n, t0, s.t, gyr_mean, gyr_m2
        self.acc_mean = self.acc_mean + (a - self.acc_mean) / n
        if mag_state is not None:
            (self.mag_n, self.mag_tmean, self.mag_mean, self.mag_ctt, self.mag_ctm,
             self.mag_cmm) = mag_state
        return None


# ---------------------------------------------------------------------------------------------------------
# Gyro bias at rest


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

    Motion thresholds (protocols.md §2.2; any failure restarts the window):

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


# ---------------------------------------------------------------------------------------------------------
# Accelerometer


@dataclass(frozen=True, slots=True)
class AccelPoseProgress:
    """Per-sample state of the six-position wizard.

    ``face`` is the face up in the current window ("+x" … "-z", ``None`` if tilted more than the
    tolerance or no window yet); ``recorded`` is True on the sample that completed a 1 s window."""

    window_progress: float
    still: bool
    face: str | None
    recorded: bool
    faces_done: tuple[str, ...]
    n_poses: int
    complete: bool
    message: str


@dataclass(frozen=True, slots=True)
class AccelSixResult:
    """Six-position result: ``bias = (up + down)/2`` (m/s²), ``scale = (up - down)/(2 g)`` per axis;
    as the stored model ``a_c = K (a - b_a)`` with ``K = diag(1/scale)``, ``b_a = bias``."""

    bias: FloatArray
    scale: FloatArray
    K: FloatArray
    b: FloatArray
    faces: Mapping[str, tuple[float, float, float]]
    max_tilt_deg: float


def face_of(mean_acc: npt.ArrayLike) -> tuple[str, float]:
    """The face up ("+x" … "-z") for a static accelerometer mean, and the tilt (deg) from that axis."""
    a = np.asarray(mean_acc, dtype=np.float64)
    i = int(np.argmax(np.abs(a)))
    n = float(np.linalg.norm(a))
    tilt = math.degrees(math.acos(min(1.0, abs(float(a[i])) / n))) if n > 0 else 90.0
    return ("+" if a[i] >= 0 else "-") + "xyz"[i], tilt


class AccelSixPosition:
    """Six-position accelerometer calibration from still windows (protocols.md §2.2).

    Each ``window`` seconds of stillness (gyro std < 1 °/s, gyro within 3 °/s and acc within
    ``acc_dev_max`` = 0.02 g of the window mean, ``|acc|`` within 1 ± 0.1 g as the sensor is not yet
    calibrated) gives one mean. A mean within ``face_tolerance_deg`` of an axis ticks that face; the
    latest window per face counts. Every window is also kept as a pose for :func:`fit_accel_linear`
    (a new one within ``distinct_deg`` of a kept pose replaces it), so tilted holds are not wasted.

    The six-position model assumes each axis is exactly vertical: a tilt θ scales the reading by
    cos θ (0.06 % at 2°), so rest the board on a flat surface or use the linear fit."""

    def __init__(self, window: float = 1.0, *, face_tolerance_deg: float = 5.0, distinct_deg: float = 10.0,
                 gyr_std_max: float = math.radians(1.0), gyr_dev_max: float = math.radians(3.0),
                 acc_tolerance: float = 0.1, acc_dev_max: float = 0.02, max_gap: float = 0.25,
                 min_samples: int = 10, gravity: float = STANDARD_GRAVITY, sensor: int | None = None) -> None:
        self.window = float(window)
        self.face_tolerance_deg = float(face_tolerance_deg)
        self.distinct_deg = float(distinct_deg)
        self.min_samples = int(min_samples)
        self.gravity = float(gravity)
        self.sensor = sensor
        self._win = _StillWindow(gyr_std_max=gyr_std_max, gyr_dev_max=gyr_dev_max, gyr_abs_max=None,
                                 acc_tolerance=acc_tolerance, acc_dev_max=acc_dev_max, mag_dev_max=None,
                                 mag_drift_max=None, max_gap=max_gap, gravity=gravity)
        self._faces: dict[str, FloatArray] = {}
        self._poses: list[FloatArray] = []

    def reset(self) -> None:
        self._win.reset()
        self._faces.clear()
        self._poses.clear()

    @property
    def faces_done(self) -> tuple[str, ...]:
        return tuple(f for f in _FACES if f in self._faces)

    @property
    def poses(self) -> FloatArray:
        """(N, 3) means of the distinct static orientations seen so far (m/s²)."""
        return np.array(self._poses, dtype=np.float64).reshape(-1, 3)

    def add_mean(self, mean_acc: npt.ArrayLike) -> str | None:
        """Record a static mean (m/s²) obtained elsewhere; returns the face it ticked, if any."""
        a = np.array(mean_acc, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(a)) or not np.linalg.norm(a) > 0:
            raise CalibrationError("static mean must be a finite, non-zero 3-vector")
        u = a / np.linalg.norm(a)
        cos_min = math.cos(math.radians(self.distinct_deg))
        for i, p in enumerate(self._poses):
            if float(u @ p) / float(np.linalg.norm(p)) > cos_min:
                self._poses[i] = a
                break
        else:
            self._poses.append(a)
        face, tilt = face_of(a)
        if tilt <= self.face_tolerance_deg:
            self._faces[face] = a
            return face
        return None

    def add(self, sample: MargSample) -> AccelPoseProgress:
        if self.sensor is None:
            self.sensor = sample.sensor
        win = self._win
        if sample.sensor != self.sensor:
            return self._progress(False, False, "")
        reason = win.offer(sample)
        if reason is not None:
            win.reset()
            win.offer(sample)
            return self._progress(False, False, f"hold still ({reason})")
        if win.n >= self.min_samples and win.elapsed >= self.window * (1 - 1e-9):
            mean = win.acc_mean.copy()
            win.reset()
            face = self.add_mean(mean)
            tilt = face_of(mean)[1]
            if face is None:
                msg = (f"tilted {tilt:.0f}° from the nearest axis: not counted as a face "
                       "(kept for the 3×3 fit)")
            else:
                msg = f"recorded {face} up (tilt {tilt:.1f}°)"
            return self._progress(True, True, msg, face)
        return self._progress(True, False, "")

    def _progress(self, still: bool, recorded: bool, msg: str, face: str | None = None) -> AccelPoseProgress:
        win = self._win
        if face is None and win.n:
            f, tilt = face_of(win.acc_mean)
            face = f if tilt <= self.face_tolerance_deg else None
        done = self.faces_done
        missing = [f for f in _FACES if f not in self._faces]
        if not msg:
            msg = (f"hold {face or 'a face'} up… {win.elapsed:.1f} / {self.window:.1f} s" if missing
                   else "all six faces recorded")
        if recorded and missing:
            msg += f"; still to do: {' '.join(missing)}"
        return AccelPoseProgress(min(win.elapsed / self.window, 1.0) if not recorded else 1.0, still, face,
                                 recorded, done, len(self._poses), not missing, msg)

    def result(self) -> AccelSixResult | None:
        """Bias and scale once all six faces were recorded, else ``None``."""
        if any(f not in self._faces for f in _FACES):
            return None
        up = np.array([self._faces[f"+{c}"][i] for i, c in enumerate("xyz")])
        down = np.array([self._faces[f"-{c}"][i] for i, c in enumerate("xyz")])
        bias = (up + down) / 2.0
        scale = (up - down) / (2.0 * self.gravity)
        if not np.all(scale > 0):
            raise CalibrationError("six-position: an axis reads less up than down")
        tilt = max(face_of(a)[1] for a in self._faces.values())
        faces = MappingProxyType({f: (float(a[0]), float(a[1]), float(a[2])) for f, a in self._faces.items()})
        return AccelSixResult(_readonly(bias, (3,), "bias"), _readonly(scale, (3,), "scale"),
                              _readonly(np.diag(1.0 / scale), (3, 3), "K"), _readonly(bias, (3,), "b"),
                              faces, tilt)


def fit_accel_linear(means: npt.ArrayLike, *, gravity: float = STANDARD_GRAVITY,
                     up: npt.ArrayLike | None = None) -> tuple[FloatArray, FloatArray]:
    """Linear accelerometer model ``a_c = K (a_u - b)`` from static means (m/s²) by least squares.

    Without ``up`` (orientations unknown): every static mean must satisfy ``|K (a - b)| = g``, i.e. lie
    on the ellipsoid ``aᵀ A a + βᵀ a = 1``, which is *linear* in the 9 unknowns (A symmetric, β), hence
    ≥ 9 orientations (means in units of g). Then ``b = -A⁻¹β/2`` and ``K = sqrtm(A/(1 + bᵀAb))``,
    symmetric: the rotation part of K (misalignment as a rotation) does not change ``|a|`` and is not
    identifiable from static norms; it belongs to the sensor-to-segment alignment.

    With ``up`` (N, 3): the known direction of +up in the wanted frame per pose (a jig), solve
    ``a_u = K⁻¹ g u + b`` for the full non-symmetric K (≥ 4 poses not coplanar)."""
    try:
        a = np.asarray(means, dtype=np.float64).reshape(-1, 3)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"static means: not an (N, 3) array ({exc})") from None
    if not np.all(np.isfinite(a)):
        raise CalibrationError("static means contain NaN or infinity")
    g = float(gravity)
    x = a / g
    with np.errstate(all="ignore"):
        try:
            if up is not None:
                u = np.asarray(up, dtype=np.float64).reshape(-1, 3)
                if u.shape != a.shape or not np.all(np.isfinite(u)):
                    raise CalibrationError("up: need one finite direction per static mean")
                u = u / np.linalg.norm(u, axis=1, keepdims=True)
                X = np.hstack([u, np.ones((len(u), 1))])
                if len(u) < 4 or np.linalg.matrix_rank(X, tol=1e-6) < 4:
                    raise CalibrationError("need ≥ 4 poses whose up directions are not coplanar")
                theta, *_ = np.linalg.lstsq(X, x, rcond=None)
                P, b = theta[:3].T, theta[3]
                K = np.linalg.inv(P)
            else:
                if len(x) < 9:
                    raise CalibrationError(f"{len(x)} static orientations < 9 needed for the 3×3 model")
                D = np.column_stack([x[:, 0] ** 2, x[:, 1] ** 2, x[:, 2] ** 2, 2 * x[:, 1] * x[:, 2],
                                     2 * x[:, 0] * x[:, 2], 2 * x[:, 0] * x[:, 1], x])
                sv = np.linalg.svd(D, compute_uv=False)
                if not sv[-1] > 1e-9 * sv[0]:
                    raise CalibrationError("static orientations too similar: tilt the sensor in more "
                                           "directions (≥ 9 distinct, spread over the sphere)")
                theta, *_ = np.linalg.lstsq(D, np.ones(len(x)), rcond=None)
                A = np.array([[theta[0], theta[5], theta[4]], [theta[5], theta[1], theta[3]],
                              [theta[4], theta[3], theta[2]]])
                beta = theta[6:]
                b = -0.5 * np.linalg.solve(A, beta)
                Q = A / (1.0 + b @ A @ b)
                K, lam = _sqrtm_spd(Q)
                if not np.all(lam > 0):
                    raise CalibrationError("static means do not lie on an ellipsoid: not static, or "
                                           "the orientations are too few/too similar")
        except CalibrationError:
            raise
        except (np.linalg.LinAlgError, ValueError, TypeError) as exc:
            raise CalibrationError(f"accelerometer fit failed ({exc})") from None
    b = b * g
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(b))):
        raise CalibrationError("accelerometer fit did not converge to finite values")
    return _readonly(K, (3, 3), "K"), _readonly(b, (3,), "b")


# ---------------------------------------------------------------------------------------------------------
# Sphere coverage


def sphere_regions(vectors: npt.ArrayLike) -> IntArray:
    """Region index 0..99 of each direction (−1 for a zero or non-finite vector).

    MotionCal's exact equal-area partition (``quality.c``) of the unit sphere into 100 regions of
    area 4π/100 each, by the height z = sin(latitude) (a band's area is 2π·Δz): a polar cap above
    z = 0.98 (region 0), 15 sectors for 0.68 < z ≤ 0.98 (1–15), 34 sectors for 0 ≤ z ≤ 0.68
    (16–49), 34 for −0.68 ≤ z < 0 (50–83), 15 for −0.98 ≤ z < −0.68 (84–98), the south cap (99).
    Sectors are equal longitude slices starting at longitude −180°. Bands in z (not a Fibonacci
    nearest-centre partition) make the areas exact and let a GUI draw the regions as lat/long tiles."""
    v = np.asarray(vectors, dtype=np.float64).reshape(-1, 3)
    with np.errstate(all="ignore"):
        n = np.linalg.norm(v, axis=1)
        ok = np.isfinite(n) & (n > 0)
        z = np.where(ok, v[:, 2] / np.where(ok, n, 1.0), 0.0)
        lon = np.arctan2(v[:, 1], v[:, 0]) + math.pi
        lon = np.where(ok, lon, 0.0)
    s15 = np.clip(np.floor(lon * (15 / (2 * math.pi))), 0, 14).astype(np.int64)
    s34 = np.clip(np.floor(lon * (34 / (2 * math.pi))), 0, 33).astype(np.int64)
    out = np.select(
        [~ok, z > 0.98, z < -0.98, z > 0.68, z < -0.68, z >= 0.0],
        [-1, 0, 99, 1 + s15, 84 + s15, 16 + s34],
        default=50 + s34,
    )
    return out.astype(np.int64)


def region_counts(vectors: npt.ArrayLike) -> IntArray:
    """Points per region (length 100)."""
    r = sphere_regions(vectors)
    return np.bincount(r[r >= 0], minlength=N_REGIONS)


def coverage_pct(vectors: npt.ArrayLike) -> float:
    """Share (%) of the 100 equal-area regions visited by at least one direction."""
    return float(np.count_nonzero(region_counts(vectors)))


def gaps_pct(counts: npt.ArrayLike) -> float:
    """MotionCal's "Gaps" figure: each empty region counts 1 %, one with a single point 0.2 %, with
    two points 0.01 % (MotionCal enables "Send Cal" below 15 %)."""
    c = np.asarray(counts)
    return float(np.sum(c == 0) + 0.2 * np.sum(c == 1) + 0.01 * np.sum(c == 2))


# ---------------------------------------------------------------------------------------------------------
# Magnetometer: Li & Griffiths ellipsoid fit


def apply_mag_model(W: FloatArray, h: FloatArray, m: npt.ArrayLike) -> FloatArray:
    """m_c = W (m − h) for one field (3,) or many (N, 3)."""
    return (np.asarray(m, dtype=np.float64) - h) @ W.T


@dataclass(frozen=True, slots=True)
class EllipsoidFit:
    """Result of :func:`ellipsoid_fit`: ``m_c = W (m - h)`` maps the ellipsoid onto a sphere of radius
    ``B`` (µT). ``W`` is symmetric positive definite with det 1; ``radii`` are the semi-axes (µT)."""

    W: FloatArray
    h: FloatArray
    B: float
    radii: FloatArray

    def apply(self, m: npt.ArrayLike) -> FloatArray:
        return apply_mag_model(self.W, self.h, m)


def _li_griffiths(X: FloatArray, k: float = 4.0) -> FloatArray:
    """Coefficients v = [a b c f g h p q r d] of the quadric fitted to normalised points X (N, 3).

    Li & Griffiths (2004): minimise ‖D v‖² subject to kJ − I² = 1 (an ellipsoid for k = 4 when its
    short semi-axis is at least half the long one; soft iron is far milder). The solution is the
    eigenvector v1 of the largest positive eigenvalue of C⁻¹(S11 − S12 S22⁻¹ S21), v2 = −S22⁻¹ S21 v1."""
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    D = np.column_stack([x * x, y * y, z * z, 2 * y * z, 2 * x * z, 2 * x * y, 2 * x, 2 * y, 2 * z,
                         np.ones_like(x)])
    S = D.T @ D
    S11, S12, S22 = S[:6, :6], S[:6, 6:], S[6:, 6:]
    T = -np.linalg.solve(S22, S12.T)  # v2 = T v1
    C = np.zeros((6, 6))
    C[:3, :3] = k / 2.0 - 1.0
    np.fill_diagonal(C[:3, :3], -1.0)
    C[3:, 3:] = np.diag([-k, -k, -k])
    E = np.linalg.solve(C, S11 + S12 @ T)
    lam, vec = np.linalg.eig(E)
    real = np.abs(lam.imag) <= 1e-9 * max(1.0, float(np.max(np.abs(lam))))
    cand = np.where(real & (lam.real > 0), lam.real, -np.inf)
    i = int(np.argmax(cand))
    if not np.isfinite(cand[i]):
        raise CalibrationError("no ellipsoid fits the points (no positive eigenvalue): rotate the "
                               "sensor through all directions, away from magnetic disturbances")
    v1 = vec[:, i].real
    return np.concatenate([v1, T @ v1])


def ellipsoid_fit(points: npt.ArrayLike) -> EllipsoidFit:
    """Hard iron ``h`` and soft iron ``W`` of raw magnetometer points (N, 3) in µT, no quality gates.

    From the quadric ``xᵀMx + 2nᵀx + d = 0``: centre ``h = −M⁻¹n`` and
    ``W = B · sqrtm(M / (nᵀM⁻¹n − d))`` with ``B`` the geometric mean of the semi-axes, so that
    det W = 1 (as MotionCal/NXP normalise invW): the volume, and hence the mean field strength, is
    preserved and ``|W (m − h)| ≈ B``. A uniform scale of the soft iron cannot be told from the field
    strength, so this is the only neutral choice. W is symmetric because only the shape of the
    ellipsoid is observable: a rotation after W leaves every |m_c| unchanged, so the rotation part of
    the soft iron is not identifiable; it is absorbed into the sensor-to-segment rotation.

    Raises :class:`CalibrationError` (never anything else) for fewer than 10 points, non-finite rows,
    identical/collinear/coplanar points or a quadric that is not an ellipsoid."""
    _, X, offset, scale = _normalised(points)
    return _ellipsoid_normalised(X, offset, scale)


def _ellipsoid_normalised(X: FloatArray, offset: FloatArray, scale: float) -> EllipsoidFit:
    with np.errstate(all="ignore"):
        try:
            v = _li_griffiths(X)
            M = np.array([[v[0], v[5], v[4]], [v[5], v[1], v[3]], [v[4], v[3], v[2]]])
            n, d = v[6:9], v[9]
            c = -np.linalg.solve(M, n)
            A = M / (-(n @ c) - d)
            W0, lam = _sqrtm_spd(A)
        except CalibrationError:
            raise
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise CalibrationError(f"ellipsoid fit is singular ({exc}): rotate the sensor through all "
                                   "directions") from None
        if not (np.all(np.isfinite(lam)) and np.all(lam > 0)):
            raise CalibrationError("the fitted quadric is not an ellipsoid: rotate the sensor through all "
                                   "directions, away from magnetic disturbances")
        radii_n = 1.0 / np.sqrt(lam)
        B_n = float(np.exp(np.mean(np.log(radii_n))))
        W = B_n * W0
        h = offset + scale * c
        B = scale * B_n
        radii = np.sort(scale * radii_n)[::-1]
    if not (np.all(np.isfinite(W)) and np.all(np.isfinite(h)) and math.isfinite(B) and B > 0):
        raise CalibrationError("ellipsoid fit gave non-finite values (points out of range)")
    return EllipsoidFit(_readonly(0.5 * (W + W.T), (3, 3), "W"), _readonly(h, (3,), "h"), float(B),
                        _readonly(radii, (3,), "radii"))


def _normalised(points: npt.ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, float]:
    """Validate (N, 3) points and centre/scale them (X = (P − offset)/scale, RMS radius 1) so the
    quartic sums of the fit stay well conditioned whatever the units or magnitude."""
    try:
        P = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"points: not a numeric array ({exc})") from None
    if P.ndim != 2 or P.shape[1] != 3:
        raise CalibrationError(f"points: shape {P.shape}, expected (N, 3)")
    bad = int(np.count_nonzero(~np.all(np.isfinite(P), axis=1)))
    if bad:
        raise CalibrationError(f"{bad} of {len(P)} points are not finite (NaN or infinity)")
    if len(P) < 10:
        raise CalibrationError(f"{len(P)} points < 10: too few for an ellipsoid")
    with np.errstate(all="ignore"):
        s0 = float(np.max(np.abs(P)))
        if not s0 > 0 or not math.isfinite(s0):
            raise CalibrationError("all points are identical (the magnetometer does not change)")
        P1 = P / s0
        m1 = P1.mean(axis=0)
        Q = P1 - m1
        sv = np.linalg.svd(Q, compute_uv=False)
        rms = float(np.sqrt(np.mean(np.sum(Q * Q, axis=1))))
    rank = int(np.sum(sv > 1e-6 * max(float(sv[0]), 1e-300))) if sv[0] > 1e-12 else 0
    if rank < 3:
        what = ("identical (the magnetometer does not change)", "collinear",
                "coplanar (a rotation about one axis only)")[rank]
        raise CalibrationError(f"the points are {what}: rotate the sensor through all directions")
    X = Q / rms
    return P, X, m1 * s0, rms * s0


# ---------------------------------------------------------------------------------------------------------
# Magnetometer: quality gates


@dataclass(frozen=True, slots=True)
class MagGates:
    """Acceptance gates (defaults: MotionCal's 150 points for a full soft-iron fit, gaps < 15 % →
    coverage ≥ 85 %, fit error < 5 %, field 22–67 µT)."""

    min_points: int = 150
    min_coverage_pct: float = 85.0
    field_range: tuple[float, float] = MOTIONCAL_FIELD_RANGE
    max_fit_error_pct: float = 5.0


@dataclass(frozen=True, slots=True)
class MagFit:
    """An accepted magnetometer calibration: ``m_c = W (m − h)`` (µT), field strength ``B`` (µT).

    ``fit_error_pct`` is the RMS deviation of ``|m_c|`` from B in % of B; ``coverage_pct`` the share
    of the 100 regions visited by the calibrated directions; ``gaps_pct`` MotionCal's gap figure."""

    W: FloatArray
    h: FloatArray
    B: float
    radii: FloatArray
    fit_error_pct: float
    coverage_pct: float
    gaps_pct: float
    n_points: int

    def apply(self, m: npt.ArrayLike) -> FloatArray:
        return apply_mag_model(self.W, self.h, m)


@dataclass(frozen=True, slots=True)
class MagFitStatus:
    """Live state for the wizard. Values are ``None`` until an ellipsoid could be fitted.

    ``visited`` (100 bools) colours the sphere regions; ``message`` says in one line what to do
    ("ok" when ``acceptable``); ``reasons`` lists every failed gate; ``fit`` is set when acceptable."""

    n_points: int
    coverage_pct: float
    gaps_pct: float
    visited: BoolArray
    fit_error_pct: float | None
    field: float | None
    hard_iron: FloatArray | None
    soft_iron: FloatArray | None
    acceptable: bool
    message: str
    reasons: tuple[str, ...]
    fit: MagFit | None = None


@dataclass(frozen=True, slots=True)
class _Assessment:
    ellipsoid: EllipsoidFit | None
    fit_error_pct: float | None
    counts: IntArray
    reasons: tuple[str, ...]


def _assess(points: npt.ArrayLike, gates: MagGates) -> _Assessment:
    """Fit and check every gate; never raises (the failures are in ``reasons``)."""
    reasons: list[str] = []
    try:
        P = np.asarray(points, dtype=np.float64)
        if P.ndim != 2 or P.shape[1] != 3:
            raise CalibrationError(f"points: shape {P.shape}, expected (N, 3)")
    except (TypeError, ValueError) as exc:
        msg = str(exc) if isinstance(exc, CalibrationError) else f"points: not a numeric array ({exc})"
        return _Assessment(None, None, np.zeros(N_REGIONS, dtype=np.int64), (msg,))
    n = len(P)
    if n < gates.min_points:
        reasons.append(f"{n} points < {gates.min_points} needed: keep rotating the sensor")
    ell: EllipsoidFit | None = None
    err: float | None = None
    try:
        _, X, offset, scale = _normalised(P)
        ell = _ellipsoid_normalised(X, offset, scale)
    except CalibrationError as exc:
        reasons.append(str(exc))
    with np.errstate(all="ignore"):
        if ell is not None:
            # residuals in normalised units (scale-free, no overflow for huge inputs)
            c = (ell.h - offset) / scale
            mc = (X - c) @ ell.W.T
            r = np.linalg.norm(mc, axis=1) / (ell.B / scale) - 1.0
            err = float(100.0 * np.sqrt(np.mean(r * r)))
            counts = region_counts(mc)
        else:
            finite = P[np.all(np.isfinite(P), axis=1)]
            counts = region_counts(finite - finite.mean(axis=0)) if len(finite) else np.zeros(
                N_REGIONS, dtype=np.int64)
    cov = float(np.count_nonzero(counts))
    if cov < gates.min_coverage_pct:
        reasons.append(f"coverage {cov:.0f} % < {gates.min_coverage_pct:.0f} %: rotate the sensor "
                       "through all directions")
    if ell is not None:
        lo, hi = gates.field_range
        if not lo <= ell.B <= hi:
            reasons.append(f"field {ell.B:.0f} µT outside {lo:.0f}–{hi:.0f} µT: move away from steel or "
                           "magnets (or check the magnetometer units)")
        if err is None or not err <= gates.max_fit_error_pct:
            reasons.append(f"fit error {err:.1f} % > {gates.max_fit_error_pct:.1f} %: rotate slowly, away "
                           "from magnetic disturbances, with everything that moves with the sensor attached")
    return _Assessment(ell, err, counts, tuple(reasons))


def fit_mag(points: npt.ArrayLike, gates: MagGates | None = None) -> MagFit:
    """Fit hard + soft iron to raw magnetometer points (N, 3) µT and apply the acceptance gates.

    Raises :class:`CalibrationError` (with every failed gate in ``reasons``) for too few points,
    non-finite rows, degenerate or non-ellipsoid data, coverage below the gate, a field outside
    22–67 µT or a fit error above 5 %."""
    g = gates or MagGates()
    a = _assess(points, g)
    if a.reasons or a.ellipsoid is None or a.fit_error_pct is None:
        reasons = a.reasons or ("no ellipsoid could be fitted",)
        raise CalibrationError("magnetometer calibration refused: " + "; ".join(reasons), reasons)
    e = a.ellipsoid
    return MagFit(e.W, e.h, e.B, e.radii, a.fit_error_pct, float(np.count_nonzero(a.counts)),
                  gaps_pct(a.counts), int(np.asarray(points).shape[0]))


class MagCalibrator:
    """Streaming magnetometer calibration for the wizard: a bounded point buffer plus live status.

    Like MotionCal, at most ``max_points`` (650) points are kept. A new point closer than
    ``min_separation`` µT to a kept one is dropped, so holding one pose does not flood the buffer.
    When the buffer is full, a point is discarded to make room: with an acceptable fit, the worst
    outlier if it lies more than 3× the RMS fit error off the sphere (a passing disturbance);
    otherwise the older point of the closest pair (MotionCal's rule), which keeps the density even."""

    def __init__(self, min_points: int = 150, max_points: int = 650, *, min_separation: float = 2.0,
                 min_coverage_pct: float = 85.0, field_range: tuple[float, float] = MOTIONCAL_FIELD_RANGE,
                 max_fit_error_pct: float = 5.0) -> None:
        if max_points < min_points or max_points < 10:
            raise ValueError("max_points must be ≥ min_points and ≥ 10")
        self.gates = MagGates(int(min_points), float(min_coverage_pct),
                              (float(field_range[0]), float(field_range[1])), float(max_fit_error_pct))
        self.max_points = int(max_points)
        self.min_separation = float(min_separation)
        self._buf = np.zeros((self.max_points, 3))
        self._age = np.zeros(self.max_points, dtype=np.int64)
        self._nn_d = np.full(self.max_points, np.inf)
        self._nn_i = np.full(self.max_points, -1, dtype=np.int64)
        self._n = 0
        self._counter = 0
        self._status: MagFitStatus | None = None
        self._good: EllipsoidFit | None = None

    def reset(self) -> None:
        self._n = 0
        self._status = None
        self._good = None
        self._nn_d[:] = np.inf
        self._nn_i[:] = -1

    def __len__(self) -> int:
        return self._n

    @property
    def points(self) -> FloatArray:
        """Copy of the kept raw points (N, 3) µT."""
        return self._buf[: self._n].copy()

    def add_sample(self, sample: MargSample) -> bool:
        """:meth:`add` for a sample's magnetometer reading (False when it has none)."""
        return False if sample.mag is None else self.add(sample.mag)

    def add(self, m: npt.ArrayLike) -> bool:
        """Offer one raw reading (µT); returns True if it was kept."""
        with np.errstate(all="ignore"):  # absurd magnitudes overflow distances to inf: harmless here
            return self._add(m)

    def _add(self, m: npt.ArrayLike) -> bool:
        try:
            v = np.asarray(m, dtype=np.float64).reshape(3)
        except (TypeError, ValueError):
            return False
        if not np.all(np.isfinite(v)):
            return False
        n = self._n
        if n:
            d = np.linalg.norm(self._buf[:n] - v, axis=1)
            if float(d.min()) < self.min_separation:
                return False
        if n < self.max_points:
            slot = n
            self._n = n + 1
            affected = np.zeros(0, dtype=np.int64)
        else:
            slot = self._victim()
            affected = np.flatnonzero(self._nn_i[:n] == slot)
        self._buf[slot] = v
        self._age[slot] = self._counter
        self._counter += 1
        self._update_nn(slot, affected)
        self._status = None
        return True

    def _update_nn(self, slot: int, affected: IntArray) -> None:
        n = self._n
        buf = self._buf[:n]
        d = np.linalg.norm(buf - buf[slot], axis=1)
        d[slot] = np.inf
        closer = d < self._nn_d[:n]
        self._nn_d[:n][closer] = d[closer]
        self._nn_i[:n][closer] = slot
        j = int(np.argmin(d))
        self._nn_d[slot], self._nn_i[slot] = (d[j], j) if n > 1 else (np.inf, -1)
        for k in affected:
            if k == slot:
                continue
            dk = np.linalg.norm(buf - buf[k], axis=1)
            dk[k] = np.inf
            j = int(np.argmin(dk))
            self._nn_d[k], self._nn_i[k] = dk[j], j

    def _victim(self) -> int:
        n = self._n
        ell = self._good
        if ell is not None:
            r = np.abs(np.linalg.norm(ell.apply(self._buf[:n]), axis=1) / ell.B - 1.0)
            k = int(np.argmax(r))
            if r[k] > max(3.0 * float(np.sqrt(np.mean(r * r))), 0.02):
                return k
        i = int(np.argmin(self._nn_d[:n]))
        j = int(self._nn_i[i])
        if j < 0:
            return i
        return i if self._age[i] <= self._age[j] else j

    def status(self) -> MagFitStatus:
        """Fit the kept points and report coverage, fit error, field, hard/soft iron and the gates."""
        if self._status is not None:
            return self._status
        a = _assess(self._buf[: self._n], self.gates)
        e = a.ellipsoid
        cov = float(np.count_nonzero(a.counts))
        fit = None
        if not a.reasons and e is not None and a.fit_error_pct is not None:
            fit = MagFit(e.W, e.h, e.B, e.radii, a.fit_error_pct, cov, gaps_pct(a.counts), self._n)
            self._good = e
        msg = "ok" if fit is not None else (a.reasons[0] if a.reasons else "no fit yet")
        self._status = MagFitStatus(
            self._n, cov, gaps_pct(a.counts), a.counts > 0, a.fit_error_pct, None if e is None else e.B,
            None if e is None else e.h, None if e is None else e.W, fit is not None, msg, a.reasons, fit)
        return self._status

    def fit(self, points: npt.ArrayLike | None = None) -> MagFit:
        """The gated fit of the kept points, or of ``points`` with this calibrator's gates (raises
        :class:`CalibrationError` saying why not)."""
        if points is not None:
            return fit_mag(points, self.gates)
        st = self.status()
        if st.fit is None:
            raise CalibrationError("magnetometer calibration refused: " + "; ".join(st.reasons), st.reasons)
        return st.fit


# ---------------------------------------------------------------------------------------------------------
# Saved calibrations


def _norm_formula(s: str) -> str:
    return " ".join(str(s).split())


def calibration_file_name(name: str) -> str:
    """File name for a sensor's calibration: the name with anything outside ``A–Z a–z 0–9 . _ -``
    replaced by ``_``, plus ``.json``. Names with path separators or ``..`` are refused outright
    (rather than silently renamed) because they suggest a path, not a sensor."""
    if not isinstance(name, str) or not name.strip():
        raise CalibrationError("sensor name must be a non-empty string")
    if any(c in name for c in ("/", "\\", "\0")) or ".." in name:
        raise CalibrationError(f"sensor name {name!r} contains a path separator or '..': refusing to use it "
                               "as a file name")
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", name.strip()).strip("._")
    if not stem:
        raise CalibrationError(f"sensor name {name!r} has no usable characters for a file name")
    if stem.split(".")[0].upper() in {"CON", "PRN", "AUX", "NUL", *(f"COM{i}" for i in range(10)),
                                      *(f"LPT{i}" for i in range(10))}:
        stem = "_" + stem
    return stem + ".json"


def _vec(d: Mapping[str, Any], key: str, shape: tuple[int, ...], where: str) -> FloatArray:
    if key not in d:
        raise CalibrationError(f"{where}: missing '{key}'")
    return _readonly(d[key], shape, f"{where}.{key}")


@dataclass(frozen=True, eq=False)
class SensorCalibration:
    """Calibration of one sensor in the formulas of :data:`MODEL`:
    ``w_c = w − b_g`` (rad/s), ``a_c = K (a − b_a)`` (m/s²), ``m_c = W (m − h)`` (µT).

    ``name`` identifies the sensor (and its file), ``sensor`` the stream id if known, ``date`` is
    ISO 8601 UTC, ``mag_field`` the field strength B (µT) of the fit, ``quality`` free figures
    (coverage, fit error, …). Arrays are read-only copies, so an instance can be shared with the
    source thread. The default is the identity calibration."""

    name: str
    sensor: int | None = None
    date: str = field(default_factory=_utc_now)
    gyr_bias: FloatArray = field(default_factory=lambda: np.zeros(3))
    acc_K: FloatArray = field(default_factory=lambda: np.eye(3))  # noqa: N815 (the formula's K)
    acc_b: FloatArray = field(default_factory=lambda: np.zeros(3))
    mag_W: FloatArray = field(default_factory=lambda: np.eye(3))  # noqa: N815 (the formula's W)
    mag_h: FloatArray = field(default_factory=lambda: np.zeros(3))
    mag_field: float | None = None
    quality: Mapping[str, float | int | str] = field(default_factory=dict)
    _fast: tuple[Any, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise CalibrationError("sensor name must be a non-empty string")
        if self.sensor is not None and (isinstance(self.sensor, bool) or not isinstance(self.sensor, int)):
            raise CalibrationError(f"sensor id must be an int or None, not {self.sensor!r}")
        try:
            datetime.fromisoformat(self.date)
        except (TypeError, ValueError):
            raise CalibrationError(f"date {self.date!r} is not ISO 8601") from None
        put = object.__setattr__
        put(self, "gyr_bias", _readonly(self.gyr_bias, (3,), "gyr_bias"))
        put(self, "acc_K", _readonly(self.acc_K, (3, 3), "acc_K"))
        put(self, "acc_b", _readonly(self.acc_b, (3,), "acc_b"))
        put(self, "mag_W", _readonly(self.mag_W, (3, 3), "mag_W"))
        put(self, "mag_h", _readonly(self.mag_h, (3,), "mag_h"))
        if self.mag_field is not None:
            if not (isinstance(self.mag_field, int | float) and math.isfinite(self.mag_field)
                    and self.mag_field > 0):
                raise CalibrationError(f"mag_field must be a positive number of µT, not {self.mag_field!r}")
            put(self, "mag_field", float(self.mag_field))
        q = dict(self.quality)
        for k, v in q.items():
            if not isinstance(k, str) or not isinstance(v, str | int | float) or (
                    isinstance(v, float) and not math.isfinite(v)):
                raise CalibrationError(f"quality entry {k!r}: {v!r} is not a finite number or a string")
        put(self, "quality", MappingProxyType(q))
        put(self, "_fast", (tuple(self.gyr_bias.tolist()), tuple(map(tuple, self.acc_K.tolist())),
                            tuple(self.acc_b.tolist()), tuple(map(tuple, self.mag_W.tolist())),
                            tuple(self.mag_h.tolist())))

    @property
    def model(self) -> dict[str, str]:
        """The formulas and units these parameters are for (written into the file)."""
        return dict(MODEL)

    @classmethod
    def identity(cls, name: str, sensor: int | None = None) -> SensorCalibration:
        return cls(name=name, sensor=sensor)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SensorCalibration):
            return NotImplemented
        return (self.name == other.name and self.sensor == other.sensor and self.date == other.date
                and self.mag_field == other.mag_field and dict(self.quality) == dict(other.quality)
                and all(np.array_equal(getattr(self, k), getattr(other, k))
                        for k in ("gyr_bias", "acc_K", "acc_b", "mag_W", "mag_h")))

    __hash__ = None  # type: ignore[assignment]

    # -- updating from wizard results (new date, other parts kept) --

    def with_gyr_bias(self, bias: npt.ArrayLike) -> SensorCalibration:
        return dataclasses.replace(self, gyr_bias=np.asarray(bias, dtype=np.float64), date=_utc_now())

    def with_acc(self, K: npt.ArrayLike, b: npt.ArrayLike) -> SensorCalibration:
        return dataclasses.replace(self, acc_K=np.asarray(K, dtype=np.float64),
                                   acc_b=np.asarray(b, dtype=np.float64), date=_utc_now())

    def with_mag(self, fit: MagFit) -> SensorCalibration:
        q = {**self.quality, "mag_fit_error_pct": fit.fit_error_pct, "mag_coverage_pct": fit.coverage_pct,
             "mag_points": fit.n_points}
        return dataclasses.replace(self, mag_W=fit.W, mag_h=fit.h, mag_field=fit.B, quality=q,
                                   date=_utc_now())

    # -- applying --

    def apply(self, sample: MargSample) -> MargSample:
        """A new sample with calibrated gyr, acc and mag (a missing mag stays ``None``)."""
        bg, K, ba, W, h = self._fast
        g, a = sample.gyr, sample.acc
        gyr = (g[0] - bg[0], g[1] - bg[1], g[2] - bg[2])
        d = (a[0] - ba[0], a[1] - ba[1], a[2] - ba[2])
        acc = tuple(r[0] * d[0] + r[1] * d[1] + r[2] * d[2] for r in K)
        mag = None
        if sample.mag is not None:
            m = sample.mag
            e = (m[0] - h[0], m[1] - h[1], m[2] - h[2])
            mag = tuple(r[0] * e[0] + r[1] * e[1] + r[2] * e[2] for r in W)
        return dataclasses.replace(sample, gyr=gyr, acc=acc, mag=mag)  # type: ignore[arg-type]

    def apply_arrays(self, gyr: npt.ArrayLike, acc: npt.ArrayLike,
                     mag: npt.ArrayLike | None = None) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        """The same formulas on (N, 3) arrays (replays, batch export)."""
        g = np.asarray(gyr, dtype=np.float64) - self.gyr_bias
        a = (np.asarray(acc, dtype=np.float64) - self.acc_b) @ self.acc_K.T
        m = None if mag is None else (np.asarray(mag, dtype=np.float64) - self.mag_h) @ self.mag_W.T
        return g, a, m

    # -- files --

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FILE_FORMAT,
            "version": FILE_VERSION,
            "name": self.name,
            "sensor": self.sensor,
            "date": self.date,
            "model": dict(MODEL),
            "gyr": {"b_g": self.gyr_bias.tolist()},
            "acc": {"K": self.acc_K.tolist(), "b_a": self.acc_b.tolist()},
            "mag": {"W": self.mag_W.tolist(), "h": self.mag_h.tolist(), "B": self.mag_field},
            "quality": dict(self.quality),
        }

    def to_json(self) -> str:
        # repr-exact floats: json round-trips float64 bit for bit
        return json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n"

    @classmethod
    def from_dict(cls, d: Any, source: str = "calibration") -> SensorCalibration:
        """Parse and check a stored calibration; refuses another format, version or model formula."""
        if not isinstance(d, Mapping):
            raise CalibrationError(f"{source}: not a JSON object")
        if d.get("format") != FILE_FORMAT:
            raise CalibrationError(f"{source}: not an {FILE_FORMAT} file (format {d.get('format')!r})")
        if d.get("version") != FILE_VERSION:
            raise CalibrationError(f"{source}: unsupported version {d.get('version')!r} "
                                   f"(this program reads version {FILE_VERSION})")
        model = d.get("model")
        if not isinstance(model, Mapping):
            raise CalibrationError(f"{source}: no 'model' formulas: refusing to guess the convention")
        unknown = sorted(set(map(str, model)) - set(MODEL))
        if unknown:
            raise CalibrationError(f"{source}: unknown model entries {unknown}")
        for key, want in MODEL.items():
            got = model.get(key)
            if got is None or _norm_formula(got) != _norm_formula(want):
                raise CalibrationError(
                    f"{source}: model for '{key}' is {got!r}, but this program applies {want!r}; refusing to "
                    "apply parameters made for a different formula (convert them first)")
        try:
            gyr, acc, mag = d["gyr"], d["acc"], d["mag"]
            if not all(isinstance(x, Mapping) for x in (gyr, acc, mag)):
                raise CalibrationError(f"{source}: 'gyr', 'acc' and 'mag' must be objects")
            B = mag.get("B")
            quality = d.get("quality") or {}
            if not isinstance(quality, Mapping):
                raise CalibrationError(f"{source}: 'quality' must be an object")
            return cls(name=d["name"], sensor=d.get("sensor"), date=d["date"],
                       gyr_bias=_vec(gyr, "b_g", (3,), f"{source}: gyr"),
                       acc_K=_vec(acc, "K", (3, 3), f"{source}: acc"),
                       acc_b=_vec(acc, "b_a", (3,), f"{source}: acc"),
                       mag_W=_vec(mag, "W", (3, 3), f"{source}: mag"),
                       mag_h=_vec(mag, "h", (3,), f"{source}: mag"),
                       mag_field=B, quality=quality)
        except KeyError as exc:
            raise CalibrationError(f"{source}: missing {exc}") from None
        except CalibrationError as exc:
            msg = str(exc)
            raise CalibrationError(msg if msg.startswith(source) else f"{source}: {msg}") from None

    @classmethod
    def from_json(cls, text: str, source: str = "calibration") -> SensorCalibration:
        try:
            d = json.loads(text)
        except (json.JSONDecodeError, TypeError) as exc:
            raise CalibrationError(f"{source}: not valid JSON ({exc})") from None
        return cls.from_dict(d, source)

    def save(self, directory: str | os.PathLike[str], *, overwrite: bool = True) -> Path:
        """Write ``<directory>/<sanitised name>.json`` atomically (created if missing) and return it.

        Refuses names that are paths and any target that resolves outside ``directory`` (e.g. through a
        symlink)."""
        base = Path(directory)
        base.mkdir(parents=True, exist_ok=True)
        base_r = base.resolve()
        target = base / calibration_file_name(self.name)
        if target.resolve().parent != base_r:
            raise CalibrationError(f"refusing to write {target}: it resolves outside {base_r}")
        if target.exists() and not overwrite:
            raise CalibrationError(f"{target} exists (overwrite=False)")
        fd, tmp = tempfile.mkstemp(dir=base_r, prefix=".calib-", suffix=".tmp")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(self.to_json())
            os.replace(tmp, target)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return target

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> SensorCalibration:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise CalibrationError(f"{p}: cannot read ({exc})") from None
        return cls.from_json(text, str(p))


def load_calibrations(directory: str | os.PathLike[str], *,
                      strict: bool = True) -> dict[str, SensorCalibration]:
    """All calibrations in ``directory`` keyed by sensor name ("loaded at start").

    A missing directory gives ``{}``; JSON files that are not calibration files (no matching
    ``format``) are skipped. A broken calibration file, or two files for one name, raises
    :class:`CalibrationError` naming the file, or with ``strict=False`` is skipped with a warning, so
    a bad file never silently changes which calibration is applied."""
    base = Path(directory)
    out: dict[str, SensorCalibration] = {}
    where: dict[str, Path] = {}
    if not base.is_dir():
        return out
    for p in sorted(base.glob("*.json")):
        try:
            try:
                d = json.loads(p.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise CalibrationError(f"{p}: cannot read ({exc})") from None
            if not isinstance(d, Mapping) or d.get("format") != FILE_FORMAT:
                continue
            cal = SensorCalibration.from_dict(d, str(p))
            if cal.name in out:
                raise CalibrationError(f"{p} and {where[cal.name]} both calibrate sensor {cal.name!r}")
        except CalibrationError as exc:
            if strict:
                raise
            warnings.warn(f"calibration skipped: {exc}", stacklevel=2)
            continue
        out[cal.name] = cal
        where[cal.name] = p
    return out
