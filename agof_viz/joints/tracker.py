"""The pair's tracker (:class:`JointTracker`, live and batch) and :func:`track_pair` over a recording."""

from __future__ import annotations

import dataclasses
import math
import threading
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.filters.agof import AgofParams, agof_batch
from agof_viz.joints.axes import fit_axes, search_heading
from agof_viz.joints.hinge import fit_hinge, resolve_signs
from agof_viz.joints.kernel import (
    CONVERGED,
    S_NORTH_EXCESS,
    S_REFUTED,
    S_STARTED,
    S_STATUS,
    S_WHY,
    _track,
    heading_measurement,
    new_state,
)
from agof_viz.joints.levers import LeverFit, _gamma, fit_levers, lever_covariance
from agof_viz.joints.params import (
    AXIS_RATE,
    AXIS_REFIT,
    AXIS_ROWS,
    FIT_MOTION,
    FIT_RATE,
    FIT_WINDOW,
    LEVER_MAX,
    LEVER_STEADY,
    QUICK_MOTION,
    QUICK_PERIOD,
    QUICK_PLANAR,
    QUICK_RATE,
    REFIT,
    REFIT_MAX,
    JointParams,
)
from agof_viz.quaternion import mul_s

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
Joint = Literal["1d", "2d", "3d"]


@dataclass(frozen=True)
class PairResult:
    """What :func:`track_pair` estimated, one row per sample."""

    quat1: FloatArray
    """(N, 4) sensor 1 → the common earth frame (sensor 1's), scalar first."""
    quat2: FloatArray
    """(N, 4) sensor 2 → the same frame: sensor 1's ⊗ the relative orientation."""
    heading_offset: FloatArray
    """(N,) δ (rad): how far the joint turns sensor 2's own filter about the vertical (its heading
    correction)."""
    heading_sigma: FloatArray
    """(N,) the standard deviation (rad) of the relative heading: the certainty of the correction."""
    converged: BoolArray
    """(N,) the lock is confirmed: the data has ruled out every other heading, and still agrees with it
    (``status == CONVERGED``)."""
    status: npt.NDArray[np.int8]
    """(N,) the lock's status per sample (:data:`~agof_viz.joints.kernel.SEARCHING`, ``TRACKING``,
    ``CONVERGED``, ``LOST``)."""
    lever1: FloatArray
    """(N, 3) the lever arm of sensor 1 to the joint centre in use (m, sensor frame; NaN before a fit)."""
    lever2: FloatArray
    """(N, 3) the same for sensor 2."""
    axis1: FloatArray
    """(N, 3) the joint axis in use in sensor 1's frame (a hinge's, or an elbow's flexion axis; sign
    arbitrary); NaN before a fit, for a ball joint, or where the motion did not fit the joint."""
    axis2: FloatArray
    """(N, 3) the same axis in sensor 2's frame for a hinge; an elbow's pronation axis."""



class _Window:
    """The last ``FIT_WINDOW`` s of a pair's samples for the fits (per row t, w1, w2, a1, a2, ω̇1, ω̇2,
    rel, q1, q2, f1), in a buffer that grows by doubling and drops its old rows only when full (appending a
    chunk copies the chunk, not the window)."""

    WIDTH = 35

    def __init__(self) -> None:
        self._buf = np.empty((1024, self.WIDTH))
        self._size = 0

    @property
    def rows(self) -> FloatArray:
        """The rows of the last ``FIT_WINDOW`` s."""
        data = self._buf[: self._size]
        if self._size == 0:
            return data
        return data[int(np.searchsorted(data[:, 0], data[-1, 0] - FIT_WINDOW)):]

    def append(self, rows: FloatArray) -> None:
        n = rows.shape[0]
        self._reserve(n)
        self._buf[self._size:self._size + n] = rows
        self._size += n

    def last_time(self) -> float:
        """The newest row's time (−inf when empty)."""
        return float(self._buf[self._size - 1, 0]) if self._size else -math.inf

    def push(self, t: float, *parts: FloatArray) -> None:
        """One row, written in place: t, then the parts' values in the row's order."""
        self._reserve(1)
        row = self._buf[self._size]
        row[0] = t
        k = 1
        for v in parts:
            row[k:k + v.shape[0]] = v
            k += v.shape[0]
        self._size += 1

    def _reserve(self, n: int) -> None:
        if self._size + n > self._buf.shape[0]:
            kept = self.rows
            capacity = max(self._buf.shape[0], 2 * (kept.shape[0] + n))
            buf = np.empty((capacity, self.WIDTH))
            buf[: kept.shape[0]] = kept
            self._buf, self._size = buf, kept.shape[0]


