"""The 3D scene: floor with compass and scale, a static body, the arm, joints, sensors, the truth ghost,
the A/B comparison ghost, the one-sensor view, wrist trail and a latency probe.

Every node is added once in :class:`ArmScene`'s constructor; :meth:`ArmScene.update` only assigns
``position``/``wxyz``/``visible`` (and the trail's points), so a frame costs a few small messages. What
changes rarely (the facing direction at calibration, the switch between the arm and the one-sensor
view) is assigned only when it changes.

The shapes (meshes, wire cages, boards, the scale bar, where labels go, the trail's buffer) are built by
:mod:`agof_viz.viewer.geometry`; this module puts them in the viser scene and moves them.

World: ENU (x east, y north, z up), viser's z-up world; z = 0 is the floor. The shoulder stands at
``SHOULDER`` = (0, 0, 1.4). The roots ``/arm``, ``/joints``, ``/sensors``, ``/ghost`` and ``/compare``
are empty frames placed at the shoulder, and so is the ``/trail`` node, so their children (and the
trail's points) carry ``Snapshot.positions`` unchanged (shoulder-relative ENU metres): world = local +
(0, 0, 1.4).

Node names (stable: browser tests read them as ``window.__viserMutable.nodeRefFromName[name]``):

======================================  ================================================================
``/ground``                             grid in the floor plane, 0.25 m cells, 1 m sections
``/compass``, ``/compass/E|N|U``        ENU axes on the floor (east red, north green, up blue), each
                                        tip labelled (``/compass/label_E|N|U``, "E", "N (magnetic)",
                                        "U"); placed beside the subject's feet
``/body``                               frame at the shoulder, ``wxyz`` = body → ENU of the facing
                                        direction (north before calibration; at calibration the one
                                        the frame's humerus and shoulder angles give), static otherwise
``/body/figure``, ``/body/face``        grey torso, head, left arm and legs; nose, eyes and feet (the
                                        front); hidden in the one-sensor view
``/body/scale``, ``/body/scale/label``  a 1 m scale bar on the floor beside the subject ("1 m")
``/legend``                             "magenta wire = truth (reference)": shown with either ghost
``/legend_compare``                     "teal wire = <compare_label> (A/B)", just below: shown with
                                        either comparison ghost
``/legend_trail``                       "orange line = wrist path (last 2 s)", below: shown with the
                                        trail
``/arm/upper_arm``                      segment meshes: origin at the proximal joint (shoulder, elbow,
``/arm/forearm``, ``/arm/hand``         wrist), ``wxyz`` = the segment → ENU quaternion (the hand
                                        follows the forearm), local −Y along the segment, ``scale``
                                        (1, L, 1) for the segment length L
``/joints/shoulder|elbow|wrist``        spheres at the joint positions
``/sensors/<id>`` (0, 1)                axes (x red, y green, z blue) with ``wxyz`` = the sensor's
                                        quaternion; hidden while the snapshot has no such sensor
``/sensors/<id>/board``, ``/label``     the (amber) board mesh and the sensor's name, children of the
                                        axes; the label sits beside the board, away from the body's
                                        midline as the initial camera sees it (:func:`label_offset`)
``/ghost/upper_arm|forearm|hand``       truth arm from ``truth_positions``: thin magenta wire cages a
                                        little wider than the arm (lines, no surfaces: the arm's colours
                                        show through); ``visible`` is False without truth or with
                                        ``ghost_visible`` off
``/compare/upper_arm|forearm|hand``     the A/B arm (a second filter on the same samples) from
                                        ``compare_positions`` and ``compare_segments``: thin teal wire
                                        cages, the truth ghost's construction a little wider; ``visible``
                                        is False without them or with ``compare_visible`` off
``/solo``, ``/solo/board``,             the one-sensor view (a frame with exactly one sensor, e.g. a
``/solo/label``                         BROAD trial): that sensor's axes and board, large, at the
                                        shoulder; the arm, joints, body and trail are hidden
``/solo_ghost``                         the reference orientation (``SensorView.truth``) there, as a
                                        magenta wire board; hidden without truth or with the ghost off
``/solo_compare``                       the second filter's orientation there (``SensorView.compare``)
                                        as a slightly larger teal wire board; hidden without it or with
                                        ``compare_visible`` off
``/trail``                              line segments through the wrist positions of the last
                                        ``TRAIL_SECONDS`` (source time) to the wrist of now; hidden
                                        with fewer than 2 points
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

Sensor boards sit on the skin, drawn ``BOARD_SCALE`` times their real size so they read at the default
camera: at 55 % down the upper arm and 62 % down the forearm (the simulator mounts the forearm board at
80 %, where the wrist sphere would cover the enlarged board), moved out along the board's own +z (boards
are worn z out of the skin) by the mesh radius there, so they show both where and how each board is
worn.

Camera: the initial camera (``server.initial_camera``: new clients and "Reset View") looks at the
subject from the front and to its right, a little above (the face and front show, the tracked right arm
on the viewer's left, clear of the torso), framing the arm and torso; it turns with the facing
direction. No node casts a shadow (the floor caught the arm's alone, a grey smudge).

Before any data (no filter yet, empty ``positions``) the arm hangs in the anatomical pose facing north.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import numpy.typing as npt
import viser

from agof_viz import quaternion as qt
from agof_viz.core import FORE, UPPER
from agof_viz.limb import UpperLimb, body_frame
from agof_viz.pipeline import Frame, SensorView, Snapshot
from agof_viz.viewer.geometry import (
    BOARD,
    SIDE,
    Trail,
    box_edges,
    figure_meshes,
    ghost_cage,
    glb_bytes,
    label_offset,
    scale_bar,
)

FloatArray = npt.NDArray[np.float64]

ASSETS = Path(__file__).resolve().parents[2] / "assets"
SHOULDER = (0.0, 0.0, 1.4)
"""World position of the shoulder (m): a standing adult's, so the hanging hand stays above the floor."""
TRAIL_SECONDS = 2.0

