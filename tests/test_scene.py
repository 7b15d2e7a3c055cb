"""The viewer's 3D scene without a browser: handles move as the snapshots say, and the assets load."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh
import viser
from helpers import wait_until

from agof_viz import quaternion as qt
from agof_viz.limb import body_frame, facing_of
from agof_viz.pipeline import Frame, Pipeline, Snapshot
from agof_viz.viewer.scene import ASSETS, SHOULDER, ArmScene

Y = np.array([0.0, 1.0, 0.0])


@pytest.fixture(scope="module")
def server() -> Iterator[viser.ViserServer]:
    srv = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield srv
    srv.stop()


def _snapshot_at(seconds: int) -> Snapshot:
    """The pipeline's state after the first ``seconds`` of the simulated arm, fed flat out (sample time,
    so the same instant however loaded the machine is)."""
    pipe = Pipeline(f"sim://arm?speed=0&seconds={seconds}").start()
    try:
        def done() -> bool:
            snap = pipe.snapshot()
            st = snap.stats
            return st is not None and st.state == "finished" and snap.processed == 200 * seconds

        assert wait_until(done, 60.0), pipe.snapshot()
        return pipe.snapshot()
    finally:
        pipe.close()


@pytest.fixture(scope="module")
def snaps() -> tuple[Snapshot, Snapshot]:
    """Two snapshots of the simulated arm: at 3 s (calibrated, hanging) and 5 s (flexing)."""
    first, second = _snapshot_at(3), _snapshot_at(5)
    assert first.calibrated and second.calibrated, (first.messages, second.messages)
    assert first.t == pytest.approx(3.0, abs=0.02) and second.t == pytest.approx(5.0, abs=0.02)
    # two pipelines count their frames alike: as many batches, the same seq, and the scene (rightly) skips a
    # seq it has drawn; the second is the newer
    return first, replace(second, frame=replace(second.frame, seq=first.seq + 1))


def _distal(h: viser.GlbHandle | viser.MeshHandle, length: float) -> np.ndarray:
    """Where the mesh's unit −Y reaches, scaled to ``length``: its segment's distal joint."""
    return h.position + length * qt.rotate(h.wxyz, -Y)


def test_rest_pose_before_data(server: viser.ViserServer, snaps: tuple[Snapshot, Snapshot]) -> None:
    scene = ArmScene(server, lengths={"upper_arm": 0.3, "forearm": 0.25, "hand": 0.2})
    nodes = server.scene._handle_from_node_name
    assert np.allclose(nodes["/arm"].position, SHOULDER)
    assert np.allclose(scene._arm.segments["forearm"].position, (0.0, 0.0, -0.3))
    assert np.allclose(scene._arm.segments["hand"].position, (0.0, 0.0, -0.55))
    assert np.allclose(_distal(scene._arm.segments["hand"], 0.2), (0.0, 0.0, -0.75))
    empty = replace(snaps[0].frame, seq=-5, positions={}, segments={}, sensors={}, truth_positions=None)
    scene.update(empty)
    assert np.allclose(scene._arm.joints["wrist"].position, (0.0, 0.0, -0.55))
    assert not any(h.visible for h in scene._sensors.frames.values())
    assert not any(h.visible for h in scene._truth_wire.handles.values())
    assert not scene._trail.handle.visible
    scene.set_lengths(0.32, 0.26, 0.18)  # before data the rest pose follows the new lengths
    assert np.allclose(scene._arm.segments["hand"].position, (0.0, 0.0, -0.58))
    assert scene._arm.segments["upper_arm"].scale == (1.0, 0.32, 1.0)
    with pytest.raises(ValueError):
        scene.set_lengths(0.3, -1.0, 0.2)


def test_segments_follow_snapshots(server: viser.ViserServer, snaps: tuple[Snapshot, Snapshot]) -> None:
    a, b = snaps
    scene = ArmScene(server)
    lengths = scene._arm.lengths
    scene.update(a)
    fore, upper = scene._arm.segments["forearm"], scene._arm.segments["upper_arm"]
    assert np.allclose(fore.position, a.positions["elbow"])
    assert np.allclose(fore.wxyz, a.segments["forearm"])
    assert np.allclose(upper.wxyz, a.segments["humerus"])
    assert np.allclose(scene._arm.segments["hand"].position, a.positions["wrist"])
    # each mesh's −Y runs from its proximal joint to its distal joint
    assert np.allclose(_distal(upper, lengths["upper_arm"]), a.positions["elbow"], atol=1e-6)
    assert np.allclose(_distal(fore, lengths["forearm"]), a.positions["wrist"], atol=1e-6)
    assert np.allclose(scene._arm.joints["elbow"].position, a.positions["elbow"])
    p_a, q_a = fore.position.copy(), fore.wxyz.copy()

    scene.update(b)
    assert np.linalg.norm(fore.position - p_a) > 0.01  # the shoulder flexed between the two
    assert qt.angle_between(fore.wxyz, q_a) > np.radians(2.0)
    assert np.allclose(fore.position, b.positions["elbow"])

    # the same seq again is not applied, whatever it carries
    scene.update(replace(a.frame, seq=b.seq))
    assert np.allclose(fore.position, b.positions["elbow"])


def test_latency_probe_and_sensors(server: viser.ViserServer, snaps: tuple[Snapshot, Snapshot]) -> None:
    a, _ = snaps
    scene = ArmScene(server)
    scene.update(a)
    probe = server.scene._handle_from_node_name["/latency_probe"]
    assert probe.position[0] == pytest.approx(a.arrival_wall % 1000.0, abs=1e-9)
    assert probe.position[1] == a.seq % 10000
    for sid, frame in scene._sensors.frames.items():
        assert frame.visible
        assert np.allclose(frame.wxyz, a.sensors[sid].quat)
        assert scene._sensors.labels[sid].text == a.sensors[sid].name
    # the boards sit a few centimetres from their segment's axis, between its joints
    e, s, w = a.positions["elbow"], a.positions["shoulder"], a.positions["wrist"]
    for sid, (p0, p1) in {0: (s, e), 1: (e, w)}.items():
        pos = scene._sensors.frames[sid].position
        u = (p1 - p0) / np.linalg.norm(p1 - p0)
        along = (pos - p0) @ u
        off = np.linalg.norm(pos - p0 - along * u)
        assert 0.0 < along < np.linalg.norm(p1 - p0)
        assert 0.02 < off < 0.07


def test_ghost_from_truth(server: viser.ViserServer, snaps: tuple[Snapshot, Snapshot]) -> None:
    _, b = snaps
    assert b.truth_positions is not None
    scene = ArmScene(server)
    scene.update(b)
    ghost = scene._truth_wire.handles
    assert all(h.visible for h in ghost.values())
    truth = b.truth_positions
    assert np.allclose(ghost["forearm"].position, truth["elbow"])
    d = truth["wrist"] - truth["elbow"]
    assert np.allclose(qt.rotate(ghost["forearm"].wxyz, -Y), d / np.linalg.norm(d), atol=1e-9)
    legend = server.scene._handle_from_node_name["/legend"]
    assert legend.visible and "truth" in legend.text
    # a wire cage (line segments, no surface to bleach the arm), a little wider than the arm
    cage = ghost["upper_arm"].points
    assert cage.ndim == 3 and cage.shape[1:] == (2, 3)
    radial = np.hypot(cage[..., 0], cage[..., 2])
    assert 0.045 < radial.max() < 0.07
    scene.ghost_visible = False
    assert not scene.ghost_visible and not any(h.visible for h in ghost.values()) and not legend.visible
    scene.ghost_visible = True
    assert all(h.visible for h in ghost.values()) and legend.visible
    scene.update(replace(b.frame, seq=b.seq + 1, truth_positions=None))
    assert not any(h.visible for h in ghost.values()) and not legend.visible
    scene.update(replace(b.frame, seq=b.seq + 2))  # truth again: back
    assert all(h.visible for h in ghost.values())
    scene.ghost_visible = False
    scene.update(replace(b.frame, seq=b.seq + 3))  # the toggle holds across frames
    assert not any(h.visible for h in ghost.values())


def _frame(snap: Snapshot, **changes: object) -> Frame:
    """The snapshot's 3D part as a frame (which carries the A/B comparison fields), with ``changes``."""
    base = {k: getattr(snap, k) for k in ("seq", "run", "t", "arrival_wall", "sensors", "calibrated",
                                          "positions", "segments", "truth_positions", "angles", "unreliable")}
    return Frame(**{**base, **changes})  # type: ignore[arg-type]


