"""The 3D scene: floor, arm, joints, sensors, ghost (truth) arm, wrist trail and a latency probe.

Every node is added once in :class:`ArmScene`'s constructor; :meth:`ArmScene.update` only assigns
``position``/``wxyz``/``visible`` (and the trail's points), so a frame costs a few small messages.

World: ENU (x east, y north, z up), viser's z-up world; z = 0 is the floor. The shoulder stands at
``SHOULDER`` = (0, 0, 1.4). The roots ``/arm``, ``/joints``, ``/sensors`` and ``/ghost`` are empty
frames placed at the shoulder, and so is the ``/trail`` node, so their children (and the trail's points)
carry ``Snapshot.positions`` unchanged (shoulder-relative ENU metres): world = local + (0, 0, 1.4).

Node names (stable: browser tests read them as ``window.__viserMutable.nodeRefFromName[name]``):

======================================  ================================================================
``/ground``                             grid in the floor plane, 0.25 m cells, 1 m sections
``/north``, ``/north/label``            arrow on the floor towards magnetic north (+y), labelled "N"
``/arm/upper_arm``                      segment meshes: origin at the proximal joint (shoulder, elbow,
``/arm/forearm``, ``/arm/hand``         wrist), ``wxyz`` = the segment → ENU quaternion (the hand
                                        follows the forearm), local −Y along the segment, ``scale``
                                        (1, L, 1) for the segment length L
``/joints/shoulder|elbow|wrist``        spheres at the joint positions
``/sensors/<id>`` (0, 1)                axes (x red, y green, z blue) with ``wxyz`` = the sensor's
                                        quaternion; hidden while the snapshot has no such sensor
``/sensors/<id>/board``, ``/label``     the board mesh and the sensor's name, children of the axes
``/ghost/upper_arm|forearm|hand``       translucent truth arm from ``truth_positions``; each mesh's
                                        ``visible`` is False without truth or with ``ghost_visible`` off
``/trail``                              line segments through the wrist positions of the last
                                        ``TRAIL_SECONDS`` (source time); hidden with fewer than 2 points
``/latency_probe``                      empty frame at the world root (renders nothing)
======================================  ================================================================

Latency probe: every update with a new ``seq`` sets the ``/latency_probe`` position to
``(arrival_wall % 1000, seq % 10000, 0)``, where ``arrival_wall`` is the ``time.time()`` at which the
snapshot's newest sample reached the pipeline. A page that sees ``position.x`` change computes
``Date.now() / 1000 % 1000 − x`` (add 1000 when negative): the source-to-screen latency, on one
machine's clock. The probe is set last, in the same ``server.atomic()`` block as the arm, so it arrives
with the pose it belongs to; ``y`` carries the sequence number so that every new snapshot sends a
message even when two arrivals are closer than viser's equality tolerance (``np.allclose``, about
5 ms at x ≈ 500).

Sensor boards sit on the skin: at 60 % down the upper arm and 80 % down the forearm (the simulator's
mounting), moved out along the board's own +z (boards are worn z out of the skin) by the mesh radius
there, so they show both where and how each board is worn.

Before any data (no filter yet, empty ``positions``) the arm hangs in the anatomical pose facing north.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import numpy.typing as npt
import trimesh
import viser

from agof_viz import quaternion as qt
from agof_viz.core import FORE, UPPER
from agof_viz.limb import UpperLimb, body_frame
from agof_viz.pipeline import Frame, Snapshot

FloatArray = npt.NDArray[np.float64]

ASSETS = Path(__file__).resolve().parents[2] / "assets"
SHOULDER = (0.0, 0.0, 1.4)
"""World position of the shoulder (m): a standing adult's, so the hanging hand stays above the floor."""
TRAIL_SECONDS = 2.0
TRAIL_CAPACITY = 256
"""Ring buffer size: 2 s at up to 128 updates a second (the app pushes ≤ 60)."""
TRAIL_MIN_STEP = 0.001
"""A wrist move shorter than this (m) adds no trail point: a still arm lets its trail fade out."""