SEGMENTS: tuple[tuple[str, str, str, str], ...] = (
    ("upper_arm", "humerus", "shoulder", "elbow"),
    ("forearm", "forearm", "elbow", "wrist"),
    ("hand", "forearm", "wrist", "hand"),
)
"""Mesh name, orientation (``Snapshot.segments`` key), proximal and distal joint."""
JOINTS = {"shoulder": 0.056, "elbow": 0.047, "wrist": 0.036}
"""Joint → sphere radius (m): wider than the segment meshes there, so the joints show."""
GHOST_COLOR = (225, 40, 190)
"""Magenta: no axis, arm, board or body colour is near it."""
GHOST_CAGES: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {
    "upper_arm": ((0.056, 0.056), (0.047, 0.047)),
    "forearm": ((0.047, 0.047), (0.037, 0.037)),
    "hand": ((0.024, 0.052), (0.022, 0.05)),
}
"""Ghost wire cage per segment: (x, z) half-widths (m) at the proximal and the distal end, ≈ 1.25× the
arm's, so the cage's lines stand clear of the arm's surface when estimate and truth agree."""
COMPARE_COLOR = (20, 190, 200)
"""Teal: the A/B comparison ghost (a second filter on the same samples), apart from magenta and the
amber boards, orange trail and grey arm."""
COMPARE_WIDEN = 1.15
"""The comparison cage is this much wider than the truth cage, so both show where they coincide."""
MOUNTS: dict[int, tuple[str, str, float, float]] = {UPPER: ("shoulder", "elbow", 0.55, 0.043),
                                                    FORE: ("elbow", "wrist", 0.62, 0.034)}
"""Sensor id → (proximal, distal joint, fraction along the segment, mesh radius there (m) + a little)."""
BOARD_SCALE = 1.6
"""Boards on the arm are drawn this many times their size (6.4 × 4.8 × 1.6 cm)."""
SOLO_SCALE = 5.0
"""The one-sensor view's board: 20 × 15 × 5 cm."""
AXES_LENGTH = 0.12
SOLO_AXES_LENGTH = 0.3
SOLO_LABEL_HEIGHT = 0.2
"""The one-sensor view's name sits this far (m) above the board's centre."""
BODY_COLOR = (178, 182, 192)
FACE_COLOR = (95, 98, 110)
CAMERA_BEARING = 42.0
"""Degrees from the subject's forward direction towards its right (90 = from the right side): in front
of the subject and to its right, so the face and front show, with the tracked right arm on the viewer's
left, clear of the torso."""
CAMERA_ELEVATION = 12.0
CAMERA_DISTANCE = 2.6
CAMERA_FOV = 45.0
CAMERA_TARGET = (0.05, -0.45, -0.36)
"""Body frame (m from the shoulder: forward, up, right): the middle of the arm and torso, shifted to the
subject's left so the figure clears the control panel on the right of the page."""
TRAIL_COLOR = (240, 150, 40)
TRAIL_LEGEND = f"orange line = wrist path (last {TRAIL_SECONDS:g} s)"
_Y = np.array([0.0, 1.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])
_X = np.array([1.0, 0.0, 0.0])


