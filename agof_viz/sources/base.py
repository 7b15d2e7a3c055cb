"""What every source yields: :class:`MargSample` in canonical units, and the events parsers report.

Canonical units (design.md): rad/s, m/s² (specific force, +g on the up axis at rest), µT, seconds.
Parsing and unit conversion happen once, at the edge; everything downstream trusts these units.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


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


EventKind = Literal["metadata", "parse_error", "checksum_error", "no_checksum", "dropped", "info"]


@dataclass(frozen=True, slots=True)
class ParseEvent:
    """Something a parser noticed besides samples.

    - ``metadata``: a header line understood (``text`` is the line, ``fields`` what it set);
    - ``parse_error``: a line or frame that could not be read (``text`` says why, ``count`` lines lost);
    - ``checksum_error``: a record whose checksum did not match (the record is dropped);
    - ``no_checksum``: a record that carried no checksum (accepted unless the parser is strict);
    - ``dropped``: ``count`` samples missing before this one, from a sequence-number gap;
    - ``info``: anything else worth showing (format detected, banner text skipped)."""

    kind: EventKind
    sensor: int | None = None
    text: str = ""
    count: int = 1
    fields: tuple[tuple[str, str], ...] = ()
