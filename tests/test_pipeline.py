"""The live pipeline: requests between samples, snapshots, auto-calibration, recording and its failures."""

from __future__ import annotations

import errno
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import wait_until

from agof_viz.filters.agof import AgofParams
from agof_viz.pipeline import Pipeline, recording_path
from agof_viz.sources import read_recording
from agof_viz.sources.files import CsvRecordingWriter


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
    time.sleep(1.5)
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
        assert wait_until(lambda: "saved" in p.snapshot().sensor_calibration_state, 8.0), \
            p.snapshot().sensor_calibration_state
        assert p.snapshot().calibrations == ("upper_arm",)
        saved = load_calibrations(tmp_path / "cal")["upper_arm"]
        assert np.allclose(saved.gyr_bias, true_bias, atol=0.002)
        p.start_sensor_calibration("magnetometer", 1)
        time.sleep(2.0)
        p.finish_sensor_calibration()  # a few arm movements never cover the sphere: refused, with why
        assert wait_until(lambda: "refused" in p.snapshot().sensor_calibration_state, 5.0)
        assert "coverage" in p.snapshot().sensor_calibration_state or "points" in \
            p.snapshot().sensor_calibration_state
        with pytest.raises(ValueError):
            p.start_sensor_calibration("accelerometer", 0)
    finally:
        p.close()