def _finite(*arrays: FloatArray) -> bool:
    return all(bool(np.all(np.isfinite(a))) for a in arrays)


def compare_legend(label: str) -> str:
    """The A/B ghost's legend line."""
    return f"teal wire = {label or 'second filter'} (A/B)"


_REST_Q = body_frame(0.0)
"""The anatomical pose facing north: every segment's frame is the body frame."""


class _WireArm:
    """A ghost arm: one thin wire cage per segment under its root frame (at the shoulder), posed from joint
    positions; used for the truth ghost and for the A/B comparison ghost."""

    def __init__(self, sc: viser.SceneApi, root: str, color: tuple[int, int, int],
                 scales: dict[str, tuple[float, float, float]], widen: float = 1.0,
                 thickness: float = 2.0) -> None:
        sc.add_frame(root, show_axes=False, position=SHOULDER)
        self.handles: dict[str, viser.LineSegmentsHandle] = {}
        for name, *_ in SEGMENTS:
            r0, r1 = GHOST_CAGES[name]
            cage = ghost_cage((r0[0] * widen, r0[1] * widen), (r1[0] * widen, r1[1] * widen))
            self.handles[name] = sc.add_line_segments(f"{root}/{name}", cage, color, thickness=thickness,
                                                      thickness_units="screen", scale=scales[name],
                                                      visible=False)
        self._visible = False
        self.wanted = True  # its toggle (ghost_visible / compare_visible)
        self.present = False  # the last arm frame had valid positions for it

    @staticmethod
    def valid(pos: dict[str, FloatArray] | None) -> bool:
        return pos is not None and all(k in pos for k in ("shoulder", "elbow", "wrist", "hand")) \
            and _finite(*pos.values())

    def set_scale(self, name: str, scale: tuple[float, float, float]) -> None:
        self.handles[name].scale = scale

    def set_visible(self, visible: bool) -> None:
        if visible != self._visible:
            self._visible = visible
            for h in self.handles.values():
                h.visible = visible

    def place(self, pos: dict[str, FloatArray], seg: dict[str, FloatArray]) -> None:
        """Each cage at its proximal joint, ``seg``'s orientation turned so its −Y runs to the distal
        joint (a no-op when ``seg`` already poses ``pos``)."""
        for name, orient, prox, dist in SEGMENTS:
            h = self.handles[name]
            d = pos[dist] - pos[prox]
            n = float(np.linalg.norm(d))
            q = seg[orient]
            if n > 1e-9:
                q = qt.multiply(qt.between_vectors(-qt.rotate(q, _Y), d / n), q)
            h.position = pos[prox]
            h.wxyz = q


