"""The arm of one live run: the elbow constraint between the two sensors, and the limb calibration that
follows it.

Why apart from the run's loop: the N-pose is taken once, but what it means for the forearm's heading (and,
without magnetometers, for the facing) is learned afterwards from the elbow constraint, so the limb
calibration is derived again whenever the constraint knows more. Both pieces are state of the run (a new
source starts them afresh) written by the pipeline thread alone; the calibration is an immutable
:class:`~agof_viz.limb.LimbCalibration`, replaced by every derivation, never changed in place.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.calibration import CalibrationError
from agof_viz.core import MargSample
from agof_viz.joints import ACQUIRED_SIGMA, CONVERGED, HEADING_DRIFT, JointTracker, joint_quat
from agof_viz.limb import LimbCalibration, UpperLimb, calibrate_through_joint, facing_of
from agof_viz.pipeline.jobs import NPoseJob
from agof_viz.pipeline.views import JointView

FloatArray = npt.NDArray[np.float64]

NPOSE_BETTER = 0.8
"""The N-pose is derived again with the elbow constraint's turn whenever it knows the relative heading
of the N-pose's instant this much better (a factor on the standard deviation) …"""
NPOSE_AXIS_MOVED = math.radians(1.0)
"""… and, without magnetometers, whenever the elbow's flexion axis (the facing) moved this far …"""
NPOSE_FACING_AGAIN = 30.0
"""… or this many seconds after the last time (which way the elbow flexes, forward or backward, is told
again on the motion since)."""


class Elbow:
    """The elbow constraint of a run's upper-arm/forearm pair (:class:`agof_viz.joints.JointTracker`) and
    what it gave at the newest forearm sample."""

    def __init__(self) -> None:
        self.tracker: JointTracker | None = None
        self.q: FloatArray | None = None
        """The forearm orientation the constraint gives (None: none yet)."""
        self.var = math.inf
        """Its relative heading's variance (rad²)."""
        self.turn: FloatArray | None = None
        """What the constraint does to the forearm's own filter."""
        self.view: JointView | None = None
        """Built from the above when read (frame, history), not per sample."""
        self.upper_held = False
        """The last step had the upper arm's sample held (stale)."""
        self.norths_trusted = True
        """The constraint's view of the norths, as last said."""

    def restart(self) -> None:
        """The constraint starts afresh (another joint, the magnetometers back)."""
        self.tracker, self.q, self.view = None, None, None

    def flags(self, on: bool) -> tuple[bool, bool] | None:
        """(acquired, converged) for the angles' validity; None when the constraint is off (``on`` False).
        While it is on but not tracking yet (a filter initialising, its kernel loading) it searches."""
        if not on:
            return None
        tr = self.tracker
        if tr is None or self.q is None:
            return False, False
        return tr.locked, tr.status == CONVERGED

    def state(self, calibration_ready: bool) -> JointView | None:
        """The constraint's view at the newest forearm sample (None: off or not started)."""
        tr, q = self.tracker, self.q
        if tr is None or q is None:
            return None
        if self.view is None:
            correction = math.degrees(float(qt.twist_z(self.turn)))
            sigma = math.sqrt(max(self.var, 0.0))
            self.view = JointView(
                tr.joint, tr.locked, tr.status == CONVERGED, math.degrees(sigma),
                correction, bool(np.isfinite(tr.lever).all()), bool(np.isfinite(tr.axis1).all()),
                tr.magnetometers, q.copy(), calibration_ready)
        return self.view

    def north_news(self) -> str | None:
        """A line to say when the two magnetometers' norths start or stop agreeing with the elbow."""
        tr = self.tracker
        if tr is None or not tr.magnetometers or tr.status != CONVERGED \
                or tr.norths_trusted == self.norths_trusted:
            return None
        self.norths_trusted = not self.norths_trusted
        if self.norths_trusted:
            return "the two magnetometers' norths agree with the elbow again: used"
        off = math.degrees(tr.north_disagreement)
        return (f"the two magnetometers' norths disagree with the elbow by {off:.0f}° (the field differs "
                "between the sensors): the elbow carries the heading alone")


