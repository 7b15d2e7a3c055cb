"""The scene's plain geometry: the body's meshes, the wire cages, boards and scale bar as line segments,
where a sensor's label goes, and the wrist trail's ring buffer.

Why apart: shapes and numbers only (numpy and trimesh, no viser), so :mod:`agof_viz.viewer.scene` is the
viser scene alone and each shape can be checked without a server.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import numpy.typing as npt
import trimesh

from agof_viz import quaternion as qt

FloatArray = npt.NDArray[np.float64]

TRAIL_CAPACITY = 256
"""Ring buffer size: 2 s at up to 128 updates a second (the app pushes ≤ 60)."""
TRAIL_MIN_STEP = 0.001
"""A wrist move shorter than this (m) adds no trail point: a still arm lets its trail fade out."""
BOARD = (0.04, 0.03, 0.01)
"""The board mesh's size (m): x, y, z (z through the board)."""
LABEL_OFFSET = 0.12
"""Sensor labels sit this far (m) beside their board, away from the body's midline (see
:func:`label_offset`), so they follow the board and never cover it or its axes …"""
LABEL_CLEAR = 0.26
"""… and at least this far (m) from the midline across the line of sight: clear of the torso (29 cm wide)
and the legs, with room for the label's half width."""
TORSO_AXIS = -0.19
"""The body's midline, in the body frame's z (m from the tracked right shoulder; mirrored on the left)."""
SIDE = "right"


def glb_bytes(assets: Path, name: str) -> bytes:
    """The asset's bytes; a plain capsule when the file is missing (an install without ``assets/``)."""
    path = assets / f"{name}.glb"
    if path.is_file():
        return path.read_bytes()
    if name == "sensor_board":
        mesh = trimesh.creation.box(extents=BOARD)
    else:
        mesh = trimesh.creation.capsule(height=1.0, radius=0.04, count=[12, 6])
        mesh.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [1.0, 0.0, 0.0]))
        mesh.apply_translation((0.0, -0.5, 0.0))
    return mesh.export(file_type="glb")


