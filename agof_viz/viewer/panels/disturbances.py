"""The Simulator disturbances folder: a magnet near the forearm, shaking, a gyro-bias step, gyro
saturation — so that each slider's effect and each mechanism of the recommended mode can be seen.

Each control is a request (:meth:`Pipeline.set_disturbances`) the simulator applies from its next 0.05 s
block; the folder shows only while the source is the simulator."""

from __future__ import annotations

import math
from collections.abc import Callable

import viser

from agof_viz.pipeline import Pipeline, Snapshot
from agof_viz.sources import is_simulator_url
from agof_viz.viewer.panels.base import Feedback, on_change


class DisturbancesPanel:
    """Sliders in the units a user thinks in (µT, cm, m/s², Hz, °/s); 0 switches a disturbance off."""

    def __init__(self, gui: viser.GuiApi, pipeline: Pipeline, snap: Snapshot) -> None:
        self.pipeline = pipeline
        self.note = gui.add_markdown("Only the simulator can be disturbed from here.")
        self.magnet = gui.add_slider("Magnet near the forearm (µT)", 0.0, 150.0, 5.0, 0.0,
                                     hint="a magnet on the table under the hand: the field it adds at the "
                                          "forearm sensor with the elbow at 90° (0 = no magnet)")
        self.magnet_distance = gui.add_slider("Magnet distance (cm)", 2.0, 20.0, 0.5, 5.0,
                                              hint="from the magnet to the forearm sensor in that pose")
        self.shake = gui.add_slider("Shake (m/s²)", 0.0, 20.0, 0.5, 0.0,
                                    hint="the whole arm shaken back and forth (accelerometers only)")
        self.shake_hz = gui.add_slider("Shake frequency (Hz)", 0.5, 10.0, 0.5, 3.0)
        self.bias_step = gui.add_slider("Gyro-bias step (°/s)", 0.0, 5.0, 0.1, 0.0,
                                        hint="added to every gyro axis of both sensors from now on")
        self.gyr_range = gui.add_slider("Clip the gyro at (°/s)", 0.0, 2000.0, 50.0, 0.0,
                                        hint="the gyros saturate at ± this (0 = no clipping; cheap boards: "
                                             "250–2000)")
        self.feedback = Feedback(gui, "disturbances", snap)
        self.controls = (self.magnet, self.magnet_distance, self.shake, self.shake_hz, self.bias_step,
                         self.gyr_range)
        self._when(self.magnet, lambda v: {"magnet": v})
        self._when(self.magnet_distance, lambda v: {"magnet_distance": v / 100.0})
        self._when(self.shake, lambda v: {"shake": v})
        self._when(self.shake_hz, lambda v: {"shake_hz": v})
        self._when(self.bias_step, lambda v: {"bias_step": math.radians(v)})
        self._when(self.gyr_range, lambda v: {"gyr_range": math.radians(v) if v > 0 else None})

    def _when(self, handle: viser.GuiSliderHandle[float],
              change: Callable[[float], dict[str, object]]) -> None:
        def post() -> None:
            self.pipeline.set_disturbances(**change(float(handle.value)))
            self.feedback.asked()

        on_change(handle, post)

    def refresh(self, snap: Snapshot) -> None:
        simulated = is_simulator_url(snap.source_url)
        for h in self.controls:
            if h.disabled == simulated:
                h.disabled = not simulated
        self.note.visible = not simulated
        self.feedback.refresh(snap)
