"""x-IMU3's stream: ASCII lines (:mod:`.ximu3_ascii`) and binary frames (:mod:`.ximu3_binary`) mixed
freely on one port, cut into messages and turned into samples that carry the latest magnetometer reading."""

from __future__ import annotations

from collections.abc import Sequence

from agof_viz.sources.base import MargSample, ParseEvent, Vec3
from agof_viz.sources.formats.common import DEG_TO_RAD, GRAVITY, MAX_PENDING, _as_bytes, _overflow_event
from agof_viz.sources.formats.ximu3_ascii import read_ascii
from agof_viz.sources.formats.ximu3_binary import read_binary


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
        sensor = self.sensor
        try:
            for frame in self._frames(_as_bytes(data)):
                if not frame:
                    continue
                if len(frame) > MAX_PENDING:
                    events.append(_overflow_event())
                    continue
                read = read_binary if frame[0] >= 0x80 else read_ascii
                message = read(frame, sensor, events)
                if message is None:
                    continue
                inertial, t_us, values = message
                if inertial:
                    self._emit(t_us, values, samples)
                else:
                    self._mag = (values[0], values[1], values[2])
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

    def _emit(self, t_us: int, g: Sequence[float], samples: list[MargSample]) -> None:
        gyr = (g[0] * DEG_TO_RAD, g[1] * DEG_TO_RAD, g[2] * DEG_TO_RAD)
        acc = (g[3] * GRAVITY, g[4] * GRAVITY, g[5] * GRAVITY)
        samples.append(MargSample(self.sensor, t_us / 1e6, gyr, acc, self._mag))
        self._mag = None
