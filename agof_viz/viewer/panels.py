"""The viewer's control panels: source, filter, calibration, recording, readouts, plots and messages.

Why this shape: the GUI never touches filter or limb state. Every control turns into a request on the
:class:`~agof_viz.pipeline.Pipeline` (``set_params``, ``connect``, ``calibrate_npose``, …), and
:meth:`ControlPanel.refresh` only reads an immutable :class:`~agof_viz.pipeline.Snapshot`. Callbacks
run on viser's thread pool, so the panel keeps its own copy of the parameters it asked for (behind a
lock) instead of reading them back from the pipeline, which applies requests a moment later.

Bad input is refused where it is typed, with the reason next to the control, and nothing else changes.
Files are written only by the pipeline (into its recordings folder) and by
:meth:`SensorCalibration.save` (into the calibrations folder); a replay file is only ever read.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import viser
import viser.uplot

from agof_viz.calibration import CalibrationError, SensorCalibration, load_calibrations
from agof_viz.export import FORMATS as EXPORT_FORMATS
from agof_viz.export import export_session
from agof_viz.filters.agof import AgofParams
from agof_viz.limb import LIMITATION
from agof_viz.pipeline import FORE, UPPER, Pipeline, Snapshot
from agof_viz.player import PAPER_TABLE_I, SPEEDS
from agof_viz.sources.files import is_recording_path
from agof_viz.sources.serial_source import list_serial_ports
from agof_viz.sources.source import SensorStats

KINDS = ("simulator", "serial", "replay")
WIRE_FORMATS = ("auto", "marg", "motioncal", "ximu3")
MODES = ("paper", "recommended")
SIMULATOR_URL = "sim://arm"
NO_PORT = "(none found: type one below)"
PLOT_PERIOD = 0.25  # s between plot pushes: the charts need no more, the websocket is spared
PLOT_POINTS = 500  # per series: 10 s of history decimated to ≤ 50 Hz
STALE_AFTER = 1.0  # s without a new sample before a sensor's rate is shown as "no data"
MESSAGES_SHOWN = 5

# (field, label, slider max, step, what it does). The paper's value is appended to the hint from
# AgofParams.paper(), so the panel can never disagree with the filter about it.
_GAINS: tuple[tuple[str, str, float, float, str], ...] = (
    ("beta", "β (rad/s)", 0.5, 0.0001,
     "Correction rate: the vector observations turn the estimate by at most 2β rad/s (eq. 20)."),
    ("zeta", "ζ (rad/s²)", 0.05, 0.0001, "Gyro-bias learning rate (eq. 19, 21)."),
    ("rho_acc", "ρ_acc (weight)", 5.0, 0.05, "Weight of the accelerometer rows of ε (eq. 11)."),
    ("rho_mag", "ρ_mag (weight)", 5.0, 0.05, "Weight of the magnetometer rows of ε (eq. 11)."),
    ("eps_acc", "ε_acc (m/s²)", 5.0, 0.01,
     "The accelerometer is used only while | ‖a‖ − g | ≤ ε_acc (§IV-D2)."),
    ("eps_mag", "ε_mag (µT)", 20.0, 0.1,
     "The magnetometer is used only while | ‖m‖ − ‖m₀‖ | ≤ ε_mag (the paper's 0.02 gauss = 2 µT)."),
)
# The fields in which the two presets differ: switching the mode replaces exactly these, so the gains
# and anything else the user set (frame, gravity, init) stay.
_PRESET_FIELDS = tuple(f.name for f in dataclasses.fields(AgofParams)
                       if getattr(AgofParams.paper(), f.name) != getattr(AgofParams.recommended(), f.name))

# (angle key, label with its sequence). Labels are what the readout and a browser test show.
_READOUTS: tuple[tuple[str, str], ...] = (
    ("elbow_flexion", "Elbow flexion (ISB Z-X′-Y″)"),
    ("elbow_carrying", "Elbow carrying angle (ISB Z-X′-Y″)"),
    ("elbow_pronation", "Elbow pronation (ISB Z-X′-Y″)"),
    ("shoulder_elevation", "Shoulder elevation (ISB Y-X′-Y″)"),
    ("shoulder_plane", "Shoulder plane of elevation (ISB Y-X′-Y″)"),
    ("shoulder_axial", "Shoulder axial rotation (ISB Y-X′-Y″)"),
    ("shoulder_flexion", "Shoulder flexion (clinical)"),
    ("shoulder_abduction", "Shoulder abduction (clinical)"),
)
_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b")
_MD_SPECIAL = str.maketrans({c: "\\" + c for c in "\\`*_[]<>#|~"})


def _md(text: object) -> str:
    """Text shown verbatim in markdown (file names and error messages contain '_' and '*')."""
    return " ".join(str(text).split()).translate(_MD_SPECIAL)


def _deg(value: float) -> str:
    """Degrees as a clinician reads them: one decimal and a real minus sign."""
    return f"{value:.1f}°".replace("-", "−")


def mode_of(params: AgofParams) -> str:
    """'paper' when every preset-specific field has the paper's value, else 'recommended'."""
    paper = AgofParams.paper()
    return "paper" if all(getattr(params, k) == getattr(paper, k) for k in _PRESET_FIELDS) else "recommended"


def preset_fields(mode: str) -> dict[str, object]:
    """The preset-specific fields of ``mode`` (what switching the mode changes)."""
    ref = AgofParams.paper() if mode == "paper" else AgofParams.recommended()
    return {k: getattr(ref, k) for k in _PRESET_FIELDS}


