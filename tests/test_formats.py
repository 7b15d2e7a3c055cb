"""Wire-format parsers: every good line comes through, every bad line is counted once, nothing escapes.

Property tests run each parser on streams built by the matching encoder, mixed with damaged lines of the
kinds seen on real links (truncated, merged, wrong checksum, overlong, ``nan`` text, wrong field count),
with random line endings and random chunking; unit tests pin the protocol details (examples of
docs/protocol.md §1, clock and sequence wrap, raw scales, MotionCal variants, the x-IMU3 manual's frame)."""

from __future__ import annotations

import argparse
import itertools
import json
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agof_viz.sources.base import MargSample, ParseEvent
from agof_viz.sources.formats import (
    DEG_TO_RAD,
    GRAVITY,
    MAX_PENDING,
    AutoParser,
    MargParser,
    MotionCalParser,
    Parser,
    XImu3Parser,
    detect_format,
    encode_marg,
    encode_motioncal,
    encode_ximu3_ascii,
    encode_ximu3_binary,
    make_parser,
    marg_header,
    nmea_checksum,
    ximu3_stuff,
    ximu3_unstuff,
)

EXAMPLE_0 = b"$MARG,0,42,1050000,1.250,-0.500,12.000,0.0120,-0.9810,0.1050,23.40,-5.10,-41.70*01"
EXAMPLE_1 = b"$MARG,1,42,1050000,-3.000,0.250,40.500,0.5000,-0.7000,0.3000,18.00,2.00,-44.00*26"
OUTCOMES = ("metadata", "parse_error", "checksum_error", "info")
ERRORS = ("parse_error", "checksum_error")
T_HOST = 50.0
PROPERTY = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def t_us_of(i: int) -> int:
    return 1_000_000 + 12_345 * i


def feed_chunks(parser: Parser, stream: bytes, cuts: list[int] | None = None,
                t_host: float = T_HOST) -> tuple[list[MargSample], list[ParseEvent]]:
    """Feed ``stream`` cut at ``cuts`` (all at once if None); every chunk gets the same host time."""
    samples: list[MargSample] = []
    events: list[ParseEvent] = []
    prev = 0
    for cut in [*sorted(cuts or []), len(stream)]:
        s, e = parser.feed(stream[prev:cut], t_host)
        samples += s
        events += e
        prev = cut
    return samples, events


def outcomes(samples: list[MargSample], events: list[ParseEvent]) -> int:
    return len(samples) + sum(e.kind in OUTCOMES for e in events)


def comparable(events: list[ParseEvent]) -> tuple[list[ParseEvent], int]:
    """Events with the per-feed ``no_checksum`` aggregate replaced by its total (it depends on chunking)."""
    total = sum(e.count for e in events if e.kind == "no_checksum")
    return [e for e in events if e.kind != "no_checksum"], total


def assert_no_internal_error(events: list[ParseEvent]) -> None:
    assert not [e for e in events if e.text.startswith("internal error")]


# ---------------------------------------------------------------- codecs: encoder + parser + quantisation


@dataclass(frozen=True)
class Codec:
    name: str
    make: Callable[[], Parser]
    encode: Callable[[MargSample, int], bytes]
    tol: tuple[float, float, float]  # absolute error allowed on gyr, acc, mag (canonical units)
    rel: float = 0.0  # relative error allowed (float32 frames)
    device_time: bool = True
    mag_optional: bool = True
    multi_sensor: bool = False
    binary: bool = False
    checksummed: bool = False  # a truncated line can never pass as a good one
    long_prefix: bytes = b"$MARG,"
    nan_fields: tuple[int, ...] = ()  # indices of numeric fields (after splitting on ',') for "nan" lines
    sep: bytes = b","

    @property
    def endings(self) -> tuple[bytes, ...]:
        return (b"\n",) if self.binary else (b"\r", b"\n", b"\r\n")

    def lines(self, s: MargSample, i: int) -> list[bytes]:
        """Encoded lines (frames) of one sample, without terminators."""
        raw = self.encode(s, i)
        if self.binary:
            return raw.split(b"\n")[:-1]
        return [x for x in raw.replace(b"\r", b"\n").split(b"\n") if x]


def _gdeg(q: float) -> float:
    return q * DEG_TO_RAD * 0.5


def _marg(strict: bool = False, checksum: bool = True, raw: bool = False) -> Codec:
    name = "marr" if raw else "marg-strict" if strict else "marg" if checksum else "marg-nocs"
    tol = ((_gdeg(1 / 14.375), 0.5 / 1024 * GRAVITY, 0.5 / 13) if raw
           else (_gdeg(1e-3), 0.5e-4 * GRAVITY, 0.005))
    return Codec(name, lambda: MargParser(strict=strict),
                 lambda s, i: encode_marg(s, i, t_us_of(i), checksum=checksum, raw=raw), tol,
                 multi_sensor=True, checksummed=strict, nan_fields=tuple(range(4, 13)))