def _upright(mesh: trimesh.Trimesh, centre: tuple[float, float, float],
             scale: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> trimesh.Trimesh:
    """A trimesh primitive made along z turned to run along the body's y (up), scaled, then moved."""
    mesh.apply_transform(trimesh.transformations.rotation_matrix(-math.pi / 2, [1.0, 0.0, 0.0]))
    mesh.apply_scale(scale)
    mesh.apply_translation(centre)
    return mesh


def figure_meshes(side: str = SIDE) -> tuple[trimesh.Trimesh, trimesh.Trimesh]:
    """The static body in the body frame (x forward, y up, z right; the tracked shoulder at the origin,
    the floor at y = −1.4): torso, neck, head, the other arm and the legs; and the front's features
    (nose, eyes, feet), so front and back, left and right read at a glance. Simple primitives."""
    s = 1.0 if side == "right" else -1.0
    mid = -0.19 * s  # the body's midline: the tracked shoulder is 19 cm to its side
    parts = [
        _upright(trimesh.creation.capsule(height=0.34, radius=0.1, count=[16, 8]), (0.0, -0.27, mid),
                 (1.0, 1.0, 1.45)),  # torso, 20 cm deep, 29 cm wide, 54 cm tall
        _upright(trimesh.creation.cylinder(radius=0.05, height=0.14, sections=12), (0.0, 0.07, mid)),
        trimesh.creation.icosphere(subdivisions=2, radius=0.1).apply_translation((0.0, 0.22, mid)),
        _upright(trimesh.creation.capsule(height=0.62, radius=0.04, count=[12, 6]),
                 (0.0, -0.33, mid * 2.0)),  # the other (untracked) arm, hanging
    ]
    for dz in (-0.09, 0.09):
        parts.append(_upright(trimesh.creation.capsule(height=0.76, radius=0.065, count=[12, 6]),
                              (0.0, -0.96, mid + dz)))
    figure = trimesh.util.concatenate(parts)
    front = [trimesh.creation.icosphere(subdivisions=1, radius=0.024).apply_scale((1.3, 1.0, 1.0))
             .apply_translation((0.1, 0.2, mid))]
    for dz in (-0.036, 0.036):
        front.append(trimesh.creation.icosphere(subdivisions=1, radius=0.013)
                     .apply_translation((0.088, 0.245, mid + dz)))
    for dz in (-0.09, 0.09):
        foot = trimesh.creation.box(extents=(0.26, 0.06, 0.1))
        front.append(foot.apply_translation((0.07, -1.37, mid + dz)))
    return figure, trimesh.util.concatenate(front)


def _ring(cx: float, cz: float, y: float, n: int = 16) -> FloatArray:
    a = np.linspace(0.0, 2.0 * math.pi, n + 1)
    p = np.stack([cx * np.cos(a), np.full_like(a, y), cz * np.sin(a)], axis=1)
    return np.stack([p[:-1], p[1:]], axis=1)


def ghost_cage(r0: tuple[float, float], r1: tuple[float, float], lines: int = 8) -> FloatArray:
    """Line segments (k, 2, 3) of a wire cage over a unit-length segment along −Y from the origin: rings
    at both ends and in the middle, ``lines`` lines along it; (x, z) half-widths r0 proximal, r1 distal."""
    rm = ((r0[0] + r1[0]) / 2.0, (r0[1] + r1[1]) / 2.0)
    segs = [_ring(*r0, 0.0), _ring(*rm, -0.5), _ring(*r1, -1.0)]
    a = 2.0 * math.pi * (np.arange(lines) + 0.5) / lines
    top = np.stack([r0[0] * np.cos(a), np.zeros(lines), r0[1] * np.sin(a)], axis=1)
    bottom = np.stack([r1[0] * np.cos(a), -np.ones(lines), r1[1] * np.sin(a)], axis=1)
    segs.append(np.stack([top, bottom], axis=1))
    return np.concatenate(segs)


def box_edges(extents: tuple[float, float, float]) -> FloatArray:
    """The 12 edges (12, 2, 3) of a box centred at the origin, plus a stub out of its +x face (the
    board's tab), so a wire board shows which way its x points."""
    h = np.asarray(extents, dtype=np.float64) / 2.0
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64) * h
    edges = [(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]
    segs = [corners[[i, j]] for i, j in edges]
    segs.append(np.array([[h[0], 0.0, 0.0], [h[0] * 1.45, 0.0, 0.0]]))
    return np.stack(segs)


def scale_bar(length: float = 1.0, tick: float = 0.25) -> FloatArray:
    """A bar of ``length`` (m) along x from the origin, with ticks every ``tick`` (longer at the ends)."""
    segs = [np.array([[0.0, 0.0, 0.0], [length, 0.0, 0.0]])]
    n = round(length / tick)
    for k in range(n + 1):
        x = k * tick
        half = 0.05 if k in (0, n) else 0.025
        segs.append(np.array([[x, 0.0, -half], [x, 0.0, half]]))
    return np.stack(segs)


def label_offset(body: FloatArray, board: npt.ArrayLike, view: npt.ArrayLike, side: str = SIDE) -> FloatArray:
    """World offset (m) of a sensor's label from its board, across the line of sight ``view`` (unit, from
    the scene towards the camera): ``LABEL_OFFSET`` further from the body's midline than the board, and at
    least ``LABEL_CLEAR`` from it, at the board's height, so that as the camera sees it the label sits
    beside its board and off the torso, hips and legs in any arm pose (``board``: shoulder-relative ENU,
    ``body``: body → ENU)."""
    s = 1.0 if side == "right" else -1.0
    v = np.asarray(view, dtype=np.float64)
    across = qt.rotate(body, np.array([0.0, 0.0, s]))
    across = across - float(np.dot(across, v)) * v  # the tracked side, as the camera sees it
    n = float(np.linalg.norm(across))
    across = across / n if n > 1e-6 else qt.rotate(body, np.array([0.0, 0.0, s]))
    midline = qt.rotate(body, np.array([0.0, 0.0, TORSO_AXIS * s]))
    c = float(np.dot(np.asarray(board, dtype=np.float64) - midline, across))
    target = max(c + LABEL_OFFSET, LABEL_CLEAR) if c >= 0.0 else min(c - LABEL_OFFSET, -LABEL_CLEAR)
    return (target - c) * across


class Trail:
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
