"""Two sensors joined by a joint (agof_viz.joints): the heading between them from the joint centre's
acceleration, on synthetic segments with ground truth."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from agof_viz import quaternion as qt
from agof_viz.filters.agof import agof_batch
from agof_viz.joints import fit_levers, track_pair
from agof_viz.synthetic import marg_from_motion

RATE = 100.0
LEVER1 = np.array([0.15, 0.01, -0.02])  # sensor → joint centre, each sensor's frame (m)
LEVER2 = np.array([-0.12, 0.0, 0.02])


def pair(seconds: float = 60.0, seed: int = 0, moving: bool = True, heading2: float = 70.0):
    """Segment 1 swinging about the joint in 3D, segment 2 turning about it in 3D on top (a ball joint), the
    joint centre carried around (as the shoulder carries the elbow: a fixed centre would tell nothing);
    sensor 2 starts ``heading2`` degrees of heading away from sensor 1."""
    t = np.arange(0.0, seconds, 1.0 / RATE)
    on = np.clip((t - 2.0) / 2.0, 0.0, 1.0) if moving else np.zeros_like(t)
    s1 = qt.from_euler_zyx(on * 0.8 * np.sin(2 * np.pi * t / 6.0), on * 0.5 * np.sin(2 * np.pi * t / 3.1),
                           on * 0.4 * np.sin(2 * np.pi * t / 4.3))
    joint = qt.from_euler_zyx(math.radians(heading2) + on * 0.6 * np.sin(2 * np.pi * t / 2.3),
                              on * 0.7 * np.sin(2 * np.pi * t / 1.7 + 1.0),
                              on * 0.5 * np.sin(2 * np.pi * t / 2.9))
    q1, q2 = s1, qt.multiply(s1, joint)
    rng = np.random.default_rng(seed)
    centre = on[:, None] * np.column_stack([0.10 * np.sin(2 * np.pi * 0.7 * t),
                                            0.08 * np.sin(2 * np.pi * 0.5 * t + 1),
                                            0.05 * np.sin(2 * np.pi * 0.9 * t)])
    out = []
    for q, lever in ((q1, LEVER1), (q2, LEVER2)):
        pos = centre - qt.rotate(q, np.tile(lever, (t.size, 1)))  # the sensor: the centre less its lever
        lin = np.gradient(np.gradient(pos, t, axis=0), t, axis=0)
        out.append(marg_from_motion(t, q, rng=rng, lin_acc=lin, gyr_noise=0.003, acc_noise=0.03))
    return t, q1, q2, out


def relative_error_deg(q1, q2, t1, t2) -> np.ndarray:
    return np.degrees(qt.angle_between(qt.multiply(qt.conjugate(q1), q2), qt.multiply(qt.conjugate(t1), t2)))


def test_the_lever_arms_come_from_the_motion_alone():
    t, _, _, ((g1, a1, _), (g2, a2, _)) = pair(30.0)
    from agof_viz.joints.levers import _gamma, angular_acceleration

    k1, k2 = _gamma(g1, angular_acceleration(t, g1)), _gamma(g2, angular_acceleration(t, g2))
    fit = fit_levers(a1[300::4], k1[300::4], a2[300::4], k2[300::4])
    assert fit is not None
    x = fit.levers
    assert np.linalg.norm(x[:3] - LEVER1) < 0.02 and np.linalg.norm(x[3:] - LEVER2) < 0.02, x
    assert abs(fit.scale - 1.0) < 0.005


def test_the_lever_arms_stand_when_the_two_accelerometers_scale_differently():
    """A board reading 4 % high (9.4–9.5 m/s² at rest is common) once bent the lever arms tens of
    centimetres to explain the norms' difference; the fit now finds the scale between the two sensors."""
    t, _, _, ((g1, a1, _), (g2, a2, _)) = pair(30.0)
    from agof_viz.joints.levers import _gamma, angular_acceleration

    k1, k2 = _gamma(g1, angular_acceleration(t, g1)), _gamma(g2, angular_acceleration(t, g2))
    fit = fit_levers(a1[300::4], k1[300::4], 1.04 * a2[300::4], k2[300::4])
    assert fit is not None
    x = fit.levers
    assert np.linalg.norm(x[:3] - LEVER1) < 0.02 and np.linalg.norm(x[3:] - LEVER2) < 0.02, x
    assert abs(fit.scale * 1.04 - 1.0) < 0.005, fit.scale