CODECS = [
    _marg(),
    _marg(strict=True),
    _marg(checksum=False),
    _marg(raw=True),
    Codec("motioncal-raw", MotionCalParser, lambda s, i: encode_motioncal(s, "raw"),
          (_gdeg(1 / 16), 0.5 / 8192 * GRAVITY, 0.05), device_time=False, mag_optional=False,
          long_prefix=b"Raw:", nan_fields=tuple(range(9))),
    Codec("motioncal-raw-float", MotionCalParser, lambda s, i: encode_motioncal(s, "raw-float"),
          (_gdeg(1e-3), 0.5e-4, 0.005), device_time=False, mag_optional=False, long_prefix=b"Raw:",
          nan_fields=tuple(range(9)), sep=b", "),
    Codec("motioncal-uni", MotionCalParser, lambda s, i: encode_motioncal(s, "uni"),
          (0.5e-5, 0.5e-4, 0.005), device_time=False, mag_optional=False, long_prefix=b"Uni:",
          nan_fields=tuple(range(9))),
    Codec("ximu3-ascii", XImu3Parser, lambda s, i: encode_ximu3_ascii(s, t_us_of(i)),
          (_gdeg(1e-4), 0.5e-4 * GRAVITY, 0.5e-4), long_prefix=b"I,", nan_fields=tuple(range(2, 8))),
    Codec("ximu3-binary", XImu3Parser, lambda s, i: encode_ximu3_binary(s, t_us_of(i)),
          (0.0, 0.0, 0.0), rel=2e-7, binary=True, long_prefix=b"\xc9", nan_fields=tuple(range(6))),
]
CODEC_IDS = [c.name for c in CODECS]
LINE_CODECS = [c for c in CODECS if not c.binary]

vec = st.tuples(*[st.floats(-1.0, 1.0)] * 3)


@st.composite
def samples_for(draw: st.DrawFn, codec: Codec, with_mag: bool | None = None) -> MargSample:
    sensor = draw(st.integers(0, 15)) if codec.multi_sensor else 0
    gyr = tuple(30.0 * x for x in draw(vec))
    acc = tuple(150.0 * x for x in draw(vec))
    mag: tuple[float, ...] | None = tuple(900.0 * x for x in draw(vec))
    if with_mag is False or (with_mag is None and codec.mag_optional and draw(st.booleans())):
        mag = None
    return MargSample(sensor, 0.0, gyr, acc, mag)  # type: ignore[arg-type]


def close(got: tuple[float, ...], want: tuple[float, ...], tol: float, rel: float) -> bool:
    return all(abs(g - w) <= tol * 1.001 + rel * abs(w) + 1e-12 for g, w in zip(got, want, strict=True))


def matches(codec: Codec, got: MargSample, want: MargSample, i: int) -> bool:
    tg, ta, tm = codec.tol
    if got.sensor != want.sensor:
        return False
    if codec.device_time and got.t != pytest.approx(t_us_of(i) / 1e6, abs=1e-9):
        return False
    if (got.mag is None) != (want.mag is None):
        return False
    if got.mag is not None and not close(got.mag, want.mag, tm, codec.rel):  # type: ignore[arg-type]
        return False
    return close(got.gyr, want.gyr, tg, codec.rel) and close(got.acc, want.acc, ta, codec.rel)


# ---------------------------------------------------------------- damaged lines


BAD_KINDS = ("cut_end", "cut_start", "merged", "checksum", "corrupt", "long", "nan", "count")


def _reseal(codec: Codec, line: bytes) -> bytes:
    """Recompute a $MARG checksum after editing, so only the intended damage remains."""
    if not line.startswith(b"$") or b"*" not in line:
        return line
    body = line[1:line.index(b"*")]
    return b"$" + body + b"*%02X" % nmea_checksum(body)


def _fields_edit(codec: Codec, line: bytes, edit: Callable[[list[bytes]], list[bytes]]) -> bytes:
    if line.startswith(b"$"):
        star = line.find(b"*")
        body, tail = (line[1:star], line[star:]) if star >= 0 else (line[1:], b"")
        return _reseal(codec, b"$" + b",".join(edit(body.split(b","))) + tail)
    head, colon, rest = line.partition(b":") if codec.name.startswith("motioncal") else (b"", b"", line)
    return head + colon + codec.sep.join(edit(rest.split(codec.sep)))


