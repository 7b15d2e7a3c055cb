"""Random two-segment rigs with ground truth: the instrument that judges :func:`agof_viz.joints.track_pair`.

Why: the joint tracker was developed on five real recordings; a rig it was not developed on (a vertical
hinge, a robot's distal link, a sensor lagging the other, a scaled accelerometer, a field that differs
between the sensors) is where it fails. :func:`random_rig` draws one such rig per seed, :func:`simulate`
gives its readings and truth; ``python -m agof_viz.bench rigs`` runs the tracker on hundreds of them.

Physics (all a function of continuous time, so every derivative is of the same trajectory):

* a root (the shoulder, a robot's base) fixed at the world origin; segment 1 turns about it,
  q_seg1 = Rz(yaw) ⊗ Rx(tilt_x) ⊗ Ry(tilt_y) ⊗ q0 (the tilts about the yawed world axes, so a
  proximal motion of the yaw alone keeps the hinge's angle to gravity);
* the joint centre J = R(q_seg1) c1, |c1| the proximal segment's length;
* segment 2: q_seg2 = q_seg1 ⊗ q_joint — a hinge exp(z θ₁) about segment 1's z; an elbow
  exp(z θ₁) ⊗ exp(p θ₂), flexion about segment 1's z, pronation about p = (0, sin β, cos β) in segment 2
  (β the angle between the axes, 70–110°); a ball joint exp(z θ₁) ⊗ exp(x θ₂) ⊗ exp(y θ₃);
* sensor k at p_k = J + R(q_seg_k) l_k (l_k its lever arm from the centre, 2–30 cm), mounted as
  q_k = q_seg_k ⊗ m_k (any orientation);
* gyro: the body rate, to_rotvec(q(t − h)* ⊗ q(t + h)) / 2h; accelerometer: the specific force
  R(q_k)ᵀ(p̈_k + g·up), p̈_k the central second difference of p_k over ``STEP`` (the same J for both, so a
  sensor at the centre feels the same acceleration on either segment); magnetometer: the field at the
  sensor in its frame.

Imperfections, drawn per rig: accelerometer scale (one factor per sensor, ±5 %), accelerometer and
magnetometer axes misaligned from the gyro's (≤ 2°), a time offset of sensor 2 (≤ 20 ms: its samples
are of t + τ but reported at t), a constant gyro bias (≤ 1 °/s), white noise, magnetometer units
(×0.01–×1000 per sensor) and a field that differs between the sensors by up to 30°, varying slowly.

The truth: q1 at t, q2 at sensor 2's own instant t + τ (what its readings are of, what a perfect filter of
them would give; the rig's pose at t differs from it by the relative rate × τ, which no tracker can know),
and rel = q1* ⊗ q2 of those rows.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.sources.simulator import minimum_jerk
from agof_viz.synthetic import earth_field

FloatArray = npt.NDArray[np.float64]

GRAVITY = 9.81
STEP = 1e-3
"""s: the step of the central differences that give the rates and accelerations of the continuous motion."""
RATES = (50.0, 100.0, 125.0, 200.0)
HINGE_CLASSES = ("vertical", "horizontal", "tilted", "turning")
"""How the (first) joint axis lies relative to gravity: exactly vertical or exactly horizontal (only the
proximal yaw may move, so it stays so), any fixed direction with a small proximal tilt, or turned through
many directions by a large proximal motion (a robot's distal link)."""
HINGE_SHARES = (0.15, 0.2, 0.35, 0.3)
PROXIMAL = ("yaw", "tilt_x", "tilt_y")
DISTAL = ("j1", "j2", "j3")
FIRST_PHASE = (10.0, 25.0)
"""s: how long, after the first rest, only the distal joint (or only the proximal segment) moves."""

Keys = tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]
"""One channel's keyframes: times (s), angles (rad), and per segment the velocity ramp share (0: a
minimum-jerk arc; r > 0: ramps of share r around a constant-speed stretch)."""


