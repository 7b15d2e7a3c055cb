"""Reading a board over a serial port (or any pyserial URL) in a background thread that survives unplugging.

The thread opens the port, feeds whatever bytes arrive to the wire-format parser, and queues the samples.
When the port disappears it reports "disconnected", retries with a growing back-off and resumes when the
port comes back (a USB re-plug, a Bluetooth link that drops, a pseudo-terminal re-created behind a
stable symlink).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import serial
import serial.tools.list_ports

from agof_viz.sources.base import MargSample
from agof_viz.sources.clock import ClockSync
from agof_viz.sources.formats import make_parser
from agof_viz.sources.remap import SampleCalibration, SensorMapping
from agof_viz.sources.source import ThreadedSource

BACKOFF = (0.1, 0.2, 0.5, 1.0, 2.0)  # s between reconnection attempts
READ_TIMEOUT = 0.02  # s: how long one read waits, so closing is prompt


@dataclass(frozen=True)
class PortInfo:
    """A serial port as the GUI lists it."""

    device: str
    description: str
    hwid: str


def list_serial_ports() -> list[PortInfo]:
    """Ports the operating system knows. Pseudo-terminals and URLs are not listed: the GUI also takes
    free text (a path or a pyserial URL such as ``socket://127.0.0.1:5555``)."""
    return [PortInfo(p.device, p.description, p.hwid) for p in sorted(serial.tools.list_ports.comports())]


class SerialSource(ThreadedSource):
    """A board on a serial port or pyserial URL (``socket://``, ``loop://``, ``rfc2217://``, …).

    ``time_base="host"`` maps the board's device clock onto the host clock with a running linear fit
    (for two boards on two ports, so both sensors share one time base); ``"device"`` keeps device time,
    which is exact between samples of one board."""

    def __init__(self, url: str, format: str = "auto", baud: int = 115200, *,
                 sensor: int = 0, strict: bool = False, time_base: str = "device",
                 mappings: dict[int, SensorMapping] | None = None,
                 calibrations: dict[str, SampleCalibration] | None = None) -> None:
        super().__init__(url, mappings, live=True, calibrations=calibrations)
        if time_base not in ("device", "host"):
            raise ValueError("time_base must be 'device' or 'host'")
        self.baud = int(baud)
        self.format = format
        self._parser = make_parser(format, sensor=sensor, strict=strict)
        self._tracker.format = format
        self._time_base = time_base
        self._clocks: dict[int, ClockSync] = {}
        self._port: serial.SerialBase | None = None

    def _open(self) -> serial.SerialBase:
        return serial.serial_for_url(self.url, baudrate=self.baud, timeout=READ_TIMEOUT)

    def _produce(self) -> None:
        attempt = 0
        while not self._stop.is_set():
            try:
                port = self._open()
            except (serial.SerialException, OSError, ValueError) as exc:
                self._tracker.error(f"cannot open {self.url}: {exc}", "disconnected")
                self._stop.wait(BACKOFF[min(attempt, len(BACKOFF) - 1)])
                attempt += 1
                continue
            attempt = 0
            self._port = port
            self._tracker.set_state("connected")
            try:
                self._read_until_error(port)
            finally:
                self._port = None
                try:
                    port.close()
                except Exception:
                    pass
            if not self._stop.is_set():
                self._tracker.set_state("disconnected")
                self._stop.wait(BACKOFF[0])

    def _read_until_error(self, port: serial.SerialBase) -> None:
        while not self._stop.is_set():
            try:
                waiting = port.in_waiting
                data = port.read(waiting if waiting > 0 else 1)
            except (serial.SerialException, OSError, TypeError) as exc:
                # TypeError: pyserial on a vanished fd; all mean the port is gone
                self._tracker.error(f"disconnected: {exc}")
                return
            if not data:
                continue
            t_host = time.monotonic()
            samples, events = self._parser.feed(data, t_host)
            self._tracker.events(events)
            if self._parser.format_name != "auto":
                self._tracker.format = self._parser.format_name
            if samples and self._time_base == "host" and self._parser.format_name in ("marg", "ximu3"):
                samples = [self._to_host_time(s, t_host) for s in samples]
            self._emit(samples, t_host)

    def _to_host_time(self, s: MargSample, t_host: float) -> MargSample:
        clock = self._clocks.get(s.sensor)
        if clock is None:
            clock = self._clocks[s.sensor] = ClockSync()
        clock.add(s.t, t_host)
        return MargSample(s.sensor, clock.to_host(s.t), s.gyr, s.acc, s.mag, s.truth)

    def write(self, data: bytes) -> None:
        """Send a command to the board (e.g. ``b"?\\n"`` asks a $MARG board for its header)."""
        port = self._port
        if port is None:
            raise ConnectionError(f"{self.url} is not connected")
        port.write(data)