@st.composite
def bad_line(draw: st.DrawFn, codec: Codec, s: MargSample, s2: MargSample, i: int,
             j: int) -> tuple[str, bytes]:
    """One damaged line (no terminator) and its kind."""
    kinds = [k for k in BAD_KINDS
             if not (k in ("checksum", "corrupt") and codec.name not in ("marg", "marg-strict", "marr"))
             and not (k == "cut_start" and codec.binary)]
    kind = draw(st.sampled_from(kinds))
    (line,) = codec.lines(s, i)
    if kind == "cut_end":
        return kind, line[:draw(st.integers(1, len(line) - 1))]
    if kind == "cut_start":
        return kind, line[draw(st.integers(1, len(line) - 1)):]
    if kind == "merged":
        return kind, line + codec.lines(s2, j)[0]
    if kind == "checksum":
        good = int(line[-2:], 16)
        wrong = draw(st.integers(0, 255).filter(lambda x: x != good))
        return kind, line[:-2] + (b"%02x" if draw(st.booleans()) else b"%02X") % wrong
    if kind == "corrupt":
        star = line.index(b"*")
        pos = draw(st.integers(1, star - 1))
        byte = draw(st.integers(0x20, 0x7E).filter(lambda b: b != line[pos]))
        return kind, line[:pos] + bytes([byte]) + line[pos + 1:]
    if kind == "long":
        return kind, codec.long_prefix + b"1" * draw(st.integers(MAX_PENDING + 1, 10_000))
    fields = [f for f in codec.nan_fields if not (s.mag is None and codec.name.startswith("mar") and f >= 10)]
    pos = draw(st.sampled_from(fields))
    if codec.binary:
        values = [*(x / DEG_TO_RAD for x in s.gyr), *(a / GRAVITY for a in s.acc)]
        if kind == "nan":
            values[pos] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
        elif draw(st.booleans()):
            values.append(1.0)
        else:
            values.pop()
        return kind, ximu3_stuff(struct.pack(f"<BQ{len(values)}f", 0xC9, t_us_of(i), *values))
    if kind == "nan":
        text = draw(st.sampled_from([b"nan", b"inf", b"-inf", b"NaN", b"Infinity", b"+inf"]))
        return kind, _fields_edit(codec, line, lambda f: [*f[:pos], text, *f[pos + 1:]])
    if draw(st.booleans()):
        return kind, _fields_edit(codec, line, lambda f: [*f[:pos], f[pos], *f[pos:]])
    return kind, _fields_edit(codec, line, lambda f: [*f[:pos], *f[pos + 1:]])


def detectable(codec: Codec, kind: str) -> bool:
    """Whether a damaged line of this kind can never yield a sample (no checksum: a cut in the last
    number still leaves a valid, shorter number)."""
    return kind != "cut_end" or codec.checksummed


# ---------------------------------------------------------------- property tests


@pytest.mark.parametrize("codec", CODECS, ids=CODEC_IDS)
@PROPERTY
@given(data=st.data())
def test_good_lines_come_through_whatever_the_chunking_and_endings(codec: Codec, data: st.DataObject) -> None:
    sent = data.draw(st.lists(samples_for(codec), min_size=1, max_size=12))
    stream = b"".join(line + data.draw(st.sampled_from(codec.endings))
                      for i, s in enumerate(sent) for line in codec.lines(s, i))
    cuts = data.draw(st.lists(st.integers(0, len(stream))))
    samples, events = feed_chunks(codec.make(), stream, cuts)
    assert_no_internal_error(events)
    assert not [e for e in events if e.kind in OUTCOMES], events
    assert len(samples) == len(sent)
    for i, (got, want) in enumerate(zip(samples, sent, strict=True)):
        assert matches(codec, got, want, i), (got, want)
    ts = [s.t for s in samples]
    assert all(b > a for a, b in itertools.pairwise(ts))
    if codec.name == "marg-nocs":
        assert comparable(events)[1] == len(sent)


@pytest.mark.parametrize("codec", CODECS, ids=CODEC_IDS)
@PROPERTY
@given(data=st.data())
def test_every_bad_line_is_counted_once(codec: Codec, data: st.DataObject) -> None:
    n = data.draw(st.integers(1, 10))
    # x-IMU3 samples without magnetometer: an M line is folded into the next sample, not an outcome
    with_mag = False if codec.name.startswith("ximu3") else None
    items: list[tuple[str, bytes, MargSample | None, int]] = []
    for i in range(n):  # item i uses sequence number i (bad ones n + i for a merged second line)
        s = data.draw(samples_for(codec, with_mag=with_mag))
        if data.draw(st.booleans()):
            (line,) = codec.lines(s, i)
            items.append(("good", line, s, i))
        else:
            s2 = data.draw(samples_for(codec, with_mag=with_mag))
            kind, line = data.draw(bad_line(codec, s, s2, i, n + i))
            items.append((kind, line, None, i))
    stream = b"".join(line + data.draw(st.sampled_from(codec.endings)) for _, line, _, _ in items)
    samples, events = feed_chunks(codec.make(), stream)
    assert_no_internal_error(events)

    # exactly one outcome per line; detectable damage never yields a sample
    assert outcomes(samples, events) == len(items), (items, samples, events)
    good = [(s, i) for kind, _, s, i in items if kind == "good"]
    loose = sum(not detectable(codec, kind) for kind, *_ in items)
    assert len(good) <= len(samples) <= len(good) + loose
    errors = sum(e.kind in OUTCOMES for e in events)
    assert errors >= sum(kind != "good" and detectable(codec, kind) for kind, *_ in items)
    it = iter(samples)  # good samples appear in order, possibly with loose ones in between
    for want, i in good:
        assert any(matches(codec, got, want, i) for got in it), (want, samples)  # type: ignore[arg-type]

    # the same bytes in random chunks, or byte by byte, give the same samples and events
    cuts = data.draw(st.lists(st.integers(0, len(stream)), max_size=30))
    byte_by_byte = list(range(1, len(stream))) if len(stream) <= 2000 else list(range(1, len(stream), 97))
    for chunked in (feed_chunks(codec.make(), stream, cuts), feed_chunks(codec.make(), stream, byte_by_byte)):
        assert chunked[0] == samples
        assert comparable(chunked[1]) == comparable(events)