@dataclass(frozen=True)
class Rig:
    """Everything drawn for one rig (angles in rad, lengths in m, quaternions scalar first)."""

    seed: int
    joint: str
    style: str
    """'human' (exercises, swings, reaches) or 'robot' (arcs, constant-speed stretches, long holds)."""
    first: str
    """What moves alone first: 'distal' or 'proximal'."""
    hinge_class: str
    rate: float
    duration: float
    hinge_tilt: float
    """The (first) joint axis's angle from the vertical at the start (rad)."""
    elbow_angle: float
    """β between an elbow's flexion and pronation axes (rad; NaN unless 2D)."""
    q0: tuple[float, ...]
    c1: tuple[float, ...]
    lever1: tuple[float, ...]
    lever2: tuple[float, ...]
    """l_k: from the joint centre to sensor k, in segment k's frame."""
    mount1: tuple[float, ...]
    mount2: tuple[float, ...]
    motion: tuple[tuple[str, Keys], ...]
    motion_onset: float
    """s: when the first channel starts to move."""
    acc_scale: tuple[float, float]
    acc_misalign: tuple[tuple[float, ...], tuple[float, ...]]
    mag_misalign: tuple[tuple[float, ...], tuple[float, ...]]
    """Rotation vectors (rad) of each sensor's accelerometer and magnetometer triads from its gyro's."""
    time_offset: float
    """τ (s): sensor 2's samples are of t + τ."""
    gyr_bias: tuple[tuple[float, ...], tuple[float, ...]]
    gyr_noise: float
    acc_noise: float
    mag_noise: float
    """Share of the field's strength (white, per axis)."""
    mag_units: tuple[float, float]
    dip: float
    mag_sensor: int
    """The sensor (1 or 2) near the local disturbance."""
    mag_axis: tuple[float, ...]
    """The disturbance turns the field there about this axis (⟂ the earth field)…"""
    mag_static: float
    mag_swing: float
    mag_period: float
    mag_phase: float
    """… by mag_static + mag_swing·(1 − cos(2πt/mag_period + mag_phase))/2 (rad)."""

    def describe(self) -> str:
        """One line: what a developer needs to recognise the rig."""
        axis = f"{self.hinge_class} axis ({math.degrees(self.hinge_tilt):.0f}° from vertical)"
        elbow = f", β {math.degrees(self.elbow_angle):.0f}°" if self.joint == "2d" else ""
        l1, l2 = (100 * float(np.linalg.norm(v)) for v in (self.lever1, self.lever2))
        field = self.mag_static + self.mag_swing
        return (f"{self.joint} {self.style} {self.first}-first, {axis}{elbow}, {self.rate:g} Hz "
                f"{self.duration:.0f} s, levers {l1:.0f}/{l2:.0f} cm, τ {1e3 * self.time_offset:+.0f} ms, "
                f"acc scale {100 * (self.acc_scale[0] - 1):+.1f}/{100 * (self.acc_scale[1] - 1):+.1f} %, "
                f"bias {math.degrees(float(np.linalg.norm(self.gyr_bias[0]))):.2f}/"
                f"{math.degrees(float(np.linalg.norm(self.gyr_bias[1]))):.2f} °/s, "
                f"field ≤{math.degrees(field):.0f}° at s{self.mag_sensor}")


@dataclass(frozen=True)
class RigRecording:
    """A rig's readings (sensor frames) on one time base, and its truth."""

    t: FloatArray
    gyr1: FloatArray
    acc1: FloatArray
    mag1: FloatArray
    gyr2: FloatArray
    acc2: FloatArray
    mag2: FloatArray
    q1: FloatArray
    """(N, 4) sensor 1 → earth (ENU) at t."""
    q2: FloatArray
    """(N, 4) sensor 2 → earth at its own instant t + τ."""
    rel: FloatArray
    """(N, 4) q1* ⊗ q2: sensor 2 in sensor 1."""
    lever1: FloatArray
    """(3,) sensor 1 → the joint centre in its frame (m; :class:`agof_viz.joints.PairResult`'s lever1)."""
    lever2: FloatArray
    axis1: FloatArray
    """(3,) the hinge's (an elbow's flexion) axis in sensor 1's frame; NaN for a ball joint."""
    axis2: FloatArray
    """(3,) the hinge's axis in sensor 2's frame, an elbow's pronation axis; NaN for a ball joint."""
    field_angle: FloatArray
    """(N,) the angle (rad) between the fields the two sensors are in."""
    informative: npt.NDArray[np.bool_]
    """(N,) the motion tells the relative heading without magnetometers (:func:`informative`)."""
    informative_onset: float
    """s: the first informative sample (inf if none): the convergence clock of the bench starts here."""


