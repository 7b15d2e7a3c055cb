"""A simulated right arm (upper arm + forearm) wearing two MARG sensors, with ground truth.

Why: the live app, the filters and the joint-angle code need a source whose truth is known exactly:
segment and sensor orientations, ISB joint angles and joint positions, at the instants the sensors sample.

The parts: the arm, its frames, joint angles and script (:mod:`agof_viz.sources.sim_arm`); the sensors'
errors and disturbances (:mod:`agof_viz.sources.sim_sensors`); here the configuration, the recording and
the :class:`Simulator` that puts them together, in batch or streamed. Every public name of the parts is
importable from here too.

As a source (``sim://arm?…``, any ``SimConfig`` field as a query option) the stream is paced by
``speed``: 1 real time (the default), 2 twice as fast, 0 flat out, as fast as the consumer reads, with
a bounded queue in between and nothing dropped. The timestamps are sample time at the nominal rate at
any speed, so everything downstream runs on sample time; ``seconds=N`` makes the stream N seconds long,
after which the source is "finished" (``sim://arm?speed=0&seconds=30``: 30 s of data in a fraction of
that).

Switchable disturbances (:class:`Disturbances`, all off by default) for tuning a filter against: a magnet
on a table near the forearm (``magnet`` µT at the sensor, ``magnet_distance`` m), a shaking translation of
the arm (``shake`` m/s², ``shake_hz`` Hz), a gyro-bias step (``bias_step`` rad/s) and gyro saturation
(``gyr_range`` rad/s), e.g. ``sim://arm?magnet=60&magnet_distance=0.05&shake=5&shake_hz=3&bias_step=0.02&
gyr_range=8.7``. While the stream runs, :meth:`Simulator.set_disturbances` (also on the source that
``open_source("sim://arm")`` returns, with the ``disturbances`` read-back) changes them from the next block
of 0.05 s of sample time. The truth stays the undisturbed arm's.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.sources.base import MargSample
from agof_viz.sources.sim_arm import (
    ANGLE_NAMES,
    WINTER_FRACTIONS,
    Move,
    Phase,
    Script,
    arm_script,
    compose_forearm,
    compose_humerus,
    default_mounting,
    minimum_jerk,
    thorax_quat,
)
from agof_viz.sources.sim_sensors import (
    DISTURBANCE_FIELDS,
    MAGNET_POSE_TIME,
    SHAKE_DIRECTION,
    Disturbances,
    GyroBias,
    MagDisturbance,
    MagnetPose,
    SensorErrors,
    default_disturbances,
    disturb,
    magnet_dipole,
    noise_draws,
)
from agof_viz.synthetic import earth_field, marg_from_motion

__all__ = [
    "ANGLE_NAMES", "DISTURBANCE_FIELDS", "EMIT_BLOCK", "MAGNET_POSE_TIME", "SHAKE_DIRECTION",
    "WINTER_FRACTIONS", "Disturbances", "MagDisturbance", "Move", "Phase", "Script", "SimConfig",
    "SimRecording", "Simulator", "arm_script", "compose_forearm", "compose_humerus", "default_disturbances",
    "default_mounting", "minimum_jerk", "thorax_quat",
]

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

EMIT_BLOCK = 0.05
"""Sample time (s) per block to which :meth:`Simulator.stream` applies the disturbances in force: a change
shows in the stream at most this much sample time after the samples already handed out."""


# ---------------------------------------------------------------------------------------------------------
# Configuration and recording


@dataclass
class SimConfig:
    """Everything the simulated arm and its sensors depend on; ``noise=False`` gives ideal sensors."""

    rate: float = 100.0
    """Nominal sample rate (Hz)."""
    seed: int = 0
    height: float = 1.75
    """Body height (m) for Winter's segment lengths."""
    upper_arm: float | None = None
    """Shoulder–elbow length (m); None = 0.186 · height."""
    forearm: float | None = None
    """Elbow–wrist length (m); None = 0.146 · height."""
    hand: float | None = None
    """Hand length (m), for drawing only; None = 0.108 · height."""
    heading: float = 0.0
    """Compass bearing the subject faces (degrees clockwise from north)."""
    gravity: float = 9.81
    field_strength: float = 50.0
    """Earth field (µT)."""
    dip: float = 60.0
    """Magnetic dip (degrees, field pointing down)."""
    noise: bool = True
    """Master switch: False turns every sensor error off (noise, bias, drift, scale, jitter)."""
    gyr_noise: float = 0.005
    """White noise std (rad/s)."""
    acc_noise: float = 0.05
    """White noise std (m/s²)."""
    mag_noise: float = 0.3
    """White noise std (µT)."""
    gyr_bias: float = math.radians(0.3)
    """Std (rad/s) of the initial gyro bias, drawn per sensor and axis from the seed."""
    gyr_bias_drift: float = math.radians(0.002)
    """Random-walk intensity of the bias (rad/s per √s)."""
    drift_interval: float = 1.0
    """Knot spacing (s) of the bias random walk (linear between knots)."""
    scale_error: float = 0.005
    """Std of the per-axis scale errors (fraction), drawn per sensor, signal and axis."""
    jitter: float | None = None
    """Half-width (s) of the uniform jitter of the sampling instants; must stay below half a period.
    None: 0.5 ms, or a tenth of the sample period at rates above 200 Hz."""
    disturbances: bool | tuple[MagDisturbance, ...] = True
    """True = :func:`default_disturbances`, False = none, or explicit events."""
    mounting: tuple[Quat, Quat] | None = None
    """Segment ← sensor rotations; None = :func:`default_mounting`."""
    sensor_offsets: tuple[Vec3, Vec3] | None = None
    """Sensor positions (m) in the segment frame from the proximal joint; None = 60 % down the upper
    arm 4 cm lateral (+Z), 80 % down the forearm 3 cm dorsal (−X)."""
    script: Script = field(default_factory=arm_script)
    accel_step: float = 1e-3
    """Step h (s) of the central second difference giving the linear acceleration."""
    magnetometer: bool = True
    """False: a 6D board, whose samples carry no magnetometer reading (``sim://arm?magnetometer=false``)."""
    wobble: float = 0.0
    """Soft-tissue wobble (rad): each sensor turns on its segment by up to this much, a few hertz, as
    skin and muscle carry it when the segment accelerates (scaled by the sensor's linear acceleration,
    full at 5 m/s²); the truth (``sensor_quat``) includes it, the segments and joint angles do not."""
    wobble_hz: float = 6.0
    """Centre frequency (Hz) of the wobble (three components at 0.7, 1 and 1.3 times it)."""
    seconds: float | None = None
    """Length (s of sample time) of :meth:`Simulator.stream`, which then ends (a source reports
    "finished"); None = endless. ``sim://arm?seconds=30&speed=0`` is a finite stream delivered flat out."""
    # Switchable disturbances (see :class:`Disturbances` for the models; all off by default)
    magnet: float = 0.0
    """Field (µT) a magnet on the table adds at the forearm sensor in the elbow-90° pose; 0 = none."""
    magnet_distance: float = 0.05
    """Distance (m) from that magnet to the forearm sensor in that pose."""
    shake: float = 0.0
    """Amplitude (m/s²) of a shaking translation of the arm; 0 = none."""
    shake_hz: float = 3.0
    """Frequency (Hz) of the shake."""
    bias_step: float | tuple[float, float, float] | str = 0.0
    """Gyro-bias step (rad/s): one number for each axis, or three (``"0.02,0,-0.01"`` in a URL)."""
    gyr_range: float | None = None
    """Gyro saturation (rad/s per axis, e.g. 8.73 = ±500 °/s); None or 0 = unlimited."""


