"""The Messages folder: the pipeline's last few messages (source changes, re-filtering, saved files)."""

from __future__ import annotations

import viser

from agof_viz.pipeline import Snapshot
from agof_viz.viewer.panels.base import md, show

MESSAGES_SHOWN = 5


class MessagesPanel:
    def __init__(self, gui: viser.GuiApi) -> None:
        self.text = gui.add_markdown("no messages yet")

    def refresh(self, snap: Snapshot) -> None:
        shown = snap.messages[-MESSAGES_SHOWN:]
        show(self.text, "\n".join(f"- {md(m)}" for m in shown) if shown else "no messages yet")
