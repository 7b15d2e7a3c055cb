"""Where samples come from: serial boards, recordings, the simulator — all behind :func:`open_source`.

Every source yields :class:`MargSample` in canonical units (rad/s, m/s², µT, s) from a background
thread, and has ``.stats`` (a :class:`SourceStats` snapshot for the GUI), ``.read(timeout)`` and
``.close()``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import TYPE_CHECKING
from urllib.parse import parse_qsl, urlsplit

from agof_viz.recordings.raw import CsvRecordingWriter, Recording, is_recording_path, read_recording
from agof_viz.sources.base import MargSample, ParseEvent
from agof_viz.sources.paced import PacedSource, ReplaySource
from agof_viz.sources.remap import AxisRemap, SampleCalibration, SensorMapping
from agof_viz.sources.serial_source import SerialSource, list_serial_ports
from agof_viz.sources.source import SensorStats, SourceStats, ThreadedSource

if TYPE_CHECKING:
    from agof_viz.sources.simulator import Disturbances, Simulator

__all__ = [
    "AxisRemap", "CsvRecordingWriter", "MargSample", "MultiSource", "ParseEvent", "Recording",
    "ReplaySource", "SensorMapping", "SensorStats", "SerialSource", "SimulatorSource", "SourceStats",
    "ThreadedSource", "is_simulator_url", "list_serial_ports", "open_source", "read_recording",
    "simulator_from_url", "simulator_source",
]


def is_simulator_url(url: str) -> bool:
    """``sim`` or a ``sim://…`` URL: the built-in simulator (what :func:`open_source` opens as one)."""
    text = url.strip()
    return text == "sim" or text.startswith("sim://")


def _query_value(text: str) -> object:
    low = text.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def simulator_from_url(url: str, **defaults: object) -> tuple[Simulator, float]:
    """The simulator a ``sim://arm?seed=3&rate=100`` URL names (any ``SimConfig`` field as a query option,
    over ``defaults``), and the query's playback ``speed`` (default 1)."""
    from agof_viz.sources.simulator import Simulator

    parts = urlsplit(url if "://" in url else "sim://arm")
    options: dict[str, object] = dict(defaults)
    options.update({k: _query_value(v) for k, v in parse_qsl(parts.query)})
    speed = float(options.pop("speed", 1.0))  # type: ignore[arg-type]
    try:
        return Simulator(**options), speed
    except TypeError as exc:
        raise ValueError(f"{url}: {exc}") from exc


def simulator_source(url: str = "sim://arm", *, speed: float | None = None,
                     mappings: dict[int, SensorMapping] | None = None,
                     calibrations: dict[str, SampleCalibration] | None = None) -> SimulatorSource:
    """The simulated two-sensor arm, e.g. ``sim://arm?seed=3&rate=100`` (any ``SimConfig`` field as a
    query option; ``speed=0`` runs as fast as the consumer takes samples)."""
    sim, query_speed = simulator_from_url(url)
    play_speed = query_speed if speed is None else float(speed)
    names = dict(enumerate(sim.SENSOR_NAMES))
    maps = {sid: SensorMapping(name=name) for sid, name in names.items()}
    for sid, m in (mappings or {}).items():
        maps[sid] = m if m.name else replace(m, name=names.get(sid))
    return SimulatorSource(url, sim, speed=play_speed, mappings=maps, calibrations=calibrations)


class SimulatorSource(PacedSource):
    """The simulated arm as a source, whose disturbances can be switched while it runs (see
    :meth:`agof_viz.sources.simulator.Simulator.set_disturbances`, which says how soon a change shows);
    other sources have no such controls."""

    def __init__(self, url: str, simulator: Simulator, *, speed: float,
                 mappings: dict[int, SensorMapping] | None = None,
                 calibrations: dict[str, SampleCalibration] | None = None) -> None:
        super().__init__(url, simulator.stream, speed=speed, mappings=mappings, calibrations=calibrations)
        self.simulator = simulator
        self._tracker.format = "simulator"

    def set_disturbances(self, **changes: object) -> Disturbances:
        return self.simulator.set_disturbances(**changes)

    @property
    def disturbances(self) -> Disturbances:
        return self.simulator.disturbances