@pytest.mark.parametrize("codec", CODECS, ids=CODEC_IDS)
@settings(max_examples=60, deadline=None)
@given(garbage=st.binary(max_size=3000), cuts=st.lists(st.integers(0, 3000), max_size=20), data=st.data())
def test_random_bytes_never_raise_and_the_next_line_resyncs(codec: Codec, garbage: bytes, cuts: list[int],
                                                            data: st.DataObject) -> None:
    parser = codec.make()
    _, events = feed_chunks(parser, garbage, [c for c in cuts if c <= len(garbage)])
    assert_no_internal_error(events)
    s = data.draw(samples_for(codec, with_mag=False if codec.mag_optional else True))
    i = 60_000  # a sequence number random bytes will not have used
    after = parser.feed(b"\n" + b"".join(x + b"\n" for x in codec.lines(s, i)), T_HOST)
    assert after[0], after[1]
    assert matches(codec, after[0][-1], s, i)


@pytest.mark.parametrize("codec", CODECS, ids=CODEC_IDS)
def test_ten_kilobyte_line_costs_one_error(codec: Codec) -> None:
    s = MargSample(0, 0.0, (0.1, 0.2, 0.3), (0.0, 0.0, 9.8), (20.0, 0.0, -40.0))
    good = b"".join(x + b"\n" for x in codec.lines(s, 0))
    stream = good + codec.long_prefix + b"7" * 10_000 + b"\n" + b"".join(x + b"\n" for x in codec.lines(s, 1))
    for cuts in (None, list(range(0, len(stream), 1)), list(range(0, len(stream), 1000))):
        samples, events = feed_chunks(codec.make(), stream, cuts)
        assert len(samples) == 2
        assert [e.kind for e in events if e.kind in OUTCOMES] == ["parse_error"]


@pytest.mark.parametrize("codec", LINE_CODECS, ids=[c.name for c in LINE_CODECS])
def test_cr_lf_and_crlf_endings_read_the_same(codec: Codec) -> None:
    sent = [MargSample(0, 0.0, (0.1 * i, 0.2, -0.3), (0.5, -0.1, 9.7), (20.0, 1.0 * i, -40.0))
            for i in range(5)]
    lines = [x for i, s in enumerate(sent) for x in codec.lines(s, i)]
    results = [feed_chunks(codec.make(), b"".join(x + end for x in lines))[0] for end in codec.endings]
    assert len(results[0]) == 5
    assert results[0] == results[1] == results[2]
    # a CRLF split between two feeds does not make an extra line either
    parser = codec.make()
    got: list[MargSample] = []
    all_events: list[ParseEvent] = []
    for x in lines:
        got += parser.feed(x + b"\r", T_HOST)[0]
        samples, events = parser.feed(b"\n", T_HOST)
        got += samples
        all_events += events
    assert len(got) == 5 and not [e for e in all_events if e.kind in OUTCOMES]


# ---------------------------------------------------------------- $MARG / $MARR


def test_the_protocol_examples_parse_and_their_checksums_match() -> None:
    for line, cs in ((EXAMPLE_0, 0x01), (EXAMPLE_1, 0x26)):
        assert nmea_checksum(line[1:line.index(b"*")]) == cs
    samples, events = MargParser(strict=True).feed(EXAMPLE_0 + b"\r\n" + EXAMPLE_1 + b"\r\n", 0.0)
    assert events == []
    a, b = samples
    assert (a.sensor, b.sensor) == (0, 1) and a.t == b.t == 1.05
    assert a.gyr == pytest.approx((1.25 * DEG_TO_RAD, -0.5 * DEG_TO_RAD, 12.0 * DEG_TO_RAD))
    assert a.acc == pytest.approx((0.012 * GRAVITY, -0.981 * GRAVITY, 0.105 * GRAVITY))
    assert a.mag == pytest.approx((23.4, -5.1, -41.7))
    assert b.mag == pytest.approx((18.0, 2.0, -44.0))
    assert all(type(x) is float for x in (*a.gyr, *a.acc, *a.mag))  # type: ignore[misc]


def test_checksum_is_case_insensitive_and_a_mismatch_names_the_sensor() -> None:
    line = encode_marg(MargSample(3, 0.0, (0.1, 0.2, 0.3), (0.0, 0.0, 9.8), (1.0, 2.0, 3.0)), 1, 1000)
    star = line.index(b"*")
    samples, _ = MargParser().feed(line[:star + 1] + line[star + 1:].lower(), 0.0)
    assert len(samples) == 1
    wrong = line[:star + 1] + b"%02X" % (int(line[star + 1:star + 3], 16) ^ 0x40) + b"\r\n"
    samples, events = MargParser().feed(wrong, 0.0)
    assert samples == [] and [(e.kind, e.sensor) for e in events] == [("checksum_error", 3)]


def test_missing_checksum_is_counted_and_rejected_in_strict_mode() -> None:
    lines = b"".join(encode_marg(MargSample(0, 0.0, (0.0,) * 3, (0.0, 0.0, 9.8), None), i, 1000 * i,
                                 checksum=False) for i in range(4))
    samples, events = MargParser().feed(lines, 0.0)
    assert len(samples) == 4 and [(e.kind, e.count) for e in events] == [("no_checksum", 4)]
    samples, events = MargParser(strict=True).feed(lines, 0.0)
    assert samples == [] and [e.kind for e in events] == ["checksum_error"] * 4


