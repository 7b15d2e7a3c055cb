"""Axis remapping at the source edge: any of the 24 right-handed signed axis permutations.

Boards mount their chips differently (the MPU-9250's AK8963 has x↔y swapped and z inverted against its
accelerometer; the LSM9DS1's magnetometer x is opposite), so each sensor has one remap for gyro and
accelerometer and a separate one for the magnetometer, as Fusion's ``FusionRemap`` offers.

A remap is written as the source axis that lands on each output axis, e.g. ``"+y+x-z"``: output x =
input y, output y = input x, output z = −input z (Fusion writes the same as ``PYPXNZ``).
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from agof_viz.sources.base import MargSample, Vec3

_AXES = "xyz"
_TOKEN = re.compile(r"([+-]|P|N)([xyzXYZ])")


@dataclass(frozen=True)
class AxisRemap:
    """One signed permutation with determinant +1 (a proper rotation)."""

    axes: tuple[int, int, int] = (0, 1, 2)
    signs: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        if sorted(self.axes) != [0, 1, 2] or any(s not in (1.0, -1.0) for s in self.signs):
            raise ValueError(f"not a signed axis permutation: {self.axes}, {self.signs}")
        if round(float(np.linalg.det(self.matrix()))) != 1:
            raise ValueError(f"remap {self.name} is a mirror (left-handed); use one of the 24 rotations")

    @classmethod
    def parse(cls, text: str) -> AxisRemap:
        """From ``"+y+x-z"`` or Fusion's ``"PYPXNZ"`` (case-insensitive)."""
        spec = text.strip().replace(" ", "")
        tokens = _TOKEN.findall(spec)
        if len(tokens) != 3 or "".join(s + a for s, a in tokens).lower() != spec.lower():
            raise ValueError(f"axis remap {text!r}: write three signed axes such as '+x+y+z' or 'PYPXNZ'")
        axes = tuple(_AXES.index(a.lower()) for _, a in tokens)
        signs = tuple(1.0 if s in "+P" else -1.0 for s, _ in tokens)
        if sorted(axes) != [0, 1, 2]:
            raise ValueError(f"axis remap {text!r}: each of x, y, z must appear once")
        return cls(axes, signs)  # type: ignore[arg-type]

    @property
    def name(self) -> str:
        return "".join(("+" if s > 0 else "-") + _AXES[a] for a, s in zip(self.axes, self.signs, strict=True))

    @property
    def is_identity(self) -> bool:
        return self.axes == (0, 1, 2) and self.signs == (1.0, 1.0, 1.0)

    def matrix(self) -> np.ndarray:
        """3×3 matrix M with output = M · input."""
        m = np.zeros((3, 3))
        for row, (a, s) in enumerate(zip(self.axes, self.signs, strict=True)):
            m[row, a] = s
        return m

    def apply(self, v: Vec3) -> Vec3:
        a, s = self.axes, self.signs
        return (s[0] * v[a[0]], s[1] * v[a[1]], s[2] * v[a[2]])


def all_remaps() -> list[AxisRemap]:
    """The 24 right-handed signed permutations."""
    out = []
    for axes in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            try:
                out.append(AxisRemap(axes, signs))  # type: ignore[arg-type]
            except ValueError:
                continue
    return out


IDENTITY = AxisRemap()


class SampleCalibration(Protocol):
    """Anything that corrects a sample's vectors (``agof_viz.calibration.SensorCalibration``)."""

    def apply(self, sample: MargSample) -> MargSample: ...


@dataclass(frozen=True)
class SensorMapping:
    """Per-sensor edge settings: a display name, the remaps of gyro/accelerometer and magnetometer
    (applied first, into the board's common axes) and a sensor calibration (applied after)."""

    name: str | None = None
    imu: AxisRemap = IDENTITY
    mag: AxisRemap = IDENTITY
    calibration: SampleCalibration | None = None

    def apply(self, s: MargSample) -> MargSample:
        if not (self.imu.is_identity and self.mag.is_identity):
            s = MargSample(s.sensor, s.t, self.imu.apply(s.gyr), self.imu.apply(s.acc),
                           None if s.mag is None else self.mag.apply(s.mag), s.truth)
        return s if self.calibration is None else self.calibration.apply(s)