HINGE_STEADY = math.radians(1.0)
"""rad: a hinge fit this close to the last one lets the next wait twice as long (to ``REFIT_MAX``)."""
RATE_DERIVATIVE = 0.02
"""s: the lever fit takes ω̇ as the gyros' central difference over ± this (a 40 ms span: its noise a tenth of
a one-sample difference's at 200 Hz, and 94 % of a 5 Hz motion's ω̇ kept)."""
LEVER_TURN = 0.3
"""rad/s: the RMS rate a sensor needs over the fit's rows for its lever arm to be fitted."""


def _turned(w: FloatArray) -> bool:
    """The sensor turned enough over these rows to tell its lever arm (``LEVER_TURN``)."""
    return bool(w.shape[0] > 0 and math.sqrt(float(np.mean(np.sum(w * w, axis=1)))) >= LEVER_TURN)


class _StepBuffers:
    """The one-sample arrays :meth:`JointTracker.step` hands the kernel (made once: t, w1, a1, q1, w2, a2, q2
    and the two shown orientations in; the turn, rel, the shadow's outputs, variance, ω̇, north excess and
    status out)."""

    def __init__(self) -> None:
        self.inp = [np.zeros(1)] + [np.zeros((1, k)) for k in (3, 3, 4, 3, 3, 4)]
        self.fields = np.zeros((1, 4)), np.zeros((1, 4))
        self.turn, self.rel = np.zeros((1, 4)), np.zeros((1, 4))
        self.shadow = np.zeros((1, 4)), np.zeros((1, 4)), np.zeros(1), np.zeros(1)
        self.var, self.dw, self.north = np.zeros(1), np.zeros((1, 6)), np.zeros(1)
        self.status = np.zeros(1)


@dataclass
class _FitTimes:
    """When the fits between samples run next, and how far apart."""

    gap: float = REFIT
    """s between lever-arm fits (doubling to ``REFIT_MAX`` while they agree)."""
    lever: float = math.nan
    axes: float = math.nan
    axis_gap: float = AXIS_REFIT
    """s between axis fits (doubling to ``REFIT_MAX`` while a hinge's fits agree)."""
    started_at: float = math.nan
    """About when the relative filter took over (the first axis fit after)."""


@dataclass
class _QuickAxis:
    """An elbow's flexion axis in sensor 1's frame from its first flexions, before the axes are fitted: the
    main direction of the relative rate once the pronation axis (the hint) is taken out of it. Only the
    limb calibration uses it (its facing and humerus axis, :meth:`JointTracker.flexion_axis`), not the
    filter."""

    next: float = -math.inf
    """The window time of its next update."""
    since: float = -math.inf
    """Window rows after this time are not in its sums yet."""
    sums: FloatArray = field(default_factory=lambda: np.zeros((3, 3)))
    """Σ w⊥ w⊥ᵀ dt of the flexing rows (rad²/s) …"""
    time: float = 0.0
    """… and the seconds of flexing rows in them."""
    axis: FloatArray = field(default_factory=lambda: np.full(3, np.nan))


