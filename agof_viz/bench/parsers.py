"""Throughput of the wire-format parsers, in lines per second, on generated data for each format.

Each format's stream is encoded once by the matching encoder (two sensors for ``$MARG``/``$MARR``; x-IMU3
with a magnetometer message every other sample, as its 20 Hz vs 50 Hz default rates suggest), cut into
serial-read-sized chunks, and fed to a fresh parser; a "line" is one record line or binary frame. Each
figure is the best of ``--repeat`` runs (the machines are shared and noisy: compare figures from the same
run only). The target for ``$MARG`` is at least 100 000 lines/s, far above any serial link's rate, so that
parsing never limits a live session or a file replay."""

from __future__ import annotations

import argparse
import json
import math
import random
import time
from collections.abc import Callable

from agof_viz.sources.base import MargSample
from agof_viz.sources.formats import (
    MargParser,
    MotionCalParser,
    Parser,
    XImu3Parser,
    encode_marg,
    encode_motioncal,
    encode_ximu3_ascii,
    encode_ximu3_binary,
    marg_header,
)

BENCH_FORMATS = ("marg", "marr", "motioncal-raw", "motioncal-uni", "ximu3-ascii", "ximu3-binary")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--lines", type=int, default=200_000, help="lines per format (default 200000)")
    parser.add_argument("--repeat", type=int, default=5, help="runs per figure, best kept (default 5)")
    parser.add_argument("--chunk", type=int, default=4096, help="bytes per feed call (default 4096)")
    parser.add_argument("--json", metavar="FILE", help="write {format: lines_per_s} to FILE")


def _motion(i: int, sensor: int, rng: random.Random) -> MargSample:
    """A plausible moving-arm reading: slow sinusoids plus noise, in canonical units."""
    w = 0.01 * i
    gyr = (1.5 * math.sin(w) + rng.gauss(0, 0.02), 0.8 * math.cos(0.7 * w), -0.4 * math.sin(1.3 * w))
    acc = (2.0 * math.sin(0.5 * w), rng.gauss(0, 0.05), 9.80665 + 1.5 * math.cos(w))
    mag = (22.0 * math.cos(0.2 * w), 5.0 + rng.gauss(0, 0.3), -41.0 + 3.0 * math.sin(0.3 * w))
    return MargSample(sensor, i * 0.025, gyr, acc, mag)


def generate(fmt: str, lines: int, seed: int = 0) -> tuple[bytes, int]:
    """Byte stream of about ``lines`` lines of format ``fmt``, and its exact count of lines/frames."""
    rng = random.Random(seed)
    out: list[bytes] = []
    if fmt in ("marg", "marr"):
        raw = fmt == "marr"
        if raw:
            out.append(marg_header(40.0, {0: "upperarm", 1: "forearm"},
                                   {0: (14.375, 1024.0, 13.0), 1: (14.375, 1024.0, 13.0)}))
        for i in range(lines - (3 + 2 if raw else 0)):
            out.append(encode_marg(_motion(i // 2, i % 2, rng), i // 2, (i // 2) * 25_000, raw=raw))
        return b"".join(out), lines
    if fmt.startswith("motioncal-"):
        variant = fmt.removeprefix("motioncal-")
        out = [encode_motioncal(_motion(i, 0, rng), variant) for i in range(lines)]
        return b"".join(out), lines
    encode = encode_ximu3_ascii if fmt == "ximu3-ascii" else encode_ximu3_binary
    count = 0
    i = 0
    while count < lines:
        s = _motion(i, 0, rng)
        if i % 2 or count + 2 > lines:
            s = MargSample(s.sensor, s.t, s.gyr, s.acc, None)
        out.append(encode(s, 1_000_000 + i * 20_000))
        count += 1 if s.mag is None else 2
        i += 1
    return b"".join(out), count


def _make(fmt: str) -> Callable[[], Parser]:
    if fmt in ("marg", "marr"):
        return MargParser
    if fmt.startswith("motioncal"):
        return MotionCalParser
    return XImu3Parser


def measure(lines: int, repeat: int, chunk: int) -> dict[str, tuple[float, int, int]]:
    """Per format: (lines/s, samples, error events) of the best of ``repeat`` runs."""
    out: dict[str, tuple[float, int, int]] = {}
    for fmt in BENCH_FORMATS:
        data, n_lines = generate(fmt, lines)
        chunks = [data[i:i + chunk] for i in range(0, len(data), chunk)]
        make = _make(fmt)
        best = math.inf
        n_samples = n_errors = 0
        for _ in range(max(1, repeat)):
            parser = make()
            n_samples = n_errors = 0
            start = time.perf_counter()
            for i, c in enumerate(chunks):
                samples, events = parser.feed(c, i * 0.01)
                n_samples += len(samples)
                n_errors += sum(e.kind in ("parse_error", "checksum_error") for e in events)
            best = min(best, time.perf_counter() - start)
        out[fmt] = (n_lines / best, n_samples, n_errors)
    return out


def run(args: argparse.Namespace) -> int:
    res = measure(args.lines, args.repeat, args.chunk)
    print(f"Parser throughput, {args.lines} lines per format, {args.chunk}-byte chunks "
          f"(best of {args.repeat})")
    for fmt, (rate, n_samples, n_errors) in res.items():
        note = f"  WARNING: {n_errors} error events" if n_errors else ""
        print(f"  {fmt:14s} {rate:10.0f} lines/s  ({n_samples} samples){note}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({fmt: rate for fmt, (rate, _, _) in res.items()}, fh, indent=2)
    return 0
