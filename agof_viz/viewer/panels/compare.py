"""The A/B comparison folder: a second filter on the same samples (AGOF's paper mode, or vqf or Madgwick
from the ``peers`` extra) beside the settings being tuned, drawn as a second ghost arm, with the angle
between the two estimates per sensor — so a slider's effect shows against a fixed reference even where the
source has no truth. On a replayed recording the second filter runs over the whole recording and shows at
the playhead. Only the filters whose package is installed are offered (:func:`compare_choices`)."""

from __future__ import annotations

import viser

from agof_viz.pipeline import Pipeline, Snapshot, compare_choices
from agof_viz.viewer.panels.base import Feedback, deg, md, on_change, show

NONE = "none"


class ComparePanel:
    """``Compare with`` (none or an installed filter of :func:`compare_choices`) and the angles between
    the estimates."""

    def __init__(self, gui: viser.GuiApi, pipeline: Pipeline, snap: Snapshot) -> None:
        self.pipeline = pipeline
        self._modes = {label: mode for mode, label in compare_choices().items()}
        self.choice = gui.add_dropdown("Compare with", (NONE, *self._modes), initial_value=NONE,
                                       hint="a second filter on the same samples (on a replay: over the "
                                            "whole recording), drawn as a teal wire arm; vqf and Madgwick "
                                            "need the peers extra")
        self.text = gui.add_markdown("")
        self.feedback = Feedback(gui, "filter", snap)
        on_change(self.choice, self._choose)

    def _choose(self) -> None:
        self.pipeline.set_compare(self._modes.get(self.choice.value))
        self.feedback.asked()

    def refresh(self, snap: Snapshot) -> None:
        angles = [f"{md(v.name)} {deg(v.compare_deg)}" for _, v in sorted(snap.sensors.items())
                  if v.compare_deg is not None]
        show(self.text, "**Angle between the two estimates:** " + " · ".join(angles) if angles else "")
        self.feedback.refresh(snap, context=snap.run)  # a replay's A/B line ends with the replay