def _turned(snap: Snapshot, angle: float) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The snapshot's arm turned ``angle`` rad about the vertical through the shoulder: a second pose."""
    r = qt.from_rotvec([0.0, 0.0, angle])
    return ({k: qt.rotate(r, v) for k, v in snap.positions.items()},
            {k: qt.multiply(r, v) for k, v in snap.segments.items()})


def test_compare_ghost(server: viser.ViserServer, snaps: tuple[Snapshot, Snapshot]) -> None:
    """The A/B arm: hidden without the comparison fields, posed from them, toggled by
    ``compare_visible``; its legend line follows it, independent of the truth ghost."""
    _, b = snaps
    scene = ArmScene(server)
    nodes = server.scene._handle_from_node_name
    compare, legend = scene._compare_wire.handles, nodes["/legend_compare"]
    scene.update(_frame(b))
    assert not any(h.visible for h in compare.values()) and not legend.visible
    assert all(h.visible for h in scene._truth_wire.handles.values())  # the truth ghost is unaffected
    pos, seg = _turned(b, 0.4)
    f = _frame(b, seq=b.seq + 1, compare_positions=pos, compare_segments=seg, compare_label="paper mode")
    scene.update(f)
    assert all(h.visible for h in compare.values()) and legend.visible
    assert "paper mode" in legend.text and "teal" in legend.text
    assert nodes["/legend"].visible and not np.allclose(legend.position, nodes["/legend"].position)
    for name, orient, prox, dist in (("upper_arm", "humerus", "shoulder", "elbow"),
                                     ("forearm", "forearm", "elbow", "wrist"),
                                     ("hand", "forearm", "wrist", "hand")):
        h = compare[name]
        assert np.allclose(h.position, pos[prox])
        d = pos[dist] - pos[prox]
        assert np.allclose(qt.rotate(h.wxyz, -Y), d / np.linalg.norm(d), atol=1e-6)
        assert qt.angle_between(h.wxyz, seg[orient]) < 1e-3  # the second filter's own orientation
    # distinct from the truth wire: another colour, a little wider
    assert not np.allclose(compare["forearm"].colors, scene._truth_wire.handles["forearm"].colors)
    def radial(pts: np.ndarray) -> float:
        return float(np.hypot(pts[..., 0], pts[..., 2]).max())

    assert radial(compare["forearm"].points) > radial(scene._truth_wire.handles["forearm"].points)
    scene.compare_visible = False
    assert not scene.compare_visible and not any(h.visible for h in compare.values()) and not legend.visible
    assert all(h.visible for h in scene._truth_wire.handles.values()) and nodes["/legend"].visible
    scene.update(replace(f, seq=b.seq + 2))  # the toggle holds across frames
    assert not any(h.visible for h in compare.values())
    scene.compare_visible = True
    assert all(h.visible for h in compare.values()) and legend.visible
    scene.ghost_visible = False  # the truth toggle leaves the comparison alone
    assert all(h.visible for h in compare.values()) and legend.visible and not nodes["/legend"].visible
    scene.update(replace(f, seq=b.seq + 3, compare_positions=None, compare_segments=None, compare_label=""))
    assert not any(h.visible for h in compare.values()) and not legend.visible
    bad = {**pos, "wrist": np.full(3, np.nan)}
    scene.update(replace(f, seq=b.seq + 4, compare_positions=bad))
    assert not any(h.visible for h in compare.values())
    scene.set_lengths(0.31, 0.27, 0.19)
    assert compare["forearm"].scale == (1.0, 0.27, 1.0)


