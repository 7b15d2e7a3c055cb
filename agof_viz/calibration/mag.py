"""Magnetometer hard and soft iron: the Li & Griffiths ellipsoid fit (:func:`ellipsoid_fit`), MotionCal's
acceptance gates (:func:`fit_mag`, :class:`MagGates`) and the streaming wizard (:class:`MagCalibrator`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from agof_viz.calibration.base import BoolArray, CalibrationError, FloatArray, IntArray, _readonly, _sqrtm_spd
from agof_viz.calibration.coverage import N_REGIONS, gaps_pct, region_counts
from agof_viz.core import MargSample

MOTIONCAL_FIELD_RANGE = (22.0, 67.0)
"""µT: MotionCal accepts a fit only if the field strength B lies in this range (Earth's field is
~25–65 µT; outside it something near the sensor distorts the field)."""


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
