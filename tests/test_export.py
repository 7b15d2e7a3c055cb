"""Exports read back: OpenSense .sto (spec reader, and opensim when installed), joint angles as CSV and
.mot, BVH forward kinematics against the recorded joint positions, crash-cut sessions, raw-only v1
recordings, and the command line."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from bvh_reader import forward_kinematics, read_bvh

from agof_viz import quaternion as qt
from agof_viz.export import (
    ENU_TO_OPENSIM,
    default_output,
    export_session,
    ground_from_enu,
    main,
    read_angles_csv,
    read_angles_validity,
    read_mot,
    read_sto,
    write_sto,
)
from agof_viz.filters.agof import AgofParams, agof_batch
from agof_viz.limb import (
    LimbPose,
    SegmentCalibration,
    UpperLimb,
    body_frame,
    forearm_from_angles,
    humerus_from_angles,
)
from agof_viz.recordings.raw import CsvRecordingWriter
from agof_viz.sources.base import MargSample
from agof_viz.sources.simulator import SimConfig, Simulator

ROOT = Path(__file__).resolve().parents[1]
FACING = 30.0
LENGTHS = (0.3255, 0.2555, 0.19)


@dataclass
class Session:
    path: Path
    """NAME.csv"""
    t: np.ndarray
    q_upper: np.ndarray
    q_fore: np.ndarray
    pose: LimbPose
    body: np.ndarray


def _cut_last_line(path: Path, chars: int = 4) -> None:
    """What a crash leaves: the last row written only in part (cut inside its last number)."""
    text = path.read_text(encoding="utf-8")
    path.write_text(text[: -(chars + 1)], encoding="utf-8")


def make_session(folder: Path, name: str = "s1", n: int = 300, side: str = "right",
                 cut: bool = False, frame: str = "ENU", facing: float = FACING) -> Session:
    """The files of docs/recording-format.md for a known motion (exact segment and sensor quats);
    ``frame``: the earth frame the estimates are written in (``AgofParams.frame``); ``facing``: the
    subject's compass bearing."""
    rng = np.random.default_rng(5)
    body = body_frame(facing)
    off_u, off_f = qt.canonical(qt.normalize(rng.normal(size=(2, 4))))
    t = 12.5 + np.arange(n) / 100.0
    u = np.linspace(0.0, 1.0, n)
    hum = humerus_from_angles(body, 20.0 + 40.0 * np.sin(2 * np.pi * u), -95.0 * np.sin(np.pi * u),
                              30.0 * np.sin(3 * np.pi * u))
    fore = forearm_from_angles(hum, 10.0 + 110.0 * np.sin(np.pi * u) ** 2, 5.0 * np.sin(2 * np.pi * u),
                               80.0 * np.sin(2 * np.pi * u))
    q_u, q_f = qt.multiply(hum, qt.conjugate(off_u)), qt.multiply(fore, qt.conjugate(off_f))
    limb = UpperLimb(side, *LENGTHS, calibration=SegmentCalibration(body, off_u, off_f))  # type: ignore[arg-type]
    pose = limb.pose(q_u, q_f)
    assert np.allclose(np.abs(np.sum(pose.humerus * hum, axis=1)), 1.0, atol=1e-12)

    base = folder / name
    with CsvRecordingWriter(base.with_suffix(".csv")) as w:
        for k in range(n):
            for sid, q in ((0, q_u), (1, q_f)):
                w.write(MargSample(sid, float(t[k]), (0.0, 0.0, 0.0), (0.0, 0.0, 9.81), None,
                                   tuple(q[k].tolist())))  # type: ignore[arg-type]
    lines = ["# agof-viz estimates v1", "sensor,t,qw,qx,qy,qz,bx,by,bz,acc_rejected,mag_rejected"]
    to_frame = {"ENU": np.eye(3), "NED": [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]}[frame]
    est_u, est_f = (qt.multiply(qt.from_matrix(to_frame), q) for q in (q_u, q_f))
    for k in range(n):
        for sid, q in ((0, est_u), (1, est_f)):
            cells = [str(sid), repr(float(t[k])), *map(repr, q[k].tolist()), "0.0", "0.0", "0.0", "0", "0"]
            lines.append(",".join(cells))
    Path(f"{base}.estimates.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")

    names = list(pose.angles)
    pos_cols = [f"{j}_{a}" for j in ("shoulder", "elbow", "wrist", "hand") for a in "xyz"]
    seg_cols = [f"{s}_q{c}" for s in ("humerus", "forearm") for c in "wxyz"]
    lines = ["# agof-viz joint angles v1", ",".join(["t", *names, *pos_cols, *seg_cols])]
    for k in range(n):
        ang = ["" if pose.unreliable.get(a, np.zeros(n, bool))[k] else repr(float(pose.angles[a][k]))
               for a in names]
        pos = [repr(v) for j in ("shoulder", "elbow", "wrist", "hand") for v in pose.positions[j][k].tolist()]
        seg = [repr(v) for v in (*pose.humerus[k].tolist(), *pose.forearm[k].tolist())]
        lines.append(",".join([repr(float(t[k])), *ang, *pos, *seg]))
    Path(f"{base}.angles.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")

    params = {"t": float(t[0]), "sensor": None, "params": dataclasses.asdict(AgofParams(frame=frame))}
    Path(f"{base}.params.jsonl").write_text(json.dumps(params) + "\n", encoding="utf-8")
    sidecar = {
        "format": "agof-viz session v1", "software_version": "0.1.0", "start_time": "2025-01-01T00:00:00Z",
        "source": "test", "sensors": {"0": "upper_arm", "1": "forearm"}, "calibrations": {},
        "limb": {"side": side, "upper_arm_length": LENGTHS[0], "forearm_length": LENGTHS[1],
                 "hand_length": LENGTHS[2],
                 "calibration": {"body": body.tolist(), "humerus_offset": off_u.tolist(),
                                 "forearm_offset": off_f.tolist(), "pose": "n_pose", "method": "static"}},
        "complete": not cut,
    }
    Path(f"{base}.json").write_text(json.dumps(sidecar), encoding="utf-8")
    if cut:
        for suffix in (".csv", ".estimates.csv", ".angles.csv"):
            _cut_last_line(Path(f"{base}{suffix}"))
    return Session(base.with_suffix(".csv"), t, q_u, q_f, pose, body)


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Session:
    return make_session(tmp_path_factory.mktemp("session"))