@pytest.mark.parametrize("joint", ["1d", "2d", "3d"])
def test_the_joint_carries_the_heading_between_the_sensors_without_a_magnetometer(joint):
    """6D: each filter's heading is its own (sensor 2 starts 70° away); after the first seconds of motion
    the relative orientation is right to a few degrees from the joint centre alone, whichever joint is
    assumed. The motion is a ball joint's: tracked as one, the lock is confirmed; tracked as a hinge or an
    elbow, the lock rests on the centre alone until the first axis fit finds that no such joint explains
    the rows, and from then on it is never called converged."""
    t, q1, q2, ((g1, a1, _), (g2, a2, _)) = pair()
    r = track_pair(t, g1, a1, None, g2, a2, None, joint=joint)
    err = relative_error_deg(r.quat1, r.quat2, q1, q2)
    assert np.median(err[t < 3.0]) > 20.0  # the two headings start far apart
    late = t > 20.0
    assert np.sqrt(np.mean(err[late] ** 2)) < 3.0 and np.all(np.isfinite(r.lever1[late]))
    if joint == "3d":
        assert r.converged[late].all()
    else:  # a lock on the centre alone may be confirmed until the first axis fit refutes the joint
        refuted = t > 21.0  # the first fit on the relative filter's own rows (100 of them, from 10 s): 20 s
        assert not r.converged[refuted].any() and np.isnan(r.axis1[refuted]).all()
        assert np.all(err[r.converged] < 5.0)


def test_a_still_pair_learns_nothing_and_says_so():
    t, _, _, ((g1, a1, _), (g2, a2, _)) = pair(20.0, moving=False)
    r = track_pair(t, g1, a1, None, g2, a2, None)
    assert not r.converged.any()
    assert np.abs(r.heading_offset).max() < 1e-9 and np.all(r.heading_sigma > math.radians(90.0))
    assert np.all(np.isfinite(r.quat2))


def test_a_correct_heading_is_not_moved():
    """9D with a clean field: both headings are right from the start, and once the joint alone has
    confirmed its lock it keeps them so (it costs under two degrees on this already-right pair: the joint's
    own noise, no more than the same run without the magnetometers). Before, the joint searches as in 6D
    (the norths are not trusted yet) and says so."""
    t, q1, q2, ((g1, a1, m1), (g2, a2, m2)) = pair(heading2=70.0)
    r = track_pair(t, g1, a1, m1, g2, a2, m2, joint="3d")
    own = agof_batch(t, g2, a2, m2).quat  # sensor 2's own filter, already right
    assert r.converged[t > 20.0].all()
    assert np.degrees(np.abs(r.heading_offset[r.converged])).max() < 4.0  # what the joint changes in it
    valid = r.converged & (t > 5.0)
    joint = np.sqrt(np.mean(relative_error_deg(r.quat1, r.quat2, q1, q2)[valid] ** 2))
    alone = np.sqrt(np.mean(relative_error_deg(r.quat1, own, q1, q2)[valid] ** 2))
    r6 = track_pair(t, g1, a1, None, g2, a2, None, joint="3d")
    valid6 = r6.converged & (t > 5.0)
    six = np.sqrt(np.mean(relative_error_deg(r6.quat1, r6.quat2, q1, q2)[valid6] ** 2))
    assert joint < 2.0 and joint <= 1.1 * six, (joint, six, alone)


def test_bad_samples_leave_the_estimate_finite():
    t, q1, q2, ((g1, a1, _), (g2, a2, _)) = pair(40.0)
    a2 = a2.copy()
    g1 = g1.copy()
    a2[1000:1100] = np.nan  # an accelerometer that drops out
    g1[2000:2010] = np.nan  # and a gyro
    r = track_pair(t, g1, a1, None, g2, a2, None, joint="3d")
    # while a gyro is missing the uncertainty grows (GAP_RATE): flagged within three samples …
    assert r.converged[1999] and not r.converged[2003:2010].any()
    assert np.abs(np.diff(r.quat2[1999:2010], axis=0)).max() < 1e-9  # … and the estimate stays put
    assert np.all(np.isfinite(r.quat1)) and np.all(np.isfinite(r.quat2))
    assert np.all(np.isfinite(r.heading_offset))
    err = relative_error_deg(r.quat1, r.quat2, q1, q2)
    assert np.sqrt(np.mean(err[t > 25.0] ** 2)) < 3.0


