"""What every source yields: :class:`MargSample` in canonical units, and the events parsers report.

Canonical units (design.md): rad/s, m/s² (specific force, +g on the up axis at rest), µT, seconds.
Parsing and unit conversion happen once, at the edge; everything downstream trusts these units.
:class:`MargSample` itself lives in :mod:`agof_viz.core` (so calibration and the limb can use it without
importing the sources) and is re-exported here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from agof_viz.core import MargSample, Quat, Vec3

__all__ = ["EventKind", "MargSample", "ParseEvent", "Quat", "Vec3"]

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
