"""The simulated sensors' model: their errors, drawn so that any window of the timeline gives the same
values, and the disturbances of their environment (scripted magnetic events, and the switchable magnet,
shake, bias step and saturation).

Why apart: the arm's motion (:mod:`agof_viz.sources.sim_arm`) is the truth; this is what the readings add
to it, and :mod:`agof_viz.sources.simulator` applies it.

Sensor errors are drawn per sample index from counter-based generators (seed, block), and the gyro
bias drift is a random walk on a fixed knot grid, so any window (batch or streamed chunks) gives the
same values for the same seed.

Switchable disturbances (:class:`Disturbances`, all off by default) act on the readings only and are added
to a finished window (:func:`disturb`): each is linear in the ideal signal, so that equals simulating them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.synthetic import MU0_OVER_4PI_UT, dipole_field

if TYPE_CHECKING:
    from agof_viz.sources.simulator import SimConfig, SimRecording

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
MagnetPose = tuple[FloatArray, FloatArray, FloatArray]
"""The forearm sensor's position (m) in the magnet's pose, the thorax's forward axis (where the magnet lies
from there) and its right axis (the moment's direction), in ENU."""

_BLOCK = 1024
"""Samples per noise block: the unit of the counter-based generators (fixed, or the data would change)."""
_KNOT_BLOCK = 1024
"""Bias-drift knots per block."""


# ---------------------------------------------------------------------------------------------------------
# Sensor errors


@dataclass(frozen=True)
class SensorErrors:
    """The error parameters in force (all zero when ``noise`` is off)."""

    gyr_noise: float
    acc_noise: float
    mag_noise: float
    gyr_bias: float
    gyr_bias_drift: float
    scale_error: float
    jitter: float

    @classmethod
    def of(cls, c: SimConfig) -> SensorErrors:
        if not c.noise:
            return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        jitter = min(0.0005, 0.1 / c.rate) if c.jitter is None else c.jitter
        return cls(c.gyr_noise, c.acc_noise, c.mag_noise, c.gyr_bias, c.gyr_bias_drift, c.scale_error, jitter)


def noise_draws(seed: int, k: IntArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Standard draws per sample index: jitter U(−1, 1) (n,), gyr/acc/mag normals (2, n, 3) each."""
    n = k.shape[0]
    jit, gyr, acc, mag = np.zeros(n), np.zeros((2, n, 3)), np.zeros((2, n, 3)), np.zeros((2, n, 3))
    blocks = k // _BLOCK
    for b in np.unique(blocks[k >= 0]):
        rng = np.random.default_rng([seed, 1, int(b)])
        u = rng.uniform(-1.0, 1.0, _BLOCK)
        g, a, m = (rng.standard_normal((2, _BLOCK, 3)) for _ in range(3))
        sel = blocks == b
        pos = k[sel] - b * _BLOCK
        jit[sel], gyr[:, sel], acc[:, sel], mag[:, sel] = u[pos], g[:, pos], a[:, pos], m[:, pos]
    return jit, gyr, acc, mag


class GyroBias:
    """The true gyro bias of both sensors: ``bias0`` plus a random walk of intensity ``drift`` (rad/s per
    √s) on knots ``step`` s apart, drawn per knot block from the seed, so any window gives the same bias."""

    def __init__(self, seed: int, bias0: FloatArray, drift: float, step: float) -> None:
        self.seed, self.bias0, self.drift, self.step = seed, bias0, drift, step
        self._prefix: list[FloatArray] = [np.zeros((2, 3))]
        """W at the start of knot block b (grown on demand; a cache, not state that changes data)."""

    def _knot_increments(self, b: int) -> FloatArray:
        """Unit random-walk increments of knot block b (KB, 2, 3); W_0 = 0 (the bias starts at bias0)."""
        inc = np.random.default_rng([self.seed, 2, b]).standard_normal((_KNOT_BLOCK, 2, 3))
        if b == 0:
            inc[0] = 0.0
        return inc

    def _knot_block(self, b: int) -> FloatArray:
        """Random-walk values W at the knots of block b (KB, 2, 3)."""
        while len(self._prefix) <= b:
            i = len(self._prefix) - 1
            self._prefix.append(self._prefix[i] + self._knot_increments(i).sum(axis=0))
        return self._prefix[b] + np.cumsum(self._knot_increments(b), axis=0)

    def at(self, t: FloatArray) -> FloatArray:
        """True gyro bias (2, n, 3) at times t: initial value plus a random walk, linear between knots."""
        n = t.shape[0]
        out = np.broadcast_to(self.bias0[:, None, :], (2, n, 3)).copy()
        sigma = self.drift
        if sigma == 0.0 or n == 0:
            return out
        step = self.step
        x = np.maximum(t, 0.0) / step
        j = np.floor(x).astype(np.int64)
        frac = x - j
        w = {}
        for b in range(int(j.min()) // _KNOT_BLOCK, int(j.max() + 1) // _KNOT_BLOCK + 1):
            w[b] = self._knot_block(b)

        def knot(idx: IntArray) -> FloatArray:
            blk = idx // _KNOT_BLOCK
            vals = np.empty((idx.shape[0], 2, 3))
            for b in np.unique(blk):
                sel = blk == b
                vals[sel] = w[int(b)][idx[sel] - b * _KNOT_BLOCK]
            return vals

        walk = knot(j) + frac[:, None, None] * (knot(j + 1) - knot(j))
        return out + sigma * math.sqrt(step) * np.moveaxis(walk, 0, 1)


# ---------------------------------------------------------------------------------------------------------
# Disturbances


@dataclass(frozen=True)
class MagDisturbance:
    """A magnet near one sensor: a world-frame field of up to ``peak`` µT whose direction turns slowly.

    Active from ``t0`` for ``duration`` s within every script loop, with a sin² envelope."""

    t0: float
    duration: float
    peak: float = 20.0
    sensor: int = 1
    azimuth: float = 30.0
    """Initial horizontal direction of the added field (degrees from east towards north)."""

    def field(self, t_loop: FloatArray) -> FloatArray:
        """Added field (N, 3) µT in ENU at loop times ``t_loop``."""
        s = t_loop - self.t0
        inside = (s >= 0.0) & (s < self.duration)
        env = np.where(inside, self.peak * np.sin(np.pi * s / self.duration) ** 2, 0.0)
        az = math.radians(self.azimuth) + 2.0 * np.pi * 0.2 * s
        el = 0.6 * np.sin(2.0 * np.pi * 0.15 * s)
        d = np.stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)], axis=-1)
        return env[:, None] * d


def default_disturbances() -> tuple[MagDisturbance, ...]:
    """One 5 s magnet event per loop on the forearm sensor, during pronation/supination."""
    return (MagDisturbance(t0=30.0, duration=5.0, peak=20.0, sensor=1),)


MAGNET_POSE_TIME = 27.5
"""Loop time (s) of the pose that places the switchable magnet (:class:`Disturbances`): elbow at 90°, forearm
horizontal and pointing forward, palm up, so the dorsal forearm sensor is on the underside; the start of
the pronation/supination phase, where the scripted magnet event (:func:`default_disturbances`) is too."""
SHAKE_DIRECTION = (1.0 / math.sqrt(2.09), 0.3 / math.sqrt(2.09), 1.0 / math.sqrt(2.09))
"""World (ENU) direction of the shake: the shaking burst's of :func:`agof_viz.synthetic.agof_scenario`."""


def _axes3(value: object, name: str) -> tuple[float, float, float]:
    """A number (the same on each axis), three numbers, or their text ``"0.01,0,-0.02"``, as a 3-tuple."""
    if isinstance(value, str):
        value = [float(v) for v in value.replace(";", ",").split(",") if v.strip()]
    if isinstance(value, bool):
        raise ValueError(f"{name} must be a number or three numbers, not {value!r}")
    if isinstance(value, (int, float)):
        value = (value, value, value)
    out = tuple(float(v) for v in value)  # type: ignore[union-attr]
    if len(out) != 3 or not all(math.isfinite(v) for v in out):
        raise ValueError(f"{name} must be a finite number or three finite numbers, got {value!r}")
    return out  # type: ignore[return-value]


@dataclass(frozen=True)
class Disturbances:
    """Disturbances a user switches on (URL options of ``sim://arm`` or :meth:`Simulator.set_disturbances`
    while it runs); all off by default. They act on the readings only: the truth (sensor orientations,
    angles, positions) stays the undisturbed arm, and ``noise=False`` does not turn them off (they are
    the environment or a fault, not the sensors' ordinary errors).

    * **magnet**: a bar magnet lying still in the world (on a table under the hand), ``magnet_distance``
      m in front of the forearm sensor (along the facing direction) as the sensor is at loop time
      :data:`MAGNET_POSE_TIME` (elbow at 90°, forearm forward, palm up), its dipole moment horizontal
      along the subject's right; ``magnet`` is the field (µT) it adds at the sensor in that pose, so the
      moment is |m| = magnet · distance³ / 0.1 A·m² (the equatorial field of a point dipole,
      :func:`agof_viz.synthetic.dipole_field`; 60 µT at 5 cm is 0.075 A·m², a small magnet). The field at
      each sensor follows the sensor's position (1/r³) and is seen in its turning frame, so ‖m‖ and the
      dip change as the arm moves: strong while the forearm is over the magnet (elbow flexion,
      pronation/supination, 20–37 s of the loop), a fraction of a µT with the arm hanging (the N-pose,
      so the filters initialise undisturbed) and at the upper-arm sensor.
    * **shake**: the whole arm translated back and forth, a world-frame acceleration ``shake`` ·
      sin(2π · ``shake_hz`` · t) (m/s², Hz) along :data:`SHAKE_DIRECTION`, the same at both sensors; it
      adds to the accelerometers only (a translation does not rotate: gyro and field unchanged).
    * **bias_step**: a step in the gyro bias (rad/s) of both sensors while it is on (from the moment it
      is switched on): a number is that much on each axis, or three numbers per axis
      (``bias_step=0.02,0,-0.01`` in a URL). Included in the recording's ``gyr_bias``.
    * **gyr_range**: the gyros saturate, each axis clipped to ±``gyr_range`` rad/s (8.73 = ±500 °/s);
      None or 0 = no clipping. Applied last, to the reading with its bias and noise.
    """

    magnet: float = 0.0
    """Field (µT) the magnet adds at the forearm sensor in the magnet's pose; 0 = no magnet."""
    magnet_distance: float = 0.05
    """Distance (m) from the magnet to the forearm sensor in the magnet's pose."""
    shake: float = 0.0
    """Amplitude (m/s²) of the shaking acceleration; 0 = none."""
    shake_hz: float = 3.0
    """Frequency (Hz) of the shake."""
    bias_step: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Gyro-bias step (rad/s per axis)."""
    gyr_range: float | None = None
    """Gyro range (rad/s per axis); None = unlimited."""

    def __post_init__(self) -> None:
        def number(name: str, low: float, *, strict: bool = False) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (
                    v <= low if strict else v < low):
                raise ValueError(f"{name} must be a finite number {'>' if strict else '≥'} {low}, got {v!r}")
            object.__setattr__(self, name, float(v))

        number("magnet", 0.0)
        number("magnet_distance", 0.0, strict=True)
        number("shake", 0.0)
        number("shake_hz", 0.0, strict=True)
        object.__setattr__(self, "bias_step", _axes3(self.bias_step, "bias_step"))
        r = self.gyr_range
        if isinstance(r, str) and r.strip().lower() in ("", "none", "off", "inf"):
            r = None
        if r is False or r == 0 or (isinstance(r, (int, float)) and r == math.inf):
            r = None
        if r is not None and (isinstance(r, bool) or not isinstance(r, (int, float)) or not r > 0):
            raise ValueError(f"gyr_range must be a positive number of rad/s (None or 0: none), got {r!r}")
        object.__setattr__(self, "gyr_range", None if r is None else float(r))

    @property
    def active(self) -> bool:
        """Whether any disturbance is on."""
        return bool(self.magnet or self.shake or any(self.bias_step) or self.gyr_range is not None)

    def replace(self, **changes: object) -> Disturbances:
        """A copy with ``changes`` (field names as above); unknown names raise ``ValueError``."""
        unknown = set(changes) - set(DISTURBANCE_FIELDS)
        if unknown:
            raise ValueError(f"unknown disturbances {sorted(unknown)}; use {DISTURBANCE_FIELDS}")
        return replace(self, **changes)  # type: ignore[arg-type]


DISTURBANCE_FIELDS: tuple[str, ...] = (
    "magnet", "magnet_distance", "shake", "shake_hz", "bias_step", "gyr_range",
)
"""The :class:`Disturbances` fields, which are also :class:`SimConfig` fields (and ``sim://arm`` options)."""


def magnet_dipole(d: Disturbances, pose: MagnetPose) -> tuple[FloatArray, FloatArray]:
    """Where the switchable magnet lies (m, ENU, shoulder at the origin), ``d.magnet_distance`` in front of
    the forearm sensor in the magnet's ``pose``, and its dipole moment (A·m², ENU; zero without one)."""
    sensor, forward, right = pose
    return sensor + d.magnet_distance * forward, (d.magnet * d.magnet_distance**3 / MU0_OVER_4PI_UT) * right


def disturb(rec: SimRecording, d: Disturbances, pose: MagnetPose) -> SimRecording:
    """``rec`` with the switchable disturbances ``d`` added to its readings (the truth unchanged).

    Each one is linear in the ideal signal, so adding it after the window's noise is the same as
    simulating it with the physics: the magnet's and the shake's world-frame vectors are rotated
    into each sensor frame and scaled by that sensor's scale errors, the bias step is added, and
    the saturation clips the final reading."""
    if not d.active:
        return rec if rec.disturbances == d else replace(rec, disturbances=d)
    gyr, acc, mag, bias, dist = rec.gyr, rec.acc, rec.mag, rec.gyr_bias, rec.mag_disturbance
    sc = rec.scale_error
    shake_acc = rec.shake_acc
    if d.magnet > 0.0:
        where = np.stack([rec.positions["upper_arm_sensor"], rec.positions["forearm_sensor"]])
        position, moment = magnet_dipole(d, pose)
        added = dipole_field(moment, where - position)
        dist = dist + added
        mag = mag + np.stack([qt.rotate_inverse(rec.sensor_quat[s], added[s]) for s in (0, 1)]) * (
            1.0 + sc["mag"][:, None, :])
    if d.shake > 0.0:
        wave = d.shake * np.sin(2.0 * math.pi * d.shake_hz * rec.t)
        lin = np.broadcast_to(wave[:, None] * np.asarray(SHAKE_DIRECTION), (2, len(rec), 3))
        shake_acc = lin if shake_acc is None else shake_acc + lin
        acc = acc + np.stack([qt.rotate_inverse(rec.sensor_quat[s], lin[s]) for s in (0, 1)]) * (
            1.0 + sc["acc"][:, None, :])
    if any(d.bias_step):
        step = np.asarray(d.bias_step)
        gyr = gyr + step
        bias = bias + step
    if d.gyr_range is not None:
        gyr = np.clip(gyr, -d.gyr_range, d.gyr_range)
    return replace(rec, gyr=gyr, acc=acc, mag=mag, gyr_bias=bias, mag_disturbance=dist,
                   shake_acc=None if shake_acc is None else np.array(shake_acc), disturbances=d)
