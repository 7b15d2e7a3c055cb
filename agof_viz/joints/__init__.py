"""The joint as a sensor: two sensors on segments joined by a joint, each filtered by its own AGOF, and the
orientation between them (the heading above all, which no accelerometer sees) estimated from the joint.

The two segments meet at the joint centre, so both sensors feel the same acceleration there: measured by
sensor k as j_k = a_k + ω_k × (ω_k × r_k) + ω̇_k × r_k, with r_k the sensor's lever arm to the centre
(Seel, Schauer and Raisch 2012). In sensor 1's frame, j₁ = R(rel) j₂ for the true relative orientation
rel of sensor 2 in sensor 1 — whatever either sensor's heading or tilt error (Weygers and Kok 2020 build
their MEKF-acc on the same fact). So:

1. the lever arms r₁, r₂ are estimated from the data alone, by Gauss-Newton on the orientation-free
   condition ‖j₁‖ = ‖j₂‖ over the recent motion (refitted every ``REFIT`` s, causal);
2. acquisition: the heading offset δ between the two filters' earth frames, from any start, on a grid
   of headings (a Bayesian filter whose measurements each carry an ``OUTLIER`` share, so no single one
   decides). It is measured by the angle between the horizontal parts of one vector seen in both earth
   frames: the joint-centre acceleration (high-passed), and, while the joint does not move (both rates as
   fast, with the same vertical part), the rotation rate itself — the shoulder's swings with the elbow
   held give the forearm's heading within a second, before any lever arm is known; for a hinge or an
   elbow the axes that best fit the relative rate over trial headings may find it too
   (:func:`search_heading`);
3. once δ is known to ``ACQUIRED_SIGMA``, an error-state Kalman filter of rel takes over: the two gyros
   predict it, j₁ = R(rel) j₂ (and ω₁ = R(rel) ω₂ while the joint does not move) corrects all three of
   its angles, both filters' verticals add a weak prior, and so do their norths as far as they have
   lately agreed with the joint alone (``NORTH_TRUST``); for a hinge (1D) or an elbow (2D) the axes,
   fitted from the motion every ``AXIS_REFIT`` s (on a shadow of the filter without the angle
   constraint, so that axes and estimate cannot hold each other off), add the joint's own constraints
   (the hinge axis is one axis in both frames; the elbow's flexion and pronation axes keep their
   carrying angle; the relative rate lies along the hinge or in the plane of the elbow's axes).
   Corrections run at most every ``MEASURE_PERIOD``;
4. sensor 2's orientation is sensor 1's ⊗ rel: one earth frame, sensor 1's.

No axes, no lever arms, no reference are given: only the joint's degrees of freedom. :class:`JointTracker`
runs it sample by sample (the live path); :func:`track_pair` runs the same over a recording (the per-sensor
filters, then the tracker), so every output uses only the samples up to it.
"""

from agof_viz.joints.axes import fit_axes, search_heading
from agof_viz.joints.kernel import CONVERGED, LOST, SEARCHING, STARTED, TRACKING, new_state
from agof_viz.joints.levers import angular_acceleration, fit_levers
from agof_viz.joints.params import ACQUIRED_SIGMA, CONVERGED_SIGMA, HEADING_DRIFT, JointParams
from agof_viz.joints.tracker import (
    Joint,
    JointTracker,
    PairResult,
    compiled,
    joint_quat,
    pair_result,
    track_pair,
    unit_free,
)

__all__ = [
    "ACQUIRED_SIGMA", "CONVERGED", "CONVERGED_SIGMA", "HEADING_DRIFT", "LOST", "SEARCHING", "STARTED",
    "TRACKING", "Joint", "JointParams", "JointTracker", "PairResult",
    "angular_acceleration", "compiled", "fit_axes", "fit_levers", "joint_quat", "new_state", "pair_result",
    "search_heading", "track_pair", "unit_free",
]
