"""The elbow constraint folder: which joint ties the forearm sensor to the upper-arm sensor (the elbow's two
degrees of freedom by default, :mod:`agof_viz.joints`), whether the magnetometers are used, and what the
constraint is doing — searching, converged and how sure, the heading correction it applies — so a user
indoors or without a magnetometer knows what the arm on screen rests on."""

from __future__ import annotations

import viser

from agof_viz.joints import Joint
from agof_viz.pipeline import Pipeline, Snapshot
from agof_viz.pipeline.views import JointView
from agof_viz.viewer.panels.base import on_change, show

CHOICES: dict[str, Joint | None] = {"elbow (2 DoF)": "2d", "hinge (1 DoF)": "1d", "ball (3 DoF)": "3d",
                                    "off": None}
NO_MAG_DRIFT = ("No magnetometer: the arm's heading (which way it points in the room) drifts slowly; the "
                "joint angles stay right while the elbow constraint holds.")


def describe(view: JointView | None, joint: Joint | None, use_mag: bool, ready: bool = True,
             replay: bool = False, sensors: int = 2) -> str:
    """The folder's status line (markdown) for the source of now (``replay``: a recording on the timeline;
    ``sensors``: how many the source has)."""
    if joint is None:
        return ("Off: each sensor is filtered alone" + ("." if use_mag else
                "; without magnetometers the forearm's heading drifts away from the upper arm's, and the "
                "elbow angles with it."))
    if not ready:
        return "Starting: the constraint's compiled code is loading (the first run compiles it, ~30 s)."
    if view is None and sensors == 1:
        return "One sensor: there is no elbow between two sensors to constrain."
    if view is None and replay:
        return ("Replay: the whole recording is filtered again with this joint (the arm on screen rests on "
                "it); the constraint's state is shown on a live source.")
    if view is None:
        return "Waiting for both sensors' filters to start."
    if view.sensor_lost:
        return (f"**sensor lost:** no data from {view.sensor_lost}; the joint angles that depend on it are "
                "not valid, and the constraint checks its lock again when the data comes back.")
    if not view.levers_found:
        state = "searching: move the arm (the sensors' lever arms to the elbow are not known yet)"
    elif not view.acquired:
        state = f"searching the heading between the sensors (± {view.sigma_deg:.0f}°): keep moving"
    elif view.converged:
        state = f"**converged** (± {view.sigma_deg:.1f}°)"
    else:
        state = f"tracking, not converged (± {view.sigma_deg:.1f}°): move the elbow"
    axes = "" if joint == "3d" else (" · axes fitted" if view.axes_found else " · axes not fitted yet")
    line = f"{state}{axes} · heading correction {view.correction_deg:+.1f}°"
    if view.magnetometers:
        return line
    if not view.calibration_ready:
        return (f"{line}\n\n**The joint angles are not right yet:** without magnetometers the N-pose is "
                "derived again with the constraint once it has taken over and the elbow has flexed (its "
                "axis gives the facing).")
    return f"{line}\n\n*{NO_MAG_DRIFT}*"


class JointPanel:
    """``Joint`` (elbow, hinge, ball or off), ``Use magnetometers`` and the constraint's state."""

    def __init__(self, gui: viser.GuiApi, pipeline: Pipeline, snap: Snapshot) -> None:
        del snap
        self.pipeline = pipeline
        initial = next((k for k, v in CHOICES.items() if v == pipeline.joint), "off")
        self.choice = gui.add_dropdown("Joint", tuple(CHOICES), initial_value=initial,
                                       hint="the forearm sensor's orientation is corrected by the joint: "
                                            "the relative heading becomes observable when the arm moves, "
                                            "with or without a magnetometer")
        self.use_mag = gui.add_checkbox("Use magnetometers", initial_value=pipeline.use_magnetometer,
                                        hint="off indoors near iron or electronics: the filters restart "
                                             "without them and the joint carries the relative heading")
        self.text = gui.add_markdown("")
        on_change(self.choice, lambda: pipeline.set_joint(CHOICES[self.choice.value]))
        on_change(self.use_mag, lambda: pipeline.set_use_magnetometer(bool(self.use_mag.value)))

    def refresh(self, snap: Snapshot) -> None:
        p = self.pipeline
        show(self.text, describe(snap.joint, p.joint, p.use_magnetometer, p.joint_ready,
                                 replay=snap.timeline is not None, sensors=len(snap.sensors) or 2))
