"""A virtual board: serves the simulator or a recording in a wire format on a pseudo-terminal or TCP port.

    python -m agof_viz.sources.virtual_board                      # simulator, $MARG, on a new pty
    python -m agof_viz.sources.virtual_board --format motioncal --link /tmp/ttyV0
    python -m agof_viz.sources.virtual_board --source rec.csv --tcp 5555   # socket://127.0.0.1:5555
    python -m agof_viz.sources.virtual_board --sensor 1 --link /tmp/ttyV1  # the forearm's board alone

so the whole serial path (port, framing, parser, reconnects) can be tested without hardware. Like a
real board it never waits for a reader: bytes that do not fit into the port's buffer are lost.
``--sensor N`` serves one sensor (0 upper arm, 1 forearm), as one board of a two-board rig: two virtual
boards and ``launch.py --port A --port B`` try the two-board path. Ctrl-C or SIGTERM stops it: the
``--link`` goes, and one line says so.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import random
import signal
import socket
import sys
import threading
import time
import tty
from collections.abc import Iterable, Iterator
from types import FrameType

from agof_viz.sources.base import MargSample
from agof_viz.sources.formats import (
    encode_marg,
    encode_motioncal,
    encode_ximu3_ascii,
    encode_ximu3_binary,
    marg_header,
)

FORMATS = ("marg", "marr", "marg-nocs", "motioncal", "motioncal-float", "motioncal-uni", "ximu3",
           "ximu3-binary")
HEADER_EVERY = 5.0  # s between repeated $MARG header lines


class BoardEncoder:
    """Turns samples into the bytes a board of the given format would print (with its own sequence
    numbers, µs clock and, for $MARG, header lines at start and every few seconds)."""

    def __init__(self, format: str = "marg", names: dict[int, str] | None = None, rate_hz: float = 100.0,
                 sensor: int | None = None) -> None:
        if format not in FORMATS:
            raise ValueError(f"format must be one of {FORMATS}, not {format!r}")
        self.format = format
        names = names or {0: "upper_arm", 1: "forearm"}
        self.only = sensor is not None
        """Serve ``sensor`` alone, in every format (one board of a two-board rig)."""
        self.names = {sensor: names.get(sensor, f"sensor{sensor}")} if sensor is not None else names
        self.rate_hz = rate_hz
        self.sensor = sensor  # single-sensor formats serve only this one (default: the first seen)
        self._seq: dict[int, int] = {}
        self._last_header: float | None = None

    def header(self) -> bytes:
        if not self.format.startswith("mar"):
            return b""
        scales = {sid: (14.375, 1024.0, 13.0) for sid in self.names} if self.format == "marr" else None
        return marg_header(self.rate_hz, self.names, scales)

    def encode(self, s: MargSample) -> bytes:
        out = b""
        if self.only and s.sensor != self.sensor:
            return out
        t_us = round(s.t * 1e6)
        if self.format.startswith("mar"):
            if self._last_header is None or s.t - self._last_header >= HEADER_EVERY:
                self._last_header = s.t
                out += self.header()
            seq = self._seq.get(s.sensor, -1) + 1
            self._seq[s.sensor] = seq
            return out + encode_marg(s, seq, t_us, checksum=self.format != "marg-nocs",
                                     raw=self.format == "marr")
        if self.sensor is None:
            self.sensor = s.sensor
        if s.sensor != self.sensor:
            return b""  # one sensor per port, as these boards have
        if self.format.startswith("motioncal"):
            variants = {"motioncal": "raw", "motioncal-float": "raw-float", "motioncal-uni": "uni"}
            return encode_motioncal(s, variants[self.format])
        if self.format == "ximu3":
            return encode_ximu3_ascii(s, t_us)
        return encode_ximu3_binary(s, t_us)


def corrupt_line(data: bytes, rng: random.Random) -> bytes:
    """Change one byte of the last record's payload so that it can no longer pass (checksum or parse);
    header lines before it stay intact."""
    cut = data.rstrip(b"\r\n").rfind(b"\n") + 1
    head, line = data[:cut], data[cut:]
    body_end = line.rfind(b"*")
    if body_end <= 1:
        body_end = len(line.rstrip(b"\r\n"))
    pos = rng.randrange(1, max(2, body_end))
    old = line[pos]
    new = old ^ 0x01 if chr(old ^ 0x01).isprintable() else ord("#")
    return head + line[:pos] + bytes([new]) + line[pos + 1:]


def paced(samples: Iterable[MargSample], speed: float) -> Iterator[MargSample]:
    """Yield samples at their own time stamps (``speed`` × real time; 0 = flat out)."""
    t0_host = time.monotonic()
    t0: float | None = None
    for s in samples:
        if speed > 0:
            if t0 is None:
                t0 = s.t
            delay = t0_host + (s.t - t0) / speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        yield s


class PtyPort:
    """The device end of a pseudo-terminal; readers open :attr:`path` (or :attr:`link`) with pyserial."""

    def __init__(self, link: str | None = None) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.link = link
        if link:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(link)
            os.symlink(self.path, link)
        self.lost_bytes = 0

    def write(self, data: bytes) -> None:
        try:
            n = os.write(self.master, data)
        except BlockingIOError:
            n = 0
        except OSError:  # no reader has the port open: a real UART drops the bytes too
            n = 0
        self.lost_bytes += len(data) - n

    def close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        if self.link:
            with contextlib.suppress(FileNotFoundError):
                if os.path.islink(self.link) and os.readlink(self.link) == self.path:
                    os.unlink(self.link)


class TcpPort:
    """A TCP server on loopback that streams to whichever client is connected (``socket://`` readers)."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self.server = socket.create_server((host, port))
        self.server.setblocking(False)
        self.client: socket.socket | None = None
        self.path = f"socket://{host}:{self.server.getsockname()[1]}"
        self.lost_bytes = 0

    def write(self, data: bytes) -> None:
        if self.client is None:
            try:
                self.client, _ = self.server.accept()
                self.client.setblocking(False)
            except BlockingIOError:
                self.lost_bytes += len(data)
                return
        try:
            n = self.client.send(data)
        except BlockingIOError:
            n = 0
        except OSError:
            self.client.close()
            self.client = None
            n = 0
        self.lost_bytes += len(data) - n

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        self.server.close()


def _samples(source: str, seed: int, rate: float) -> Iterable[MargSample]:
    from agof_viz.sources import is_simulator_url, simulator_from_url

    if is_simulator_url(source):
        return simulator_from_url(source, seed=seed, rate=rate)[0].stream()
    from agof_viz.recordings.raw import read_recording

    return read_recording(source).samples


def _stop(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)  # SIGTERM stops as cleanly as Ctrl-C


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agof_viz.sources.virtual_board", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--source", default="sim://arm", help="sim://arm[?options] or a recording path")
    parser.add_argument("--format", default="marg", choices=FORMATS, help="wire format (default marg)")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal (default)")
    where.add_argument("--tcp", type=int, metavar="PORT", help="serve on 127.0.0.1:PORT (0 = any free port)")
    parser.add_argument("--link", help="also make a stable symlink to the pty at this path")
    parser.add_argument("--rate", type=float, default=100.0, help="simulator rate in Hz (default 100)")
    parser.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")
    parser.add_argument("--speed", type=float, default=1.0, help="playback speed (default 1 = real time)")
    parser.add_argument("--seconds", type=float, default=0.0, help="stop after this many seconds (0 = never)")
    parser.add_argument("--corrupt", type=float, default=0.0, help="share of records to corrupt (0-1)")
    parser.add_argument("--sensor", type=int, choices=(0, 1), default=None,
                        help="serve this sensor alone (0 upper arm, 1 forearm), as one board of two; "
                             "default: every sensor in $MARG, the first in the one-sensor formats")
    args = parser.parse_args(argv)

    main_thread = threading.current_thread() is threading.main_thread()  # signals only go there
    signals = (signal.SIGTERM, signal.SIGINT) if main_thread else ()
    previous = {sig: signal.signal(sig, _stop) for sig in signals}  # before the link exists
    port: PtyPort | TcpPort | None = None
    why = "the source ended"
    try:
        port = TcpPort(args.tcp) if args.tcp is not None else PtyPort(args.link)
        encoder = BoardEncoder(args.format, rate_hz=args.rate, sensor=args.sensor)
        which = "" if args.sensor is None else f", sensor {args.sensor} ({encoder.names[args.sensor]}) only"
        print(f"virtual board ({args.format}{which}) serving {args.source} on {port.path}"
              + (f" (link {args.link})" if args.link else ""), flush=True)
        rng = random.Random(args.seed)
        start = time.monotonic()
        for s in paced(_samples(args.source, args.seed, args.rate), args.speed):
            data = encoder.encode(s)
            if args.corrupt > 0 and data and rng.random() < args.corrupt:
                data = corrupt_line(data, rng)
            port.write(data)
            if args.seconds and time.monotonic() - start >= args.seconds:
                why = f"after {args.seconds:g} s"
                break
    except KeyboardInterrupt as exc:
        why = str(exc) or "SIGINT"
    finally:
        if port is not None:
            port.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    link = f"; removed link {args.link}" if args.link and not os.path.lexists(args.link) else ""
    lost = f"; {port.lost_bytes} bytes found no reader" if port is not None else ""
    print(f"virtual board stopped ({why}){link}{lost}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