def test_an_unknown_joint_is_refused():
    t, _, _, ((g1, a1, _), (g2, a2, _)) = pair(5.0)
    with pytest.raises(ValueError, match="joint"):
        track_pair(t, g1, a1, None, g2, a2, None, joint="4d")  # type: ignore[arg-type]


def test_a_hinge_gives_its_axis_and_the_heading():
    """A hinge about sensor 1's y axis (and sensor 2's): the fitted axis is that one, and the heading
    between the sensors is recovered."""
    t = np.arange(0.0, 60.0, 1.0 / RATE)
    on = np.clip((t - 2.0) / 2.0, 0.0, 1.0)
    s1 = qt.from_euler_zyx(on * 0.8 * np.sin(2 * np.pi * t / 6.0), on * 0.5 * np.sin(2 * np.pi * t / 3.1),
                           on * 0.4 * np.sin(2 * np.pi * t / 4.3))
    hinge = qt.from_rotvec(np.outer(0.3 + on * 0.9 * (1 + np.sin(2 * np.pi * t / 2.1)), [0.0, 1.0, 0.0]))
    q1, q2 = s1, qt.multiply(s1, hinge)
    rng = np.random.default_rng(4)
    centre = on[:, None] * np.column_stack([0.10 * np.sin(2 * np.pi * 0.7 * t),
                                            0.08 * np.sin(2 * np.pi * 0.5 * t + 1), np.zeros_like(t)])
    data = []
    for q, lever in ((q1, LEVER1), (q2, LEVER2)):
        pos = centre - qt.rotate(q, np.tile(lever, (t.size, 1)))
        lin = np.gradient(np.gradient(pos, t, axis=0), t, axis=0)
        data.append(marg_from_motion(t, q, rng=rng, lin_acc=lin, gyr_noise=0.003, acc_noise=0.03))
    (g1, a1, _), (g2, a2, _) = data
    r = track_pair(t, g1, a1, None, g2, a2, None, joint="1d")
    late = t > 30.0
    assert np.all(np.isfinite(r.axis1[late]))
    assert np.degrees(np.arccos(np.abs(r.axis1[-1] @ [0.0, 1.0, 0.0]))) < 5.0
    assert np.sqrt(np.mean(relative_error_deg(r.quat1, r.quat2, q1, q2)[late] ** 2)) < 3.0


def test_the_tracker_fed_in_chunks_equals_the_batch():
    """Live equals batch: the tracker gives the same answer whether it gets the recording at once or in
    the uneven chunks a serial port delivers (fits fall on the same samples)."""
    from agof_viz.joints import JointTracker

    t, _, _, ((g1, a1, _), (g2, a2, _)) = pair(30.0)
    r1, r2 = agof_batch(t, g1, a1, None), agof_batch(t, g2, a2, None)
    inputs = (t, g1 - r1.bias, a1, r1.quat, g2 - r2.bias, a2, r2.quat)
    whole = JointTracker("2d").update(*inputs)
    live = JointTracker("2d")
    cuts = np.cumsum(np.random.default_rng(2).integers(1, 40, size=t.size))
    cuts = np.concatenate([[0], cuts[cuts < t.size], [t.size]])
    parts = [live.update(*(x[a:b] for x in inputs)) for a, b in itertools.pairwise(cuts)]
    for k in range(4):
        np.testing.assert_allclose(np.concatenate([p[k] for p in parts]), whole[k], atol=1e-12, rtol=0)
    assert np.isfinite(live.lever).all()
    stepped = JointTracker("2d")  # the pipeline's path: one forearm sample at a time
    steps = [stepped.step(*(x[i] for x in inputs)) for i in range(t.size)]
    np.testing.assert_allclose(np.array([turn for turn, _ in steps]), whole[0], atol=1e-12, rtol=0)
    np.testing.assert_allclose(np.array([var for _, var in steps]), whole[1], atol=1e-12, rtol=0)


