"""Our ``$MARG``/``$MARR`` v1 line protocol (docs/protocol.md): the parser with its ``#`` metadata lines,
the NMEA checksum, and the encoders a board (or the virtual board) prints."""

from __future__ import annotations

import math

from agof_viz.sources.base import MargSample, ParseEvent, Vec3
from agof_viz.sources.formats.common import (
    DEG_TO_RAD,
    GRAVITY,
    MAX_PENDING,
    RAD_TO_DEG,
    _all_finite,
    _as_bytes,
    _excerpt,
    _LineSplitter,
    _overflow_event,
)

MAX_MARG_LINE = 128
"""Longest ``$MARG``/``$MARR`` record in bytes, terminator excluded (MARG/1 framing rule)."""
PAPER_RAW_SCALES: tuple[float, float, float] = (14.375, 1024.0, 13.0)
"""``$MARR`` scales before any ``#RAW`` line, the paper's board: ITG-3200 LSB/(°/s), LIS3LV02D LSB/g,
HMC5843 LSB/µT."""

_U16 = 0x10000
_U32 = 0x1_0000_0000
_HEX_DIGITS = frozenset(b"0123456789abcdefABCDEF")
_PAPER_FACTORS = (DEG_TO_RAD / PAPER_RAW_SCALES[0], GRAVITY / PAPER_RAW_SCALES[1], 1.0 / PAPER_RAW_SCALES[2])


def _xor_short(body: bytes) -> int:
    """XOR of the bytes of ``body`` (at most 128 bytes) in a handful of big-int operations.

    A Python loop over ~80 bytes would cost more than the rest of the record; folding the integer onto
    itself keeps the checksum cheap enough for 100 000 lines/s. The low byte after the seven folds is the
    XOR of all bytes at offsets 0…127; higher garbage bits never reach it."""
    x = int.from_bytes(body, "little")
    x ^= x >> 512
    x ^= x >> 256
    x ^= x >> 128
    x ^= x >> 64
    x ^= x >> 32
    x ^= x >> 16
    x ^= x >> 8
    return x & 0xFF


def nmea_checksum(body: bytes) -> int:
    """NMEA-0183 checksum: XOR of all bytes of ``body`` (the bytes strictly between ``$`` and ``*``)."""
    x = 0
    for start in range(0, len(body), 128):
        x ^= _xor_short(body[start:start + 128])
    return x


def _key_values(tokens: list[str]) -> tuple[tuple[str, str], ...]:
    """``key=value`` tokens of a metadata line; other tokens (comments) are ignored."""
    return tuple((k, v) for k, sep, v in (tok.partition("=") for tok in tokens) if sep and k)


def _sensor_id(token: str) -> int | None:
    try:
        sid = int(token)
    except ValueError:
        return None
    return sid if 0 <= sid <= 15 else None


