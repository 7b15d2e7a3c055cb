"""The upper limb from two sensors: sensor-to-segment calibration, ISB joint angles, forward kinematics.

Frames (ISB, Wu et al. 2005; docs/kinematics.md §2), right arm:

* World: ENU (x east, y north, z up).
* Body ("thorax") frame, fixed at calibration: X anterior (the direction the subject faces), Y up
  (world vertical), Z to the subject's right. It is **not measured** afterwards: with two sensors, trunk
  lean or rotation after calibration shows up as shoulder motion.
* Humerus: Y from the elbow centre up to the shoulder; forearm: Y from the wrist up to the elbow; in the
  anatomical pose (arm hanging, elbow extended, palm forward) both equal the body frame.

Joint angles (degrees):

* Shoulder, ISB Y-X′-Y″: ``R_body←humerus = R_Y(plane) R_X(elevation) R_Y(axial)`` — plane of elevation
  (0 = abduction in the frontal plane, 90 = forward flexion), elevation (**negative when the arm is
  raised**, the β ≤ 0 branch), axial rotation (internal positive). Plane and axial are unreliable near
  the gimbal lock with the arm at the side (|elevation| < 15° or > 165°) and are flagged.
* Shoulder, X-Z′-Y″ (Šenk & Chèze 2006), which locks at 90° in the frontal plane instead of at rest.
* Clinical shoulder flexion/extension and abduction/adduction: the humerus long axis projected on the
  sagittal and the frontal plane (0 = hanging, 90 = horizontal).
* Elbow, ISB Z-X′-Y″: ``R_humerus←forearm = R_Z(flexion) R_X(carrying) R_Y(pronation)`` — flexion
  positive, carrying angle, pronation positive (0 = palm forward; ``elbow_pronation_thumb_up`` is zeroed
  at the thumb-up mid-position, as clinicians usually measure).

A left arm is mirrored through the sagittal plane first, so both sides read with the same signs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.calibration import CalibrationError

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
Side = Literal["right", "left"]
Pose = Literal["n_pose", "t_pose"]
Palm = Literal["forward", "thumbs_forward", "down"]

__all__ = ["CalibrationError", "LimbCalibration", "LimbPose", "SegmentCalibration", "UpperLimb", "body_frame",
           "forearm_from_angles", "humerus_from_angles", "shoulder_yxy"]

WINTER = {"upper_arm": 0.186, "forearm": 0.146, "hand": 0.108}
"""Segment lengths as fractions of body height (Winter, after Drillis & Contini)."""
GIMBAL_MARGIN = 15.0
"""Degrees from 0° or 180° elevation within which the ISB plane and axial readings are flagged."""
LIMITATION = ("Two sensors measure the upper arm and the forearm only: the body frame is fixed at "
              "calibration, so trunk lean or rotation afterwards shows up as shoulder motion.")
_MIRROR = np.diag([1.0, 1.0, -1.0])  # reflection through the sagittal plane (body Z)


# ---------------------------------------------------------------------------------------------------------
# Frames and angles


def _axis(axis: int, angle_deg: npt.ArrayLike) -> FloatArray:
    a = np.atleast_1d(np.asarray(angle_deg, dtype=np.float64))
    rv = np.zeros((a.shape[0], 3))
    rv[:, axis] = np.radians(a)
    return qt.from_rotvec(rv)


def body_frame(facing: float) -> FloatArray:
    """Body → ENU for a subject facing the compass bearing ``facing`` (degrees, 0 = north, 90 = east)."""
    psi = math.radians(facing)
    forward = (math.sin(psi), math.cos(psi), 0.0)
    right = (math.cos(psi), -math.sin(psi), 0.0)
    return qt.from_matrix(np.column_stack([forward, (0.0, 0.0, 1.0), right]))


def facing_of(body: npt.ArrayLike) -> float:
    """The compass bearing (degrees) of a body frame's forward axis: :func:`body_frame` reversed."""
    forward = qt.rotate(body, [1.0, 0.0, 0.0])
    return math.degrees(math.atan2(float(forward[0]), float(forward[1]))) % 360.0


