"""The Readouts folder: the joint angles with their sequences named, and the error against truth when the
source has one, and a line of state chips per sensor (stale, initialising, at rest, rejections, a saturated
gyro). An angle that is not valid (:mod:`agof_viz.validity`: a lost sensor, the elbow constraint
searching or not converged, a 6D calibration not ready, a gimbal lock) says why instead of being shown as
if it were right; one line says it when every angle shares the reason."""

from __future__ import annotations

import viser

from agof_viz.pipeline import Snapshot
from agof_viz.pipeline.views import SensorView
from agof_viz.validity import TEXT, Reason, summary
from agof_viz.viewer.panels.base import deg, md, show

# (angle key, label with its sequence). Labels are what the readout and a browser test show.
READOUTS: tuple[tuple[str, str], ...] = (
    ("elbow_flexion", "Elbow flexion (ISB Z-X′-Y″)"),
    ("elbow_carrying", "Elbow carrying angle (ISB Z-X′-Y″)"),
    ("elbow_pronation", "Elbow pronation (ISB Z-X′-Y″)"),
    ("shoulder_elevation", "Shoulder elevation (ISB Y-X′-Y″)"),
    ("shoulder_plane", "Shoulder plane of elevation (ISB Y-X′-Y″)"),
    ("shoulder_axial", "Shoulder axial rotation (ISB Y-X′-Y″)"),
    ("shoulder_flexion", "Shoulder flexion (clinical)"),
    ("shoulder_abduction", "Shoulder abduction (clinical)"),
)


class ReadoutsPanel:
    """One markdown list of the angles in force."""

    def __init__(self, gui: viser.GuiApi) -> None:
        self.text = gui.add_markdown("No samples yet.")

    def refresh(self, snap: Snapshot) -> None:
        show(self.text, readout_text(snap))


def sensor_states(view: SensorView) -> list[str]:
    """What a sensor's filter is doing right now, in the words of its state chips (item 12 of the issue: the
    rejections were two screens down on Tune): stale, initialising, at rest, accelerometer or magnetometer
    rejected, gyro saturated; empty when it simply tracks."""
    if view.stale:
        return [f"stale ({view.age:.1f} s)"]
    states = [] if view.initialised else ["initialising"]
    for on, word in ((view.at_rest, "at rest"), (view.acc_rejected, "acc rejected"),
                     (view.mag_rejected, "mag rejected"), (view.gyr_saturated, "gyro saturated")):
        if on:
            states.append(word)
    return states


def readout_text(snap: Snapshot) -> str:
    lines = [" · ".join(f"**{md(v.name)}** " + (" ".join(f"`{s}`" for s in sensor_states(v)) or "tracking")
                        for _, v in sorted(snap.sensors.items()))] if snap.sensors else []
    if len(snap.sensors) == 1:
        lines.append("**No joint angles: this source has one sensor** (they need one on the upper arm and "
                     "one on the forearm); the scene shows that sensor's orientation.")
    elif not snap.sensors:
        lines.append("**No samples yet.**")
    elif not snap.calibrated or not snap.angles:
        lines.append("**Not calibrated: the recording has no N-pose and no still second with both sensors "
                     "ready**" if snap.timeline is not None else
                     "**Calibrate first:** stand in the N-pose (Calibrate tab)")
    else:
        shown = [(key, label) for key, label in READOUTS if key in snap.angles]
        reasons = {key: snap.validity.get(key, Reason.OK) for key, _ in shown}
        shared = summary(reasons)
        if shared is not None and shared != Reason.OK:  # one line, not one per angle
            lines.append(f"**Not valid: {TEXT[shared]}**")
        for key, label in shown:
            value = deg(snap.angles[key])
            why = reasons[key]
            if why == Reason.OK:
                lines.append(f"- **{label}** {value}")
            elif shared is not None:
                lines.append(f"- **{label}** _{value}_")
            else:
                lines.append(f"- **{label}** _{value}: {TEXT[why]}_")
        lines.append("\nElevation is negative with the arm raised (ISB); pronation 0 = palm forward.")
    errors = [f"{md(v.name)} {deg(v.error_deg)}" for _, v in sorted(snap.sensors.items())
              if v.error_deg is not None]
    if errors:
        lines.append("\n**Error against truth:** " + " · ".join(errors))
    return "\n".join(lines)
