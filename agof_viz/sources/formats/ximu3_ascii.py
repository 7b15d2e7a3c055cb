"""x-IMU3 ASCII messages: inertial ``I,`` lines (°/s, g) and magnetometer ``M,`` lines (x-IMU3's arbitrary
units), read one line at a time and written for one sample. :class:`~.ximu3.XImu3Parser` reads them mixed
with binary frames."""

from __future__ import annotations

from agof_viz.sources.base import MargSample, ParseEvent
from agof_viz.sources.formats.common import GRAVITY, RAD_TO_DEG, _all_finite, _excerpt, _floats


def read_ascii(line: bytes, sensor: int, events: list[ParseEvent]) -> tuple[bool, int, list[float]] | None:
    """One ASCII line as ``(inertial, t_us, values)``: an ``I`` message (six values, gyro °/s then accel g)
    or an ``M`` message (three); ``None`` after reporting anything else in ``events``."""
    fields = line.split(b",")
    tag = fields[0]
    if tag == b"I" or tag == b"M":
        want = 8 if tag == b"I" else 5
        if len(fields) != want:
            events.append(ParseEvent("parse_error", sensor,
                                     f"expected {want} fields, got {len(fields)}: {_excerpt(line)}"))
            return None
        try:
            t_us = int(fields[1])
        except ValueError:
            t_us = -1
        values = _floats(fields[2:])
        if values is None or not 0 <= t_us < 1 << 64:
            events.append(ParseEvent("parse_error", sensor, f"non-numeric field: {_excerpt(line)}"))
            return None
        if not _all_finite(*values):
            events.append(ParseEvent("parse_error", sensor, f"non-finite value: {_excerpt(line)}"))
            return None
        return tag == b"I", t_us, values
    if len(tag) == 1 and tag.isalpha() and len(fields) > 1:
        events.append(ParseEvent("info", sensor, f"x-IMU3 message {tag.decode()!r} ignored"))
    elif line.strip():
        events.append(ParseEvent("info", sensor, f"ignored line: {_excerpt(line)}"))
    return None


def encode_ximu3_ascii(s: MargSample, t_us: int) -> bytes:
    """x-IMU3 ASCII messages for one sample: an ``M,`` line first when ``s.mag`` is set (so the parser
    attaches it to this sample), then the ``I,`` line; °/s and g with 4 dp, LF endings."""
    (gx, gy, gz), (ax, ay, az) = s.gyr, s.acc
    d, g = RAD_TO_DEG, 1.0 / GRAVITY
    out = ""
    if s.mag is not None:
        mx, my, mz = s.mag
        out = f"M,{t_us},{mx:.4f},{my:.4f},{mz:.4f}\n"
    out += f"I,{t_us},{gx * d:.4f},{gy * d:.4f},{gz * d:.4f},{ax * g:.4f},{ay * g:.4f},{az * g:.4f}\n"
    return out.encode("ascii")
