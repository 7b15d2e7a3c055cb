"""Serial wire formats of MARG boards: parsers (bytes → samples + events), detection and encoders.

Three formats are read natively (protocols.md §1.2): our ``$MARG``/``$MARR`` line protocol (docs/protocol.md),
PJRC MotionCal's ``Raw:``/``Uni:`` lines, and x-IMU3's ASCII and binary messages. The parsers are pure code
(no port, no clock) so the serial reader, file replay, the virtual board and the tests share one
implementation. Every ``feed`` accepts arbitrary chunks, never raises, keeps at most
:data:`MAX_PENDING` bytes of an unfinished line, and turns each non-blank line into exactly one sample or
one event, so the UI can show honest loss counts. The encoders are the parsers' inverse, for the virtual
board that replays data onto a pseudo-terminal and for round-trip tests.
"""

from __future__ import annotations

import math
import struct
from types import MappingProxyType
from typing import Protocol

from agof_viz.sources.base import MargSample, ParseEvent, Vec3

GRAVITY = 9.80665
"""Standard gravity, m/s² per g: the conversion every format in g or counts/g uses."""
DEG_TO_RAD = math.pi / 180.0
RAD_TO_DEG = 180.0 / math.pi

MAX_PENDING = 4096
"""Longest unfinished line a parser holds; beyond it the bytes are dropped and one ``parse_error`` counted."""
MAX_MARG_LINE = 128
"""Longest ``$MARG``/``$MARR`` record in bytes, terminator excluded (MARG/1 framing rule)."""
DETECT_LIMIT = 65536
"""Bytes :class:`AutoParser` buffers without recognising a format before it gives up on them."""

PAPER_RAW_SCALES: tuple[float, float, float] = (14.375, 1024.0, 13.0)
"""``$MARR`` scales before any ``#RAW`` line, the paper's board: ITG-3200 LSB/(°/s), LIS3LV02D LSB/g,
HMC5843 LSB/µT."""
MOTIONCAL_SCALES: tuple[float, float, float] = (8192.0, 16.0, 10.0)
"""MotionCal integer ``Raw:`` counts (imuread.h): LSB/g (accel), LSB/(°/s) (gyro), LSB/µT (mag)."""
MOTIONCAL_TIME_STEP = 1e-6
"""Seconds between consecutive MotionCal samples that arrive with the same host time (keeps t increasing)."""

FORMATS = ("auto", "marg", "motioncal", "ximu3")

_U16 = 0x10000
_U32 = 0x1_0000_0000
_HEX_DIGITS = frozenset(b"0123456789abcdefABCDEF")
_XIMU3_ESC = 0xDB
_XIMU3_INERTIAL = 0x80 + ord("I")
_XIMU3_MAGNETOMETER = 0x80 + ord("M")
_XIMU3_I_STRUCT = struct.Struct("<B Q 6f")
_XIMU3_M_STRUCT = struct.Struct("<B Q 3f")
# unstuffed frame lengths of I, M and Q (quaternion: 4 floats), the messages detection trusts
_XIMU3_DETECT_LENGTHS = MappingProxyType({0xC9: 33, 0xCD: 21, 0xD1: 25})
# canonical units per count: (rad/s, m/s², µT) for $MARR, (m/s², rad/s, µT) for MotionCal's field order
_PAPER_FACTORS = (DEG_TO_RAD / PAPER_RAW_SCALES[0], GRAVITY / PAPER_RAW_SCALES[1], 1.0 / PAPER_RAW_SCALES[2])
_MOTIONCAL_FACTORS = (GRAVITY / MOTIONCAL_SCALES[0], DEG_TO_RAD / MOTIONCAL_SCALES[1],
                      1.0 / MOTIONCAL_SCALES[2])
_OUTCOME_OVERFLOW = f"no line terminator within {MAX_PENDING} bytes (bytes dropped)"


class Parser(Protocol):
    """What every wire-format parser offers; the serial reader and replay only rely on this."""

    format_name: str

    def feed(self, data: bytes, t_host: float) -> tuple[list[MargSample], list[ParseEvent]]: ...


def _excerpt(line: bytes, limit: int = 60) -> str:
    """Printable start of a bad line for an event text (events are shown to users, keep them short)."""
    text = line[:limit].decode("ascii", "replace")
    text = "".join(c if " " <= c <= "~" else "?" for c in text)
    return text + ("…" if len(line) > limit else "")


def _overflow_event() -> ParseEvent:
    return ParseEvent("parse_error", text=_OUTCOME_OVERFLOW)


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


