"""PJRC MotionCal's ``Raw:`` (integer counts or Adafruit's SI floats) and ``Uni:`` lines: the parser and
the encoder."""

from __future__ import annotations

import math

from agof_viz.sources.base import MargSample, ParseEvent
from agof_viz.sources.formats.common import (
    DEG_TO_RAD,
    GRAVITY,
    MAX_PENDING,
    RAD_TO_DEG,
    _all_finite,
    _as_bytes,
    _excerpt,
    _floats,
    _LineSplitter,
    _overflow_event,
)

MOTIONCAL_SCALES: tuple[float, float, float] = (8192.0, 16.0, 10.0)
"""MotionCal integer ``Raw:`` counts (imuread.h): LSB/g (accel), LSB/(°/s) (gyro), LSB/µT (mag)."""
MOTIONCAL_TIME_STEP = 1e-6
"""Seconds between consecutive MotionCal samples that arrive with the same host time (keeps t increasing)."""
_MOTIONCAL_FACTORS = (GRAVITY / MOTIONCAL_SCALES[0], DEG_TO_RAD / MOTIONCAL_SCALES[1],
                      1.0 / MOTIONCAL_SCALES[2])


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