class _Body:
    """The static figure and the floor compass, together because the facing direction turns both."""

    def __init__(self, sc: viser.SceneApi, side: str) -> None:
        self.compass: viser.FrameHandle = sc.add_frame("/compass", show_axes=False)
        for axis, tip, color, text in (("E", (0.4, 0.0, 0.0), (210, 40, 40), "E"),
                                       ("N", (0.0, 0.4, 0.0), (40, 160, 60), "N (magnetic)"),
                                       ("U", (0.0, 0.0, 0.4), (40, 80, 210), "U")):
            sc.add_arrows(f"/compass/{axis}", np.array([[[0.0, 0.0, 0.004], tip]]), color,
                          shaft_radius=0.008, head_radius=0.022, head_length=0.06)
            sc.add_label(f"/compass/label_{axis}", text, position=np.array(tip) * 1.18 + (0.0, 0.0, 0.004),
                         anchor="center-center", font_screen_scale=1.1)

        self.frame: viser.FrameHandle = sc.add_frame("/body", show_axes=False, position=SHOULDER)
        figure, face = figure_meshes(side)
        sc.add_mesh_simple("/body/figure", figure.vertices, figure.faces, color=BODY_COLOR,
                           cast_shadow=False, receive_shadow=False)
        sc.add_mesh_simple("/body/face", face.vertices, face.faces, color=FACE_COLOR, flat_shading=True,
                           cast_shadow=False, receive_shadow=False)
        # the scale bar on the floor beside the subject, along its forward direction
        sc.add_line_segments("/body/scale", scale_bar(), (30, 30, 30), thickness=3.0,
                             thickness_units="screen",
                             position=(-0.8, -SHOULDER[2] + 0.003, -1.2 if side == "right" else 1.2))
        sc.add_label("/body/scale/label", "1 m (grid 0.25 m)", position=(0.5, 0.05, 0.0),
                     anchor="bottom-center", font_screen_scale=1.0)

    def face(self, degrees: float, side: str) -> None:
        """Turn the body to the compass bearing ``degrees``; the compass goes on the floor in front of the
        subject and to its right (the viewer's left), clear of the feet and of the page's panel."""
        body = body_frame(degrees)
        self.frame.wxyz = body
        shoulder = np.array(SHOULDER)
        s = 1.0 if side == "right" else -1.0
        self.compass.position = shoulder + qt.rotate(body, (0.75, -SHOULDER[2], 0.45 * s))


class _Legends:
    """The legend lines (truth, A/B, trail), together so they stack without gaps under the camera's slots."""

    def __init__(self, sc: viser.SceneApi) -> None:
        self.truth = sc.add_label("/legend", "magenta wire = truth (reference)", anchor="center-right",
                                  visible=False)
        self.compare = sc.add_label("/legend_compare", compare_legend(""), anchor="center-right",
                                    visible=False)
        self.trail = sc.add_label("/legend_trail", TRAIL_LEGEND, anchor="center-right", visible=False)
        self.slots: list[FloatArray] = []  # where the 1st, 2nd, 3rd line on view go (set with the camera)
        self.label = ""  # the comparison's name in the A/B line

    @property
    def lines(self) -> tuple[str, ...]:
        return tuple(h.text for h in (self.truth, self.compare, self.trail) if h.visible)

    def move(self, slots: list[FloatArray]) -> None:
        self.slots = slots
        self.stack()

    def stack(self) -> None:
        """The legend lines on view one under the other, without gaps (assigned only when they move)."""
        shown = [h for h in (self.truth, self.compare, self.trail) if h.visible]
        for h, at in zip(shown, self.slots, strict=False):
            if not np.array_equal(h.position, at):
                h.position = at

    def set_compare_label(self, label: str) -> None:
        if label != self.label:
            self.label = label
            self.compare.text = compare_legend(label)


class _Arm:
    """The arm's segment meshes, joint spheres and lengths: posed, scaled and hidden together."""

    def __init__(self, segments: dict[str, viser.GlbHandle], joints: dict[str, viser.IcosphereHandle],
                 lengths: dict[str, float]) -> None:
        self.segments = segments
        self.joints = joints
        self.lengths = lengths
        self.posed = False  # the last snapshot had a pose (otherwise the rest pose shows)

    def scale(self, name: str) -> tuple[float, float, float]:
        return (1.0, self.lengths[name], 1.0)

    def rest_pose(self) -> tuple[dict[str, FloatArray], dict[str, FloatArray]]:
        q = _REST_Q
        down = -qt.rotate(q, _Y)
        elbow = self.lengths["upper_arm"] * down
        wrist = elbow + self.lengths["forearm"] * down
        pos = {"shoulder": np.zeros(3), "elbow": elbow, "wrist": wrist,
               "hand": wrist + self.lengths["hand"] * down}
        return pos, {"humerus": q, "forearm": q}

    def set_visible(self, visible: bool) -> None:
        for h in (*self.segments.values(), *self.joints.values()):
            h.visible = visible

    def place(self, pos: dict[str, FloatArray], seg: dict[str, FloatArray]) -> None:
        for name, orient, prox, _ in SEGMENTS:
            h = self.segments[name]
            h.position = pos[prox]
            h.wxyz = seg[orient]
        for j, h in self.joints.items():
            h.position = pos[j]