class LimbCalibrator:
    """The limb calibration of a run and how it came about: the N-pose job, the last N-pose, and its
    re-derivations through the elbow constraint. ``value`` is the calibration in force."""

    def __init__(self, arm: UpperLimb, kept: LimbCalibration | None, auto: bool) -> None:
        self.arm = arm.uncalibrated()
        """Side and lengths (what every calibration is derived on)."""
        self.value: LimbCalibration | None = kept
        self.self_calibrating = auto
        """The run calibrates itself (the simulator's, unless told otherwise) …"""
        self.auto = auto
        """… and takes the N-pose by itself at its next still second (until it has one)."""
        self.job: NPoseJob | None = None
        self.state = ""
        """The N-pose's progress or result, for the panel."""
        self.basis: tuple[FloatArray, FloatArray, float, float] | None = None
        """The last N-pose: both sensors' own mean orientations, the facing given and its sample time."""
        self.turn: FloatArray | None = None
        """The constraint's turn the limb calibration was derived with (None: not yet) …"""
        self.var = math.inf
        """… what it told of the N-pose's relative heading (rad²) …"""
        self.axis: FloatArray | None = None
        """… and, without magnetometers, the elbow's flexion axis its facing came from …"""
        self.at = -math.inf
        """… at this sample time."""

    def limb(self) -> UpperLimb:
        """The arm with the calibration in force (a new object: the caller's to keep)."""
        return self.value.limb() if self.value is not None else self.arm.uncalibrated()

    def forget_derivation(self) -> None:
        """Derive the N-pose through the constraint again from its next step (a new tracker, a new joint)."""
        self.turn, self.var, self.axis = None, math.inf, None

    def clear(self) -> None:
        """No calibration any more (the filters' frames turned): a new N-pose is needed."""
        self.value, self.basis = None, None
        self.forget_derivation()

    def ready(self, tracker: JointTracker | None) -> bool:
        """The limb calibration is as good as the constraint makes it: derived with its turn once it has
        taken over and, without magnetometers, with the facing from the elbow's flexion axis."""
        return (tracker is not None and self.turn is not None and self.var < ACQUIRED_SIGMA**2
                and (tracker.magnetometers or self.axis is not None))

    def waits(self, tracker: JointTracker | None) -> bool:
        """6D: the limb calibration rests on the constraint (its turn, and the facing from the elbow's
        axis) and is not there yet: two own headings and a facing a 6D filter cannot know."""
        return tracker is not None and not tracker.magnetometers and not self.ready(tracker)

    def axis_hint(self, tracker: JointTracker | None) -> None:
        """Give the elbow's tracker the forearm's long axis from the limb calibration (see
        :func:`agof_viz.joints.fit_axes`: it tells flexion and pronation apart)."""
        if tracker is not None and self.value is not None and tracker.joint == "2d":
            tracker.set_axis_hint(self.value.segments.forearm_axis())

    def npose_sample(self, s: MargSample, quat: FloatArray, now: float,
                     tracker: JointTracker | None) -> bool:
        """Feed the N-pose job; True once it has ended (``state`` says how)."""
        job = self.job
        assert job is not None
        self.state, complete = job.add(s, quat, now)
        if not complete:
            return False
        self.job = None
        arm = self.arm.uncalibrated()
        try:
            self.state = job.finish(arm)
        except CalibrationError as exc:
            self.state = f"N-pose failed: {exc}"
            return True
        self.value = LimbCalibration.of(arm, s.t)
        self.basis = (*job.means(), s.t)
        self.forget_derivation()
        self.axis_hint(tracker)
        return True

    def static_again(self) -> bool:
        """The last N-pose as it was taken, unturned (the constraint went off); True if there was one."""
        if self.basis is None or self.turn is None:
            return False
        q_u, q_f, facing, _ = self.basis
        arm = self.arm.uncalibrated()
        arm.calibrate_static(q_u, q_f, facing=facing)
        self.value = LimbCalibration.of(arm, -math.inf if self.value is None else self.value.calibrated_at)
        return True

    def heading_var(self, t: float, elbow: Elbow) -> float:
        """What the constraint now tells of the relative heading at the N-pose's instant (rad²): its own
        variance, plus the drift of the two filters' headings since (unseen: the N-pose is past)."""
        t_npose = self.basis[3]  # type: ignore[index]
        return elbow.var + HEADING_DRIFT**2 * max(t - t_npose, 0.0)

    def follow(self, t: float, elbow: Elbow) -> str | None:
        """Derive the last N-pose again when the constraint knows more of it: its relative heading then
        (:data:`NPOSE_BETTER`), or, without magnetometers, the elbow's flexion axis the facing comes from
        (:data:`NPOSE_AXIS_MOVED`). Returns a line to say, or None."""
        tr = elbow.tracker
        var = self.heading_var(t, elbow)
        better = self.turn is None or var < NPOSE_BETTER**2 * self.var
        moved = False
        if tr is not None and tr.dof == 2:
            axis = tr.flexion_axis()
            moved = axis is not None and (self.axis is None or t - self.at > NPOSE_FACING_AGAIN
                                          or abs(float(axis @ self.axis)) < math.cos(NPOSE_AXIS_MOVED))
        if not (better or moved):
            return None
        line = self._rederive(var if better else None, elbow)
        self.at = t
        return line

    def _rederive(self, var: float | None, elbow: Elbow) -> str | None:
        """The last N-pose again, with the forearm as the elbow constraint has it: its own orientation then,
        turned as the constraint turns it (with ``var``, the variance :meth:`heading_var` gave: as it turns
        it now; None: as when last derived), and, without magnetometers, the facing from the elbow's
        flexion axis (a 6D filter's heading is its own, so the compass bearing given means nothing in it;
        until the elbow has flexed the angles are marked); the elbow's axes then refine the segments
        (:meth:`UpperLimb.refine_with_axes`), so a facing a little off does not skew the elbow."""
        tr, basis = elbow.tracker, self.basis
        if tr is None or basis is None or elbow.turn is None:
            return None
        q_u, q_f, facing, _ = basis
        var_before = self.var
        if var is not None or self.turn is None:
            self.turn, self.var = elbow.turn.copy(), math.inf if var is None else var
        q_f = joint_quat(q_f, self.turn)
        axis = tr.flexion_axis()
        before = None if self.value is None else self.value.segments
        was_ready = self.ready(tr)
        recent = tr.window_rows() if axis is not None and not tr.magnetometers else None  # for the facing
        arm = self.arm.uncalibrated()
        try:
            done = calibrate_through_joint(arm, q_u, q_f, facing, axis,
                                           tr.axis2 if np.isfinite(tr.axis1).all() else None, recent)
        except CalibrationError as exc:  # once: this N-pose is not tried again (a new one is)
            self.basis = None
            return f"N-pose not re-derived: {exc}"
        if axis is not None:
            self.axis = axis.copy()
        self.value = LimbCalibration.of(arm, -math.inf if self.value is None else self.value.calibrated_at)
        # said when it becomes ready, then when the heading's σ halves (16°, 8°, 4°, … crossed), the facing
        # turns or the axes' source changes (not per re-check)
        cal = self.value.segments
        halved = var is not None and _octave(self.var) < _octave(var_before)
        news = not was_ready or halved or before is None or cal.notes[-1:] != before.notes[-1:] \
            or not abs((facing_of(cal.body) - facing_of(before.body) + 180.0) % 360.0 - 180.0) <= 2.0
        if self.ready(tr) and news:
            how = ", ".join(["heading from the elbow constraint", *done])
            return f"N-pose re-derived: {how} (± {math.degrees(math.sqrt(self.var)):.1f}°)"
        return None


def _octave(var: float) -> float:
    """Which power of two (in degrees) the standard deviation of ``var`` (rad²) lies under (∞ for ∞)."""
    return math.ceil(math.log2(max(math.degrees(math.sqrt(var)), 1e-3))) if math.isfinite(var) else math.inf