# ---------------------------------------------------------------------------------------------------------
# Drawing


def _unit(rng: np.random.Generator) -> FloatArray:
    v = rng.standard_normal(3)
    return np.asarray(v / np.linalg.norm(v), dtype=np.float64)


def _random_quat(rng: np.random.Generator) -> FloatArray:
    return qt.canonical(qt.normalize(rng.standard_normal(4)))


def _small_rotvec(rng: np.random.Generator, most: float) -> FloatArray:
    return _unit(rng) * rng.uniform(0.0, most)


class _Track:
    """A channel's keyframes as they are scheduled."""

    def __init__(self, value: float) -> None:
        self.t, self.v, self.r = [0.0], [value], []  # type: list[float], list[float], list[float]

    @property
    def end(self) -> float:
        return self.t[-1]

    @property
    def value(self) -> float:
        return self.v[-1]

    def to(self, t0: float, t1: float, target: float, ramp: float = 0.0) -> None:
        if t0 < self.end - 1e-9:
            raise ValueError("overlapping moves")
        if t0 > self.end:
            self.t.append(t0)
            self.v.append(self.v[-1])
            self.r.append(0.0)
        self.t.append(t1)
        self.v.append(target)
        self.r.append(ramp)

    def keys(self, until: float) -> Keys:
        if until > self.end:
            self.to(until, until + 1.0, self.value)
        return tuple(self.t), tuple(self.v), tuple(self.r)


def _ranges(joint: str, style: str, hinge_class: str) -> dict[str, tuple[float, float]]:
    """Each channel's range (rad) for the rig's kind."""
    d = math.radians
    if joint == "1d":
        dist = {"j1": (d(0), d(140)) if style == "human" else (d(-150), d(150))}
    elif joint == "2d":
        dist = {"j1": (d(0), d(140)) if style == "human" else (d(-150), d(150)),
                "j2": (d(-80), d(80)) if style == "human" else (d(-170), d(170))}
    else:
        dist = {"j1": (d(-90), d(90)), "j2": (d(-60), d(60)), "j3": (d(-80), d(80))}
    yaw = d(90) if style == "human" else d(180)
    prox = {"yaw": (-yaw, yaw)}
    if hinge_class == "tilted":
        prox |= {"tilt_x": (d(-25), d(25)), "tilt_y": (d(-25), d(25))}
    elif hinge_class == "turning":
        prox |= {"tilt_x": (d(-100), d(100)), "tilt_y": (d(-100), d(100))}
    return prox | dist