class MargParser:
    """Reads our ``$MARG``/``$MARR`` v1 line protocol (docs/protocol.md) with its ``#`` metadata lines.

    Device time is unwrapped per sensor (32-bit µs counters wrap every ~71.6 min) and sequence gaps are
    reported as ``dropped`` events, because the received rate and the losses are what users check first
    when a Bluetooth link misbehaves."""

    format_name = "marg"

    def __init__(self, strict: bool = False, default_sensor_names: dict[int, str] | None = None) -> None:
        self.strict = strict
        self.sensor_names: dict[int, str] = dict(default_sensor_names or {})
        self._lines = _LineSplitter()
        # per sensor: [last seq, last raw t_us, unwrapped t_us]
        self._clock: dict[int, list[int]] = {}
        # per sensor: (rad/s, m/s², µT) per count of $MARR records
        self._raw_factors: dict[int, tuple[float, float, float]] = {}
        self._raw_scales: dict[int, tuple[float, float, float]] = {}

    def raw_scales(self, sid: int) -> tuple[float, float, float]:
        """``$MARR`` scales in use for sensor ``sid``: LSB/(°/s), LSB/g, LSB/µT."""
        return self._raw_scales.get(sid, PAPER_RAW_SCALES)

    def feed(self, data: bytes, t_host: float) -> tuple[list[MargSample], list[ParseEvent]]:
        samples: list[MargSample] = []
        events: list[ParseEvent] = []
        try:
            self._feed(_as_bytes(data), samples, events)
        except Exception as exc:  # a parser bug must not take the reader thread down
            self._lines.reset()
            events.append(ParseEvent("parse_error", text=f"internal error: {exc!r}"))
        return samples, events

    def _feed(self, data: bytes, samples: list[MargSample], events: list[ParseEvent]) -> None:
        strict = self.strict
        clock = self._clock
        sample = MargSample
        event = ParseEvent
        d2r = DEG_TO_RAD
        grav = GRAVITY
        hex_digits = _HEX_DIGITS
        xor = _xor_short
        unchecked = 0
        for line in self._lines.split(data):
            if not line:
                continue
            if line[0] != 36:  # not '$'
                self._other_line(line, events)
                continue
            if len(line) > MAX_MARG_LINE:
                events.append(_overflow_event() if len(line) > MAX_PENDING else event(
                    "parse_error", text=f"record longer than {MAX_MARG_LINE} bytes: {_excerpt(line)}"))
                continue
            star = line.find(b"*")
            if star < 0:
                body = line[1:]
                if strict:
                    events.append(event("checksum_error", _record_sensor(body),
                                        f"missing checksum (strict mode): {_excerpt(line)}"))
                    continue
                checked = False
            else:
                body = line[1:star]
                cs = line[star + 1:]
                if len(cs) != 2 or cs[0] not in hex_digits or cs[1] not in hex_digits:
                    cs = cs.strip()
                    if len(cs) != 2 or cs[0] not in hex_digits or cs[1] not in hex_digits:
                        events.append(event("parse_error", text=f"bad checksum field: {_excerpt(line)}"))
                        continue
                got = xor(body)
                if got != int(cs, 16):
                    events.append(event("checksum_error", _record_sensor(body),
                                        f"checksum {got:02X} != *{cs.decode()}: {_excerpt(line)}"))
                    continue
                checked = True
            f = body.split(b",")
            if len(f) != 13:
                events.append(event("parse_error", text=f"expected 13 fields, got {len(f)}: "
                                    f"{_excerpt(line)}"))
                continue
            kind = f[0]
            try:
                sid = int(f[1])
                seq = int(f[2])
                t_us = int(f[3])
                if not (0 <= sid <= 15 and 0 <= seq < _U16 and 0 <= t_us < _U32):
                    events.append(event("parse_error", text=f"sid, seq or t_us out of range: "
                                        f"{_excerpt(line)}"))
                    continue
                mx, my, mz = f[10], f[11], f[12]
                if kind == b"MARG":
                    gx = float(f[4])
                    gy = float(f[5])
                    gz = float(f[6])
                    ax = float(f[7])
                    ay = float(f[8])
                    az = float(f[9])
                    if mx and my and mz:
                        mag: Vec3 | None = (float(mx), float(my), float(mz))
                    elif mx or my or mz:
                        events.append(event("parse_error", sid,
                                            f"one or two magnetometer fields empty: {_excerpt(line)}"))
                        continue
                    else:
                        mag = None
                    gyr = (gx * d2r, gy * d2r, gz * d2r)
                    acc = (ax * grav, ay * grav, az * grav)
                elif kind == b"MARR":
                    gf, af, mf = self._raw_factors.get(sid, _PAPER_FACTORS)
                    gyr = (int(f[4]) * gf, int(f[5]) * gf, int(f[6]) * gf)
                    acc = (int(f[7]) * af, int(f[8]) * af, int(f[9]) * af)
                    if mx and my and mz:
                        mag = (int(mx) * mf, int(my) * mf, int(mz) * mf)
                    elif mx or my or mz:
                        events.append(event("parse_error", sid,
                                            f"one or two magnetometer fields empty: {_excerpt(line)}"))
                        continue
                    else:
                        mag = None
                else:
                    events.append(event("parse_error", text=f"unknown record type: {_excerpt(line)}"))
                    continue
            except ValueError:
                events.append(event("parse_error", text=f"non-numeric field: {_excerpt(line)}"))
                continue
            # one sum catches inf and nan in any field; exact checks only when it trips (huge values)
            total = gyr[0] + gyr[1] + gyr[2] + acc[0] + acc[1] + acc[2]
            if mag is not None:
                total += mag[0] + mag[1] + mag[2]
            if total - total != 0.0 and not _all_finite(*gyr, *acc, *(mag or ())):
                events.append(event("parse_error", sid, f"non-finite value: {_excerpt(line)}"))
                continue
            st = clock.get(sid)
            if st is None:
                clock[sid] = [seq, t_us, t_us]
                t = t_us
            else:
                gap = (seq - st[0] - 1) & 0xFFFF
                if gap:
                    if gap == 0xFFFF:
                        events.append(event("parse_error", sid, f"duplicate sequence number {seq}"))
                        continue
                    events.append(event("dropped", sid, f"{gap} samples missing before seq {seq}", gap))
                step = (t_us - st[1]) & 0xFFFFFFFF
                if step >= 0x8000_0000:  # a backward step is more likely than a 35-minute gap
                    step -= _U32
                t = st[2] + step
                st[0] = seq
                st[1] = t_us
                st[2] = t
            samples.append(sample(sid, t / 1e6, gyr, acc, mag))
            if not checked:
                unchecked += 1
        if unchecked:
            events.append(event("no_checksum", text=f"{unchecked} records without checksum", count=unchecked))

    def _other_line(self, line: bytes, events: list[ParseEvent]) -> None:
        if len(line) > MAX_PENDING:
            events.append(_overflow_event())
        elif line[0] == 35:  # '#'
            self._metadata(line, events)
        elif line.strip():
            events.append(ParseEvent("info", text=f"ignored line: {_excerpt(line)}"))

    def _metadata(self, line: bytes, events: list[ParseEvent]) -> None:
        text = line.decode("ascii", "replace").strip()
        if "\ufffd" in text:
            events.append(ParseEvent("parse_error", text=f"non-ASCII bytes in metadata: {_excerpt(line)}"))
            return
        tokens = text.split()
        head = tokens[0]
        if head == "#MARG/1":
            events.append(ParseEvent("metadata", text=text, fields=_key_values(tokens[1:])))
        elif head.startswith("#MARG"):
            events.append(ParseEvent("info", text=f"unsupported protocol header: {_excerpt(line)}"))
        elif head in ("#SENSOR", "#RAW"):
            sid = _sensor_id(tokens[1]) if len(tokens) > 1 else None
            if sid is None:
                events.append(ParseEvent("parse_error", text=f"bad sensor id in {head}: {_excerpt(line)}"))
                return
            fields = (("sid", str(sid)), *_key_values(tokens[2:]))
            if head == "#RAW" and not self._set_raw_scales(sid, dict(fields)):
                events.append(ParseEvent("parse_error", sid, f"bad #RAW scale: {_excerpt(line)}"))
                return
            if head == "#SENSOR":
                name = dict(fields).get("name")
                if name:
                    self.sensor_names[sid] = name
            events.append(ParseEvent("metadata", sid, text, fields=fields))
        else:
            events.append(ParseEvent("info", text=f"ignored comment: {_excerpt(line)}"))

    def _set_raw_scales(self, sid: int, values: dict[str, str]) -> bool:
        scales = list(self.raw_scales(sid))
        for i, key in enumerate(("gyro_lsb_per_dps", "accel_lsb_per_g", "mag_lsb_per_uT")):
            if key in values:
                try:
                    v = float(values[key])
                except ValueError:
                    return False
                if not (math.isfinite(v) and v > 0.0):
                    return False
                scales[i] = v
        g, a, m = scales
        self._raw_scales[sid] = (g, a, m)
        self._raw_factors[sid] = _factors((g, a, m))
        return True


