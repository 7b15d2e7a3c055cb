"""A BVH reader and its forward kinematics, for the tests to read back what :mod:`agof_viz.export.bvh`
writes (nothing in the package reads BVH)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class BvhJoint:
    """One node of a BVH hierarchy; an End Site is named ``<parent>_end`` and has no channels."""

    name: str
    parent: int
    """Index of the parent joint, −1 for the root."""
    offset: FloatArray
    channels: tuple[str, ...]
    end_site: bool = False


@dataclass(frozen=True)
class Bvh:
    """A parsed BVH file: hierarchy (parents before children), frame time and channel values."""

    joints: tuple[BvhJoint, ...]
    frame_time: float
    motion: FloatArray
    """(frames, channels) in hierarchy order."""

    def joint(self, name: str) -> BvhJoint:
        return next(j for j in self.joints if j.name == name)


def _parse_hierarchy(tokens: list[str]) -> list[dict[str, Any]]:
    """ROOT/JOINT/End Site nodes with their OFFSET and CHANNELS, parents before children."""
    joints: list[dict[str, Any]] = []
    stack: list[int] = []
    k = 1
    while k < len(tokens):
        tok = tokens[k]
        if tok in ("ROOT", "JOINT"):
            joints.append({"name": tokens[k + 1], "parent": stack[-1] if stack else -1, "end": False,
                           "offset": np.zeros(3), "channels": ()})
            k += 2
        elif tok == "End" and k + 1 < len(tokens) and tokens[k + 1] == "Site":
            parent = stack[-1]
            joints.append({"name": f"{joints[parent]['name']}_end", "parent": parent, "end": True,
                           "offset": np.zeros(3), "channels": ()})
            k += 2
        elif tok == "{":
            stack.append(len(joints) - 1)
            k += 1
        elif tok == "}":
            stack.pop()
            k += 1
        elif tok == "OFFSET":
            joints[stack[-1]]["offset"] = np.array([float(v) for v in tokens[k + 1:k + 4]], dtype=np.float64)
            k += 4
        elif tok == "CHANNELS":
            n = int(tokens[k + 1])
            joints[stack[-1]]["channels"] = tuple(tokens[k + 2:k + 2 + n])
            k += 2 + n
        else:
            raise ValueError(f"unexpected token {tok!r}")
    if stack:
        raise ValueError("unbalanced braces")
    return joints


def read_bvh(path: str | Path) -> Bvh:
    """Parse a BVH file (HIERARCHY of ROOT/JOINT/End Site with OFFSET and CHANNELS, then MOTION)."""
    p = Path(path)
    head, sep, motion_text = p.read_text(encoding="utf-8").partition("MOTION")
    tokens = head.split()
    if not sep or not tokens or tokens[0] != "HIERARCHY":
        raise ValueError(f"{p}: not a BVH file (HIERARCHY, then MOTION)")
    try:
        joints = _parse_hierarchy(tokens)
    except (IndexError, ValueError) as exc:
        raise ValueError(f"{p}: HIERARCHY not readable ({exc or 'it ends too early'})") from None
    lines = [ln.strip() for ln in motion_text.strip().splitlines()]
    try:
        n_frames = int(lines[0].split(":", 1)[1])
        frame_time = float(lines[1].split(":", 1)[1])
    except (IndexError, ValueError) as exc:
        raise ValueError(f"{p}: MOTION needs 'Frames:' and 'Frame Time:' lines") from exc
    n_ch = sum(len(j["channels"]) for j in joints)
    rows = [[float(v) for v in ln.split()] for ln in lines[2:2 + n_frames] if ln]
    if len(rows) != n_frames or any(len(r) != n_ch for r in rows):
        raise ValueError(f"{p}: expected {n_frames} frames of {n_ch} values")
    bj = tuple(BvhJoint(j["name"], j["parent"], j["offset"], j["channels"], j["end"]) for j in joints)
    return Bvh(bj, frame_time, np.array(rows, dtype=np.float64).reshape(n_frames, n_ch))


def _axis_matrices(axis: str, deg: FloatArray) -> FloatArray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    one, zero = np.ones_like(a), np.zeros_like(a)
    rows = {"X": [[one, zero, zero], [zero, c, -s], [zero, s, c]],
            "Y": [[c, zero, s], [zero, one, zero], [-s, zero, c]],
            "Z": [[c, -s, zero], [s, c, zero], [zero, zero, one]]}[axis]
    return np.moveaxis(np.array(rows), -1, 0)


def forward_kinematics(bvh: Bvh) -> dict[str, FloatArray]:
    """World position (frames, 3) of every joint and End Site, in the file's units: each joint's
    rotation is the product of its rotation channels in the order listed (R = R₁·R₂·R₃, local), its
    position = parent position + parent rotation · (OFFSET + position channels)."""
    n = bvh.motion.shape[0]
    rot: list[FloatArray] = []
    pos: dict[str, FloatArray] = {}
    col = 0
    for j in bvh.joints:
        r = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        local = np.broadcast_to(j.offset, (n, 3)).copy()
        for ch in j.channels:
            v = bvh.motion[:, col]
            col += 1
            axis, kind = ch[0].upper(), ch[1:].lower()
            if kind == "position":
                local[:, "XYZ".index(axis)] += v
            elif kind == "rotation":
                r = r @ _axis_matrices(axis, v)
            else:
                raise ValueError(f"unknown BVH channel {ch!r}")
        if j.parent < 0:
            world_r, world_p = r, local
        else:
            parent_r, parent_p = rot[j.parent], pos[bvh.joints[j.parent].name]
            world_r, world_p = parent_r @ r, parent_p + np.einsum("nij,nj->ni", parent_r, local)
        rot.append(world_r)
        pos[j.name] = world_p
    return pos
