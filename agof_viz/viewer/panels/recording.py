"""The Recording folder: start and stop a session, and export the recording on the timeline (else the
last one recorded). Both are requests: the pipeline writes the files and answers in
``Snapshot.feedback['recording']`` and ``['export']``; a bad name is refused at once. A recording never
overwrites another: a taken name is recorded as the next free one (the answer says so), and after each
stop the name moves on to a new free one."""

from __future__ import annotations

import time

import viser

from agof_viz.export import FORMATS as EXPORT_FORMATS
from agof_viz.pipeline import Pipeline, Snapshot, recording_path
from agof_viz.recordings.format import EXPORTS, free_session, session_paths
from agof_viz.viewer.panels.base import Feedback, md, on_change, on_click, show

EXPORT_LABELS = {"opensense": "OpenSim bundle"}
"""The Export as dropdown's words for a format whose code is not what a user looks for."""


class RecordingPanel:
    """Recording name, Start/Stop, the state; Export as, BVH units (for bvh), Export and the answers."""

    def __init__(self, gui: viser.GuiApi, pipeline: Pipeline, snap: Snapshot) -> None:
        self.pipeline = pipeline
        folder = pipeline.recordings
        self.name = gui.add_text("Recording name", self.next_name(),
                                 hint=f"letters, digits, spaces, '-', '_', '.'; saved as <name>.csv in "
                                      f"{folder} (a taken name becomes <name>-2, …: never over another)")
        self._recording: str | None = snap.recording
        self.start = gui.add_button("Start recording", color="red")
        self.stop = gui.add_button("Stop recording")
        self.status = gui.add_markdown("not recording")
        self.feedback = Feedback(gui, "recording", snap)
        labels = tuple(EXPORT_LABELS.get(f, f) for f in EXPORT_FORMATS)
        self.export_format = gui.add_dropdown("Export as", labels, initial_value="sto",
                                              hint="sto: OpenSense orientations; csv / mot: joint angles; "
                                                   "bvh: the two-segment chain; OpenSim bundle: a folder "
                                                   "IMUPlacer and IMU IK run as given (--to opensense)")
        self.export_units = gui.add_dropdown("BVH units", ("m", "cm"), initial_value="m", visible=False,
                                             hint="the BVH file's length unit (shown for bvh only)")
        self.export = gui.add_button("Export", hint="the recording on the timeline, else the last one "
                                                    f"recorded; written into {folder / EXPORTS}")
        self.export_feedback = Feedback(gui, "export", snap)
        on_click(self.start, self._start)
        on_click(self.stop, self._stop)
        on_click(self.export, self._export)
        on_change(self.export_format, self._show_units)

    def export_choice(self) -> str:
        """The format the Export as dropdown names (its words are :data:`EXPORT_LABELS`')."""
        return {EXPORT_LABELS.get(f, f): f for f in EXPORT_FORMATS}[self.export_format.value]

    def _show_units(self) -> None:
        self.export_units.visible = self.export_choice() == "bvh"

    def next_name(self) -> str:
        """A new free session name: the time now, ``-2``, … when that is taken."""
        return free_session(recording_path(self.pipeline.recordings, time.strftime("session-%Y%m%d-%H%M%S"))
                            ).base.name

    def _name_taken(self) -> bool:
        try:
            return bool(session_paths(recording_path(self.pipeline.recordings, self.name.value)).taken())
        except ValueError:  # not a name the GUI takes: Start says why
            return False

    def _start(self) -> None:
        try:
            self.pipeline.start_recording(self.name.value)
        except ValueError as exc:
            self.feedback.note(f"**Not recording:** {md(exc)}")
            return
        self.feedback.asked()

    def _stop(self) -> None:
        self.pipeline.stop_recording()
        self.feedback.asked()

    def _export(self) -> None:
        self.pipeline.export(self.export_choice(), units=self.export_units.value)
        self.export_feedback.asked()

    def refresh(self, snap: Snapshot) -> None:
        if self._recording is not None and snap.recording != self._recording and self._name_taken():
            self.name.value = self.next_name()  # it stopped (or another began): a name typed since stays
        self._recording = snap.recording
        show(self.status, f"**Recording:** {md(snap.recording)}" if snap.recording else "not recording")
        self.feedback.refresh(snap, context=snap.run)  # "Saved …" holds until another source starts
        # "Nothing to export" or "Exported …" belong to the session of then: a start, a save, a new source
        # makes them stale
        self.export_feedback.refresh(snap, context=(snap.run, snap.recording))