def test_the_forearm_axis_hint_tells_flexion_from_pronation():
    """The simulator's script flexes the elbow at one pronation and turns the forearm at one flexion, so the
    relative rate alone fits the swapped pair of axes as well; the forearm's long axis (from the N-pose)
    picks the true pair: flexion about the humerus's Z, pronation about the forearm's Y."""
    from agof_viz.joints import fit_axes
    from agof_viz.sources.simulator import Simulator

    rec = Simulator(seed=1).generate(120.0)
    rel = qt.multiply(qt.conjugate(rec.sensor_quat[0]), rec.sensor_quat[1])
    flexion = qt.rotate(qt.conjugate(rec.mounting[0]), [0.0, 0.0, 1.0])  # humerus Z, upper-arm sensor frame
    long_axis = qt.rotate(qt.conjugate(rec.mounting[1]), [0.0, 1.0, 0.0])  # forearm Y, forearm sensor frame
    still = rec.t < 1.0  # the N-pose: the forearm hangs, its long axis vertical
    hint = qt.rotate_inverse(qt.mean(rec.sensor_quat[1][still]), [0.0, 0.0, 1.0])
    assert abs(float(hint @ long_axis)) > 0.99
    for lo in (0.0, 60.0):  # two loops of the script: without the hint the second fits the swapped pair
        rows = np.flatnonzero((rec.t >= lo) & (rec.t < lo + 60.0))[::8]
        fit = fit_axes(rel[rows], rec.gyr[0][rows], rec.gyr[1][rows], 2, hint2=hint)
        assert fit is not None
        a1, a2, c, _ = fit
        assert abs(float(a1 @ flexion)) > 0.99 and abs(float(a2 @ long_axis)) > 0.99, (lo, a1, a2)
        assert abs(c) < 0.05  # the script's carrying angle is 0: the axes are perpendicular


def test_a_rigid_swing_gives_the_heading_before_any_lever_arm():
    """The joint held still while segment 1 swings: both gyros see one rotation, so the heading between the
    sensors is known within a second and a half of motion (no lever arm is fitted by then)."""
    t = np.arange(0.0, 8.0, 1.0 / RATE)
    on = np.clip((t - 2.0) / 0.5, 0.0, 1.0)
    q1 = qt.from_euler_zyx(on * 0.8 * np.sin(2 * np.pi * t / 3.0), on * 0.6 * np.sin(2 * np.pi * t / 2.1),
                           on * 0.4 * np.sin(2 * np.pi * t / 2.7))
    q2 = qt.multiply(q1, qt.from_euler_zyx(math.radians(110.0), 0.3, -0.2))  # a bent joint, held
    rng = np.random.default_rng(3)
    (g1, a1, _), (g2, a2, _) = (marg_from_motion(t, q, rng=rng, gyr_noise=0.003, acc_noise=0.03)
                                for q in (q1, q2))
    r = track_pair(t, g1, a1, None, g2, a2, None, joint="3d")
    err = relative_error_deg(r.quat1, r.quat2, q1, q2)
    soon = (t > 3.5) & (t < 4.0)
    assert np.median(err[t < 2.0]) > 60.0
    assert np.isnan(r.lever1[soon]).all()
    assert err[soon].max() < 2.0, err[soon].max()
    # confirmed once confirm_evidence (2 s) of such motion has ruled out every other heading (the swing
    # ramps up over 2–2.5 s: about 4.8 s)
    confirmed = (t > 4.9) & (t < 5.3)
    assert np.isnan(r.lever1[confirmed]).all() and r.converged[confirmed].all()
    assert not r.converged[t < 3.5].any()


def test_one_wild_heading_measurement_does_not_decide():
    """The acquisition's grid: a first sample far off (another motion's, read as rigid) and sure of itself,
    then thirty that agree: the thirty win, where a Kalman filter would settle halfway."""
    from agof_viz.joints import JointParams
    from agof_viz.joints.grid import _grid_measure, _grid_summary
    from agof_viz.joints.kernel import S_DELTA, new_state

    s, p = new_state(), JointParams().pack()
    _grid_measure(s, p, 2.0, math.radians(1.0) ** 2, 1.0)
    _grid_summary(s, p)
    assert abs(s[S_DELTA] - 2.0) < 0.02
    for _ in range(30):
        _grid_measure(s, p, 0.3, math.radians(5.0) ** 2, 1.0)
        _grid_summary(s, p)
    assert abs(math.degrees(s[S_DELTA] - 0.3)) < 2.0, math.degrees(s[S_DELTA])