def humerus_from_angles(body: npt.ArrayLike, plane: npt.ArrayLike, elevation: npt.ArrayLike,
                        axial: npt.ArrayLike) -> FloatArray:
    """Humerus → ENU = body ⊗ R_Y(plane) ⊗ R_X(elevation) ⊗ R_Y(axial) (ISB Y-X′-Y″, degrees)."""
    q = qt.multiply(body, _axis(1, plane))
    q = qt.multiply(q, _axis(0, elevation))
    return qt.multiply(q, _axis(1, axial))


def forearm_from_angles(humerus: npt.ArrayLike, flexion: npt.ArrayLike, carrying: npt.ArrayLike,
                        pronation: npt.ArrayLike) -> FloatArray:
    """Forearm → ENU = humerus ⊗ R_Z(flexion) ⊗ R_X(carrying) ⊗ R_Y(pronation) (ISB Z-X′-Y″, degrees)."""
    q = qt.multiply(humerus, _axis(2, flexion))
    q = qt.multiply(q, _axis(0, carrying))
    return qt.multiply(q, _axis(1, pronation))


def _wrap(deg: FloatArray) -> FloatArray:
    return (deg + 180.0) % 360.0 - 180.0


def shoulder_yxy(rel: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """ISB (plane, elevation, axial) of humerus-relative-to-body rotations, β ≤ 0 branch."""
    e = np.atleast_2d(qt.to_euler(rel, "YXY", degrees=True))  # middle angle in [0, 180]
    plane, elev, axial = e[:, 0], e[:, 1], e[:, 2]
    flip = elev > 0  # the equivalent (α + 180, −β, γ + 180)
    plane = np.where(flip, plane + 180.0, plane)
    axial = np.where(flip, axial + 180.0, axial)
    elev = np.where(flip, -elev, elev)
    return _wrap(plane), elev, _wrap(axial)


def _mirror(q: FloatArray) -> FloatArray:
    """The left arm's rotations as the mirror-image right arm's (M R M, M the sagittal reflection)."""
    m = qt.to_matrix(q)
    return qt.from_matrix(_MIRROR @ m @ _MIRROR)


# ---------------------------------------------------------------------------------------------------------
# Model, calibration, pose


@dataclass(frozen=True)
class SegmentCalibration:
    """Result of a sensor-to-segment calibration: ``segment = sensor ⊗ offset`` for each segment."""

    body: FloatArray
    """(4,) body → ENU, fixed at calibration."""
    humerus_offset: FloatArray
    """(4,) R_sensor→segment of the upper-arm sensor."""
    forearm_offset: FloatArray
    """(4,) R_sensor→segment of the forearm sensor."""
    pose: str = "n_pose"
    method: str = "static"
    notes: tuple[str, ...] = ()

    def forearm_axis(self) -> FloatArray:
        """The forearm's long axis (its Y: pronation turns about it) in the forearm sensor's frame."""
        return qt.rotate(self.forearm_offset, np.array([0.0, 1.0, 0.0]))


@dataclass(frozen=True)
class LimbPose:
    """Segment orientations, joint angles (degrees, named with their sequence) and joint positions (m)."""

    humerus: FloatArray
    forearm: FloatArray
    angles: dict[str, FloatArray]
    unreliable: dict[str, BoolArray]
    """Per angle, the samples where it is not meaningful: ISB plane and axial near the gimbal lock (arm
    at the side or straight up), X-Z′-Y″ near its lock (arm horizontal in the frontal plane), and each
    clinical projection when the arm is nearly perpendicular to its plane."""
    positions: dict[str, FloatArray]



def segment_poses(pose: Pose, palm: Palm) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(plane, elevation, axial) and (flexion, carrying, pronation) of a calibration pose."""
    pronation = {"forward": 0.0, "thumbs_forward": 90.0, "down": 90.0}[palm]
    if pose == "n_pose":
        if palm == "down":
            raise CalibrationError("palm 'down' is a T-pose; in the N-pose the palm faces forward or the "
                                   "thigh (thumbs forward)")
        return (0.0, 0.0, 0.0), (0.0, 0.0, pronation)
    if pose == "t_pose":
        return (0.0, -90.0, 0.0), (0.0, 0.0, 90.0 if palm in ("down", "thumbs_forward") else 0.0)
    raise CalibrationError(f"unknown calibration pose {pose!r} (n_pose or t_pose)")


def check_still(gyr: npt.ArrayLike, max_rate: float = math.radians(10.0),
                max_std: float = math.radians(3.0)) -> None:
    """Raise :class:`CalibrationError` unless a sensor's gyro window (N, 3) shows the subject still."""
    g = np.asarray(gyr, dtype=np.float64)
    if g.ndim != 2 or g.shape[0] < 2:
        raise CalibrationError("the still window is empty: hold the pose a little longer")
    peak = float(np.max(np.linalg.norm(g - np.median(g, axis=0), axis=1)))
    std = float(np.max(np.std(g, axis=0)))
    if peak > max_rate or std > max_std:
        raise CalibrationError(f"you moved during calibration (peak {math.degrees(peak):.0f} °/s): hold the "
                               "pose still and try again")


STILL_WINDOW = 1.0  # s of stillness taken as the N-pose when a recording does not say when it was held


def first_still_window(t: npt.ArrayLike, ready: npt.ArrayLike, gyr_upper: npt.ArrayLike,
                       gyr_forearm: npt.ArrayLike,
                       seconds: float = STILL_WINDOW) -> npt.NDArray[np.intp] | None:
    """Indices of the first ``seconds`` in which both filters are ready and both gyros pass
    :func:`check_still`: where a recording without a calibration is calibrated as an N-pose."""
    t = np.asarray(t, dtype=np.float64)
    ready = np.asarray(ready, dtype=bool)
    g_u, g_f = np.asarray(gyr_upper, dtype=np.float64), np.asarray(gyr_forearm, dtype=np.float64)
    period = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    n = max(2, round(seconds / max(period, 1e-9)))
    for i in np.flatnonzero(ready)[:: max(1, n // 4)]:
        sel = np.arange(i, min(i + n, t.size))
        if sel.size < n or not ready[sel].all():
            continue
        try:
            check_still(g_u[sel])
            check_still(g_f[sel])
        except CalibrationError:
            continue
        return sel
    return None


def principal_axis(rates: npt.ArrayLike) -> tuple[FloatArray, float]:
    """Dominant rotation axis of angular rates (N, 3) and the share of their energy along it."""
    g = np.asarray(rates, dtype=np.float64)
    _, s, vt = np.linalg.svd(g, full_matrices=False)
    energy = s**2
    return vt[0], float(energy[0] / max(energy.sum(), 1e-300))


AXES_AGREE_FLEXION = 45.0
"""Degrees: fitted flexion and pronation axes refine a static pose only within this of its own axes (the
facing given may be that far off) …"""
AXES_AGREE_PRONATION = 30.0
"""… and this (the forearm hangs within its carrying angle of the vertical); else they are another pair."""
BENT = 5.0
"""Degrees of elbow flexion either way beyond which a row tells forward from backward."""


def facing_from_flexion_axis(limb: UpperLimb, q_upper: FloatArray, q_forearm: FloatArray,
                             flexion_axis: FloatArray, recent: tuple[FloatArray, FloatArray]) -> float:
    """The bearing (°) the subject faced in an N-pose, in the upper-arm sensor's own earth frame — what a
    filter without magnetometer needs, its heading being its own: the elbow's flexion axis (in the
    upper-arm sensor's frame, e.g. fitted by :mod:`agof_viz.joints`) is the body's medio-lateral axis in
    that pose. Of the axis's two directions, the one under which the ``recent`` motion (upper-arm and
    forearm sensor orientations, (M, 4) each) flexes the elbow forward, not backward, is taken: the one
    whose clearly bent rows (``BENT``) add up to more flexion, as an elbow hardly extends past straight."""
    lateral = qt.rotate(q_upper, np.asarray(flexion_axis, dtype=np.float64))
    base = math.degrees(math.atan2(-float(lateral[1]), float(lateral[0])))  # forward = up × lateral
    scores = []
    for facing in (base % 360.0, (base + 180.0) % 360.0):
        trial = limb.uncalibrated()
        trial.calibrate_static(q_upper, q_forearm, facing=facing)
        flexion = trial.pose(recent[0], recent[1]).angles["elbow_flexion"]
        scores.append((float(np.sum(flexion[np.abs(flexion) > BENT])), facing))
    return max(scores)[1]


def calibrate_through_joint(limb: UpperLimb, q_upper: FloatArray, q_forearm: FloatArray, facing: float,
                            flexion_axis: FloatArray | None, pronation_axis: FloatArray | None,
                            recent: tuple[FloatArray, FloatArray] | None) -> list[str]:
    """An N-pose with the forearm sensor's orientation as the joint constraint has it (``q_forearm``, in the
    upper-arm sensor's earth frame), as the live pipeline and the offline path derive it: given the
    ``recent`` motion (without magnetometers: a 6D filter's heading is its own) the facing from the
    elbow's ``flexion_axis`` (:func:`facing_from_flexion_axis`) instead of ``facing``;
    then that axis and the ``pronation_axis`` (None, before the axes are fitted: the pose's own forearm
    axis) refine the segments (:meth:`UpperLimb.refine_with_axes`) unless they are another pair's. Returns
    what it did, in words (the calibration's last note names the axes' source); CalibrationError when the
    pose itself fails."""
    done = []
    if flexion_axis is not None and recent is not None:
        facing = facing_from_flexion_axis(limb, q_upper, q_forearm, flexion_axis, recent)
        done.append(f"facing {facing:.0f}° (in the upper-arm sensor's own heading) from the elbow's axis")
    cal = limb.calibrate_static(q_upper, q_forearm, facing=facing)
    if flexion_axis is not None:
        source = ("segment axes from the elbow's axes" if pronation_axis is not None
                  else "flexion axis from the elbow's first flexions")
        try:
            pronation = cal.forearm_axis() if pronation_axis is None else pronation_axis
            limb.refine_with_axes(flexion_axis, pronation, q_upper, q_forearm, note=source)
            done.append(source)
        except CalibrationError as exc:  # the static pose stands
            done.append(f"not refined: {exc}")
    return done


@dataclass
class UpperLimb:
    """A two-segment arm (shoulder at the body-frame origin) driven by two sensor orientations."""

    side: Side = "right"
    upper_arm_length: float = WINTER["upper_arm"] * 1.75
    forearm_length: float = WINTER["forearm"] * 1.75
    hand_length: float = WINTER["hand"] * 1.75
    calibration: SegmentCalibration | None = field(default=None)

    def __post_init__(self) -> None:
        if self.side not in ("right", "left"):
            raise ValueError(f"side must be 'right' or 'left', not {self.side!r}")
        for name in ("upper_arm_length", "forearm_length", "hand_length"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 < v < 2.0):
                raise ValueError(f"{name} must be a length in metres (0–2 m), got {v!r}")

    @classmethod
    def from_height(cls, height: float, side: Side = "right") -> UpperLimb:
        """Segment lengths from body height by Winter's fractions (0.186, 0.146, 0.108 H)."""
        if not 0.5 < height < 2.6:
            raise ValueError(f"height must be in metres (0.5–2.6), got {height}")
        return cls(side, WINTER["upper_arm"] * height, WINTER["forearm"] * height, WINTER["hand"] * height)

    def uncalibrated(self) -> UpperLimb:
        """A new arm of the same side and lengths, not calibrated."""
        return UpperLimb(self.side, self.upper_arm_length, self.forearm_length, self.hand_length)

    # --- calibration ------------------------------------------------------------------------------
    def _to_anatomical(self, q: FloatArray) -> FloatArray:
        return _mirror(q) if self.side == "left" else q

    def calibrate_static(self, upper_sensor: npt.ArrayLike, forearm_sensor: npt.ArrayLike, facing: float,
                         pose: Pose = "n_pose", palm: Palm = "forward",
                         gyr: tuple[npt.ArrayLike, npt.ArrayLike] | None = None) -> SegmentCalibration:
        """Sensor-to-segment calibration from a static pose (docs/kinematics.md §1).

        ``upper_sensor``/``forearm_sensor``: orientations (4,) or a still window (N, 4) of both sensors
        (sensor → ENU) while the subject holds ``pose`` facing the compass bearing ``facing`` (degrees).
        ``gyr``: the gyro windows of both sensors, checked for stillness first."""
        if gyr is not None:
            for g in gyr:
                check_still(g)
        q_u, q_f = qt.mean(upper_sensor), qt.mean(forearm_sensor)
        body = body_frame(facing)
        (pl, el, ax), (fl, ca, pr) = segment_poses(pose, palm)
        ident = np.array([1.0, 0.0, 0.0, 0.0])
        rel_h = humerus_from_angles(ident, pl, el, ax)  # body ← humerus of the pose, right arm
        rel_f = forearm_from_angles(ident, fl, ca, pr)  # humerus ← forearm
        if self.side == "left":  # the mirror image of the right arm's pose
            rel_h, rel_f = _mirror(rel_h), _mirror(rel_f)
        hum = qt.multiply(body, rel_h)[0]
        fore = qt.multiply(hum, rel_f[0])
        cal = SegmentCalibration(
            body=body,
            humerus_offset=qt.canonical(qt.multiply(qt.conjugate(q_u), hum)),
            forearm_offset=qt.canonical(qt.multiply(qt.conjugate(q_f), fore)),
            pose=pose, method="static",
            notes=(f"facing {facing:.1f}° (compass)", f"palm {palm}", LIMITATION),
        )
        self.calibration = cal
        return cal

    def refine_functional(self, q_upper: npt.ArrayLike, q_forearm: npt.ArrayLike, gyr_upper: npt.ArrayLike,
                          gyr_forearm: npt.ArrayLike, flexion: npt.ArrayLike,
                          pronation: npt.ArrayLike) -> SegmentCalibration:
        """Refine a static calibration from elbow flexion/extension and pronation/supination repetitions.

        ``flexion``/``pronation`` are boolean masks (or index arrays) of the samples of each movement.
        The elbow flexion axis is the dominant axis of the forearm's rate relative to the upper arm
        (common to both segments, their Z); the forearm long axis (its Y) is the dominant axis of the
        forearm gyro during pronation. The body frame and the upper-arm Y (vertical at calibration)
        stay as the static pose gave them."""
        cal = self.calibration
        if cal is None:
            raise CalibrationError("do the static pose first: the functional step refines it")
        q_u = np.atleast_2d(np.asarray(q_upper, float))
        q_f = np.atleast_2d(np.asarray(q_forearm, float))
        g_u = np.asarray(gyr_upper, float)
        g_f = np.asarray(gyr_forearm, float)
        flex, pron = np.asarray(flexion), np.asarray(pronation)
        # relative rate of the forearm, in the upper-arm sensor frame and in the forearm sensor frame
        w_rel_world = qt.rotate(q_f[flex], g_f[flex]) - qt.rotate(q_u[flex], g_u[flex])
        axis_u, share_u = principal_axis(qt.rotate_inverse(q_u[flex], w_rel_world))
        axis_f, share_f = principal_axis(qt.rotate_inverse(q_f[flex], w_rel_world))
        long_f, share_p = principal_axis(g_f[pron])
        for name, share in (("elbow flexion", min(share_u, share_f)), ("pronation/supination", share_p)):
            if share < 0.8:
                raise CalibrationError(f"the {name} repetitions were not clean enough ({100 * share:.0f} % "
                                       "of the motion about one axis): keep the rest of the arm still")
        return self._refine(axis_u, axis_f, long_f, "static+functional",
                            f"axis shares: flexion {share_u:.2f}/{share_f:.2f}, pronation {share_p:.2f}")

    def refine_with_axes(self, flexion_axis: npt.ArrayLike, pronation_axis: npt.ArrayLike,
                         q_upper: npt.ArrayLike, q_forearm: npt.ArrayLike,
                         note: str = "axes fitted from the motion") -> SegmentCalibration:
        """Refine a static calibration with the elbow's axes fitted from ordinary motion (the joint tracker
        of :mod:`agof_viz.joints`), no repetitions asked: the humerus Z is the flexion axis (upper-arm
        sensor frame), the forearm Y the pronation axis (forearm sensor frame), the forearm Z the flexion
        axis as the forearm saw it in the static pose (``q_upper``, ``q_forearm``: the sensors' mean
        orientations then, both in one earth frame). The body frame and the upper-arm Y stay as the pose
        gave them, so the pose's angles stay zero but for the carrying angle the axes show. ``note``: where
        the axes came from (the calibration's last note)."""
        cal = self.calibration
        if cal is None:
            raise CalibrationError("do the static pose first: the axes refine it")
        j1 = np.asarray(flexion_axis, dtype=np.float64)
        j2 = np.asarray(pronation_axis, dtype=np.float64)
        for name, axis, static, limit in (
                ("flexion", j1, qt.rotate(cal.humerus_offset, [0.0, 0.0, 1.0]), AXES_AGREE_FLEXION),
                ("pronation", j2, qt.rotate(cal.forearm_offset, [0.0, 1.0, 0.0]), AXES_AGREE_PRONATION)):
            off = math.degrees(math.acos(min(1.0, abs(float(axis @ static)) / float(np.linalg.norm(axis)))))
            if off > limit:
                raise CalibrationError(f"the {name} axis is {off:.0f}° from the pose's (more than "
                                       f"{limit:.0f}°): the axes are not this elbow's")
        j1_f = qt.rotate_inverse(np.asarray(q_forearm, float), qt.rotate(np.asarray(q_upper, float), j1))
        return self._refine(j1, j1_f, j2, "static+axes", note)

    def _refine(self, axis_u: FloatArray, axis_f: FloatArray, long_f: FloatArray, method: str,
                note: str) -> SegmentCalibration:
        """The static calibration with the humerus Z ``axis_u`` (upper-arm sensor), the forearm Z ``axis_f``
        and Y ``long_f`` (forearm sensor), each signed as the static estimate has it."""
        cal = self.calibration
        assert cal is not None
        z_u_static = qt.rotate(cal.humerus_offset, [0.0, 0.0, 1.0])
        y_u_static = qt.rotate(cal.humerus_offset, [0.0, 1.0, 0.0])
        z_f_static = qt.rotate(cal.forearm_offset, [0.0, 0.0, 1.0])
        y_f_static = qt.rotate(cal.forearm_offset, [0.0, 1.0, 0.0])
        axis_u = axis_u * np.sign(axis_u @ z_u_static)
        axis_f = axis_f * np.sign(axis_f @ z_f_static)
        long_f = long_f * np.sign(long_f @ y_f_static)
        hum = _frame_from_yz(y_u_static, axis_u)
        fore = _frame_from_yz(long_f, axis_f)
        refined = SegmentCalibration(cal.body, hum, fore, cal.pose, method, (*cal.notes, note))
        self.calibration = refined
        return refined

    # --- angles and positions -------------------------------------------------------------------------
    def segments(self, q_upper: npt.ArrayLike, q_forearm: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Humerus and forearm orientations (→ ENU) from the sensors' (sensor → ENU)."""
        cal = self.calibration
        if cal is None:
            raise CalibrationError("calibrate first (stand in the N-pose)")
        return qt.multiply(q_upper, cal.humerus_offset), qt.multiply(q_forearm, cal.forearm_offset)

    def pose(self, q_upper: npt.ArrayLike, q_forearm: npt.ArrayLike) -> LimbPose:
        """Joint angles and positions for sensor orientations (4,) or (N, 4)."""
        hum, fore = self.segments(q_upper, q_forearm)
        hum2, fore2 = np.atleast_2d(hum), np.atleast_2d(fore)
        body = self.calibration.body  # type: ignore[union-attr]
        rel_s = qt.multiply(qt.conjugate(body), hum2)
        rel_e = qt.multiply(qt.conjugate(hum2), fore2)
        if self.side == "left":
            rel_s, rel_e = _mirror(rel_s), _mirror(rel_e)
        plane, elev, axial = shoulder_yxy(rel_s)
        xzy = np.atleast_2d(qt.to_euler(rel_s, "XZY", degrees=True))  # quiet at the lock (flagged below)
        elbow = np.atleast_2d(qt.to_euler(rel_e, "ZXY", degrees=True))
        down = qt.rotate(rel_s, np.array([0.0, -1.0, 0.0]))  # humerus long axis, body frame
        angles = {
            "shoulder_plane": plane,
            "shoulder_elevation": elev,
            "shoulder_axial": axial,
            "shoulder_xzy_x": xzy[:, 0],
            "shoulder_xzy_z": xzy[:, 1],
            "shoulder_xzy_y": xzy[:, 2],
            "shoulder_flexion": np.degrees(np.arctan2(down[..., 0], -down[..., 1])),
            "shoulder_abduction": np.degrees(np.arctan2(down[..., 2], -down[..., 1])),
            "elbow_flexion": elbow[:, 0],
            "elbow_carrying": elbow[:, 1],
            "elbow_pronation": elbow[:, 2],
            "elbow_pronation_thumb_up": _wrap(elbow[:, 2] - 90.0),
        }
        near_lock = (np.abs(elev) < GIMBAL_MARGIN) | (np.abs(elev) > 180.0 - GIMBAL_MARGIN)
        short = math.sin(math.radians(90.0 - GIMBAL_MARGIN))  # projection shorter than cos(75°)
        unreliable = {
            "shoulder_plane": near_lock,
            "shoulder_axial": near_lock,
            "shoulder_xzy_x": np.abs(xzy[:, 1]) > 90.0 - GIMBAL_MARGIN,
            "shoulder_xzy_y": np.abs(xzy[:, 1]) > 90.0 - GIMBAL_MARGIN,
            "shoulder_flexion": np.hypot(down[..., 0], down[..., 1]) < 1.0 - short,
            "shoulder_abduction": np.hypot(down[..., 2], down[..., 1]) < 1.0 - short,
        }
        elbow_pos = -self.upper_arm_length * qt.rotate(hum2, np.array([0.0, 1.0, 0.0]))
        y_f = qt.rotate(fore2, np.array([0.0, 1.0, 0.0]))
        wrist = elbow_pos - self.forearm_length * y_f
        positions = {
            "shoulder": np.zeros_like(elbow_pos),
            "elbow": elbow_pos,
            "wrist": wrist,
            "hand": wrist - self.hand_length * y_f,
        }
        return LimbPose(hum2, fore2, angles, unreliable, positions)


def _frame_from_yz(y: FloatArray, z: FloatArray) -> FloatArray:
    """The rotation (sensor → segment offset) whose segment Y and Z, seen in the sensor frame, are the
    given axes (Y kept, Z orthogonalised against it)."""
    y = y / np.linalg.norm(y)
    z = z - (z @ y) * y
    z = z / np.linalg.norm(z)
    x = np.cross(y, z)
    return qt.from_matrix(np.column_stack([x, y, z]))



@dataclass(frozen=True)
class LimbCalibration:
    """A limb calibration as a value: the arm it calibrates (side and lengths), its segment calibration, and
    the sample time from which it holds (``-inf``: carried over from an earlier run).

    Why a value: a new N-pose or a re-derivation makes a new one instead of changing a shared arm, so
    whoever was handed one (the recorder's angle rows, the plots' history) poses with the calibration that
    held then, without being told to hurry before it changes."""

    side: Side
    upper_arm_length: float
    forearm_length: float
    hand_length: float
    segments: SegmentCalibration
    calibrated_at: float

    @classmethod
    def of(cls, limb: UpperLimb, calibrated_at: float) -> LimbCalibration:
        """The calibration ``limb`` holds now (ValueError if it holds none)."""
        if limb.calibration is None:
            raise ValueError("the limb is not calibrated")
        return cls(limb.side, limb.upper_arm_length, limb.forearm_length, limb.hand_length, limb.calibration,
                   float(calibrated_at))

    def limb(self) -> UpperLimb:
        """A new arm with this calibration (the caller's own to change)."""
        return UpperLimb(self.side, self.upper_arm_length, self.forearm_length, self.hand_length,
                         self.segments)

    def pose(self, q_upper: npt.ArrayLike, q_forearm: npt.ArrayLike) -> LimbPose:
        """:meth:`UpperLimb.pose` with this calibration."""
        return self.limb().pose(q_upper, q_forearm)

    def carried_over(self) -> LimbCalibration:
        """The same calibration for a new run (it holds from that run's start)."""
        return replace(self, calibrated_at=-math.inf)
