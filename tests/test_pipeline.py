"""The live pipeline: requests between samples, snapshots, auto-calibration, recording and its failures."""

from __future__ import annotations

import errno
import math
from pathlib import Path

import numpy as np
import pytest
from helpers import wait_until

from agof_viz import quaternion as qt
from agof_viz.filters.agof import AgofParams
from agof_viz.pipeline import Outcome, Pipeline, recording_path
from agof_viz.recordings.raw import CsvRecordingWriter
from agof_viz.sources import read_recording


@pytest.fixture
def pipeline(tmp_path):
    p = Pipeline("sim://arm?seed=1", recordings=tmp_path / "recordings",
                 calibrations=tmp_path / "cal").start()
    yield p
    p.close()


def test_snapshot_tracks_the_simulator_and_calibrates_itself(pipeline):
    assert wait_until(lambda: pipeline.snapshot().calibrated, 10.0), pipeline.snapshot().calibration_state
    snap = pipeline.snapshot()
    assert set(snap.sensors) == {0, 1}
    assert [snap.sensors[i].name for i in (0, 1)] == ["upper_arm", "forearm"]
    errors = {i: v.error_deg for i, v in snap.sensors.items()}
    assert all(e is not None and e < 5.0 for e in errors.values()), (errors, snap.t)
    assert snap.truth_positions is not None
    assert np.linalg.norm(snap.positions["wrist"] - snap.truth_positions["wrist"]) < 0.05
    assert "elbow_flexion" in snap.angles and snap.history["t"].size > 50
    seq = snap.seq
    assert wait_until(lambda: pipeline.snapshot().seq > seq, 2.0)


def test_parameter_change_applies_between_samples_and_keeps_state(pipeline):
    assert wait_until(lambda: pipeline.snapshot().calibrated, 10.0)
    before = pipeline.snapshot()
    pipeline.set_params(AgofParams.recommended(beta=0.05))
    assert wait_until(lambda: pipeline.params().beta == 0.05 and pipeline.params(1).beta == 0.05, 2.0)
    after = pipeline.snapshot()
    assert all(after.sensors[i].initialised for i in (0, 1))  # not reset by the change
    assert after.processed > before.processed
    with pytest.raises(TypeError):
        pipeline.set_params({"beta": 1.0})  # type: ignore[arg-type]


@pytest.mark.parametrize("name", ["../evil", "a/b", "/etc/passwd", "..", "", "x\\y", "ok\nname"])
def test_recording_names_never_leave_the_folder(tmp_path, name):
    with pytest.raises(ValueError, match=r"not allowed|leave"):
        recording_path(tmp_path / "recordings", name)


def test_recording_writes_a_replayable_file(pipeline, tmp_path):
    path = pipeline.start_recording("session 1")
    assert path == (tmp_path / "recordings" / "session 1.csv").resolve()
    assert wait_until(lambda: (i := pipeline.recording_info()) is not None and min(i.samples.values(),
                                                                                    default=0) > 100, 10.0)
    pipeline.stop_recording()
    assert wait_until(lambda: any("recording saved" in m for m in pipeline.snapshot().messages), 3.0)
    rec = read_recording(path)
    assert len(rec.samples) > 100 and {s.sensor for s in rec.samples} == {0, 1}
    assert all(s.truth is not None for s in rec.samples)


def test_full_disk_stops_recording_and_keeps_what_was_written(pipeline, tmp_path, monkeypatch):
    original = CsvRecordingWriter.write
    calls = {"n": 0}

    def write(self, s):
        calls["n"] += 1
        if calls["n"] > 150:
            raise OSError(errno.ENOSPC, "No space left on device")
        original(self, s)

    monkeypatch.setattr(CsvRecordingWriter, "write", write)
    path = pipeline.start_recording("full")
    assert wait_until(lambda: any("recording stopped" in m for m in pipeline.snapshot().messages), 5.0)
    snap = pipeline.snapshot()
    assert snap.recording is None
    assert any("No space left" in m for m in snap.messages)
    n = snap.processed
    assert wait_until(lambda: pipeline.snapshot().processed > n, 2.0)  # tracking goes on
    assert len(read_recording(path).samples) == 150


def test_bad_source_is_reported_and_tracking_can_resume(pipeline):
    pipeline.connect("/dev/does-not-exist-agof", format="marg")
    assert wait_until(lambda: (s := pipeline.snapshot().stats) is not None and s.state == "disconnected", 5.0)
    assert "cannot open" in pipeline.snapshot().stats.last_error
    pipeline.connect("sim://arm")
    assert wait_until(lambda: pipeline.snapshot().stats.state == "connected", 5.0)
    pipeline.connect(str(Path("no-such-recording.csv")))
    assert wait_until(lambda: any("cannot open no-such-recording.csv" in m
                                  for m in pipeline.snapshot().messages), 3.0)


def test_gyro_bias_step_saves_and_applies_a_calibration(tmp_path):
    """In the simulator's first still seconds: hold still 3 s → a JSON file with the true bias, applied."""
    from agof_viz.calibration import load_calibrations
    from agof_viz.sources.simulator import Simulator

    true_bias = Simulator(seed=4).bias0[0]
    p = Pipeline("sim://arm?seed=4", recordings=tmp_path / "rec", calibrations=tmp_path / "cal").start()
    try:
        p.start_sensor_calibration("gyro_bias", 0)
        outcome = lambda: p.snapshot(history=False).outcomes.get("sensor_calibration")  # noqa: E731
        assert wait_until(lambda: outcome() == Outcome.DONE, 8.0), p.snapshot().sensor_calibration_state
        assert p.snapshot().calibrations == ("upper_arm",)
        saved = load_calibrations(tmp_path / "cal")["upper_arm"]
        assert np.allclose(saved.gyr_bias, true_bias, atol=0.002)
        p.start_sensor_calibration("magnetometer", 1)
        assert wait_until(lambda: "points" in p.snapshot().sensor_calibration_state, 5.0)
        p.finish_sensor_calibration()  # a few arm movements never cover the sphere: refused, with why
        assert wait_until(lambda: outcome() == Outcome.REFUSED, 5.0)
        assert "coverage" in p.snapshot().sensor_calibration_state or "points" in \
            p.snapshot().sensor_calibration_state
        with pytest.raises(ValueError):
            p.start_sensor_calibration("accelerometer", 0)
    finally:
        p.close()


