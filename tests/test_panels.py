"""The control panels without a browser: a real viser server and simulator pipeline, driven from Python.

How the handles are driven: in viser 1.1.1 assigning ``handle.value`` from Python runs the handle's
``on_update`` callbacks synchronously in the assigning thread (``_GuiInputHandle.value`` setter in
``viser/_gui_handles.py``), and for a button assigning ``True`` runs its ``on_click`` callbacks. A
websocket message from a browser sets the same state and runs the same callbacks, on the thread pool
instead, so this exercises the panel's whole callback path.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import viser
from helpers import wait_until

from agof_viz.filters.agof import AgofParams
from agof_viz.pipeline import Pipeline
from agof_viz.viewer.panels import ControlPanel


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def click(button: viser.GuiButtonHandle) -> None:
    """What a browser click does: the button's value is set and its on_click callbacks run."""
    button.value = True


@dataclass
class Rig:
    server: viser.ViserServer
    pipeline: Pipeline
    panel: ControlPanel
    recordings: Path
    calibrations: Path

    def refreshed(self) -> ControlPanel:
        self.panel.refresh(self.pipeline.snapshot())
        return self.panel


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    recordings, calibrations = tmp_path / "recordings", tmp_path / "calibration"
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    pipeline = Pipeline("sim://arm?seed=2", recordings=recordings, calibrations=calibrations).start()
    try:
        yield Rig(server, pipeline, ControlPanel(server, pipeline, recordings, calibrations), recordings,
                  calibrations)
    finally:
        pipeline.close()
        server.stop()


def test_filter_controls_reach_the_pipeline_and_bad_values_change_nothing(rig: Rig) -> None:
    panel, pipeline = rig.panel, rig.pipeline
    assert panel.beta.label == "β (rad/s)" and "paper: 0.0756" in (panel.beta.hint or "")
    panel.beta.value = 0.05
    assert wait_until(lambda: pipeline.params().beta == 0.05, 1.0)
    assert wait_until(lambda: pipeline.params(1).beta == 0.05, 1.0)  # linked: both sensors

    panel.beta.value = -1.0  # bypasses the slider's bounds, as a crafted message could
    assert "beta must be ≥ 0" in panel.filter_feedback.content
    assert panel.beta.value == 0.05  # the control is put back
    time.sleep(0.1)
    assert pipeline.params().beta == 0.05

    click(panel.reset_paper)
    assert panel.beta.value == pytest.approx(0.0756)
    assert wait_until(lambda: pipeline.params().beta == AgofParams.paper().beta, 1.0)

    panel.mode.value = "paper"
    assert wait_until(lambda: pipeline.params().jacobian == "paper", 1.0)
    assert pipeline.params().mag_correction == "full" and not panel.dip_test.visible
    panel.mode.value = "recommended"
    assert wait_until(lambda: pipeline.params().jacobian == "tangent", 1.0)
    assert panel.dip_test.visible

    panel.linked.value = False  # per sensor: tune the forearm only
    panel.sensor_select.value = next(c for c in panel.sensor_select.options if c.startswith("1:"))
    panel.zeta.value = 0.01
    assert wait_until(lambda: pipeline.params(1).zeta == 0.01, 1.0)
    assert pipeline.params(0).zeta == AgofParams.paper().zeta


def test_recommended_mechanism_controls_reach_the_pipeline(rig: Rig) -> None:
    panel, pipeline = rig.panel, rig.pipeline
    assert panel.proportional.value and panel.bias_at_rest.value and panel.acc_lowpass.value == 3.0
    panel.k_tilt.value = 2.0
    panel.k_heading.value = 0.25
    panel.acc_lowpass.value = 0.0
    assert wait_until(lambda: (pipeline.params().k_tilt, pipeline.params(1).k_heading,
                               pipeline.params().acc_lowpass) == (2.0, 0.25, 0.0), 1.0)
    panel.proportional.value = False
    panel.bias_at_rest.value = False
    p = pipeline.params
    assert wait_until(lambda: (p().correction, p().bias_rule) == ("fixed", "eq19"), 1.0)
    panel.mode.value = "paper"
    assert not panel.k_tilt.visible and not panel.proportional.visible
    panel.mode.value = "recommended"  # the preset brings its mechanisms back
    assert wait_until(lambda: pipeline.params().correction == "proportional", 1.0)
    assert panel.proportional.value and panel.acc_lowpass.value == 3.0 and panel.k_tilt.visible


def test_readouts_plots_and_status_follow_the_snapshot(rig: Rig) -> None:
    panel = rig.refreshed()
    assert "calibrate first (N-pose)" in panel.readouts.content or rig.pipeline.snapshot().calibrated
    assert wait_until(lambda: rig.pipeline.snapshot().calibrated, 10.0)  # the simulator calibrates itself
    time.sleep(0.3)
    panel = rig.refreshed()
    assert "Elbow flexion (ISB Z-X′-Y″)" in panel.readouts.content
    assert "Shoulder elevation (ISB Y-X′-Y″)" in panel.readouts.content
    assert "Error against truth" in panel.readouts.content
    assert "state **connected**" in panel.status.content and "upper" in panel.status.content
    x = panel.plot_angles.data[0]
    assert len(x) > 10 and x[-1] == 0.0 and x[0] >= -10.0
    assert len(panel.plot_rejected.data) == 5

    click(panel.save_calibrations)  # the learned gyro bias, one file per sensor, only in that folder
    assert sorted(p.name for p in rig.calibrations.iterdir()) == ["forearm.json", "upper_arm.json"]
    click(panel.load_calibrations)
    assert "Loaded and applied forearm, upper" in panel.calibration_feedback.content
    assert wait_until(lambda: rig.pipeline.snapshot().calibrations == ("forearm", "upper_arm"), 5.0)


