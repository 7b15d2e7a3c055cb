"""The tracker's tunables: units, defaults and meaning, in one place.

:class:`JointParams` holds what the per-sample kernel reads (packed into one float array by
:meth:`JointParams.pack` in the slots :data:`agof_viz.joints.kernel.PARAMS` declares, so no value is baked
into the compiled code and a change needs no recompilation); the module constants below are the fits' (lever
arms, axes), which run in Python between samples."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

REFIT = 2.0
"""Seconds between two lever-arm fits while they still change …"""
REFIT_MAX = 16.0
"""… doubling up to this while they stay within ``LEVER_STEADY``."""
LEVER_STEADY = 0.005
FIT_WINDOW = 60.0
"""Seconds of the most recent motion each fit uses."""
FIT_RATE = 25.0
"""Hz: the lever-arm fit's samples are decimated to this (the lever arms change with the mounting, not the
motion)."""
LEVER_MAX = 1.0
"""Metres: a lever arm longer than this is no segment's; the fit is refused."""
FIT_MOTION = 2.0
"""s of motion a lever-arm fit needs before its answer is used."""
AXIS_REFIT = 5.0
"""s between two fits of a hinge's or an elbow's axes."""
AXIS_RATE = 12.5
"""Hz: the axis fit's samples are decimated to this …"""
AXIS_ROWS = 400
"""… and to at most this many (evenly spread over the window): the fit's cost is in its rows."""
AXIS_EVALS = 20
"""Residual evaluations a warm-started axis fit may take."""
AXIS_PLANAR = 0.1
"""A fit is used only when what the axes leave unexplained is below this share of the relative rate."""
QUICK_PERIOD = 0.25
"""s between two updates of an elbow's quick flexion axis (until the axes are fitted)."""
QUICK_RATE = 0.5
"""rad/s: the relative rate off the pronation axis that counts as flexing …"""
QUICK_MOTION = 0.2
"""… for this many seconds before the quick flexion axis is used …"""
QUICK_PLANAR = 0.05
"""… and only while the rate's energy off its main axis stays below this share (a flexion, not a
pronation or a shoulder motion leaking through an error of the relative orientation)."""