def _expected_angles(s: Session, rows: int | None = None) -> dict[str, np.ndarray]:
    """NaN where not valid: near a gimbal lock, and every elbow angle, since the session's gyros read 0, so
    the elbow constraint never takes over from its search (it has no motion to tell the heading)."""
    n = s.t.size if rows is None else rows
    return {k: np.where(s.pose.unreliable.get(k, np.zeros(s.t.size, bool)) | k.startswith("elbow"), np.nan,
                        v)[:n] for k, v in s.pose.angles.items()}


# --- frames -----------------------------------------------------------------------------------------------


def test_ground_frames_are_the_documented_ones():
    g = ground_from_enu()
    assert np.allclose(qt.rotate(g, [0.0, 0.0, 1.0]), [0.0, 1.0, 0.0])  # up → Y
    assert np.allclose(qt.rotate(g, [1.0, 0.0, 0.0]), [1.0, 0.0, 0.0])  # east → X
    assert np.allclose(qt.rotate(g, [0.0, 1.0, 0.0]), [0.0, 0.0, -1.0])  # north → −Z
    assert np.allclose(g, qt.from_rotvec([-math.pi / 2, 0.0, 0.0])) and np.array_equal(g, ENU_TO_OPENSIM)
    # docs/kinematics.md §3's R_x(−90°) is the body frame of a subject facing east
    assert qt.angle_between(g, qt.conjugate(body_frame(90.0))) < 1e-12
    body = body_frame(FACING)
    gb = ground_from_enu(body)
    forward = qt.rotate(body, [1.0, 0.0, 0.0])
    assert np.allclose(qt.rotate(gb, forward), [1.0, 0.0, 0.0])  # the subject faces OpenSim's +X
    assert np.allclose(qt.rotate(gb, [0.0, 0.0, 1.0]), [0.0, 1.0, 0.0])


# --- .sto -------------------------------------------------------------------------------------------------


def test_sto_reads_back_to_the_estimates(session):
    path = export_session(session.path, "sto")
    assert path == session.path.parent / "exports" / "s1.sto"
    text = path.read_text(encoding="utf-8")
    head = text.split("endheader\n", 1)[0].splitlines()
    assert head[:5] == ["DataRate=100.000000", "DataType=Quaternion", "version=3", "OpenSimVersion=4.6",
                        "inDegrees=no"]
    assert text.split("endheader\n", 1)[1].split("\n", 1)[0] == "time\thumerus_r_imu\tradius_r_imu"
    first = text.split("endheader\n", 1)[1].split("\n")[1].split("\t")
    assert len(first) == 3 and all(c.count(",") == 3 for c in first[1:])

    header, t, cols = read_sto(path)
    assert header["DataType"] == "Quaternion" and header["version"] == "3"
    assert header["OpenSimVersion"] == "4.6" and header["inDegrees"] == "no"
    g = np.array([float(v) for v in header["ground_from_enu"].split(",")])
    assert np.array_equal(g, ground_from_enu(session.body))
    assert list(cols) == ["humerus_r_imu", "radius_r_imu"]
    assert np.array_equal(t, session.t - session.t[0])  # the session's time: 0 at its first sample
    assert header["time_base"] == "seconds since the recording's first sample (the timeline's 0)"
    assert header["source_t0"] == "12.5"  # the source's clock there (an older session: its own times)
    for name, q in (("humerus_r_imu", session.q_upper), ("radius_r_imu", session.q_fore)):
        back = qt.multiply(qt.conjugate(g), cols[name])  # undo the documented ground rotation
        assert np.max(np.abs(back - q)) < 1e-9


