"""The timeline player: the whole recording through the batch kernel, the limb at every instant, seeking,
playing, and re-filtering when the parameters change."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import broad_dir

from agof_viz import quaternion as qt
from agof_viz.filters.agof import AgofParams, agof_batch
from agof_viz.recordings.player import SessionPlayer
from agof_viz.recordings.raw import CsvRecordingWriter, Recording
from agof_viz.sources.simulator import SimConfig, Simulator

BROAD = broad_dir()  # $AGOF_BROAD, else ../shared/data/broad


@pytest.fixture(scope="module")
def sim():
    simulator = Simulator(SimConfig(rate=100.0, seed=4))
    return simulator, simulator.generate(40.0)


@pytest.fixture(scope="module")
def player(sim):
    _, rec = sim
    return SessionPlayer(Recording(list(rec.samples()), "sim"))


def test_estimates_are_the_batch_kernel_over_each_sensor(sim, player):
    _, rec = sim
    for sid in (0, 1):
        direct = agof_batch(rec.t, rec.gyr[sid], rec.acc[sid], rec.mag[sid], AgofParams())
        assert np.array_equal(player.tracks[sid].quat, direct.quat)
        assert player.rmse[sid] < 2.0  # the simulator's truth
    assert set(player.paper_rmse) == {0, 1}


def test_joint_angles_on_the_timeline_follow_the_simulated_arm(sim, player):
    simulator, rec = sim
    assert player.pose is not None and player.pose_t.size == rec.t.size
    truth, _, _ = simulator.kinematics(rec.t)
    moving = rec.t > 5.0
    for name in ("elbow_flexion", "shoulder_elevation"):
        err = player.pose.angles[name][moving] - truth[name][moving]
        assert np.sqrt(np.mean(err**2)) < 3.0, name


def test_seek_play_and_speed(player):
    player.seek(12.5)
    assert player.position == 12.5 and not player.playing
    i = player.limb_index()
    assert i is not None and player.pose_t[i] <= player.t < player.pose_t[i] + 0.02
    player.set_speed(2.0)
    player.play()
    player.advance(1.0)
    assert player.position == pytest.approx(14.5)
    player.advance(1e3)  # past the end: stops there
    assert player.position == player.duration and not player.playing
    player.play()  # playing again from the end starts over
    assert player.position == 0.0
    player.play(False)
    with pytest.raises(ValueError):
        player.set_speed(0.0)
    player.seek(-3.0)
    assert player.position == 0.0


def test_refilter_changes_every_estimate_and_the_score(sim):
    _, rec = sim
    p = SessionPlayer(Recording(list(rec.samples()), "sim"))
    before = p.tracks[1].quat.copy()
    seconds = p.refilter(AgofParams.paper(), sensor=1)
    assert seconds > 0.0
    assert not np.array_equal(before, p.tracks[1].quat)
    assert p.params[1] == AgofParams.paper() and p.params[0] == AgofParams()
    assert p.rmse[1] == pytest.approx(p.paper_rmse[1])


def test_a_recording_file_opens_with_its_sensor_names(tmp_path, sim):
    _, rec = sim
    path = tmp_path / "session.csv"
    with CsvRecordingWriter(path) as w:
        for s in list(rec.samples())[:2000]:
            w.write(s)
    p = SessionPlayer(path)
    assert set(p.tracks) == {0, 1} and p.duration == pytest.approx(9.99, abs=0.02)
    q = p.tracks[0].quat
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    assert qt.angle_between(q[-1], p.tracks[0].truth[-1]) < np.radians(3.0)


@pytest.mark.broad  # skipped with the reason where the trials are absent (conftest)
def test_a_broad_trial_is_scored_on_its_movement_samples():
    import subprocess
    import sys

    p = SessionPlayer(BROAD / "02_undisturbed_slow_rotation_B.mat")
    track = p.tracks[0]
    assert track.scored is not None and 0 < track.scored.mean() < 1
    assert p.pose is None  # one sensor: no arm
    assert 0.3 < p.rmse[0] < 3.0 and p.paper_rmse[0] > p.rmse[0]
    # the movement flags come from the one BROAD reader: nothing at run time imports the benchmarks
    code = ("import sys; from agof_viz.recordings.player import SessionPlayer; "
            f"SessionPlayer({str(BROAD / '02_undisturbed_slow_rotation_B.mat')!r}); "
            "print(sorted(m for m in sys.modules if m.startswith('agof_viz.bench')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_a_recorded_session_replays_with_its_calibration_moment_and_arm(tmp_path, sim):
    from agof_viz.recordings.command import main as record_main
    from agof_viz.recordings.reader import load_session

    simulator, rec = sim
    raw = tmp_path / "raw.csv"
    with CsvRecordingWriter(raw) as w:
        for s in rec.samples():
            w.write(s)
    assert record_main(["--source", str(raw), "--seconds", "30", "--height", "1.6", "--calibration",
                        str(tmp_path / "cal"), str(tmp_path / "session")]) == 0
    session = load_session(tmp_path / "session")
    p = SessionPlayer(tmp_path / "session.csv")
    assert p.offline.trial.calibrated_at == session.angles.t[0]
    assert p.offline.npose.how == "recorded"  # the recorded estimates with the recorded calibration
    for sid in (0, 1):
        assert np.array_equal(p.tracks[sid].quat, session.estimates[sid].quat)
    assert p.limb.upper_arm_length == pytest.approx(session.limb.upper_arm_length)
    assert p.limb.upper_arm_length != pytest.approx(SessionPlayer(raw).limb.upper_arm_length)
    truth, _, _ = simulator.kinematics(p.pose_t)
    moving = (p.pose_t > 5.0) & (p.pose_t < 30.0)
    err = p.pose.angles["elbow_flexion"][moving] - truth["elbow_flexion"][moving]
    assert np.sqrt(np.mean(err**2)) < 3.0


def test_the_elbow_constraint_can_be_turned_off_and_on_over_the_recording(player):
    """The arm rests on the constraint's forearm (the default, as live), or on the forearm's own filter."""
    assert player.joint == "2d" and player.offline.joint is not None
    with_joint = player.pose.forearm.copy()
    try:
        player.set_joint(None)
        assert player.offline.joint is None
        own = player.pose.forearm
        assert not np.allclose(own, with_joint)  # the constraint's turn is gone from the forearm
    finally:
        player.set_joint("2d")
    assert np.allclose(player.pose.forearm, with_joint)


def test_a_6d_recording_without_a_calibration_is_derived_through_the_joint_offline():
    """A raw 6D recording (no sidecar): the offline N-pose is derived again as live does, with the
    constraint's heading where it knew the N-pose best, the facing and segment axes from the elbow's
    fitted axes; the elbow angles follow the simulated arm from the first 10 s of movement on (measured:
    flexion 0.29°, pronation 0.95°)."""
    simulator = Simulator(seed=2, magnetometer=False)
    rec = simulator.generate(120.0)
    pl = SessionPlayer(Recording(list(rec.samples()), "sim6d"))
    assert pl.offline.npose is not None and pl.offline.npose.how == "first still window through the joint"
    truth, _, _ = simulator.kinematics(pl.pose_t)
    scored = pl.pose_t > 14.0
    for name in ("elbow_flexion", "elbow_pronation", "elbow_carrying"):
        err = pl.pose.angles[name][scored] - truth[name][scored]
        assert np.sqrt(np.mean(err**2)) < 2.0, name


def test_the_elbows_axes_show_a_carrying_angle_the_n_pose_cannot():
    """An elbow with a 10° carrying angle, held through the N-pose (which calls every angle 0): the static
    calibration reads it as 0; the fitted axes (the forearm's pronation axis) show it. 9D, offline."""
    import dataclasses

    from agof_viz.sources.simulator import Move, arm_script

    base = arm_script()
    script = dataclasses.replace(base, moves=(Move("elbow_carrying", 0.0, 0.5, 10.0), *base.moves,
                                              Move("elbow_carrying", 59.0, 59.9, 0.0)))
    simulator = Simulator(seed=2, script=script)
    rec = simulator.generate(60.0)
    pl = SessionPlayer(Recording(list(rec.samples()), "carrying"))
    truth, _, _ = simulator.kinematics(pl.pose_t)
    late = pl.pose_t > 40.0

    def carrying_rmse() -> float:
        err = pl.pose.angles["elbow_carrying"][late] - truth["elbow_carrying"][late]
        return float(np.sqrt(np.mean(err**2)))

    assert pl.limb.calibration.method == "static+axes"
    assert carrying_rmse() < 1.0
    # pronation rests on the joint's heading (the norths only steady it: 6D gives 2.0° here)
    for name, bound in (("elbow_flexion", 1.5), ("elbow_pronation", 2.0)):
        err = pl.pose.angles[name][late] - truth[name][late]
        assert np.sqrt(np.mean(err**2)) < bound, name
    pl.set_joint(None)  # each sensor alone: the static pose stands
    assert pl.limb.calibration.method == "static" and carrying_rmse() > 8.0
