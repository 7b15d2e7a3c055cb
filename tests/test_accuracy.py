"""The BROAD accuracy benchmark: the metric exactly as BROAD defines it, and the command end to end."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import broad_dir, dfjimu_dir

from agof_viz import quaternion as qt
from agof_viz.bench.broad import broad_errors, load_trial
from agof_viz.filters import peers

BROAD = broad_dir()  # $AGOF_BROAD, else ../shared/data/broad


def test_metric_splits_heading_and_inclination():
    rng = np.random.default_rng(0)
    ref = qt.normalize(rng.normal(size=(500, 4)))
    moving = np.ones(500, bool)
    heading_err = qt.multiply(qt.from_rotvec([0.0, 0.0, math.radians(10.0)]), ref)  # earth-frame yaw
    e = broad_errors(heading_err, ref, moving)
    assert e["total"] == pytest.approx(10.0) and e["heading"] == pytest.approx(10.0)
    assert e["inclination"] == pytest.approx(0.0, abs=1e-5)
    tilt_err = qt.multiply(qt.from_rotvec([math.radians(5.0), 0.0, 0.0]), ref)
    e = broad_errors(tilt_err, ref, moving)
    assert e["inclination"] == pytest.approx(5.0) and e["heading"] == pytest.approx(0.0, abs=1e-5)
    # only movement samples with a reference count
    ref2 = ref.copy()
    ref2[:100] = np.nan
    mask = moving.copy()
    mask[400:] = False
    wild = heading_err.copy()
    wild[:100] = [0.0, 1.0, 0.0, 0.0]
    wild[400:] = [0.0, 1.0, 0.0, 0.0]
    assert broad_errors(wild, ref2, mask)["total"] == pytest.approx(10.0)


def test_peers_report_in_enu_on_a_still_sensor():
    """Every available peer, fed a still level sensor facing east, says so (frames rotated right)."""
    n = 2000
    t = np.arange(n) / 100.0
    gyr = np.zeros((n, 3))
    acc = np.tile([0.0, 0.0, 9.81], (n, 1))
    mag = np.tile([0.0, 20.0, -40.0], (n, 1))
    for name in peers.RUNNERS:
        if not peers.available(name):
            continue
        q = peers.RUNNERS[name][1](t, gyr, acc, mag)
        assert math.degrees(float(qt.angle_between(q[-1], [1.0, 0, 0, 0]))) < 2.0, name


@pytest.mark.broad  # skipped with the reason where the trials are absent (conftest)
def test_accuracy_command_on_one_trial(tmp_path):
    out = tmp_path / "acc.json"
    proc = subprocess.run([sys.executable, "-m", "agof_viz.bench", "accuracy", "--broad", str(BROAD),
                           "--trials", "02_undisturbed", "--filters", "agof,agof-paper,vqf",
                           "--json", str(out), "--sections", "broad"],
                          capture_output=True, text=True, check=True, timeout=300)
    data = json.loads(out.read_text())
    assert set(data) == {"agof", "agof-paper", "vqf"}
    trial = data["agof"]["02_undisturbed_slow_rotation_B"]
    assert set(trial) == {"total", "heading", "inclination"}
    assert 0.0 < trial["total"] < 10.0  # a slow, undisturbed trial
    assert "all_trials" in proc.stdout and "µs per sample" in proc.stdout


@pytest.mark.broad  # skipped with the reason where the trials are absent (conftest)
def test_recommended_mode_beats_vqf_on_the_shipped_trials():
    """Issue 6's target on the twelve trials we have: mean total RMSE ≤ vqf's in the same run, and no
    trial worse than 2× vqf's."""
    from agof_viz.filters.agof import AgofParams, agof_batch

    ours, theirs = {}, {}
    for path in sorted(BROAD.glob("*.mat")):
        a, movement = load_trial(path)
        q = agof_batch(a.t, a.gyr, a.acc, a.mag, AgofParams()).quat
        ours[path.stem] = broad_errors(q, a.truth, movement)["total"]
        qv = peers.RUNNERS["vqf"][1](a.t, a.gyr, a.acc, a.mag)
        theirs[path.stem] = broad_errors(qv, a.truth, movement)["total"]
    assert len(ours) == 12
    assert np.mean(list(ours.values())) <= np.mean(list(theirs.values())), (ours, theirs)
    assert all(ours[k] <= 2.0 * theirs[k] for k in ours), {k: ours[k] / theirs[k] for k in ours}


