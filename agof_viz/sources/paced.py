"""Sources that play samples from a file or the simulator at real speed, scaled speed, or flat out."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator

from agof_viz.recordings.raw import Recording, read_recording
from agof_viz.sources.base import MargSample, ParseEvent
from agof_viz.sources.remap import SampleCalibration, SensorMapping
from agof_viz.sources.source import ThreadedSource

BATCH_MAX = 500  # samples handed over at once when running flat out


class PacedSource(ThreadedSource):
    """Plays an iterable of time-ordered samples. ``speed`` 1 is real time, 2 twice as fast, 0 as fast as
    the consumer takes them (nothing is ever dropped: the producer waits for a slow consumer)."""

    def __init__(self, url: str, samples: Callable[[], Iterable[MargSample]], *, speed: float = 1.0,
                 mappings: dict[int, SensorMapping] | None = None,
                 calibrations: dict[str, SampleCalibration] | None = None) -> None:
        super().__init__(url, mappings, live=False, maxlen=20_000, calibrations=calibrations)
        if not speed >= 0:
            raise ValueError(f"speed must be ≥ 0 (0 = as fast as possible), got {speed}")
        self.speed = float(speed)
        self._samples = samples

    def _produce(self) -> None:
        self._tracker.set_state("connected")
        it: Iterator[MargSample] = iter(self._samples())
        batch: list[MargSample] = []
        t0_data: float | None = None
        t0_host = time.monotonic()
        for s in it:
            if self._stop.is_set():
                return
            if self.speed > 0:
                if t0_data is None:
                    t0_data = s.t
                due = t0_host + (s.t - t0_data) / self.speed
                now = time.monotonic()
                if due > now + 0.002:
                    self._emit(batch)
                    batch = []
                    if self._stop.wait(due - now):
                        return
            batch.append(s)
            if len(batch) >= BATCH_MAX:
                self._emit(batch)
                batch = []
        self._emit(batch)


def _looped(rec: Recording, loop: bool) -> Iterator[MargSample]:
    """The recording's samples, again and again with time shifted on, when ``loop``."""
    if not rec.samples:
        return
    step = rec.samples[1].t - rec.samples[0].t if len(rec.samples) > 1 else 0.01
    period = rec.duration + max(step, 1e-3)
    shift = 0.0
    while True:
        for s in rec.samples:
            yield s if shift == 0.0 else MargSample(s.sensor, s.t + shift, s.gyr, s.acc, s.mag, s.truth)
        if not loop:
            return
        shift += period


class ReplaySource(PacedSource):
    """A recording (agof-viz CSV, BROAD .mat/.hdf5, Fusion CSV) played back, optionally looping."""

    def __init__(self, path: str, *, speed: float = 1.0, loop: bool = False,
                 mappings: dict[int, SensorMapping] | None = None,
                 calibrations: dict[str, SampleCalibration] | None = None) -> None:
        self.recording = read_recording(path)  # read now: a bad file fails at open, with its reason
        self.loop = loop
        super().__init__(path, lambda: _looped(self.recording, loop), speed=speed, mappings=mappings,
                         calibrations=calibrations)
        self._tracker.format = self.recording.kind
        if self.recording.skipped_rows:
            n = self.recording.skipped_rows
            self._tracker.events([ParseEvent("parse_error", None, f"{n} unreadable rows skipped", n)])