class _LineSplitter:
    """Cuts a text byte stream at CR, LF or CRLF and keeps the unfinished line between chunks.

    CR and LF are both terminators, so a CRLF yields an empty line, which parsers skip as blank; this works
    even when CR and LF arrive in different chunks. An unfinished line longer than :data:`MAX_PENDING` is
    handed out as it is (parsers report any line that long as one overflow error) and the rest of it, up to
    the next terminator, is discarded, so a 10 kB line costs one counted error and no memory."""

    __slots__ = ("_pending", "_skipping")

    def __init__(self) -> None:
        self._pending = b""
        self._skipping = False

    def split(self, data: bytes) -> list[bytes]:
        if b"\r" in data:
            data = data.replace(b"\r", b"\n")
        parts = data.split(b"\n")
        tail = parts.pop()
        if self._skipping:
            if not parts:
                return []
            parts[0] = b""  # the end of an overlong line already reported
            self._skipping = False
        elif self._pending:
            if parts:
                parts[0] = self._pending + parts[0]
            else:
                tail = self._pending + tail
        if len(tail) > MAX_PENDING:
            parts.append(tail)
            tail = b""
            self._skipping = True
        self._pending = tail
        return parts

    def reset(self) -> None:
        self._pending = b""
        self._skipping = False


def _as_bytes(data: bytes | bytearray | memoryview) -> bytes:
    return data if type(data) is bytes else bytes(data)


def _all_finite(*values: float) -> bool:
    return all(map(math.isfinite, values))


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


def _floats(fields: list[bytes]) -> list[float] | None:
    try:
        values = [float(x) for x in fields]
    except ValueError:
        return None
    return values


class MotionCalParser:
    """Reads the lines PJRC MotionCal consumes: ``Raw:`` (integer counts or Adafruit's SI floats), ``Uni:``.

    These boards send no time, so samples are stamped with the host arrival time. Lines arriving with the
    same (or an earlier) host time are spaced by :data:`MOTIONCAL_TIME_STEP` so timestamps stay strictly
    increasing: ``t = max(t_host, previous t + 1 µs)``. The result does not depend on how the bytes were
    chunked as long as the host times are the same.

    Adafruit's calibration sketch prints each reading twice, as ``Raw:`` and ``Uni:``; after the first valid
    ``Uni:`` line, ``Raw:`` lines are reported as duplicates (``info``) instead of yielding a second
    sample."""

    format_name = "motioncal"

    def __init__(self, sensor: int = 0) -> None:
        self.sensor = sensor
        self._lines = _LineSplitter()
        self._uni_seen = False
        self._last_t = -math.inf

    def feed(self, data: bytes, t_host: float) -> tuple[list[MargSample], list[ParseEvent]]:
        samples: list[MargSample] = []
        events: list[ParseEvent] = []
        try:
            self._feed(_as_bytes(data), float(t_host), samples, events)
        except Exception as exc:  # a parser bug must not take the reader thread down
            self._lines.reset()
            events.append(ParseEvent("parse_error", text=f"internal error: {exc!r}"))
        return samples, events

    def _feed(self, data: bytes, t_host: float, samples: list[MargSample], events: list[ParseEvent]) -> None:
        for line in self._lines.split(data):
            if not line:
                continue
            if len(line) > MAX_PENDING:
                events.append(_overflow_event())
                continue
            if line.startswith(b"Raw:"):
                if self._uni_seen:
                    events.append(ParseEvent("info", self.sensor, "duplicate of Uni: (Raw: line ignored)"))
                    continue
                body = line[4:]
                if b"." in body or b"e" in body or b"E" in body:  # Adafruit calibrated_orientation: SI floats
                    values = self._nine(body, line, events)
                    if values is None:
                        continue
                    acc = (values[0], values[1], values[2])
                    gyr = (values[3] * DEG_TO_RAD, values[4] * DEG_TO_RAD, values[5] * DEG_TO_RAD)
                    mag = (values[6], values[7], values[8])
                else:
                    fields = body.split(b",")
                    try:
                        c = [int(x) for x in fields] if len(fields) == 9 else None
                    except ValueError:
                        c = None
                    if c is None:
                        if self._nine(body, line, events) is not None:  # finite floats, yet not integers
                            events.append(ParseEvent("parse_error", self.sensor,
                                                     f"non-integer count: {_excerpt(line)}"))
                        continue
                    af, gf, mf = _MOTIONCAL_FACTORS
                    acc = (c[0] * af, c[1] * af, c[2] * af)
                    gyr = (c[3] * gf, c[4] * gf, c[5] * gf)
                    mag = (c[6] * mf, c[7] * mf, c[8] * mf)
            elif line.startswith(b"Uni:"):
                values = self._nine(line[4:], line, events)
                if values is None:
                    continue
                self._uni_seen = True  # only a readable Uni: line proves the board sends both
                acc = (values[0], values[1], values[2])
                gyr = (values[3], values[4], values[5])
                mag = (values[6], values[7], values[8])
            elif line.startswith((b"Cal1:", b"Cal2:")):
                text = line.decode("ascii", "replace").strip()
                if "\ufffd" in text:
                    events.append(ParseEvent("parse_error", self.sensor, f"non-ASCII: {_excerpt(line)}"))
                    continue
                key, _, values_text = text.partition(":")
                events.append(ParseEvent("metadata", self.sensor, text, fields=((key, values_text.strip()),)))
                continue
            else:
                if line.strip():
                    events.append(ParseEvent("info", self.sensor, f"ignored line: {_excerpt(line)}"))
                continue
            t = max(t_host, self._last_t + MOTIONCAL_TIME_STEP)
            self._last_t = t
            samples.append(MargSample(self.sensor, t, gyr, acc, mag))

    def _nine(self, body: bytes, line: bytes, events: list[ParseEvent]) -> list[float] | None:
        """Nine finite numbers of a ``Raw:``/``Uni:`` body, or ``None`` after reporting why not."""
        fields = body.split(b",")
        if len(fields) != 9:
            events.append(ParseEvent("parse_error", self.sensor, f"expected 9 values, got {len(fields)}: "
                                     f"{_excerpt(line)}"))
            return None
        values = _floats(fields)
        if values is None:
            events.append(ParseEvent("parse_error", self.sensor, f"non-numeric value: {_excerpt(line)}"))
            return None
        if not _all_finite(*values):
            events.append(ParseEvent("parse_error", self.sensor, f"non-finite value: {_excerpt(line)}"))
            return None
        return values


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


