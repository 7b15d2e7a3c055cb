"""Synthetic MARG recordings with ground truth, for tests and benchmarks.

:func:`marg_from_motion` turns any orientation trajectory into the signals a sensor would give (gyro =
body rate, accelerometer = specific force, magnetometer = earth field plus disturbances, with noise and
bias); :func:`agof_scenario` is the test scenario of docs/filter.md §4 built on it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt

FloatArray = npt.NDArray[np.float64]


def earth_field(strength: float = 50.0, dip_deg: float = 60.0) -> FloatArray:
    """Earth magnetic field in ENU (µT): magnetic north along +y, pointing down by the dip angle."""
    dip = math.radians(dip_deg)
    return np.array([0.0, strength * math.cos(dip), -strength * math.sin(dip)])


MU0_OVER_4PI_UT = 0.1
"""μ₀/4π in µT·m³/(A·m²): 1e-7 T·m/A × 1e6 µT/T."""


def dipole_field(moment: npt.ArrayLike, r: npt.ArrayLike) -> FloatArray:
    """Field (µT) of a point magnetic dipole ``moment`` (A·m², (3,) or (N, 3)) at ``r`` (m, (N, 3) or (3,)),
    the vector from the dipole to the point: B = μ₀/4π · (3(m·r̂)r̂ − m)/|r|³. On the dipole's axis the
    field is 0.2·|m|/|r|³ µT, across it (equatorial plane) half that, pointing against m."""
    m = np.asarray(moment, dtype=np.float64)
    r = np.asarray(r, dtype=np.float64)
    rn = np.linalg.norm(r, axis=-1, keepdims=True)
    rh = r / rn
    b = MU0_OVER_4PI_UT * (3.0 * np.sum(m * rh, axis=-1, keepdims=True) * rh - m) / rn**3
    return np.asarray(b, dtype=np.float64)


def body_rate(t: FloatArray, quat: FloatArray) -> FloatArray:
    """Gyro rate (rad/s, sensor frame) that carries q[k−1] exactly to q[k] over t[k] − t[k−1]."""
    rel = qt.multiply(qt.conjugate(quat[:-1]), quat[1:])
    rate = qt.to_rotvec(rel) / np.diff(t)[:, None]
    return np.vstack([rate[:1], rate])


def marg_from_motion(
    t: FloatArray,
    quat: FloatArray,
    *,
    rng: np.random.Generator,
    lin_acc: FloatArray | None = None,
    field_enu: FloatArray | None = None,
    mag_disturbance: FloatArray | None = None,
    gyr_bias: npt.ArrayLike = (0.0, 0.0, 0.0),
    gyr_noise: float = 0.005,
    acc_noise: float = 0.05,
    mag_noise: float = 0.3,
    gravity: float = 9.81,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Sensor signals (gyr rad/s, acc m/s², mag µT) for the orientation trajectory ``quat`` (N, 4).

    ``lin_acc`` and ``mag_disturbance`` are earth-frame (N, 3) arrays; ``gyr_bias`` is (3,) or (N, 3).
    The accelerometer reads specific force: +g along up at rest (E20)."""
    n = t.shape[0]
    field_vec = earth_field() if field_enu is None else np.asarray(field_enu, float)
    up = np.array([0.0, 0.0, gravity])
    f_earth = up + (np.zeros((n, 3)) if lin_acc is None else lin_acc)
    b_earth = field_vec + (np.zeros((n, 3)) if mag_disturbance is None else mag_disturbance)
    gyr = body_rate(t, quat) + np.broadcast_to(np.asarray(gyr_bias, float), (n, 3))
    gyr = gyr + rng.normal(0.0, gyr_noise, (n, 3))
    acc = qt.rotate_inverse(quat, f_earth) + rng.normal(0.0, acc_noise, (n, 3))
    mag = qt.rotate_inverse(quat, b_earth) + rng.normal(0.0, mag_noise, (n, 3))
    return gyr, acc, mag


@dataclass(frozen=True)
class Scenario:
    """A synthetic recording with its ground truth."""

    t: FloatArray
    gyr: FloatArray
    acc: FloatArray
    mag: FloatArray
    quat: FloatArray
    """(N, 4) true orientation, sensor → ENU."""
    gyr_bias: FloatArray
    """(3,) true constant gyro bias (rad/s)."""
    windows: dict[str, tuple[float, float]] = field(default_factory=dict)
    """Named time windows (s): 'mag_disturbance', 'acc_burst', 'static_start', …"""

    def mask(self, window: str | None = None) -> npt.NDArray[np.bool_]:
        """Samples inside a named window (all samples for None)."""
        if window is None:
            return np.ones(self.t.shape, dtype=bool)
        t0, t1 = self.windows[window]
        return (self.t >= t0) & (self.t < t1)

    def rmse_deg(self, quat: FloatArray, window: str | None = None) -> float:
        """RMS of the orientation error angle 2·acos|⟨q, q̂⟩| in degrees."""
        return rmse_deg(quat, self.quat, self.mask(window))