def test_sto_with_opensim(session):
    opensim = pytest.importorskip("opensim", reason="opensim is not installed (pip install opensim)")
    path = export_session(session.path, "sto")
    table = opensim.TimeSeriesTableQuaternion(str(path))
    assert table.getNumRows() == session.t.size
    assert list(table.getColumnLabels()) == ["humerus_r_imu", "radius_r_imu"]
    g = ground_from_enu(session.body)
    for row in (0, session.t.size - 1):
        cells = table.getRowAtIndex(row)
        for col, q_sensor in enumerate((session.q_upper[row], session.q_fore[row])):
            q = cells.getElt(0, col)
            assert np.allclose([q.get(i) for i in range(4)], qt.multiply(g, q_sensor), atol=1e-12)
    assert np.allclose(np.asarray(table.getIndependentColumn()), session.t - session.t[0])
    # the time base named where OpenSim reads it
    assert table.getTableMetaDataString("time_base") == (
        "seconds since the recording's first sample (the timeline's 0)")
    assert float(table.getTableMetaDataString("source_t0")) == session.t[0]


def test_sto_starts_at_the_limb_calibration(tmp_path):
    s = make_session(tmp_path, "late", n=60)
    angles = Path(f"{tmp_path / 'late'}.angles.csv")
    lines = angles.read_text().splitlines(keepends=True)
    angles.write_text("".join(lines[:2] + lines[2 + 20:]))  # calibrated at the 21st sample
    notes: list[str] = []
    _, t, _ = read_sto(export_session(s.path, "sto", log=notes.append))
    assert np.array_equal(t, s.t[20:] - s.t[0]) and any("limb calibration" in n for n in notes)


def test_sto_of_estimates_recorded_in_ned_is_still_enu_based(tmp_path):
    s = make_session(tmp_path, "ned", n=30, frame="NED")
    header, _, cols = read_sto(export_session(s.path, "sto"))
    g = np.array([float(v) for v in header["ground_from_enu"].split(",")])
    back = qt.multiply(qt.conjugate(g), cols["humerus_r_imu"])
    err = np.minimum(np.max(np.abs(back - s.q_upper), axis=1), np.max(np.abs(back + s.q_upper), axis=1))
    assert np.max(err) < 1e-9  # per row, q or −q (the same rotation)


def test_write_sto_refuses_bad_input_and_read_sto_checks_the_type(tmp_path):
    t = np.arange(3) / 10.0
    q = np.tile([1.0, 0.0, 0.0, 0.0], (3, 1))
    with pytest.raises(ValueError, match="finite"):
        write_sto(tmp_path / "a.sto", t, {"humerus_r": np.where(q == 0.0, np.nan, q)})
    with pytest.raises(ValueError, match="quaternions for 3 times"):
        write_sto(tmp_path / "a.sto", t, {"humerus_r": q[:2]})
    path = write_sto(tmp_path / "a.sto", t, {"humerus_r": q, "ulna_r_imu": q})
    assert list(read_sto(path)[2]) == ["humerus_r_imu", "ulna_r_imu"]
    path.write_text(path.read_text().replace("DataType=Quaternion", "DataType=double"))
    with pytest.raises(ValueError, match="Quaternion"):
        read_sto(path)


# --- joint angles -----------------------------------------------------------------------------------------


def test_mot_header_and_values(session, tmp_path):
    path = export_session(session.path, "mot", out=tmp_path)
    assert path == tmp_path / "s1.mot"
    header, t, cols = read_mot(path)
    assert header["inDegrees"] == "yes" and header["version"] == "1"
    assert int(header["nRows"]) == t.size == session.t.size
    assert int(header["nColumns"]) == len(cols) + 1
    assert header["header"].startswith("s1 joint angles")
    assert np.array_equal(t, session.t - session.t[0])
    assert header["time_base"].startswith("seconds since the recording's first sample")
    assert header["source_t0"] == "12.5"
    expected = _expected_angles(session)
    assert list(cols) == [c for name in expected for c in (name, f"{name}_valid")]
    for name, v in expected.items():
        np.testing.assert_array_equal(cols[name], v)  # NaN where not valid
        np.testing.assert_array_equal(cols[f"{name}_valid"], np.isfinite(v).astype(float))  # 1 valid, 0 not
    assert np.isnan(cols["shoulder_plane"][0])  # arm at the side: ISB plane is flagged
    assert "searching" in header["validity"] and "gimbal_lock" in header["validity"]