class XImu3Parser:
    """Reads x-IMU3 inertial (``I``) and magnetometer (``M``) messages, ASCII or binary, mixed freely.

    A binary frame starts with a byte ≥ 0x80 and ends at LF only (it may contain CR); an ASCII line ends at
    CR, LF or CRLF. Each ``I`` message yields one sample carrying the latest ``M`` reading received since the
    previous sample (magnetometer 20 Hz vs inertial 50 Hz by default), so an ``M`` message itself yields no
    sample and no event. Magnetometer values are x-IMU3's arbitrary units, passed through."""

    format_name = "ximu3"

    def __init__(self, sensor: int = 0) -> None:
        self.sensor = sensor
        self._pending = b""
        self._skip: str | None = None  # "binary" or "text" while discarding the rest of an overlong frame
        self._mag: Vec3 | None = None

    def feed(self, data: bytes, t_host: float) -> tuple[list[MargSample], list[ParseEvent]]:
        samples: list[MargSample] = []
        events: list[ParseEvent] = []
        try:
            for frame in self._frames(_as_bytes(data)):
                if not frame:
                    continue
                if len(frame) > MAX_PENDING:
                    events.append(_overflow_event())
                elif frame[0] >= 0x80:
                    self._binary(frame, samples, events)
                else:
                    self._ascii(frame, samples, events)
        except Exception as exc:  # a parser bug must not take the reader thread down
            self._pending = b""
            self._skip = None
            events.append(ParseEvent("parse_error", self.sensor, f"internal error: {exc!r}"))
        return samples, events

    def _frames(self, data: bytes) -> list[bytes]:
        buf = self._pending + data if self._pending else data
        n = len(buf)
        pos = 0
        lf = buf.find(b"\n")
        if lf < 0:
            lf = n
        cr = buf.find(b"\r")
        if cr < 0:
            cr = n
        if self._skip is not None:
            end = lf if self._skip == "binary" else min(lf, cr)
            if end == n:
                self._pending = b""
                return []
            pos = end + 1
            self._skip = None
        frames: list[bytes] = []
        while pos < n:
            if lf < pos:
                lf = buf.find(b"\n", pos)
                if lf < 0:
                    lf = n
            if buf[pos] >= 0x80:
                end = lf
            else:
                if cr < pos:
                    cr = buf.find(b"\r", pos)
                    if cr < 0:
                        cr = n
                end = cr if cr < lf else lf
            if end == n:
                break
            frames.append(buf[pos:end])
            pos = end + 1
        tail = buf[pos:]
        if len(tail) > MAX_PENDING:
            frames.append(tail)
            self._skip = "binary" if tail[0] >= 0x80 else "text"
            tail = b""
        self._pending = tail
        return frames

    def _emit(self, t_us: int, g: tuple[float, ...], samples: list[MargSample]) -> None:
        gyr = (g[0] * DEG_TO_RAD, g[1] * DEG_TO_RAD, g[2] * DEG_TO_RAD)
        acc = (g[3] * GRAVITY, g[4] * GRAVITY, g[5] * GRAVITY)
        samples.append(MargSample(self.sensor, t_us / 1e6, gyr, acc, self._mag))
        self._mag = None

    def _ascii(self, line: bytes, samples: list[MargSample], events: list[ParseEvent]) -> None:
        fields = line.split(b",")
        tag = fields[0]
        if tag == b"I" or tag == b"M":
            want = 8 if tag == b"I" else 5
            if len(fields) != want:
                events.append(ParseEvent("parse_error", self.sensor,
                                         f"expected {want} fields, got {len(fields)}: {_excerpt(line)}"))
                return
            try:
                t_us = int(fields[1])
            except ValueError:
                t_us = -1
            values = _floats(fields[2:])
            if values is None or not 0 <= t_us < 1 << 64:
                events.append(ParseEvent("parse_error", self.sensor, f"non-numeric field: {_excerpt(line)}"))
                return
            if not _all_finite(*values):
                events.append(ParseEvent("parse_error", self.sensor, f"non-finite value: {_excerpt(line)}"))
                return
            if tag == b"I":
                self._emit(t_us, tuple(values), samples)
            else:
                self._mag = (values[0], values[1], values[2])
        elif len(tag) == 1 and tag.isalpha() and len(fields) > 1:
            events.append(ParseEvent("info", self.sensor, f"x-IMU3 message {tag.decode()!r} ignored"))
        elif line.strip():
            events.append(ParseEvent("info", self.sensor, f"ignored line: {_excerpt(line)}"))

    def _binary(self, frame: bytes, samples: list[MargSample], events: list[ParseEvent]) -> None:
        payload = ximu3_unstuff(frame)
        if payload is None:
            events.append(ParseEvent("parse_error", self.sensor, "x-IMU3 binary frame with a bad escape"))
            return
        ident = payload[0]
        if ident < 0x80:  # an escaped LF where the message id belongs
            events.append(ParseEvent("parse_error", self.sensor, "x-IMU3 binary frame without a message id"))
            return
        if ident == _XIMU3_INERTIAL:
            layout = _XIMU3_I_STRUCT
        elif ident == _XIMU3_MAGNETOMETER:
            layout = _XIMU3_M_STRUCT
        else:
            events.append(ParseEvent("info", self.sensor, f"x-IMU3 binary message {chr(ident - 0x80)!r} "
                                     "ignored"))
            return
        if len(payload) != layout.size:
            events.append(ParseEvent("parse_error", self.sensor, f"x-IMU3 binary {chr(ident - 0x80)!r} frame "
                                     f"of {len(payload)} bytes, expected {layout.size}"))
            return
        _, t_us, *values = layout.unpack(payload)
        if not _all_finite(*values):
            events.append(ParseEvent("parse_error", self.sensor, "x-IMU3 binary frame with a non-finite "
                                     "value"))
            return
        if ident == _XIMU3_INERTIAL:
            self._emit(t_us, tuple(values), samples)
        else:
            self._mag = (values[0], values[1], values[2])


