"""The control panel without a browser: a real viser server and simulator pipeline, driven from Python,
checked through what the pipeline then has (its snapshots, its files) and what the panel shows.

How the controls are driven: in viser 1.1.1 assigning ``handle.value`` from Python runs the handle's
``on_update`` callbacks synchronously in the assigning thread (``_GuiInputHandle.value`` setter in
``viser/_gui_handles.py``), and for a button assigning ``True`` runs its ``on_click`` callbacks. A
websocket message from a browser sets the same state and runs the same callbacks on the thread pool, so
this exercises the panel's whole callback path. No sleeps: every wait polls a condition with a timeout.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import socket
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import viser
from helpers import wait_until

from agof_viz.calibration import SensorCalibration
from agof_viz.filters.agof import AgofParams
from agof_viz.filters.fields import (
    FIELDS,
    PRESET_FIELDS,
    by_name,
    describe,
    mode_of,
    params_from_dict,
    params_to_dict,
    preset_fields,
)
from agof_viz.pipeline import Outcome, Pipeline, Snapshot
from agof_viz.viewer.panels import ControlPanel, FieldControl
from agof_viz.viewer.panels import base as panel_base
from agof_viz.viewer.panels import plots as plots_panel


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

    def snap(self) -> Snapshot:
        return self.pipeline.snapshot(history=False)

    def refreshed(self) -> ControlPanel:
        """The panel after one refresh, as the app does 10 times a second."""
        self.panel.refresh(self.snap())
        return self.panel

    def shows(self, pred: Callable[[ControlPanel], object], timeout: float = 5.0) -> bool:
        """Refresh until ``pred(panel)`` holds (or the timeout passes)."""
        return wait_until(lambda: pred(self.refreshed()), timeout)

    def control(self, name: str) -> FieldControl:
        return self.panel.filter.controls[name]

    def settled(self) -> None:
        """Every request posted so far has been applied: a marker request's answer has come back."""
        rid = self.pipeline.change_params({})
        assert wait_until(lambda: self.snap().applied_request >= rid, 5.0)


@contextlib.contextmanager
def make_rig(tmp_path: Path, url: str = "sim://arm?seed=2") -> Iterator[Rig]:
    recordings, calibrations = tmp_path / "recordings", tmp_path / "calibration"
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    pipeline = Pipeline(url, recordings=recordings, calibrations=calibrations).start()
    try:  # the first samples compile the filter's kernel when its cache is stale: not in a test's timeouts
        assert wait_until(lambda: pipeline.snapshot(history=False).processed > 0, 120.0)
        yield Rig(server, pipeline, ControlPanel(server, pipeline), recordings, calibrations)
    finally:
        pipeline.close()
        server.stop()


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    with make_rig(tmp_path) as r:
        yield r


# --- the table -----------------------------------------------------------------------------------------
def test_the_fields_table_agrees_with_the_filter() -> None:
    paper, names = AgofParams.paper(), [f.name for f in FIELDS]
    assert len(set(names)) == len(names) and len({f.label for f in FIELDS}) == len(FIELDS)
    for f in FIELDS:
        assert f.paper == getattr(paper, f.name)  # the paper's value is read from the filter itself
        value = getattr(AgofParams.recommended(), f.name)
        assert f.stored(f.shown(value)) == (value if f.kind == "toggle" else pytest.approx(value))
        if f.kind == "slider":
            assert f.low <= f.shown(f.fallback) <= f.high
    assert by_name("eps_dip").shown(math.radians(5.0)) == pytest.approx(5.0)  # radians shown in degrees
    assert describe({"beta": 0.1, "eps_dip": None, "correction": "fixed"}) == \
        "β = 0.1 rad/s, Dip test off, Proportional correction off"
    assert describe({"delta_floor": math.radians(2.0)}) == "Gentle below = 2°"
    assert describe(preset_fields("paper")) == "the paper mode"
    assert mode_of(AgofParams.paper(beta=0.2)) == "paper" and mode_of(AgofParams()) == "recommended"
    assert set(preset_fields("paper")) == set(PRESET_FIELDS)
    # a field acts where it should: ζ is the paper's integrator, the tilt gain the proportional correction
    rec = AgofParams.recommended()
    assert by_name("zeta").inactive(rec) == "used only when “Learn gyro bias at rest” is unticked"
    assert by_name("zeta").inactive(rec.replace(bias_rule="eq19")) == ""
    assert by_name("k_tilt").inactive(AgofParams.paper()) == "only in the recommended mode"
    assert by_name("eps_dip").inactive(rec.replace(eps_dip=None)) == "used only when “Dip test” is ticked"


