"""The plots: what the filter's tests tested, against the thresholds the sliders set (on the Tune tab), and
the last 10 s of joint angles, orientations, bias and raw samples (on the Plots tab).

Why it reads :meth:`Pipeline.history` itself: the history is the biggest part of a snapshot, so the panel
refreshes without it and the plots copy it at most 4 times a second, and only when the pipeline moved.
The threshold charts use the kernel's own numbers for each sample (design.md), so a threshold line that
moves with its slider shows exactly which samples it lets through.

Why each chart gets a seed row (:func:`_seeded`): uPlot takes the first value of each series in view as
the start of its y range, and a NaN there (an angle before the N-pose, or unreliable near the gimbal lock;
a dip while the dip test is off) makes the whole range NaN: the chart stayed blank while streaming and
filled only where a replay's data had no leading gap. The pipeline's history keeps its NaN (they are
honest gaps); only the chart's copy gets a number in its first row where that is NaN.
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
    wrap: bool = False
    """An angle in degrees drawn in (−180°, 180°], the line broken where it wraps."""
    width: float = 1.5


@dataclass
class Chart:
    handle: viser.GuiUplotHandle
    series: tuple[Series, ...]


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
                     "values": LANE_NAMES, "size": 64, "grid": {"show": False}})
    empty = np.zeros(0)
    handle = gui.add_uplot((empty,) * (len(series) + 1), tuple(spec), title=title, aspect=aspect,
                           scales=scales, axes=axes, legend={"show": not lanes, "live": False})
    return Chart(handle, series)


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
            Series("elbow_flexion", "elbow flexion", _COLOURS[0], wrap=True),
            Series("elbow_pronation", "elbow pronation", _COLOURS[1], wrap=True),
            Series("shoulder_elevation", "shoulder elevation", _COLOURS[2], wrap=True),
            Series("shoulder_plane", "shoulder plane", _COLOURS[3], wrap=True)))
        self.angles_note = gui.add_markdown("")
        self.euler = {sid: _add_chart(gui, f"{name} sensor: yaw, pitch, roll (z-y′-x″ of sensor → ENU, °)",
                                      tuple(Series(f"{a}_{sid}", a, _COLOURS[i], wrap=True)
                                            for i, a in enumerate(("yaw", "pitch", "roll"))))
                      for sid, name in SENSOR_NAMES.items()}
        gui.add_markdown("_Angles are wrapped to ±180°: a line that leaves the top comes back at the "
                         "bottom._")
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
                shown = full[rows]
                columns.append(_wrap_deg(shown) if s.wrap else shown)
            c.handle.data = _seeded(columns)


def _wrap_deg(y: FloatArray) -> FloatArray:
    """Degrees in (−180°, 180°], with a gap (NaN) where consecutive points wrap, so that no line is
    drawn across the chart at the wrap."""
    out = 180.0 - (180.0 - y) % 360.0
    jump = np.zeros(y.shape, dtype=bool)
    jump[1:] = np.abs(np.diff(out)) > 180.0
    out[jump] = math.nan
    return out


def _seeded(columns: list[FloatArray]) -> tuple[FloatArray, ...]:
    """The chart's columns (x first) with each series that starts with NaN given its first finite value
    there (or, for an empty series, the chart's), so that uPlot's y range starts from a number. The seed
    draws nothing of its own: a lone point when the next row has no value either (points are not drawn),
    else a flat stub one row long (≤ 20 ms of 10 s) into the first real value. Unchanged when the chart
    has no value at all (an empty chart, said in its note). In place: a row in front at the same time
    would not do, as uPlot's window starts at the last of equal times."""
    ys = columns[1:]
    if not ys or all(len(y) == 0 or math.isfinite(y[0]) for y in ys):
        return tuple(columns)
    firsts = [y[np.isfinite(y)][:1] for y in ys]
    anything = next((f[0] for f in firsts if f.size), None)
    if anything is None:
        return tuple(columns)
    out = [columns[0]]
    for y, first in zip(ys, firsts, strict=True):
        if len(y) and not math.isfinite(y[0]):
            y = y.copy()
            y[0] = first[0] if first.size else anything
        out.append(y)
    return tuple(out)