def _script(rng: np.random.Generator, joint: str, style: str, first: str, hinge_class: str,
            duration: float, proximal_moves: bool) -> tuple[tuple[tuple[str, Keys], ...], float]:
    """The channels' keyframes and the motion onset: a first rest, a first phase where only ``first``
    moves, then any mixture, with rests; human-like exercises or robot-like moves."""
    ranges = _ranges(joint, style, hinge_class)
    prox = [c for c in PROXIMAL if c in ranges] if proximal_moves else []
    dist = [c for c in DISTAL if c in ranges]
    tracks = {c: _Track(float(rng.uniform(*ranges[c])) * (0.3 if c in PROXIMAL else 1.0)) for c in ranges}
    onset = float(rng.uniform(1.0, 5.0))
    now = onset
    first_until = onset + float(rng.uniform(*FIRST_PHASE))

    def draw(c: str) -> float:
        return float(rng.uniform(*ranges[c]))

    def human_reps(chans: list[str]) -> float:
        start = now
        if joint == "2d" and chans == ["j2"] and rng.random() < 0.7:  # pronation with the elbow bent
            tr = tracks["j1"]
            dur = float(rng.uniform(0.8, 1.8))
            tr.to(start, start + dur, float(rng.uniform(math.radians(70), math.radians(110))))
            start += dur
        reps = int(rng.integers(2, 7))
        end = start
        for c in chans:
            lo, hi = ranges[c]
            a, b = sorted((float(rng.uniform(lo, hi)), float(rng.uniform(lo, hi))))
            if b - a < 0.4 * (hi - lo):
                a, b = lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo)
            t = start
            for k in range(reps):
                half = float(rng.uniform(0.7, 2.0))
                tracks[c].to(t, t + half, b if k % 2 == 0 else a)
                t += half + float(rng.uniform(0.0, 0.5))
            end = max(end, t)
        return end

    def human_swing(chans: list[str]) -> float:
        end = now
        for c in chans:
            t = now
            for _ in range(int(rng.integers(1, 4))):
                for target in (draw(c), 0.3 * draw(c)):
                    dur = float(rng.uniform(1.0, 2.5))
                    tracks[c].to(t, t + dur, target)
                    t += dur + float(rng.uniform(0.0, 1.5))
            end = max(end, t)
        return end

    def robot_move(chans: list[str]) -> float:
        end = now
        for c in chans:
            target = draw(c)
            speed = float(rng.uniform(0.3, 2.0))
            ramp = 0.0 if rng.random() < 0.5 else float(rng.uniform(0.1, 0.35))
            dur = max(0.5, abs(target - tracks[c].value) / speed / (1.0 - ramp if ramp else 0.53))
            tracks[c].to(now, now + dur, target, ramp)
            end = max(end, now + dur)
        return end

    while now < duration - 3.0:
        alone = now < first_until
        if (alone and first == "distal") or not prox:
            pool = [dist]
        elif alone:
            pool = [prox]
        else:
            pool = [dist, prox, dist + prox]
        group = pool[int(rng.integers(len(pool)))]
        chans = [c for c in group if rng.random() < 0.6] or [group[int(rng.integers(len(group)))]]
        if style == "human":
            if group is prox:
                end = human_swing(chans)
            elif group is dist:
                end = human_reps(chans)
            else:  # a reach: the proximal and the distal together
                end = max(human_swing([c for c in chans if c in prox] or [prox[0]]),
                          human_reps([c for c in chans if c in dist] or [dist[0]]))
            rest = float(rng.uniform(0.5, 4.0)) if rng.random() < 0.85 else float(rng.uniform(5.0, 12.0))
        else:
            end = robot_move(chans)
            rest = float(rng.uniform(0.0, 3.0)) if rng.random() < 0.7 else float(rng.uniform(3.0, 10.0))
        now = end + rest
    return tuple((c, tracks[c].keys(duration + 1.0)) for c in tracks), onset