# --- runs: a new source starts everything anew (on sample time: flat-out simulators) -----------------------
def _flat(seed: int, seconds: float) -> str:
    return f"sim://arm?seed={seed}&speed=0&seconds={seconds:g}"


def _done(p: Pipeline, samples: int, timeout: float = 60.0) -> bool:
    return wait_until(lambda: p.snapshot(history=False).processed >= samples
                      and p.snapshot(history=False).calibrated, timeout)


def test_a_new_source_starts_a_new_run_and_the_history_follows_it(tmp_path):
    """Reconnecting once froze the plots (the history clock was never reset) and kept the old filters
    (80° of error for 15 s while the panel said calibrated)."""
    p = Pipeline(_flat(1, 30), recordings=tmp_path / "rec", calibrations=tmp_path / "cal").start()
    try:
        assert _done(p, 2 * 100 * 30)
        first = p.snapshot()
        assert first.history["t"][-1] > 29.0
        p.connect(_flat(2, 6))
        assert wait_until(lambda: p.snapshot(history=False).run == first.run + 1, 10.0)
        assert _done(p, 2 * 100 * 6)
        snap = p.snapshot()
        assert snap.processed == 2 * 100 * 6  # counted in this run only
        t = snap.history["t"]
        assert t.size > 300 and t[0] >= 0.0 and t[-1] <= 6.0  # the new source's time, nothing of the old
        assert np.isfinite(snap.history["elbow_flexion"][-50:]).all()
        assert all(v.error_deg is not None and v.error_deg < 5.0 for v in snap.sensors.values()), snap.sensors
        assert p.frame().run == snap.run
        assert any("new run" in m or "reading sim" in m for m in snap.messages)
    finally:
        p.close()


def test_a_recording_after_a_reconnect_has_an_angle_row_for_every_forearm_sample(tmp_path):
    from agof_viz.recordings.reader import load_session

    p = Pipeline(_flat(1, 10), recordings=tmp_path / "rec", calibrations=tmp_path / "cal").start()
    try:
        assert _done(p, 2 * 100 * 10)
        run = p.snapshot(history=False).run
        p.connect("sim://arm?seed=3&speed=4&seconds=8")  # 4× real time: the recording starts with the run
        path = p.start_recording("after reconnect")
        assert wait_until(lambda: (s := p.snapshot(history=False)).run > run and s.stats.state == "finished",
                          60.0)
        p.stop_recording()
        assert wait_until(lambda: not p.recording_info().active, 10.0)  # type: ignore[union-attr]
    finally:
        p.close()
    s = load_session(path)
    fore = np.array([x.t for x in s.samples_of(1)])
    assert fore.size >= 780 and s.limb is not None and s.limb.calibration is not None
    assert len(s.angles) >= 570  # initialised in 1 s, calibrated on the next still second, then every row
    assert np.array_equal(s.angles.t, fore[fore >= s.angles.t[0]])
    assert np.isfinite(s.angles.angles["elbow_flexion"]).all()


def test_saving_the_learned_bias_keeps_the_loaded_magnetometer_model(tmp_path):
    """"Save sensor calibrations" once overwrote a magnetometer calibration loaded at start with identity."""
    from agof_viz.calibration import SensorCalibration, load_calibrations

    cal_dir = tmp_path / "cal"
    W = np.array([[1.02, 0.01, 0.0], [0.01, 0.98, 0.02], [0.0, 0.02, 1.01]])
    h = np.array([3.0, -2.0, 5.0])
    SensorCalibration(name="forearm", sensor=1, mag_W=W, mag_h=h, mag_field=48.5).save(cal_dir)
    p = Pipeline(_flat(2, 20), recordings=tmp_path / "rec", calibrations=cal_dir).start()
    try:
        assert _done(p, 2 * 100 * 20)
        assert p.snapshot(history=False).calibrations == ("forearm",)
        p.save_learned_bias()
        outcome = lambda: p.snapshot(history=False).outcomes.get("calibration")  # noqa: E731
        assert wait_until(lambda: outcome() == Outcome.DONE, 10.0), p.snapshot(history=False).feedback
    finally:
        p.close()
    saved = load_calibrations(cal_dir)
    assert set(saved) == {"upper_arm", "forearm"}
    fore = saved["forearm"]
    assert np.allclose(fore.mag_W, W) and np.allclose(fore.mag_h, h) and fore.mag_field == 48.5
    assert np.linalg.norm(fore.gyr_bias) > 0 and fore.quality["gyr_bias_from"] == "AGOF estimate"
    assert np.allclose(saved["upper_arm"].mag_W, np.eye(3))


