"""The floor every module may stand on: the sample type, the physical constants and the sensor ids.

It imports nothing of the project, so any module can import it without creating a loop (the layering is
core → quaternion → filters / calibration / limb → sources → pipeline → viewer).

Canonical units (design.md): rad/s, m/s² (specific force, +g on the up axis at rest), µT, seconds.
Parsing and unit conversion happen once, at the source edge; everything downstream trusts these units.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["FORE", "STANDARD_GRAVITY", "UPPER", "MargSample", "Quat", "Vec3", "sensor_name"]

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

STANDARD_GRAVITY = 9.80665
"""m/s² per g: the conversion constant of the wire formats and recordings that count in g (CGPM 1901)."""

UPPER, FORE = 0, 1
"""Sensor ids of the upper-arm and the forearm sensor (the two-sensor arm's convention everywhere)."""


def sensor_name(sid: int) -> str:
    """A sensor's name when nothing names it: ``upper_arm`` and ``forearm`` for the arm's two (the first
    and second board of ``--port``, or a board's sensors 0 and 1), else ``sensor N``."""
    return {UPPER: "upper_arm", FORE: "forearm"}.get(sid, f"sensor {sid}")


@dataclass(frozen=True, slots=True)
class MargSample:
    """One reading of one sensor.

    ``mag`` is ``None`` when the board sent no new magnetometer reading with this sample (multi-rate
    boards). ``truth`` is the reference orientation [w, x, y, z] (sensor → ENU) when the source knows
    it (simulator, BROAD), for ghost arms and live error."""

    sensor: int
    t: float
    gyr: Vec3
    acc: Vec3
    mag: Vec3 | None
    truth: Quat | None = None
