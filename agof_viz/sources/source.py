"""The machinery every source shares: a producer thread, a bounded sample queue, and statistics.

A source is an iterable of :class:`MargSample` with ``.stats`` and ``.close()``. Its producer runs in a
background thread, so iterating never blocks on a port and a slow consumer never blocks the port: a live
source drops the oldest samples when its queue is full (and counts them), a file or simulator source
waits instead (nothing is lost).
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Literal

from agof_viz.core import sensor_name
from agof_viz.sources.base import MargSample, ParseEvent
from agof_viz.sources.remap import SampleCalibration, SensorMapping

SourceState = Literal["connecting", "connected", "disconnected", "finished", "closed"]
RATE_WINDOW = 2.0  # s of arrivals over which the received rate is measured


@dataclass(frozen=True)
class SensorStats:
    """What the GUI shows for one sensor."""

    sensor: int
    name: str
    received: int = 0
    rate_hz: float = 0.0
    dropped: int = 0
    """Samples missing according to the sequence numbers (lost on the wire or at the board)."""
    checksum_errors: int = 0
    parse_errors: int = 0
    last_error: str = ""


@dataclass(frozen=True)
class SourceStats:
    """A snapshot of a source's health."""

    url: str
    state: SourceState
    format: str
    sensors: dict[int, SensorStats] = field(default_factory=dict)
    parse_errors: int = 0
    """Lines or frames lost that could not be attributed to a sensor."""
    checksum_errors: int = 0
    ignored_lines: int = 0
    no_checksum: int = 0
    overflow: int = 0
    """Samples dropped because the consumer fell behind (live sources only)."""
    reconnects: int = 0
    last_error: str = ""
    boards: tuple[tuple[str, SourceState], ...] = ()
    """With several boards (``--port A --port B``): each board's URL and its own state, in ``--port``'s order
    (``state`` above is the worst of them)."""

    @property
    def received(self) -> int:
        return sum(s.received for s in self.sensors.values())

    @property
    def dropped(self) -> int:
        return sum(s.dropped for s in self.sensors.values())

    @property
    def total_parse_errors(self) -> int:
        return self.parse_errors + sum(s.parse_errors for s in self.sensors.values())

    @property
    def total_checksum_errors(self) -> int:
        return self.checksum_errors + sum(s.checksum_errors for s in self.sensors.values())


class _SensorCounters:
    __slots__ = ("arrivals", "checksum_errors", "dropped", "last_error", "name", "parse_errors", "received")

    def __init__(self, name: str) -> None:
        self.name = name
        self.received = 0
        self.dropped = 0
        self.checksum_errors = 0
        self.parse_errors = 0
        self.last_error = ""
        self.arrivals: collections.deque[float] = collections.deque()


class StatsTracker:
    """Counts samples and parser events per sensor (thread-safe); :meth:`snapshot` for the GUI."""

    def __init__(self, url: str, mappings: dict[int, SensorMapping] | None = None) -> None:
        self._lock = threading.Lock()
        self._url = url
        self._mappings = mappings or {}
        self._sensors: dict[int, _SensorCounters] = {}
        self.state: SourceState = "connecting"
        self.format = "auto"
        self._parse_errors = 0
        self._checksum_errors = 0
        self._ignored = 0
        self._no_checksum = 0
        self._overflow = 0
        self._reconnects = 0
        self._last_error = ""

    def _sensor(self, sid: int) -> _SensorCounters:
        c = self._sensors.get(sid)
        if c is None:
            mapped = self._mappings.get(sid)
            name = mapped.name if mapped is not None and mapped.name else sensor_name(sid)
            c = self._sensors[sid] = _SensorCounters(name)
        return c

    def samples(self, batch: list[MargSample], t_host: float) -> None:
        with self._lock:
            for s in batch:
                c = self._sensor(s.sensor)
                c.received += 1
                c.arrivals.append(t_host)
            for c in self._sensors.values():
                while c.arrivals and t_host - c.arrivals[0] > RATE_WINDOW:
                    c.arrivals.popleft()

    def events(self, events: list[ParseEvent]) -> None:
        if not events:
            return
        with self._lock:
            for e in events:
                c = self._sensor(e.sensor) if e.sensor is not None else None
                if e.kind == "parse_error":
                    if c is None:
                        self._parse_errors += e.count
                    else:
                        c.parse_errors += e.count
                        c.last_error = e.text
                    self._last_error = e.text
                elif e.kind == "checksum_error":
                    if c is None:
                        self._checksum_errors += e.count
                    else:
                        c.checksum_errors += e.count
                        c.last_error = e.text or "checksum mismatch"
                    self._last_error = e.text or "checksum mismatch"
                elif e.kind == "dropped" and c is not None:
                    c.dropped += e.count
                elif e.kind == "no_checksum":
                    self._no_checksum += e.count
                elif e.kind == "info" and e.text.startswith("format detected: "):
                    self.format = e.text.removeprefix("format detected: ")
                elif e.kind == "info":
                    self._ignored += e.count
                elif e.kind == "metadata" and c is not None:
                    name = dict(e.fields).get("name")
                    mapped = self._mappings.get(e.sensor)  # type: ignore[arg-type]
                    if name and not (mapped is not None and mapped.name):
                        c.name = name

    def name_of(self, sid: int) -> str:
        with self._lock:
            return self._sensor(sid).name

    def error(self, text: str, state: SourceState | None = None) -> None:
        with self._lock:
            self._last_error = text
            if state is not None:
                self.state = state

    def set_state(self, state: SourceState) -> None:
        with self._lock:
            if state == "connected" and self.state == "disconnected":
                self._reconnects += 1
            self.state = state

    def overflow(self, n: int) -> None:
        with self._lock:
            self._overflow += n

    def snapshot(self) -> SourceStats:
        with self._lock:
            sensors = {}
            for sid, c in sorted(self._sensors.items()):
                span = c.arrivals[-1] - c.arrivals[0] if len(c.arrivals) > 1 else 0.0
                rate = (len(c.arrivals) - 1) / span if span > 0 else 0.0
                sensors[sid] = SensorStats(sid, c.name, c.received, rate, c.dropped, c.checksum_errors,
                                           c.parse_errors, c.last_error)
            return SourceStats(self._url, self.state, self.format, sensors, self._parse_errors,
                               self._checksum_errors, self._ignored, self._no_checksum, self._overflow,
                               self._reconnects, self._last_error)