def _sensor_id(choice: str) -> int:
    return int(choice.split(":", 1)[0])


class ControlPanel:
    """All GUI controls of the viewer, wired to a :class:`Pipeline`.

    Handles a test (or a browser) can drive: ``source_kind``, ``port``, ``port_text``, ``baud``,
    ``wire_format``, ``replay_file``, ``connect``, ``disconnect``, ``status``; ``linked``,
    ``sensor_select``, ``mode``, ``beta``, ``zeta``, ``rho_acc``, ``rho_mag``, ``eps_acc``, ``eps_mag``,
    ``dip_test``, ``dip_threshold``, ``soft_floor``, ``bias_freeze``, ``heading_only``, ``dip_adaptive``,
    ``proportional``, ``k_tilt``, ``k_heading``, ``acc_lowpass``, ``bias_at_rest``,
    ``reset_paper``, ``reset_filter``, ``filter_feedback``; ``facing``, ``npose``,
    ``calibration_status``, ``save_calibrations``, ``load_calibrations``, ``calibration_feedback``;
    ``timeline_info``, ``timeline``, ``play``, ``speed``, ``timeline_score``;
    ``record_name``, ``record_start``, ``record_stop``, ``recording_status``, ``recording_feedback``,
    ``export_format``, ``export_units``, ``export``, ``export_feedback``;
    ``readouts``; ``plot_angles``, ``plot_euler`` (per sensor), ``plot_bias``, ``plot_rejected``;
    ``messages``.

    ``recordings`` should be the pipeline's recordings folder: relative replay names are looked up in it.
    """

    def __init__(self, server: viser.ViserServer, pipeline: Pipeline, recordings: Path = Path("recordings"),
                 calibrations: Path = Path("calibration")) -> None:
        self.server = server
        self.pipeline = pipeline
        self.recordings = Path(recordings)
        self.calibrations = Path(calibrations)
        self._lock = threading.RLock()  # one read-modify-write of the parameters at a time
        self._local = threading.local()  # .quiet: the panel itself is assigning handle values
        self._shared = pipeline.params()
        self._per_sensor: dict[int, AgofParams] = {}
        self._loaded: dict[str, SensorCalibration] = {}  # loaded from the folder, used at the next connect
        self._applied: dict[str, SensorCalibration] = {}  # passed to the source in force
        self._seen: dict[tuple[str, int], tuple[int, float]] = {}  # (url, sensor) → (received, when)
        self._shown: dict[int, str] = {}  # id(markdown handle) → content last sent
        self._last_plot = -math.inf
        self._plot_seq = -1
        snap = pipeline.snapshot()
        gui = server.gui
        with gui.add_folder("Source"):
            self._build_source(gui, snap)
        with gui.add_folder("Timeline"):
            self._build_timeline(gui)
        with gui.add_folder("Filter"):
            self._build_filter(gui, snap)
        with gui.add_folder("Calibration"):
            self._build_calibration(gui)
        with gui.add_folder("Recording"):
            self._build_recording(gui)
        with gui.add_folder("Readouts"):
            self.readouts = gui.add_markdown("calibrate first (N-pose)")
        with gui.add_folder("Plots"):
            self._build_plots(gui)
        with gui.add_folder("Messages"):
            self.messages = gui.add_markdown("no messages yet")

    # --- small helpers ------------------------------------------------------------------------------
    @contextlib.contextmanager
    def _quietly(self) -> Iterator[None]:
        """Assign handle values without acting on them (viser calls on_update for Python assignments
        too, synchronously in the assigning thread, so a thread-local flag is exact)."""
        before = getattr(self._local, "quiet", False)
        self._local.quiet = True
        try:
            yield
        finally:
            self._local.quiet = before

    def _by_user(self) -> bool:
        return not getattr(self._local, "quiet", False)

    def _set(self, handle: viser.GuiMarkdownHandle, content: str) -> None:
        """Send markdown only when it changed (refresh runs 10 times a second)."""
        if self._shown.get(id(handle)) != content:
            self._shown[id(handle)] = content
            handle.content = content

    def _on(self, handle: viser.GuiInputHandle, action: Callable[[], None]) -> None:
        """Run ``action`` when the user (not the panel itself) changes ``handle``."""
        def callback(_event: viser.GuiEvent) -> None:
            if self._by_user():
                action()

        handle.on_update(callback)

    def _on_click(self, button: viser.GuiButtonHandle, action: Callable[[], None]) -> None:
        button.on_click(lambda _event: action())

    # --- Source ------------------------------------------------------------------------------------
    def _build_source(self, gui: viser.GuiApi, snap: Snapshot) -> None:
        url = (snap.stats.url if snap.stats is not None else snap.timeline.path if snap.timeline is not None
               else SIMULATOR_URL)
        kind = "simulator" if url.startswith("sim") else "replay" if is_recording_path(url) else "serial"
        self.source_kind = gui.add_dropdown("Source kind", KINDS, initial_value=kind,
                                            hint="simulator: the simulated arm; serial: a board on a port "
                                                 "or pyserial URL; replay: a recording")
        self.port = gui.add_dropdown("Port", self._port_choices(), hint="ports the operating system lists")
        self.port_text = gui.add_text("Port or URL", url if kind == "serial" else "",
                                      hint="overrides the list when filled: a path (/dev/ttyUSB0, COM3, a "
                                           "pseudo-terminal) or a pyserial URL such as socket://127.0.0.1:5555")
        self.refresh_ports = gui.add_button("Refresh ports", hint="list the serial ports again")
        self.baud = gui.add_number("Baud", 115200, min=1, step=1, hint="serial speed in bit/s (115200 usual)")
        self.wire_format = gui.add_dropdown("Format", WIRE_FORMATS, initial_value="auto",
                                            hint="wire format; auto detects $MARG, MotionCal Raw: and x-IMU3")
        self.replay_file = gui.add_text("Replay file", url if kind == "replay" else "",
                                        hint=f"a recording name in {self.recordings} (e.g. trial-1.csv), a "
                                             "BROAD trial or an absolute path; it opens on the Timeline; "
                                             "only read, never written")
        self.connect = gui.add_button("Connect", color="green")
        self.disconnect = gui.add_button("Disconnect")
        self.source_feedback = gui.add_markdown("")
        self.status = gui.add_markdown(self._status_text(snap, time.monotonic()))
        self._show_source_fields()
        self._on(self.source_kind, self._show_source_fields)
        self._on_click(self.refresh_ports, self._refresh_ports)
        self._on_click(self.connect, self._connect)
        self._on_click(self.disconnect, self._disconnect)

    def _port_choices(self) -> tuple[str, ...]:
        try:
            ports = tuple(p.device for p in list_serial_ports())
        except Exception:  # a broken port enumeration must not break the panel
            ports = ()
        return ports or (NO_PORT,)

    def _show_source_fields(self) -> None:
        kind = self.source_kind.value
        for h in (self.port, self.port_text, self.refresh_ports, self.baud, self.wire_format):
            h.visible = kind == "serial"
        self.replay_file.visible = kind == "replay"

    def _refresh_ports(self) -> None:
        choices = self._port_choices()
        with self._quietly():
            self.port.options = choices
        found = ", ".join(c for c in choices if c != NO_PORT) or "none (type a path or URL below)"
        self._set(self.source_feedback, f"Ports: {_md(found)}")

    def _baud_value(self) -> int:
        value = self.baud.value
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) \
                or value != int(value) or value <= 0:
            raise ValueError(f"baud must be a positive whole number, not {value!r}")
        return int(value)

    def _replay_path(self, text: str) -> Path:
        """The recording to replay: a name inside the recordings folder, or an absolute path typed."""
        text = text.strip()
        if not text:
            raise ValueError(f"type a recording name (in {self.recordings}) or an absolute path")
        typed = Path(text)
        if typed.is_absolute():
            path = typed
        else:
            base = self.recordings.resolve()
            path = (base / typed).resolve()
            if not path.is_relative_to(base):
                raise ValueError(f"{text!r} leaves the recordings folder {base}; type an absolute path to "
                                 "replay a file elsewhere")
            if not path.suffix:
                path = path.with_suffix(".csv")
        if not is_recording_path(str(path)):
            raise ValueError(f"{text!r} is not a recording (.csv, .mat, .hdf5, .h5)")
        if not path.is_file():
            there = sorted(p.name for p in self.recordings.glob("*.csv")) if self.recordings.is_dir() else []
            hint = f"; recordings there: {', '.join(there[:8])}" if there else ""
            raise ValueError(f"no such recording: {path}{hint}")
        return path

    def _connect(self) -> None:
        kind = self.source_kind.value
        try:
            if kind == "simulator":
                url, options = SIMULATOR_URL, {}
            elif kind == "serial":
                url = self.port_text.value.strip() or (self.port.value if self.port.value != NO_PORT else "")
                if not url:
                    raise ValueError("choose a port in the list or type a path or pyserial URL")
                options = {"format": self.wire_format.value, "baud": self._baud_value()}
            else:
                url = str(self._replay_path(self.replay_file.value))
                options = {}
        except ValueError as exc:
            self._set(self.source_feedback, f"**Not connected:** {_md(exc)}")
            return
        self.pipeline.connect(url, **options)  # the pipeline adds the sensor calibrations in force
        self._set(self.source_feedback, f"Connecting to {_md(url)}…")

    def _disconnect(self) -> None:
        self.pipeline.disconnect()
        self._set(self.source_feedback, "Disconnected on request.")

    def _rate(self, url: str, s: SensorStats, now: float) -> str:
        """The received rate, or how long nothing arrived (the tracker's rate only updates on arrivals)."""
        key = (url, s.sensor)
        count, since = self._seen.get(key, (-1, now))
        if s.received != count:
            self._seen[key] = (s.received, now)
            since = now
        idle = now - since
        if s.received == 0:
            return "no data yet"
        if idle > STALE_AFTER:
            return f"**no data for {idle:.0f} s**"
        return f"{s.rate_hz:.1f} Hz"

    def _status_text(self, snap: Snapshot, now: float) -> str:
        st = snap.stats
        if st is None and snap.timeline is not None:
            return (f"**Source:** {_md(snap.timeline.path)} · state **replaying on the Timeline** · "
                    f"{len(snap.sensors)} sensor(s), {snap.processed} samples")
        if st is None:
            text = "**Source:** none · state **disconnected**"
            last = next((m for m in reversed(snap.messages)
                         if m.startswith(("reading ", "cannot open ", "disconnected from "))), "")
            if last.startswith("cannot open "):
                text += f"\n\nLast error: {_md(last)}"
            return text
        parts = [f"**Source:** {_md(st.url)} · format {_md(st.format)} · state **{st.state}**"]
        if st.last_error:
            parts.append(f"Last error: {_md(st.last_error)}")
        parts.append(f"Unattributed: checksum {st.checksum_errors} + parse {st.parse_errors} errors · "
                     f"ignored {st.ignored_lines} lines · overflow {st.overflow} · "
                     f"reconnects {st.reconnects}")
        rows = [f"- **{_md(s.name)}** (sensor {sid}): {self._rate(st.url, s, now)} · received {s.received} · "
                f"dropped {s.dropped} · errors: checksum {s.checksum_errors} + parse {s.parse_errors}"
                + (f" · last error: {_md(s.last_error)}" if s.last_error else "")
                for sid, s in st.sensors.items()]
        return "\n\n".join(parts) + "\n\n" + ("\n".join(rows) if rows else "no samples yet")

    # --- Timeline ----------------------------------------------------------------------------------
    def _build_timeline(self, gui: viser.GuiApi) -> None:
        self.timeline_info = gui.add_markdown("no recording open: choose Source kind **replay**")
        self.timeline = gui.add_slider("Time (s)", 0.0, 1.0, 0.01, 0.0, disabled=True,
                                       hint="scrub to any time of the recording")
        self.play = gui.add_button("Play", disabled=True, hint="play or pause the recording")
        self.speed = gui.add_dropdown("Speed", tuple(f"{v:g}×" for v in SPEEDS), initial_value="1×",
                                      hint="playback speed (1× = real time)")
        self.timeline_score = gui.add_markdown("")
        self._duration = -1.0
        self._on(self.timeline, lambda: self.pipeline.seek(float(self.timeline.value)))
        self._on_click(self.play, self._play_pause)
        self._on(self.speed, lambda: self.pipeline.set_speed(float(self.speed.value.rstrip("×"))))

    def _play_pause(self) -> None:
        tl = self.pipeline.snapshot().timeline
        if tl is not None:
            self.pipeline.play(not tl.playing)

    def _refresh_timeline(self, snap: Snapshot) -> None:
        tl = snap.timeline
        with self._quietly():
            for h in (self.timeline, self.play):
                h.disabled = tl is None
            if tl is None:
                self._set(self.timeline_info, "no recording open: choose Source kind **replay**")
                self._set(self.timeline_score, "")
                self._duration = -1.0
                return
            if tl.duration != self._duration:
                self._duration = tl.duration
                self.timeline.max = max(math.ceil(tl.duration * 100.0) / 100.0, 0.01)
            if abs(float(self.timeline.value) - tl.t) > 0.005:
                self.timeline.value = round(tl.t, 2)
            label = "Pause" if tl.playing else "Play"
            if self.play.label != label:
                self.play.label = label
        state = "playing" if tl.playing else "paused"
        self._set(self.timeline_info, f"**{_md(Path(tl.path).name)}** · {tl.t:.2f} / {tl.duration:.2f} s · "
                                      f"{state} at {tl.speed:g}× · whole recording re-filtered in "
                                      f"{tl.refilter_seconds:.2f} s")
        if tl.rmse:
            lo, hi = PAPER_TABLE_I
            rows = [f"- {_md(snap.sensors[sid].name if sid in snap.sensors else f'sensor {sid}')}: "
                    f"**{v:.2f}°** with these settings · "
                    f"{tl.paper_rmse.get(sid, math.nan):.2f}° in paper mode"
                    for sid, v in sorted(tl.rmse.items())]
            self._set(self.timeline_score, "**RMSE against the recording's truth** (whole recording):\n"
                      + "\n".join(rows) + f"\n\nThe paper's Table I: {lo}–{hi}° for AGOF.")
        else:
            self._set(self.timeline_score, "no ground truth in this recording")

    # --- Filter ------------------------------------------------------------------------------------
    def _build_filter(self, gui: viser.GuiApi, snap: Snapshot) -> None:
        p = self._shared
        paper = AgofParams.paper()
        self.linked = gui.add_checkbox("Linked (both sensors)", True,
                                       hint="one set of parameters for both sensors; untick to tune one")
        self.sensor_select = gui.add_dropdown("Sensor", self._sensor_choices(snap), visible=False)
        self.mode = gui.add_dropdown("Mode", MODES, initial_value=mode_of(p),
                                     hint="paper: the printed algorithm with only the crash/divergence "
                                          "errata fixed; recommended: the fixes of agof-spec §3 and the "
                                          "mechanisms for real recordings (docs/recommended-mode.md)")
        self.gains: dict[str, viser.GuiSliderHandle[float]] = {}
        for name, label, hi, step, what in _GAINS:
            ref = float(getattr(paper, name))
            value = float(getattr(p, name))
            top = max(hi, value)
            self.gains[name] = gui.add_slider(label, 0.0, top, step, value, hint=f"{what} paper: {ref:g}",
                                              marks=((0.0, "0"), (ref, "paper"), (top, f"{top:g}")))
        self.beta, self.zeta = self.gains["beta"], self.gains["zeta"]
        self.rho_acc, self.rho_mag = self.gains["rho_acc"], self.gains["rho_mag"]
        self.eps_acc, self.eps_mag = self.gains["eps_acc"], self.gains["eps_mag"]
        dip = math.degrees(p.eps_dip) if p.eps_dip is not None else 5.0
        self.dip_test = gui.add_checkbox("Dip test", p.eps_dip is not None,
                                         hint="also reject the magnetometer when its dip angle differs from "
                                              "the reference dip by more than the threshold (§3.5)")
        self.dip_threshold = gui.add_slider("Dip threshold (°)", 0.5, max(30.0, dip), 0.5, dip)
        self.soft_floor = gui.add_slider("Soft floor (°)", 0.0, max(10.0, math.degrees(p.delta_floor)), 0.1,
                                         math.degrees(p.delta_floor),
                                         hint="errors below the floor are corrected proportionally instead "
                                              "of by a full step (§3.6); 0 = the printed Δ/‖Δ‖")
        self.bias_freeze = gui.add_checkbox("Bias freeze while rejected", p.bias_freeze,
                                            hint="do not learn gyro bias on samples where a sensor is "
                                                 "rejected (§3.7)")
        self.heading_only = gui.add_checkbox("Heading-only magnetometer", p.mag_correction == "heading_only",
                                             hint="the magnetometer may only turn the estimate about the "
                                                  "vertical; tilt comes from the accelerometer alone (§3.3)")
        self.dip_adaptive = gui.add_checkbox("Dip-adaptive magnetic reference", p.mag_ref == "dip_adaptive",
                                             hint="reference heading from initialisation, dip from the "
                                                  "current sample (§3.3)")
        self.proportional = gui.add_checkbox("Proportional correction", p.correction == "proportional",
                                             hint="correct tilt and heading in proportion to their errors, "
                                                  "each rate capped at 2β, instead of a fixed 2β step")
        self.k_tilt = gui.add_slider("Tilt gain (1/s)", 0.0, max(5.0, p.k_tilt), 0.05, p.k_tilt,
                                     hint="how fast the accelerometer pulls the tilt (proportional mode)")
        self.k_heading = gui.add_slider("Heading gain (1/s)", 0.0, max(1.0, p.k_heading), 0.01, p.k_heading,
                                        hint="how fast the magnetometer turns the heading (proportional)")
        self.acc_lowpass = gui.add_slider("Accelerometer low-pass (s)", 0.0, max(10.0, p.acc_lowpass), 0.1,
                                          p.acc_lowpass,
                                          hint="time constant of the accelerometer low-pass in a "
                                               "gyro-propagated frame; 0 uses each raw sample")
        self.bias_at_rest = gui.add_checkbox("Bias learned at rest only", p.bias_rule == "rest",
                                             hint="learn the gyro bias from the gyro itself while the sensor "
                                                  "is at rest, instead of the paper's integrator (eq. 19)")
        self.reset_paper = gui.add_button("Reset to paper values",
                                          hint="β, ζ, ρ and ε back to the paper's values (the mode stays)")
        self.reset_filter = gui.add_button("Reset filter",
                                           hint="restart both filters: initialise again from a still window")
        self.filter_feedback = gui.add_markdown("")
        self._show_options()

        for name in self.gains:
            self._on(self.gains[name], self._gain_action(name))
        self._on(self.mode, lambda: self._change(preset_fields(self.mode.value)))
        self._on(self.dip_test, lambda: self._change(
            {"eps_dip": math.radians(self.dip_threshold.value) if self.dip_test.value else None}))
        self._on(self.dip_threshold, lambda: self._change(
            {"eps_dip": math.radians(self.dip_threshold.value)} if self.dip_test.value else {}))
        self._on(self.soft_floor, lambda: self._change({"delta_floor": math.radians(self.soft_floor.value)}))
        self._on(self.bias_freeze, lambda: self._change({"bias_freeze": bool(self.bias_freeze.value)}))
        self._on(self.heading_only, lambda: self._change(
            {"mag_correction": "heading_only" if self.heading_only.value else "full"}))
        self._on(self.dip_adaptive, lambda: self._change(
            {"mag_ref": "dip_adaptive" if self.dip_adaptive.value else "fixed"}))
        self._on(self.proportional, lambda: self._change(
            {"correction": "proportional" if self.proportional.value else "fixed"}))
        self._on(self.k_tilt, lambda: self._change({"k_tilt": float(self.k_tilt.value)}))
        self._on(self.k_heading, lambda: self._change({"k_heading": float(self.k_heading.value)}))
        self._on(self.acc_lowpass, lambda: self._change({"acc_lowpass": float(self.acc_lowpass.value)}))
        self._on(self.bias_at_rest, lambda: self._change(
            {"bias_rule": "rest" if self.bias_at_rest.value else "eq19"}))
        self._on(self.linked, self._on_linked)
        self._on(self.sensor_select, self._on_sensor)
        self._on_click(self.reset_paper, self._reset_paper)
        self._on_click(self.reset_filter, self._reset_filter)

    def _gain_action(self, name: str) -> Callable[[], None]:
        return lambda: self._change({name: float(self.gains[name].value)})

    @staticmethod
    def _sensor_choices(snap: Snapshot) -> tuple[str, ...]:
        names = {UPPER: "sensor 0", FORE: "sensor 1"} | {sid: v.name for sid, v in snap.sensors.items()}
        return tuple(f"{sid}: {name}" for sid, name in sorted(names.items()))

    def _target(self) -> int | None:
        """Which sensor the filter controls edit: ``None`` for both (linked)."""
        return None if self.linked.value else _sensor_id(self.sensor_select.value)

    def _params_for(self, target: int | None) -> AgofParams:
        if target is None:
            return self._shared
        return self._per_sensor.get(target) or self.pipeline.params(target)

    def _target_name(self, target: int | None) -> str:
        if target is None:
            return "both sensors"
        return next((c.split(": ", 1)[-1] for c in self.sensor_select.options if _sensor_id(c) == target),
                    f"sensor {target}")

    def _change(self, changes: dict[str, object], note: str = "") -> None:
        """Build new parameters from the current ones; refuse (and restore the controls) on ValueError."""
        if not changes:
            return
        with self._lock:
            target = self._target()
            current = self._params_for(target)
            try:
                new = current.replace(**changes)
            except (ValueError, TypeError) as exc:
                self._set(self.filter_feedback, f"**Not applied:** {_md(exc)}")
                self._show_params(current)
                return
            if new == current:
                return
            if target is None:
                self._shared = new
                self._per_sensor = {sid: new for sid in self._per_sensor}
            else:
                self._per_sensor[target] = new
            self.pipeline.set_params(new, sensor=target)
            self._show_params(new)
            what = ", ".join(f"{k} = {v:g}" if isinstance(v, float) else f"{k} = {v}"
                             for k, v in changes.items())
            self._set(self.filter_feedback, f"{note}Applied to {_md(self._target_name(target))}: {_md(what)}")

    def _show_params(self, p: AgofParams) -> None:
        """Put every filter control to ``p`` without acting on it."""
        with self._quietly():
            for name, handle in self.gains.items():
                handle.value = float(getattr(p, name))
            self.mode.value = mode_of(p)
            self.dip_test.value = p.eps_dip is not None
            if p.eps_dip is not None:
                self.dip_threshold.value = math.degrees(p.eps_dip)
            self.soft_floor.value = math.degrees(p.delta_floor)
            self.bias_freeze.value = bool(p.bias_freeze)
            self.heading_only.value = p.mag_correction == "heading_only"
            self.dip_adaptive.value = p.mag_ref == "dip_adaptive"
            self.proportional.value = p.correction == "proportional"
            self.k_tilt.value, self.k_heading.value = p.k_tilt, p.k_heading
            self.acc_lowpass.value = p.acc_lowpass
            self.bias_at_rest.value = p.bias_rule == "rest"
        self._show_options()

    def _show_options(self) -> None:
        recommended = self.mode.value == "recommended"
        for h in (self.dip_test, self.dip_threshold, self.soft_floor, self.bias_freeze, self.heading_only,
                  self.dip_adaptive, self.proportional, self.k_tilt, self.k_heading, self.acc_lowpass,
                  self.bias_at_rest):
            h.visible = recommended

    def _on_linked(self) -> None:
        with self._lock:
            self.sensor_select.visible = not self.linked.value
            if not self.linked.value:
                self._show_params(self._params_for(self._target()))
                self._set(self.filter_feedback, f"Parameters per sensor: editing "
                                                f"{_md(self._target_name(self._target()))}.")
                return
            shown = self._params_for(_sensor_id(self.sensor_select.value))
            self._shared = shown
            self._per_sensor = {sid: shown for sid in self._per_sensor}
            self.pipeline.set_params(shown, sensor=None)
            self._show_params(shown)
            source = self._target_name(_sensor_id(self.sensor_select.value))
            self._set(self.filter_feedback, f"Linked: {_md(source)}'s parameters now apply to both sensors.")

    def _on_sensor(self) -> None:
        with self._lock:
            target = self._target()
            self._show_params(self._params_for(target))
            self._set(self.filter_feedback, f"Editing {_md(self._target_name(target))}.")

    def _reset_paper(self) -> None:
        paper = AgofParams.paper()
        self._change({name: float(getattr(paper, name)) for name in self.gains}, note="Paper values. ")

    def _reset_filter(self) -> None:
        self.pipeline.reset_filters()
        self._set(self.filter_feedback, "Filters reset: they initialise again from the next still second.")

    # --- Calibration -------------------------------------------------------------------------------
    def _build_calibration(self, gui: viser.GuiApi) -> None:
        self.facing = gui.add_number("Facing (° compass)", float(self.pipeline.facing), min=0.0, max=360.0,
                                     step=1.0, hint="the direction the subject faces during the N-pose: "
                                                    "0 = north, 90 = east")
        self.npose = gui.add_button("N-pose calibration",
                                    hint="3 s to get into the pose (stand, arm hanging, palm forward), then "
                                         "2 s holding still")
        self.calibration_status = gui.add_markdown("not calibrated: calibrate first (N-pose)")
        gui.add_markdown(f"_{_md(LIMITATION)}_")
        self.cal_sensor = gui.add_dropdown("Calibrate sensor", ("0: sensor 0", "1: sensor 1"),
                                           hint="which sensor the gyro-bias and magnetometer steps use")
        self.gyro_bias = gui.add_button("Gyro bias (hold still 3 s)",
                                        hint="put the sensor down and keep it still; restarts if it moves")
        self.mag_start = gui.add_button("Magnetometer: collect",
                                        hint="rotate the sensor slowly through every direction (figure 8s)")
        self.mag_fit = gui.add_button("Magnetometer: fit and save",
                                      hint="needs ≥ 85 % coverage, a 22–67 µT field and < 5 % fit error")
        self.sensor_cal_cancel = gui.add_button("Cancel sensor calibration")
        self.sensor_cal_status = gui.add_markdown("")
        self._on_click(self.gyro_bias, lambda: self.pipeline.start_sensor_calibration(
            "gyro_bias", _sensor_id(self.cal_sensor.value)))
        self._on_click(self.mag_start, lambda: self.pipeline.start_sensor_calibration(
            "magnetometer", _sensor_id(self.cal_sensor.value)))
        self._on_click(self.mag_fit, lambda: self.pipeline.finish_sensor_calibration())
        self._on_click(self.sensor_cal_cancel, lambda: self.pipeline.finish_sensor_calibration(cancel=True))
        self.save_calibrations = gui.add_button("Save sensor calibrations",
                                                hint=f"one JSON file per sensor in {self.calibrations}: the "
                                                     "gyro bias the filter has learned")
        self.load_calibrations = gui.add_button("Load sensor calibrations",
                                                hint=f"read the files in {self.calibrations} and apply them "
                                                     "by sensor name")
        self.calibration_feedback = gui.add_markdown("")
        self._on_click(self.npose, self._npose)
        self._on_click(self.save_calibrations, self._save_calibrations)
        self._on_click(self.load_calibrations, self._load_calibrations)

    def _npose(self) -> None:
        facing = self.facing.value
        if not isinstance(facing, int | float) or not math.isfinite(facing):
            self._set(self.calibration_feedback, f"**Not started:** facing must be a number of degrees, "
                                                 f"not {facing!r}")
            return
        self.pipeline.calibrate_npose(countdown=3.0, duration=2.0, facing=float(facing) % 360.0)
        self._set(self.calibration_feedback, f"N-pose requested, facing {float(facing) % 360.0:.0f}°: "
                                             "get into the pose.")

    def _save_calibrations(self) -> None:
        snap = self.pipeline.snapshot()
        saved, problems = [], []
        for sid, view in sorted(snap.sensors.items()):
            if not view.initialised:
                problems.append(f"{view.name}: filter not initialised yet")
                continue
            base = self._applied.get(view.name) or SensorCalibration.identity(view.name, sid)
            try:
                cal = base.with_gyr_bias(np.asarray(base.gyr_bias) + np.asarray(view.bias))
                cal = dataclasses.replace(cal, quality={**cal.quality, "gyr_bias_from": "AGOF estimate"})
                saved.append(cal.save(self.calibrations).name)
            except (CalibrationError, OSError) as exc:
                problems.append(str(exc))
        text = f"Saved {', '.join(saved)} in {self.calibrations}." if saved else "Nothing saved."
        if problems:
            text += " " + "; ".join(problems)
        self._set(self.calibration_feedback, _md(text))

    def _load_calibrations(self) -> None:
        try:
            loaded = load_calibrations(self.calibrations)
        except CalibrationError as exc:
            self._set(self.calibration_feedback, "**Not loaded:** " + "; ".join(_md(r) for r in exc.reasons))
            return
        if not loaded:
            self._set(self.calibration_feedback, f"No calibration files in {_md(self.calibrations)}.")
            return
        self._loaded = self._applied = dict(loaded)
        self.pipeline.set_calibrations(dict(loaded))
        self._set(self.calibration_feedback, f"Loaded and applied {_md(', '.join(sorted(loaded)))} (the "
                                             "filters restart).")

    # --- Recording ---------------------------------------------------------------------------------
    def _build_recording(self, gui: viser.GuiApi) -> None:
        self.record_name = gui.add_text("Recording name", time.strftime("session-%Y%m%d-%H%M%S"),
                                        hint=f"letters, digits, spaces, '-', '_', '.'; saved as <name>.csv "
                                             f"in {self.pipeline.recordings}")
        self.record_start = gui.add_button("Start recording", color="red")
        self.record_stop = gui.add_button("Stop recording")
        self.recording_status = gui.add_markdown("not recording")
        self.recording_feedback = gui.add_markdown("")
        self._on_click(self.record_start, self._start_recording)
        self._on_click(self.record_stop, self._stop_recording)
        self.export_format = gui.add_dropdown("Export as", EXPORT_FORMATS, initial_value="sto",
                                              hint="sto: OpenSense orientations; csv / mot: joint angles; "
                                                   "bvh: the two-segment chain")
        self.export_units = gui.add_dropdown("BVH units", ("m", "cm"), initial_value="m")
        self.export = gui.add_button("Export", hint="the recording on the timeline, else the last one "
                                                    f"recorded; written into {self.pipeline.recordings}")
        self.export_feedback = gui.add_markdown("")
        self._on_click(self.export, self._export)

    def _start_recording(self) -> None:
        try:
            path = self.pipeline.start_recording(self.record_name.value)
        except ValueError as exc:
            self._set(self.recording_feedback, f"**Not recording:** {_md(exc)}")
            return
        self._set(self.recording_feedback, f"Recording to {_md(path.name)}.")

    def _stop_recording(self) -> None:
        self.pipeline.stop_recording()
        self._set(self.recording_feedback, "Recording stopped.")

    def _export(self) -> None:
        """Export the replayed or last recording; the file goes next to it when that is inside the
        recordings folder, else into the recordings folder (the GUI writes nowhere else)."""
        snap = self.pipeline.snapshot()
        info = self.pipeline.recording_info()
        source = Path(snap.timeline.path) if snap.timeline is not None else (
            info.paths.raw if info is not None else None)
        if source is None:
            self._set(self.export_feedback, "**Nothing to export:** record a session or open one on the "
                                            "timeline first.")
            return
        folder = self.pipeline.recordings.resolve()
        out = None if source.resolve().parent == folder else folder
        notes: list[str] = []
        try:
            folder.mkdir(parents=True, exist_ok=True)
            path = export_session(source, self.export_format.value, out, units=self.export_units.value,
                                  log=notes.append)
        except (ValueError, OSError) as exc:
            self._set(self.export_feedback, f"**Not exported:** {_md(exc)}")
            return
        self._set(self.export_feedback, f"Exported {_md(path.name)} into {_md(path.parent)}."
                  + "".join(f"\n\n{_md(n)}" for n in notes[-3:]))

    # --- Plots -------------------------------------------------------------------------------------
    def _build_plots(self, gui: viser.GuiApi) -> None:
        def chart(title: str, labels: tuple[str, ...]) -> viser.GuiUplotHandle:
            empty = np.zeros(0)
            series: list[viser.uplot.Series] = [{"label": "t (s)"}]
            series += [{"label": lab, "stroke": _COLOURS[i % len(_COLOURS)], "width": 1.5, "spanGaps": False}
                       for i, lab in enumerate(labels)]
            return gui.add_uplot((empty,) * (len(labels) + 1), tuple(series), title=title, aspect=1.6,
                                 scales={"x": {"time": False, "range": (-10.0, 0.0)}})

        names = {UPPER: "upper arm", FORE: "forearm"}
        # (handle, history keys, offset added to each series)
        self._charts: list[tuple[viser.GuiUplotHandle, tuple[str, ...], tuple[float, ...]]] = []
        self.plot_angles = chart("Joint angles (°)", ("elbow flexion", "shoulder elevation"))
        self._charts.append((self.plot_angles, ("elbow_flexion", "shoulder_elevation"), (0.0, 0.0)))
        self.plot_euler: dict[int, viser.GuiUplotHandle] = {}
        for sid, name in names.items():
            self.plot_euler[sid] = chart(f"{name} sensor: roll, pitch, yaw (°)", ("roll", "pitch", "yaw"))
            self._charts.append((self.plot_euler[sid], (f"roll_{sid}", f"pitch_{sid}", f"yaw_{sid}"),
                                 (0.0, 0.0, 0.0)))
        self.plot_bias = chart("Gyro-bias estimate ‖ω_b‖ (°/s)", tuple(names.values()))
        self._charts.append((self.plot_bias, tuple(f"bias_{sid}" for sid in names), (0.0, 0.0)))
        flags = [(f"{kind}_rej_{sid}", f"{kind} rejected, {name}") for kind in ("acc", "mag")
                 for sid, name in names.items()]
        self.plot_rejected = chart("Rejected (stacked: each line steps up by 0.8 when rejected)",
                                   tuple(label for _, label in flags))
        self._charts.append((self.plot_rejected, tuple(key for key, _ in flags),
                             tuple(float(i) for i in range(len(flags)))))

    def _update_plots(self, snap: Snapshot) -> None:
        t = snap.history.get("t")
        if t is None or len(t) < 2:
            return
        step = max(1, math.ceil(len(t) / PLOT_POINTS))
        x = t[::-1][::step][::-1] - t[-1]  # decimated from the newest sample, in s before it
        n = len(t)
        for handle, keys, offsets in self._charts:
            columns = [x]
            for key, offset in zip(keys, offsets, strict=True):
                y = snap.history.get(key)
                full = np.full(n, math.nan)
                if y is not None and len(y):
                    m = min(n, len(y))
                    full[n - m:] = y[len(y) - m:]
                if offset:
                    full = offset + 0.8 * full
                columns.append(full[::-1][::step][::-1])
            handle.data = tuple(columns)

    # --- refresh ------------------------------------------------------------------------------------
    def refresh(self, snap: Snapshot) -> None:
        """Show ``snap``: status, readouts, calibration and recording state, messages; plots at 4 Hz."""
        now = time.monotonic()
        self._set(self.status, self._status_text(snap, now))
        self._refresh_timeline(snap)
        self._refresh_sensor_choices(snap)
        state = "calibrated" if snap.calibrated else "not calibrated: calibrate first (N-pose)"
        self._set(self.calibration_status, f"**{state}**"
                  + (f"\n\n{_md(snap.calibration_state)}" if snap.calibration_state else ""))
        self._set(self.recording_status, f"**Recording:** {_md(snap.recording)}" if snap.recording
                  else "not recording")
        self._set(self.sensor_cal_status, _md(snap.sensor_calibration_state) + (
            f"\n\napplied: {_md(', '.join(snap.calibrations))}" if snap.calibrations else ""))
        choices = self._sensor_choices(snap)
        if choices != tuple(self.cal_sensor.options):
            with self._lock, self._quietly():
                self.cal_sensor.options = choices
        self._set(self.readouts, self._readout_text(snap))
        shown = snap.messages[-MESSAGES_SHOWN:]
        self._set(self.messages, "\n".join(f"- {_md(m)}" for m in shown) if shown else "no messages yet")
        if now - self._last_plot >= PLOT_PERIOD and snap.seq != self._plot_seq:
            self._last_plot, self._plot_seq = now, snap.seq
            self._update_plots(snap)

    def _refresh_sensor_choices(self, snap: Snapshot) -> None:
        choices = self._sensor_choices(snap)
        if choices == tuple(self.sensor_select.options):
            return
        with self._lock, self._quietly():
            keep = _sensor_id(self.sensor_select.value)
            self.sensor_select.options = choices
            self.sensor_select.value = next((c for c in choices if _sensor_id(c) == keep), choices[0])

    @staticmethod
    def _readout_text(snap: Snapshot) -> str:
        lines = []
        if not snap.calibrated or not snap.angles:
            lines.append("**calibrate first (N-pose)**")
        else:
            for key, label in _READOUTS:
                if key not in snap.angles:
                    continue
                value = _deg(snap.angles[key])
                if snap.unreliable.get(key, False):
                    lines.append(f"- **{label}** _{value}: unreliable near the gimbal lock_")
                else:
                    lines.append(f"- **{label}** {value}")
            lines.append("\nElevation is negative with the arm raised (ISB); pronation 0 = palm forward.")
        errors = [f"{_md(v.name)} {_deg(v.error_deg)}" for _, v in sorted(snap.sensors.items())
                  if v.error_deg is not None]
        if errors:
            lines.append("\n**Error against truth:** " + " · ".join(errors))
        return "\n".join(lines)