def test_angles_csv_values(session):
    path = export_session(session.path, "csv")
    assert path == default_output(session.path, "csv") == session.path.parent / "exports/s1.joint-angles.csv"
    t, cols = read_angles_csv(path)
    assert np.array_equal(t, session.t - session.t[0])
    for name, v in _expected_angles(session).items():
        np.testing.assert_array_equal(cols[name], v)
    flags = read_angles_validity(path)
    assert list(flags) == list(cols)
    assert (flags["elbow_flexion"] == "searching").all()  # the constraint never saw motion
    assert flags["shoulder_plane"][0] == "gimbal_lock"
    for name, v in cols.items():  # an empty cell exactly where the flag says why
        np.testing.assert_array_equal(flags[name] == "ok", np.isfinite(v), err_msg=name)
    lines = path.read_text().splitlines()
    assert lines[0].startswith("# agof-viz joint angles: time s (see time_base)")
    assert lines[1] == "# estimates: as recorded (AGOF recommended mode)"
    assert lines[2] == "# time_base: seconds since the recording's first sample (the timeline's 0)"
    assert lines[3] == "# source_t0: 12.5"
    assert lines[4].startswith("time,shoulder_plane,shoulder_plane_valid,")


# --- BVH --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("units, scale", [("m", 1.0), ("cm", 100.0)])
def test_bvh_forward_kinematics_matches_the_recorded_positions(session, tmp_path, units, scale):
    path = export_session(session.path, "bvh", out=tmp_path / f"arm_{units}.bvh", units=units)
    bvh = read_bvh(path)
    assert [j.name for j in bvh.joints] == ["RightUpperArm", "RightForeArm", "RightForeArm_end"]
    assert bvh.joints[0].channels == ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation",
                                      "Yrotation")
    assert bvh.joints[1].channels == ("Zrotation", "Xrotation", "Yrotation")
    assert np.allclose(bvh.joints[1].offset, [0.0, -LENGTHS[0] * scale, 0.0])
    assert np.allclose(bvh.joints[2].offset, [0.0, -LENGTHS[1] * scale, 0.0])
    assert bvh.frame_time == pytest.approx(0.01) and bvh.motion.shape == (session.t.size, 9)
    fk = forward_kinematics(bvh)
    to_enu = qt.conjugate(ground_from_enu(session.body))
    for joint, bvh_name in (("shoulder", "RightUpperArm"), ("elbow", "RightForeArm"),
                            ("wrist", "RightForeArm_end")):
        enu = qt.rotate(to_enu, fk[bvh_name] / scale)
        assert np.max(np.abs(enu - session.pose.positions[joint])) < 1e-6, joint
    # unwrapped: no jump of more than 180° between frames on any rotation channel
    assert np.max(np.abs(np.diff(bvh.motion[:, 3:], axis=0))) < 180.0