@pytest.mark.broad  # reads ../shared (skipped with the reason where it is absent)
def test_recommended_mode_beats_vqf_6d_on_the_dfjimu_recordings():
    """Issue 13's target: each sensor alone, 6D, heading aligned at 5 s, the relative orientation's mean
    RMSE over the five shared dfjimu files ≤ vqf 6D's in the same run."""
    from agof_viz.bench.dfjimu import joint_files, relative_rmse
    from agof_viz.filters.agof import agof_batch
    from agof_viz.recordings.raw import read_joint_trial

    files = joint_files(dfjimu_dir())
    if not files:
        pytest.skip(f"dfjimu recordings not present at {dfjimu_dir()} (set AGOF_DFJIMU)")
    ours, theirs = [], []
    for path in files:
        trial = read_joint_trial(path)
        q1, q2 = (agof_batch(s.t, s.gyr, s.acc, None).quat for s in trial.sensors)
        ours.append(relative_rmse(trial, q1, q2))
        v1, v2 = (peers.run_vqf(s.t, s.gyr, s.acc, s.mag) for s in trial.sensors)
        theirs.append(relative_rmse(trial, v1, v2))
    assert len(ours) == 5 and np.all(np.isfinite(ours))
    assert np.mean(ours) <= np.mean(theirs), (ours, theirs)


@pytest.mark.broad  # reads ../shared (skipped with the reason where it is absent)
def test_accuracy_command_scores_dfjimu_and_saturation_beside_broad():
    proc = subprocess.run([sys.executable, "-m", "agof_viz.bench", "accuracy", "--broad", str(BROAD),
                           "--trials", "24_disturbed", "--filters", "agof,vqf",
                           "--dfjimu", str(dfjimu_dir())],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "dfjimu" in proc.stdout and "data_2D_07" in proc.stdout
    assert "Saturation, synthetic flick" in proc.stdout and "agof (range given)" in proc.stdout
    assert "BROAD trials clipped to ±500 °/s" in proc.stdout  # trial 24 exceeds it (9.1 rad/s)


def _trial(path: Path, seconds: float, still: float) -> None:
    """A BROAD-format trial of a sensor at rest, level, facing east, "moving" only after ``still`` s."""
    from scipy.io import savemat

    n = int(seconds * 50.0)
    t = np.arange(n) / 50.0
    savemat(path, {"imu_gyr": np.zeros((n, 3)), "imu_acc": np.tile([0.0, 0.0, 9.81], (n, 1)),
                   "imu_mag": np.tile([0.0, 20.0, -40.0], (n, 1)),
                   "opt_quat": np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
                   "movement": (t >= still).astype(np.uint8)[:, None], "sampling_rate": np.array([[50.0]])})


def test_a_cut_before_the_movement_says_why_it_scores_nan(tmp_path):
    """``--max-seconds`` shorter than a trial's still start leaves no scored sample: the bench says so per
    trial instead of printing a bare nan."""
    _trial(tmp_path / "late.mat", 40.0, still=33.0)
    _trial(tmp_path / "early.mat", 40.0, still=5.0)
    out = tmp_path / "r.json"
    proc = subprocess.run([sys.executable, "-m", "agof_viz.bench", "accuracy", "--broad", str(tmp_path),
                           "--filters", "agof", "--max-seconds", "30", "--json", str(out),
                           "--sections", "broad"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())["agof"]
    assert math.isnan(data["late"]["total"]) and data["early"]["total"] < 2.0
    assert "nan for every filter on late: no movement samples in the first 30 s" in proc.stdout
    assert "on early" not in proc.stdout
