"""The OpenSim bundle (``--to opensense``, issue 23): its files without OpenSim (setup files, time range, base
IMU and heading, the model copy, ``--run`` without OpenSim), and with OpenSim itself: IMUPlacer and IMU IK
run as written on a 60 s simulated session, facing north and east, with the project's own arm model and
with a stand-in for Rajagopal's OpenSense model; the IK coordinates against ``limb.py`` and the truth."""

from __future__ import annotations

import dataclasses
import math
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from test_export import make_session

from agof_viz import offline
from agof_viz import quaternion as qt
from agof_viz.export import main, read_mot, read_sto
from agof_viz.export.opensense import BASE_IMU, IK_SETUP, NO_OPENSIM, PLACER_SETUP, README, rms
from agof_viz.export.osim_model import _body, _coordinate, _custom_joint, unlock_arm
from agof_viz.limb import UpperLimb

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def _bundle(session: Path, out: Path, *extra: str) -> Path:
    assert main([str(session), "--to", "opensense", "-o", str(out), *extra]) == 0
    return out


def _setup(path: Path) -> dict[str, str]:
    root = ET.parse(path).getroot()
    assert root.tag == "OpenSimDocument"
    (tool,) = list(root)
    return {child.tag: (child.text or "").strip() for child in tool}


# --- without OpenSim --------------------------------------------------------------------------------------


@pytest.mark.parametrize("facing", [0.0, 90.0])
def test_the_setup_files_name_the_data_time_range_base_imu_and_heading(tmp_path, facing):
    s = make_session(tmp_path, "arm", facing=facing)
    b = _bundle(s.path, tmp_path / "bundle")
    readme = " ".join((b / README).read_text(encoding="utf-8").split())
    # which rows to trust: the stretches without data, and (no magnetometer here) the 6D headings' drift
    assert "sent nothing for more than 0.5 s: none" in readme and "no magnetometer" in readme, readme
    placer, ik = _setup(b / PLACER_SETUP), _setup(b / IK_SETUP)
    _, t, quats = read_sto(b / ik["orientations_file"])
    _, tc, cal = read_sto(b / placer["orientation_file_for_calibration"])
    lo, hi = (float(v) for v in ik["time_range"].split())
    assert (lo, hi) == (t[0], t[-1]) and hi > 2.0  # the data's, not OpenSim's default upper limit (2 s)
    assert placer["base_imu_label"] == BASE_IMU == "torso_imu" and placer["base_heading_axis"] == "x"
    assert placer["sensor_to_opensim_rotations"] == ik["sensor_to_opensim_rotations"] == "0 0 0"
    assert tc.tolist() == t[:1].tolist() and np.array_equal(cal[BASE_IMU], IDENTITY[None])
    for name in ("humerus_r_imu", "radius_r_imu"):
        assert np.array_equal(cal[name], quats[name][:1])
    assert ik["model_file"] == placer["output_model_file"] and (b / placer["model_file"]).is_file()
    assert ik["results_directory"] == "." and ik["output_motion_file"].endswith(".mot")
    # the base IMU's heading axis in ground at the calibration row is the model's forward (+X): the
    # placer's heading correction is zero, as IMU IK (which has none) needs; the facing is in the ground
    assert np.allclose(qt.rotate(cal[BASE_IMU][0], [1.0, 0.0, 0.0]), [1.0, 0.0, 0.0])
    # the upper arm hangs along −Y in this ground at the calibration row, whatever the subject faced
    trial = offline.load(s.path)
    hum = qt.multiply(cal["humerus_r_imu"][0], trial.limb.calibration.humerus_offset)  # type: ignore[union-attr]
    assert qt.angle_between(hum, qt.multiply(qt.conjugate(s.body), s.pose.humerus[0])) < 1e-9
    text = (b / README).read_text(encoding="utf-8")
    assert PLACER_SETUP in text and IK_SETUP in text and "python -c" in text