def test_bvh_channel_order_by_hand(tmp_path):
    """R = Rz·Rx·Ry as listed (docs/kinematics.md §4), checked on hand-computed positions."""
    text = ("HIERARCHY\nROOT A\n{\n\tOFFSET 0 0 0\n\tCHANNELS 6 Xposition Yposition Zposition Zrotation "
            "Xrotation Yrotation\n\tJOINT B\n\t{\n\t\tOFFSET 0 -1 0\n\t\tCHANNELS 3 Zrotation Xrotation "
            "Yrotation\n\t\tEnd Site\n\t\t{\n\t\t\tOFFSET 0 -2 0\n\t\t}\n\t}\n}\nMOTION\nFrames: 3\n"
            "Frame Time: 0.5\n0 0 0 90 0 0 0 0 0\n0 0 0 90 90 0 0 0 0\n1 2 3 0 0 0 90 0 0\n")
    (tmp_path / "h.bvh").write_text(text)
    fk = forward_kinematics(read_bvh(tmp_path / "h.bvh"))
    # Rz(90) takes −Y to +X; Rz(90)·Rx(90) takes −Y to −Z (Rx first on the vector)
    assert np.allclose(fk["B"][:2], [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    assert np.allclose(fk["B_end"][:2], [[3.0, 0.0, 0.0], [0.0, 0.0, -3.0]])
    # root translation; the elbow's own rotation moves only the end site
    assert np.allclose(fk["B"][2], [1.0, 1.0, 3.0]) and np.allclose(fk["B_end"][2], [3.0, 1.0, 3.0])


def test_left_arm_names(tmp_path):
    s = make_session(tmp_path, "left", n=20, side="left")
    assert list(read_sto(export_session(s.path, "sto"))[2]) == ["humerus_l_imu", "radius_l_imu"]
    bvh = read_bvh(export_session(s.path, "bvh"))
    assert [j.name for j in bvh.joints][:2] == ["LeftUpperArm", "LeftForeArm"]
    fk = forward_kinematics(bvh)
    enu = qt.rotate(qt.conjugate(ground_from_enu(s.body)), fk["LeftForeArm_end"])
    assert np.max(np.abs(enu - s.pose.positions["wrist"])) < 1e-6


# --- crash-cut and raw-only recordings --------------------------------------------------------------------


def test_session_cut_by_a_crash_exports(tmp_path):
    s = make_session(tmp_path, "crash", n=120, cut=True)
    notes: list[str] = []
    _, t, cols = read_sto(export_session(s.path, "sto", log=notes.append))
    assert any("unreadable" in n for n in notes)
    assert t.size == s.t.size - 1  # the forearm's last estimate was cut
    g = ground_from_enu(s.body)
    assert np.max(np.abs(qt.multiply(qt.conjugate(g), cols["radius_r_imu"]) - s.q_fore[:-1])) < 1e-9
    _, t, angles = read_mot(export_session(s.path, "mot"))
    assert t.size == s.t.size - 1
    for name, v in _expected_angles(s, s.t.size - 1).items():
        np.testing.assert_array_equal(angles[name], v)  # the cut number is not read as a value
    assert read_angles_csv(export_session(s.path, "csv"))[0].size == s.t.size - 1
    fk = forward_kinematics(read_bvh(export_session(s.path, "bvh")))
    enu = qt.rotate(qt.conjugate(g), fk["RightForeArm_end"])
    assert np.max(np.abs(enu - s.pose.positions["wrist"][:-1])) < 1e-6


@pytest.fixture(scope="module")
def raw_only(tmp_path_factory):
    """A plain v1 CSV from the simulated arm (N-pose for the first 4 s), its last line cut by a crash."""
    sim = Simulator(SimConfig(rate=100.0, seed=2))
    rec = sim.generate(8.0)
    path = tmp_path_factory.mktemp("raw") / "raw.csv"
    with CsvRecordingWriter(path) as w:
        for smp in rec.samples():
            w.write(smp)
    _cut_last_line(path, 3)
    return sim, rec, path


def test_raw_only_recording_exports_sto(raw_only, tmp_path):
    _, rec, path = raw_only
    notes: list[str] = []
    header, t, cols = read_sto(export_session(path, "sto", out=tmp_path / "r.sto", log=notes.append))
    assert any("AGOF" in n for n in notes) and any("R_x(-90°)" in n for n in notes)
    assert np.array_equal(ground_from_enu(), [float(v) for v in header["ground_from_enu"].split(",")])
    direct = [agof_batch(rec.t, rec.gyr[s], rec.acc[s], rec.mag[s], AgofParams.recommended()) for s in (0, 1)]
    first = np.flatnonzero(direct[0].initialised & direct[1].initialised)[0]
    assert first > 0 and any("starts at" in n and "initialised" in n for n in notes)
    assert np.array_equal(t, rec.t[first:-1] - rec.t[0])  # from both filters initialised; the last was cut
    for sid, name in ((0, "humerus_r_imu"), (1, "radius_r_imu")):
        back = qt.multiply(qt.conjugate(ENU_TO_OPENSIM), cols[name])
        assert np.max(np.abs(back - direct[sid].quat[first:-1])) < 1e-9
        err = qt.angle_between(back, rec.sensor_quat[sid][first:-1])
        assert np.degrees(np.max(err)) < 5.0


def test_raw_only_recording_exports_bvh_from_an_n_pose(raw_only, tmp_path):
    sim, rec, path = raw_only
    notes: list[str] = []
    out = export_session(path, "bvh", out=tmp_path / "r.bvh", log=notes.append)
    assert any("N-pose" in n and "first still second" in n for n in notes)
    bvh = read_bvh(out)
    fk = forward_kinematics(bvh)
    # the export's timeline: from the first sample both filters are initialised, evened out (jittered clock)
    ready = [agof_batch(rec.t, rec.gyr[s], rec.acc[s], rec.mag[s]).initialised for s in (0, 1)]
    t0 = rec.t[np.flatnonzero(ready[0] & ready[1])[0]]
    times = t0 + bvh.frame_time * np.arange(bvh.motion.shape[0])
    assert times[-1] <= rec.t[-2] < times[-1] + 2 * bvh.frame_time
    truth = sim.kinematics(times)[2]
    to_enu = qt.conjugate(ground_from_enu(body_frame(0.0)))  # the assumed heading: north
    for joint, name in (("elbow", "RightForeArm"), ("wrist", "RightForeArm_end")):
        err = np.linalg.norm(qt.rotate(to_enu, fk[name]) - truth[joint], axis=1)
        assert np.max(err) < 0.02, joint  # the filters' error only (≈ 1 cm at most here)
    assert read_angles_csv(export_session(path, "csv", out=tmp_path / "r.csv"))[0].size > 500


def test_one_sensor_exports_only_sto(tmp_path):
    rec = Simulator(SimConfig(rate=100.0, seed=3)).generate(3.0)
    path = tmp_path / "one.csv"
    with CsvRecordingWriter(path) as w:
        for smp in rec.samples():
            if smp.sensor == 0:
                w.write(smp)
    _, _, cols = read_sto(export_session(path, "sto", log=lambda _: None))
    assert list(cols) == ["humerus_r_imu"]
    for fmt in ("csv", "mot", "bvh"):
        with pytest.raises(ValueError, match="export --to sto"):
            export_session(path, fmt, log=lambda _: None)


# --- command line -----------------------------------------------------------------------------------------


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "agof_viz.export", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)


def test_cli_default_location_and_out(tmp_path):
    s = make_session(tmp_path, "cli", n=50)
    r = _cli(str(s.path), "--to", "mot")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "exports" / "cli.mot").is_file() and "exports/cli.mot" in r.stdout
    target = tmp_path / "elsewhere" / "arm.bvh"
    target.parent.mkdir()
    r = _cli(str(tmp_path / "cli"), "--to", "bvh", "-o", str(target), "--units", "cm")
    assert r.returncode == 0, r.stderr
    assert read_bvh(target).joints[1].offset[1] == pytest.approx(-100.0 * LENGTHS[0])
    assert main([str(s.path.with_name("cli.estimates.csv")), "--to", "sto", "-o", str(tmp_path / "x.sto"),
                 "--bodies", "1=ulna_r"]) == 0
    assert list(read_sto(tmp_path / "x.sto")[2]) == ["humerus_r_imu", "ulna_r_imu"]