def test_device_time_is_unwrapped_across_the_32_bit_microsecond_wrap() -> None:
    parser = MargParser()
    true_us = [2**32 - 30_000 + 10_000 * k for k in range(8)]  # crosses 2^32 after three records
    for sensor in (0, 1):
        stream = b"".join(encode_marg(MargSample(sensor, 0.0, (0.0,) * 3, (0.0, 0.0, 9.8), None), k, t)
                          for k, t in enumerate(true_us))
        samples, events = parser.feed(stream, 0.0)
        assert [s.t for s in samples] == pytest.approx([t / 1e6 for t in true_us])
        assert all(b.t > a.t for a, b in itertools.pairwise(samples))
        assert not [e for e in events if e.kind in OUTCOMES]
    wrapped = encode_marg(MargSample(0, 0.0, (0.0,) * 3, (0.0,) * 3, None), 65536 + 3, 2**32 + 5)
    assert wrapped.startswith(b"$MARG,0,3,5,")


def _seq_line(seq: int, sensor: int = 0) -> bytes:
    return encode_marg(MargSample(sensor, 0.0, (0.0,) * 3, (0.0, 0.0, 9.8), None), seq, 1000 * seq)


def test_sequence_gaps_are_reported_with_their_size_across_the_uint16_wrap() -> None:
    parser = MargParser()
    stream = b"".join(_seq_line(q) for q in (65533, 65534, 65535, 0, 1)) + _seq_line(65000, sensor=1)
    samples, events = parser.feed(stream, 0.0)
    assert len(samples) == 6 and not [e for e in events if e.kind == "dropped"]  # first of sensor 1: no gap
    samples, events = parser.feed(_seq_line(65534) + _seq_line(2) + _seq_line(65010, sensor=1), 0.0)
    assert len(samples) == 3
    assert [(e.kind, e.sensor, e.count) for e in events] == [
        ("dropped", 0, 65532),  # 2..65533 after 1
        ("dropped", 0, 3),  # 65535, 0, 1 across the wrap
        ("dropped", 1, 9)]  # 65001..65009


def test_a_repeated_sequence_number_is_dropped_as_a_duplicate() -> None:
    samples, events = MargParser().feed(_seq_line(7) + _seq_line(7) + _seq_line(8), 0.0)
    assert len(samples) == 2
    assert [e.kind for e in events] == ["parse_error"] and "duplicate" in events[0].text


def test_empty_magnetometer_fields_mean_no_reading_and_partial_ones_are_errors() -> None:
    def line(kind: str, seq: int, mag: str) -> str:
        return f"${kind},0,{seq},{1000 * seq},1,2,3,0,0,1,{mag}"

    lines = [line("MARG", 1, ",,"), line("MARG", 2, "1.00,,"), line("MARG", 3, ",,2.00"),
             line("MARG", 4, "1.00,2.00,3.00"), line("MARR", 5, ",,"), line("MARR", 6, ",13,")]
    samples, events = MargParser().feed("\n".join(lines).encode() + b"\n", 0.0)
    assert [s.mag for s in samples] == [None, (1.0, 2.0, 3.0), None]
    assert [e.kind for e in events if e.kind in OUTCOMES] == ["parse_error"] * 3


def test_long_records_wrong_counts_and_non_numeric_fields_are_parse_errors() -> None:
    lines = [
        b"$MARG,0,1,1000," + b"1.0000000000," * 9,  # > 128 bytes
        b"$MARG,0,1,1000,1,2,3,4,5,6,7,8",
        b"$MARG,0,1,1000,1,2,x,4,5,6,7,8,9",
        b"$MARG,16,1,1000,1,2,3,4,5,6,7,8,9",  # sid out of range
        b"$MARG,0,1,4294967296,1,2,3,4,5,6,7,8,9",  # t_us beyond uint32
        b"$MARG,0,1,1000,1,2,\xff3,4,5,6,7,8,9",
        b"$MARR,0,1,1000,1.5,2,3,4,5,6,7,8,9",  # $MARR counts are integers
        b"$GPGGA,1,2,3,4,5,6,7,8,9,10,11,12",
        b"$MARG,0,1,1000,1,2,3,4,5,6,7,8,9*1",
    ]
    samples, events = MargParser().feed(b"\n".join(lines) + b"\n", 0.0)
    assert samples == [] and [e.kind for e in events] == ["parse_error"] * len(lines)


def test_marr_uses_the_paper_scales_until_a_raw_line_says_otherwise() -> None:
    parser = MargParser()
    line = b"$MARR,0,1,1000,1438,-144,0,1024,0,-512,130,-65,0\n"
    (s,), _ = parser.feed(line, 0.0)
    assert s.gyr == pytest.approx((1438 / 14.375 * DEG_TO_RAD, -144 / 14.375 * DEG_TO_RAD, 0.0))
    assert s.acc == pytest.approx((GRAVITY, 0.0, -0.5 * GRAVITY))
    assert s.mag == pytest.approx((10.0, -5.0, 0.0))
    head = b"#RAW 0 gyro_lsb_per_dps=16.4 accel_lsb_per_g=4096 mag_lsb_per_uT=6.665\n"
    samples, events = parser.feed(head + line.replace(b",1,", b",2,"), 0.0)
    assert events[0].kind == "metadata" and ("sid", "0") in events[0].fields
    assert samples[0].gyr[0] == pytest.approx(1438 / 16.4 * DEG_TO_RAD)
    assert samples[0].acc[0] == pytest.approx(1024 / 4096 * GRAVITY)
    assert samples[0].mag[0] == pytest.approx(130 / 6.665)  # type: ignore[index]
    assert parser.raw_scales(0) == (16.4, 4096.0, 6.665) and parser.raw_scales(1) == (14.375, 1024.0, 13.0)
    _, events = parser.feed(b"#RAW 0 gyro_lsb_per_dps=-1\n#RAW x gyro_lsb_per_dps=1\n", 0.0)
    assert [e.kind for e in events] == ["parse_error", "parse_error"]