class _Sensors:
    """The arm's sensors (axes with board, label, shown name per mounted id), placed together each frame."""

    def __init__(self, sc: viser.SceneApi, board: bytes) -> None:
        self.frames: dict[int, viser.FrameHandle] = {}
        self.labels: dict[int, viser.LabelHandle] = {}
        self.names: dict[int, str] = {}
        for sid in MOUNTS:
            self.frames[sid] = sc.add_frame(f"/sensors/{sid}", axes_length=AXES_LENGTH, axes_radius=0.004,
                                            origin_radius=0.006, visible=False)
            sc.add_glb(f"/sensors/{sid}/board", board, scale=BOARD_SCALE, cast_shadow=False)
            self.labels[sid] = sc.add_label(f"/sensors/{sid}/label", f"sensor {sid}", anchor="center-center",
                                            font_screen_scale=1.0)

    def hide(self) -> None:
        for h in self.frames.values():
            h.visible = False

    def place(self, snap: Frame | Snapshot, pos: dict[str, FloatArray], facing: float, view: FloatArray,
              side: str) -> None:
        """Each board on the skin of its segment; its label beside it, off the body as the camera (line of
        sight ``view``) sees it; hidden without a (finite) orientation."""
        for sid, frame in self.frames.items():
            sensor = snap.sensors.get(sid)
            if sensor is None or not _finite(sensor.quat):
                frame.visible = False
                continue
            prox, dist, frac, radius = MOUNTS[sid]
            q = sensor.quat
            axis_point = pos[prox] + frac * (pos[dist] - pos[prox])
            frame.position = axis_point + (radius + BOARD_SCALE * BOARD[2] / 2.0) * qt.rotate(q, _Z)
            frame.wxyz = q
            frame.visible = True
            offset = label_offset(body_frame(facing), frame.position, view, side)
            self.labels[sid].position = qt.rotate_inverse(q, offset)
            if self.names.get(sid) != sensor.name:
                self.names[sid] = sensor.name
                self.labels[sid].text = sensor.name


class _SoloView:
    """The one-sensor view's nodes and state (board, name, truth and A/B boards), shown instead of the arm."""

    def __init__(self, sc: viser.SceneApi, board: bytes) -> None:
        self.frame = sc.add_frame("/solo", axes_length=SOLO_AXES_LENGTH, axes_radius=0.008,
                                  origin_radius=0.012, position=SHOULDER, visible=False)
        sc.add_glb("/solo/board", board, scale=SOLO_SCALE)
        self.label = sc.add_label("/solo/label", "sensor", anchor="bottom-center", font_screen_scale=1.1)
        self.ghost = sc.add_line_segments(
            "/solo_ghost", box_edges((1.08 * SOLO_SCALE * BOARD[0], 1.08 * SOLO_SCALE * BOARD[1],
                                      1.08 * SOLO_SCALE * BOARD[2])),
            GHOST_COLOR, thickness=2.5, thickness_units="screen", position=SHOULDER, visible=False)
        self.compare = sc.add_line_segments(
            "/solo_compare", box_edges((1.16 * SOLO_SCALE * BOARD[0], 1.16 * SOLO_SCALE * BOARD[1],
                                        1.16 * SOLO_SCALE * BOARD[2])),
            COMPARE_COLOR, thickness=2.0, thickness_units="screen", position=SHOULDER, visible=False)
        self.name = ""
        self.truth_ok = False  # the last frame had a (finite) reference orientation
        self.compare_ok = False  # ... and a second filter's

    def hide(self) -> None:
        self.frame.visible = False
        self.truth_ok = False
        self.compare_ok = False

    def place(self, view: SensorView) -> None:
        """The board, its name, and the truth and A/B boards' orientations (their visibility is the
        scene's, with the toggles)."""
        ok = _finite(view.quat)
        self.frame.visible = ok
        if ok:
            self.frame.wxyz = view.quat
            # the name above the board whatever its orientation: a world offset, in the board's frame
            self.label.position = qt.rotate_inverse(view.quat, (0.0, 0.0, SOLO_LABEL_HEIGHT))
        if self.name != view.name:
            self.name = view.name
            self.label.text = view.name
        truth = view.truth
        self.truth_ok = truth is not None and _finite(truth)
        if self.truth_ok:
            self.ghost.wxyz = truth
        compare = getattr(view, "compare", None)
        self.compare_ok = compare is not None and _finite(compare)
        if self.compare_ok:
            self.compare.wxyz = compare