def test_with_magnetometers_in_a_field_that_differs_between_the_sensors_the_joint_carries_the_heading():
    """A magnet near the forearm (the simulator's dipole: the field differs between the sensors and with
    the arm's pose), magnetometers in arbitrary units (×1000): track_pair with them beats both sensors'
    own 9D filters with their headings aligned to the truth at 5 s (an oracle it does not get): the norths
    disagree with the joint there, and it trusts them the less."""
    from agof_viz.bench.dfjimu import heading_aligned
    from agof_viz.filters.agof import AgofParams
    from agof_viz.joints import unit_free
    from agof_viz.sources.simulator import Simulator

    rec = Simulator(seed=1, magnet=200.0, magnet_distance=0.15).generate(60.0)
    t, (t1, t2), mag = rec.t, rec.sensor_quat, rec.mag * 1000.0
    late = t > 5.0
    r9 = track_pair(t, rec.gyr[0], rec.acc[0], mag[0], rec.gyr[1], rec.acc[1], mag[1])
    r6 = track_pair(t, rec.gyr[0], rec.acc[0], None, rec.gyr[1], rec.acc[1], None)
    i0 = int(np.searchsorted(t, 5.0))
    params = unit_free(AgofParams())  # the own filters test the field as track_pair's do
    own = [heading_aligned(agof_batch(t, rec.gyr[k], rec.acc[k], mag[k], params).quat, rec.sensor_quat[k], i0)
           for k in (0, 1)]

    def rmse(q1, q2):
        return float(np.sqrt(np.mean(relative_error_deg(q1, q2, t1, t2)[late] ** 2)))

    joint, alone, six = rmse(r9.quat1, r9.quat2), rmse(*own), rmse(r6.quat1, r6.quat2)
    assert joint < 0.6 * alone and joint < 2.0, (joint, alone, six)


@pytest.mark.parametrize("dof", [1, 2])
@pytest.mark.parametrize("rate", [False, True])
def test_the_joint_constraints_jacobian_is_their_residuals_derivative(dof, rate):
    """The kernel's analytic derivative of a hinge's / an elbow's constraint residuals by a small turn of
    the relative orientation (rel ← exp(δθ) ⊗ rel) is what central differences of the residuals give."""
    from agof_viz.joints.kernel import _axis_jacobian, _axis_residual
    from agof_viz.joints.linalg import _qexp, _qmul

    rng = np.random.default_rng(7)
    for _ in range(50):
        rel = rng.normal(size=4)
        rel /= np.linalg.norm(rel)
        w1, w2 = rng.normal(size=3), rng.normal(size=3)
        a1, a2 = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 3)))
        e0, h = _axis_jacobian(rel, w1, w2, a1, a2, 0.1, dof, rate)
        assert np.allclose(e0, _axis_residual(rel, w1, w2, a1, a2, 0.1, dof, rate))
        numeric = np.empty((3, 3))
        for k in range(3):
            d = np.zeros(3)
            d[k] = 1e-6
            plus = _axis_residual(_qmul(_qexp(d), rel), w1, w2, a1, a2, 0.1, dof, rate)
            minus = _axis_residual(_qmul(_qexp(-d), rel), w1, w2, a1, a2, 0.1, dof, rate)
            numeric[:, k] = (plus - minus) / 2e-6
        assert np.allclose(h, numeric, atol=1e-7), (h, numeric)


def test_a_converged_lock_whose_axes_are_dropped_is_no_longer_converged():
    """A converged hinge or elbow lock stays so only while its axes are fitted: when a refit finds that the
    window's rows fit no joint (or two pairs of axes alike) and drops them, the lock is unconfirmed."""
    from agof_viz.joints import JointParams
    from agof_viz.joints.grid import _grid_measure, _grid_summary
    from agof_viz.joints.kernel import (
        CONVERGED,
        S_EVIDENCE,
        S_NIS,
        S_NIS_TIME,
        S_P,
        S_REFUTED,
        S_REL,
        S_STARTED,
        S_STATUS,
        TRACKING,
        _check_lock,
        new_state,
    )

    p = JointParams().pack()
    q, vert = np.array([1.0, 0.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])

    def converged_lock() -> np.ndarray:
        s = new_state()
        for _ in range(50):  # the grid sure of δ = 0, the lock's heading
            _grid_measure(s, p, 0.0, math.radians(2.0) ** 2, 1.0)
        _grid_summary(s, p)
        s[S_REL:S_REL + 4] = q
        s[S_P:S_P + 9] = (np.eye(3) * math.radians(0.5) ** 2).ravel()
        s[S_STARTED], s[S_STATUS], s[S_NIS], s[S_NIS_TIME], s[S_EVIDENCE] = 1.0, CONVERGED, 0.5, 60.0, 60.0
        return s

    kept, dropped = converged_lock(), converged_lock()
    dropped[S_REFUTED] = 1.0  # a refit found the rows fit no such joint
    _check_lock(kept, p, q, q, vert)
    _check_lock(dropped, p, q, q, vert)
    assert kept[S_STATUS] == CONVERGED and dropped[S_STATUS] == TRACKING
