"""The viewer's control panel: five tabs (Live: source, readouts, messages; Tune: the filter beside what
its tests see; Calibrate; Record / Replay; Plots), one small class per folder.

One owner (design.md): the pipeline thread owns filter, limb and calibration state and writes every file.
The panel holds none of it: each control posts a request on the :class:`~agof_viz.pipeline.Pipeline`
(``change_params``, ``connect``, ``save_learned_bias``, ``export``, …) and :meth:`ControlPanel.refresh`
shows a snapshot; each folder's feedback line is the pipeline's answer (``Snapshot.feedback``), or a
refusal given at once for a value that cannot be a request.
"""

from __future__ import annotations

from pathlib import Path

import viser

from agof_viz.filters.fields import mode_of, preset_fields
from agof_viz.pipeline import Pipeline, Snapshot
from agof_viz.viewer.panels.base import Section
from agof_viz.viewer.panels.calibration import CalibrationPanel
from agof_viz.viewer.panels.compare import ComparePanel
from agof_viz.viewer.panels.disturbances import DisturbancesPanel
from agof_viz.viewer.panels.filter import FieldControl, FilterPanel
from agof_viz.viewer.panels.joint import JointPanel
from agof_viz.viewer.panels.messages import MessagesPanel
from agof_viz.viewer.panels.plots import PlotsPanel
from agof_viz.viewer.panels.readouts import ReadoutsPanel
from agof_viz.viewer.panels.recording import RecordingPanel
from agof_viz.viewer.panels.source import SourcePanel
from agof_viz.viewer.panels.timeline import TimelinePanel

LABEL_WIDTH_CSS = """<style>
/* viser's label column is 7.25 em less 0.64 em per folder level: 'Heading gain (1/s)' and half the
   Tune tab's labels wrapped there. One width for every level, wide enough for a label with its unit. */
div:has(> p.mantine-Text-root > label[for]) { width: 9em !important; }
/* the five tab titles in one row at 1600 px ("Plots" wrapped onto a second row) */
[role=tablist] { flex-wrap: nowrap !important; }
[role=tablist] > [role=tab] { padding-left: 0.45em !important; padding-right: 0.45em !important; }
</style>"""
"""A style for viser's control labels (viser has no setting for their width) and its tab row, sent as an HTML
element."""

__all__ = ["CalibrationPanel", "ControlPanel", "DisturbancesPanel", "FieldControl", "FilterPanel",
           "MessagesPanel", "PlotsPanel", "ReadoutsPanel", "RecordingPanel", "SourcePanel", "TimelinePanel",
           "mode_of", "preset_fields"]


class ControlPanel:
    """All folders of the viewer's GUI, wired to ``pipeline``: ``panel.source``, ``.timeline``, ``.filter``,
    ``.calibration``, ``.recording``, ``.readouts``, ``.plots``, ``.messages``.

    ``recordings`` is where relative replay names are looked up (default: the pipeline's recordings
    folder). ``calibrations`` is not used: the pipeline's calibrations folder is the one its requests
    read and write (kept so that callers written for the old panel still work)."""

    def __init__(self, server: viser.ViserServer, pipeline: Pipeline, recordings: Path | None = None,
                 calibrations: Path | None = None) -> None:
        del calibrations
        snap = pipeline.snapshot(history=False)
        gui = server.gui
        self.plots = PlotsPanel(pipeline)
        tabs = gui.add_tab_group()
        self.tabs = tabs
        self.live_tab = tabs.add_tab("Live", icon=viser.Icon.ACTIVITY)
        with self.live_tab:
            with gui.add_folder("Source"):
                self.source = SourcePanel(gui, pipeline, snap, Path(recordings or pipeline.recordings))
            with gui.add_folder("Readouts"):
                self.readouts = ReadoutsPanel(gui)
            with gui.add_folder("Elbow constraint"):
                self.joint = JointPanel(gui, pipeline, snap)
            with gui.add_folder("Simulator disturbances", expand_by_default=False):
                self.disturbances = DisturbancesPanel(gui, pipeline, snap)
            with gui.add_folder("Messages"):
                self.messages = MessagesPanel(gui)
        with tabs.add_tab("Tune", icon=viser.Icon.ADJUSTMENTS):
            with gui.add_folder("Filter"):
                self.filter = FilterPanel(gui, pipeline, snap)
            with gui.add_folder("A/B comparison", expand_by_default=False):
                self.compare = ComparePanel(gui, pipeline, snap)
            with gui.add_folder("What the tests see"):
                self.plots.build_tuning(gui)
        with tabs.add_tab("Calibrate", icon=viser.Icon.TARGET):
            self.calibration = CalibrationPanel(gui, pipeline, snap)
        with tabs.add_tab("Record / Replay", icon=viser.Icon.PLAYER_RECORD):
            with gui.add_folder("Timeline"):
                self.timeline = TimelinePanel(gui, pipeline)
            with gui.add_folder("Recording"):
                self.recording = RecordingPanel(gui, pipeline, snap)
        with tabs.add_tab("Plots", icon=viser.Icon.CHART_LINE):
            self.plots.build_overview(gui)
        self.label_style = gui.add_html(LABEL_WIDTH_CSS)  # outside the tabs: in force whichever is open
        self.sections: tuple[Section, ...] = (self.source, self.timeline, self.filter, self.calibration,
                                              self.recording, self.readouts, self.disturbances, self.compare,
                                              self.plots, self.messages, self.joint)

    def refresh(self, snap: Snapshot) -> None:
        """Show ``snap`` (taken without history: the plots read theirs at ≤ 4 Hz)."""
        for section in self.sections:
            section.refresh(snap)
