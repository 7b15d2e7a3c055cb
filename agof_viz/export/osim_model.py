"""OpenSim models for the OpenSense bundle, as XML text (no ``opensim`` needed to write them).

Why the project's own arm model: its IMU IK coordinates are the project's own ISB angles
(docs/kinematics.md §2), so OpenSim's result can be checked against :mod:`agof_viz.limb` number for
number. Why a user model is copied and edited: OpenSense's full-body models (Rajagopal 2015) ship with
the arm coordinates locked and ranges too narrow for an arm that moves freely, and IMU IK then cannot
follow the arm; the copy unlocks exactly the chosen side's arm and locks the rest (two sensors measure
nothing else), and says what it changed.

The own model (right arm; a left arm is the mirror image, its rotation axes mirrored so its coordinates
read with the right arm's signs, as ``limb.py`` mirrors a left arm):

* ``torso`` welded to ground (the body frame fixed at the limb calibration: X forward, Y up, Z right);
* ``shoulder_r`` (torso → ``humerus_elevation_r``, a massless-ish intermediate body): ``shoulder_plane_r``
  about Y then ``shoulder_elevation_r`` about X′; ``shoulder_axial_r`` (→ ``humerus_r``) about Y″ — the
  ISB Y-X′-Y″ of ``limb.py`` (two joints because OpenSim refuses a CustomJoint whose first and third
  axes are the same);
* ``elbow_r`` (``humerus_r`` → ``radius_r``, at the upper-arm length down the humerus):
  ``elbow_flex_r`` about Z, ``elbow_carrying_r`` about X′ (locked at the calibration's carrying angle),
  ``pro_sup_r`` about Y″ — the ISB Z-X′-Y″.

Coordinates are in radians in the file (OpenSim's convention) and in degrees in the IK's ``.mot``.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

OPENSIM_DOCUMENT_VERSION = "40600"

OWN_COORDINATES = ("shoulder_plane", "shoulder_elevation", "shoulder_axial", "elbow_flex", "elbow_carrying",
                   "pro_sup")
"""The own model's coordinates (``_r``/``_l`` appended), in order."""
ANGLE_OF = {"shoulder_plane": "shoulder_plane", "shoulder_elevation": "shoulder_elevation",
            "shoulder_axial": "shoulder_axial", "elbow_flex": "elbow_flexion",
            "elbow_carrying": "elbow_carrying", "pro_sup": "elbow_pronation"}
"""Own coordinate → the ``UpperLimb.pose().angles`` name it equals."""

ARM_BODIES = ("humerus", "ulna", "radius")
"""Bodies whose joints' coordinates are "the arm" of a side in a user model (``_r``/``_l`` appended)."""
WIDE_RANGES_DEG = {"arm_flex": (-90.0, 180.0), "arm_add": (-180.0, 90.0), "arm_rot": (-90.0, 120.0),
                   "elbow_flex": (-5.0, 160.0), "pro_sup": (-90.0, 180.0)}
"""Ranges (degrees) a user model's arm coordinates are widened to (never narrowed): shoulder flexion past
90°, abduction to overhead, pronation/supination both ways from the N-pose's palm forward."""


def suffix(side: str) -> str:
    if side not in ("right", "left"):
        raise ValueError(f"side must be 'right' or 'left', not {side!r}")
    return "_l" if side == "left" else "_r"


def _v(values: Iterable[float]) -> str:
    return " ".join(repr(float(v)) for v in values)


def _frame(name: str, parent: str, translation: tuple[float, float, float]) -> str:
    return (f'<PhysicalOffsetFrame name="{name}"><socket_parent>{parent}</socket_parent>'
            f"<translation>{_v(translation)}</translation><orientation>0 0 0</orientation>"
            "</PhysicalOffsetFrame>")


def _coordinate(name: str, default: float, lo: float, hi: float, locked: bool = False,
                clamped: bool = True) -> str:
    """A rotational coordinate (degrees in, radians in the file). The own model clamps only the
    shoulder's elevation, to ISB's branch (−180…0°): unclamped, IK leaves a rest at the side on the
    equivalent (plane + 180°, −elevation, axial + 180°) as often as not (measured on the simulated
    session: 36° RMSE of elevation, all sign). A bound at ±180° on the others would stop IK turning past
    it (limb.py wraps there instead), so they are not clamped."""
    return (f'<Coordinate name="{name}"><default_value>{math.radians(default)!r}</default_value>'
            f"<range>{math.radians(lo)!r} {math.radians(hi)!r}</range>"
            f"<clamped>{'true' if clamped else 'false'}</clamped>"
            f"<locked>{'true' if locked else 'false'}</locked></Coordinate>")