def random_rig(seed: int, joint: str = "1d") -> Rig:
    """The rig of ``seed`` for a joint of 1, 2 or 3 degrees of freedom ('1d', '2d', '3d'); the same seed
    always draws the same rig."""
    if joint not in ("1d", "2d", "3d"):
        raise ValueError(f"joint must be '1d', '2d' or '3d', not {joint!r}")
    rng = np.random.default_rng([seed, int(joint[0])])
    style = "human" if rng.random() < 0.5 else "robot"
    first = "distal" if rng.random() < 0.5 else "proximal"
    hinge_class = HINGE_CLASSES[int(rng.choice(len(HINGE_CLASSES), p=HINGE_SHARES))]
    # a base that never moves leaves a vertical hinge's or a ball joint's relative heading unobservable
    # (6D) for good: only a horizontal hinge or elbow may have one
    proximal_moves = hinge_class != "horizontal" or joint == "3d" or rng.random() < 0.6
    if not proximal_moves:
        first = "distal"
    rate = float(rng.choice(RATES))
    duration = float(rng.uniform(60.0, 120.0))
    # the first joint axis is segment 1's z: where q0 puts it
    up = np.array([0.0, 0.0, 1.0])
    if hinge_class == "vertical":
        axis = up * (1.0 if rng.random() < 0.5 else -1.0)
    elif hinge_class == "horizontal":
        az = rng.uniform(0.0, 2.0 * math.pi)
        axis = np.array([math.cos(az), math.sin(az), 0.0])
    else:
        axis = _unit(rng)
    q_axis = qt.between_vectors(up, axis) if abs(axis[2]) < 1.0 - 1e-12 else (
        np.array([1.0, 0.0, 0.0, 0.0]) if axis[2] > 0 else np.array([0.0, 1.0, 0.0, 0.0]))
    q0 = qt.normalize(qt.multiply(q_axis, qt.from_rotvec(up * rng.uniform(-math.pi, math.pi))))
    along = _unit(rng) * np.array([1.0, 1.0, 0.3])  # the segment runs mostly across its joint axis
    c1 = along / np.linalg.norm(along) * rng.uniform(0.2, 0.5)
    lever1 = _unit(rng) * rng.uniform(0.02, 0.30)
    lever2 = _unit(rng) * rng.uniform(0.02, 0.30)
    elbow = float(rng.uniform(math.radians(70), math.radians(110))) if joint == "2d" else math.nan
    motion, onset = _script(rng, joint, style, first, hinge_class, duration, proximal_moves)
    dip = float(rng.uniform(math.radians(20), math.radians(75)))
    b0 = earth_field(50.0, math.degrees(dip))
    perp = np.cross(b0, _unit(rng))
    mag_most = float(rng.uniform(0.0, math.radians(30)))
    static = float(rng.uniform(0.0, mag_most))

    def vec(v: npt.ArrayLike) -> tuple[float, ...]:
        return tuple(float(x) for x in np.asarray(v, dtype=np.float64))

    bias_most = math.radians(1.0)
    return Rig(
        seed=seed, joint=joint, style=style, first=first, hinge_class=hinge_class, rate=rate,
        duration=duration, hinge_tilt=float(math.acos(float(np.clip(axis[2], -1.0, 1.0)))),
        elbow_angle=elbow, q0=vec(qt.canonical(q0)), c1=vec(c1), lever1=vec(lever1), lever2=vec(lever2),
        mount1=vec(_random_quat(rng)), mount2=vec(_random_quat(rng)), motion=motion, motion_onset=onset,
        acc_scale=(float(1.0 + rng.uniform(-0.05, 0.05)), float(1.0 + rng.uniform(-0.05, 0.05))),
        acc_misalign=(vec(_small_rotvec(rng, math.radians(2))), vec(_small_rotvec(rng, math.radians(2)))),
        mag_misalign=(vec(_small_rotvec(rng, math.radians(2))), vec(_small_rotvec(rng, math.radians(2)))),
        time_offset=float(rng.uniform(-0.02, 0.02)),
        gyr_bias=(vec(_small_rotvec(rng, bias_most)), vec(_small_rotvec(rng, bias_most))),
        gyr_noise=float(rng.uniform(0.005, 0.02)), acc_noise=float(rng.uniform(0.02, 0.1)),
        mag_noise=float(rng.uniform(0.005, 0.02)),
        mag_units=(float(10.0 ** rng.uniform(-2.0, 3.0)), float(10.0 ** rng.uniform(-2.0, 3.0))),
        dip=dip, mag_sensor=int(rng.integers(1, 3)), mag_axis=vec(perp / np.linalg.norm(perp)),
        mag_static=static, mag_swing=mag_most - static, mag_period=float(rng.uniform(15.0, 60.0)),
        mag_phase=float(rng.uniform(0.0, 2.0 * math.pi)),
    )


def ideal(rig: Rig) -> Rig:
    """The same rig with perfect, synchronous sensors in one uniform field (for checking the physics)."""
    zero = (0.0, 0.0, 0.0)
    return dataclasses.replace(rig, acc_scale=(1.0, 1.0), acc_misalign=(zero, zero),
                               mag_misalign=(zero, zero), time_offset=0.0, gyr_bias=(zero, zero),
                               gyr_noise=0.0, acc_noise=0.0,
                               mag_noise=0.0, mag_units=(1.0, 1.0), mag_static=0.0, mag_swing=0.0)