def _numeric(fields: list[bytes]) -> bool:
    try:
        for x in fields:
            float(x)
    except ValueError:
        return False
    return True


def detect_format(data: bytes) -> str | None:
    """Name of the wire format of ``data`` ("marg", "motioncal", "ximu3"), or ``None`` if undecided.

    Only complete lines (followed by a terminator) count, and the first recognisable one decides, so a
    partial line from a mid-stream join or a boot banner does not mislead it."""
    data = _as_bytes(data)
    text = data.replace(b"\r", b"\n") if b"\r" in data else data
    for line in text.split(b"\n")[:-1]:
        if line.startswith((b"$MARG", b"$MARR", b"#MARG")):
            return "marg"
        if line.startswith((b"Raw:", b"Uni:", b"Cal1:", b"Cal2:")):
            return "motioncal"
        if line.startswith((b"I,", b"M,")):
            fields = line.split(b",")
            if len(fields) == (8 if line[0] == 73 else 5) and _numeric(fields[1:]):
                return "ximu3"
    for frame in data.split(b"\n")[:-1]:
        if frame and frame[0] in _XIMU3_DETECT_LENGTHS:
            payload = ximu3_unstuff(frame)
            if payload is not None and len(payload) == _XIMU3_DETECT_LENGTHS[frame[0]]:
                return "ximu3"
    return None


