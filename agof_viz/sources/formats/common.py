"""What the wire formats share: unit constants, the parser interface, line splitting and event helpers."""

from __future__ import annotations

import math
from typing import Protocol

from agof_viz.core import STANDARD_GRAVITY
from agof_viz.sources.base import MargSample, ParseEvent

GRAVITY = STANDARD_GRAVITY
"""Standard gravity, m/s² per g: the conversion every format in g or counts/g uses."""
DEG_TO_RAD = math.pi / 180.0
RAD_TO_DEG = 180.0 / math.pi

MAX_PENDING = 4096
"""Longest unfinished line a parser holds; beyond it the bytes are dropped and one ``parse_error`` counted."""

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


def _floats(fields: list[bytes]) -> list[float] | None:
    try:
        values = [float(x) for x in fields]
    except ValueError:
        return None
    return values