def _axis(n: int, coordinate: str | None, axis: tuple[float, float, float]) -> str:
    kind = f"rotation{n}" if n <= 3 else f"translation{n - 3}"
    if coordinate is None:
        return (f'<TransformAxis name="{kind}"><coordinates></coordinates><axis>{_v(axis)}</axis>'
                '<Constant name="function"><value>0</value></Constant></TransformAxis>')
    return (f'<TransformAxis name="{kind}"><coordinates>{coordinate}</coordinates><axis>{_v(axis)}</axis>'
            '<LinearFunction name="function"><coefficients>1 0</coefficients></LinearFunction>'
            "</TransformAxis>")


def _custom_joint(name: str, parent: str, child: str, at: tuple[float, float, float],
                  rotations: list[tuple[str | None, tuple[float, float, float]]],
                  coordinates: list[str]) -> str:
    axes = [_axis(i + 1, c, a) for i, (c, a) in enumerate(rotations)]
    axes += [_axis(4 + i, None, a) for i, a in enumerate(((1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0)))]
    return (f'<CustomJoint name="{name}"><socket_parent_frame>{parent}_offset</socket_parent_frame>'
            f"<socket_child_frame>{child}_offset</socket_child_frame>"
            f"<coordinates>{''.join(coordinates)}</coordinates>"
            f"<frames>{_frame(parent + '_offset', '/bodyset/' + parent, at)}"
            f"{_frame(child + '_offset', '/bodyset/' + child, (0.0, 0.0, 0.0))}</frames>"
            f"<SpatialTransform>{''.join(axes)}</SpatialTransform></CustomJoint>")


def _body(name: str, mass: float, com_y: float, length: float) -> str:
    inertia = mass * length * length / 12.0 if length > 0 else 1e-4
    return (f'<Body name="{name}"><mass>{mass!r}</mass><mass_center>0 {com_y!r} 0</mass_center>'
            f"<inertia>{inertia!r} {max(inertia * 0.1, 1e-6)!r} {inertia!r} 0 0 0</inertia></Body>")


@dataclass(frozen=True)
class ArmModel:
    """What the own model is made of: side, segment lengths (m) and its default pose (degrees, per
    :data:`OWN_COORDINATES` name without the side), the pose IMUPlacer registers the calibration row to."""

    side: str
    upper_arm_length: float
    forearm_length: float
    default: Mapping[str, float]

    def coordinate_names(self) -> dict[str, str]:
        """Own coordinate (no side) → its name in the model (``elbow_flex_r``)."""
        return {c: c + suffix(self.side) for c in OWN_COORDINATES}


def own_model_xml(arm: ArmModel, name: str = "agof_arm") -> str:
    """The project's arm as an OpenSim 4 model (the module docstring describes it)."""
    s = suffix(arm.side)
    m = -1.0 if s == "_l" else 1.0  # the mirror image: Z → −Z, so rotations about X and Y turn the other way
    d = {c: float(arm.default.get(c, 0.0)) for c in OWN_COORDINATES}
    lu, lf = float(arm.upper_arm_length), float(arm.forearm_length)
    if not (0 < lu < 2 and 0 < lf < 2):
        raise ValueError(f"segment lengths must be in metres (0–2 m): {lu}, {lf}")
    n = arm.coordinate_names()
    carrying = d["elbow_carrying"]
    shoulder = _custom_joint(
        f"shoulder{s}", "torso", f"humerus_elevation{s}", (0.0, 0.0, 0.17 * m),
        [(n["shoulder_plane"], (0.0, m, 0.0)), (n["shoulder_elevation"], (m, 0.0, 0.0)),
         (None, (0.0, 0.0, 1.0))],
        [_coordinate(n["shoulder_plane"], d["shoulder_plane"], -180.0, 180.0, clamped=False),
         _coordinate(n["shoulder_elevation"], d["shoulder_elevation"], -180.0, 0.0)])
    axial = _custom_joint(
        f"shoulder_axial{s}", f"humerus_elevation{s}", f"humerus{s}", (0.0, 0.0, 0.0),
        [(n["shoulder_axial"], (0.0, m, 0.0)), (None, (1.0, 0.0, 0.0)), (None, (0.0, 0.0, 1.0))],
        [_coordinate(n["shoulder_axial"], d["shoulder_axial"], -180.0, 180.0, clamped=False)])
    elbow = _custom_joint(
        f"elbow{s}", f"humerus{s}", f"radius{s}", (0.0, -lu, 0.0),
        [(n["elbow_flex"], (0.0, 0.0, 1.0)), (n["elbow_carrying"], (m, 0.0, 0.0)),
         (n["pro_sup"], (0.0, m, 0.0))],
        [_coordinate(n["elbow_flex"], d["elbow_flex"], -90.0, 180.0, clamped=False),
         _coordinate(n["elbow_carrying"], carrying, carrying - 1.0, carrying + 1.0, locked=True),
         _coordinate(n["pro_sup"], d["pro_sup"], -180.0, 180.0, clamped=False)])
    weld = ('<WeldJoint name="ground_torso"><socket_parent_frame>ground_offset</socket_parent_frame>'
            "<socket_child_frame>torso_offset</socket_child_frame><frames>"
            f"{_frame('ground_offset', '/ground', (0.0, 1.4, 0.0))}"
            f"{_frame('torso_offset', '/bodyset/torso', (0.0, 0.0, 0.0))}"
            "</frames></WeldJoint>")
    bodies = "".join([_body("torso", 30.0, -0.25, 0.5), _body(f"humerus_elevation{s}", 1e-3, 0.0, 0.0),
                      _body(f"humerus{s}", 2.0, -0.45 * lu, lu), _body(f"radius{s}", 1.2, -0.43 * lf, lf)])
    return ("<?xml version=\"1.0\" encoding=\"UTF-8\" ?>\n"
            f'<OpenSimDocument Version="{OPENSIM_DOCUMENT_VERSION}">\n'
            f'<Model name="{name}"><credits>agof-viz: the two-sensor arm of docs/kinematics.md §2</credits>'
            '<Ground name="ground" /><gravity>0 -9.8066499999999994 0</gravity>'
            f'<BodySet name="bodyset"><objects>{bodies}</objects><groups /></BodySet>'
            f'<JointSet name="jointset"><objects>{weld}{shoulder}{axial}{elbow}</objects>'
            "<groups /></JointSet>"
            "</Model>\n</OpenSimDocument>\n")