class AutoParser:
    """Buffers the start of a stream until :func:`detect_format` recognises it, then delegates.

    Lets a user open any port without choosing a format; the buffered bytes are replayed into the chosen
    parser so no record is lost to detection."""

    def __init__(self, sensor: int = 0, strict: bool = False) -> None:
        self.sensor = sensor
        self.strict = strict
        self.format_name = "auto"
        self.parser: Parser | None = None
        self._buf = bytearray()
        self._scanned = 0  # bytes of _buf already seen by detect_format (up to a terminator)

    def feed(self, data: bytes, t_host: float) -> tuple[list[MargSample], list[ParseEvent]]:
        if self.parser is not None:
            return self.parser.feed(data, t_host)
        try:
            return self._detect(_as_bytes(data), t_host)
        except Exception as exc:  # detection must never raise either
            self._buf.clear()
            self._scanned = 0
            return [], [ParseEvent("parse_error", text=f"internal error: {exc!r}")]

    def _detect(self, data: bytes, t_host: float) -> tuple[list[MargSample], list[ParseEvent]]:
        start = len(self._buf)
        self._buf += data
        last = max(data.rfind(b"\n"), data.rfind(b"\r"))
        if last >= 0:
            end = start + last + 1
            name = detect_format(bytes(self._buf[self._scanned:end]))
            self._scanned = end
            if name is not None:
                parser = make_parser(name, self.sensor, self.strict)
                self.parser = parser
                self.format_name = name
                buffered = bytes(self._buf)
                self._buf.clear()
                samples, events = parser.feed(buffered, t_host)
                return samples, [ParseEvent("info", text=f"format detected: {name}"), *events]
        if len(self._buf) > DETECT_LIMIT:
            self._buf.clear()
            self._scanned = 0
            return [], [ParseEvent("parse_error", text=f"no known format in {DETECT_LIMIT} bytes (dropped)")]
        return [], []


def make_parser(format: str, sensor: int = 0, strict: bool = False) -> Parser:
    """Parser for a format name of :data:`FORMATS` (``sensor`` is the id given to single-sensor formats)."""
    if format == "auto":
        return AutoParser(sensor, strict)
    if format == "marg":
        return MargParser(strict=strict)
    if format == "motioncal":
        return MotionCalParser(sensor)
    if format == "ximu3":
        return XImu3Parser(sensor)
    raise ValueError(f"unknown format {format!r}; choose one of {', '.join(FORMATS)}")


# ---------------------------------------------------------------- encoders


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


def encode_motioncal(s: MargSample, variant: str = "raw") -> bytes:
    """One line for MotionCal-style consumers.

    ``raw``: integer counts (8192 LSB/g, 16 LSB/(°/s), 10 LSB/µT) ending in CR, as MotionCal requires;
    ``raw-float``: Adafruit ``calibrated_orientation.ino`` style, m/s² (4 dp), °/s (3 dp), µT (2 dp), ", "
    separators, CRLF; ``uni``: m/s² (4 dp), rad/s (5 dp), µT (2 dp), CRLF. These formats always carry a
    magnetometer reading, so a sample without one raises ``ValueError``."""
    if s.mag is None:
        raise ValueError("MotionCal lines always carry a magnetometer reading; sample has mag=None")
    (gx, gy, gz), (ax, ay, az), (mx, my, mz) = s.gyr, s.acc, s.mag
    if variant == "raw":
        a_lsb, g_lsb, m_lsb = MOTIONCAL_SCALES
        af, gf = a_lsb / GRAVITY, g_lsb * RAD_TO_DEG
        counts = (ax * af, ay * af, az * af, gx * gf, gy * gf, gz * gf, mx * m_lsb, my * m_lsb, mz * m_lsb)
        return ("Raw:" + ",".join(str(round(c)) for c in counts) + "\r").encode("ascii")
    if variant == "raw-float":
        d = RAD_TO_DEG
        return (f"Raw: {ax:.4f}, {ay:.4f}, {az:.4f}, {gx * d:.3f}, {gy * d:.3f}, {gz * d:.3f}, "
                f"{mx:.2f}, {my:.2f}, {mz:.2f}\r\n").encode("ascii")
    if variant == "uni":
        return (f"Uni:{ax:.4f},{ay:.4f},{az:.4f},{gx:.5f},{gy:.5f},{gz:.5f},"
                f"{mx:.2f},{my:.2f},{mz:.2f}\r\n").encode("ascii")
    raise ValueError(f"unknown MotionCal variant {variant!r}; choose one of raw, raw-float, uni")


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