def test_params_round_trip_through_the_session_form() -> None:
    p = AgofParams.paper()  # bias_max and dt_max are infinite: JSON has no infinity
    d = params_to_dict(p)
    assert d["bias_max"] == "inf" and d["dt_max"] == "inf" and d["eps_dip"] is None
    assert json.loads(json.dumps(d)) == d and params_from_dict(d) == p
    assert set(d) == set(AgofParams.__dataclass_fields__)  # every field, not only the table's
    unknown: list[str] = []
    assert params_from_dict({"beta": 0.05, "from_the_future": 1}, unknown) == AgofParams(beta=0.05)
    assert unknown == ["from_the_future"]
    with pytest.raises(ValueError):
        params_from_dict({"beta": -1.0})
    # a paper-mode file from before a mechanism existed stays the paper mode
    older = {k: v for k, v in params_to_dict(AgofParams.paper(beta=0.05)).items()
             if k not in ("predict_first", "bias_motion_tau", "sat_recovery", "gravity_ref")}
    assert params_from_dict(older) == AgofParams.paper(beta=0.05)


# --- the filter folder --------------------------------------------------------------------------------
def test_the_filter_controls_are_the_table(rig: Rig) -> None:
    panel = rig.refreshed()
    for f in FIELDS:
        c = rig.control(f.name)
        assert c.handle.label == f.label and f"Paper: {f.paper_text}." in (c.handle.hint or "")
    assert "Paper: 0.0756 rad/s" in (rig.control("beta").handle.hint or "")
    assert "Paper: none." in (rig.control("k_tilt").handle.hint or "")
    # recommended mode: ζ does nothing while the bias is learned at rest, and says so
    zeta = rig.control("zeta").handle
    assert zeta.visible and zeta.disabled and "“Learn gyro bias at rest” is unticked" in (zeta.hint or "")
    assert "ζ: used only when “Learn gyro bias at rest” is unticked" in panel.filter.inactive.content
    assert not rig.control("k_tilt").handle.disabled
    labels = [h.label for section in panel.sections for h in vars(section).values()
              if isinstance(h, viser.GuiInputHandle | viser.GuiButtonHandle)]
    labels += [h.label for c in panel.filter.controls.values() for h in c.handles]
    assert len(labels) == len(set(labels)), sorted(labels)


def test_a_control_change_reaches_the_pipeline_and_a_bad_value_changes_nothing(rig: Rig) -> None:
    beta = rig.control("beta").handle
    beta.value = 0.05
    assert wait_until(lambda: rig.snap().base_params.beta == 0.05, 2.0)
    assert wait_until(lambda: all(p.beta == 0.05 for p in rig.snap().params.values()), 2.0)  # linked
    assert rig.shows(lambda p: "Applied to both sensors" in p.filter.feedback.content)

    before = rig.pipeline.change_params({})  # the id of the last request so far
    beta.value = -1.0  # bypasses the slider's bounds, as a crafted message could
    feedback = rig.panel.filter.feedback.content
    assert "Not applied" in feedback and "β = −1 rad/s" in feedback and "beta must be ≥ 0" in feedback
    assert beta.value == 0.05  # the control is put back at once
    assert rig.pipeline.change_params({}) == before + 1  # and nothing was posted in between
    rig.settled()
    assert rig.snap().base_params.beta == 0.05

    click(rig.panel.filter.reset_paper)
    assert wait_until(lambda: rig.snap().base_params.beta == AgofParams.paper().beta, 2.0)
    assert rig.shows(lambda p: rig.control("beta").handle.value == pytest.approx(0.0756))


