"""The Calibration folder: the limb's N-pose, and the sensor calibrations (gyro bias, magnetometer, the
learned bias saved, the saved files loaded). Every button is a request; the pipeline owns the
calibrations, writes their files and answers in ``Snapshot.feedback['calibration']``."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from html import escape

import viser

from agof_viz.limb import LIMITATION
from agof_viz.pipeline import Pipeline, Snapshot
from agof_viz.viewer.panels.base import (
    Feedback,
    deg,
    md,
    on_click,
    sensor_choices,
    sensor_id,
    show,
    update_choices,
)

NOT_CALIBRATED = "not calibrated: calibrate first (N-pose)"
OVERLAY_AFTER = 4.0  # s the N-pose overlay stays up with its result
NPOSE_COUNTDOWN = 3.0  # s to get into the pose after the click
NPOSE_HOLD = 2.0  # s held still
NPOSE_STEPS = ("Stand upright, look ahead", "Arms hanging at your sides", "Palms facing forward")
NPOSE_FIGURE = """<svg class="agof-npose-figure" viewBox="0 0 220 420" role="img"
 aria-label="The N-pose: standing upright, arms hanging at the sides, palms facing forward">
 <g fill="none" stroke="#5b6270" stroke-width="22" stroke-linecap="round" stroke-linejoin="round">
  <line x1="110" y1="96" x2="110" y2="212"/>
  <line x1="110" y1="212" x2="88" y2="392"/><line x1="110" y1="212" x2="132" y2="392"/>
  <line x1="78" y1="104" x2="142" y2="104"/>
  <line x1="70" y1="110" x2="58" y2="196"/><line x1="58" y1="196" x2="52" y2="268"/>
  <line x1="150" y1="110" x2="162" y2="196"/><line x1="162" y1="196" x2="168" y2="268"/>
 </g>
 <circle cx="110" cy="52" r="30" fill="#5b6270"/>
 <g fill="#f2c27b" stroke="#8a6a3a" stroke-width="2">
  <ellipse cx="50" cy="290" rx="13" ry="20"/><ellipse cx="170" cy="290" rx="13" ry="20"/>
 </g>
 <g fill="#f0a020" stroke="#7a5200" stroke-width="2">
  <rect x="48" y="138" width="22" height="18" rx="3"/><rect x="42" y="222" width="22" height="18" rx="3"/>
 </g>
 <g font-family="sans-serif" font-size="15" fill="#333">
  <text x="2" y="326">palm</text><text x="2" y="343">forward</text>
 </g>
