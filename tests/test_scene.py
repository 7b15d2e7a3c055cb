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
from agof_viz.pipeline import Pipeline, Snapshot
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
    return first, second


def _distal(h: viser.GlbHandle | viser.MeshHandle, length: float) -> np.ndarray:
    """Where the mesh's unit −Y reaches, scaled to ``length``: its segment's distal joint."""
    return h.position + length * qt.rotate(h.wxyz, -Y)


def test_rest_pose_before_data(server: viser.ViserServer, snaps: tuple[Snapshot, Snapshot]) -> None:
    scene = ArmScene(server, lengths={"upper_arm": 0.3, "forearm": 0.25, "hand": 0.2})
    nodes = server.scene._handle_from_node_name
    assert np.allclose(nodes["/arm"].position, SHOULDER)
    assert np.allclose(scene._seg["forearm"].position, (0.0, 0.0, -0.3))
    assert np.allclose(scene._seg["hand"].position, (0.0, 0.0, -0.55))
    assert np.allclose(_distal(scene._seg["hand"], 0.2), (0.0, 0.0, -0.75))
    empty = replace(snaps[0], seq=-5, positions={}, segments={}, sensors={}, truth_positions=None)
    scene.update(empty)
    assert np.allclose(scene._joints["wrist"].position, (0.0, 0.0, -0.55))
    assert not any(h.visible for h in scene._sensors.values())
    assert not any(h.visible for h in scene._ghost.values())
    assert not scene._trail_handle.visible
    scene.set_lengths(0.32, 0.26, 0.18)  # before data the rest pose follows the new lengths
    assert np.allclose(scene._seg["hand"].position, (0.0, 0.0, -0.58))
    assert scene._seg["upper_arm"].scale == (1.0, 0.32, 1.0)
    with pytest.raises(ValueError):
        scene.set_lengths(0.3, -1.0, 0.2)


def test_segments_follow_snapshots(server: viser.ViserServer, snaps: tuple[Snapshot, Snapshot]) -> None:
    a, b = snaps
    scene = ArmScene(server)
    lengths = scene._lengths
    scene.update(a)
    fore, upper = scene._seg["forearm"], scene._seg["upper_arm"]
    assert np.allclose(fore.position, a.positions["elbow"])
    assert np.allclose(fore.wxyz, a.segments["forearm"])
    assert np.allclose(upper.wxyz, a.segments["humerus"])
    assert np.allclose(scene._seg["hand"].position, a.positions["wrist"])
    # each mesh's −Y runs from its proximal joint to its distal joint
    assert np.allclose(_distal(upper, lengths["upper_arm"]), a.positions["elbow"], atol=1e-6)
    assert np.allclose(_distal(fore, lengths["forearm"]), a.positions["wrist"], atol=1e-6)
    assert np.allclose(scene._joints["elbow"].position, a.positions["elbow"])
    p_a, q_a = fore.position.copy(), fore.wxyz.copy()

    scene.update(b)
    assert np.linalg.norm(fore.position - p_a) > 0.01  # the shoulder flexed between the two
    assert qt.angle_between(fore.wxyz, q_a) > np.radians(2.0)
    assert np.allclose(fore.position, b.positions["elbow"])

    # the same seq again is not applied, whatever it carries
    scene.update(replace(a, seq=b.seq))
    assert np.allclose(fore.position, b.positions["elbow"])


def test_latency_probe_and_sensors(server: viser.ViserServer, snaps: tuple[Snapshot, Snapshot]) -> None:
    a, _ = snaps
    scene = ArmScene(server)
    scene.update(a)
    probe = server.scene._handle_from_node_name["/latency_probe"]
    assert probe.position[0] == pytest.approx(a.arrival_wall % 1000.0, abs=1e-9)
    assert probe.position[1] == a.seq % 10000
    for sid, frame in scene._sensors.items():
        assert frame.visible
        assert np.allclose(frame.wxyz, a.sensors[sid].quat)
        assert scene._labels[sid].text == a.sensors[sid].name
    # the boards sit a few centimetres from their segment's axis, between its joints
    e, s, w = a.positions["elbow"], a.positions["shoulder"], a.positions["wrist"]
    for sid, (p0, p1) in {0: (s, e), 1: (e, w)}.items():
        pos = scene._sensors[sid].position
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
    ghost = scene._ghost
    assert all(h.visible for h in ghost.values())
    truth = b.truth_positions
    assert np.allclose(ghost["forearm"].position, truth["elbow"])
    d = truth["wrist"] - truth["elbow"]
    assert np.allclose(qt.rotate(ghost["forearm"].wxyz, -Y), d / np.linalg.norm(d), atol=1e-9)
    scene.ghost_visible = False
    assert not scene.ghost_visible and not any(h.visible for h in ghost.values())
    scene.ghost_visible = True
    assert all(h.visible for h in ghost.values())
    scene.update(replace(b, seq=b.seq + 1, truth_positions=None))
    assert not any(h.visible for h in ghost.values())


def test_trail_keeps_last_two_seconds(server: viser.ViserServer, snaps: tuple[Snapshot, Snapshot]) -> None:
    a, _ = snaps
    scene = ArmScene(server)
    for k in range(200):  # 4 s at 50 Hz, the wrist on a circle
        t = 10.0 + 0.02 * k
        wrist = np.array([0.3 * np.cos(t), 0.3 * np.sin(t), -0.5])
        scene.update(replace(a, seq=1000 + k, t=t, positions={**a.positions, "wrist": wrist}))
    trail = scene._trail_handle
    assert trail.visible
    assert trail.points.shape[1:] == (2, 3)
    assert 95 <= trail.points.shape[0] <= 101  # ~2 s of 50 Hz points
    assert np.allclose(trail.points[-1, 1], wrist, atol=1e-6)
    # the source restarts (time goes back): the old trail goes
    scene.update(replace(a, seq=5000, t=1.0))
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