@given(st.lists(samples_for(CODECS[0]), min_size=1, max_size=5), st.tuples(*[st.floats(1.0, 20000.0)] * 3))
@settings(max_examples=30, deadline=None)
def test_marr_round_trips_at_any_declared_scales(sent: list[MargSample],
                                                 scales: tuple[float, float, float]) -> None:
    parser = MargParser()
    head = marg_header(40.0, {s.sensor: "x" for s in sent}, {s.sensor: scales for s in sent})
    records = (encode_marg(s, i, t_us_of(i), raw=True, raw_scales=scales) for i, s in enumerate(sent))
    stream = head + b"".join(records)
    samples, events = parser.feed(stream, 0.0)
    assert len(samples) == len(sent), events
    g, a, m = scales
    for got, want in zip(samples, sent, strict=True):
        assert close(got.gyr, want.gyr, 0.5 / g * DEG_TO_RAD, 1e-12)
        assert close(got.acc, want.acc, 0.5 / a * GRAVITY, 1e-12)
        if want.mag is not None:
            assert close(got.mag, want.mag, 0.5 / m, 1e-12)  # type: ignore[arg-type]


def test_header_lines_are_metadata_and_name_the_sensors() -> None:
    parser = MargParser(default_sensor_names={0: "left", 5: "spare"})
    head = marg_header(40.0, {0: "upperarm", 1: "fore arm"}, {1: (14.375, 1024.0, 13.0)})
    samples, events = parser.feed(head + b"# a comment\n#MARG/2 x=1\nBoot v1.0 ready\n\n  \n", 0.0)
    assert samples == []
    assert [e.kind for e in events] == ["metadata"] * 4 + ["info"] * 3
    assert events[0].fields == (("rate_hz", "40"), ("sensors", "2"))
    assert events[1].fields == (("sid", "0"), ("name", "upperarm"), ("units", "dps,g,uT"))
    assert ("gyro_lsb_per_dps", "14.375") in events[3].fields and events[3].sensor == 1
    assert parser.sensor_names == {0: "upperarm", 1: "fore_arm", 5: "spare"}
    _, events = parser.feed(b"#SENSOR 16 name=x\n#SENSOR 0 name=\xe9\n", 0.0)
    assert [e.kind for e in events] == ["parse_error", "parse_error"]


# ---------------------------------------------------------------- MotionCal


def test_motioncal_raw_counts_float_raw_and_uni() -> None:
    parser = MotionCalParser(sensor=2)
    lines = (b"Raw:8192,0,-4096,16,-32,0,100,-50,0\r"
             b"Raw: 0.10, -9.81, 0.00, 57.2958, 0.0, -1.5, 20.00, -3.50, 40.25\r\n"
             b"Cal1:0,0,0,0,0,0,1,1,1,50\r\nCal2:1,0,0,0,1,0,0,0,1\r\nhello\r\n")
    samples, events = parser.feed(lines, 10.0)
    a, b = samples
    assert a.sensor == 2 and a.acc == pytest.approx((GRAVITY, 0.0, -0.5 * GRAVITY))
    assert a.gyr == pytest.approx((DEG_TO_RAD, -2 * DEG_TO_RAD, 0.0))
    assert a.mag == pytest.approx((10.0, -5.0, 0.0))
    assert b.acc == pytest.approx((0.1, -9.81, 0.0))
    assert b.gyr == pytest.approx((1.0, 0.0, -1.5 * DEG_TO_RAD), rel=1e-5)
    assert b.mag == pytest.approx((20.0, -3.5, 40.25))
    assert (a.t, b.t) == (10.0, pytest.approx(10.0 + 1e-6))
    assert [e.kind for e in events] == ["metadata", "metadata", "info"]
    assert events[0].fields == (("Cal1", "0,0,0,0,0,0,1,1,1,50"),)
    (c,), _ = parser.feed(b"Raw:98e-1,0,0,0,0,0,1e1,0,0\r", 11.0)  # an exponent also means SI floats
    assert c.acc == (9.8, 0.0, 0.0) and c.mag == (10.0, 0.0, 0.0)


