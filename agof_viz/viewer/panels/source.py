"""The Source folder: what to read (simulator, a board on a port or URL, two boards, a recording) and how
it is doing (rates, drops, errors). Bad input is refused where it is typed, with the reason; a good one
becomes :meth:`Pipeline.connect`, whose answer the folder shows."""

from __future__ import annotations

import math
from pathlib import Path

import viser

from agof_viz.pipeline import Pipeline, SensorView, Snapshot
from agof_viz.recordings.raw import is_recording_path
from agof_viz.sources import is_simulator_url
from agof_viz.sources.serial_source import list_serial_ports
from agof_viz.sources.source import SensorStats
from agof_viz.viewer.panels.base import Feedback, md, on_change, on_click, on_upload, quietly, show

KINDS = ("simulator", "serial", "replay")
NO_RECORDING = "(no recordings yet)"
WIRE_FORMATS = ("auto", "marg", "motioncal", "ximu3")
SIMULATOR_URL = "sim://arm"
NO_PORT = "(none found: type one below)"


def _kind(url: str) -> str:
    return "simulator" if is_simulator_url(url) else "replay" if is_recording_path(url) else "serial"


class SourcePanel:
    """Source kind, port or URL, baud, format, replay file, Connect/Disconnect and the status."""

    def __init__(self, gui: viser.GuiApi, pipeline: Pipeline, snap: Snapshot, recordings: Path) -> None:
        self.pipeline = pipeline
        self.recordings = recordings
        url = snap.source_url or SIMULATOR_URL
        kind = _kind(url)
        self.source_kind = gui.add_dropdown("Source kind", KINDS, initial_value=kind,
                                            hint="simulator: the simulated arm; serial: a board on a port "
                                                 "or pyserial URL; replay: a recording")
        self.port = gui.add_dropdown("Port", self._port_choices(), hint="ports the operating system lists")
        ports = url.split(" + ") if kind == "serial" else [""]
        self.port_text = gui.add_text("Port or URL", ports[0],
                                      hint="overrides the list when filled: a path (/dev/ttyUSB0, COM3, a "
                                           "pseudo-terminal) or a pyserial URL such as "
                                           "socket://127.0.0.1:5555; two boards (one sensor each): two "
                                           "ports separated by a comma, upper arm first")
        self.second_port = gui.add_text("Forearm board (second port)", ports[1] if len(ports) > 1 else "",
                                        hint="for boards that send one sensor each (x-IMU3, MotionCal): the "
                                             "forearm's port; the first port is then the upper arm's")
        self.swap_ports = gui.add_button("Swap upper arm / forearm boards",
                                         hint="exchange the two ports (then Connect)")
        self.refresh_ports = gui.add_button("Refresh ports", hint="list the serial ports again")
        self.baud = gui.add_number("Baud", 115200, min=1, step=1, hint="serial speed in bit/s (115200 usual)")
        self.wire_format = gui.add_dropdown("Format", WIRE_FORMATS, initial_value="auto",
                                            hint="wire format; auto detects $MARG, MotionCal Raw: and x-IMU3")
        self.replay_choice = gui.add_dropdown("Recordings", self._recording_choices(),
                                              hint=f"the recordings in {recordings} (newest first): "
                                                   "choosing one fills the field below")
        self.replay_file = gui.add_text("Replay file", url if kind == "replay" else "",
                                        hint=f"a recording name in {recordings} (e.g. trial-1.csv), a "
                                             "BROAD trial or an absolute path; it opens on the Timeline; "
                                             "only read, never written")
        # in a folder of its own: viser's upload button does not hide itself (its `visible` is ignored),
        # a folder does, so it shows for replay only
        self.upload_folder = gui.add_folder("From this computer", visible=kind == "replay")
        with self.upload_folder:
            self.upload = gui.add_upload_button("Upload a recording",
                                                hint=f"a small recording (.csv, .mat, .hdf5, ≤ 50 MB) from "
                                                     f"this computer, saved into {recordings} and then "
                                                     "chosen here")
        self._uploaded = pipeline.uploaded()
        self.connect = gui.add_button("Connect", color="green")
        self.disconnect = gui.add_button("Disconnect")
        self.feedback = Feedback(gui, "source", snap)
        self.status = gui.add_markdown(self._status_text(snap))
        self._show_fields()
        on_change(self.source_kind, self._show_fields)
        on_change(self.replay_choice, self._choose_recording)
        on_upload(self.upload, self._upload)
        on_click(self.refresh_ports, self._refresh_ports)
        on_click(self.swap_ports, self._swap_ports)
        on_click(self.connect, self._connect)
        on_click(self.disconnect, self._disconnect)

    def refresh(self, snap: Snapshot) -> None:
        show(self.status, self._status_text(snap))
        self.feedback.refresh(snap)
        uploaded = self.pipeline.uploaded()
        if uploaded != self._uploaded:  # a new upload is saved: offer it, ready to Connect
            self._uploaded = uploaded
            with quietly():
                self.replay_choice.options = self._recording_choices()
                if uploaded in self.replay_choice.options:
                    self.replay_choice.value = self.replay_file.value = uploaded

    # --- requests ----------------------------------------------------------------------------------
    @staticmethod
    def _port_choices() -> tuple[str, ...]:
        try:
            ports = tuple(p.device for p in list_serial_ports())
        except Exception:  # a broken port enumeration must not break the panel
            ports = ()
        return ports or (NO_PORT,)

    def _show_fields(self) -> None:
        kind = self.source_kind.value
        for h in (self.port, self.port_text, self.second_port, self.swap_ports, self.refresh_ports, self.baud,
                  self.wire_format):
            h.visible = kind == "serial"
        self.replay_file.visible = self.replay_choice.visible = self.upload_folder.visible = kind == "replay"
        if kind == "replay":
            with quietly():
                self.replay_choice.options = choices = self._recording_choices()
                if not self.replay_file.value.strip() and choices[0] != NO_RECORDING:
                    self.replay_file.value = choices[0]  # the newest, ready to Connect

    def _refresh_ports(self) -> None:
        choices = self._port_choices()
        with quietly():
            self.port.options = choices
        found = ", ".join(c for c in choices if c != NO_PORT) or "none (type a path or URL below)"
        self.feedback.note(f"Ports: {md(found)}")

    def _baud(self) -> int:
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
            there = [c for c in self._recording_choices() if c != NO_RECORDING]
            hint = f"; recordings there: {', '.join(there[:8])}" if there else ""
            raise ValueError(f"no such recording: {path}{hint}")
        return path

    def _recording_choices(self) -> tuple[str, ...]:
        """Replayable recordings of the folder: sessions' raw CSVs and BROAD trials, not a session's own
        .estimates/.angles files."""
        try:
            files = [p for p in self.recordings.iterdir() if p.is_file() and is_recording_path(str(p))
                     and not p.name.lower().endswith((".estimates.csv", ".angles.csv", "_angles.csv"))]
        except OSError:
            files = []
        files.sort(key=lambda p: p.stat().st_mtime, reverse=True)
        return tuple(p.name for p in files[:50]) or (NO_RECORDING,)

    def _upload(self) -> None:
        file = self.upload.value
        if file is None:
            return
        self.pipeline.upload_recording(file.name, file.content)
        self.feedback.asked()

    def _choose_recording(self) -> None:
        if self.replay_choice.value != NO_RECORDING:
            with quietly():
                self.replay_file.value = self.replay_choice.value

    def _swap_ports(self) -> None:
        first = self.port_text.value.strip() or (self.port.value if self.port.value != NO_PORT else "")
        with quietly():
            self.port_text.value, self.second_port.value = self.second_port.value.strip(), first
        self.feedback.note(f"Upper arm: {md(self.port_text.value or 'none')} · forearm: "
                           f"{md(self.second_port.value or 'none')} (Connect to use them)")

    def _serial_url(self) -> str | list[str]:
        typed = [p.strip() for p in (*self.port_text.value.split(","), self.second_port.value) if p.strip()]
        if len(typed) > 2:
            raise ValueError("at most two boards: one for the upper arm, one for the forearm")
        if typed:
            return typed[0] if len(typed) == 1 else typed
        if self.port.value == NO_PORT:
            raise ValueError("choose a port in the list or type a path or pyserial URL")
        return self.port.value

    def _connect(self) -> None:
        kind = self.source_kind.value
        options: dict[str, object] = {}
        try:
            if kind == "simulator":
                url: str | list[str] = SIMULATOR_URL
            elif kind == "serial":
                url = self._serial_url()
                options = {"format": self.wire_format.value, "baud": self._baud()}
            else:
                url = str(self._replay_path(self.replay_file.value))
        except ValueError as exc:
            self.feedback.note(f"**Not connected:** {md(exc)}")
            return
        self.pipeline.connect(url, **options)  # the pipeline adds the sensor calibrations in force
        self.feedback.asked()

    def _disconnect(self) -> None:
        self.pipeline.disconnect()
        self.feedback.asked()

    # --- status ------------------------------------------------------------------------------------
    @staticmethod
    def _rate(s: SensorStats, view: SensorView | None) -> str:
        """The received rate, or, once the pipeline finds the sensor stale (``Pipeline.stale_after``), how
        long nothing came: never the old rate (the source's rate only updates on arrivals)."""
        if s.received == 0:
            return "no data yet"
        if view is not None and view.stale:
            return f"**stale (no data for {view.age:.1f} s)**"
        return f"{s.rate_hz:.1f} Hz"

    def _status_text(self, snap: Snapshot) -> str:
        st = snap.stats
        if st is None and snap.timeline is not None:
            return (f"**Source:** {md(snap.timeline.path)} · state **replaying on the Timeline** · "
                    f"{len(snap.sensors)} sensor(s), {snap.processed} samples")
        if st is None:
            text = "**Source:** none · state **disconnected**"
            last = next((m for m in reversed(snap.messages)
                         if m.startswith(("reading ", "cannot open ", "disconnected from "))), "")
            if last.startswith("cannot open "):
                text += f"\n\nLast error: {md(last)}"
            return text
        parts = [f"**Source:** {md(st.url)} · format {md(st.format)} · state **{st.state}**"]
        if len(st.boards) > 1:  # each board's own state: one may stream while the other is gone
            parts.append("Boards: " + " · ".join(f"{md(url)} **{state}**" for url, state in st.boards))
        if st.last_error:
            parts.append(f"Last error: {md(st.last_error)}")
        parts.append(f"Unattributed: checksum {st.checksum_errors} + parse {st.parse_errors} errors · "
                     f"ignored {st.ignored_lines} lines · overflow {st.overflow} · "
                     f"reconnects {st.reconnects}")
        rows = [f"- **{md(s.name)}** (sensor {sid}): {self._rate(s, snap.sensors.get(sid))} · "
                f"received {s.received} · "
                f"dropped {s.dropped} · errors: checksum {s.checksum_errors} + parse {s.parse_errors}"
                + (f" · last error: {md(s.last_error)}" if s.last_error else "")
                for sid, s in st.sensors.items()]
        return "\n\n".join(parts) + "\n\n" + ("\n".join(rows) if rows else "no samples yet")