SEGMENTS: tuple[tuple[str, str, str, str], ...] = (
    ("upper_arm", "humerus", "shoulder", "elbow"),
    ("forearm", "forearm", "elbow", "wrist"),
    ("hand", "forearm", "wrist", "hand"),
)
"""Mesh name, orientation (``Snapshot.segments`` key), proximal and distal joint."""
JOINTS = {"shoulder": 0.056, "elbow": 0.047, "wrist": 0.036}
"""Joint → sphere radius (m): wider than the segment meshes (and the ghost) there, so the joints show."""
GHOST_WIDTH = 1.12
"""The ghost's cross-section relative to the arm's: a translucent sleeve, no z-fighting when they agree."""
MOUNTS: dict[int, tuple[str, str, float, float]] = {UPPER: ("shoulder", "elbow", 0.6, 0.041),
                                                    FORE: ("elbow", "wrist", 0.8, 0.030)}
"""Sensor id → (proximal, distal joint, fraction along the segment, mesh radius there (m) + a little)."""
_BOARD_HALF_THICKNESS = 0.005
_Y = np.array([0.0, 1.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])


def _glb(assets: Path, name: str) -> bytes:
    """The asset's bytes; a plain capsule when the file is missing (an install without ``assets/``)."""
    path = assets / f"{name}.glb"
    if path.is_file():
        return path.read_bytes()
    if name == "sensor_board":
        mesh = trimesh.creation.box(extents=(0.04, 0.03, 0.01))
    else:
        mesh = trimesh.creation.capsule(height=1.0, radius=0.04, count=[12, 6])
        mesh.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [1.0, 0.0, 0.0]))
        mesh.apply_translation((0.0, -0.5, 0.0))
    return mesh.export(file_type="glb")


def _finite(*arrays: FloatArray) -> bool:
    return all(bool(np.all(np.isfinite(a))) for a in arrays)


class _Trail:
    """Ring buffer of (t, wrist position): the scene keeps what it was given, not the pipeline history."""

    def __init__(self, capacity: int = TRAIL_CAPACITY) -> None:
        self.t = np.zeros(capacity)
        self.p = np.zeros((capacity, 3))
        self.head = 0  # next slot
        self.count = 0

    def clear(self) -> None:
        self.head = self.count = 0

    def push(self, t: float, p: FloatArray) -> None:
        n = self.t.shape[0]
        if self.count:
            last = (self.head - 1) % n
            if t < self.t[last]:  # the source restarted (or a new one): an old trail would lie
                self.clear()
            elif np.linalg.norm(p - self.p[last]) < TRAIL_MIN_STEP:
                return
        self.t[self.head] = t
        self.p[self.head] = p
        self.head = (self.head + 1) % n
        self.count = min(self.count + 1, n)

    def window(self, now: float, seconds: float) -> FloatArray:
        """Positions (k, 3), oldest first, of the entries at most ``seconds`` older than ``now``."""
        n = self.t.shape[0]
        idx = (self.head - self.count + np.arange(self.count)) % n
        return self.p[idx[self.t[idx] >= now - seconds]]