def test_motioncal_raw_after_uni_is_a_duplicate() -> None:
    parser = MotionCalParser()
    raw = b"Raw:0,0,8192,0,0,16,100,0,0\r\n"
    uni = b"Uni:0.0000,0.0000,9.8066,0.00000,0.00000,0.27925,10.00,0.00,0.00\r\n"
    samples, events = parser.feed(raw + uni + raw + uni + raw, 1.0)
    assert len(samples) == 3  # the first Raw: cannot be known as a duplicate yet
    assert samples[1].gyr == pytest.approx((0.0, 0.0, 0.27925))
    assert [e.kind for e in events] == ["info", "info"] and "duplicate of Uni:" in events[0].text
    samples, events = MotionCalParser().feed(b"Uni:\r\nUni:1,2\r\n" + raw, 1.0)  # unreadable Uni: lines
    assert len(samples) == 1 and [e.kind for e in events] == ["parse_error", "parse_error"]


def test_motioncal_time_is_host_time_kept_strictly_increasing() -> None:
    parser = MotionCalParser()
    raw = b"Raw:0,0,8192,0,0,0,100,0,0\r"
    t1 = [s.t for s in parser.feed(raw * 3, 5.0)[0]]
    t2 = [s.t for s in parser.feed(raw, 5.0)[0] + parser.feed(raw, 7.0)[0]]
    assert t1 == pytest.approx([5.0, 5.000001, 5.000002]) and t2 == pytest.approx([5.000003, 7.0])


# ---------------------------------------------------------------- x-IMU3


def test_ximu3_ascii_attaches_the_latest_magnetometer_reading_once() -> None:
    parser = XImu3Parser(sensor=1)
    stream = (b"M,900,1.0,2.0,3.0\nM,950,4.0,5.0,6.0\r\nI,1000,10.0,0,0,0,0,1.0\n"
              b"I,2000,0,0,0,0,0,1.0\nQ,2000,1,0,0,0\nA,2000,0,0,0\nhello\n")
    samples, events = parser.feed(stream, 0.0)
    a, b = samples
    assert (a.sensor, a.t, b.t) == (1, 0.001, 0.002)
    assert a.mag == (4.0, 5.0, 6.0) and b.mag is None
    assert a.gyr == pytest.approx((10 * DEG_TO_RAD, 0.0, 0.0)) and a.acc == pytest.approx((0.0, 0.0, GRAVITY))
    assert [e.kind for e in events] == ["info"] * 3
    _, events = parser.feed(b"I,1,2,3\nI,x,0,0,0,0,0,1\nI,-5,0,0,0,0,0,1\nM,1,nan,0,0\n", 0.0)
    assert [e.kind for e in events] == ["parse_error"] * 4


def test_ximu3_binary_example_frame_of_the_manual() -> None:
    frame = bytes.fromhex("C9 40420F0000000000" + "00000000" * 5 + "0000803F" + "0A")
    (s,), events = XImu3Parser().feed(frame, 0.0)
    assert events == [] and s.t == 1.0 and s.acc == (0.0, 0.0, GRAVITY) and s.gyr == (0.0, 0.0, 0.0)
    assert detect_format(frame) == "ximu3"


def test_ximu3_stuffing_round_trips_lf_and_esc_bytes() -> None:
    payload = bytes([0xC9, 0x0A, 0xDB, 0xDC, 0xDD, 0x0A, 0x0A, 0xDB, 0xDB, 0x00, 0x0D])
    stuffed = ximu3_stuff(payload)
    assert b"\n" not in stuffed and ximu3_unstuff(stuffed) == payload
    assert ximu3_unstuff(b"\xc9\xdb\x00") is None and ximu3_unstuff(b"\xc9\xdb") is None
    _, events = XImu3Parser().feed(b"\xdb\xdc\n\xdb\xdd\n", 0.0)  # no id: an escaped LF, a bare ESC
    assert [e.kind for e in events] == ["parse_error", "info"]
    # a frame whose float bytes contain 0x0A, 0xDB and 0x0D still decodes
    values = struct.unpack("<6f", struct.pack("<6I", 0x3F0A0ADB, 0x3FDBDB0A, 0x0D0D0A3F, 0, 0, 0x3F800000))
    s = MargSample(0, 0.0, tuple(v * DEG_TO_RAD for v in values[:3]), tuple(v * GRAVITY for v in values[3:]),
                   (0.0, 0.0, 0.0))  # type: ignore[arg-type]
    raw = encode_ximu3_binary(s, 0x0A0ADBDB0A)
    assert raw.count(b"\n") == 2
    (got,), events = XImu3Parser().feed(raw, 0.0)
    assert events == [] and got.t == 0x0A0ADBDB0A / 1e6
    assert close(got.gyr, s.gyr, 0.0, 1e-7) and close(got.acc, s.acc, 0.0, 1e-7)
    assert got.mag == (0.0, 0.0, 0.0)


def test_ximu3_binary_frames_of_wrong_length_unknown_id_and_mixed_ascii() -> None:
    sample = MargSample(0, 0.0, (0.0,) * 3, (0.0, 0.0, GRAVITY), (1.0, 2.0, 3.0))
    good = encode_ximu3_binary(sample, 2_000_000)
    stream = (b"\xc9\x00\x01\n" + ximu3_stuff(struct.pack("<BQ4f", 0xD1, 5, 1, 0, 0, 0)) + b"\n"
              + b"I,1000000,0,0,0,0,0,1\r\n" + good + b"M,3000000,7,8,9\n" + b"\xc9\xdb\x01\n")
    samples, events = XImu3Parser().feed(stream, 0.0)
    assert [s.t for s in samples] == [1.0, 2.0] and samples[1].mag == pytest.approx((1.0, 2.0, 3.0))
    assert [e.kind for e in events] == ["parse_error", "info", "parse_error"]