def test_cli_missing_file_fails_with_a_message(tmp_path, capsys):
    """One exit-code convention with ``python -m agof_viz.recordings``: 2 and a one-line reason on stderr."""
    r = _cli(str(tmp_path / "nothing.csv"), "--to", "sto")
    assert r.returncode == 2 and r.stderr.startswith("agof_viz.export: no such recording")
    assert len(r.stderr.strip().splitlines()) == 1 and not r.stdout
    assert main([str(tmp_path / "nothing"), "--to", "bvh"]) == 2
    err = capsys.readouterr().err
    assert "no such recording" in err and len(err.strip().splitlines()) == 1
    one = tmp_path / "one.csv"  # an export that cannot be made: the same code
    with CsvRecordingWriter(one) as w:
        w.write(MargSample(0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81), None))
    assert main([str(one), "--to", "bvh"]) == 2
    assert capsys.readouterr().err.splitlines()[-1].startswith("agof_viz.export: one has sensor(s) [0]")


# --- the recorded estimates, as recorded ------------------------------------------------------------------


def _live_session(folder: Path, name: str = "paper", calibrate: bool = False) -> Path:
    """A session recorded as the live pipeline records one, in paper mode with β = 0: the live filter
    sample by sample, one parameter change of the forearm's half-way (what a user who never touched the
    defaults could not re-create by filtering again with them); with ``calibrate``, the automatic N-pose
    on the first second with both filters initialised and a joint-angle row per forearm sample after it,
    the forearm through the elbow constraint as the pipeline tracks it (``Pipeline._joint_sample``: the
    joint in each sensor's 6D frame, the norths and the shown arm from the 9D filters)."""
    from agof_viz.filters.agof import Agof
    from agof_viz.joints import JointTracker, joint_quat
    from agof_viz.recordings.writer import SessionWriter

    tracker = JointTracker("2d", magnetometers=True)
    latest = {}
    rec = Simulator(SimConfig(rate=100.0, seed=6)).generate(12.0)
    params = AgofParams.paper(beta=0.0)
    filters = {0: Agof(params), 1: Agof(params)}
    own = {0: Agof(params), 1: Agof(params)}  # the joint's 6D frames (LiveRun.joint_frames)
    limb = UpperLimb("right", *LENGTHS)
    window: dict[int, list[np.ndarray]] = {0: [], 1: []}
    t_cal = None
    prev, changed = 0.0, False
    with SessionWriter(folder / name, source="test", sensors={0: "upper_arm", 1: "forearm"},
                       limb=limb) as w:
        for smp in rec.samples():
            if prev == 0.0:
                w.write_params(smp.t, None, params)
            if not changed and smp.t > 6.0:  # applied after the latest sample, as the pipeline does
                w.write_params(prev, 1, params.replace(zeta=0.05))
                filters[1].params = own[1].params = params.replace(zeta=0.05)
                changed = True
            w.write_sample(smp)
            f = filters[smp.sensor]
            f.update(smp.t, smp.gyr, smp.acc, smp.mag)
            own[smp.sensor].update(smp.t, smp.gyr, smp.acc, np.full(3, np.nan))
            w.write_estimate(smp.sensor, smp.t, f.quat, f.bias, f.acc_rejected, f.mag_rejected)
            prev = smp.t
            latest[smp.sensor] = smp
            if not calibrate or smp.sensor != 1 or not all(g.initialised for g in (*filters.values(),
                                                                                    *own.values())):
                continue
            up, fore = filters[0], filters[1]
            turn, _ = tracker.step(smp.t, latest[0].gyr - own[0].bias, latest[0].acc, own[0].quat,
                                   smp.gyr - own[1].bias, smp.acc, own[1].quat, up.quat, fore.quat)
            q_fore = joint_quat(fore.quat, turn)
            if limb.calibration is not None:
                w.write_angles(smp.t, limb.pose(up.quat, q_fore))
            else:
                t_cal = smp.t if t_cal is None else t_cal
                window[0].append(up.quat)
                window[1].append(q_fore)
                if smp.t - t_cal >= 1.0:
                    limb.calibrate_static(np.array(window[0]), np.array(window[1]), facing=FACING)
                    w.update_sidecar(limb=limb)
                    tracker.set_axis_hint(limb.calibration.forearm_axis())  # as ArmState.axis_hint
    return folder / f"{name}.csv"