@dataclass(frozen=True)
class SimRecording:
    """A window of simulated data with its ground truth (sensor index 0 = upper arm, 1 = forearm)."""

    t: FloatArray
    """(N,) s, the actual (jittered) sampling instants, shared by both sensors."""
    gyr: FloatArray
    """(2, N, 3) rad/s, sensor frame."""
    acc: FloatArray
    """(2, N, 3) m/s², specific force in the sensor frame."""
    mag: FloatArray
    """(2, N, 3) µT, sensor frame."""
    sensor_quat: FloatArray
    """(2, N, 4) truth, sensor → ENU."""
    segment_quat: FloatArray
    """(2, N, 4) truth, humerus and forearm → ENU."""
    thorax_quat: FloatArray
    """(4,) thorax → ENU."""
    angles: dict[str, FloatArray]
    """Degrees, (N,) each, see :data:`ANGLE_NAMES`."""
    positions: dict[str, FloatArray]
    """Metres, (N, 3) each: shoulder, elbow, wrist, upper_arm_sensor, forearm_sensor."""
    mounting: FloatArray
    """(2, 4) segment ← sensor."""
    lengths: dict[str, float]
    """upper_arm, forearm, hand (m)."""
    gyr_bias: FloatArray
    """(2, N, 3) rad/s, the true bias at each sample."""
    mag_disturbance: FloatArray
    """(2, N, 3) µT, the world-frame field added to the earth field at each sensor."""
    scale_error: dict[str, FloatArray]
    """gyr, acc, mag: (2, 3) true per-axis scale errors (fraction)."""
    shake_acc: FloatArray | None = None
    """(2, N, 3) m/s², the world-frame shaking acceleration added at each sensor (None: none)."""
    disturbances: Disturbances = field(default_factory=lambda: Disturbances())
    """The switchable disturbances applied to this window (:meth:`Simulator.generate`: those in force)."""

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def samples(self) -> list[MargSample]:
        """Time-ordered samples, sensor 0 then 1 at each instant, with the true orientation."""
        t = self.t.tolist()
        gyr, acc, mag, quat = (a.tolist() for a in (self.gyr, self.acc, self.mag, self.sensor_quat))
        return [
            MargSample(s, t[k], tuple(gyr[s][k]), tuple(acc[s][k]),
                       None if mag[s][k][0] != mag[s][k][0] else tuple(mag[s][k]), tuple(quat[s][k]))
            for k in range(len(t))
            for s in (0, 1)
        ]