class _WristTrail:
    """The wrist trail's buffer (source time) and its line, so one object owns what the trail draws."""

    def __init__(self, sc: viser.SceneApi) -> None:
        self.buffer = Trail()
        self.handle = sc.add_line_segments("/trail", np.zeros((1, 2, 3)), TRAIL_COLOR, thickness=0.006,
                                           position=SHOULDER, visible=False)

    def place(self, t: float, wrist: FloatArray | None) -> bool | None:
        """The wrist's path of the last seconds, ending at the wrist of now (a slow drift adds no point,
        and the line must not stop short of the hand). Returns whether it shows when that changed (the
        legend follows), else None."""
        if wrist is not None and math.isfinite(t):
            self.buffer.push(t, wrist)
        pts = self.buffer.window(t, TRAIL_SECONDS) if math.isfinite(t) else np.zeros((0, 3))
        if wrist is not None and len(pts) and np.linalg.norm(pts[-1] - wrist) > 0.0:
            pts = np.concatenate([pts, wrist[None, :]])
        h = self.handle
        if len(pts) < 2:
            if h.visible:
                h.visible = False
                return False
            return None
        h.points = np.stack([pts[:-1], pts[1:]], axis=1)
        if not h.visible:
            h.visible = True
            return True
        return None


class ArmScene:
    """The arm and its sensors in a viser scene, moved by :meth:`update` from pipeline snapshots."""

    def __init__(self, server: viser.ViserServer, assets: Path | None = None,
                 lengths: dict[str, float] | None = None, side: str = SIDE) -> None:
        assets = ASSETS if assets is None else Path(assets)
        limb = UpperLimb()
        self._server = server
        self._side = side
        arm_lengths = {"upper_arm": limb.upper_arm_length, "forearm": limb.forearm_length,
                       "hand": limb.hand_length, **(lengths or {})}
        self._last_seq: int | None = None
        self._run: int | None = None
        self._calibrated = False
        self._solo: bool | None = None  # None: not decided yet (the first update decides)
        self._facing = math.nan
        sc = server.scene

        # no shadow catcher: the arm cast a lone grey smudge on the floor (the static body casts none)
        sc.add_grid("/ground", width=4.0, height=4.0, plane="xy", cell_size=0.25, section_size=1.0,
                    position=(0.0, 0.0, 0.0), shadow_opacity=0.0)
        self._body = _Body(sc, side)
        self._legends = _Legends(sc)

        for root in ("arm", "joints", "sensors"):
            sc.add_frame(f"/{root}", show_axes=False, position=SHOULDER)
        glbs = {name: glb_bytes(assets, name) for name in ("upper_arm", "forearm", "hand", "sensor_board")}

        scales = {name: (1.0, arm_lengths[name], 1.0) for name, *_ in SEGMENTS}
        segments = {name: sc.add_glb(f"/arm/{name}", glbs[name], scale=scales[name], cast_shadow=False)
                    for name, *_ in SEGMENTS}
        self._truth_wire = _WireArm(sc, "/ghost", GHOST_COLOR, scales)
        self._compare_wire = _WireArm(sc, "/compare", COMPARE_COLOR, scales, widen=COMPARE_WIDEN,
                                      thickness=1.5)
        joints = {j: sc.add_icosphere(f"/joints/{j}", radius=r, color=(60, 60, 70), subdivisions=3,
                                      receive_shadow=False)
                  for j, r in JOINTS.items()}
        self._arm = _Arm(segments, joints, arm_lengths)
        self._sensors = _Sensors(sc, glbs["sensor_board"])
        self._solo_view = _SoloView(sc, glbs["sensor_board"])
        self._trail = _WristTrail(sc)
        self._probe = sc.add_frame("/latency_probe", show_axes=False)
        self._arm.place(*self._arm.rest_pose())
        self.facing = 0.0

    # --- public ---------------------------------------------------------------------------------
    @property
    def ghost_visible(self) -> bool:
        """Whether the ghost (truth) arm, or board in the one-sensor view, is shown when there is truth."""
        return self._truth_wire.wanted

    @ghost_visible.setter
    def ghost_visible(self, value: bool) -> None:
        self._truth_wire.wanted = bool(value)
        self._show_ghost()

    @property
    def compare_visible(self) -> bool:
        """Whether the comparison (A/B) ghost arm, or board in the one-sensor view, is shown when the frame
        has a second filter's estimate."""
        return self._compare_wire.wanted

    @compare_visible.setter
    def compare_visible(self, value: bool) -> None:
        self._compare_wire.wanted = bool(value)
        self._show_ghost()

    @property
    def legends(self) -> tuple[str, ...]:
        """The legend lines the scene shows now (one per ghost on view), as sent to the browsers."""
        return self._legends.lines

    @property
    def facing(self) -> float:
        """Compass bearing (degrees, 0 = north, 90 = east) the body faces; set at each calibration from the
        frame, north before; assignable (e.g. the pipeline's ``facing``)."""
        return self._facing

    @facing.setter
    def facing(self, degrees: float) -> None:
        degrees = float(degrees) % 360.0
        if not math.isfinite(degrees) or abs((degrees - self._facing + 180.0) % 360.0 - 180.0) < 0.5:
            return
        self._facing = degrees
        self._body.face(degrees, self._side)
        self._aim_camera()

    def set_lengths(self, upper_arm: float, forearm: float, hand: float) -> None:
        """Segment lengths (m) for the meshes' scale; positions keep coming from the snapshots."""
        arm = self._arm
        for name, v in (("upper_arm", upper_arm), ("forearm", forearm), ("hand", hand)):
            if not (math.isfinite(v) and 0.0 < v < 2.0):
                raise ValueError(f"{name} must be a length in metres (0–2 m), got {v!r}")
            arm.lengths[name] = float(v)
            arm.segments[name].scale = arm.scale(name)
            self._truth_wire.set_scale(name, arm.scale(name))
            self._compare_wire.set_scale(name, arm.scale(name))
        if not arm.posed:
            arm.place(*arm.rest_pose())

    def update(self, snap: Frame | Snapshot) -> None:
        """Apply one frame (nothing to do for a seq already shown); a new run starts a new trail. A frame
        with exactly one sensor shows the one-sensor view (no arm)."""
        if snap.seq == self._last_seq:
            return
        self._last_seq = snap.seq
        new_run = snap.run != self._run
        if new_run:
            self._run = snap.run
            self._trail.buffer.clear()
        self._set_solo(len(snap.sensors) == 1)
        if self._solo:
            self._place_solo(snap)
            self._probe.position = (snap.arrival_wall % 1000.0, float(snap.seq % 10000), 0.0)
            return
        pos, seg = snap.positions, snap.segments
        live = all(k in pos for k in ("shoulder", "elbow", "wrist", "hand")) and all(
            k in seg for k in ("humerus", "forearm")) and _finite(*pos.values(), *seg.values())
        self._arm.posed = live
        if snap.calibrated != self._calibrated or (new_run and snap.calibrated):
            # the pose jumps at calibration: start a new trail; the body turns to the calibrated facing
            self._calibrated = snap.calibrated
            self._trail.buffer.clear()
            facing = snap.facing if snap.calibrated else None
            self.facing = 0.0 if facing is None else facing
        if not live:
            pos, seg = self._arm.rest_pose()
        self._arm.place(pos, seg)
        self._sensors.place(snap, pos, self._facing, self._view, self._side)
        self._place_ghost(snap.truth_positions, seg)
        self._place_compare(snap, seg)
        self._place_trail(snap.t, pos["wrist"] if live else None)
        self._probe.position = (snap.arrival_wall % 1000.0, float(snap.seq % 10000), 0.0)

    # --- internals -------------------------------------------------------------------------------
    def _aim_camera(self) -> None:
        """The initial camera (new clients and "Reset View"; a connected view is not moved): from the
        subject's right, a little behind and above, on the arm and torso; on the board in the one-sensor
        view."""
        body = body_frame(self._facing)
        s = 1.0 if self._side == "right" else -1.0
        b, e = math.radians(CAMERA_BEARING), math.radians(CAMERA_ELEVATION)
        view = (math.cos(e) * math.cos(b), math.sin(e), s * math.cos(e) * math.sin(b))
        if self._solo:
            target, distance = np.array(SHOULDER) + (0.0, 0.0, -0.3), 1.9
        else:
            target = np.array(SHOULDER) + qt.rotate(body, np.array(CAMERA_TARGET) * (1.0, 1.0, s))
            distance = CAMERA_DISTANCE
        # the legend beside the board, else above the subject's other shoulder (right-aligned there, clear
        # of the tracked arm); the A/B and trail lines below it
        legend = (-0.2, 0.05, 0.0) if self._solo else (0.0, 0.36, 0.1 * s)
        self._legends.move([np.array(SHOULDER) + qt.rotate(body, np.add(legend, (0.0, -0.045 * k, 0.0)))
                            for k in range(3)])
        cam = self._server.initial_camera
        cam.look_at = target
        cam.position = target + distance * qt.rotate(body, view)
        self._view = qt.rotate(body, np.asarray(view, dtype=np.float64))
        cam.fov = math.radians(CAMERA_FOV)
        cam.up = (0.0, 0.0, 1.0)

    def _set_solo(self, solo: bool) -> None:
        """Switch between the arm (with body) and the one-sensor view; only assigns when it changes."""
        if solo == self._solo:
            return
        self._solo = solo
        self._arm.set_visible(not solo)
        self._body.frame.visible = not solo
        if solo:
            self._sensors.hide()
            self._trail.handle.visible = self._legends.trail.visible = False
            self._truth_wire.present = False
            self._compare_wire.present = False
        else:
            self._solo_view.hide()
        self._show_ghost()
        self._aim_camera()

    def _show_ghost(self) -> None:
        """Each ghost (arm, or board in the one-sensor view) and its legend line: shown when wanted and
        present."""
        solo = bool(self._solo)
        view, legends = self._solo_view, self._legends
        for wire, board, ok, legend in ((self._truth_wire, view.ghost, view.truth_ok, legends.truth),
                                        (self._compare_wire, view.compare, view.compare_ok, legends.compare)):
            arm = wire.wanted and wire.present and not solo
            wire.set_visible(arm)
            on = wire.wanted and ok and solo
            board.visible = on
            legend.visible = arm or on
        legends.stack()

    def _place_solo(self, snap: Frame | Snapshot) -> None:
        self._solo_view.place(next(iter(snap.sensors.values())))
        if self._solo_view.compare_ok:
            self._legends.set_compare_label(getattr(snap, "compare_label", "") or "")
        self._show_ghost()

    def _place_ghost(self, truth: dict[str, FloatArray] | None, seg: dict[str, FloatArray]) -> None:
        """The truth arm: the estimate's segment orientations turned to run along the true segments."""
        wire = self._truth_wire
        wire.present = _WireArm.valid(truth)
        if wire.present and wire.wanted:
            wire.place(truth, seg)  # type: ignore[arg-type]
        self._show_ghost()

    def _place_compare(self, snap: Frame | Snapshot, seg: dict[str, FloatArray]) -> None:
        """The A/B arm from the second filter's positions and segments (the estimate's where it has none)."""
        pos = getattr(snap, "compare_positions", None)
        wire = self._compare_wire
        wire.present = _WireArm.valid(pos)
        if wire.present and wire.wanted:
            cseg = getattr(snap, "compare_segments", None) or {}
            cseg = {k: cseg[k] if k in cseg and _finite(cseg[k]) else seg[k] for k in ("humerus", "forearm")}
            wire.place(pos, cseg)  # type: ignore[arg-type]
            self._legends.set_compare_label(getattr(snap, "compare_label", "") or "")
        self._show_ghost()

    def _place_trail(self, t: float, wrist: FloatArray | None) -> None:
        """The wrist trail, said in the legend while it shows."""
        shown = self._trail.place(t, wrist)
        if shown is not None:
            self._legends.trail.visible = shown
            self._legends.stack()
