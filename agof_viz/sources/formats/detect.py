"""Which wire format a stream speaks: :func:`detect_format` on its first complete lines, :class:`AutoParser`
that buffers until it knows, and :func:`make_parser` by format name."""

from __future__ import annotations

from agof_viz.sources.base import MargSample, ParseEvent
from agof_viz.sources.formats.common import Parser, _as_bytes
from agof_viz.sources.formats.marg import MargParser
from agof_viz.sources.formats.motioncal import MotionCalParser
from agof_viz.sources.formats.ximu3 import XImu3Parser
from agof_viz.sources.formats.ximu3_binary import _XIMU3_DETECT_LENGTHS, ximu3_unstuff

DETECT_LIMIT = 65536
"""Bytes :class:`AutoParser` buffers without recognising a format before it gives up on them."""
FORMATS = ("auto", "marg", "motioncal", "ximu3")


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