class ArmScene:
    """The arm and its sensors in a viser scene, moved by :meth:`update` from pipeline snapshots."""

    def __init__(self, server: viser.ViserServer, assets: Path | None = None,
                 lengths: dict[str, float] | None = None) -> None:
        assets = ASSETS if assets is None else Path(assets)
        limb = UpperLimb()
        self._lengths = {"upper_arm": limb.upper_arm_length, "forearm": limb.forearm_length,
                         "hand": limb.hand_length, **(lengths or {})}
        self._rest_q = body_frame(0.0)  # anatomical pose facing north: segment frames = body frame
        self._last_seq: int | None = None
        self._run: int | None = None
        self._had_data = False  # the last snapshot had a pose (otherwise the rest pose shows)
        self._calibrated = False
        self._has_truth = False
        self._ghost_wanted = True
        self._names: dict[int, str] = {}
        self._trail = _Trail()
        sc = server.scene

        cam = server.initial_camera  # front-right of the subject (who faces north), ~2.2 m away
        cam.position = (1.25, 1.8, 1.5)
        cam.look_at = (0.0, 0.1, 0.9)
        cam.fov = math.radians(50.0)

        sc.add_grid("/ground", width=4.0, height=4.0, plane="xy", cell_size=0.25, section_size=1.0,
                    position=(0.0, 0.0, 0.0))
        sc.add_arrows("/north", np.array([[[0.0, 0.1, 0.003], [0.0, 0.5, 0.003]]]), (200, 40, 40),
                      shaft_radius=0.008, head_radius=0.025, head_length=0.07)
        sc.add_label("/north/label", "N (magnetic)", position=(0.0, 0.58, 0.01), anchor="center-center")

        for root in ("arm", "joints", "sensors", "ghost"):
            sc.add_frame(f"/{root}", show_axes=False, position=SHOULDER)
        glbs = {name: _glb(assets, name) for name in ("upper_arm", "forearm", "hand", "sensor_board")}

        self._seg: dict[str, viser.GlbHandle] = {}
        self._ghost: dict[str, viser.MeshHandle] = {}
        for name, *_ in SEGMENTS:
            self._seg[name] = sc.add_glb(f"/arm/{name}", glbs[name], scale=self._scale(name))
            mesh = trimesh.load(io.BytesIO(glbs[name]), file_type="glb", force="mesh")
            self._ghost[name] = sc.add_mesh_simple(
                f"/ghost/{name}", mesh.vertices, mesh.faces, color=(90, 220, 120), opacity=0.3,
                scale=self._scale(name, GHOST_WIDTH), cast_shadow=False, receive_shadow=False,
                visible=False)
        self._joints = {j: sc.add_icosphere(f"/joints/{j}", radius=r, color=(60, 60, 70), subdivisions=3,
                                            receive_shadow=False)
                        for j, r in JOINTS.items()}

        self._sensors: dict[int, viser.FrameHandle] = {}
        self._labels: dict[int, viser.LabelHandle] = {}
        for sid in MOUNTS:
            self._sensors[sid] = sc.add_frame(f"/sensors/{sid}", axes_length=0.07, axes_radius=0.0025,
                                              origin_radius=0.004, visible=False)
            sc.add_glb(f"/sensors/{sid}/board", glbs["sensor_board"])
            self._labels[sid] = sc.add_label(f"/sensors/{sid}/label", f"sensor {sid}",
                                             position=(0.0, 0.0, 0.08), font_screen_scale=0.8)

        self._trail_handle = sc.add_line_segments("/trail", np.zeros((1, 2, 3)), (240, 150, 40),
                                                  thickness=0.006, position=SHOULDER, visible=False)
        self._probe = sc.add_frame("/latency_probe", show_axes=False)
        self._place_arm(*self._rest_pose())

    # --- public ---------------------------------------------------------------------------------
    @property
    def ghost_visible(self) -> bool:
        """Whether the ghost (truth) arm is shown when the snapshot has truth positions."""
        return self._ghost_wanted

    @ghost_visible.setter
    def ghost_visible(self, value: bool) -> None:
        self._ghost_wanted = bool(value)
        for h in self._ghost.values():
            h.visible = self._ghost_wanted and self._has_truth

    def set_lengths(self, upper_arm: float, forearm: float, hand: float) -> None:
        """Segment lengths (m) for the meshes' scale; positions keep coming from the snapshots."""
        for name, v in (("upper_arm", upper_arm), ("forearm", forearm), ("hand", hand)):
            if not (math.isfinite(v) and 0.0 < v < 2.0):
                raise ValueError(f"{name} must be a length in metres (0–2 m), got {v!r}")
            self._lengths[name] = float(v)
            self._seg[name].scale = self._scale(name)
            self._ghost[name].scale = self._scale(name, GHOST_WIDTH)
        if not self._had_data:
            self._place_arm(*self._rest_pose())

    def update(self, snap: Frame | Snapshot) -> None:
        """Apply one frame (nothing to do for a seq already shown); a new run starts a new trail."""
        if snap.seq == self._last_seq:
            return
        self._last_seq = snap.seq
        if snap.run != self._run:
            self._run = snap.run
            self._trail.clear()
        pos, seg = snap.positions, snap.segments
        live = all(k in pos for k in ("shoulder", "elbow", "wrist", "hand")) and all(
            k in seg for k in ("humerus", "forearm")) and _finite(*pos.values(), *seg.values())
        self._had_data = live
        if snap.calibrated != self._calibrated:  # the pose jumps at calibration: start a new trail
            self._calibrated = snap.calibrated
            self._trail.clear()
        if not live:
            pos, seg = self._rest_pose()
        self._place_arm(pos, seg)
        self._place_sensors(snap, pos)
        self._place_ghost(snap.truth_positions, seg)
        self._place_trail(snap.t, pos["wrist"] if live else None)
        self._probe.position = (snap.arrival_wall % 1000.0, float(snap.seq % 10000), 0.0)

    # --- internals -------------------------------------------------------------------------------
    def _scale(self, name: str, width: float = 1.0) -> tuple[float, float, float]:
        return (width, self._lengths[name], width)

    def _rest_pose(self) -> tuple[dict[str, FloatArray], dict[str, FloatArray]]:
        q = self._rest_q
        down = -qt.rotate(q, _Y)
        elbow = self._lengths["upper_arm"] * down
        wrist = elbow + self._lengths["forearm"] * down
        pos = {"shoulder": np.zeros(3), "elbow": elbow, "wrist": wrist,
               "hand": wrist + self._lengths["hand"] * down}
        return pos, {"humerus": q, "forearm": q}

    def _place_arm(self, pos: dict[str, FloatArray], seg: dict[str, FloatArray]) -> None:
        for name, orient, prox, _ in SEGMENTS:
            h = self._seg[name]
            h.position = pos[prox]
            h.wxyz = seg[orient]
        for j, h in self._joints.items():
            h.position = pos[j]

    def _place_sensors(self, snap: Frame | Snapshot, pos: dict[str, FloatArray]) -> None:
        for sid, frame in self._sensors.items():
            view = snap.sensors.get(sid)
            if view is None or not _finite(view.quat):
                frame.visible = False
                continue
            prox, dist, frac, radius = MOUNTS[sid]
            q = view.quat
            axis_point = pos[prox] + frac * (pos[dist] - pos[prox])
            frame.position = axis_point + (radius + _BOARD_HALF_THICKNESS) * qt.rotate(q, _Z)
            frame.wxyz = q
            frame.visible = True
            if self._names.get(sid) != view.name:
                self._names[sid] = view.name
                self._labels[sid].text = view.name

    def _place_ghost(self, truth: dict[str, FloatArray] | None, seg: dict[str, FloatArray]) -> None:
        self._has_truth = truth is not None and all(k in truth for k in JOINTS) and "hand" in truth \
            and _finite(*truth.values())
        show = self._has_truth and self._ghost_wanted
        for name, orient, prox, dist in SEGMENTS:
            h = self._ghost[name]
            if show:
                d = truth[dist] - truth[prox]  # type: ignore[index]
                n = float(np.linalg.norm(d))
                q = seg[orient]
                if n > 1e-9:  # the estimate's orientation, turned so its −Y runs along the true segment
                    q = qt.multiply(qt.between_vectors(-qt.rotate(q, _Y), d / n), q)
                h.position = truth[prox]  # type: ignore[index]
                h.wxyz = q
            h.visible = show

    def _place_trail(self, t: float, wrist: FloatArray | None) -> None:
        if wrist is not None and math.isfinite(t):
            self._trail.push(t, wrist)
        pts = self._trail.window(t, TRAIL_SECONDS) if math.isfinite(t) else np.zeros((0, 3))
        h = self._trail_handle
        if len(pts) < 2:
            h.visible = False
            return
        h.points = np.stack([pts[:-1], pts[1:]], axis=1)
        h.visible = True