def test_the_npose_countdown_runs_on_the_injected_clock(tmp_path):
    now = [1000.0]
    p = Pipeline("sim://arm?seed=1", recordings=tmp_path / "rec", calibrations=tmp_path / "cal",
                 auto_calibrate=False, clock=lambda: now[0]).start()
    try:
        assert wait_until(lambda: len(p.snapshot(history=False).sensors) == 2, 10.0)
        p.calibrate_npose(countdown=3.0, duration=0.5)
        assert wait_until(lambda: p.snapshot(history=False).calibration_state.startswith("N-pose in 3"), 5.0)
        assert not p.snapshot(history=False).calibrated  # the clock stands still: so does the countdown
        now[0] += 3.0
        assert wait_until(lambda: "hold still" in p.snapshot(history=False).calibration_state, 5.0)
        now[0] += 0.6
        assert wait_until(lambda: p.snapshot(history=False).calibrated, 5.0), \
            p.snapshot(history=False).calibration_state
    finally:
        p.close()


def test_an_npose_can_be_scripted_on_sample_time(tmp_path):
    """``launch.py --npose-after S`` (boards in --terminal mode have no button): the N-pose starts S s of
    sample time into the run, its countdown and hold on sample time as well, so a flat-out source is
    calibrated where the script said, whatever the clock (here standing still)."""
    from agof_viz.cli import parser, settings
    from agof_viz.recordings.reader import load_session

    assert settings(parser().parse_args(["--npose-after", "4"]))["npose_after"] == 4.0
    p = Pipeline("sim://arm?seed=1&speed=0&seconds=8", recordings=tmp_path / "rec",
                 calibrations=tmp_path / "cal", auto_calibrate=False, clock=lambda: 0.0)
    path = p.record_to(tmp_path / "scripted")
    p.calibrate_npose(countdown=0.5, duration=2.0, at=0.5)  # held from 1.0 s to 3.0 s: the still N-pose
    p.start()
    try:
        assert wait_until(lambda: p.snapshot(history=False).processed >= 2 * 100 * 8, 60.0)
        snap = p.snapshot(history=False)
    finally:
        p.close()
    assert snap.calibrated and any("N-pose calibration done" in m for m in snap.messages), snap.messages
    rows = load_session(path).angles.t
    assert rows.size > 400 and 2.9 < rows[0] < 3.2  # the first angle row: right after the hold


def test_the_live_readouts_show_each_sensors_state_chips(tmp_path):
    """Issue 20, item 12: the Live tab says, per sensor, what its filter is doing (the rejections were two
    screens down on Tune): three still seconds of the simulator's N-pose are "at rest" for both sensors,
    and a sensor whose filter has not started says "initialising"."""
    from dataclasses import replace

    from agof_viz.viewer.panels.readouts import readout_text, sensor_states

    p = Pipeline("sim://arm?seed=1&speed=0&seconds=3", recordings=tmp_path / "rec",
                 calibrations=tmp_path / "cal", clock=lambda: 0.0).start()
    try:
        assert wait_until(lambda: p.snapshot(history=False).processed >= 2 * 100 * 3, 60.0)
        snap = p.snapshot(history=False)
    finally:
        p.close()
    assert all(sensor_states(v) == ["at rest"] for v in snap.sensors.values()), snap.sensors
    assert readout_text(snap).splitlines()[0] == r"**upper\_arm** `at rest` · **forearm** `at rest`"
    starting = replace(snap.sensors[1], initialised=False, at_rest=False, mag_rejected=True)
    assert sensor_states(starting) == ["initialising", "mag rejected"]
    assert sensor_states(replace(starting, stale=True, age=1.25)) == ["stale (1.2 s)"]


def test_parameter_requests_are_applied_in_order_and_answered(tmp_path):
    p = Pipeline(_flat(1, 5), recordings=tmp_path / "rec", calibrations=tmp_path / "cal").start()
    try:
        a = p.change_params({"beta": 0.2})
        b = p.change_params({"k_tilt": 2.0}, sensor=1)
        c = p.change_params({"beta": -1.0})
        assert a < b < c
        assert wait_until(lambda: p.snapshot(history=False).applied_request >= c, 10.0)
        snap = p.snapshot(history=False)
        assert snap.base_params.beta == 0.2 and snap.outcomes["filter"] == Outcome.REFUSED
        assert p.params(1).k_tilt == 2.0 and p.params(1).beta == 0.2 and p.params(0).k_tilt == 1.0
    finally:
        p.close()


def test_an_ab_comparison_runs_a_second_filter_on_the_same_samples(tmp_path):
    p = Pipeline(_flat(1, 20), recordings=tmp_path / "rec", calibrations=tmp_path / "cal",
                 params=AgofParams.recommended(beta=0.0)).start()
    try:
        with pytest.raises(ValueError, match="unknown comparison"):
            p.set_compare("kalman")
        p.set_compare("paper")
        assert _done(p, 2 * 100 * 20)
        fr = p.frame()
        assert fr.compare_label == "paper mode" and fr.compare_positions is not None
        assert set(fr.compare_segments) == {"humerus", "forearm"}  # type: ignore[arg-type]
        for v in fr.sensors.values():  # the paper mode (β 0.0756) and the tuned filter (β = 0) differ
            assert v.compare is not None and v.compare_deg is not None and v.compare_deg > 0.0
            assert v.compare_deg == pytest.approx(np.degrees(qt_angle(v.quat, v.compare)), abs=1e-9)
        p.set_compare(None)
        assert wait_until(lambda: p.frame().compare_positions is None, 10.0)
    finally:
        p.close()


def qt_angle(a, b) -> float:
    from agof_viz import quaternion as qt

    return float(qt.angle_between(a, b))


def test_frames_carry_the_facing_of_the_calibration(tmp_path):
    p = Pipeline(_flat(1, 5), recordings=tmp_path / "rec", calibrations=tmp_path / "cal", facing=90.0).start()
    try:
        assert p.frame().facing is None or not p.frame().calibrated
        assert _done(p, 2 * 100 * 5)
        assert p.frame().facing == pytest.approx(90.0)
        assert p.snapshot(history=False).facing == p.frame().facing
    finally:
        p.close()


