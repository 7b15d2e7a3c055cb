"""The hinge's axes from the gyros alone (agof_viz.joints.hinge) and what the tracker makes of them: the
relative heading where the motion tells it, nothing where it cannot."""

from __future__ import annotations

import math

import numpy as np

from agof_viz import quaternion as qt
from agof_viz.joints import track_pair
from agof_viz.joints.hinge import axis_heading, fit_hinge, resolve_signs
from agof_viz.rigs import ideal, random_rig, simulate

TURNING = 10  # a 1-DoF rig whose base turns about axes off the hinge (a robot's distal link)
YAWING = 4  # a vertical hinge whose base turns only about the vertical


def _rows(rec, until: float = 60.0, rate: float = 12.5):
    step = max(1, round(1.0 / (rate * float(np.median(np.diff(rec.t))))))
    return np.flatnonzero(rec.t < until)[::step]


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(min(1.0, abs(float(a @ b)))))


def test_the_gyros_alone_give_both_axes_and_the_relative_heading():
    rec = simulate(ideal(random_rig(TURNING, "1d")))
    i = _rows(rec)
    fit = fit_hinge(rec.t[i], rec.gyr1[i], rec.gyr2[i])
    assert fit is not None
    j1, j2, sigma, _ = fit
    assert _angle(j1, rec.axis1) < 0.5 and _angle(j2, rec.axis2) < 0.5
    assert float(sigma.max()) < math.radians(0.5)
    signs = resolve_signs(j1, j2, rec.q1[i], rec.q2[i])
    assert signs is not None
    signed, known, vertical = signs
    assert known and vertical < 0.01
    # the true orientations share one earth frame: the axis puts no heading between them
    e1 = qt.rotate(rec.q1[i], np.tile(j1, (i.size, 1)))
    e2 = qt.rotate(rec.q2[i], np.tile(signed, (i.size, 1)))
    headings = [axis_heading(a, b) for a, b in zip(e1, e2, strict=True)]
    finite = np.isfinite(headings)
    assert finite.mean() > 0.5
    assert np.max(np.abs(np.degrees(np.asarray(headings)[finite]))) < 1.0
    # a heading between the two earth frames shows as that heading
    turn = qt.from_rotvec([0.0, 0.0, math.radians(70.0)])
    turned = qt.rotate(qt.multiply(np.tile(turn, (i.size, 1)), rec.q2[i]), np.tile(signed, (i.size, 1)))
    h = np.degrees([axis_heading(a, b) for a, b in zip(e1, turned, strict=True)])
    assert np.nanmax(np.abs(h[finite] + 70.0)) < 1.0


def test_segments_that_turn_as_one_fit_no_hinge():
    rec = simulate(ideal(random_rig(TURNING, "1d")))
    i = _rows(rec)
    rel = qt.from_rotvec([0.3, -1.0, 0.5])
    w2 = qt.rotate_inverse(np.tile(rel, (i.size, 1)), rec.gyr1[i])  # sensor 2 rigidly on segment 1
    assert fit_hinge(rec.t[i], rec.gyr1[i], w2) is None


def test_a_base_turning_only_about_the_vertical_fits_no_axes_and_claims_no_heading():
    """The rig turned about the vertical through the base's pivot reads the same: the axes (and the
    heading) are ambiguous, and the tracker must not claim one."""
    rig = random_rig(YAWING, "1d")
    m = dict(rig.motion)
    assert rig.hinge_class == "vertical" and "tilt_x" not in m and np.ptp(m["yaw"][1]) > 0.1
    rec = simulate(rig)
    assert not rec.informative.any()
    result = track_pair(rec.t, rec.gyr1, rec.acc1, None, rec.gyr2, rec.acc2, None, joint="1d")
    assert not result.converged.any()
    assert float(np.min(result.heading_sigma)) > math.radians(3.0)


def test_the_tracker_on_a_turning_hinge_converges_and_its_claims_hold():
    rec = simulate(random_rig(TURNING, "1d"))
    result = track_pair(rec.t, rec.gyr1, rec.acc1, None, rec.gyr2, rec.acc2, None, joint="1d")
    rel_true = qt.multiply(qt.conjugate(rec.q1), rec.q2)
    rel_est = qt.multiply(qt.conjugate(result.quat1), result.quat2)
    err = np.degrees(qt.angle_between(rel_true, rel_est))
    flagged = result.converged
    assert flagged.mean() > 0.4
    assert float(np.max(err[flagged])) < 5.0
    assert np.mean(err[flagged] <= 3.0 * np.degrees(result.heading_sigma[flagged])) > 0.95