def test_a_bad_recording_name_is_refused_and_writes_nothing(rig: Rig, tmp_path: Path) -> None:
    before = sorted(tmp_path.parent.iterdir())
    panel = rig.panel
    panel.record_name.value = "../evil"
    click(panel.record_start)
    assert "Not recording" in panel.recording_feedback.content
    assert "not allowed" in panel.recording_feedback.content
    time.sleep(0.2)
    assert not rig.recordings.exists() or not any(rig.recordings.iterdir())
    assert not list(tmp_path.rglob("*evil*")) and sorted(tmp_path.parent.iterdir()) == before

    panel.record_name.value = "trial 1"
    click(panel.record_start)
    assert wait_until(lambda: rig.pipeline.snapshot().recording == "trial 1.csv", 2.0)
    assert "trial 1.csv" in rig.refreshed().recording_status.content
    click(panel.record_stop)
    assert wait_until(lambda: rig.pipeline.snapshot().recording is None, 2.0)
    assert sorted(p.name for p in rig.recordings.iterdir()) == [  # one session: its five files
        "trial 1.angles.csv", "trial 1.csv", "trial 1.estimates.csv", "trial 1.json", "trial 1.params.jsonl"]


def test_serial_errors_show_in_the_status(rig: Rig) -> None:
    panel = rig.panel
    panel.source_kind.value = "serial"
    assert panel.port_text.visible and not panel.replay_file.visible
    panel.baud.value = 0  # below the field's minimum, as a crafted message could send
    panel.port_text.value = "/dev/does-not-exist"
    click(panel.connect)
    assert "baud must be a positive whole number" in panel.source_feedback.content
    panel.baud.value = 115200

    if hasattr(os, "openpty"):  # a board that goes away: "disconnected" and the error within a second
        master, slave = os.openpty()
        port = os.ttyname(slave)
        panel.port_text.value = port
        click(panel.connect)
        connected = f"{port} · format auto · state **connected**"
        assert wait_until(lambda: connected in rig.refreshed().status.content, 2.0), panel.status.content
        os.close(master)
        os.close(slave)
        unplugged = time.monotonic()
        assert wait_until(lambda: "state **disconnected**" in rig.refreshed().status.content, 1.0)
        assert "Last error:" in panel.status.content and time.monotonic() - unplugged < 1.0

    panel.port_text.value = "/dev/does-not-exist"
    click(panel.connect)

    def shown() -> bool:
        text = rig.refreshed().status.content
        return "cannot open" in text and "disconnected" in text and "does-not-exist" in text

    assert wait_until(shown, 2.0), panel.status.content

    panel.source_kind.value = "replay"
    panel.replay_file.value = "../outside.csv"
    click(panel.connect)
    assert "leaves the recordings folder" in panel.source_feedback.content
    panel.replay_file.value = "missing"
    click(panel.connect)
    assert "no such recording" in panel.source_feedback.content

    click(panel.disconnect)
    assert wait_until(lambda: "Source:** none" in rig.refreshed().status.content, 2.0)


def test_a_recording_opens_on_the_timeline_refilters_and_exports(rig: Rig) -> None:
    from agof_viz.export import read_sto
    from agof_viz.sources.files import CsvRecordingWriter
    from agof_viz.sources.simulator import SimConfig, Simulator

    rig.recordings.mkdir(parents=True, exist_ok=True)
    with CsvRecordingWriter(rig.recordings / "trial.csv") as w:
        for s in Simulator(SimConfig(rate=50.0, seed=3)).generate(20.0).samples():
            w.write(s)
    panel, pipeline = rig.panel, rig.pipeline
    assert panel.timeline.disabled  # live simulator: no timeline
    panel.source_kind.value = "replay"
    panel.replay_file.value = "trial"
    click(panel.connect)
    assert wait_until(lambda: pipeline.snapshot().timeline is not None, 10.0)
    panel = rig.refreshed()
    assert not panel.timeline.disabled and panel.timeline.max == pytest.approx(20.0, abs=0.05)
    assert "RMSE against the recording's truth" in panel.timeline_score.content
    assert "trial.csv" in panel.status.content and "replaying on the Timeline" in panel.status.content

    panel.timeline.value = 12.0  # scrub
    assert wait_until(lambda: pipeline.snapshot().timeline.t == 12.0, 2.0)
    snap = pipeline.snapshot()
    assert snap.calibrated and snap.angles and abs(snap.t - 12.0) < 0.05
    assert len(snap.history["t"]) > 100 and snap.history["t"][-1] <= snap.t

    panel.speed.value = "2×"
    click(panel.play)
    assert wait_until(lambda: pipeline.snapshot().timeline.t > 12.5, 3.0)
    assert pipeline.snapshot().timeline.speed == 2.0
    click(panel.play)  # pause
    assert wait_until(lambda: not pipeline.snapshot().timeline.playing, 2.0)

    before = pipeline.snapshot().timeline.rmse
    panel.mode.value = "paper"  # a filter change re-filters the whole recording
    assert wait_until(lambda: pipeline.snapshot().timeline.rmse != before, 5.0)
    tl = pipeline.snapshot().timeline
    assert tl.rmse == pytest.approx(tl.paper_rmse)
    assert any("re-filtered the whole recording" in m for m in pipeline.snapshot().messages)

    panel.export_format.value = "sto"
    click(panel.export)
    assert "Exported trial.sto" in panel.export_feedback.content, panel.export_feedback.content
    header, t, columns = read_sto(rig.recordings / "trial.sto")
    assert header["DataType"] == "Quaternion" and len(columns) == 2 and t.size > 100