@pytest.mark.parametrize("mode", ["vqf", "madgwick"])
def test_an_ab_comparison_with_a_peer_filter_follows_the_truth_beside_agof(tmp_path, mode):
    """vqf and Madgwick (the peers extra) as the second filter, sample by sample on the same samples."""
    from agof_viz.filters import peers, streaming

    pytest.importorskip(peers.RUNNERS[streaming.PEERS[mode].runner][0],
                        reason=f"{mode} needs the peers extra")
    p = Pipeline(_flat(3, 12), recordings=tmp_path / "rec", calibrations=tmp_path / "cal").start()
    try:
        p.set_compare(mode)
        assert _done(p, 2 * 100 * 12)
        assert wait_until(lambda: p.snapshot(history=False).outcomes.get("filter") == Outcome.DONE, 10.0)
        fr = p.frame()
        assert fr.compare_label == streaming.PEERS[mode].label and fr.compare_positions is not None
        for v in fr.sensors.values():
            assert v.compare is not None and v.truth is not None and v.compare[0] >= 0.0
            assert np.degrees(qt_angle(v.compare, v.truth)) < 15.0, (mode, v.name)  # a real estimate
            assert v.compare_deg == pytest.approx(np.degrees(qt_angle(v.quat, v.compare)), abs=1e-9)
    finally:
        p.close()


def test_a_comparison_whose_package_is_missing_is_refused(tmp_path, monkeypatch):
    from agof_viz.filters import streaming
    from agof_viz.pipeline import compare_choices

    monkeypatch.setattr(streaming, "available", lambda runner: runner != "madgwick")
    assert "madgwick" not in compare_choices() and "paper" in compare_choices()
    p = Pipeline(_flat(1, 1), recordings=tmp_path / "rec", calibrations=tmp_path / "cal")
    with pytest.raises(ValueError, match="needs the package"):
        p.set_compare("madgwick")


@pytest.mark.parametrize("mode", ["paper", "vqf"])
def test_a_replayed_recording_shows_the_comparison_computed_over_it_at_the_playhead(tmp_path, mode):
    """On the timeline the comparison is the peer's batch form over the whole recording (through
    offline.estimate_peer), shown at the playhead in the live frame's fields; it follows seeks, survives
    a re-filter, and a recording opened while a comparison is chosen gets it too."""
    from agof_viz import offline
    from agof_viz.pipeline import COMPARE_LABELS
    from agof_viz.sources.simulator import SimConfig, Simulator

    if mode == "vqf":
        pytest.importorskip("vqf", reason="vqf needs the peers extra")
    label = COMPARE_LABELS[mode]

    path = tmp_path / "sim.csv"
    with CsvRecordingWriter(path) as w:
        for s in Simulator(SimConfig(rate=50.0, seed=2)).generate(12.0).samples():
            w.write(s)
    p = Pipeline(str(path), recordings=tmp_path / "rec", calibrations=tmp_path / "cal").start()
    try:
        assert wait_until(lambda: p.snapshot(history=False).timeline is not None, 30.0)
        assert p.frame().compare_label == ""
        p.set_compare(mode)
        assert wait_until(lambda: p.frame().compare_label == label, 30.0)
        assert wait_until(lambda: p.snapshot(history=False).outcomes["filter"] == Outcome.DONE, 10.0)
        p.seek(9.0)
        assert wait_until(lambda: p.snapshot(history=False).timeline.t == 9.0, 10.0)
        fr = p.frame()
        assert fr.compare_positions is not None and set(fr.compare_segments or {}) == {"humerus", "forearm"}
        expected = offline.estimate_peer(offline.load(path), mode)
        for sid, v in fr.sensors.items():
            e = expected[sid]
            i = int(np.searchsorted(e.t, v.t, side="right")) - 1
            assert v.compare is not None and np.allclose(v.compare, e.quat[i], atol=1e-12)
            assert v.compare_deg == pytest.approx(np.degrees(qt_angle(v.quat, v.compare)), abs=1e-9)
        before = fr.sensors[1].compare
        p.seek(3.0)
        assert wait_until(lambda: p.frame().sensors[1].t < 3.1, 10.0)
        assert qt_angle(p.frame().sensors[1].compare, before) > 0.01  # it moved with the playhead
        rid = p.change_params({"beta": 0.3})  # a re-filter of the estimates leaves the comparison as it was
        assert wait_until(lambda: p.snapshot(history=False).applied_request >= rid, 30.0)
        assert p.frame().compare_label == label
        p.connect(str(path))  # a new run on the same recording: the chosen comparison comes with it
        assert wait_until(lambda: p.frame().compare_label == label
                          and p.snapshot(history=False).run > fr.run, 30.0)
        p.set_compare(None)
        assert wait_until(lambda: p.frame().compare_label == "" and all(
            v.compare is None for v in p.frame().sensors.values()), 10.0)
    finally:
        p.close()


def test_a_clipped_simulator_gyro_shows_in_the_saturation_band(tmp_path):
    """Issue 13: the gyro saturation flag reaches the plots' history (the 'gyro saturated' band): the
    simulator clipped at ±2.05 rad/s saturates in the arm's fastest move (at 40 s), and the filter infers
    the range from the flat tops."""
    p = Pipeline("sim://arm?seed=1&speed=0&seconds=42&gyr_range=2.05", recordings=tmp_path / "rec",
                 calibrations=tmp_path / "cal").start()
    try:
        assert wait_until(lambda: p.snapshot(history=False).processed >= 2 * 100 * 42, 60.0)
        hist = p.history()
        flags = np.concatenate([hist[f"gyr_sat_{sid}"] for sid in (0, 1)])
        seen = flags[np.isfinite(flags)]
        assert set(np.unique(seen)) <= {0.0, 1.0} and seen.max() == 1.0
    finally:
        p.close()


