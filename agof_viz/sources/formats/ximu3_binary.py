"""x-IMU3 binary messages: inertial ``I`` and magnetometer ``M`` frames (id byte 0x80 + letter, u64 µs time,
float32 values, SLIP-like stuffing, LF-terminated), read one frame at a time and written for one sample.
:class:`~.ximu3.XImu3Parser` reads them mixed with ASCII lines."""

from __future__ import annotations

import struct
from types import MappingProxyType

from agof_viz.sources.base import MargSample, ParseEvent
from agof_viz.sources.formats.common import GRAVITY, RAD_TO_DEG, _all_finite

_XIMU3_ESC = 0xDB
_XIMU3_INERTIAL = 0x80 + ord("I")
_XIMU3_MAGNETOMETER = 0x80 + ord("M")
_XIMU3_I_STRUCT = struct.Struct("<B Q 6f")
_XIMU3_M_STRUCT = struct.Struct("<B Q 3f")
# unstuffed frame lengths of I, M and Q (quaternion: 4 floats), the messages detection trusts
_XIMU3_DETECT_LENGTHS = MappingProxyType({0xC9: 33, 0xCD: 21, 0xD1: 25})


def ximu3_stuff(payload: bytes) -> bytes:
    """Escape a binary x-IMU3 payload so it contains no LF (its frame terminator): SLIP-like, ESC = 0xDB."""
    return payload.replace(b"\xdb", b"\xdb\xdd").replace(b"\n", b"\xdb\xdc")


def ximu3_unstuff(frame: bytes) -> bytes | None:
    """Inverse of :func:`ximu3_stuff`; ``None`` when an ESC byte is not followed by 0xDC or 0xDD."""
    if b"\xdb" not in frame:
        return frame
    if frame.count(b"\xdb") != frame.count(b"\xdb\xdc") + frame.count(b"\xdb\xdd"):
        return None
    # every 0xDB starts a valid pair here, so the two replacements cannot see each other's output wrongly
    return frame.replace(b"\xdb\xdc", b"\n").replace(b"\xdb\xdd", b"\xdb")


def read_binary(frame: bytes, sensor: int, events: list[ParseEvent]) -> tuple[bool, int, list[float]] | None:
    """One stuffed frame (terminator removed) as ``(inertial, t_us, values)``: an ``I`` message (six
    values, gyro °/s then accel g) or an ``M`` message (three); ``None`` after reporting anything else in
    ``events``."""
    payload = ximu3_unstuff(frame)
    if payload is None:
        events.append(ParseEvent("parse_error", sensor, "x-IMU3 binary frame with a bad escape"))
        return None
    ident = payload[0]
    if ident < 0x80:  # an escaped LF where the message id belongs
        events.append(ParseEvent("parse_error", sensor, "x-IMU3 binary frame without a message id"))
        return None
    if ident == _XIMU3_INERTIAL:
        layout = _XIMU3_I_STRUCT
    elif ident == _XIMU3_MAGNETOMETER:
        layout = _XIMU3_M_STRUCT
    else:
        events.append(ParseEvent("info", sensor, f"x-IMU3 binary message {chr(ident - 0x80)!r} ignored"))
        return None
    if len(payload) != layout.size:
        events.append(ParseEvent("parse_error", sensor, f"x-IMU3 binary {chr(ident - 0x80)!r} frame "
                                 f"of {len(payload)} bytes, expected {layout.size}"))
        return None
    _, t_us, *values = layout.unpack(payload)
    if not _all_finite(*values):
        events.append(ParseEvent("parse_error", sensor, "x-IMU3 binary frame with a non-finite value"))
        return None
    return ident == _XIMU3_INERTIAL, t_us, values


def encode_ximu3_binary(s: MargSample, t_us: int) -> bytes:
    """x-IMU3 binary frames for one sample (``M`` first when ``s.mag`` is set, then ``I``), float32 values,
    stuffed and LF-terminated."""
    (gx, gy, gz), (ax, ay, az) = s.gyr, s.acc
    d, g = RAD_TO_DEG, 1.0 / GRAVITY
    out = b""
    if s.mag is not None:
        out = ximu3_stuff(_XIMU3_M_STRUCT.pack(_XIMU3_MAGNETOMETER, t_us, *s.mag)) + b"\n"
    inertial = _XIMU3_I_STRUCT.pack(_XIMU3_INERTIAL, t_us, gx * d, gy * d, gz * d, ax * g, ay * g, az * g)
    return out + ximu3_stuff(inertial) + b"\n"