# ---------------------------------------------------------------------------------------------------------
# Simulator


class Simulator:
    """Two MARG sensors on a scripted right arm; deterministic for a given seed, in batch or streamed.

    ``events`` are the scripted magnetic events (``SimConfig.disturbances``); ``disturbances`` are the
    switchable ones in force (:class:`Disturbances`), changed with :meth:`set_disturbances`."""

    SENSOR_NAMES = ("upper_arm", "forearm")

    def __init__(self, config: SimConfig | None = None, **overrides: object) -> None:
        cfg = replace(config if config is not None else SimConfig(), **overrides)  # a private copy
        if cfg.rate <= 0:
            raise ValueError("rate must be positive")
        self.config = cfg
        self.errors = SensorErrors.of(cfg)
        if not 0.0 <= self.errors.jitter < 0.5 / cfg.rate:
            raise ValueError("jitter must be below half a sample period, or timestamps could reorder")
        if cfg.seconds is not None and not (cfg.seconds > 0 and math.isfinite(cfg.seconds)):
            raise ValueError(f"seconds must be positive (None: endless), got {cfg.seconds}")
        self.lengths: dict[str, float] = {
            name: float(getattr(cfg, name) if getattr(cfg, name) is not None else frac * cfg.height)
            for name, frac in WINTER_FRACTIONS.items()
        }
        self.thorax = thorax_quat(cfg.heading)
        self.mounting = (
            default_mounting() if cfg.mounting is None else qt.normalize(np.asarray(cfg.mounting, float))
        )
        if cfg.sensor_offsets is None:
            lu, lf = self.lengths["upper_arm"], self.lengths["forearm"]
            self.offsets = np.array([[0.0, -0.6 * lu, 0.04], [-0.03, -0.8 * lf, 0.0]])
        else:
            self.offsets = np.asarray(cfg.sensor_offsets, dtype=np.float64).reshape(2, 3)
        if cfg.disturbances is True:
            self.events = default_disturbances()
        elif cfg.disturbances is False:
            self.events = ()
        else:
            self.events = tuple(cfg.disturbances)
        """The scripted magnetic events (``SimConfig.disturbances``), part of the script's environment."""
        self._lock = threading.Lock()
        self._disturbances = Disturbances(**{name: getattr(cfg, name) for name in DISTURBANCE_FIELDS})
        pos = self.kinematics([MAGNET_POSE_TIME])[2]
        self._magnet_pose: MagnetPose = (pos["forearm_sensor"][0].copy(),
                                         qt.rotate(self.thorax, [1.0, 0.0, 0.0]),
                                         qt.rotate(self.thorax, [0.0, 0.0, 1.0]))
        self.field = earth_field(cfg.field_strength, cfg.dip)
        # per-seed constants; standard normals scaled afterwards, so a changed std keeps the draw
        const = np.random.default_rng([cfg.seed, 0])
        self.bias0 = self.errors.gyr_bias * const.standard_normal((2, 3))
        scales = self.errors.scale_error * const.standard_normal((3, 2, 3))
        self.scale_error = {"gyr": scales[0], "acc": scales[1], "mag": scales[2]}
        # the wobble's components: per sensor, axis and component a weight and a phase (fixed per seed)
        wob = np.random.default_rng([cfg.seed, 3])
        self._wobble_weight = wob.uniform(0.3, 1.0, (2, 3, 3)) / 3.0
        self._wobble_phase = wob.uniform(0.0, 2.0 * math.pi, (2, 3, 3))
        self._gyr_bias = GyroBias(cfg.seed, self.bias0, self.errors.gyr_bias_drift, cfg.drift_interval)

    @property
    def script(self) -> Script:
        return self.config.script

    # --- switchable disturbances ------------------------------------------------------------------------

    @property
    def disturbances(self) -> Disturbances:
        """The switchable disturbances in force now (a frozen :class:`Disturbances`)."""
        with self._lock:
            return self._disturbances

    @disturbances.setter
    def disturbances(self, value: Disturbances) -> None:
        if not isinstance(value, Disturbances):
            raise TypeError(f"need a Disturbances, got {type(value).__name__}")
        with self._lock:
            self._disturbances = value

    def set_disturbances(self, **changes: object) -> Disturbances:
        """Change some disturbances (``magnet=60``, ``shake=0``, ``gyr_range=None``, …; the field names of
        :class:`Disturbances`) and return those now in force. Thread-safe: call it from any thread while
        :meth:`stream` runs. A change applies to every sample produced after it: :meth:`stream` takes the
        disturbances in force for each block of :data:`EMIT_BLOCK` (0.05 s) of sample time as it hands
        the block out, so a change shows in the stream at most 0.05 s of sample time after the samples
        already handed out (plus what a reader has queued: nothing at speed 1, where a PacedSource
        hands samples on as they fall due, so within 0.05 s of real time). An invalid value raises
        ``ValueError`` and changes nothing."""
        with self._lock:
            self._disturbances = self._disturbances.replace(**changes)
            return self._disturbances

    def magnet_moment(self, d: Disturbances | None = None) -> FloatArray:
        """The magnet's dipole moment (A·m², ENU) for ``d`` (default: those in force); zero without one."""
        return magnet_dipole(self.disturbances if d is None else d, self._magnet_pose)[1]

    def magnet_position(self, d: Disturbances | None = None) -> FloatArray:
        """Where the magnet lies (m, ENU, shoulder at the origin): ``magnet_distance`` in front of the
        forearm sensor (along the facing direction, towards the hand) in the magnet's pose
        (:data:`MAGNET_POSE_TIME`)."""
        return magnet_dipole(self.disturbances if d is None else d, self._magnet_pose)[0]

    # --- public -----------------------------------------------------------------------------------------

    def generate(self, duration: float, start: float = 0.0) -> SimRecording:
        """Samples whose nominal instants k/rate lie in [start, start + duration)."""
        if duration <= 0 or start < 0:
            raise ValueError("need duration > 0 and start ≥ 0")
        base = self._window(self._index(start), self._index(start + duration))
        return disturb(base, self.disturbances, self._magnet_pose)

    def stream(self, chunk: float = 1.0, start: float = 0.0) -> Iterator[MargSample]:
        """Time-ordered samples from ``start``, generated ``chunk`` seconds at a time, endless or for
        ``config.seconds`` (then exactly :meth:`generate`'s samples of that span).

        Nothing here paces them: the consumer does (a ``PacedSource`` in real time, scaled, or flat out
        with ``speed=0``), and a lazy generator is bounded by construction — a window is computed only
        when the previous one has been taken, so a slow reader holds back production instead of
        queuing it. The timestamps are sample time at the nominal rate whatever the pace.

        The switchable disturbances (:meth:`set_disturbances`) in force are taken for each block of
        :data:`EMIT_BLOCK` s of sample time as it is handed out, so a change shows within that much
        sample time; with the disturbances unchanged the samples are :meth:`generate`'s."""
        n = max(1, round(chunk * self.config.rate))
        block = max(1, round(EMIT_BLOCK * self.config.rate))
        k = self._index(start)
        end = math.inf if self.config.seconds is None else self._index(start + self.config.seconds)
        while k < end:
            k1 = int(min(k + n, end))
            base = self._window(k, k1)
            for a in range(0, k1 - k, block):
                part = _slice(base, a, min(a + block, k1 - k))
                yield from disturb(part, self.disturbances, self._magnet_pose).samples()
            k = k1

    def kinematics(self, t: npt.ArrayLike) -> tuple[dict[str, FloatArray], FloatArray, dict[str, FloatArray]]:
        """Truth at arbitrary times: angles (degrees), segment quats (2, N, 4), positions (N, 3) each."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        ang = self.script.angles(t)
        hum = compose_humerus(
            self.thorax, ang["shoulder_plane"], ang["shoulder_elevation"], ang["shoulder_axial"]
        )
        fore = compose_forearm(hum, ang["elbow_flexion"], ang["elbow_carrying"], ang["elbow_pronation"])
        y = np.array([0.0, 1.0, 0.0])
        shoulder = np.zeros((t.shape[0], 3))
        elbow = shoulder - self.lengths["upper_arm"] * qt.rotate(hum, y)
        wrist = elbow - self.lengths["forearm"] * qt.rotate(fore, y)
        pos = {
            "shoulder": shoulder,
            "elbow": elbow,
            "wrist": wrist,
            "upper_arm_sensor": shoulder + qt.rotate(hum, self.offsets[0]),
            "forearm_sensor": elbow + qt.rotate(fore, self.offsets[1]),
        }
        return ang, np.stack([hum, fore]), pos

    # --- internals --------------------------------------------------------------------------------------

    def _index(self, time: float) -> int:
        """First sample index whose nominal instant is at or after ``time``."""
        return math.ceil(time * self.config.rate - 1e-9)

    def _sensor_positions(self, t: FloatArray) -> FloatArray:
        pos = self.kinematics(t)[2]
        return np.stack([pos["upper_arm_sensor"], pos["forearm_sensor"]])

    def _wobble(self, t: FloatArray, lin: FloatArray, s: int) -> FloatArray:
        """Sensor ← its place on the segment (N, 4): a few-hertz turn that grows with the linear
        acceleration, a function of time alone (any window of the timeline gives the same values)."""
        amp = self.config.wobble
        if amp == 0.0:
            out = np.zeros((t.shape[0], 4))
            out[:, 0] = 1.0
            return out
        freq = self.config.wobble_hz * np.array([0.7, 1.0, 1.3])
        waves = np.sin(2.0 * math.pi * freq[None, None, :] * t[:, None, None] + self._wobble_phase[s][None])
        turn = np.sum(self._wobble_weight[s][None] * waves, axis=2)  # (N, 3), |·| ≤ 1 per axis
        drive = np.minimum(1.0, np.linalg.norm(lin, axis=1) / 5.0)
        return qt.from_rotvec(amp * drive[:, None] * turn)

    def _window(self, k0: int, k1: int) -> SimRecording:
        """Samples k0 ≤ k < k1; index k0 − 1 is evaluated too, for the gyro's first interval."""
        cfg, err = self.config, self.errors
        k = np.arange(k0 - 1, k1, dtype=np.int64)
        jit, n_gyr, n_acc, n_mag = noise_draws(cfg.seed, k)
        t = k / cfg.rate + err.jitter * jit
        if k0 == 0:
            t[1] = max(t[1], 0.0)  # the first instant is not before the clock starts
        ang, seg, pos = self.kinematics(t)
        # linear acceleration: central second difference of the continuous script, not of the grid
        h = cfg.accel_step
        here = np.stack([pos["upper_arm_sensor"], pos["forearm_sensor"]])
        lin = (self._sensor_positions(t + h) - 2.0 * here + self._sensor_positions(t - h)) / (h * h)
        sensor = np.stack([qt.multiply(qt.multiply(seg[s], self.mounting[s]), self._wobble(t, lin[s], s))
                           for s in (0, 1)])
        t_loop = np.mod(t, self.script.period)
        dist = np.zeros((2, t.shape[0], 3))
        for ev in self.events:
            dist[ev.sensor] += ev.field(t_loop)
        # The physics is synthetic.marg_from_motion's, noise-free; errors are added below per sample
        # index so that a window's values do not depend on how the timeline was cut into windows.
        quiet = np.random.default_rng(0)
        ideal = [
            marg_from_motion(t, sensor[s], rng=quiet, lin_acc=lin[s], field_enu=self.field,
                             mag_disturbance=dist[s], gyr_noise=0.0, acc_noise=0.0, mag_noise=0.0,
                             gravity=cfg.gravity)
            for s in (0, 1)
        ]
        gyr, acc, mag = (np.stack([ideal[s][i] for s in (0, 1)])[:, 1:] for i in range(3))
        bias = self._gyr_bias.at(t[1:])
        sc = self.scale_error
        gyr = gyr * (1.0 + sc["gyr"][:, None, :]) + bias + err.gyr_noise * n_gyr[:, 1:]
        acc = acc * (1.0 + sc["acc"][:, None, :]) + err.acc_noise * n_acc[:, 1:]
        mag = mag * (1.0 + sc["mag"][:, None, :]) + err.mag_noise * n_mag[:, 1:]
        if not cfg.magnetometer:
            mag = np.full_like(mag, np.nan)  # a 6D board: no reading (a NaN row, as the kernel reads it)
        return SimRecording(
            t=t[1:],
            gyr=gyr,
            acc=acc,
            mag=mag,
            sensor_quat=sensor[:, 1:],
            segment_quat=seg[:, 1:],
            thorax_quat=self.thorax.copy(),
            angles={name: a[1:] for name, a in ang.items()},
            positions={name: p[1:] for name, p in pos.items()},
            mounting=self.mounting.copy(),
            lengths=dict(self.lengths),
            gyr_bias=bias,
            mag_disturbance=dist[:, 1:],
            scale_error={name: s.copy() for name, s in sc.items()},
        )


def _slice(rec: SimRecording, a: int, b: int) -> SimRecording:
    """Samples a ≤ i < b of a window (views, not copies)."""
    return replace(
        rec, t=rec.t[a:b], gyr=rec.gyr[:, a:b], acc=rec.acc[:, a:b], mag=rec.mag[:, a:b],
        sensor_quat=rec.sensor_quat[:, a:b], segment_quat=rec.segment_quat[:, a:b],
        angles={name: v[a:b] for name, v in rec.angles.items()},
        positions={name: v[a:b] for name, v in rec.positions.items()},
        gyr_bias=rec.gyr_bias[:, a:b], mag_disturbance=rec.mag_disturbance[:, a:b],
        shake_acc=None if rec.shake_acc is None else rec.shake_acc[:, a:b],
    )
