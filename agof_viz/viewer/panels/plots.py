"""The plots: what the filter's tests tested, against the thresholds the sliders set (on the Tune tab), and
the last 10 s of joint angles, orientations, bias and raw samples (on the Plots tab).

Why it reads :meth:`Pipeline.history` itself: the history is the biggest part of a snapshot, so the panel
refreshes without it and the plots copy it at most 4 times a second, and only when the pipeline moved.
The threshold charts use the kernel's own numbers for each sample (design.md), so a threshold line that
moves with its slider shows exactly which samples it lets through.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import viser
import viser.uplot

from agof_viz.pipeline import Pipeline, Snapshot
from agof_viz.viewer.panels.base import SENSOR_NAMES, on_change

FloatArray = npt.NDArray[np.float64]
PERIOD = 0.25  # s between plot pushes: the charts need no more, the websocket is spared
POINTS = 500  # per series: 10 s of history decimated to ≤ 50 Hz
_SENSOR_COLOURS = ("#1f77b4", "#d62728")  # upper arm blue, forearm red: the same in every chart
_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b")
LANES: tuple[tuple[str, str, str], ...] = (
    ("init", "initialising", "#7f7f7f"),
    ("rest", "at rest", "#2ca02c"),
    ("acc_rej", "accelerometer rejected", "#ff7f0e"),
    ("mag_rej", "magnetometer rejected", "#9467bd"),
    ("gyr_sat", "gyro saturated", "#e41a1c"),
)
"""State bands, bottom to top: (history key prefix, label, colour)."""
LANE_HEIGHT = 0.8
RAW = {"gyroscope (°/s)": "gyr", "accelerometer (m/s²)": "acc", "magnetometer (µT)": "mag"}


@dataclass(frozen=True)
class Series:
    key: str
    """History key."""
    label: str
    colour: str
    dash: bool = False
    lane: int | None = None
    """Drawn as a band in lane ``lane`` (0/1 flag) instead of a line."""
    unwrap: bool = False
    """An angle in degrees drawn without its ±180° jumps."""


@dataclass
class Chart:
    handle: viser.GuiUplotHandle
    series: tuple[Series, ...]


def _add_chart(gui: viser.GuiApi, title: str, series: tuple[Series, ...], *, aspect: float = 2.2,
               y_range: tuple[float, float] | None = None) -> Chart:
    spec: list[viser.uplot.Series] = [{"label": "t (s)"}]
    for s in series:
        item: viser.uplot.Series = {"label": s.label, "stroke": s.colour, "width": 0.0 if s.lane is not None
                                    else 1.5, "spanGaps": False}
        if s.dash:
            item["dash"] = (6.0, 4.0)
        if s.lane is not None:
            item["fill"] = s.colour + "aa"
            item["fillTo"] = float(s.lane)
        spec.append(item)
    scales: dict[str, viser.uplot.Scale] = {"x": {"time": False, "range": (-10.0, 0.0)}}
    if y_range is not None:
        scales["y"] = {"range": y_range}
    empty = np.zeros(0)
    handle = gui.add_uplot((empty,) * (len(series) + 1), tuple(spec), title=title, aspect=aspect,
                           scales=scales)
    return Chart(handle, series)


def _per_sensor(prefix: str, label: str, dash: bool = False) -> tuple[Series, ...]:
    return tuple(Series(f"{prefix}_{sid}", f"{name} {label}".strip(), _SENSOR_COLOURS[sid % 2], dash)
                 for sid, name in SENSOR_NAMES.items())


class PlotsPanel:
    """The charts of both tabs, fed by one history copy per refresh; build them with :meth:`build_tuning`
    and :meth:`build_overview` inside the tab they belong to."""

    def __init__(self, pipeline: Pipeline) -> None:
        self.pipeline = pipeline
        self._last = -math.inf
        self._drawn: tuple[int, int] | None = None  # (run, seq) last drawn
        self.charts: list[Chart] = []
        self._raw_kind: Callable[[], str] = lambda: "gyr"

    # --- the Tune tab: each test against its threshold ----------------------------------------------
    def build_tuning(self, gui: viser.GuiApi) -> None:
        """| ‖a‖ − g | with ε_acc, | ‖m‖ − ‖m₀‖ | with ε_mag, the dip with its band, and the state bands."""
        self.acc_test = _add_chart(gui, "Accelerometer test: | ‖a‖ − g | and ε_acc (m/s²)",
                                   _per_sensor("acc_error", "") + _per_sensor("eps_acc", "ε_acc", dash=True))
        self.mag_test = _add_chart(gui, "Magnetometer test: | ‖m‖ − ‖m₀‖ | and ε_mag (µT)",
                                   _per_sensor("mag_error", "") + _per_sensor("eps_mag", "ε_mag", dash=True))
        self.dip_test = _add_chart(gui, "Dip test: dip angle and reference ± threshold (°)",
                                   _per_sensor("dip", "dip")
                                   + _per_sensor("dip_lo", "ref − threshold", dash=True)
                                   + _per_sensor("dip_hi", "ref + threshold", dash=True))
        self.states = {sid: _add_chart(gui, f"{name} sensor: states over time",
                                       tuple(Series(f"{key}_{sid}", label, colour, lane=i)
                                             for i, (key, label, colour) in enumerate(LANES)),
                                       aspect=3.6, y_range=(0.0, float(len(LANES))))
                       for sid, name in SENSOR_NAMES.items()}
        self.charts += [self.acc_test, self.mag_test, self.dip_test, *self.states.values()]

    # --- the Plots tab: angles, orientations, bias, raw samples -----------------------------------------
    def build_overview(self, gui: viser.GuiApi) -> None:
        self.angles = _add_chart(gui, "Joint angles (°): elbow ISB Z-X′-Y″, shoulder ISB Y-X′-Y″", (
            Series("elbow_flexion", "elbow flexion", _COLOURS[0], unwrap=True),
            Series("elbow_pronation", "elbow pronation", _COLOURS[1], unwrap=True),
            Series("shoulder_elevation", "shoulder elevation", _COLOURS[2], unwrap=True),
            Series("shoulder_plane", "shoulder plane", _COLOURS[3], unwrap=True)))
        self.euler = {sid: _add_chart(gui, f"{name} sensor: yaw, pitch, roll (z-y′-x″ of sensor → ENU, °)",
                                      tuple(Series(f"{a}_{sid}", a, _COLOURS[i], unwrap=a != "pitch")
                                            for i, a in enumerate(("yaw", "pitch", "roll"))))
                      for sid, name in SENSOR_NAMES.items()}
        self.bias = {sid: _add_chart(gui, f"{name} sensor: gyro-bias estimate per axis (°/s)",
                                     tuple(Series(f"bias_{a}_{sid}", a, _COLOURS[i])
                                           for i, a in enumerate("xyz")))
                     for sid, name in SENSOR_NAMES.items()}
        self.raw_select = gui.add_dropdown("Raw samples", tuple(RAW), initial_value=next(iter(RAW)),
                                           hint="which sensor's raw readings the two charts below show")
        self.raw = {sid: _add_chart(gui, f"{name} sensor: raw readings", tuple(
            Series(f"{{raw}}_{a}_{sid}", a, _COLOURS[i]) for i, a in enumerate("xyz")))
                    for sid, name in SENSOR_NAMES.items()}
        self._raw_kind = lambda: RAW[self.raw_select.value]
        on_change(self.raw_select, self._redraw_raw)
        self.charts += [self.angles, *self.euler.values(), *self.bias.values(), *self.raw.values()]

    def _redraw_raw(self) -> None:
        for sid, name in SENSOR_NAMES.items():
            self.raw[sid].handle.title = f"{name} sensor: raw {self.raw_select.value}"
        self._drawn = None  # draw again at the next refresh

    # --- drawing -------------------------------------------------------------------------------------
    def refresh(self, snap: Snapshot) -> None:
        now = time.monotonic()
        if now - self._last < PERIOD or (snap.run, snap.seq) == self._drawn:
            return
        self._last, self._drawn = now, (snap.run, snap.seq)
        self.draw(self.pipeline.history())

    def draw(self, history: dict[str, FloatArray]) -> None:
        """Every chart from ``history``, decimated to ≤ ``POINTS`` from the newest sample backwards."""
        t = history.get("t")
        if t is None or len(t) < 2:
            return
        n = len(t)
        step = max(1, math.ceil(n / POINTS))
        rows = np.arange(n - 1, -1, -step)[::-1]
        x = t[rows] - t[-1]
        raw = self._raw_kind()
        for c in self.charts:
            columns = [x]
            for s in c.series:
                full = np.full(n, math.nan)
                y = history.get(s.key.replace("{raw}", raw))
                if y is not None and len(y):
                    m = min(n, len(y))
                    full[n - m:] = y[len(y) - m:]
                if s.unwrap:
                    full = _unwrap_deg(full)
                if s.lane is not None:  # a band: the lane's base, raised where the flag is set
                    full = s.lane + LANE_HEIGHT * np.nan_to_num(full)
                columns.append(full[rows])
            c.handle.data = tuple(columns)


def _unwrap_deg(y: FloatArray) -> FloatArray:
    """Degrees without ±180° jumps (NaN gaps kept), anchored at the newest sample, so the line does not
    jump by 360° as the window slides."""
    out = y.copy()
    ok = np.isfinite(y)
    if ok.sum() > 1:
        out[ok] = np.degrees(np.unwrap(np.radians(y[ok][::-1])))[::-1]
    return out