class JointTracker:
    """The pair's tracker, fed sample by sample or in chunks (the same answer either way): the outputs of
    both sensors' own filters in, the relative orientation and its certainty out. It owns the lever arms,
    the axes and the filters' state; :func:`track_pair` is it run over a whole recording."""

    def __init__(self, joint: Joint = "2d", magnetometers: bool = False,
                 params: JointParams | None = None) -> None:
        if joint not in ("1d", "2d", "3d"):
            raise ValueError(f"joint must be '1d', '2d' or '3d', not {joint!r}")
        self.joint: Joint = joint
        self.dof = {"1d": 1, "2d": 2}.get(joint, 0)
        self.magnetometers = magnetometers
        self.params = params or JointParams()
        self._p = self.params.pack()
        self.state = new_state()
        self.shadow = new_state()
        """The same filter without the elbow's angle constraint: the axes are fitted on its rows. Fitted on
        the constrained filter's own rows, axes and estimate can hold each other a few degrees off (seen on
        the simulator: 7° where the shadow-fitted axes give 0.5°). With magnetometers it also measures how
        far the norths disagree with the joint alone."""
        self._shadowed = self.dof > 0 or magnetometers
        """A ball joint without magnetometers has neither axes nor norths: no shadow runs (half the cost),
        and the window keeps the filter's own relative orientation."""
        self.lever = np.full(6, np.nan)
        self.lever_cov = np.tile(np.eye(3) * LEVER_MAX**2, (2, 1, 1))  # m², each lever arm's (its fit's)
        self.acc_scale = 1.0  # sensor 2's accelerometer against sensor 1's (from the lever fit)
        self.axis1, self.axis2, self.carrying = np.full(3, np.nan), np.full(3, np.nan), math.nan
        self.hinge_sigma = np.full(3, np.nan)
        """A hinge's axes fitted from the gyros alone (:func:`fit_hinge`): their σ (rad) and 1 where their
        signs are unknown; NaN σ while the axes in use are not such a fit."""
        self._warm: FloatArray | None = None
        self._window = _Window()
        self._buf1 = _StepBuffers()
        self._times = _FitTimes()
        self._hint2: FloatArray | None = None
        self._quick = _QuickAxis()

    def update(self, t: FloatArray, w1: FloatArray, a1: FloatArray, q1: FloatArray, w2: FloatArray,
               a2: FloatArray, q2: FloatArray, f1: FloatArray | None = None, f2: FloatArray | None = None
               ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, npt.NDArray[np.int8]]:
        """Take N samples of both sensors at common times ``t``: their rates with the filters' bias
        removed (rad/s), accelerations (m/s²) and orientations (each sensor → its own earth frame; NaN
        where the filter has none yet). Returns, per sample: the turn the joint applies to sensor 2's own
        orientation (N, 4; sensor 2 through the joint is turn ⊗ q₂, in sensor 1's earth frame), the
        relative heading's variance (N,) (rad²), the lever arms (N, 6) and the axes (N, 6) in use, and the
        lock's status (N,) (:data:`~agof_viz.joints.kernel.SEARCHING` …).

        With magnetometers, ``q1``, ``q2`` may be the sensors' 6D orientations and ``f1``, ``f2`` their 9D
        ones: the joint then works in frames that do not wander with the two fields (the run is the 6D
        one), the norths are measured from ``f1``, ``f2``, and the turn applies to ``f2`` (sensor 2 through
        the joint is turn ⊗ f₂). Without them, ``q1``, ``q2`` serve for both."""
        magnetic_frames = f1 is None or f2 is None
        if magnetic_frames:
            f1, f2 = q1, q2
        n = t.shape[0]
        turn, rel, var = np.empty((n, 4)), np.empty((n, 4)), np.empty(n)
        dw, status = np.empty((n, 6)), np.empty(n)
        levers, axes = np.empty((n, 6)), np.empty((n, 6))
        if n == 0:
            return turn, var, levers, axes, status.astype(np.int8)
        if math.isnan(self._times.lever):
            self._times.lever, self._times.axes = t[0] + REFIT, t[0] + 2 * AXIS_REFIT
        i = 0
        while i < n:
            due = self._due()
            j = i + int(np.searchsorted(t[i:], due))
            if j > i:
                seg = slice(i, j)
                args = (t[seg], w1[seg], a1[seg], q1[seg], w2[seg], a2[seg], q2[seg], f1[seg], f2[seg],
                        self.lever, self.lever_cov, self.acc_scale, self.axis1, self.axis2, self.carrying,
                        self.hinge_sigma, self.dof, self.magnetometers,
                        self.magnetometers and magnetic_frames)
                north = np.full(j - i, np.nan)
                if self._shadowed:
                    shadow = np.empty((j - i, 4)), np.empty((j - i, 4)), np.empty(j - i), np.empty(j - i)
                    _track(*args, False, self._p, self.shadow, *shadow, dw[seg], north)
                _track(*args, True, self._p, self.state, turn[seg], rel[seg], var[seg], status[seg], dw[seg],
                       north)
                levers[seg], axes[seg] = self.lever, np.concatenate([self.axis1, self.axis2])
                self._window.append(np.column_stack([t[seg], w1[seg], w2[seg], a1[seg], a2[seg], dw[seg],
                                                     shadow[1] if self._shadowed else rel[seg], q1[seg],
                                                     q2[seg], f1[seg]]))
            if j < n:  # a fit is due at sample j: on the samples before it
                if t[j] >= self._times.lever:
                    self._fit_levers()
                    self._times.lever = t[j] + self._times.gap
                if self.dof and t[j] >= self._times.axes:
                    self._fit_axes()
                    self._times.axes = t[j] + self._times.axis_gap
            i = j
        return turn, var, levers, axes, status.astype(np.int8)

    def window_rows(self, rate: float = AXIS_RATE) -> tuple[FloatArray, FloatArray]:
        """The recent motion as the tracker has it: sensor 1's orientation and sensor 2's through the
        joint, (M, 4) each, the last ``FIT_WINDOW`` s at about ``rate`` Hz (for a calibration to check
        itself against)."""
        rows = self._rows(rate)
        rows = rows[np.all(np.isfinite(rows[:, 19:23]), axis=1) & np.all(np.isfinite(rows[:, 31:35]), axis=1)]
        q1 = qt.normalize(rows[:, 31:35])  # in the frames the turn applies to (f1: the shown ones)
        return q1, qt.multiply(q1, qt.normalize(rows[:, 19:23]))

    def set_axis_hint(self, axis2: npt.ArrayLike) -> None:
        """Where an elbow's pronation axis roughly lies in sensor 2's frame (the forearm's long axis, from
        the N-pose); the next axis fit starts afresh with it (see :func:`fit_axes`)."""
        self._hint2 = np.asarray(axis2, dtype=np.float64) / float(np.linalg.norm(axis2))
        self._warm = None

    def step(self, t: float, w1: npt.ArrayLike, a1: npt.ArrayLike, q1: npt.ArrayLike, w2: npt.ArrayLike,
             a2: npt.ArrayLike, q2: npt.ArrayLike, f1: npt.ArrayLike | None = None,
             f2: npt.ArrayLike | None = None) -> tuple[FloatArray, float]:
        """One sample (the live path, per forearm sample): :meth:`update` of one row; returns the turn
        (4,) and the relative heading's variance."""
        magnetic_frames = f1 is None or f2 is None
        if not t < self._due():  # a fit is due (or the first sample): the general path
            rows = [np.asarray(v, dtype=np.float64).reshape(1, -1) for v in (w1, a1, q1, w2, a2, q2)]
            fields = (None, None) if magnetic_frames else \
                tuple(np.asarray(v, dtype=np.float64).reshape(1, -1) for v in (f1, f2))
            turn, var, _, _, _ = self.update(np.array([t], dtype=np.float64), *rows, *fields)
            return turn[0], float(var[0])
        one = self._buf1.inp
        one[0][0] = t
        for k, v in enumerate((w1, a1, q1, w2, a2, q2), start=1):
            one[k][0] = v
        fields = (one[3], one[6])
        if not magnetic_frames:
            fields = self._buf1.fields
            fields[0][0], fields[1][0] = f1, f2
        args = (*one, *fields, self.lever, self.lever_cov, self.acc_scale, self.axis1, self.axis2,
                self.carrying, self.hinge_sigma, self.dof, self.magnetometers,
                self.magnetometers and magnetic_frames)
        b = self._buf1
        b.north[0] = math.nan
        if self._shadowed:
            _track(*args, False, self._p, self.shadow, *b.shadow, b.dw, b.north)
        _track(*args, True, self._p, self.state, b.turn, b.rel, b.var, b.status, b.dw, b.north)
        self._window.push(t, one[1][0], one[4][0], one[2][0], one[5][0], b.dw[0],
                          (b.shadow[1] if self._shadowed else b.rel)[0], one[3][0], one[6][0], fields[0][0])
        return b.turn[0].copy(), float(b.var[0])

    @property
    def status(self) -> int:
        """The lock's status after the last sample (:data:`~agof_viz.joints.kernel.SEARCHING`, ``TRACKING``,
        ``CONVERGED``, ``LOST``)."""
        return int(self.state[S_STATUS])

    @property
    def why(self) -> int:
        """Why the last lock was dropped or is unconfirmed (:data:`~agof_viz.joints.kernel.WHY_NONE` …)."""
        return int(self.state[S_WHY])

    @property
    def north_disagreement(self) -> float:
        """rad: how far the two norths have lately disagreed with the joint alone, beyond its own
        uncertainty (RMS; NaN without magnetometers): above ``north_reject`` they leave the tracker."""
        if not self.magnetometers:
            return math.nan
        return math.sqrt(float(self.shadow[S_NORTH_EXCESS]))

    @property
    def norths_trusted(self) -> bool:
        """Both magnetometers are in use and their norths lately agree with the joint alone."""
        return self.magnetometers and self.north_disagreement < self.params.north_reject

    @property
    def locked(self) -> bool:
        """The relative-orientation filter holds a lock (confirmed or not)."""
        return bool(self.state[S_STARTED] > 0)

    @property
    def quick_axis(self) -> FloatArray:
        """An elbow's flexion axis from its first flexions (:class:`_QuickAxis`)."""
        return self._quick.axis

    def flexion_axis(self) -> FloatArray | None:
        """An elbow's flexion axis in sensor 1's frame as best known (sign arbitrary): the fitted one, else
        the quick one from the first flexions; None before either (or for another joint)."""
        if self.dof != 2:
            return None
        if not np.isfinite(self.axis1).all():  # the quick axis is kept up to date when asked for (live)
            last = self._window.last_time()
            if last >= self._quick.next:
                self._update_quick_axis()
                self._quick.next = last + QUICK_PERIOD
        for axis in (self.axis1, self._quick.axis):
            if np.isfinite(axis).all():
                return axis
        return None

    def _due(self) -> float:
        """The sample time of the next fit or update that runs between samples."""
        return min(self._times.lever, self._times.axes if self.dof else math.inf)

    def _update_quick_axis(self) -> None:
        """Add the flexing rows since the last update to the quick axis's sums (rows of the relative filter
        only: the acquisition's relative orientation is too rough), then take their main direction if it
        is a single axis."""
        rows = self._window.rows
        rows = rows[int(np.searchsorted(rows[:, 0], self._quick.since, side="right")):]  # in time order
        if rows.shape[0] < 2:
            return
        self._quick.since = float(rows[-1, 0])
        if self.state[S_STARTED] == 0:
            return
        rows = rows[np.all(np.isfinite(rows[:, 1:7]), axis=1) & np.all(np.isfinite(rows[:, 19:23]), axis=1)]
        rel = qt.normalize(rows[:, 19:23])
        wrel = qt.rotate(rel, rows[:, 4:7]) - rows[:, 1:4]
        if self._hint2 is not None:  # pronation turns about the forearm's long axis: not flexion
            b = qt.rotate(rel, np.tile(self._hint2, (rel.shape[0], 1)))
            wrel = wrel - np.sum(wrel * b, axis=1)[:, None] * b
        flexing = np.linalg.norm(wrel, axis=1) > QUICK_RATE
        if rows.shape[0] > 1:
            dt = float(np.median(np.diff(rows[:, 0])))
            self._quick.sums += dt * wrel[flexing].T @ wrel[flexing]
            self._quick.time += dt * int(flexing.sum())
        if self._quick.time < QUICK_MOTION:
            return
        vals, vecs = np.linalg.eigh(self._quick.sums)
        if vals[1] < QUICK_PLANAR * vals[2]:
            self._quick.axis = vecs[:, 2].copy()

    def _rows(self, rate: float, derivative: float | None = None) -> FloatArray:
        """The window's rows decimated to about ``rate`` Hz; with ``derivative`` (s), their ω̇ (columns 13:19)
        by central differences of the gyros over ± that span instead of the kernel's own (a difference of
        successive samples, whose noise at 200 Hz is √2·σ/5 ms: as large as the motion's ω̇, and noise in a
        regressor biases a least-squares fit — the lever arms came out ~12 cm off on noisy rigs, 1 cm on
        noise-free ones)."""
        from agof_viz.joints.levers import median_period

        full = self._window.rows
        if full.shape[0] < 2:
            return full
        period = median_period(full[:, 0])
        idx = np.arange(0, full.shape[0], max(1, round(1.0 / (rate * period))) if period > 0 else 1)
        rows = full[idx]
        if derivative is not None and period > 0:
            half = max(1, round(derivative / period))
            lo, hi = idx - half, idx + half
            ok = (lo >= 0) & (hi < full.shape[0])
            rows[:, 13:19] = np.nan  # (rows is a copy: fancy indexing)
            span = full[hi[ok], 0] - full[lo[ok], 0]
            rows[ok, 13:19] = (full[hi[ok], 1:7] - full[lo[ok], 1:7]) / span[:, None]
        return rows

    def _fit_levers(self) -> None:
        from agof_viz.joints.levers import lever_rows  # compiled: the row selection cost more than the fit

        rows = self._rows(FIT_RATE, derivative=RATE_DERIVATIVE)
        if rows.shape[0] < 2:
            return
        a1, w1, dw1, a2, w2, dw2, motion = lever_rows(rows)
        if motion < FIT_MOTION:
            return
        k1, k2 = _gamma(w1, dw1), _gamma(w2, dw2)
        x = LeverFit(self.lever, self.acc_scale) if np.all(np.isfinite(self.lever)) else None
        # a sensor that hardly turned over the window (a still base, the proximal segment held) does not
        # tell its lever arm: the noise of its ω̇ would fit one; it is held instead (it then hardly matters)
        free = (_turned(w1), _turned(w2))
        if not any(free):
            return
        fit = fit_levers(a1, k1, a2, k2, x, free=free)
        if fit is not None:
            steady = x is not None and float(np.linalg.norm(fit.levers - x.levers)) < LEVER_STEADY
            self._times.gap = min(2.0 * self._times.gap, REFIT_MAX) if steady else REFIT
            self.lever, self.acc_scale = fit.levers, fit.scale
            self.lever_cov = lever_covariance(a1, k1, a2, k2, fit, free, self.params.correlation * FIT_RATE)

    def _fit_hinge(self, rows: FloatArray) -> bool:
        """A hinge's axes from the gyros alone (no relative orientation needed, so no heading error carried
        into them); returns whether they were found. Otherwise the axes come from the relative rate."""
        fit = fit_hinge(rows[:, 0], rows[:, 1:4], rows[:, 4:7])
        if fit is None:  # the window did not tell the axes (too still, too little): the last fit stands
            return bool(np.isfinite(self.hinge_sigma[0]))
        signs = resolve_signs(fit[0], fit[1], qt.normalize(rows[:, 23:27]), qt.normalize(rows[:, 27:31]))
        if signs is None:  # the axes do not agree with both sensors' verticals: not the hinge's
            self._times.axis_gap = AXIS_REFIT
            self.hinge_sigma = np.full(3, np.nan)
            return False
        j1, _, sigma, _ = fit
        j2, known, vertical = signs
        same = np.isfinite(self.hinge_sigma[0]) and abs(float(j1 @ self.axis1)) > math.cos(HINGE_STEADY)
        self._times.axis_gap = min(2.0 * self._times.axis_gap, REFIT_MAX) if same else AXIS_REFIT
        self.axis1, self.axis2, self.carrying = j1, j2, 1.0
        self.hinge_sigma = np.array([max(sigma[0], vertical), max(sigma[1], vertical), 0.0 if known else 1.0])
        return True

    def _fit_axes(self) -> None:
        from agof_viz.joints.axes import finite_rows

        rows = finite_rows(self._rows(AXIS_RATE))
        if rows.shape[0] > AXIS_ROWS:
            rows = rows[np.linspace(0, rows.shape[0] - 1, AXIS_ROWS).astype(int)]
        if rows.shape[0] < 100:
            return
        if self.dof == 1 and self._fit_hinge(rows):
            self.state[S_REFUTED] = self.shadow[S_REFUTED] = 0.0  # a hinge's axes fit: not refuted
            return
        if self.state[S_STARTED] > 0:
            if math.isnan(self._times.started_at):
                self._times.started_at = float(rows[-1, 0])
            # the axes from the relative filter's own rows only: rows from the acquisition carry its
            # heading error, which axes fitted on them would hand back to the filter
            rows = rows[rows[:, 0] >= self._times.started_at]
            if rows.shape[0] < 100:
                return
        rel = qt.normalize(rows[:, 19:23])
        if self.state[S_STARTED] == 0:  # acquiring: the axes may tell the heading the accelerations do not
            found = search_heading(rel, qt.normalize(rows[:, 23:27]), rows[:, 1:4], rows[:, 4:7], self.dof)
            if found is not None:
                turn, var = found
                heading_measurement(self.state, self._p, turn, var)
                heading_measurement(self.shadow, self._p, turn, var)
            # the axes themselves wait for the relative filter's rows: fitted on the grid's rows they would
            # carry its heading error (tens of degrees, an elbow's first axis turned with it), and the
            # filter, meeting them at every sample, would hold that heading
            return
        # from the last answer once the lock is confirmed (the axes with it); until then a fresh search, which
        # also finds when two pairs of axes fit alike
        warm = self._warm if self.state[S_STATUS] == CONVERGED else None
        fit = fit_axes(rel, rows[:, 1:4], rows[:, 4:7], self.dof, warm, self._hint2)
        if fit is None:
            return
        # NaN axes: the window's rows do not tell the joint's axes (they fit no elbow, or two pairs fit
        # alike): the last fit's no longer stand either, and no lock is confirmed until a fit holds again
        self.axis1, self.axis2, self.carrying, self._warm = fit
        refuted = 0.0 if np.isfinite(self.axis1).all() else 1.0
        self.state[S_REFUTED] = self.shadow[S_REFUTED] = refuted



