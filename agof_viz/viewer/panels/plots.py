"""The plots: what the filter's tests tested, against the thresholds the sliders set (on the Tune tab), and
the last 10 s of joint angles, orientations, bias and raw samples (on the Plots tab).

Why it reads :meth:`Pipeline.history` itself: the history is the biggest part of a snapshot, so the panel
refreshes without it and the plots copy it at most 4 times a second, and only when the pipeline moved.
The threshold charts use the kernel's own numbers for each sample (design.md), so a threshold line that
moves with its slider shows exactly which samples it lets through.

Why the line charts get their y range from here (:func:`nice_range`): uPlot takes the first value of each
series in view as the start of its y range, and a NaN there (an angle before the N-pose, or unreliable
near the gimbal lock; a dip while the dip test is off) makes the whole range NaN: the joint-angle chart
stayed blank while streaming and filled only where a replay's data had no leading gap. A range given
from the finite values, rounded out and changed only when the data leave it or shrink well inside it
(a new range rebuilds the chart), keeps the NaN where they are: viser sends float arrays, so uPlot
cannot be given nulls, and it draws straight across a NaN inside a series.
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

from agof_viz.pipeline import UPPER, Pipeline, Snapshot
from agof_viz.viewer.panels.base import SENSOR_NAMES, on_change, show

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
LANE_NAMES = ("init", "rest", "acc rej.", "mag rej.", "gyro sat.")
"""The state charts' y axis: one short name per lane (the legend's labels are the long ones)."""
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
    """An angle in degrees drawn without its ±180° jumps (uPlot draws through a NaN, so a wrapped line
    could not be broken at its wrap: it would cross the chart)."""
    width: float = 1.5


@dataclass
class Chart:
    handle: viser.GuiUplotHandle
    series: tuple[Series, ...]
    y_range: tuple[float, float] | None = None
    """The y range given (None: uPlot's own, for a chart with a fixed range)."""
    auto: bool = True
    """Whether :meth:`PlotsPanel.draw` sets the y range from the data."""


def _add_chart(gui: viser.GuiApi, title: str, series: tuple[Series, ...], *, aspect: float = 2.2,
               y_range: tuple[float, float] | None = None, lanes: bool = False) -> Chart:
    """A chart over the last 10 s; its legend names the series without the cursor's values (a static
    legend: no "--" before the cursor is on the chart). ``lanes``: the y axis names the state lanes."""
    spec: list[viser.uplot.Series] = [{"label": "t (s)"}]
    for s in series:
        item: viser.uplot.Series = {"label": s.label, "stroke": s.colour, "width": 0.0 if s.lane is not None
                                    else s.width, "spanGaps": False, "points": {"show": False}}
        if s.dash:
            item["dash"] = (6.0, 4.0)
        if s.lane is not None:
            item["fill"] = s.colour + "aa"
            item["fillTo"] = float(s.lane)
        spec.append(item)
    scales: dict[str, viser.uplot.Scale] = {"x": {"time": False, "range": (-10.0, 0.0)}}
    if y_range is not None:
        scales["y"] = {"range": y_range}
    axes: tuple[viser.uplot.Axis, ...] | None = None
    if lanes:
        axes = ({}, {"splits": tuple(i + LANE_HEIGHT / 2.0 for i in range(len(LANE_NAMES))),
                     "values": LANE_NAMES, "size": 80, "grid": {"show": False}})
    empty = np.zeros(0)
    handle = gui.add_uplot((empty,) * (len(series) + 1), tuple(spec), title=title, aspect=aspect,
                           scales=scales, axes=axes, legend={"show": not lanes, "live": False})
    return Chart(handle, series, y_range, auto=y_range is None)


def nice_range(lo: float, hi: float) -> tuple[float, float]:
    """[lo, hi] rounded out to a step of 1, 2 or 5 × 10ⁿ giving at most five intervals."""
    if not hi - lo > 1e-9:
        lo, hi = lo - 1.0, hi + 1.0
    span = hi - lo
    step = 10.0 ** math.floor(math.log10(span / 5.0))
    for m in (1.0, 2.0, 5.0, 10.0):
        if span / (m * step) <= 5.0:
            step *= m
            break
    return math.floor(lo / step) * step, math.ceil(hi / step) * step


def _per_sensor(prefix: str, label: str, dash: bool = False) -> tuple[Series, ...]:
    """One series per sensor; a dashed threshold wide and pale for the upper arm, thin for the forearm,
    so the two still show where they are equal (both sensors linked: one line on top of the other)."""
    return tuple(Series(f"{prefix}_{sid}", f"{name} {label}".strip(),
                        _SENSOR_COLOURS[sid % 2] + ("88" if dash and sid == UPPER else ""), dash,
                        width=(3.5 if sid == UPPER else 1.2) if dash else 1.5)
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
        # the unit first: a title too long for the panel is cut at its end, not at its unit
        self.acc_test = _add_chart(gui, "Accelerometer test (m/s²): | ‖a‖ − g | against ε_acc",
                                   _per_sensor("acc_error", "") + _per_sensor("eps_acc", "ε_acc", dash=True))
        self.mag_test = _add_chart(gui, "Magnetometer test (µT): | ‖m‖ − ‖m₀‖ | against ε_mag",
                                   _per_sensor("mag_error", "") + _per_sensor("eps_mag", "ε_mag", dash=True))
        self.dip_test = _add_chart(gui, "Dip test (°): dip against reference ± threshold",
                                   _per_sensor("dip", "dip")
                                   + _per_sensor("dip_lo", "ref − threshold", dash=True)
                                   + _per_sensor("dip_hi", "ref + threshold", dash=True))
        self.dip_note = gui.add_markdown("")
        self.states = {sid: _add_chart(gui, f"{name} sensor: states over time",
                                       tuple(Series(f"{key}_{sid}", label, colour, lane=i)
                                             for i, (key, label, colour) in enumerate(LANES)),
                                       aspect=3.0, y_range=(0.0, float(len(LANES))), lanes=True)
                       for sid, name in SENSOR_NAMES.items()}
        self.charts += [self.acc_test, self.mag_test, self.dip_test, *self.states.values()]

    # --- the Plots tab: angles, orientations, bias, raw samples -----------------------------------------
    def build_overview(self, gui: viser.GuiApi) -> None:
        self.angles = _add_chart(gui, "Joint angles (°): elbow ISB Z-X′-Y″, shoulder ISB Y-X′-Y″", (
            Series("elbow_flexion", "elbow flexion", _COLOURS[0], unwrap=True),
            Series("elbow_pronation", "elbow pronation", _COLOURS[1], unwrap=True),
            Series("shoulder_elevation", "shoulder elevation", _COLOURS[2], unwrap=True),
            Series("shoulder_plane", "shoulder plane", _COLOURS[3], unwrap=True)))
        self.angles_note = gui.add_markdown("")
        self.euler = {sid: _add_chart(gui, f"{name} sensor: yaw, pitch, roll (z-y′-x″ of sensor → ENU, °)",
                                      tuple(Series(f"{a}_{sid}", a, _COLOURS[i], unwrap=a != "pitch")
                                            for i, a in enumerate(("yaw", "pitch", "roll"))))
                      for sid, name in SENSOR_NAMES.items()}
        gui.add_markdown("_Angles are drawn unwrapped: a line that passes ±180° goes on beyond it instead "
                         "of jumping across the chart; the newest value is within ±180°._")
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
        self._notes(snap)
        now = time.monotonic()
        if now - self._last < PERIOD or (snap.run, snap.seq) == self._drawn:
            return
        self._last, self._drawn = now, (snap.run, snap.seq)
        self.draw(self.pipeline.history())

    def _notes(self, snap: Snapshot) -> None:
        """Why a chart is empty, where it is for a reason (not for want of data)."""
        if hasattr(self, "dip_note"):
            off = [SENSOR_NAMES.get(sid, f"sensor {sid}") for sid, p in sorted(snap.params.items())
                   if p.eps_dip is None]
            show(self.dip_note, "" if not off else (
                f"_The dip test is off for {' and '.join(off)} (paper mode, or Dip test unticked): the "
                "filter tests no dip, so there is none to plot._"))
        if hasattr(self, "angles_note"):
            show(self.angles_note, "" if snap.calibrated else
                 "_No joint angles before the N-pose calibration (Calibrate tab)._")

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
                if s.lane is not None:  # a band: the lane's base, raised where the flag is set
                    full = s.lane + LANE_HEIGHT * np.nan_to_num(full)
                if s.unwrap:
                    full = _unwrap_deg(full)
                columns.append(full[rows])
            if c.auto:
                self._fit(c, np.concatenate(columns[1:]))
            c.handle.data = tuple(columns)

    @staticmethod
    def _fit(c: Chart, values: FloatArray) -> None:
        """Give ``c`` a y range for its finite ``values``: kept while they stay inside it and fill at least
        a third of it, so that the chart is rebuilt rarely."""
        ok = values[np.isfinite(values)]
        if not ok.size:
            return
        lo, hi = float(ok.min()), float(ok.max())
        cur = c.y_range
        if cur is not None and cur[0] <= lo and hi <= cur[1] and (hi - lo) >= (cur[1] - cur[0]) / 3.0:
            return
        new = nice_range(lo, hi)
        if new != cur:
            c.y_range = new
            c.handle.scales = {"x": {"time": False, "range": (-10.0, 0.0)}, "y": {"range": new}}


def _unwrap_deg(y: FloatArray) -> FloatArray:
    """Degrees without ±180° jumps (NaN kept), anchored at the newest sample (within ±180°), so the line
    does not jump by 360° as the window slides."""
    out = y.copy()
    ok = np.isfinite(y)
    if ok.sum() > 1:
        out[ok] = np.degrees(np.unwrap(np.radians(y[ok][::-1])))[::-1]
    return out