def test_the_same_motion_facing_elsewhere_gives_the_same_bundle(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = _bundle(make_session(tmp_path / "a", "arm", facing=0.0).path, tmp_path / "a" / "out")
    b = _bundle(make_session(tmp_path / "b", "arm", facing=90.0).path, tmp_path / "b" / "out")
    _, ta, qa = read_sto(a / "arm.sto")
    _, tb, qb = read_sto(b / "arm.sto")
    assert np.array_equal(ta, tb)
    for k in qa:
        assert np.max(qt.angle_between(qa[k], qb[k])) < 1e-6  # acos near 1: ~1e-8 rad is exact
    da, db = ({k: math.degrees(float(c.findtext("default_value") or "nan"))
               for k, c in _coordinates(x / "arm.arm_r.osim").items()} for x in (a, b))
    for k in ("shoulder_elevation_r", "elbow_flex_r", "elbow_carrying_r", "pro_sup_r"):
        assert da[k] == pytest.approx(db[k], abs=1e-6)
    turn = da["shoulder_plane_r"] + da["shoulder_axial_r"] - db["shoulder_plane_r"] - db["shoulder_axial_r"]
    assert abs((turn + 180.0) % 360.0 - 180.0) < 1e-6  # at the gimbal lock only their sum is the pose


def test_a_left_arm_bundle_names_the_left_bodies(tmp_path):
    b = _bundle(make_session(tmp_path, "arm", side="left").path, tmp_path / "out")
    _, _, q = read_sto(b / "arm.sto")
    assert set(q) == {"humerus_l_imu", "radius_l_imu"}
    root = ET.parse(b / "arm.arm_l.osim").getroot()
    names = {c.get("name") for c in root.iter("Coordinate")}
    assert {"shoulder_elevation_l", "elbow_flex_l", "pro_sup_l"} <= names


def stand_in_model(side_bodies: tuple[str, ...] = ("_r", "_l")) -> str:
    """A small full-body-like model with the body and coordinate names of Rajagopal's OpenSense model
    (pelvis, torso, a leg whose patella a coupler constraint drives, both arms: humerus, ulna, radius; arm
    coordinates locked, pro_sup 0–90°)."""
    bodies = [_body("pelvis", 10.0, 0.0, 0.3), _body("torso", 25.0, 0.3, 0.5),
              _body("femur_r", 8.0, -0.2, 0.4), _body("tibia_r", 3.0, -0.2, 0.4),
              _body("patella_r", 0.1, 0.0, 0.0)]
    rest = [(None, (1.0, 0.0, 0.0)), (None, (0.0, 1.0, 0.0))]  # no further rotation
    joints = [_custom_joint("ground_pelvis", "ground_body", "pelvis", (0.0, 0.9, 0.0),
                            [("pelvis_tilt", (0.0, 0.0, 1.0)), ("pelvis_list", (1.0, 0.0, 0.0)),
                             ("pelvis_rotation", (0.0, 1.0, 0.0))],
                            [_coordinate(c, 0.0, -90.0, 90.0) for c in ("pelvis_tilt", "pelvis_list",
                                                                        "pelvis_rotation")]),
              _custom_joint("back", "pelvis", "torso", (0.0, 0.1, 0.0),
                            [("lumbar_extension", (0.0, 0.0, 1.0)), *rest],
                            [_coordinate("lumbar_extension", 0.0, -90.0, 90.0)]),
              _custom_joint("hip_r", "pelvis", "femur_r", (0.0, -0.07, 0.08),
                            [("hip_flexion_r", (0.0, 0.0, 1.0)), *rest],
                            [_coordinate("hip_flexion_r", 0.0, -30.0, 120.0)]),
              _custom_joint("walker_knee_r", "femur_r", "tibia_r", (0.0, -0.4, 0.0),
                            [("knee_angle_r", (0.0, 0.0, -1.0)), *rest],
                            [_coordinate("knee_angle_r", 0.0, 0.0, 120.0)]),
              _custom_joint("patellofemoral_r", "femur_r", "patella_r", (0.05, -0.4, 0.0),
                            [("knee_angle_r_beta", (0.0, 0.0, 1.0)), *rest],
                            [_coordinate("knee_angle_r_beta", 0.0, -120.0, 0.0)])]
    coupler = ('<ConstraintSet name="constraintset"><objects>'
               '<CoordinateCouplerConstraint name="patella_r"><coupled_coordinates_function>'
               "<LinearFunction><coefficients>-1 0</coefficients></LinearFunction>"
               "</coupled_coordinates_function><independent_coordinate_names>knee_angle_r"
               "</independent_coordinate_names><dependent_coordinate_name>knee_angle_r_beta"
               "</dependent_coordinate_name></CoordinateCouplerConstraint></objects><groups />"
               "</ConstraintSet>")
    for s in side_bodies:
        m = -1.0 if s == "_l" else 1.0
        bodies += [_body(f"humerus{s}", 2.0, -0.15, 0.3), _body(f"ulna{s}", 0.6, -0.12, 0.25),
                   _body(f"radius{s}", 0.6, -0.12, 0.25)]
        joints += [
            _custom_joint(f"acromial{s}", "torso", f"humerus{s}", (0.0, 0.4, 0.17 * m),
                          [(f"arm_flex{s}", (0.0, 0.0, 1.0)), (f"arm_add{s}", (m, 0.0, 0.0)),
                           (f"arm_rot{s}", (0.0, m, 0.0))],
                          [_coordinate(f"arm_flex{s}", 0.0, -90.0, 90.0, locked=True),
                           _coordinate(f"arm_add{s}", 0.0, -120.0, 90.0, locked=True),
                           _coordinate(f"arm_rot{s}", 0.0, -90.0, 90.0, locked=True)]),
            _custom_joint(f"elbow{s}", f"humerus{s}", f"ulna{s}", (0.0, -0.3, 0.0),
                          [(f"elbow_flex{s}", (0.0, 0.0, 1.0)), *rest],
                          [_coordinate(f"elbow_flex{s}", 0.0, 0.0, 150.0, locked=True)]),
            _custom_joint(f"radioulnar{s}", f"ulna{s}", f"radius{s}", (0.0, 0.0, 0.0),
                          [(f"pro_sup{s}", (0.0, m, 0.0)), (None, (1.0, 0.0, 0.0)), (None, (0.0, 0.0, 1.0))],
                          [_coordinate(f"pro_sup{s}", 0.0, 0.0, 90.0, locked=True)])]
    text = ('<?xml version="1.0" encoding="UTF-8" ?>\n'
            '<OpenSimDocument Version="40600"><Model name="stand_in">'
            '<Ground name="ground" /><BodySet name="bodyset"><objects>' + "".join(bodies)
            + '</objects><groups /></BodySet><JointSet name="jointset"><objects>' + "".join(joints)
            + "</objects><groups /></JointSet>" + coupler + "</Model></OpenSimDocument>\n")
    # the pelvis hangs from ground itself (the helper's frames are on bodies)
    text = text.replace("<socket_parent>/bodyset/ground_body</socket_parent>",
                        "<socket_parent>/ground</socket_parent>")
    return text.replace("ground_body_offset", "ground_offset")


def _coordinates(path: Path) -> dict[str, ET.Element]:
    return {c.get("name", ""): c for c in ET.parse(path).getroot().iter("Coordinate")}


@pytest.mark.parametrize("side", ["right", "left"])
def test_the_model_copy_unlocks_exactly_the_sides_arm(tmp_path, side):
    src = tmp_path / "stand_in.osim"
    src.write_text(stand_in_model(), encoding="utf-8")
    s = "_l" if side == "left" else "_r"
    edit = unlock_arm(src, tmp_path / "copy.osim", side)
    coords = _coordinates(tmp_path / "copy.osim")
    arm = {f"arm_flex{s}", f"arm_add{s}", f"arm_rot{s}", f"elbow_flex{s}", f"pro_sup{s}"}
    assert set(edit.unlocked) == arm and set(edit.locked) == set(coords) - arm - {"knee_angle_r_beta"}
    assert edit.coupled == ("knee_angle_r_beta",)  # its coupler moves it with the (locked) knee
    assert coords["knee_angle_r_beta"].findtext("locked") == "false"
    for name, c in coords.items():
        assert c.findtext("locked") == ("false" if name in arm | {"knee_angle_r_beta"} else "true"), name
    lo, hi = (math.degrees(float(v)) for v in coords[f"pro_sup{s}"].findtext("range").split())  # type: ignore
    assert lo < -45.0 and hi >= 90.0  # supination past the N-pose's palm forward
    assert math.degrees(float(coords[f"arm_flex{s}"].findtext("range").split()[1])) > 90.0  # type: ignore
    before = _coordinates(src)
    for name in coords:  # never narrowed
        (a, b), (c, d) = (map(float, x.findtext("range").split()) for x in (before[name], coords[name]))  # type: ignore
        assert c <= a and d >= b


def test_a_model_without_the_sides_arm_is_refused(tmp_path):
    src = tmp_path / "one_arm.osim"
    src.write_text(stand_in_model(("_r",)), encoding="utf-8")
    with pytest.raises(ValueError, match="humerus_l"):
        unlock_arm(src, tmp_path / "copy.osim", "left")


def test_run_without_opensim_says_so_in_one_line_and_exits_2(tmp_path, monkeypatch, capsys):
    import importlib.util

    s = make_session(tmp_path, "arm")
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "opensim" else real(name, *a))
    assert main([str(s.path), "--to", "opensense", "-o", str(tmp_path / "b"), "--run"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == NO_OPENSIM and "\n" not in err and not (tmp_path / "b").exists()


# --- with OpenSim -----------------------------------------------------------------------------------------

SECONDS = 60.0


@dataclasses.dataclass
class Recorded:
    session: Path
    heading: float


@pytest.fixture(scope="module", params=[0.0, 90.0], ids=["facing-north", "facing-east"])
def recorded(request, tmp_path_factory) -> Recorded:
    """A 60 s session of the simulated arm recorded as ``python -m agof_viz.recordings`` records one (the
    automatic N-pose), the subject facing ``heading`` (the simulator's and the calibration's)."""
    pytest.importorskip("opensim", reason="OpenSim's Python package (pip install opensim) runs the bundle")
    from agof_viz.recordings.command import main as record_main

    heading = request.param
    folder = tmp_path_factory.mktemp(f"osim{int(heading)}")
    out = folder / "arm"
    assert record_main(["--source", f"sim://arm?speed=0&heading={heading:g}", "--facing", f"{heading:g}",
                        "--seconds", f"{SECONDS:g}", "--calibration", str(folder / "cal"), str(out)]) == 0
    return Recorded(out.with_suffix(".csv"), heading)


def _compare(bundle: Path, rec: Recorded) -> dict[str, tuple[float, float, float]]:
    """Per angle: RMSE (°) of the IK coordinate against limb.py on the same orientations, against the
    simulator's truth, and against the session's own angles file (the live pipeline's, on the elbow
    constraint's forearm)."""
    from agof_viz.recordings.reader import load_session
    from agof_viz.sources.simulator import SimConfig, Simulator

    header, t, q = read_sto(bundle / "arm.sto")
    _, tm, ik = read_mot(bundle / "arm.ik.mot")
    assert np.allclose(tm, t, atol=1e-9)  # every row solved
    trial = offline.load(rec.session)
    assert trial.limb is not None and trial.limb.calibration is not None
    limb = dataclasses.replace(trial.limb, calibration=dataclasses.replace(trial.limb.calibration,
                                                                           body=IDENTITY))
    own = UpperLimb.pose(limb, q["humerus_r_imu"], q["radius_r_imu"]).angles  # this ground is the body frame
    truth, _, _ = Simulator(SimConfig(heading=rec.heading)).kinematics(tm + float(header["source_t0"]))
    recorded = load_session(rec.session).angles
    assert np.allclose(recorded.t, tm, atol=1e-9)  # the same rows: from the N-pose on
    return {c: (rms(ik[c], own[a]), rms(ik[c], truth[a]), rms(ik[c], recorded.angles[a])) for c, a in (
        ("shoulder_elevation_r", "shoulder_elevation"), ("elbow_flex_r", "elbow_flexion"),
        ("pro_sup_r", "elbow_pronation"))}


@pytest.mark.slow
def test_opensim_runs_the_bundle_and_its_ik_is_the_projects_angles(recorded, tmp_path, monkeypatch,
                                                                   capsys):
    (tmp_path / "cwd").mkdir()
    monkeypatch.chdir(tmp_path / "cwd")
    start = time.perf_counter()
    b = _bundle(recorded.session, tmp_path / "bundle", "--run")
    took = time.perf_counter() - start
    log = (b / "opensim.log").read_text(encoding="utf-8")
    assert "Heading correction computed to be 0 degs" in log
    assert not any((tmp_path / "cwd").iterdir())  # OpenSim's log and results stay in the bundle
    assert "[info]" not in capsys.readouterr().out  # OpenSim's console chatter is kept from the caller
    figures = _compare(b, recorded)
    print(f"facing {recorded.heading:g}: {took:.1f} s; " + "; ".join(
        f"{c} {own:.2f}° vs limb.py, {truth:.2f}° vs truth, {live:.2f}° vs the angles file"
        for c, (own, truth, live) in figures.items()))
    for c, (own, truth, live) in figures.items():
        assert own < 1.0 and truth < 2.0 and live < 1.0, (c, own, truth, live)


@pytest.mark.slow
@pytest.mark.parametrize("recorded", [0.0], indirect=True, ids=["facing-north"])  # one facing: same ground
def test_a_rajagopal_like_model_runs_as_given_with_its_arm_unlocked(recorded, tmp_path):
    src = tmp_path / "Rajagopal_like.osim"
    src.write_text(stand_in_model(), encoding="utf-8")
    b = _bundle(recorded.session, tmp_path / "bundle", "--model", str(src), "--run")
    _, t, q = read_sto(b / "arm.sto")
    _, tm, ik = read_mot(b / "arm.ik.mot")
    assert np.allclose(tm, t, atol=1e-9)
    trial = offline.load(recorded.session)
    limb = dataclasses.replace(trial.limb, calibration=dataclasses.replace(  # type: ignore[union-attr]
        trial.limb.calibration, body=IDENTITY))  # type: ignore[union-attr]
    own = UpperLimb.pose(limb, q["humerus_r_imu"], q["radius_r_imu"]).angles
    flex, pro = rms(ik["elbow_flex_r"], own["elbow_flexion"]), rms(ik["pro_sup_r"], own["elbow_pronation"])
    # the humerus's elevation from the model's Z-X-Y shoulder: the angle of its long axis from straight down
    from scipy.spatial.transform import Rotation

    r = Rotation.from_euler("ZXY", np.column_stack([ik["arm_flex_r"], ik["arm_add_r"], ik["arm_rot_r"]]),
                            degrees=True)
    down = r.apply([0.0, -1.0, 0.0])
    elevation = -np.degrees(np.arccos(np.clip(-down[:, 1], -1.0, 1.0)))
    elev = rms(elevation, own["shoulder_elevation"])
    print(f"stand-in model: elevation {elev:.2f}°, elbow flexion {flex:.2f}°, pronation {pro:.2f}° "
          "vs limb.py")
    assert elev < 1.0 and flex < 1.0 and pro < 1.0  # measured 0.10°, 0.26°, 0.23° (README)


@pytest.mark.slow
@pytest.mark.parametrize("side", ["right", "left"])
def test_either_arms_ik_reproduces_limb_py_on_exact_orientations(tmp_path, side):
    """Exact sensor orientations (no filter) over wide ranges — elevation to −95°, flexion to 120°,
    pronation ±80° — on either arm (the left model mirrored): OpenSim's IK and limb.py agree to within
    what the solver's accuracy leaves."""
    pytest.importorskip("opensim", reason="OpenSim's Python package (pip install opensim) runs the bundle")
    s = make_session(tmp_path, "arm", side=side)
    b = _bundle(s.path, tmp_path / "bundle", "--run")
    _, tm, ik = read_mot(b / "arm.ik.mot")
    x = "_l" if side == "left" else "_r"
    assert tm.size == s.t.size
    lock = s.pose.unreliable["shoulder_plane"]
    errors = {}
    for c, a in (("shoulder_elevation", "shoulder_elevation"), ("elbow_flex", "elbow_flexion"),
                 ("pro_sup", "elbow_pronation"), ("shoulder_plane", "shoulder_plane"),
                 ("shoulder_axial", "shoulder_axial")):
        keep = ~lock if a in ("shoulder_plane", "shoulder_axial") else np.ones(tm.size, bool)
        errors[c] = rms(ik[c + x][keep], s.pose.angles[a][keep])
    print(side, {c: round(e, 2) for c, e in errors.items()})
    # this motion's carrying angle swings ±5°, which the model (locked at the N-pose's) cannot follow: IK
    # spreads that misfit over the shoulder (most into axial rotation); a real elbow's hardly changes
    # (the same motion with the carrying angle held at 0: every angle within 0.04°, measured once)
    assert max(errors.values()) < 2.5 and errors["elbow_flex"] < 0.5 and errors["pro_sup"] < 0.5, errors