def _factors(scales: tuple[float, float, float]) -> tuple[float, float, float]:
    """Canonical units per count (rad/s, m/s², µT) from LSB/(°/s), LSB/g, LSB/µT."""
    g, a, m = scales
    return DEG_TO_RAD / g, GRAVITY / a, 1.0 / m


def _record_sensor(body: bytes) -> int | None:
    """Sensor id of a damaged record when its second field still reads as one (for per-sensor counts)."""
    parts = body.split(b",", 2)
    if len(parts) < 3:
        return None
    try:
        sid = int(parts[1])
    except ValueError:
        return None
    return sid if 0 <= sid <= 15 else None


def encode_marg(s: MargSample, seq: int, t_us: int, checksum: bool = True, raw: bool = False,
                raw_scales: tuple[float, float, float] = PAPER_RAW_SCALES) -> bytes:
    """One ``$MARG`` (or, with ``raw``, ``$MARR``) record ending in CRLF, as a board prints it.

    Values are quantised as the protocol specifies (gyro 3 dp °/s, accel 4 dp g, mag 2 dp µT; raw: rounded
    counts at ``raw_scales`` LSB/(°/s), LSB/g, LSB/µT). ``t_us`` wraps at 2³² and ``seq`` at 2¹⁶ like a
    board's counters. Raises ``ValueError`` for a sensor id outside 0–15 or a record over 128 bytes."""
    if not 0 <= s.sensor <= 15:
        raise ValueError(f"$MARG sensor ids are 0-15, got {s.sensor}")
    (gx, gy, gz), (ax, ay, az) = s.gyr, s.acc
    r2d = RAD_TO_DEG
    if raw:
        gl, al, ml = raw_scales
        gl *= r2d
        al /= GRAVITY
        values = (f"{round(gx * gl)},{round(gy * gl)},{round(gz * gl)},"
                  f"{round(ax * al)},{round(ay * al)},{round(az * al)},")
        if s.mag is not None:
            mx, my, mz = s.mag
            values += f"{round(mx * ml)},{round(my * ml)},{round(mz * ml)}"
        else:
            values += ",,"  # three empty magnetometer fields
        kind = "MARR"
    else:
        g = 1.0 / GRAVITY
        values = (f"{gx * r2d:.3f},{gy * r2d:.3f},{gz * r2d:.3f},"
                  f"{ax * g:.4f},{ay * g:.4f},{az * g:.4f},")
        if s.mag is not None:
            mx, my, mz = s.mag
            values += f"{mx:.2f},{my:.2f},{mz:.2f}"
        else:
            values += ",,"  # three empty magnetometer fields
        kind = "MARG"
    body = f"{kind},{s.sensor},{seq % _U16},{t_us % _U32},{values}".encode("ascii")
    line = b"$" + body + (b"*%02X" % nmea_checksum(body) if checksum else b"")
    if len(line) > MAX_MARG_LINE:
        raise ValueError(f"record of {len(line)} bytes exceeds {MAX_MARG_LINE}: values out of range")
    return line + b"\r\n"


def marg_header(rate_hz: float, names: dict[int, str],
                raw_scales: dict[int, tuple[float, float, float]] | None = None) -> bytes:
    """The ``#MARG/1``, ``#SENSOR`` and (for ``$MARR`` boards) ``#RAW`` lines a board sends at start-up and
    every few seconds, so a reader joining late learns the names and raw scales."""
    lines = [f"#MARG/1 rate_hz={rate_hz:g} sensors={len(names)}"]
    for sid in sorted(names):
        name = "_".join(names[sid].split()) or f"sensor{sid}"
        lines.append(f"#SENSOR {sid} name={name} units=dps,g,uT")
    for sid, (g, a, m) in sorted((raw_scales or {}).items()):
        lines.append(f"#RAW {sid} gyro_lsb_per_dps={g:.10g} accel_lsb_per_g={a:.10g} mag_lsb_per_uT={m:.10g}")
    return "".join(line + "\r\n" for line in lines).encode("ascii")
