"""The Plots folder: the last 10 s of joint angles, each sensor's Euler angles (sequence named), the gyro
bias and the rejection flags.

Why it reads :meth:`Pipeline.history` itself: the history is the biggest part of a snapshot, so the panel
refreshes without it and the plots copy it at most 4 times a second, and only when the pipeline moved.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import viser
import viser.uplot

from agof_viz.pipeline import Pipeline, Snapshot
from agof_viz.viewer.panels.base import SENSOR_NAMES

PERIOD = 0.25  # s between plot pushes: the charts need no more, the websocket is spared
POINTS = 500  # per series: 10 s of history decimated to ≤ 50 Hz
STACK_STEP = 0.8  # a stacked flag line steps up by this when set
_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b")


@dataclass(frozen=True)
class Chart:
    handle: viser.GuiUplotHandle
    keys: tuple[str, ...]
    """History keys, one per series."""
    stacked: bool = False
    """0/1 flags drawn one above the other (line i at i, i + STACK_STEP when set)."""


class PlotsPanel:
    """Four kinds of chart over the last 10 s, the newest sample at 0."""

    def __init__(self, gui: viser.GuiApi, pipeline: Pipeline) -> None:
        self.pipeline = pipeline
        self._last = -math.inf
        self._drawn: tuple[int, int] | None = None  # (run, seq) last drawn

        def chart(title: str, series: dict[str, str], stacked: bool = False) -> Chart:
            empty = np.zeros(0)
            spec: list[viser.uplot.Series] = [{"label": "t (s)"}]
            spec += [{"label": label, "stroke": _COLOURS[i % len(_COLOURS)], "width": 1.5, "spanGaps": False}
                     for i, label in enumerate(series.values())]
            handle = gui.add_uplot((empty,) * (len(series) + 1), tuple(spec), title=title, aspect=1.6,
                                   scales={"x": {"time": False, "range": (-10.0, 0.0)}})
            return Chart(handle, tuple(series), stacked)

        self.angles = chart("Joint angles (°)", {"elbow_flexion": "elbow flexion (ISB Z-X′-Y″)",
                                                 "shoulder_elevation": "shoulder elevation (ISB Y-X′-Y″)"})
        self.euler = {sid: chart(f"{name} sensor: yaw, pitch, roll (z-y′-x″, °)",
                                 {f"yaw_{sid}": "yaw", f"pitch_{sid}": "pitch", f"roll_{sid}": "roll"})
                      for sid, name in SENSOR_NAMES.items()}
        self.bias = chart("Gyro-bias estimate ‖ω_b‖ (°/s)",
                          {f"bias_{sid}": name for sid, name in SENSOR_NAMES.items()})
        self.rejected = chart(f"Rejected (stacked: each line steps up by {STACK_STEP} when rejected)",
                              {f"{kind}_rej_{sid}": f"{kind} rejected, {name}" for kind in ("acc", "mag")
                               for sid, name in SENSOR_NAMES.items()}, stacked=True)
        self.charts = (self.angles, *self.euler.values(), self.bias, self.rejected)

    def refresh(self, snap: Snapshot) -> None:
        now = time.monotonic()
        if now - self._last < PERIOD or (snap.run, snap.seq) == self._drawn:
            return
        self._last, self._drawn = now, (snap.run, snap.seq)
        self.draw(self.pipeline.history())

    def draw(self, history: dict[str, npt.NDArray[np.float64]]) -> None:
        """Every chart from ``history``, decimated to ≤ ``POINTS`` from the newest sample backwards."""
        t = history.get("t")
        if t is None or len(t) < 2:
            return
        n = len(t)
        step = max(1, math.ceil(n / POINTS))
        rows = np.arange(n - 1, -1, -step)[::-1]
        x = t[rows] - t[-1]
        for c in self.charts:
            columns = [x]
            for i, key in enumerate(c.keys):
                full = np.full(n, math.nan)
                y = history.get(key)
                if y is not None and len(y):
                    m = min(n, len(y))
                    full[n - m:] = y[len(y) - m:]
                columns.append(i + STACK_STEP * full[rows] if c.stacked else full[rows])
            c.handle.data = tuple(columns)