# --- the elbow constraint (agof_viz.joints) in the live path ----------------------------------------------
def _relative_error(snap) -> tuple[float, float]:
    """Degrees between the forearm sensor's orientation relative to the upper arm's and the truth's: through
    the constraint, and the forearm filter's own."""
    up, fore = snap.sensors[0], snap.sensors[1]
    truth = qt.multiply(qt.conjugate(up.truth), fore.truth)
    joint = qt.multiply(qt.conjugate(up.quat), snap.joint.quat)
    own = qt.multiply(qt.conjugate(up.quat), fore.quat)
    return (math.degrees(float(qt.angle_between(joint, truth))),
            math.degrees(float(qt.angle_between(own, truth))))


def _joint_pipeline(tmp_path: Path, url: str, record: str | None = None) -> tuple[Pipeline, Path | None]:
    """A started pipeline on ``url`` once the tracker's kernel has loaded (the app tracks the pair only then)
    and, with ``record``, the raw path of the session it records; the caller closes it."""
    from agof_viz.joints import compiled

    assert compiled().wait(180.0)
    p = Pipeline(url, recordings=tmp_path / "rec", calibrations=tmp_path / "cal")
    path = p.record_to(tmp_path / record) if record is not None else None
    return p.start(), path


def _to_the_end(p: Pipeline, seconds: float) -> None:
    """Wait until both sensors' ``seconds`` of a flat-out simulator are processed."""
    assert wait_until(lambda: p.snapshot(history=False).processed >= 2 * 100 * seconds, max(60.0, seconds))


def test_without_magnetometers_the_elbow_constraint_carries_the_forearm_heading(tmp_path):
    """6D: the forearm filter's heading is its own; after four minutes of the script the constraint has the
    relative orientation, says it has converged, and the panel's view says the heading drifts."""
    p, _ = _joint_pipeline(tmp_path, "sim://arm?seed=1&speed=0&seconds=240&magnetometer=false")
    try:
        _to_the_end(p, 240)
        snap = p.snapshot()
        view = snap.joint
        assert view is not None and view.joint == "2d" and not view.magnetometers
        assert view.acquired and view.levers_found and view.axes_found
        joint, own = _relative_error(snap)
        assert joint < 4.0 and own > 20.0, (joint, own)  # one instant (0.7° RMS over the last minute)
        assert np.isfinite(snap.history["joint_sigma"][-10:]).all()
    finally:
        p.close()


def test_the_elbow_constraint_can_be_turned_off_and_the_magnetometers_too(tmp_path):
    p, _ = _joint_pipeline(tmp_path, "sim://arm?seed=2&speed=0&seconds=20")
    try:
        assert wait_until(lambda: p.snapshot(history=False).joint is not None, 60.0)
        assert p.snapshot(history=False).joint.magnetometers  # type: ignore[union-attr]
        p.set_joint(None)
        assert wait_until(lambda: p.joint is None and p.snapshot(history=False).joint is None, 10.0)
        p.set_joint("2d")
        p.set_use_magnetometer(False)
        p.connect("sim://arm?seed=2&speed=0&seconds=20")
        assert wait_until(lambda: (j := p.snapshot(history=False).joint) is not None and not j.magnetometers,
                          60.0)
        with pytest.raises(ValueError, match="joint"):
            p.set_joint("4d")  # type: ignore[arg-type]
    finally:
        p.close()


def test_without_magnetometers_the_elbow_angles_are_right_over_a_five_minute_session(tmp_path):
    """The issue's criterion, 6D on the simulator through the live path and a recording: elbow flexion and
    pronation RMSE ≤ 2° over five minutes after the first 10 s of movement (the script moves from 4 s).
    The shoulder's first swings, the elbow still, give the relative heading (both gyros see one
    rotation); the elbow's first flexion gives the facing; the N-pose follows both. Every recorded row
    counts: none is blank. Measured over seeds 1–3: flexion 0.25–0.42°, pronation 0.36–1.09°."""
    from agof_viz.recordings.reader import load_session
    from agof_viz.sources.simulator import arm_script

    p, path = _joint_pipeline(tmp_path, "sim://arm?seed=2&speed=0&seconds=310&magnetometer=false", "rec6d")
    try:
        _to_the_end(p, 310)
        messages = p.snapshot(history=False).messages
    finally:
        p.close()
    assert any("N-pose re-derived" in m and "from the elbow's axis" in m for m in messages), messages
    session = load_session(path)  # type: ignore[arg-type]
    angles = session.angles
    truth = arm_script().angles(angles.t + session.source_t0)  # the session's time → the script's
    scored = angles.t > 14.0
    assert angles.t[-1] > 305.0
    for name, limit in (("elbow_flexion", 2.0), ("elbow_pronation", 2.0), ("elbow_carrying", 2.0)):
        err = angles.angles[name][scored] - truth[name][scored]
        assert np.isfinite(err).all(), name
        assert np.sqrt(np.mean(err**2)) < limit, (name, np.sqrt(np.mean(err**2)))