# ---------------------------------------------------------------------------------------------------------
# A user's model: the side's arm unlocked, the rest locked


@dataclass(frozen=True)
class ModelEdit:
    """What :func:`unlock_arm` changed, for the bundle's README."""

    unlocked: tuple[str, ...]
    locked: tuple[str, ...]
    widened: tuple[str, ...]
    coupled: tuple[str, ...] = ()
    """Coordinates left as they were because a CoordinateCouplerConstraint drives them (Rajagopal's knee
    ``*_beta``): locking one too would over-constrain the model; they follow their locked driver."""


def _joint_child_body(joint: ET.Element) -> str:
    """The body a joint moves: its child frame's parent body (``/bodyset/ulna_r`` → ``ulna_r``)."""
    child = (joint.findtext("socket_child_frame") or "").strip()
    for frame in joint.iter("PhysicalOffsetFrame"):
        if frame.get("name") == child:
            child = (frame.findtext("socket_parent") or "").strip()
            break
    return child.rstrip("/").rsplit("/", 1)[-1]


def _set(elem: ET.Element, tag: str, text: str) -> None:
    sub = elem.find(tag)
    if sub is None:
        sub = ET.SubElement(elem, tag)
    sub.text = text


def unlock_arm(source: str | Path, dest: str | Path, side: str) -> ModelEdit:
    """Copy the model ``source`` to ``dest`` with the coordinates of the joints that move ``humerus``,
    ``ulna`` and ``radius`` of ``side`` unlocked (their ranges widened to :data:`WIDE_RANGES_DEG` where
    named there, never narrowed) and every other coordinate locked (at its default value: two sensors on
    one arm measure nothing else) but those a coupler constraint drives. ValueError when the model has no
    such body."""
    tree = ET.parse(source)
    root = tree.getroot()
    s = suffix(side)
    arm = {b + s for b in ARM_BODIES}
    unlocked, locked, widened, coupled = [], [], [], []
    found = set()
    driven = {(c.findtext("dependent_coordinate_name") or "").strip()
              for c in root.iter("CoordinateCouplerConstraint")} - {""}
    for joint in root.iter():
        if joint.find("socket_child_frame") is None or joint.find("coordinates") is None:
            continue
        child = _joint_child_body(joint)
        mine = child in arm
        if mine:
            found.add(child)
        for coord in joint.find("coordinates").findall("Coordinate"):  # type: ignore[union-attr]
            name = coord.get("name", "")
            if name in driven and not mine:
                coupled.append(name)
                continue
            _set(coord, "locked", "false" if mine else "true")
            (unlocked if mine else locked).append(name)
            if not mine:
                continue
            wide = WIDE_RANGES_DEG.get(name[:-len(s)] if name.endswith(s) else name)
            if wide is None:
                continue
            old = (coord.findtext("range") or "").split()
            lo, hi = (float(v) for v in old) if len(old) == 2 else (math.inf, -math.inf)
            new = (min(lo, math.radians(wide[0])), max(hi, math.radians(wide[1])))
            if new != (lo, hi):
                _set(coord, "range", f"{new[0]!r} {new[1]!r}")
                widened.append(f"{name} {math.degrees(lo):.0f}..{math.degrees(hi):.0f} → "
                               f"{math.degrees(new[0]):.0f}..{math.degrees(new[1]):.0f}°")
    if not found or f"humerus{s}" not in found:
        raise ValueError(f"{source}: no joint moves humerus{s} (the {side} arm's bodies are named "
                         f"{', '.join(sorted(arm))} in OpenSense's models)")
    tree.write(dest, encoding="UTF-8", xml_declaration=True)
    return ModelEdit(tuple(unlocked), tuple(locked), tuple(widened), tuple(coupled))