@dataclass(frozen=True)
class JointParams:
    """What the pair's kernel assumes about the sensors, the joint and the motion (SI, angles in rad)."""

    heading_drift: float = math.radians(0.3)
    """rad/√s: how fast the heading offset between the two filters' earth frames may wander (6D: the two
    gyros' bias difference about the vertical)."""
    mag_heading_drift: float = math.radians(1.0)
    """rad/√s: the same with magnetometers: each filter's heading follows its own field, which may differ
    between the sensors and change along the motion."""
    acc_noise: float = 0.5
    """m/s²: the noise of a horizontal joint-centre acceleration as a heading measurement."""
    min_horizontal: float = 0.2
    """m/s²: a sample whose horizontal joint acceleration is weaker than this says nothing about δ."""
    high_pass: float = 1.0
    """s: the horizontal joint accelerations are high-passed with this time constant in each earth frame
    before they measure δ, so a tilt error's slowly varying gravity leak (g·ε, 0.34 m/s² per 2°) is not
    read as heading."""
    correlation: float = 0.2
    """s: successive samples' errors are far from independent (soft tissue, the filters' own errors); the
    filters count one independent measurement per this long."""
    acquired_sigma: float = math.radians(20.0)
    """rad: the relative-orientation filter takes over once the grid knows δ this well (its linearisation
    holds from there)."""
    tilt_sigma: float = math.radians(3.0)
    """rad: the relative tilt's uncertainty when it takes over (the two filters' tilt errors)."""
    rel_drift: float = 0.02
    """rad/√s: the relative orientation's random walk (both gyros' noise and the biases left to them)."""
    joint_noise: float = 0.3
    """m/s²: the noise of j₁ − R(rel) j₂ (sensor noise, ω̇ from differences, soft tissue, lever-arm error)."""
    gate: float = 3.0
    """A joint-acceleration residual beyond this many standard deviations is shrunk to it (an impact)."""
    rigid_tol: float = 0.05
    """rad/s: while the joint does not move, both rates' magnitudes and vertical parts agree within this …"""
    rigid_share: float = 0.05
    """… plus this share of the rate (the filters' tilt errors tip the vertical part: 3° ≈ 5 %)."""
    rigid_rate: float = 0.5
    """rad/s: the horizontal rate a rigid sample needs to tell the heading between the frames."""
    rigid_noise: float = 0.05
    """rad/s: the noise of ω₁ − R(rel) ω₂ while the joint does not move (gyro noise, soft tissue) …"""
    rigid_lag: float = 0.01
    """… plus ω̇ times this (s): the two sensors' samples, or their gyros' filters, a little apart in time."""
    axis_noise: float = 0.06
    """rad: the joint's axis constraints on the orientation (slack in the joint, the fitted axes' error)."""
    axis_rate_noise: float = 0.3
    """rad/s: the relative rate's part off the joint's axes (gyro noise, slack, axis error)."""
    measure_period: float = 0.016
    """s: the shortest time between two measurement updates (every sample up to 125 Hz)."""
    grid_period: float = 0.05
    """s: the shortest time between two of the grid's heading measurements and checks of the lock (the grid
    counts one independent measurement per ``correlation`` anyway; it is most of the kernel's cost)."""
    gap_rate: float = 1.0
    """rad/s: how fast the relative orientation may change unseen while a sensor is missing."""
    lost_after: float = 0.5
    """s: a sensor without data this long is lost: the lock must be confirmed again when it is back."""
    own_tilt_noise: float = math.radians(3.0)
    """rad: how far the two sensors' own verticals, seen through rel, may disagree (their tilt errors)."""
    own_heading_noise: float = math.radians(5.0)
    """rad: how far the two sensors' norths, seen through rel, may disagree with both magnetometers, at
    least …"""
    north_trust: float = 8.0
    """… and at least this many times their recent RMS disagreement with the joint alone (the shadow filter,
    which does not use them) beyond the joint's own uncertainty: where the field differs between the two
    sensors (near iron, a magnet) the joint carries the relative heading, where it is the same the norths
    hold it (the arm still). The norths join only once the joint alone has converged."""
    north_window: float = 2.0
    """s: the time constant of that recent disagreement."""
    north_correlation: float = 10.0
    """s: the two norths' disagreement is the two fields' difference, which changes only as the sensors move
    through the field: they count as one independent measurement per this long."""
    north_reject: float = math.radians(10.0)
    """rad: norths that have lately disagreed with the joint alone by more than this (RMS, beyond its own
    uncertainty) leave the tracker until they agree again: the field differs between the sensors."""
    converged_sigma: float = math.radians(2.75)
    """rad: the relative heading's standard deviation below which a confirmed lock is called converged; it
    stays so while σ is below ``KEEP_SIGMA`` (1.2, :mod:`agof_viz.joints.kernel`) × this, 3.3°, so that a
    converged angle's 3σ stays within 9.9°, under the 10° no claimed angle may be off by. At 3° (kept to
    3.6°, 3σ 10.8°) 0.34 % of the elbow rigs' converged samples were more than 10° off, each within its own
    3σ (bench rigs)."""
    outlier: float = 0.05
    """The share of heading measurements taken to be another motion's (the joint moved unseen, an impact):
    each measurement's likelihood on the grid is this much uniform, so that no single sample can decide."""
    outside_var: float = 0.3
    """rad²: what the probability of δ outside ±45° of its most likely heading adds to δ's variance."""
    grid_floor: float = -30.0
    """No heading on the grid is less likely than e^this times the most likely (it can be found again)."""
    confirm_ratio: float = 100.0
    """A lock is confirmed only while the grid finds its heading this many times likelier than any heading
    farther than ``confirm_width`` from it; a lock the grid finds this many times less likely than another
    heading is dropped."""
    confirm_width: float = math.radians(20.0)
    """rad: headings within this of the lock's count as the lock's."""
    confirm_evidence: float = 2.0
    """s of motion that tells the heading (a heading measurement on the grid more certain than
    ``confirm_width``) a lock needs since it was taken, or since a sensor came back, before it is
    confirmed."""
    nis_window: float = 3.0
    """s: the time constant over which the joint's normalised innovations are averaged (integrity) …"""
    nis_limit: float = 9.0
    """… a lock whose average normalised innovation (per degree of freedom) exceeds this is dropped: the
    data stopped agreeing with it (a wrong lock, a sensor slipping, a disturbed joint) …"""
    nis_confirm: float = 3.0
    """… a lock is confirmed only while it is at most this (residuals within √3 of what the noise explains),
    and the relative heading's σ it reports is widened by √(this average) where it exceeds 1: the
    residuals say how far to trust the filter's own covariance …"""
    nis_cap: float = 50.0
    """… each innovation counted at most this much (one impact cannot drop a lock)."""
    joint_tilt_rate: float = 0.1
    """rad/s: the joint centre's acceleration measures the heading only while sensor 1 turns about a
    horizontal axis by at least this: a pair that turns only about the vertical reads the same whatever
    its relative heading, once the fitted lever arms are turned to match (the whole rig turned about the
    vertical axis through the proximal pivot)."""
    hinge_floor: float = math.radians(1.5)
    """rad: the least uncertainty of a hinge's axis placed in an earth frame by a sensor's own orientation
    (the fit's own σ, :func:`~agof_viz.joints.hinge.fit_hinge`, and the filters' tilt error), for the
    relative heading it tells (:func:`~agof_viz.joints.hinge.axis_heading`)."""

    def replace(self, **changes: float) -> JointParams:
        """A copy with ``changes``."""
        return dataclasses.replace(self, **changes)

    def pack(self) -> npt.NDArray[np.float64]:
        """The kernel's parameter array (the slots of :data:`agof_viz.joints.kernel.PARAMS`)."""
        from agof_viz.joints.kernel import PARAMS  # the kernel declares what it reads

        fields = [f.name for f in dataclasses.fields(self)]
        if [slot.name for slot in PARAMS] != fields:
            raise RuntimeError(f"the kernel's parameter slots {[s.name for s in PARAMS]} are not "
                               f"JointParams' fields {fields}: declare each in agof_viz/joints/kernel.py")
        return np.array([float(getattr(self, name)) for name in fields])


DEFAULT = JointParams()
HEADING_DRIFT = DEFAULT.heading_drift
"""rad/√s: the default :attr:`JointParams.heading_drift` (the limb calibration's drift since the N-pose)."""
ACQUIRED_SIGMA = DEFAULT.acquired_sigma
CONVERGED_SIGMA = DEFAULT.converged_sigma
