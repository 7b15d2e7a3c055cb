"""The Recording folder: start and stop a session, and export the recording on the timeline (else the
last one recorded). Both are requests: the pipeline writes the files and answers in
``Snapshot.feedback['recording']`` and ``['export']``; a bad name is refused at once."""

from __future__ import annotations

import time

import viser

from agof_viz.export import FORMATS as EXPORT_FORMATS
from agof_viz.pipeline import Pipeline, Snapshot
from agof_viz.viewer.panels.base import Feedback, md, on_click, show


class RecordingPanel:
    """Recording name, Start/Stop, the state; Export as, BVH units, Export and the answers."""

    def __init__(self, gui: viser.GuiApi, pipeline: Pipeline, snap: Snapshot) -> None:
        self.pipeline = pipeline
        folder = pipeline.recordings
        self.name = gui.add_text("Recording name", time.strftime("session-%Y%m%d-%H%M%S"),
                                 hint=f"letters, digits, spaces, '-', '_', '.'; saved as <name>.csv in "
                                      f"{folder}")
        self.start = gui.add_button("Start recording", color="red")
        self.stop = gui.add_button("Stop recording")
        self.status = gui.add_markdown("not recording")
        self.feedback = Feedback(gui, "recording", snap)
        self.export_format = gui.add_dropdown("Export as", EXPORT_FORMATS, initial_value="sto",
                                              hint="sto: OpenSense orientations; csv / mot: joint angles; "
                                                   "bvh: the two-segment chain")
        self.export_units = gui.add_dropdown("BVH units", ("m", "cm"), initial_value="m")
        self.export = gui.add_button("Export", hint="the recording on the timeline, else the last one "
                                                    f"recorded; written into {folder}")
        self.export_feedback = Feedback(gui, "export", snap)
        on_click(self.start, self._start)
        on_click(self.stop, self._stop)
        on_click(self.export, self._export)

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
        self.pipeline.export(self.export_format.value, units=self.export_units.value)
        self.export_feedback.asked()

    def refresh(self, snap: Snapshot) -> None:
        show(self.status, f"**Recording:** {md(snap.recording)}" if snap.recording else "not recording")
        self.feedback.refresh(snap)
        self.export_feedback.refresh(snap)