# ---------------------------------------------------------------------------------------------------------
# Simulating


def _cruise(u: FloatArray, r: FloatArray) -> FloatArray:
    """Share of a move done at u ∈ [0, 1] at a constant speed between velocity ramps of share r ∈ (0, ½]
    shaped by the minimum-jerk polynomial (so the velocity is C², like a minimum-jerk arc's)."""

    def area(x: FloatArray) -> FloatArray:  # ∫₀ˣ minimum_jerk
        x = np.clip(x, 0.0, 1.0)
        return np.asarray(x**4 * (2.5 + x * (-3.0 + x)), dtype=np.float64)

    done = np.where(u < r, r * area(u / r),
                    np.where(u > 1.0 - r, (1.0 - r) - r * area((1.0 - u) / r), 0.5 * r + (u - r)))
    return np.asarray(done / (1.0 - r), dtype=np.float64)


def channel(keys: Keys, t: FloatArray) -> FloatArray:
    """A channel's angle (rad) at times ``t``: from keyframe to keyframe a minimum-jerk arc, or a
    constant-speed stretch where the segment's ramp share is > 0."""
    times, values, ramps = (np.asarray(x, dtype=np.float64) for x in keys)
    i = np.clip(np.searchsorted(times, t, side="right") - 1, 0, times.shape[0] - 2)
    u = np.clip((t - times[i]) / (times[i + 1] - times[i]), 0.0, 1.0)
    done = minimum_jerk(u)
    cruise = ramps[i] > 0.0
    if cruise.any():
        done[cruise] = _cruise(u[cruise], ramps[i][cruise])
    return np.asarray(values[i] + (values[i + 1] - values[i]) * done, dtype=np.float64)


def _turn(axis: npt.ArrayLike, angle: FloatArray) -> FloatArray:
    return qt.from_rotvec(np.outer(angle, np.asarray(axis, dtype=np.float64)))