def test_a_paper_mode_session_exports_its_recorded_estimates_and_refilter_says_so(tmp_path):
    from agof_viz.recordings.reader import load_session

    path = _live_session(tmp_path)
    session = load_session(path)
    notes: list[str] = []
    header, t, cols = read_sto(export_session(path, "sto", log=notes.append))
    said = "as recorded (AGOF paper mode with beta 0.0"
    assert any(said in n for n in notes) and said in header["estimates"]
    assert "1 parameter change" in header["estimates"]  # the forearm's, named with its sensor
    g = ground_from_enu()
    assert np.array_equal([float(v) for v in header["ground_from_enu"].split(",")], g)
    for sid, name in ((0, "humerus_r_imu"), (1, "radius_r_imu")):
        est = session.estimates[sid]
        rows = np.searchsorted(est.t, t)
        assert np.array_equal(est.t[rows], t)  # same timestamps: no resampling
        back = qt.multiply(qt.conjugate(g), cols[name])
        assert np.max(np.abs(back - est.quat[rows])) < 1e-12, name
    # what a silent re-filter with the defaults would have written instead: a different filter
    raw = [s for s in session.samples if s.sensor == 1]
    redo = agof_batch(np.array([s.t for s in raw]), np.array([s.gyr for s in raw]),
                      np.array([s.acc for s in raw]),
                      np.array([s.mag if s.mag is not None else (np.nan,) * 3 for s in raw]))
    assert np.degrees(np.max(qt.angle_between(redo.quat[-100:], session.estimates[1].quat[-100:]))) > 0.1

    # re-filtering is asked for, and said: with the recorded parameters (the change replayed) it
    # reproduces the live filter exactly; with others it does not, and the header names them
    notes.clear()
    header, t2, cols2 = read_sto(export_session(path, "sto", out=tmp_path / "again.sto", refilter=True,
                                                log=notes.append))
    assert any("re-filtered here, not the recorded estimates" in n for n in notes)
    assert header["estimates"].count("re-filtered here, not the recorded estimates") == 2  # each sensor
    assert np.array_equal(t2, t) and all(np.max(np.abs(cols2[k] - cols[k])) < 1e-12 for k in cols)
    header, _, cols3 = read_sto(export_session(path, "sto", out=tmp_path / "rec.sto",
                                               params=AgofParams.recommended(), log=lambda _: None))
    assert header["estimates"] == "re-filtered here, not the recorded estimates (AGOF recommended mode)"
    assert np.max(np.abs(cols3["radius_r_imu"][-100:] - cols["radius_r_imu"][-100:])) > 1e-3
    r = _cli(str(path), "--to", "sto", "-o", str(tmp_path / "cli.sto"), "--refilter")
    assert r.returncode == 0 and "re-filtered here" in r.stderr
    assert "re-filtered here" in read_sto(tmp_path / "cli.sto")[0]["estimates"]


def test_a_plain_recording_is_filtered_and_says_so(raw_only, tmp_path):
    _, _, path = raw_only
    notes: list[str] = []
    out = export_session(path, "mot", out=tmp_path / "r.mot", log=notes.append)
    said = "filtered here (AGOF recommended mode): the recording has no estimates"
    assert any(said in n for n in notes) and said in read_mot(out)[0]["estimates"]