class SampleQueue:
    """A bounded FIFO between the producer thread and the consumer."""

    def __init__(self, maxlen: int, drop_oldest: bool) -> None:
        self._items: collections.deque[MargSample] = collections.deque()
        self._maxlen = maxlen
        self._drop_oldest = drop_oldest
        self._cond = threading.Condition()
        self.closed = False

    def put(self, batch: list[MargSample], stop: threading.Event) -> int:
        """Append; returns how many old samples were dropped (live) — file sources wait instead."""
        dropped = 0
        with self._cond:
            if not self._drop_oldest:
                while len(self._items) + len(batch) > self._maxlen and not stop.is_set() and self._items:
                    self._cond.wait(0.05)
            self._items.extend(batch)
            while self._drop_oldest and len(self._items) > self._maxlen:
                self._items.popleft()
                dropped += 1
            self._cond.notify_all()
        return dropped

    def get_all(self, timeout: float | None) -> list[MargSample]:
        """Everything queued, waiting up to ``timeout`` s for the first sample (None: until closed)."""
        with self._cond:
            if not self._items and not self.closed:
                self._cond.wait(timeout)
            out = list(self._items)
            self._items.clear()
            self._cond.notify_all()
            return out

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


class ThreadedSource:
    """Base of every source: subclasses implement :meth:`_produce`, which runs in the background thread
    and hands samples to :meth:`_emit` until :attr:`_stop` is set or the data ends."""

    def __init__(self, url: str, mappings: dict[int, SensorMapping] | None = None, *,
                 live: bool, maxlen: int = 200_000,
                 calibrations: dict[str, SampleCalibration] | None = None) -> None:
        self.url = url
        self._mappings = mappings or {}
        self._calibrations = calibrations or {}
        self._tracker = StatsTracker(url, self._mappings)
        self._queue = SampleQueue(maxlen, drop_oldest=live)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"source {url}", daemon=True)
        self._started = False

    def start(self) -> ThreadedSource:
        if not self._started:
            self._started = True
            self._thread.start()
        return self

    def _run(self) -> None:
        try:
            self._produce()
            if not self._stop.is_set():
                self._tracker.set_state("finished")
        except Exception as exc:  # the producer must never die silently
            self._tracker.error(f"{type(exc).__name__}: {exc}", "finished")
        finally:
            self._queue.close()

    def _produce(self) -> None:
        raise NotImplementedError

    def _emit(self, batch: list[MargSample], t_host: float | None = None) -> None:
        if not batch:
            return
        if self._mappings or self._calibrations:
            batch = [self._map(s) for s in batch]
        self._tracker.samples(batch, time.monotonic() if t_host is None else t_host)
        dropped = self._queue.put(batch, self._stop)
        if dropped:
            self._tracker.overflow(dropped)

    def _map(self, s: MargSample) -> MargSample:
        m = self._mappings.get(s.sensor)
        if m is not None:
            s = m.apply(s)
        if self._calibrations and (m is None or m.calibration is None):
            cal = self._calibrations.get(self._tracker.name_of(s.sensor))
            if cal is not None:  # saved calibrations are found by the sensor's name
                s = cal.apply(s)
        return s

    def set_calibrations(self, calibrations: dict[str, SampleCalibration]) -> None:
        """Calibrations to apply from now on, by sensor name (e.g. ``load_calibrations(folder)``)."""
        self._calibrations = dict(calibrations)

    @property
    def stats(self) -> SourceStats:
        """Health of the source now (thread-safe snapshot)."""
        return self._tracker.snapshot()

    def read(self, timeout: float | None = 0.1) -> list[MargSample]:
        """Samples that arrived since the last call (waits up to ``timeout`` s for the first one)."""
        self.start()
        return self._queue.get_all(timeout)

    def __iter__(self) -> Iterator[MargSample]:
        self.start()
        while True:
            batch = self._queue.get_all(0.2)
            yield from batch
            if not batch and self._queue.closed:
                return

    def close(self) -> None:
        """Stop the producer and release the port or file; iteration ends."""
        self._stop.set()
        self._queue.close()
        if self._started and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self._tracker.set_state("closed")

    def __enter__(self) -> ThreadedSource:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