@pytest.mark.slow
@pytest.mark.parametrize("start_9d", [True, False])
def test_switching_the_magnetometers_mid_session_keeps_the_elbow_angles_right(tmp_path, start_9d):
    """The issue's case: the magnetometers switched off a minute into a 9D session. The filters used to
    restart in new earth frames while the N-pose stayed in the old ones (pronation 96° off at every row
    after, measured); now each filter goes on without them, its frame continuous, and the angles stay
    right. Switched on in a 6D session, the frames turn to north: the calibration is dropped, the N-pose
    taken again (the simulator takes it by itself), and the angles are right again after it."""
    from agof_viz.joints import compiled
    from agof_viz.recordings.reader import load_session
    from agof_viz.sources.simulator import arm_script

    assert compiled().wait(180.0)
    p = Pipeline("sim://arm?seed=1&speed=0&seconds=150", recordings=tmp_path / "rec",
                 calibrations=tmp_path / "cal", use_magnetometer=start_9d)
    path = p.record_to(tmp_path / "switch")
    p.set_use_magnetometer(not start_9d, at=60.0)  # on sample time: the flat-out run cannot be caught
    p.start()
    try:
        _to_the_end(p, 150)
        snap = p.snapshot(history=False)
    finally:
        p.close()
    assert snap.joint is not None and snap.joint.magnetometers == (not start_9d)
    said = "magnetometers off" if start_9d else "take the N-pose again"
    assert any(said in m for m in snap.messages), snap.messages
    angles = load_session(path).angles
    truth = arm_script().angles(angles.t)
    after = angles.t > 90.0
    assert after.sum() > 5000
    for name in ("elbow_flexion", "elbow_pronation", "elbow_carrying"):
        err = angles.angles[name][after] - truth[name][after]
        assert np.sqrt(np.mean(err**2)) < 2.0, (name, np.sqrt(np.mean(err**2)))


def test_a_flat_out_session_records_the_same_angles_whatever_its_batches(tmp_path):
    """Sample time, not batches: the same 6D simulator session twice, flat out, records the same angle
    rows, although the calibration changes three times on the way (the N-pose, the constraint's heading,
    the elbow's axis) and the pipeline's batches differ from run to run: each row is posed with the
    calibration in force when its sample came."""
    from agof_viz.recordings.reader import load_session

    rows = []
    for k in range(2):
        (tmp_path / str(k)).mkdir()
        p, path = _joint_pipeline(tmp_path / str(k), "sim://arm?seed=2&speed=0&seconds=40&magnetometer=false",
                                  "det")
        try:
            _to_the_end(p, 40)
        finally:
            p.close()
        rows.append(load_session(path).angles)  # type: ignore[arg-type]
    assert len(rows[0]) > 3000 and np.array_equal(rows[0].t, rows[1].t)
    for name in ("elbow_flexion", "elbow_pronation", "elbow_carrying"):
        np.testing.assert_array_equal(rows[0].angles[name], rows[1].angles[name], err_msg=name)


def test_the_elbows_fitted_axes_set_the_segment_axes_so_a_wrong_facing_does_not_skew_the_elbow(tmp_path):
    """9D, the subject facing 15° off the bearing given for the N-pose: the static pose alone turns the
    elbow's flexion axis 15° (pronation and carrying 8° off, measured); once the tracker has fitted the
    elbow's axes they refine the calibration (no flexion/pronation trials asked) and the elbow angles
    are right again."""
    from agof_viz.joints import compiled
    from agof_viz.recordings.reader import load_session
    from agof_viz.sources.simulator import arm_script

    assert compiled().wait(180.0)
    p = Pipeline("sim://arm?seed=2&speed=0&seconds=120", recordings=tmp_path / "rec",
                 calibrations=tmp_path / "cal", facing=15.0)
    path = p.record_to(tmp_path / "facing")
    p.start()
    try:
        _to_the_end(p, 120)
        messages = p.snapshot(history=False).messages
        method = p.limb.calibration.method  # type: ignore[union-attr]
    finally:
        p.close()
    assert method == "static+axes" and any("segment axes from the elbow's axes" in m for m in messages)
    session = load_session(path)
    angles = session.angles
    truth = arm_script().angles(angles.t + session.source_t0)  # the session's time → the script's
    late = angles.t > 60.0
    for name in ("elbow_flexion", "elbow_pronation", "elbow_carrying"):
        err = angles.angles[name][late] - truth[name][late]
        assert np.sqrt(np.mean(err**2)) < 2.0, (name, np.sqrt(np.mean(err**2)))


def test_6d_angles_are_marked_unreliable_until_the_npose_rests_on_the_constraint(tmp_path):
    """Six seconds: calibrated (the simulator's N-pose) and the constraint has the heading from the
    shoulder's swing, but the elbow has not flexed yet, so nothing gives the facing: every angle is
    marked, and the readouts say why."""
    from agof_viz.viewer.panels.readouts import readout_text

    p, _ = _joint_pipeline(tmp_path, "sim://arm?seed=2&speed=0&seconds=6&magnetometer=false")
    try:
        _to_the_end(p, 6)
        fr = p.frame()
        text = readout_text(p.snapshot(history=False))
    finally:
        p.close()
    assert fr.calibrated and fr.joint is not None and not fr.joint.calibration_ready
    assert fr.angles and all(fr.unreliable.get(name) for name in fr.angles)
    assert "without magnetometers the angles wait for the elbow constraint" in text
    assert "gimbal lock" not in text


# --- validity: a stopped sensor is lost (agof_viz.validity) -----------------------------------------------
class _Silenced:
    """``open_fn`` for a pipeline: the flat-out simulator ``url`` with one sensor's samples left out from
    ``stop`` s of sample time until ``resume`` (a board that stops and starts again); ``live`` keeps the
    source connected after the simulator has ended (nothing more comes, as from a board that hangs)."""

    def __init__(self, sensor: int, stop: float, resume: float = math.inf, live: bool = False) -> None:
        self.sensor, self.stop, self.resume, self.live = sensor, stop, resume, live

    def __call__(self, url: str, **options: object):
        from agof_viz.sources import open_source
        from agof_viz.sources.source import ThreadedSource

        cut = self

        class Silenced(ThreadedSource):
            def _produce(self) -> None:
                inner = open_source(url)
                self._tracker.set_state("connected")
                try:
                    while not self._stop.is_set():
                        batch = inner.read(timeout=0.05)
                        if not batch and inner.stats.state == "finished":
                            break
                        self._emit([s for s in batch if not (s.sensor == cut.sensor
                                                             and cut.stop <= s.t < cut.resume)])
                    if cut.live:
                        self._stop.wait()
                finally:
                    inner.close()

        return Silenced(url, live=False).start()