def test_one_sensor_compare_board(server: viser.ViserServer, snaps: tuple[Snapshot, Snapshot]) -> None:
    a, b = snaps
    scene = ArmScene(server)
    nodes = server.scene._handle_from_node_name
    view = a.sensors[0]
    other = qt.multiply(qt.from_rotvec([0.2, 0.0, 0.0]), view.quat)
    one = _frame(a, seq=20, sensors={0: replace(view, truth=None, compare=other)}, positions={},
                 segments={}, truth_positions=None, calibrated=False, compare_label="paper mode")
    scene.update(one)
    board, legend = nodes["/solo_compare"], nodes["/legend_compare"]
    assert board.visible and np.allclose(board.wxyz, other) and np.allclose(board.position, SHOULDER)
    assert legend.visible and "paper mode" in legend.text
    assert not nodes["/solo_ghost"].visible and not nodes["/legend"].visible
    assert not any(h.visible for h in scene._compare_wire.handles.values())
    scene.compare_visible = False
    assert not board.visible and not legend.visible
    scene.compare_visible = True
    assert board.visible
    scene.update(replace(one, seq=21, sensors={0: replace(view, compare=None)}))
    assert nodes["/solo"].visible and not board.visible and not legend.visible
    scene.update(_frame(b, seq=22))  # two sensors: the arm, no comparison board
    assert not board.visible and not legend.visible