</svg>"""
"""The pose drawn from the front (the wearer's right arm on the viewer's left, with its two amber boards)."""
NPOSE_CSS = """<style>
.mantine-Modal-content:has(.agof-npose) { flex: 0 0 76vw !important; max-width: 76vw !important; }
.agof-npose { display: flex; align-items: center; gap: 4vw; min-height: 62vh; padding: 1vh 2vw; }
.agof-npose-figure { height: 58vh; flex: none; }
.agof-npose h1 { font-size: 64px; line-height: 1.1; margin: 0 0 0.4em 0; }
.agof-npose p { font-size: 36px; line-height: 1.3; margin: 0.2em 0; }
.agof-npose .agof-npose-detail { font-size: 32px; color: #b35c00; }
</style>"""
"""The overlay fills three quarters of the page's width, its words readable from 2 m (≥ 32 px)."""


def npose_html(heading: str, lines: tuple[str, ...] = NPOSE_STEPS, detail: str = "") -> str:
    """The overlay's content: the drawn pose beside a large heading, the instructions and a detail
    (why it waits: the wearer still moves)."""
    text = "".join(f"<p>{escape(line)}</p>" for line in lines)
    if detail:
        text += f'<p class="agof-npose-detail">{escape(detail)}</p>'
    return (f'{NPOSE_CSS}<div class="agof-npose">{NPOSE_FIGURE}<div><h1>{escape(heading)}</h1>{text}</div>'
            "</div>")


class CalibrationPanel:
    """Facing, N-pose, the sensor-calibration steps, Save/Load sensor calibrations and their state."""

    def __init__(self, gui: viser.GuiApi, pipeline: Pipeline, snap: Snapshot) -> None:
        self.pipeline = pipeline
        self._gui = gui
        self._overlay: viser.GuiModalHandle | None = None
        self._overlay_text: viser.GuiHtmlHandle | None = None
        self._watching = False  # an N-pose asked from this panel is under way …
        self._started = False  # … and the pipeline has begun it (its countdown was seen)
        self._close_at: float | None = None
        folder = pipeline.calibrations_dir
        self.facing = gui.add_number("Facing (° compass)", float(pipeline.facing), min=0.0, max=360.0,
                                     step=1.0, hint="the direction the subject faces during the N-pose: "
                                                    "0 = north, 90 = east")
        self.npose = gui.add_button("N-pose calibration",
                                    hint="3 s to get into the pose (stand, arm hanging, palm forward), then "
                                         "2 s holding still")
        self.status = gui.add_markdown(NOT_CALIBRATED)
        gui.add_markdown(f"_{md(LIMITATION)}_")
        self.sensor = gui.add_dropdown("Calibrate sensor", sensor_choices(snap),
                                       hint="which sensor the gyro-bias and magnetometer steps use")
        self.gyro_bias = gui.add_button("Gyro bias (hold still 3 s)",
                                        hint="put the sensor down and keep it still; restarts if it moves")
        self.mag_start = gui.add_button("Magnetometer: collect",
                                        hint="rotate the sensor slowly through every direction (figure 8s)")
        self.mag_fit = gui.add_button("Magnetometer: fit and save",
                                      hint="needs ≥ 85 % coverage, a 22–67 µT field and < 5 % fit error")
        self.cancel = gui.add_button("Cancel sensor calibration")
        self.sensor_status = gui.add_markdown("")
        self.save = gui.add_button("Save sensor calibrations",
                                   hint=f"one JSON file per sensor in {folder}: the gyro bias the filter has "
                                        "learned on top of the calibration in force (its magnetometer model "
                                        "is kept)")
        self.load = gui.add_button("Load sensor calibrations",
                                   hint=f"read the files in {folder} and apply them by sensor name")
        self.feedback = Feedback(gui, "calibration", snap)
        on_click(self.npose, self._npose)
        on_click(self.gyro_bias, lambda: pipeline.start_sensor_calibration("gyro_bias", self._sensor()))
        on_click(self.mag_start, lambda: pipeline.start_sensor_calibration("magnetometer", self._sensor()))
        on_click(self.mag_fit, lambda: pipeline.finish_sensor_calibration())
        on_click(self.cancel, lambda: pipeline.finish_sensor_calibration(cancel=True))
        on_click(self.save, lambda: self._ask(pipeline.save_learned_bias))
        on_click(self.load, lambda: self._ask(pipeline.load_calibrations))

    def _sensor(self) -> int:
        return sensor_id(self.sensor.value)

    def _ask(self, request: Callable[[], None]) -> None:
        request()
        self.feedback.asked()

    def _npose(self) -> None:
        facing = self.facing.value
        if isinstance(facing, bool) or not isinstance(facing, int | float) or not math.isfinite(facing):
            self.feedback.note(f"**Not started:** facing must be a number of degrees, not {md(repr(facing))}")
            return
        self.pipeline.calibrate_npose(countdown=NPOSE_COUNTDOWN, duration=NPOSE_HOLD,
                                      facing=float(facing) % 360.0)
        self.feedback.note(f"N-pose requested, facing {float(facing) % 360.0:.0f}°: get into the pose.")
        self._watching, self._started, self._close_at = True, False, None
        self._show_overlay(npose_html("Get into the N-pose"))

    def _show_overlay(self, html: str) -> None:
        """A modal over the scene, large enough to follow from 2 m while standing in the pose."""
        if self._overlay is None:
            with self._gui.add_modal("N-pose calibration") as modal:
                self._overlay = modal
                self._overlay_text = self._gui.add_html(html)
        elif self._overlay_text is not None and self._overlay_text.content != html:
            self._overlay_text.content = html

    def _refresh_overlay(self, snap: Snapshot) -> None:
        now = time.monotonic()
        state = snap.calibration_state
        if self._watching and state:
            if state.startswith("N-pose in") or "hold still" in state:
                self._started = True
            if state.startswith("N-pose in"):
                self._show_overlay(npose_html(state.split(":")[0]))
            elif "hold still" in state:  # it waits while the wearer moves, and says how much
                self._show_overlay(npose_html("Hold still…", detail=state.split("…", 1)[-1].strip()))
            elif self._started and ("done" in state or "failed" in state):
                # (a result read before the countdown is the last N-pose's: the request is still queued)
                heading, _, why = state.partition(": ") if "failed" in state else (state, "", "")
                lines: tuple[str, ...] = (why,) if why else ()
                if "done" in state and "elbow_flexion" in snap.angles:
                    lines = (f"Now: elbow flexion {deg(snap.angles['elbow_flexion'])}, shoulder elevation "
                             f"{deg(snap.angles['shoulder_elevation'])} (both ≈ 0 in the N-pose)",)
                self._show_overlay(npose_html(heading, lines))
                self._watching, self._close_at = False, now + OVERLAY_AFTER
                self.feedback.asked()  # "N-pose requested…" gives way: the status line has the result
        if self._close_at is not None and now >= self._close_at and self._overlay is not None:
            self._overlay.close()
            self._overlay = self._overlay_text = None
            self._close_at = None

    def refresh(self, snap: Snapshot) -> None:
        state = "calibrated" if snap.calibrated else NOT_CALIBRATED
        progress = f"\n\n{md(snap.calibration_state)}" if snap.calibration_state else ""
        show(self.status, f"**{state}**{progress}")
        show(self.sensor_status, md(snap.sensor_calibration_state) + (
            f"\n\napplied: {md(', '.join(snap.calibrations))}" if snap.calibrations else ""))
        update_choices(self.sensor, snap)
        self.feedback.refresh(snap, context=snap.run)
        self._refresh_overlay(snap)