def track_pair(
    t: npt.ArrayLike,
    gyr1: npt.ArrayLike,
    acc1: npt.ArrayLike,
    mag1: npt.ArrayLike | None,
    gyr2: npt.ArrayLike,
    acc2: npt.ArrayLike,
    mag2: npt.ArrayLike | None,
    joint: Joint = "2d",
    params: AgofParams | None = None,
    joint_params: JointParams | None = None,
) -> PairResult:
    """Both sensors' orientations in one earth frame, the orientation between them carried by the joint.

    ``t`` (N,) s, common to both sensors; ``gyr`` rad/s, ``acc`` m/s², ``mag`` in any unit or None (6D:
    without ``params``, the filters test the field's magnitude as a share, :func:`unit_free`). ``joint``
    is the joint's degrees of freedom: every joint has a centre (the acceleration constraint); a hinge
    (``"1d"``) and an elbow (``"2d"``) also have axes, fitted from the motion. Causal: AGOF per sensor, then
    :class:`JointTracker` over the samples in order."""
    if joint not in ("1d", "2d", "3d"):
        raise ValueError(f"joint must be '1d', '2d' or '3d', not {joint!r}")
    times = np.asarray(t, dtype=np.float64).reshape(-1)
    g1, a1, g2, a2 = (np.asarray(v, dtype=np.float64) for v in (gyr1, acc1, gyr2, acc2))
    p = params or AgofParams()
    if params is None and mag1 is not None and mag2 is not None:
        p = unit_free(p)
    magnetometers = mag1 is not None and mag2 is not None
    r1 = agof_batch(times, g1, a1, None, params or AgofParams())  # the joint's frames: 6D
    r2 = agof_batch(times, g2, a2, None, params or AgofParams())
    q1 = np.where(r1.initialised[:, None], r1.quat, np.nan)
    q2 = np.where(r2.initialised[:, None], r2.quat, np.nan)
    tracker = JointTracker(joint, magnetometers=magnetometers, params=joint_params)
    if not magnetometers:
        turn, var, levers, axes, status = tracker.update(times, g1 - r1.bias, a1, q1, g2 - r2.bias, a2, q2)
        return pair_result(r1.quat, r2.quat, turn, var, levers, axes, status)
    # with magnetometers: the joint alone as in 6D, the norths from the 9D filters (see update)
    m1 = agof_batch(times, g1, a1, mag1, p)
    m2 = agof_batch(times, g2, a2, mag2, p)
    f1 = np.where(m1.initialised[:, None], m1.quat, np.nan)
    f2 = np.where(m2.initialised[:, None], m2.quat, np.nan)
    turn, var, levers, axes, status = tracker.update(times, g1 - r1.bias, a1, q1, g2 - r2.bias, a2, q2,
                                                     f1, f2)
    return pair_result(m1.quat, m2.quat, turn, var, levers, axes, status)