def segments(rig: Rig, t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Segment 1's and 2's orientations (N, 4) and the joint centre (N, 3) at times ``t``."""
    ang = {name: channel(keys, t) for name, keys in rig.motion}
    zero = np.zeros_like(t)
    x, y, z = np.eye(3)
    prox = qt.multiply(qt.multiply(_turn(z, ang.get("yaw", zero)), _turn(x, ang.get("tilt_x", zero))),
                       _turn(y, ang.get("tilt_y", zero)))
    seg1 = qt.multiply(prox, np.asarray(rig.q0))
    joint = _turn(z, ang["j1"])
    if rig.joint == "2d":
        b = rig.elbow_angle
        joint = qt.multiply(joint, _turn((0.0, math.sin(b), math.cos(b)), ang["j2"]))
    elif rig.joint == "3d":
        joint = qt.multiply(qt.multiply(joint, _turn(x, ang["j2"])), _turn(y, ang["j3"]))
    seg2 = qt.multiply(seg1, joint)
    centre = qt.rotate(seg1, np.broadcast_to(np.asarray(rig.c1), (t.shape[0], 3)))
    return seg1, seg2, centre


def _poses(rig: Rig, t: FloatArray) -> dict[str, FloatArray]:
    """Both sensors' orientations (N, 4) and positions (N, 3), segment 1, the joint's relative orientation
    and the joint centre at times ``t``."""
    seg1, seg2, centre = segments(rig, t)
    n = t.shape[0]
    p1 = centre + qt.rotate(seg1, np.broadcast_to(np.asarray(rig.lever1), (n, 3)))
    p2 = centre + qt.rotate(seg2, np.broadcast_to(np.asarray(rig.lever2), (n, 3)))
    return {"q1": qt.multiply(seg1, np.asarray(rig.mount1)), "q2": qt.multiply(seg2, np.asarray(rig.mount2)),
            "p1": p1, "p2": p2, "seg1": seg1, "seg2": seg2, "joint": qt.multiply(qt.conjugate(seg1), seg2),
            "centre": centre}


def _kinematics(rig: Rig, t: FloatArray) -> dict[str, FloatArray]:
    """At times ``t``: the poses of :func:`_poses`, and for each sensor k its body rate ``rate{k}`` (rad/s,
    its frame) and specific force ``force{k}`` (m/s², its frame), the joint centre's acceleration ``jacc``
    (world), the joint's relative rate ``jrate`` (rad/s, segment 1) and segment 1's rate ``prate`` (rad/s,
    world), by central differences of the motion."""
    lo, mid, hi = _poses(rig, t - STEP), _poses(rig, t), _poses(rig, t + STEP)
    up = np.array([0.0, 0.0, GRAVITY])
    out = dict(mid)
    for k in (1, 2):
        q = mid[f"q{k}"]
        out[f"rate{k}"] = qt.to_rotvec(qt.multiply(qt.conjugate(lo[f"q{k}"]), hi[f"q{k}"])) / (2.0 * STEP)
        acc = (hi[f"p{k}"] - 2.0 * mid[f"p{k}"] + lo[f"p{k}"]) / (STEP * STEP)
        out[f"force{k}"] = qt.rotate_inverse(q, acc + up)
    out["jacc"] = (hi["centre"] - 2.0 * mid["centre"] + lo["centre"]) / (STEP * STEP)
    out["jrate"] = qt.to_rotvec(qt.multiply(qt.conjugate(lo["joint"]), hi["joint"])) / (2.0 * STEP)
    out["prate"] = qt.to_rotvec(qt.multiply(hi["seg1"], qt.conjugate(lo["seg1"]))) / (2.0 * STEP)  # world
    return out


INFORMATIVE_ACC = 0.3
"""m/s²: a horizontal joint-centre acceleration that tells the relative heading (6D) …"""
INFORMATIVE_RATE = 0.3
"""… or (rad/s) the horizontal part of the rotation both segments share (that the joint's freedom does not
absorb: for a hinge the proximal rate off its axis, for an elbow along the normal of its two axes, for a
ball joint all of it while the joint is still): both gyros see it, in their own frames."""
INFORMATIVE_TILT = 0.2
"""rad/s: the joint centre's acceleration tells the heading only while segment 1 turns about a horizontal
axis by at least this. Its pivot is fixed, so while it turns only about the vertical, the whole rig turned
about that vertical axis — the joint centre and segment 2 with it, the lever arms rotated to match — reads
exactly the same on both sensors: the lever arms, which are fitted, absorb any relative heading."""
STILL_JOINT = 0.05
"""rad/s: a joint rate below this is a joint held still."""


def informative(rig: Rig, kin: dict[str, FloatArray]) -> npt.NDArray[np.bool_]:
    """Samples whose motion makes the relative heading observable without magnetometers (and without the
    lever arms known): the joint centre accelerates horizontally while segment 1 tilts
    (``INFORMATIVE_ACC``, ``INFORMATIVE_TILT``), or both segments turn together about a horizontal axis
    (``INFORMATIVE_RATE``). A hinge or an elbow turning on a still proximal segment tells nothing: sensor 1
    sees only gravity, and sensor 2 turns about an axis any heading of it fits; nor does a rig turning only
    about the vertical (``INFORMATIVE_TILT``). Without informative samples no 6D method can know the
    relative heading, and a tracker should not claim it."""
    n = kin["seg1"].shape[0]
    rate = kin["prate"]
    tilting = np.linalg.norm(rate[:, :2], axis=1) > INFORMATIVE_TILT
    info = (np.linalg.norm(kin["jacc"][:, :2], axis=1) > INFORMATIVE_ACC) & tilting
    if rig.joint == "3d":
        shared = np.where((np.linalg.norm(kin["jrate"], axis=1) < STILL_JOINT)[:, None], rate, 0.0)
    else:
        hinge = qt.rotate(kin["seg1"], np.broadcast_to([0.0, 0.0, 1.0], (n, 3)))
        if rig.joint == "1d":
            shared = rate - np.sum(rate * hinge, axis=1, keepdims=True) * hinge
        else:
            b = rig.elbow_angle
            pron = qt.rotate(kin["seg2"], np.broadcast_to([0.0, math.sin(b), math.cos(b)], (n, 3)))
            normal = np.cross(hinge, pron)
            normal /= np.linalg.norm(normal, axis=1, keepdims=True)
            shared = np.sum(rate * normal, axis=1, keepdims=True) * normal
    info |= np.linalg.norm(shared[:, :2], axis=1) > INFORMATIVE_RATE
    return np.asarray(info, dtype=bool)


def field_angle(rig: Rig, t: FloatArray) -> FloatArray:
    """The disturbance's angle (rad) at times ``t``: how far the field at sensor ``mag_sensor`` is turned."""
    wave = 0.5 * (1.0 - np.cos(2.0 * math.pi * t / rig.mag_period + rig.mag_phase))
    return np.asarray(rig.mag_static + rig.mag_swing * wave, dtype=np.float64)


def simulate(rig: Rig) -> RigRecording:
    """The rig's readings and truth, sampled at ``rig.rate`` for ``rig.duration`` s (deterministic: the
    noise is drawn from the rig's seed)."""
    t = np.arange(0.0, rig.duration, 1.0 / rig.rate)
    n = t.shape[0]
    rng = np.random.default_rng([rig.seed, int(rig.joint[0]), 1])
    b0 = earth_field(50.0, math.degrees(rig.dip))
    out: dict[str, FloatArray] = {}
    # both sensors' instants in one pass: sensor 1's rows from the first half, sensor 2's from the second
    both = _kinematics(rig, np.concatenate([t, t + rig.time_offset]))
    kin = {k: {name: v[:n] if k == 1 else v[n:] for name, v in both.items()} for k in (1, 2)}
    for k in (1, 2):
        tk = t + (rig.time_offset if k == 2 else 0.0)
        q, rate, force = kin[k][f"q{k}"], kin[k][f"rate{k}"], kin[k][f"force{k}"]
        noise = rng.standard_normal((3, n, 3))  # drawn whatever the levels, so ideal() keeps the streams
        field = np.broadcast_to(b0, (n, 3))
        if k == rig.mag_sensor:
            field = qt.rotate(_turn(rig.mag_axis, field_angle(rig, tk)), field)
        acc = qt.rotate_inverse(qt.from_rotvec(rig.acc_misalign[k - 1]), force) * rig.acc_scale[k - 1]
        mag = qt.rotate_inverse(qt.from_rotvec(rig.mag_misalign[k - 1]), qt.rotate_inverse(q, field))
        out[f"q{k}"] = q
        out[f"gyr{k}"] = rate + np.asarray(rig.gyr_bias[k - 1]) + rig.gyr_noise * noise[0]
        out[f"acc{k}"] = acc + rig.acc_noise * noise[1]
        out[f"mag{k}"] = (mag + rig.mag_noise * float(np.linalg.norm(b0)) * noise[2]) * rig.mag_units[k - 1]
    info = informative(rig, kin[1])
    after = info & (t >= rig.motion_onset)
    m1, m2 = np.asarray(rig.mount1), np.asarray(rig.mount2)
    if rig.joint == "3d":
        axis1 = axis2 = np.full(3, np.nan)
    else:
        b = rig.elbow_angle
        axis1 = qt.rotate_inverse(m1, np.array([0.0, 0.0, 1.0]))
        second = (0.0, 0.0, 1.0) if rig.joint == "1d" else (0.0, math.sin(b), math.cos(b))
        axis2 = qt.rotate_inverse(m2, np.asarray(second))
    return RigRecording(
        t=t, gyr1=out["gyr1"], acc1=out["acc1"], mag1=out["mag1"], gyr2=out["gyr2"], acc2=out["acc2"],
        mag2=out["mag2"], q1=out["q1"], q2=out["q2"], rel=qt.multiply(qt.conjugate(out["q1"]), out["q2"]),
        lever1=-qt.rotate_inverse(m1, np.asarray(rig.lever1)),
        lever2=-qt.rotate_inverse(m2, np.asarray(rig.lever2)),
        axis1=axis1, axis2=axis2,
        field_angle=field_angle(rig, t + (rig.time_offset if rig.mag_sensor == 2 else 0.0)),
        informative=info, informative_onset=float(t[after][0]) if after.any() else math.inf,
    )