def _silenced_pipeline(tmp_path: Path, seconds: float, cut: _Silenced, clock, record: bool = False):
    from agof_viz.joints import compiled

    assert compiled().wait(180.0)
    p = Pipeline(_flat(1, seconds), recordings=tmp_path / "rec", calibrations=tmp_path / "cal",
                 open_fn=cut, clock=clock)
    path = p.record_to(tmp_path / "lost") if record else None
    return p.start(), path


@pytest.mark.parametrize(("silent", "lost"), [(0.6, True), (0.4, False)])
def test_a_stopped_forearm_is_lost_after_half_a_second_of_sample_time(tmp_path, silent, lost):
    """Two sensors; the forearm stops at 12 s and the upper arm sends ``silent`` s more: on sample time
    (the clock stands still) the forearm is lost past 0.5 s — the elbow's angles say "sensor lost", the
    shoulder's stay valid, the constraint is not converged and names the sensor, the terminal line and
    the readouts say so and never show its old rate — and not before."""
    from agof_viz.cli import status_line
    from agof_viz.validity import Reason
    from agof_viz.viewer.panels.joint import describe
    from agof_viz.viewer.panels.readouts import readout_text

    p, _ = _silenced_pipeline(tmp_path, 12.0 + silent, _Silenced(1, 12.0), lambda: 0.0)
    try:
        assert wait_until(lambda: p.snapshot(history=False).stats.state == "finished", 60.0)
        assert wait_until(lambda: p.snapshot(history=False).t >= 12.0 + silent - 0.02, 10.0)
        snap = p.snapshot(history=False)
    finally:
        p.close()
    fore = snap.sensors[1]
    assert fore.stale is lost and fore.age == pytest.approx(silent, abs=0.02)
    assert not snap.sensors[0].stale
    elbow = {k: v for k, v in snap.validity.items() if k.startswith("elbow")}
    shoulder = {k: v for k, v in snap.validity.items() if k.startswith("shoulder")}
    assert len(elbow) == 4 and len(shoulder) == 8
    line = status_line(snap, 1.0)
    if lost:
        assert set(elbow.values()) == {Reason.SENSOR_LOST}
        assert Reason.SENSOR_LOST not in shoulder.values()
        assert snap.joint is not None and not snap.joint.converged and snap.joint.sensor_lost == "forearm"
        assert "sensor lost" in describe(snap.joint, "2d", True)
        assert f"forearm: stale (no data for {silent:.1f} s)" in line and "invalid: sensor_lost" in line
        assert "Hz" not in line.split("forearm:")[1].split("|")[0]
        assert readout_text(snap).count("sensor lost") == 3  # the elbow's three (the shoulder's are fine)
    else:
        assert Reason.SENSOR_LOST not in snap.validity.values() and not snap.joint.sensor_lost
        assert "stale" not in line


def test_a_sensor_that_sends_nothing_at_all_is_lost_on_the_pipelines_clock(tmp_path):
    """Both sensors stop and the source stays connected: no sample shows it, so the pipeline's clock does
    (injected: it moves only when the test moves it); the source panel's rate says stale too."""
    from agof_viz.validity import Reason
    from agof_viz.viewer.panels.readouts import readout_text
    from agof_viz.viewer.panels.source import SourcePanel

    now = [0.0]
    p, _ = _silenced_pipeline(tmp_path, 10.0, _Silenced(1, math.inf, live=True), lambda: now[0])
    try:
        assert wait_until(lambda: p.snapshot(history=False).processed >= 2000, 60.0)
        now[0] = 0.4
        assert not any(v.stale for v in p.snapshot(history=False).sensors.values())
        now[0] = 0.7
        assert wait_until(lambda: all(v.stale for v in p.snapshot(history=False).sensors.values()), 5.0)
        snap = p.snapshot(history=False)
        assert snap.stats.state == "connected"
        assert all(v.age == pytest.approx(0.7) for v in snap.sensors.values())
        assert snap.validity and set(snap.validity.values()) == {Reason.SENSOR_LOST}
        stats = snap.stats.sensors[1]
        assert SourcePanel._rate(stats, snap.sensors[1]) == "**stale (no data for 0.7 s)**"
        text = readout_text(snap)
        assert text.count("sensor lost") == 1 and "**Not valid: sensor lost" in text  # one line, not eight
    finally:
        p.close()


