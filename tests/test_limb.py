"""The limb model: closed-form angle cases, both shoulder sequences, mirroring, calibration, accuracy."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from agof_viz import quaternion as qt
from agof_viz.limb import (
    CalibrationError,
    UpperLimb,
    body_frame,
    forearm_from_angles,
    humerus_from_angles,
)
from agof_viz.sources.simulator import Simulator

RNG = np.random.default_rng(11)


def mounted_limb(side: str = "right", facing: float = 30.0):
    """A limb calibrated in the N-pose with arbitrary sensor mountings; returns (limb, mountings, body)."""
    mounts = qt.normalize(RNG.normal(size=(2, 4)))
    body = body_frame(facing)
    limb = UpperLimb(side)  # type: ignore[arg-type]
    # in the anatomical N-pose both segments equal the body frame
    limb.calibrate_static(qt.multiply(body, mounts[0]), qt.multiply(body, mounts[1]), facing=facing)
    return limb, mounts, body


def sensors_for(body, mounts, shoulder, elbow):
    hum = humerus_from_angles(body, *shoulder)
    fore = forearm_from_angles(hum, *elbow)
    return qt.multiply(hum, mounts[0]), qt.multiply(fore, mounts[1])


def test_elbow_flexion_with_pronation_decomposes():
    limb, mounts, body = mounted_limb()
    q_u, q_f = sensors_for(body, mounts, (0.0, 0.0, 0.0), (90.0, 0.0, 60.0))
    a = limb.pose(q_u, q_f).angles
    assert (a["elbow_flexion"][0], a["elbow_carrying"][0], a["elbow_pronation"][0]) == pytest.approx(
        (90.0, 0.0, 60.0), abs=1e-9)
    assert a["elbow_pronation_thumb_up"][0] == pytest.approx(-30.0, abs=1e-9)


@pytest.mark.parametrize("theta", [30.0, 60.0, 90.0, 120.0])
def test_pure_forward_flexion_in_both_sequences(theta):
    limb, mounts, body = mounted_limb()
    # forward flexion: the humerus turns about the body's lateral axis Z
    hum = qt.multiply(body, qt.from_rotvec([0.0, 0.0, math.radians(theta)]))
    p = limb.pose(qt.multiply(hum, mounts[0]), qt.multiply(hum, mounts[1]))
    a = {k: v[0] for k, v in p.angles.items()}
    assert (a["shoulder_plane"], a["shoulder_elevation"], a["shoulder_axial"]) == pytest.approx(
        (90.0, -theta, -90.0), abs=1e-7)  # the ISB axial artefact of pure flexion
    if theta < 90.0 - 15.0:  # X-Z′-Y″ locks at 90° of flexion (and its middle angle stays within ±90°)
        assert (a["shoulder_xzy_x"], a["shoulder_xzy_z"], a["shoulder_xzy_y"]) == pytest.approx(
            (0.0, theta, 0.0), abs=1e-7)
    elif theta == 90.0:
        assert p.unreliable["shoulder_xzy_x"][0]
    assert a["shoulder_flexion"] == pytest.approx(theta, abs=1e-7)
    assert not p.unreliable["shoulder_flexion"][0]
    assert a["elbow_flexion"] == pytest.approx(0.0, abs=1e-7)
    # the elbow is in front of the shoulder
    forward = qt.rotate(body, [1.0, 0.0, 0.0])
    expected = limb.upper_arm_length * math.sin(math.radians(theta))
    assert p.positions["elbow"][0] @ forward == pytest.approx(expected)


@pytest.mark.parametrize("theta", [30.0, 60.0, 80.0])
def test_pure_abduction_in_both_sequences(theta):
    limb, mounts, body = mounted_limb()
    hum = qt.multiply(body, qt.from_rotvec([math.radians(-theta), 0.0, 0.0]))
    p = limb.pose(qt.multiply(hum, mounts[0]), qt.multiply(hum, mounts[1]))
    a = {k: v[0] for k, v in p.angles.items()}
    assert (a["shoulder_plane"], a["shoulder_elevation"], a["shoulder_axial"]) == pytest.approx(
        (0.0, -theta, 0.0), abs=1e-7)
    assert (a["shoulder_xzy_x"], a["shoulder_xzy_z"], a["shoulder_xzy_y"]) == pytest.approx(
        (-theta, 0.0, 0.0), abs=1e-7)
    assert a["shoulder_abduction"] == pytest.approx(theta, abs=1e-7)
    right = qt.rotate(body, [0.0, 0.0, 1.0])
    assert p.positions["elbow"][0] @ right > 0  # a right arm abducts to the right


def test_arm_at_side_is_flagged_near_gimbal_lock():
    limb, mounts, body = mounted_limb()
    p = limb.pose(*sensors_for(body, mounts, (40.0, -5.0, 10.0), (30.0, 0.0, 0.0)))
    assert p.unreliable["shoulder_plane"][0] and p.unreliable["shoulder_axial"][0]
    p = limb.pose(*sensors_for(body, mounts, (40.0, -50.0, 10.0), (30.0, 0.0, 0.0)))
    assert not p.unreliable["shoulder_plane"][0]
    assert p.angles["shoulder_plane"][0] == pytest.approx(40.0, abs=1e-7)


def test_left_and_right_arms_mirror():
    """A left arm moving as the mirror image of a right arm reads the same angles."""
    facing = -70.0
    right, m_r, body = mounted_limb("right", facing)
    left, m_l, _ = mounted_limb("left", facing)
    n = 200
    sh = (RNG.uniform(-90, 180, n), RNG.uniform(-150, -20, n), RNG.uniform(-80, 80, n))
    el = (RNG.uniform(0, 140, n), RNG.uniform(-10, 10, n), RNG.uniform(-80, 80, n))
    ident = np.array([1.0, 0, 0, 0])
    rel_h = humerus_from_angles(ident, *sh)
    rel_f = forearm_from_angles(ident, *el)

    def mirror(q):
        m = np.diag([1.0, 1.0, -1.0])
        return qt.from_matrix(m @ qt.to_matrix(q) @ m)

    hum_r = qt.multiply(body, rel_h)
    fore_r = qt.multiply(hum_r, rel_f)
    hum_l = qt.multiply(body, mirror(rel_h))
    fore_l = qt.multiply(hum_l, mirror(rel_f))
    pr = right.pose(qt.multiply(hum_r, m_r[0]), qt.multiply(fore_r, m_r[1]))
    pl = left.pose(qt.multiply(hum_l, m_l[0]), qt.multiply(fore_l, m_l[1]))
    for name in pr.angles:
        d = (pr.angles[name] - pl.angles[name] + 180) % 360 - 180
        assert np.max(np.abs(d)) < 1e-6, name
    # and the left elbow is on the left when abducted
    left_side = -qt.rotate(body, [0.0, 0.0, 1.0])
    ab = qt.multiply(body, mirror(humerus_from_angles(ident, 0.0, -80.0, 0.0)))
    p = left.pose(qt.multiply(ab, m_l[0]), qt.multiply(ab, m_l[1]))
    assert p.positions["elbow"][0] @ left_side > 0.9 * left.upper_arm_length


def test_t_pose_calibration():
    facing = 120.0
    mounts = qt.normalize(RNG.normal(size=(2, 4)))
    body = body_frame(facing)
    q_u, q_f = sensors_for(body, mounts, (0.0, -90.0, 0.0), (0.0, 0.0, 90.0))  # arms out, palms down
    limb = UpperLimb()
    limb.calibrate_static(q_u, q_f, facing=facing, pose="t_pose", palm="down")
    p = limb.pose(*sensors_for(body, mounts, (70.0, -40.0, 20.0), (100.0, 5.0, -30.0)))
    a = {k: v[0] for k, v in p.angles.items()}
    assert (a["shoulder_plane"], a["shoulder_elevation"], a["shoulder_axial"]) == pytest.approx(
        (70.0, -40.0, 20.0), abs=1e-7)
    assert (a["elbow_flexion"], a["elbow_carrying"], a["elbow_pronation"]) == pytest.approx(
        (100.0, 5.0, -30.0), abs=1e-7)


def test_moving_during_calibration_is_refused():
    limb = UpperLimb()
    still = RNG.normal(0, 0.002, (200, 3))
    moving = still.copy()
    moving[100:120] += [0.0, 1.0, 0.0]
    q = np.tile([1.0, 0, 0, 0], (200, 1))
    with pytest.raises(CalibrationError, match="moved"):
        limb.calibrate_static(q, q, facing=0.0, gyr=(still, moving))
    limb.calibrate_static(q, q, facing=0.0, gyr=(still, still))
    assert limb.calibration is not None


def test_functional_step_fixes_a_pronation_offset_of_the_pose():
    """The subject's palm was 12° off "forward" in the N-pose: a static calibration carries it into every
    pronation reading; elbow flexion and pronation repetitions recover the axes from the gyros."""
    sim = Simulator(noise=False, disturbances=False)
    rec = sim.generate(40.0)
    limb = UpperLimb(upper_arm_length=rec.lengths["upper_arm"], forearm_length=rec.lengths["forearm"])
    w = rec.t < 3.0
    cal = limb.calibrate_static(rec.sensor_quat[0][w], rec.sensor_quat[1][w], facing=sim.config.heading)
    skew = qt.from_rotvec([0.0, math.radians(12.0), 0.0])  # about the forearm long axis
    limb.calibration = type(cal)(cal.body, cal.humerus_offset, qt.multiply(cal.forearm_offset, skew))
    before = limb.pose(rec.sensor_quat[0], rec.sensor_quat[1]).angles["elbow_pronation"] - rec.angles[
        "elbow_pronation"]
    flexion = (rec.t >= 20.0) & (rec.t < 25.0)
    pronation = (rec.t >= 27.5) & (rec.t < 35.5)
    limb.refine_functional(rec.sensor_quat[0], rec.sensor_quat[1], rec.gyr[0], rec.gyr[1], flexion, pronation)
    after = limb.pose(rec.sensor_quat[0], rec.sensor_quat[1])
    err = after.angles["elbow_pronation"] - rec.angles["elbow_pronation"]
    assert np.median(np.abs(before)) > 10.0
    assert np.max(np.abs(err)) < 0.5
    assert np.max(np.abs(after.angles["elbow_flexion"] - rec.angles["elbow_flexion"])) < 0.5


def test_the_elbows_axes_fix_a_facing_error_of_the_pose_and_a_swapped_pair_is_refused():
    """The N-pose taken facing 15° off the bearing given: a static calibration turns the flexion axis with
    it; the elbow's true axes (as the joint tracker fits them, in the sensors' frames) put it back. The
    swapped pair (the flexion axis along the forearm) is refused, and the calibration stays."""
    sim = Simulator(noise=False, disturbances=False)
    rec = sim.generate(40.0)
    limb = UpperLimb(upper_arm_length=rec.lengths["upper_arm"], forearm_length=rec.lengths["forearm"])
    w = rec.t < 3.0
    q_u, q_f = qt.mean(rec.sensor_quat[0][w]), qt.mean(rec.sensor_quat[1][w])
    limb.calibrate_static(q_u, q_f, facing=sim.config.heading + 15.0)
    flexing = rec.t > 20.0
    before = limb.pose(rec.sensor_quat[0], rec.sensor_quat[1]).angles["elbow_carrying"][flexing]
    hum = qt.multiply(qt.conjugate(rec.sensor_quat[0][0]), rec.segment_quat[0][0])  # the truth's offsets
    fore = qt.multiply(qt.conjugate(rec.sensor_quat[1][0]), rec.segment_quat[1][0])
    j1, j2 = qt.rotate(hum, [0.0, 0.0, 1.0]), qt.rotate(fore, [0.0, 1.0, 0.0])
    static = limb.calibration
    with pytest.raises(CalibrationError, match="not this elbow's"):
        limb.refine_with_axes(j2, j1, q_u, q_f)
    assert limb.calibration is static
    limb.refine_with_axes(-j1, j2, q_u, q_f)  # a fitted axis's sign is arbitrary
    after = limb.pose(rec.sensor_quat[0], rec.sensor_quat[1]).angles
    assert np.max(np.abs(before)) > 10.0
    for name in ("elbow_flexion", "elbow_carrying", "elbow_pronation"):
        assert np.max(np.abs(after[name] - rec.angles[name])) < 0.5, name


def test_unclean_functional_movement_is_refused():
    limb, mounts, body = mounted_limb()
    n = 300
    q = np.tile(qt.multiply(body, mounts[0]), (n, 1))
    noise = RNG.normal(0, 1.0, (n, 3))  # no dominant axis
    with pytest.raises(CalibrationError, match="not clean"):
        limb.refine_functional(q, q, np.zeros((n, 3)), noise, np.ones(n, bool), np.ones(n, bool))


def test_lengths_from_height_and_hanging_arm_kinematics():
    limb = UpperLimb.from_height(1.80)
    assert (limb.upper_arm_length, limb.forearm_length, limb.hand_length) == pytest.approx(
        (0.186 * 1.8, 0.146 * 1.8, 0.108 * 1.8))
    with pytest.raises(ValueError):
        UpperLimb.from_height(180)  # centimetres by mistake
    limb.calibrate_static([1.0, 0, 0, 0], [1.0, 0, 0, 0], facing=0.0)
    p = limb.pose([1.0, 0, 0, 0], [1.0, 0, 0, 0])
    assert p.positions["wrist"][0] == pytest.approx([0.0, 0.0, -(0.186 + 0.146) * 1.8])


def test_limb_bench_meets_targets(tmp_path):
    """`python -m agof_viz.bench limb` on the default 60 s simulated session (seed 0)."""
    out = tmp_path / "limb.json"
    proc = subprocess.run([sys.executable, "-m", "agof_viz.bench", "limb", "--json", str(out)],
                          capture_output=True, text=True, check=True, timeout=300)
    res = json.loads(out.read_text())
    print(proc.stdout)
    assert res["elbow_flexion"] <= 2.0
    assert res["elbow_pronation"] <= 3.0
    assert res["shoulder_elevation"] <= 2.0
    assert res["wrist_position_cm"] <= 2.0
    assert set(res["paper"]) >= {"elbow_flexion", "wrist_position_cm"}


def test_limb_and_calibration_stand_on_the_floor_not_on_the_sources():
    """The layering core → quaternion → calibration/limb → sources: importing the limb (or calibration) in
    a fresh interpreter loads no source module, so the sources may import them without a loop."""
    code = ("import sys, agof_viz.limb, agof_viz.calibration; "
            "print(sorted(m for m in sys.modules if m.startswith('agof_viz.sources')))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"
