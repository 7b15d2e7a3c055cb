"""The Timeline folder of a replayed recording: scrub, play/pause, speed, and the RMSE of the current
settings against the recording's truth. The playhead lives in the pipeline; the slider follows it."""

from __future__ import annotations

import math
from pathlib import Path

import viser

from agof_viz.pipeline import Pipeline, Snapshot
from agof_viz.recordings.player import PAPER_TABLE_I, SPEEDS
from agof_viz.viewer.panels.base import md, on_change, on_click, quietly, show, touched

NO_RECORDING = "no recording open: choose Source kind **replay**"


class TimelinePanel:
    """Time slider, Play/Pause, Speed and the score; disabled while the source is live."""

    def __init__(self, gui: viser.GuiApi, pipeline: Pipeline) -> None:
        self.pipeline = pipeline
        self.info = gui.add_markdown(NO_RECORDING)
        self.slider = gui.add_slider("Time (s)", 0.0, 1.0, 0.01, 0.0, disabled=True,
                                       hint="scrub to any time of the recording")
        self.play = gui.add_button("Play", disabled=True, hint="play or pause the recording")
        self.speed = gui.add_dropdown("Speed", tuple(f"{v:g}×" for v in SPEEDS), initial_value="1×",
                                      hint="playback speed (1× = real time)")
        self.score = gui.add_markdown("")
        on_change(self.slider, lambda: self.pipeline.seek(float(self.slider.value)))
        on_click(self.play, self._play_pause)
        on_change(self.speed, lambda: self.pipeline.set_speed(float(self.speed.value.rstrip("×"))))

    def _play_pause(self) -> None:
        tl = self.pipeline.snapshot(history=False).timeline
        if tl is not None:
            self.pipeline.play(not tl.playing)

    def refresh(self, snap: Snapshot) -> None:
        tl = snap.timeline
        with quietly():
            for h in (self.slider, self.play):
                h.disabled = tl is None
            shown_speed = f"{tl.speed:g}×" if tl is not None else "1×"  # a new source starts at 1×, at 0 s
            if self.speed.value != shown_speed and shown_speed in self.speed.options:
                self.speed.value = shown_speed
            if tl is None:
                show(self.info, NO_RECORDING)
                show(self.score, "")
                if self.slider.value != 0.0:
                    self.slider.value = 0.0
                if self.slider.max != 1.0:  # no recording: no end of one either
                    self.slider.max = 1.0
                return
            end = max(math.ceil(tl.duration * 100.0) / 100.0, 0.01)
            if self.slider.max != end:
                self.slider.max = end
            if abs(float(self.slider.value) - tl.t) > 0.005 and not touched(self.slider):
                self.slider.value = round(tl.t, 2)
            self.play.label = "Pause" if tl.playing else "Play"
        state = "playing" if tl.playing else "paused"
        show(self.info, f"**{md(Path(tl.path).name)}** · {tl.t:.2f} / {tl.duration:.2f} s · {state} at "
                        f"{tl.speed:g}× · whole recording re-filtered in {tl.refilter_seconds:.2f} s")
        if not tl.rmse:
            show(self.score, "no ground truth in this recording")
            return
        lo, hi = PAPER_TABLE_I
        rows = [f"- {md(snap.sensors[sid].name if sid in snap.sensors else f'sensor {sid}')}: **{v:.2f}°** "
                f"with these settings · {tl.paper_rmse.get(sid, math.nan):.2f}° in paper mode"
                for sid, v in sorted(tl.rmse.items())]
        show(self.score, "**RMSE against the recording's truth** (whole recording):\n" + "\n".join(rows)
             + f"\n\nThe paper's Table I: {lo}–{hi}° for AGOF.")