EARTH_FIELD = 50.0
"""µT: a typical field strength, against which ``eps_mag`` is made a share (:func:`unit_free`)."""


def unit_free(params: AgofParams) -> AgofParams:
    """``params`` with the magnetometer's magnitude test as a share of the field at start (``eps_mag`` of
    a typical ``EARTH_FIELD``: 4 % for 2 µT) unless it already is one: a board's magnetometer in
    arbitrary units is then tested as one in µT."""
    if params.eps_mag_rel is not None:
        return params
    return dataclasses.replace(params, eps_mag_rel=params.eps_mag / EARTH_FIELD)


def joint_quat(q2: FloatArray, turn: FloatArray) -> FloatArray:
    """Sensor 2's orientation through the joint: the tracker's turn ⊗ its own q₂; one sample, for the live
    path (:func:`pair_result` is the same over arrays)."""
    return np.array(mul_s(float(turn[0]), float(turn[1]), float(turn[2]), float(turn[3]),
                          float(q2[0]), float(q2[1]), float(q2[2]), float(q2[3])))


def pair_result(q1: FloatArray, q2: FloatArray, turn: FloatArray, var: FloatArray, levers: FloatArray,
                axes: FloatArray, status: npt.NDArray[np.int8]) -> PairResult:
    """The :class:`PairResult` of the tracker's outputs (:meth:`JointTracker.update`) and both sensors' own
    orientations."""
    quat2 = qt.multiply(turn, q2)  # no sign change: an identity turn leaves q₂ exactly as it was
    offset = qt.twist_z(turn)
    sigma = np.sqrt(var)
    return PairResult(quat1=q1, quat2=quat2, heading_offset=offset, heading_sigma=sigma,
                      converged=status == CONVERGED, status=status, lever1=levers[:, :3],
                      lever2=levers[:, 3:], axis1=axes[:, :3], axis2=axes[:, 3:])


_compiled = threading.Event()
_compiling: threading.Thread | None = None
_compile_lock = threading.Lock()


def _compile() -> None:
    q = np.array([1.0, 0.0, 0.0, 0.0])
    g = np.array([0.0, 0.0, 9.81])
    tracker = JointTracker("2d")
    for k in range(3):
        tracker.step(0.01 * k, np.zeros(3), g, q, np.zeros(3), g, q)
    joint_quat(q, q)
    _compiled.set()


def compiled() -> threading.Event:
    """Set once the tracker's compiled kernel is loaded; the first call starts loading it in a background
    thread (on a fresh install numba compiles it, which takes tens of seconds; afterwards it loads from
    its cache in about a second). The live path tracks the pair only once it is set, so the app never
    waits for it."""
    global _compiling
    with _compile_lock:
        if _compiling is None:
            _compiling = threading.Thread(target=_compile, name="joints-compile", daemon=True)
            _compiling.start()
    return _compiled