class MultiSource(ThreadedSource):
    """Several boards as one source (e.g. one board per arm segment on two ports). Each board keeps its
    device clock mapped onto host time, so samples of both share one time base."""

    def __init__(self, sources: Sequence[ThreadedSource]) -> None:
        super().__init__(" + ".join(s.url for s in sources), live=True)
        self.sources = list(sources)

    def _produce(self) -> None:
        for s in self.sources:
            s.start()
        self._tracker.set_state("connected")
        while not self._stop.is_set():
            got = False
            for s in self.sources:
                batch = s.read(timeout=0.0)
                if batch:
                    got = True
                    self._emit(batch)
            if not got:
                if all(s.stats.state in ("finished", "closed") for s in self.sources):
                    return
                self._stop.wait(0.002)

    @property
    def stats(self) -> SourceStats:
        parts = [s.stats for s in self.sources]
        sensors: dict[int, SensorStats] = {}
        for p in parts:
            sensors.update(p.sensors)
        states = {p.state for p in parts}
        state = next((st for st in ("disconnected", "connecting", "connected", "finished", "closed")
                      if st in states), "closed")
        errors = [p.last_error for p in parts if p.last_error]
        return SourceStats(self.url, state, "+".join(p.format for p in parts), sensors,  # type: ignore[arg-type]
                           sum(p.parse_errors for p in parts), sum(p.checksum_errors for p in parts),
                           sum(p.ignored_lines for p in parts), sum(p.no_checksum for p in parts),
                           sum(p.overflow for p in parts) + self._tracker.snapshot().overflow,
                           sum(p.reconnects for p in parts), errors[-1] if errors else "",
                           tuple((s.url, p.state) for s, p in zip(self.sources, parts, strict=True)))

    def close(self) -> None:
        for s in self.sources:
            s.close()
        super().close()


def open_source(url: str | Sequence[str], format: str = "auto", baud: int = 115200, *,
                speed: float | None = None, loop: bool = False, strict: bool = False,
                mappings: dict[int, SensorMapping] | None = None,
                calibrations: dict[str, SampleCalibration] | None = None) -> ThreadedSource:
    """Open any source by name and start reading it in the background.

    - ``sim://arm?seed=3&rate=100`` (or ``sim``): the simulated arm;
    - a path ending in ``.csv``, ``.mat``, ``.hdf5``: a recording replayed at ``speed`` (default 1 =
      real time, 0 = flat out), looping when ``loop``;
    - anything else: a serial port name (``/dev/ttyUSB0``, ``COM3``) or a pyserial URL (``socket://``,
      ``loop://``, ``rfc2217://``), read in wire ``format`` ("auto", "marg", "motioncal", "ximu3");
    - a list of ports: several boards, their clocks mapped onto host time (sensor ids of single-sensor
      formats follow the list order).

    ``mappings`` sets names, axis remaps and calibrations per sensor id; ``calibrations`` are saved
    sensor calibrations found by sensor name (``agof_viz.calibration.load_calibrations(folder)``), applied
    after the remap.
    """
    if not isinstance(url, str):
        urls = list(url)
        if len(urls) == 1:
            return open_source(urls[0], format, baud, speed=speed, loop=loop, strict=strict,
                               mappings=mappings, calibrations=calibrations)
        children: list[ThreadedSource] = [
            SerialSource(u, format, baud, sensor=i, strict=strict, time_base="host", mappings=mappings,
                         calibrations=calibrations)
            for i, u in enumerate(urls)
        ]
        return MultiSource(children).start()
    text = url.strip()
    if not text:
        raise ValueError("no source given: a port, a pyserial URL, a recording path or sim://arm")
    if is_simulator_url(text):
        return simulator_source(text, speed=speed, mappings=mappings, calibrations=calibrations).start()
    if is_recording_path(text):
        return ReplaySource(text, speed=1.0 if speed is None else speed, loop=loop, mappings=mappings,
                            calibrations=calibrations).start()
    return SerialSource(text, format, baud, strict=strict, mappings=mappings,
                        calibrations=calibrations).start()