def test_replay_and_export_show_the_same_angles(tmp_path):
    """The timeline player and the exporter go through the one offline path: on a recorded session both
    show the recorded estimates and, with the recorded calibration, the same joint angles on the same
    rows — those the live app recorded."""
    from agof_viz.recordings.player import SessionPlayer
    from agof_viz.recordings.reader import load_session

    path = _live_session(tmp_path, "cal", calibrate=True)
    session = load_session(path)
    assert len(session.angles) > 500 and session.limb.calibration is not None
    player = SessionPlayer(path)
    for sid in (0, 1):
        assert np.array_equal(player.tracks[sid].quat, session.estimates[sid].quat)
    assert player.params[0] == AgofParams.paper(beta=0.0) and player.params[1] == AgofParams.paper(beta=0.0)
    assert player.offline.npose is not None and player.offline.npose.how == "recorded"
    assert any("as recorded (AGOF paper mode with beta 0.0" in n for n in player.notes)
    header, t, angles = read_mot(export_session(path, "mot", log=lambda _: None))
    assert "sensor 0: as recorded (AGOF paper mode with beta 0.0)" in header["estimates"]
    np.testing.assert_array_equal(t, session.angles.t)  # the recorded rows, from the calibration on
    rows = np.searchsorted(player.pose_t, t)
    assert np.array_equal(player.pose_t[rows], t)
    for name, live in session.angles.angles.items():
        mine = np.where(player.pose.unreliable[name][rows], np.nan, player.pose.angles[name][rows]) \
            if name in player.pose.unreliable else player.pose.angles[name][rows]
        valid = angles[f"{name}_valid"] == 1.0  # where the export vouches for the angle
        assert np.isnan(angles[name][~valid]).all(), name  # elsewhere it says nothing
        assert valid.any() or name.startswith("elbow"), name  # the shoulder's need no constraint
        np.testing.assert_array_equal(angles[name][valid], mine[valid])
        # the elbow's rest on the constraint, which live ran on the source's clock and the replay on the
        # session's (counted from its first sample): the same samples to the last bits, which the lever
        # fit's stopping rule turns into hundredths of a millimetre, and the elbow into ~0.01° (0.014° here)
        tol = 0.05 if name.startswith("elbow") else 1e-9
        np.testing.assert_allclose(angles[name][valid], live[valid], atol=tol, rtol=0, err_msg=name)
    # re-filtered (a slider moved): calibrated again on the recorded N-pose's window, facing as it did
    player.refilter(AgofParams.recommended())
    assert player.offline.npose.how == "recorded window through the joint"  # as live, with the constraint
    assert player.offline.npose.t <= session.angles.t[0]
    assert abs(qt.angle_between(player.limb.calibration.body, session.limb.calibration.body)) < 1e-9


def _drop_upper_rows(base: Path, t0: float, t1: float) -> None:
    """Leave the upper-arm sensor's raw samples and estimates with t0 ≤ t < t1 out (its board stopped)."""
    for suffix in (".csv", ".estimates.csv"):
        f = Path(f"{base}{suffix}")
        out = []
        for line in f.read_text(encoding="utf-8").splitlines(keepends=True):
            cells = line.split(",")
            if cells[0] == "0" and len(cells) > 1 and t0 <= float(cells[1]) < t1:
                continue
            out.append(line)
        f.write_text("".join(out), encoding="utf-8")


def test_a_sensor_gap_is_flagged_in_every_export(tmp_path):
    """The upper arm sends nothing from 13 s to 14 s: every angle row whose held upper-arm sample is more
    than 0.5 s old says so — the .csv's codes, the .mot's 0 columns (values nan) that OpenSim reads — and
    the .sto header names the stretch."""
    s = make_session(tmp_path, "gap", n=300)
    _drop_upper_rows(tmp_path / "gap", 13.0, 14.0)
    header, _, _ = read_sto(export_session(s.path, "sto", log=lambda _: None))
    # on the recording's time base (its first sample at 12.5 s is the exports' 0)
    assert header["invalid_stretches"] == "humerus_r_imu sensor_lost 0.490-1.500 s"
    assert "0.5 s" in header["validity"]
    upper = s.t[(s.t < 13.0) | (s.t >= 14.0)]
    age = s.t - upper[np.searchsorted(upper, s.t, side="right") - 1]
    lost = age > 0.5
    assert 45 <= lost.sum() <= 50
    csv = export_session(s.path, "csv", log=lambda _: None)
    t, flags = read_angles_csv(csv)[0], read_angles_validity(csv)
    np.testing.assert_allclose(t, s.t - s.t[0], atol=1e-9)
    for name, codes in flags.items():  # shoulder and elbow alike: both need the upper arm
        np.testing.assert_array_equal(codes == "sensor_lost", lost, err_msg=name)
    mot = export_session(s.path, "mot", log=lambda _: None)
    header, t, cols = read_mot(mot)
    for name in flags:
        assert (cols[f"{name}_valid"][lost] == 0.0).all() and np.isnan(cols[name][lost]).all()
    assert (cols["shoulder_flexion_valid"][~lost] == 1.0).any()
    opensim = pytest.importorskip("opensim", reason="opensim is not installed (pip install opensim)")
    table = opensim.TimeSeriesTable(str(mot))  # OpenSim reads the flags (numbers) beside the angles
    labels = list(table.getColumnLabels())
    assert labels == list(cols) and table.getNumRows() == t.size
    got = table.getDependentColumn("shoulder_flexion_valid").to_numpy()
    np.testing.assert_array_equal(got, cols["shoulder_flexion_valid"])
    assert np.isnan(table.getDependentColumn("shoulder_flexion").to_numpy()[lost]).all()