def test_the_controls_show_the_pipeline_and_keep_no_copy(rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(panel_base, "TOUCHED", 0.0)  # only the pending request protects a control here
    rig.pipeline.set_params(AgofParams(beta=0.2, k_tilt=2.0))  # from elsewhere (a script, another tab)
    assert rig.shows(lambda p: rig.control("beta").handle.value == 0.2 and rig.control("k_tilt").handle.value
                     == 2.0)
    # a change made while the panel has not even refreshed yet: the pipeline merges it into what it has
    rig.pipeline.set_params(AgofParams(beta=0.3))
    rig.settled()
    rig.control("rho_mag").handle.value = 2.5
    assert wait_until(lambda: rig.snap().base_params.rho_mag == 2.5, 2.0)
    assert rig.snap().base_params.beta == 0.3  # not put back to the 0.2 the controls still showed

    # a snapshot from before the panel's own request does not put the control back
    old = rig.snap()
    rig.control("eps_acc").handle.value = 1.5
    rig.panel.refresh(old)
    assert rig.control("eps_acc").handle.value == 1.5
    assert rig.shows(lambda p: rig.snap().base_params.eps_acc == 1.5 and rig.control("eps_acc").handle.value
                     == 1.5)


def test_the_mode_switch_and_the_recommended_mechanisms(rig: Rig) -> None:
    c = rig.control
    assert c("correction").handle.value and c("bias_rule").handle.value
    assert c("acc_lowpass").handle.value == 3.0
    c("k_tilt").handle.value = 2.0
    c("k_heading").handle.value = 0.25
    c("acc_lowpass").handle.value = 0.0
    assert wait_until(lambda: (rig.snap().base_params.k_tilt, rig.snap().base_params.k_heading,
                               rig.snap().base_params.acc_lowpass) == (2.0, 0.25, 0.0), 2.0)
    c("correction").handle.value = False
    c("bias_rule").handle.value = False
    assert wait_until(lambda: (rig.snap().base_params.correction, rig.snap().base_params.bias_rule)
                      == ("fixed", "eq19"), 2.0)
    assert rig.shows(lambda p: c("k_tilt").handle.disabled and not c("zeta").handle.disabled
                     and not c("delta_floor").handle.disabled)

    c("eps_dip").toggle.value = False  # type: ignore[union-attr]
    assert wait_until(lambda: rig.snap().base_params.eps_dip is None, 2.0)
    assert rig.shows(lambda p: c("eps_dip").handle.disabled)
    c("eps_dip").toggle.value = True  # type: ignore[union-attr]
    c("eps_dip").handle.value = 10.0
    assert wait_until(lambda: rig.snap().base_params.eps_dip == pytest.approx(math.radians(10.0)), 2.0)

    rig.panel.filter.mode.value = "paper"
    assert wait_until(lambda: rig.snap().base_params.jacobian == "paper", 2.0)
    assert rig.snap().base_params.mag_correction == "full" and rig.snap().base_params.beta == 0.0756
    assert rig.shows(lambda p: not c("eps_dip").handle.visible and not c("k_tilt").handle.visible
                     and not c("eps_dip").toggle.visible and c("beta").handle.visible)  # type: ignore[union-attr]
    assert "recommended mode's options are hidden" in rig.panel.filter.inactive.content
    rig.panel.filter.mode.value = "recommended"  # the preset brings its mechanisms back
    assert wait_until(lambda: rig.snap().base_params.correction == "proportional", 2.0)
    assert rig.shows(lambda p: c("correction").handle.value and c("acc_lowpass").handle.value == 3.0
                     and c("k_tilt").handle.visible and p.filter.mode.value == "recommended")
    assert rig.snap().base_params.k_tilt == 2.0  # the mode replaces the preset's fields only


def test_one_sensor_tuned_alone_then_linked_again(rig: Rig) -> None:
    assert wait_until(lambda: len(rig.snap().params) == 2, 5.0)
    f = rig.refreshed().filter
    f.linked.value = False
    assert f.sensor_select.visible and "editing" in f.feedback.content
    f.sensor_select.value = next(o for o in f.sensor_select.options if o.startswith("1:"))
    rig.control("zeta").handle.value = 0.01
    assert wait_until(lambda: rig.snap().params[1].zeta == 0.01, 2.0)
    assert rig.snap().params[0].zeta == AgofParams().zeta and rig.snap().base_params.zeta == AgofParams().zeta
    f.sensor_select.value = next(o for o in f.sensor_select.options if o.startswith("0:"))
    assert rig.control("zeta").handle.value == AgofParams().zeta  # shows the upper arm's own
    f.sensor_select.value = next(o for o in f.sensor_select.options if o.startswith("1:"))
    f.linked.value = True  # the forearm's parameters now apply to both
    assert wait_until(lambda: all(p.zeta == 0.01 for p in rig.snap().params.values())
                      and rig.snap().base_params.zeta == 0.01, 2.0)
    assert rig.shows(lambda p: not p.filter.sensor_select.visible
                     and rig.control("zeta").handle.value == 0.01)


# --- readouts, plots, calibration ------------------------------------------------------------------------
def test_readouts_plots_and_status_follow_the_snapshot(rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    panel = rig.refreshed()
    assert any(w in panel.readouts.text.content for w in ("Calibrate first", "No samples yet")) \
        or rig.snap().calibrated
    assert wait_until(lambda: rig.snap().calibrated and rig.snap().angles, 10.0)  # the simulator calibrates
    assert rig.shows(lambda p: "Elbow flexion (ISB Z-X′-Y″)" in p.readouts.text.content
                     and "Error against truth" in p.readouts.text.content)
    assert "Shoulder elevation (ISB Y-X′-Y″)" in panel.readouts.text.content
    assert "state **connected**" in panel.source.status.content and "upper" in panel.source.status.content

    calls: list[int] = []
    history = rig.pipeline.history

    def counted() -> dict[str, np.ndarray]:
        calls.append(1)
        return history()

    monkeypatch.setattr(rig.pipeline, "history", counted)
    monkeypatch.setattr(plots_panel, "PERIOD", 0.0)
    snap = rig.snap()
    for _ in range(5):  # one snapshot again and again: the history is copied once at most
        panel.refresh(snap)
    assert len(calls) <= 1
    first = len(calls)
    assert wait_until(lambda: rig.snap().seq != snap.seq, 2.0)
    newer = rig.snap()
    panel.refresh(newer)
    panel.refresh(newer)
    assert len(calls) == first + 1
    monkeypatch.setattr(plots_panel, "PERIOD", 3600.0)
    assert wait_until(lambda: rig.snap().seq != newer.seq, 2.0)
    panel.refresh(rig.snap())  # a new snapshot within the period: not copied again either
    assert len(calls) == first + 1
    plots = panel.plots
    x = plots.angles.handle.data[0]
    assert 10 < len(x) <= plots_panel.POINTS and x[-1] == 0.0 and x[0] >= -10.0
    states = plots.states[1].handle.data  # the forearm's bands: initialising, rest, acc, mag, gyro saturated
    assert len(states) == 1 + len(plots_panel.LANES) and all(len(col) == len(states[0]) for col in states)
    for lane, col in enumerate(states[1:]):  # each band stays in its own lane
        assert np.all((col >= lane) & (col <= lane + plots_panel.LANE_HEIGHT))
    acc = plots.acc_test.handle.data  # |‖a‖ − g| of both sensors, then each sensor's ε_acc
    assert np.isfinite(acc[1]).any() and np.allclose(acc[3], rig.snap().base_params.eps_acc)
    assert plots.euler[0].handle.title == "upper arm sensor: yaw, pitch, roll (z-y′-x″ of sensor → ENU, °)"
    assert [s["label"] for s in plots.euler[1].handle.series] == ["t (s)", "yaw", "pitch", "roll"]
    assert "ISB Z-X′-Y″" in plots.angles.handle.title


def test_saving_the_learned_bias_keeps_a_loaded_magnetometer_model(tmp_path: Path) -> None:
    folder = tmp_path / "calibration"
    W = np.diag([1.01, 0.99, 1.0])
    SensorCalibration("forearm", 1, mag_W=W, mag_h=np.array([0.5, -0.5, 0.2]), mag_field=50.0).save(folder)
    with make_rig(tmp_path) as rig:  # the pipeline loads the folder at start
        assert wait_until(lambda: rig.snap().calibrations == ("forearm",), 5.0)
        assert wait_until(lambda: len(rig.snap().sensors) == 2 and all(v.initialised for v in
                                                                        rig.snap().sensors.values()), 10.0)
        cal = rig.panel.calibration
        click(cal.save)
        assert rig.shows(lambda p: "Saved" in p.calibration.feedback.content, 5.0), cal.feedback.content
        assert sorted(p.name for p in folder.iterdir()) == ["forearm.json", "upper_arm.json"]
        saved = json.loads((folder / "forearm.json").read_text())
        assert np.allclose(saved["mag"]["W"], W) and saved["mag"]["h"] == [0.5, -0.5, 0.2]
        assert saved["mag"]["B"] == 50.0 and saved["quality"]["gyr_bias_from"] == "AGOF estimate"
        assert json.loads((folder / "upper_arm.json").read_text())["mag"]["W"] == np.eye(3).tolist()
        click(cal.load)
        assert rig.shows(lambda p: "loaded and applied: forearm, upper" in p.calibration.feedback.content,
                         5.0)
        assert wait_until(lambda: rig.snap().calibrations == ("forearm", "upper_arm"), 5.0)
        assert rig.shows(lambda p: "applied: forearm, upper" in p.calibration.sensor_status.content)


# --- recording, source, timeline ------------------------------------------------------------------------
def test_a_bad_recording_name_is_refused_and_writes_nothing(rig: Rig, tmp_path: Path) -> None:
    before = sorted(tmp_path.parent.iterdir())
    rec = rig.panel.recording
    rec.name.value = "../evil"
    click(rec.start)
    assert "Not recording" in rec.feedback.content and "not allowed" in rec.feedback.content
    rig.settled()
    assert not rig.recordings.exists() or not any(rig.recordings.iterdir())
    assert not list(tmp_path.rglob("*evil*")) and sorted(tmp_path.parent.iterdir()) == before

    rec.name.value = "trial 1"
    click(rec.start)
    assert wait_until(lambda: rig.snap().recording == "trial 1.csv", 2.0)
    assert rig.shows(lambda p: "trial 1.csv" in p.recording.status.content
                     and "Not recording" not in p.recording.feedback.content)
    click(rec.stop)
    assert wait_until(lambda: rig.snap().recording is None, 2.0)
    assert rig.shows(lambda p: "Saved trial 1.csv" in p.recording.feedback.content)
    assert sorted(p.name for p in rig.recordings.iterdir()) == [  # one session: its five files
        "trial 1.angles.csv", "trial 1.csv", "trial 1.estimates.csv", "trial 1.json", "trial 1.params.jsonl"]


def test_a_second_recording_never_overwrites_the_first_and_the_name_moves_on(rig: Rig) -> None:
    """Start/Stop twice with the name the panel offers: two sessions, the first one untouched; the name
    field moves on after each stop; a name typed that is taken becomes the next free one, said so."""
    rec = rig.panel.recording
    first = rec.name.value
    assert first.startswith("session-")
    click(rec.start)
    assert wait_until(lambda: rig.snap().recording == f"{first}.csv", 5.0)
    assert wait_until(lambda: rig.pipeline.recording_info().samples.get(1, 0) > 50, 10.0)  # type: ignore[union-attr]
    click(rec.stop)
    assert rig.shows(lambda p: p.recording.name.value != first, 5.0)  # moved on after the stop
    second = rec.name.value
    kept = {f.name: f.read_bytes() for f in rig.recordings.iterdir()}
    assert len(kept) == 5 and all(f.startswith(first) for f in kept)
    rec.name.value = first  # a user types the first name again
    click(rec.start)
    assert wait_until(lambda: rig.snap().recording == f"{first}-2.csv", 5.0)
    assert rig.shows(lambda p: f"{first}.csv exists" in p.recording.feedback.content
                     and "never overwrites" in p.recording.feedback.content), rec.feedback.content
    click(rec.stop)
    assert wait_until(lambda: rig.snap().recording is None, 5.0)
    assert rig.shows(lambda p: p.recording.name.value not in (first, f"{first}-2"), 5.0)
    assert {f.name: f.read_bytes() for f in rig.recordings.iterdir() if f.name in kept} == kept  # untouched
    assert len(list(rig.recordings.glob(f"{first}-2*"))) == 5
    assert second != first


def test_serial_errors_show_in_the_status(rig: Rig) -> None:
    src = rig.panel.source
    src.source_kind.value = "serial"
    assert src.port_text.visible and not src.replay_file.visible
    src.baud.value = 0  # below the field's minimum, as a crafted message could send
    src.port_text.value = "/dev/does-not-exist"
    click(src.connect)
    assert "baud must be a positive whole number" in src.feedback.content
    src.baud.value = 115200
    src.port_text.value = "a, b, c"
    click(src.connect)
    assert "at most two boards" in src.feedback.content
    src.port_text.value = "/dev/nope-a, /dev/nope-b"  # two boards, one sensor each
    click(src.connect)
    assert wait_until(lambda: rig.snap().source_url == "/dev/nope-a + /dev/nope-b", 2.0)
    src.port_text.value, src.second_port.value = "/dev/nope-a", "/dev/nope-b"  # or one field each
    click(src.swap_ports)  # one click: the forearm's board becomes the upper arm's
    assert (src.port_text.value, src.second_port.value) == ("/dev/nope-b", "/dev/nope-a")
    click(src.connect)
    assert wait_until(lambda: rig.snap().source_url == "/dev/nope-b + /dev/nope-a", 2.0)
    src.second_port.value = ""

    if hasattr(os, "openpty"):  # a board that goes away: "disconnected" and the error within a second
        master, slave = os.openpty()
        port = os.ttyname(slave)
        src.port_text.value = port
        click(src.connect)
        connected = f"{port} · format auto · state **connected**"
        assert rig.shows(lambda p: connected in p.source.status.content, 2.0), src.status.content
        os.close(master)
        os.close(slave)
        assert rig.shows(lambda p: "state **disconnected**" in p.source.status.content, 1.0)
        assert "Last error:" in src.status.content

    src.port_text.value = "/dev/does-not-exist"
    click(src.connect)
    assert rig.shows(lambda p: all(w in p.source.status.content for w in ("cannot open", "disconnected",
                                                                          "does-not-exist")), 2.0)
    src.source_kind.value = "replay"
    src.replay_file.value = "../outside.csv"
    click(src.connect)
    assert "leaves the recordings folder" in src.feedback.content
    src.replay_file.value = "missing"
    click(src.connect)
    assert "no such recording" in src.feedback.content

    click(src.disconnect)
    assert rig.shows(lambda p: "Source:** none" in p.source.status.content, 2.0)
    assert rig.shows(lambda p: "disconnected from" in p.source.feedback.content)


def test_a_recording_opens_on_the_timeline_refilters_and_exports(rig: Rig) -> None:
    from agof_viz.export import read_sto
    from agof_viz.recordings.raw import CsvRecordingWriter
    from agof_viz.sources.simulator import SimConfig, Simulator

    rig.recordings.mkdir(parents=True, exist_ok=True)
    with CsvRecordingWriter(rig.recordings / "trial.csv") as w:
        for s in Simulator(SimConfig(rate=50.0, seed=3)).generate(20.0).samples():
            w.write(s)
    panel, pipeline = rig.refreshed(), rig.pipeline
    tl = panel.timeline
    assert tl.slider.disabled  # live simulator: no timeline
    panel.source.source_kind.value = "replay"
    panel.source.replay_file.value = "trial"
    click(panel.source.connect)
    assert wait_until(lambda: rig.snap().timeline is not None, 10.0)
    assert rig.shows(lambda p: not tl.slider.disabled and tl.slider.max == pytest.approx(20.0, abs=0.05))
    assert "RMSE against the recording's truth" in tl.score.content
    status = panel.source.status.content
    assert "trial.csv" in status and "replaying on the Timeline" in status

    tl.slider.value = 12.0  # scrub
    assert wait_until(lambda: rig.snap().timeline.t == 12.0, 2.0)
    snap = pipeline.snapshot()
    assert snap.calibrated and snap.angles and abs(snap.t - 12.0) < 0.05
    assert len(snap.history["t"]) > 100 and snap.history["t"][-1] <= snap.t

    tl.speed.value = "2×"
    click(tl.play)
    assert wait_until(lambda: rig.snap().timeline.t > 12.5, 3.0)
    assert rig.snap().timeline.speed == 2.0
    click(tl.play)  # pause
    assert wait_until(lambda: not rig.snap().timeline.playing, 2.0)

    before = rig.snap().timeline.rmse
    panel.filter.mode.value = "paper"  # a filter change re-filters the whole recording
    assert wait_until(lambda: rig.snap().timeline.rmse != before, 5.0)
    now = rig.snap().timeline
    assert now.rmse == pytest.approx(now.paper_rmse)
    assert any("re-filtered the whole recording" in m for m in rig.snap().messages), rig.snap().messages

    rec = panel.recording
    rec.export_format.value = "sto"
    click(rec.export)
    assert rig.shows(lambda p: "Exported trial.sto" in p.recording.export_feedback.content, 10.0), \
        rec.export_feedback.content
    header, t, columns = read_sto(rig.recordings / "exports" / "trial.sto")  # not beside the recording
    assert header["DataType"] == "Quaternion" and len(columns) == 2 and t.size > 100
    # the timeline's time: its 0 is the recording's first sample, as the .sto's rows count
    assert header["time_base"] == "seconds since the recording's first sample (the timeline's 0)"
    assert 0.0 < t[0] < 5.0 and t[-1] == pytest.approx(rig.snap().timeline.duration, abs=0.05)

    assert "OpenSim bundle" in rec.export_format.options  # --to opensense: a folder, inside exports/ too
    before = {p for p in rig.recordings.parent.rglob("*")}
    rec.export_format.value = "OpenSim bundle"
    click(rec.export)
    assert rig.shows(lambda p: "Exported trial.opensense" in p.recording.export_feedback.content, 20.0), \
        rec.export_feedback.content
    bundle = rig.recordings / "exports" / "trial.opensense"
    assert {"imu_placer.xml", "imu_ik.xml", "README.txt", "trial.sto", "trial.calibration.sto"} <= {
        p.name for p in bundle.iterdir()}
    new = {p for p in rig.recordings.parent.rglob("*")} - before
    assert new and all(p.is_relative_to(bundle) for p in new - {bundle}), new  # nothing outside the bundle


def test_the_disturbances_folder_drives_the_simulator(rig: Rig) -> None:
    dist = rig.panel.disturbances
    dist.magnet.value = 60.0  # as a person drags it
    dist.gyr_range.value = 500.0
    assert wait_until(lambda: rig.pipeline.disturbances().magnet == 60.0, 5.0)
    assert wait_until(lambda: rig.pipeline.disturbances().gyr_range == pytest.approx(np.radians(500.0)), 5.0)
    assert rig.shows(lambda p: "magnet 60" in p.disturbances.feedback.content)
    dist.gyr_range.value = 0.0  # 0 = no clipping
    assert wait_until(lambda: rig.pipeline.disturbances().gyr_range is None, 5.0)


def test_a_change_says_which_browser_tab_made_it(rig: Rig) -> None:
    """All tabs share one panel and one filter: the answer every tab shows names the tab."""
    rid = rig.pipeline.change_params({"beta": 0.1}, origin="browser tab 3")
    assert wait_until(lambda: rig.snap().applied_request >= rid, 5.0)
    assert rig.shows(lambda p: "β = 0.1 rad/s" in p.filter.feedback.content
                     and "set from browser tab 3" in p.filter.feedback.content)


def test_the_replay_list_offers_recordings_only(tmp_path: Path) -> None:
    folder = tmp_path / "recordings"
    folder.mkdir()
    for name in ("trial.csv", "trial.estimates.csv", "trial.angles.csv", "trial_angles.csv", "notes.txt"):
        (folder / name).write_text("x\n")
    with make_rig(tmp_path) as rig:
        src = rig.panel.source
        src.source_kind.value = "replay"
        assert tuple(src.replay_choice.options) == ("trial.csv",)  # not a session's own files
        assert src.replay_file.value == "trial.csv"  # the newest, ready to Connect


def test_an_uploaded_recording_lands_in_the_recordings_folder_and_is_offered(tmp_path: Path) -> None:
    """Replay by choosing: a small file uploaded in the page is saved by the pipeline inside the recordings
    folder (a path in its name is dropped, an existing file is never overwritten), listed and chosen."""
    from viser._gui_handles import UploadedFile

    from agof_viz.recordings.raw import CsvRecordingWriter
    from agof_viz.sources.simulator import Simulator

    folder = tmp_path / "recordings"
    folder.mkdir()
    (folder / "walk.csv").write_text("old\n")
    made = tmp_path / "made.csv"  # a real recording to replay
    with CsvRecordingWriter(made) as w:
        for sample in Simulator(seed=2).generate(3.0).samples():
            w.write(sample)
    with make_rig(tmp_path) as rig:
        src = rig.panel.source
        src.source_kind.value = "replay"
        src.upload._impl.value = UploadedFile("../../elsewhere/walk.csv", made.read_bytes())
        src._upload()
        assert rig.shows(lambda p: p.source.replay_file.value == "walk-1.csv", 5.0)
        assert (folder / "walk.csv").read_text() == "old\n"
        assert (folder / "walk-1.csv").read_bytes() == made.read_bytes()
        assert not (tmp_path / "elsewhere").exists()
        assert "walk-1.csv" in src.replay_choice.options
        assert rig.snap().outcomes["source"] == Outcome.DONE and "walk-1.csv" in rig.snap().feedback["source"]
        click(src.connect)  # and it replays
        assert wait_until(lambda: (rig.snap().source_url or "").endswith("walk-1.csv"), 10.0)
        src.upload._impl.value = UploadedFile("notes.txt", b"x")
        src._upload()
        assert rig.shows(lambda p: "Upload refused" in p.source.feedback.content, 5.0)  # what the user reads
        assert rig.snap().outcomes["source"] == Outcome.REFUSED
        assert sorted(q.name for q in folder.iterdir()) == ["walk-1.csv", "walk.csv"]


def test_the_npose_overlay_counts_down_and_shows_the_result(tmp_path: Path, monkeypatch) -> None:
    """The overlay is up at the click, counts down, and shows the result once the arm held still (the
    simulator at four times real time, a one-second countdown: the steps, not the waits, are tested)."""
    from agof_viz.viewer.panels import calibration

    monkeypatch.setattr(calibration, "NPOSE_COUNTDOWN", 1.0)
    with make_rig(tmp_path, "sim://arm?seed=2&speed=4") as rig:
        _npose_overlay_steps(rig)


def _npose_overlay_steps(rig: Rig) -> None:
    cal = rig.panel.calibration
    click(cal.npose)
    assert cal._overlay is not None  # up at once: a person 2 m away sees it
    # a refresh before the pipeline has taken the request reads the last N-pose's result: not this one's
    import dataclasses

    cal._refresh_overlay(dataclasses.replace(rig.snap(), calibration_state="N-pose calibration done"))
    assert "done" not in cal._overlay_text.content and cal._watching
    assert rig.shows(lambda p: "N-pose in" in p.calibration._overlay_text.content, 3.0)

    def result(p: ControlPanel) -> bool:
        text = p.calibration._overlay_text.content if p.calibration._overlay_text is not None else ""
        return "done" in text or "failed" in text

    assert rig.shows(result, 45.0)  # it waits for stillness: up to its patience (30 s) after the countdown


def test_the_ab_comparison_folder_starts_the_second_filter_and_shows_the_angles(rig: Rig) -> None:
    cmp = rig.panel.compare
    cmp.choice.value = "paper mode"
    assert wait_until(lambda: rig.pipeline.frame().compare_label == "paper mode", 5.0)
    assert rig.shows(lambda p: "Angle between the two estimates" in p.compare.text.content
                     and "forearm" in p.compare.text.content, 10.0)
    cmp.choice.value = "none"
    assert wait_until(lambda: rig.pipeline.frame().compare_label == "", 5.0)


def test_beta_says_it_only_caps_the_proportional_correction(rig: Rig) -> None:
    """Issue: β above the cap looked live in the recommended mode; there it only caps each correction rate
    at 2β, the tilt and heading gains act below it. The line under β says so, in the labels' own words."""
    beta = rig.control("beta")
    assert beta.note is not None
    rig.refreshed()
    note = beta.note.content
    for f in ("correction", "k_tilt", "k_heading"):  # named as their controls and the feedback name them
        assert by_name(f).symbol in note, (f, note)
    assert by_name("correction").describe("proportional") in note  # 'Proportional correction on'
    assert "caps each correction rate at 2β" in note and f"Now: {note.strip('_')}" in (beta.handle.hint or "")
    assert not beta.handle.disabled  # it still acts (as the cap)
    rig.control("correction").handle.value = False  # the fixed step: β is the rate itself
    assert wait_until(lambda: rig.snap().base_params.correction == "fixed", 2.0)
    assert rig.shows(lambda p: rig.control("beta").note.content == ""  # type: ignore[union-attr]
                     and "Now:" not in (rig.control("beta").handle.hint or ""))


def test_the_comparison_offers_only_the_installed_filters(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    from agof_viz.filters import streaming

    with make_rig(tmp_path) as rig:
        offered = tuple(rig.panel.compare.choice.options)
        assert offered[0] == "none" and "paper mode" in offered
        for name, peer in streaming.PEERS.items():
            assert (peer.label in offered) == peer.available, name
    monkeypatch.setattr(streaming, "available", lambda runner: runner == "agof-paper")  # no peers extra
    with make_rig(tmp_path / "bare") as rig:
        assert tuple(rig.panel.compare.choice.options) == ("none", "paper mode")


def test_a_peer_filter_chosen_in_the_folder_runs_beside_agof(rig: Rig) -> None:
    pytest.importorskip("vqf", reason="vqf needs the peers extra")
    rig.panel.compare.choice.value = "vqf"
    assert wait_until(lambda: rig.pipeline.frame().compare_label == "vqf", 5.0)
    assert rig.shows(lambda p: "Angle between the two estimates" in p.compare.text.content
                     and "A/B comparison: vqf" in p.compare.feedback.content, 10.0)


def test_the_elbow_constraint_line_says_what_the_arm_rests_on():
    from agof_viz.pipeline.views import JointView
    from agof_viz.viewer.panels.joint import NO_MAG_DRIFT, describe

    def view(**kw: object) -> JointView:
        base: dict[str, object] = dict(joint="2d", acquired=True, converged=True, sigma_deg=1.2,
                                       correction_deg=12.34, levers_found=True, axes_found=True,
                                       magnetometers=True, calibration_ready=True)
        return JointView(**{**base, **kw})  # type: ignore[arg-type]

    assert "Off: each sensor is filtered alone." == describe(None, None, True)
    assert "forearm's heading drifts away" in describe(None, None, False)
    assert "compiled code is loading" in describe(None, "2d", True, ready=False)
    assert "lever arms" in describe(view(levers_found=False), "2d", True)
    assert "searching the heading" in describe(view(acquired=False, sigma_deg=40.0), "2d", True)
    line = describe(view(), "2d", True)
    assert "**converged** (± 1.2°)" in line and "heading correction +12.3°" in line and "axes fitted" in line
    assert NO_MAG_DRIFT not in line
    assert "not right yet" in describe(view(magnetometers=False, calibration_ready=False), "2d", False)
    assert NO_MAG_DRIFT in describe(view(magnetometers=False), "2d", False)
    assert "axes" not in describe(view(), "3d", True)