@pytest.mark.slow
def test_recorded_angle_rows_carry_the_flags_and_the_tracker_checks_again_after_a_gap(tmp_path):
    """The upper arm's board stops at 50 s for 3 s (9D, the constraint converged long before): every angle
    row from 0.5 s after its last sample says "sensor lost" (the rows go on: one per forearm sample); when
    it sends again the shoulder is valid at once and the elbow only once the constraint, which took the
    silence as a gap, has converged again. The export of the session says the same (one rule, offline)."""
    from agof_viz.export import export_session, read_angles_csv, read_angles_validity
    from agof_viz.recordings.reader import load_session
    from agof_viz.validity import Reason

    p, path = _silenced_pipeline(tmp_path, 70.0, _Silenced(0, 50.0, 53.0), lambda: 0.0, record=True)
    try:
        assert wait_until(lambda: p.snapshot(history=False).stats.state == "finished", 90.0)
        assert wait_until(lambda: p.snapshot(history=False).t > 69.9, 10.0)
        p.stop_recording()
        assert wait_until(lambda: not p.recording_info().active, 10.0)  # type: ignore[union-attr]
    finally:
        p.close()
    s = load_session(path)  # type: ignore[arg-type]
    upper = np.array([x.t for x in s.samples_of(0)])
    last = upper[upper < 50.0][-1]
    t, valid = s.angles.t, s.angles.validity
    assert set(valid) == set(s.angles.angles) and len(valid) == 12
    before = (t > 45.0) & (t < 50.0)
    # mostly valid before the gap (the elbow 89 % of these 5 s: on the simulator's arm the heading's σ hovers
    # near the 2.75° a converged lock needs, so that its 3σ stays within 10°)
    assert all((valid[k][before] == Reason.OK).mean() > 0.8 for k in ("elbow_flexion", "shoulder_elevation"))
    lost = (t > last + 0.5 + 1e-9) & (t < 53.0)
    assert lost.sum() > 240 and all((v[lost] == Reason.SENSOR_LOST).all() for v in valid.values())
    first_lost = t[valid["elbow_flexion"] == Reason.SENSOR_LOST][0]
    assert 0.5 < first_lost - last <= 0.52  # within 0.5 s and a sample
    back = t >= 53.0
    assert (valid["shoulder_elevation"][back][:10] == Reason.OK).all()
    elbow = valid["elbow_flexion"][back]
    assert elbow[0] == Reason.NOT_CONVERGED  # the gap: the lock is checked again, not assumed
    assert (elbow[-100:] == Reason.OK).all()  # and found again
    # the export, through the offline path, flags the same rows lost, and only those
    csv = export_session(path, "csv", log=lambda _: None)
    et, flags = read_angles_csv(csv)[0], read_angles_validity(csv)
    for name in ("elbow_flexion", "shoulder_elevation"):
        np.testing.assert_array_equal(flags[name] == Reason.SENSOR_LOST, (et > last + 0.5) & (et < 53.0))


def test_after_the_forearm_was_lost_its_first_row_is_not_converged_until_the_tracker_checks(tmp_path):
    """The forearm's board stops at 50 s for 3 s: no angle rows while it is silent (one per forearm sample),
    and its first sample back is a gap for the constraint: that row is searching again, not "as before"."""
    from agof_viz.recordings.reader import load_session
    from agof_viz.validity import Reason

    p, path = _silenced_pipeline(tmp_path, 70.0, _Silenced(1, 50.0, 53.0), lambda: 0.0, record=True)
    try:
        assert wait_until(lambda: p.snapshot(history=False).stats.state == "finished", 90.0)
        assert wait_until(lambda: p.snapshot(history=False).t > 69.9, 10.0)
        p.stop_recording()
        assert wait_until(lambda: not p.recording_info().active, 10.0)  # type: ignore[union-attr]
    finally:
        p.close()
    angles = load_session(path).angles  # type: ignore[arg-type]
    t, elbow = angles.t, angles.validity["elbow_flexion"]
    assert not ((t > 50.0) & (t < 53.0)).any()
    back = np.flatnonzero(t >= 53.0)
    assert (elbow[(t > 45.0) & (t < 50.0)] == Reason.OK).mean() > 0.8  # mostly converged before (89 %)
    # the gap dropped the lock (what the joint did unseen is unknown): searched again, then confirmed again
    assert elbow[back[0]] == Reason.SEARCHING and (elbow[back[-100:]] == Reason.OK).all()
    assert (angles.validity["shoulder_elevation"][back[:10]] != Reason.SENSOR_LOST).all()


def test_a_setups_own_calibration_wins_over_the_folders_and_says_so(tmp_path):
    """Precedence of the sensor calibrations (agof_viz.pipeline.calibrations): a calibration in a sensor's
    mapping is applied, the folder's file of that sensor's name is not, and the messages say which."""
    from agof_viz.calibration import SensorCalibration
    from agof_viz.sources.remap import SensorMapping

    cal_dir = tmp_path / "cal"
    SensorCalibration.identity("upper_arm", 0).with_gyr_bias([0.5, 0.0, 0.0]).save(cal_dir)
    own = SensorCalibration.identity("upper_arm", 0).with_gyr_bias([-0.5, 0.0, 0.0])
    p = Pipeline(_flat(1, 3), recordings=tmp_path / "rec", calibrations=cal_dir,
                 mappings={0: SensorMapping(calibration=own)}).start()
    try:
        assert wait_until(lambda: p.snapshot(history=False).processed >= 600, 30.0)
        messages = p.snapshot(history=False).messages
    finally:
        p.close()
    assert any(m.startswith("the setup's own calibration of upper_arm is applied, not the one in")
               for m in messages), messages


def test_the_parameter_store_has_a_live_and_a_timeline_slot():
    """The sliders change the recording's own parameters while it is on the timeline; the live ones come
    back with the next source, untouched."""
    from agof_viz.pipeline.params import ParamSet, ParamStore

    store = ParamStore(AgofParams.recommended())
    store.set(AgofParams.recommended(beta=0.2), 1)
    live = store.current
    store.open_timeline({0: AgofParams.paper(), 1: AgofParams.paper()})
    assert store.current == ParamSet(AgofParams.paper())  # all alike: shared
    store.set(AgofParams.paper(beta=0.3), None)
    assert store.current.of(0) == store.current.of(1) == AgofParams.paper(beta=0.3)
    store.close_timeline()
    assert store.current is live and live.of(1).beta == 0.2 and live.of(0) == AgofParams.recommended()
    mixed = ParamSet.of_sensors({0: AgofParams.paper(), 1: AgofParams()}, AgofParams.recommended())
    assert mixed.base == AgofParams.recommended() and mixed.of(0) == AgofParams.paper()