def test_one_sensor_frame(server: viser.ViserServer, snaps: tuple[Snapshot, Snapshot]) -> None:
    """A frame with exactly one sensor (a BROAD trial): its board large at the shoulder, no arm; the
    reference orientation as a wire board; two sensors again bring the arm back."""
    a, b = snaps
    scene = ArmScene(server)
    nodes = server.scene._handle_from_node_name
    view = a.sensors[0]
    truth = qt.multiply(qt.from_rotvec([0.0, 0.0, 0.3]), view.quat)
    one = replace(a.frame, seq=10, sensors={0: replace(view, truth=truth)}, positions={}, segments={},
                  truth_positions=None, calibrated=False)
    scene.update(one)
    solo, ghost = nodes["/solo"], nodes["/solo_ghost"]
    assert solo.visible and np.allclose(solo.position, SHOULDER) and np.allclose(solo.wxyz, view.quat)
    assert np.min(nodes["/solo/board"].scale) >= 4.0  # large: ≥ 16 cm
    assert nodes["/solo/label"].text == view.name
    assert ghost.visible and np.allclose(ghost.wxyz, truth) and np.allclose(ghost.position, SHOULDER)
    assert nodes["/legend"].visible
    assert not any(h.visible for h in (*scene._arm.segments.values(), *scene._arm.joints.values()))
    assert not any(h.visible for h in scene._sensors.frames.values()) and not nodes["/body"].visible
    scene.ghost_visible = False
    assert not ghost.visible
    scene.ghost_visible = True
    scene.update(replace(one, seq=11, sensors={0: replace(view, truth=None)}))
    assert solo.visible and not ghost.visible and not nodes["/legend"].visible
    # the camera frames the board in this view
    assert np.linalg.norm(server.initial_camera.look_at - np.array(SHOULDER)) < 0.5
    scene.update(replace(b.frame, seq=12))  # two sensors: the arm
    assert not solo.visible and not ghost.visible
    assert all(h.visible for h in scene._arm.segments.values()) and nodes["/body"].visible
    assert all(h.visible for h in scene._sensors.frames.values())