def rmse_deg(quat: FloatArray, truth: FloatArray, mask: npt.ArrayLike | None = None) -> float:
    """RMS orientation error (degrees) between two trajectories, over ``mask``."""
    err = qt.angle_between(quat, truth)
    if mask is not None:
        err = err[np.asarray(mask, dtype=bool)]
    return float(np.degrees(np.sqrt(np.mean(err**2))))


def _motion_angles(t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(roll, pitch, yaw) in rad of docs/filter.md §4: still, ±40° roll, ±30° pitch, ±60° yaw, all, still."""
    roll = np.zeros_like(t)
    pitch = np.zeros_like(t)
    yaw = np.zeros_like(t)
    s = (t >= 10) & (t < 30)
    roll[s] = math.radians(40) * np.sin(2 * np.pi * (t[s] - 10) / 10)
    s = (t >= 30) & (t < 50)
    pitch[s] = math.radians(30) * np.sin(2 * np.pi * (t[s] - 30) / 10)
    s = (t >= 50) & (t < 70)
    yaw[s] = math.radians(60) * np.sin(2 * np.pi * (t[s] - 50) / 10)
    s = (t >= 70) & (t < 100)
    roll[s] = math.radians(40) * np.sin(2 * np.pi * (t[s] - 70) / 10)
    pitch[s] = math.radians(30) * np.sin(2 * np.pi * (t[s] - 70) / 7.5)
    yaw[s] = math.radians(60) * np.sin(2 * np.pi * (t[s] - 70) / 15)
    return roll, pitch, yaw


def agof_scenario(
    seed: int = 0,
    *,
    rate: float = 40.0,
    duration: float = 120.0,
    start: tuple[float, float, float] = (0.0, 0.0, 90.0),
    gyr_bias: tuple[float, float, float] = (0.0, 0.0, 0.02),
    gyr_noise: float = 0.005,
    acc_noise: float = 0.05,
    mag_noise: float = 0.3,
    field_strength: float = 50.0,
    dip_deg: float = 60.0,
    magnet: float = 30.0,
    acc_burst: float = 3.0,
    jitter: float = 0.0,
    drop: float = 0.0,
    gap: tuple[float, float] | None = None,
) -> Scenario:
    """The synthetic test of docs/filter.md §4 (scenario A by default).

    Segments: static 0–10 s; roll ±40° 10–30; pitch ±30° 30–50; yaw ±60° 50–70; all three 70–100;
    static 100–120. A magnet swaying near the sensor adds up to ``magnet`` µT at 62–77 s; a shaking
    burst of ``acc_burst`` m/s² at 88–92 s. ``start`` = (roll, pitch, heading) in degrees, heading
    measured from east towards north, so the default faces magnetic north level (scenario A); use
    e.g. (20, −15, 130) for scenario B. ``jitter`` (s, uniform ±), ``drop`` (share of samples lost) and
    ``gap`` (a window with no samples) give scenario C's irregular timing."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration, 1.0 / rate)
    if jitter > 0:
        t = t + rng.uniform(-jitter, jitter, t.shape)
        t[0] = max(t[0], 0.0)
        t = np.sort(t)
    keep = np.ones(t.shape, dtype=bool)
    if drop > 0:
        keep &= rng.random(t.shape) >= drop
        keep[0] = True
    if gap is not None:
        keep &= ~((t >= gap[0]) & (t < gap[1]))
    t = t[keep]
    roll, pitch, yaw = _motion_angles(t)
    r0, p0, h0 = (math.radians(v) for v in start)
    q_start = qt.from_euler_zyx(h0, p0, r0)
    quat = qt.canonical(qt.multiply(q_start, qt.from_euler_zyx(yaw, pitch, roll)))

    n = t.shape[0]
    lin = np.zeros((n, 3))
    s = (t >= 88) & (t < 92)
    shake = acc_burst * np.sin(2 * np.pi * 2.0 * (t[s] - 88))
    lin[s] = shake[:, None] * np.array([1.0, 0.3, 1.0]) / math.sqrt(2.09)
    dist = np.zeros((n, 3))
    s = (t >= 62) & (t < 77)
    env = magnet * np.sin(np.pi * (t[s] - 62) / 15) ** 2
    ph = 2 * np.pi * 0.25 * (t[s] - 62)
    dist[s] = env[:, None] * np.stack([np.sin(ph), 0.6 * np.cos(ph), 0.8 * np.sin(1.6 * ph)], axis=1)
    bias = np.asarray(gyr_bias, float)
    gyr, acc, mag = marg_from_motion(
        t, quat, rng=rng, lin_acc=lin, field_enu=earth_field(field_strength, dip_deg),
        mag_disturbance=dist, gyr_bias=bias, gyr_noise=gyr_noise, acc_noise=acc_noise,
        mag_noise=mag_noise,
    )
    windows = {
        "static_start": (0.0, 10.0),
        "mag_disturbance": (62.0, 77.0),
        "acc_burst": (88.0, 92.0),
        "static_end": (100.0, duration),
    }
    return Scenario(t=t, gyr=gyr, acc=acc, mag=mag, quat=quat, gyr_bias=bias, windows=windows)


def gyro_integration(t: FloatArray, gyr: FloatArray, q0: npt.ArrayLike) -> FloatArray:
    """Plain strapdown integration from the given initial orientation (the 'no correction' baseline)."""
    steps = qt.from_rotvec(gyr[1:] * np.diff(t)[:, None])
    out = np.empty((t.shape[0], 4))
    out[0] = q0
    for k in range(1, t.shape[0]):
        out[k] = qt.multiply(out[k - 1], steps[k - 1])
    return out


def swing_scenario(
    seed: int = 0,
    *,
    rate: float = 100.0,
    peak: float = 15.0,
    gyr_range: float | None = 8.73,
    swing_at: float = 8.0,
    swing_angle_deg: float = 120.0,
    return_time: float = 1.5,
    radius: float = 0.25,
    duration: float = 20.0,
    gyr_bias: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> Scenario:
    """A forearm flick that saturates the gyro: still 0–3 s, a gentle sway, then at ``swing_at`` a fast
    swing about the sensor's y axis (a half sine of the rate, peak ``peak`` rad/s, turning
    ``swing_angle_deg``), a 0.3 s hold and a slow return over ``return_time`` s (minimum jerk), then the
    sway again. Fast out and slow back, as arms move: the rotation a clipped gyro misses on the way out is
    not given back on the way in. The sensor sits ``radius`` m from the swing's axis, so the
    accelerometer feels the swing's tangential and centripetal acceleration (≈ 56 m/s² at 15 rad/s); the
    gyro is clipped to ±``gyr_range`` rad/s (8.73 = ±500 °/s; None: not clipped). Windows: 'swing' (out,
    hold and back) and 'after' (from its end)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration, 1.0 / rate)
    angle = math.radians(swing_angle_deg)
    out = angle * math.pi / (2.0 * peak)  # ∫ peak·sin(π u) over the swing = angle
    back_at = swing_at + out + 0.3
    end = back_at + return_time
    swing = np.zeros_like(t)
    u = np.clip((t - swing_at) / out, 0.0, 1.0)
    swing += angle * 0.5 * (1.0 - np.cos(math.pi * u))
    v = np.clip((t - back_at) / return_time, 0.0, 1.0)
    swing -= angle * (10 * v**3 - 15 * v**4 + 6 * v**5)
    sway_on = np.clip((t - 3.0) / 1.0, 0.0, 1.0)
    roll = sway_on * math.radians(10.0) * np.sin(2.0 * math.pi * 0.2 * t)
    yaw = sway_on * math.radians(15.0) * np.sin(2.0 * math.pi * 0.13 * t)
    q_start = qt.from_euler_zyx(math.radians(30.0), 0.0, 0.0)
    q_sway = qt.from_euler_zyx(yaw, np.zeros_like(t), roll)
    q_swing = qt.from_rotvec(np.outer(swing, [0.0, 1.0, 0.0]))
    quat = qt.canonical(qt.multiply(qt.multiply(q_start, q_sway), q_swing))
    # the sensor is `radius` m along its x axis from the joint: its earth-frame acceleration
    pos = qt.rotate(quat, np.tile([radius, 0.0, 0.0], (t.shape[0], 1)))
    lin = np.gradient(np.gradient(pos, t, axis=0), t, axis=0)
    bias = np.asarray(gyr_bias, float)
    gyr, acc, mag = marg_from_motion(t, quat, rng=rng, lin_acc=lin, gyr_bias=bias)
    if gyr_range is not None:
        gyr = np.clip(gyr, -gyr_range, gyr_range)
    windows = {"static_start": (0.0, 3.0), "swing": (swing_at, end), "after": (end, duration)}
    return Scenario(t=t, gyr=gyr, acc=acc, mag=mag, quat=quat, gyr_bias=bias, windows=windows)


def recovery_time(t: FloatArray, error_deg: FloatArray, start: float, below: float = 2.0) -> float:
    """Seconds from ``start`` until ``error_deg`` falls below ``below`` for good (inf if it never does)."""
    after = t >= start
    bad = after & ~(error_deg < below)
    if not after.any():
        return math.inf
    if not bad.any():
        return 0.0
    last = int(np.flatnonzero(bad)[-1])
    if last == t.shape[0] - 1:
        return math.inf
    return float(t[last + 1] - start)
