"""Accelerometer calibration: bias and scale from the six faces (:class:`AccelSixPosition`), or the full
linear model from ≥ 9 static orientations (:func:`fit_accel_linear`)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
import numpy.typing as npt

from agof_viz.calibration.base import STANDARD_GRAVITY, CalibrationError, FloatArray, _readonly, _sqrtm_spd
from agof_viz.calibration.still import _StillWindow
from agof_viz.core import MargSample

_FACES = ("+x", "-x", "+y", "-y", "+z", "-z")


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
    """Six-position accelerometer calibration from still windows.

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
