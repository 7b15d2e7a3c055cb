"""Build the viewer's small meshes with trimesh and write them next to this script (safe to re-run).

Segments (``upper_arm.glb``, ``forearm.glb``, ``hand.glb``) have their origin at the proximal joint and
run along −Y for **unit length**: the viewer scales them by (1, L, 1) to the segment length L, so the
cross-section keeps its real size (metres) whatever the length. The rounded ends are drawn as
ellipsoids of height r / L_default in the unit Y direction, so that they come out round at the default
segment lengths (``agof_viz.limb.UpperLimb()``); the joint spheres hide them at other lengths.

``sensor_board.glb``: a 4 × 3 × 1 cm board centred at its origin (x along the 4 cm side, z through the
board) with a red tab sticking out of its +x edge and a dark chip on its +z face, so the board's own
axes can be read from the mesh. The board is amber, a colour none of the axes (red, green, blue), the
arm (blue, teal, skin), the body (grey) or the truth ghost (magenta) uses; the viewer scales it up.

Run: ``python assets/make_meshes.py``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import numpy.typing as npt
import trimesh

HERE = Path(__file__).resolve().parent
SECTIONS = 20  # around the long axis; enough for smooth shading, keeps each file a few kB
DEFAULT_LENGTHS = {"upper_arm": 0.186 * 1.75, "forearm": 0.146 * 1.75, "hand": 0.108 * 1.75}
"""UpperLimb()'s lengths (Winter's fractions of 1.75 m), for which the end caps come out round."""

FloatArray = npt.NDArray[np.float64]
Rgba = tuple[int, int, int, int]


def _material(color: Rgba, roughness: float = 0.65) -> trimesh.visual.TextureVisuals:
    """A plain PBR material of an sRGB colour (glTF's baseColorFactor is linear, so convert it)."""
    linear = [((c / 255.0) ** 2.2) for c in color[:3]] + [color[3] / 255.0]
    mat = trimesh.visual.material.PBRMaterial(baseColorFactor=linear, metallicFactor=0.0,
                                              roughnessFactor=roughness)
    return trimesh.visual.TextureVisuals(material=mat)


def _cap(r: float, h: float, y0: float, down: bool, n: int = 6) -> list[tuple[float, float]]:
    """Quarter ellipse (radius r, height h) from the pole to the rim at y0 (proximal cap) or back."""
    pts = []
    for i in range(n + 1):
        a = 0.5 * math.pi * i / n
        pts.append((r * math.sin(a), y0 + (h * math.cos(a) if not down else -h * math.cos(a))))
    return pts if not down else pts[::-1]


def revolved(profile: list[tuple[float, float]]) -> trimesh.Trimesh:
    """Surface of revolution about Y of a (radius, y) profile running from pole to pole."""
    # revolve() turns a (radius, z) profile about Z; map its Z onto our Y (rotation about X by −90°)
    mesh = trimesh.creation.revolve(np.array(profile), sections=SECTIONS)
    mesh.apply_transform(trimesh.transformations.rotation_matrix(-0.5 * math.pi, [1.0, 0.0, 0.0]))
    mesh.merge_vertices()
    if mesh.volume < 0.0:  # the profile's direction decides the winding: keep normals outward
        mesh.invert()
    return mesh


def tapered_capsule(r0: float, r1: float, length: float, rings: int = 3) -> trimesh.Trimesh:
    """Unit-length tapered capsule along −Y: radius r0 at the proximal joint (origin), r1 at y = −1."""
    top = _cap(r0, r0 / length, 0.0, down=False)
    side = [(r0 + (r1 - r0) * k / rings, -k / rings) for k in range(1, rings)]
    bottom = _cap(r1, r1 / length, -1.0, down=True)
    return revolved(top + side + bottom)


def hand(length: float) -> trimesh.Trimesh:
    """A flattened, box-ish capsule: 3 cm thick along X (palm faces +X), 8.5 cm wide along Z.

    Narrow at the wrist, widest at the knuckles, with rounded fingertips ending at y = −1."""
    tip = 0.03 / length  # fingertip rounding, 3 cm at the default length
    profile = (_cap(0.7, 0.012 / length, 0.0, down=False)
               + [(0.9, -0.15), (1.0, -0.45), (0.95, -1.0 + tip)]
               + _cap(0.95, tip, -1.0 + tip, down=True)[1:])
    mesh = revolved(profile)
    v = mesh.vertices.copy()
    theta = np.arctan2(v[:, 2], v[:, 0])
    square = (np.abs(np.cos(theta)) ** 4 + np.abs(np.sin(theta)) ** 4) ** -0.25  # superellipse, n = 4
    v[:, 0] *= 0.015 * square
    v[:, 2] *= 0.0425 * square
    return trimesh.Trimesh(v, mesh.faces, process=True)


def sensor_board() -> trimesh.Scene:
    """Amber 4 × 3 × 1 cm board, red tab on its +x edge, dark chip on its +z face."""
    board = trimesh.creation.box(extents=(0.04, 0.03, 0.01))
    board.visual = _material((245, 180, 20, 255))
    tab = trimesh.creation.box(extents=(0.008, 0.012, 0.006))
    tab.apply_translation((0.02 + 0.004, 0.0, 0.0))
    tab.visual = _material((220, 40, 40, 255))
    chip = trimesh.creation.box(extents=(0.012, 0.012, 0.002))
    chip.apply_translation((0.0, 0.0, 0.005 + 0.001))
    chip.visual = _material((35, 35, 40, 255), roughness=0.4)
    scene = trimesh.Scene()
    for name, geom in (("board", board), ("x_tab", tab), ("chip", chip)):
        geom.unmerge_vertices()  # one vertex per face corner: flat shading with the exported normals
        scene.add_geometry(geom, geom_name=name, node_name=name)
    return scene


def build() -> dict[str, trimesh.Trimesh | trimesh.Scene]:
    upper = tapered_capsule(0.045, 0.037, DEFAULT_LENGTHS["upper_arm"])
    upper.visual = _material((40, 95, 175, 255))
    fore = tapered_capsule(0.037, 0.028, DEFAULT_LENGTHS["forearm"])
    fore.visual = _material((20, 140, 150, 255))
    palm = hand(DEFAULT_LENGTHS["hand"])
    palm.visual = _material((215, 150, 110, 255))
    return {"upper_arm.glb": upper, "forearm.glb": fore, "hand.glb": palm, "sensor_board.glb": sensor_board()}


def main() -> None:
    for name, geom in build().items():
        data = geom.export(file_type="glb", include_normals=True)  # smooth shading, not flat
        (HERE / name).write_bytes(data)
        print(f"{name}: {len(data) / 1024:.1f} kB")


if __name__ == "__main__":
    main()