def test_body_compass_and_scale(server: viser.ViserServer, snaps: tuple[Snapshot, Snapshot]) -> None:
    a, _ = snaps
    scene = ArmScene(server)
    nodes = server.scene._handle_from_node_name
    for name in ("/body/figure", "/body/face"):  # torso, head, legs; nose, eyes, feet
        assert len(nodes[name].faces) > 0
    # before calibration the body faces north; the head is above the shoulder, the torso to its left
    assert scene.facing == 0.0 and np.allclose(nodes["/body"].wxyz, body_frame(0.0))
    verts = nodes["/body/figure"].vertices
    assert verts[:, 1].max() > 0.25 and verts[:, 1].min() < -1.3  # head top to the feet (body y up)
    assert -0.3 < verts[:, 2].mean() < -0.1  # the midline on the left of the (right) shoulder
    face = nodes["/body/face"].vertices
    assert face[:, 0].mean() > 0.03  # the face and the feet are at the front (body +x)
    assert {nodes[f"/compass/label_{k}"].text for k in "ENU"} == {"E", "N (magnetic)", "U"}
    assert nodes["/compass"].position[2] == pytest.approx(0.0)
    bar = nodes["/body/scale"].points
    assert np.ptp(bar[..., 0]) == pytest.approx(1.0)
    assert "1 m" in nodes["/body/scale/label"].text
    assert nodes["/body/scale"].position[1] == pytest.approx(-SHOULDER[2], abs=0.01)  # on the floor
    # the initial camera frames the arm and torso from near by, from the front and the subject's right
    # (issue 20: from behind, the face was a few dark bumps and front and back were hard to tell apart)
    cam = server.initial_camera
    look, pos = np.asarray(cam.look_at), np.asarray(cam.position)
    assert np.linalg.norm(look - (-0.3, 0.0, 1.0)) < 0.3  # on the torso, a little to the subject's left
    assert 1.2 < np.linalg.norm(pos - look) < 3.0
    assert pos[1] - look[1] > 1.0 and pos[0] > look[0]  # north (in front of a north-facer) and east (right)
    # calibrated (the simulator's subject faces north): the body stays facing north
    scene.update(a)
    assert a.calibrated
    assert abs((scene.facing + 180.0) % 360.0 - 180.0) < 3.0
    # an explicit facing turns the body, the compass position and the camera, not the compass axes
    scene.facing = 90.0
    assert np.allclose(nodes["/body"].wxyz, body_frame(90.0))
    assert np.asarray(cam.position)[1] < -1.0  # a subject facing east: its right is south
    # the sensor labels sit away from their boards
    for sid in (0, 1):
        assert np.linalg.norm(scene._sensors.labels[sid].position) > 0.1


def test_the_body_turns_to_the_calibrations_facing(server: viser.ViserServer,
                                                   snaps: tuple[Snapshot, Snapshot]) -> None:
    a, _ = snaps
    assert a.calibrated and a.facing == pytest.approx(0.0, abs=1e-9)  # the pipeline's default facing
    for k, facing in enumerate((90.0, 200.0)):
        scene = ArmScene(server)
        scene.update(replace(a.frame, seq=a.seq + 10 + k, facing=facing))
        assert scene.facing == pytest.approx(facing)
        body = server.scene._handle_from_node_name["/body"].wxyz
        assert abs(abs(float(np.dot(body, body_frame(facing)))) - 1.0) < 1e-9  # the subject turned
    assert facing_of(body_frame(200.0)) == pytest.approx(200.0)  # body_frame reversed


def test_trail_keeps_last_two_seconds(server: viser.ViserServer, snaps: tuple[Snapshot, Snapshot]) -> None:
    a, _ = snaps
    scene = ArmScene(server)
    for k in range(200):  # 4 s at 50 Hz, the wrist on a circle
        t = 10.0 + 0.02 * k
        wrist = np.array([0.3 * np.cos(t), 0.3 * np.sin(t), -0.5])
        scene.update(replace(a.frame, seq=1000 + k, t=t, positions={**a.positions, "wrist": wrist}))
    trail = scene._trail.handle
    assert trail.visible
    assert trail.points.shape[1:] == (2, 3)
    assert 95 <= trail.points.shape[0] <= 101  # ~2 s of 50 Hz points
    assert np.allclose(trail.points[-1, 1], wrist, atol=1e-6)
    # the source restarts (time goes back): the old trail goes
    scene.update(replace(a.frame, seq=5000, t=1.0))
    assert not trail.visible


def test_assets_small_and_loadable() -> None:
    glbs = sorted(Path(ASSETS).glob("*.glb"))
    assert {p.stem for p in glbs} >= {"upper_arm", "forearm", "hand", "sensor_board"}
    for path in glbs:
        assert path.stat().st_size < 200_000, path
        mesh = trimesh.load(path, force="mesh")
        assert len(mesh.faces) > 0, path
    for name in ("upper_arm", "forearm", "hand"):  # closed, unit length along −Y from the proximal joint
        mesh = trimesh.load(ASSETS / f"{name}.glb", force="mesh")
        assert mesh.is_watertight and mesh.volume > 0.0, name
        lo, hi = mesh.bounds
        assert -1.2 < lo[1] <= -1.0 and 0.0 <= hi[1] < 0.2, name
        assert max(abs(lo[0]), abs(hi[0]), abs(lo[2]), abs(hi[2])) < 0.06, name