# ---------------------------------------------------------------- detection and factory


@pytest.mark.parametrize(("stream", "name"), [
    (b"boot\r\n" + EXAMPLE_0 + b"\r\n", "marg"),
    (b"#MARG/1 rate_hz=40\n", "marg"),
    (b"$MARR,0,1,2,3,4,5,6,7,8,9,10,11\n", "marg"),
    (b"Raw:1,2,3,4,5,6,7,8,9\r", "motioncal"),
    (b"Uni:1,2,3,4,5,6,7,8,9\n", "motioncal"),
    (b"Cal1:0,0,0,0,0,0,1,1,1,50\r\n", "motioncal"),
    (b"I,1000,1,2,3,4,5,6\n", "ximu3"),
    (b"M,1000,1,2,3\n", "ximu3"),
    (encode_ximu3_binary(MargSample(0, 0.0, (0.1,) * 3, (0.2,) * 3, (1.0,) * 3), 5), "ximu3"),
    (b"I,the board is ready\n", None),
    (b"$MARG,0,1", None),  # no complete line yet
    (b"hello\nworld\n", None),
])
def test_detect_format(stream: bytes, name: str | None) -> None:
    assert detect_format(stream) == name


def test_auto_parser_delegates_after_detection_and_loses_nothing() -> None:
    lines = b"Booting...\r\n" + b"".join(_seq_line(q) for q in range(5))
    parser = AutoParser()
    assert parser.format_name == "auto" and parser.parser is None
    samples, events = feed_chunks(parser, lines, list(range(0, len(lines), 7)))
    assert parser.format_name == "marg" and isinstance(parser.parser, MargParser)
    assert len(samples) == 5 and events[0] == ParseEvent("info", text="format detected: marg")
    assert [e.kind for e in events[1:] if e.kind in OUTCOMES] == ["info"]  # the banner


def test_auto_parser_gives_up_after_64_kb_and_keeps_trying() -> None:
    parser = AutoParser(sensor=4)
    junk = b"nothing to see here\n" * 3300
    _, events = feed_chunks(parser, junk, list(range(0, len(junk), 4096)))
    assert [e.kind for e in events] == ["parse_error"] and parser.parser is None
    samples, events = parser.feed(b"Raw:0,0,8192,0,0,0,100,0,0\r", 1.0)
    assert parser.format_name == "motioncal" and samples[0].sensor == 4
    assert events[0].text == "format detected: motioncal"


def test_make_parser_names_the_choices() -> None:
    marg = make_parser("marg", strict=True)
    assert isinstance(marg, MargParser) and marg.strict
    assert isinstance(make_parser("motioncal", sensor=1), MotionCalParser)
    assert isinstance(make_parser("ximu3"), XImu3Parser) and isinstance(make_parser("auto"), AutoParser)
    with pytest.raises(ValueError, match="auto, marg, motioncal, ximu3"):
        make_parser("csv")


def test_encoders_reject_what_the_format_cannot_carry() -> None:
    with pytest.raises(ValueError):
        encode_marg(MargSample(16, 0.0, (0.0,) * 3, (0.0,) * 3, None), 0, 0)
    with pytest.raises(ValueError):
        encode_motioncal(MargSample(0, 0.0, (0.0,) * 3, (0.0,) * 3, None))
    with pytest.raises(ValueError):
        encode_motioncal(MargSample(0, 0.0, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3), "csv")
    assert encode_motioncal(MargSample(0, 0.0, (0.0,) * 3, (0.0,) * 3, (0.0,) * 3)).endswith(b"\r")


def test_parsers_bench_runs_and_writes_what_it_prints(tmp_path, capsys) -> None:
    from agof_viz.bench import parsers

    cli = argparse.ArgumentParser()
    parsers.add_arguments(cli)
    out = tmp_path / "parsers.json"
    assert parsers.run(cli.parse_args(["--lines", "500", "--repeat", "1", "--json", str(out)])) == 0
    data = json.loads(out.read_text())
    assert set(data) == set(parsers.BENCH_FORMATS) and all(v > 0 for v in data.values())
    printed = capsys.readouterr().out
    assert all(name in printed for name in data) and "WARNING" not in printed
    assert parsers.__doc__ and len(parsers.__doc__.splitlines()[0]) < 110


def test_one_module_per_format_and_the_flat_names_kept():
    from agof_viz.sources import formats
    from agof_viz.sources.formats import marg, motioncal, ximu3, ximu3_ascii, ximu3_binary

    assert formats.MargParser is marg.MargParser and formats.encode_marg is marg.encode_marg
    assert formats.MotionCalParser is motioncal.MotionCalParser
    assert formats.XImu3Parser is ximu3.XImu3Parser
    assert formats.encode_ximu3_ascii is ximu3_ascii.encode_ximu3_ascii
    assert formats.encode_ximu3_binary is ximu3_binary.encode_ximu3_binary
    assert all(hasattr(formats, name) for name in formats.__all__)
    assert GRAVITY == 9.80665
