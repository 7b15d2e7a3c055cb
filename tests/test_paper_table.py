"""The paper-table bench: its tests are what they claim, the peers' frames are right, the command runs."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agof_viz import quaternion as qt
from agof_viz.bench import paper_table as pt
from agof_viz.bench.__main__ import main as bench_main
from agof_viz.synthetic import body_rate, earth_field, rmse_deg

ROOT = Path(__file__).resolve().parents[1]
PEERS = [n for n in ("ekf", "madgwick", "fqa", "vqf") if pt.available(n)]
DURATION = 30.0  # the shortest the bench accepts


@pytest.fixture(scope="module")
def bench(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, str]:
    """One short run of the command with every filter: its JSON and what it printed."""
    out = tmp_path_factory.mktemp("paper") / "table.json"
    proc = subprocess.run([sys.executable, "-m", "agof_viz.bench", "paper-table", "--duration", str(DURATION),
                           "--seed", "3", "--json", str(out)],
                          capture_output=True, text=True, check=True, timeout=120, cwd=ROOT)
    return json.loads(out.read_text()), proc.stdout


def test_test_one_is_still_and_only_the_magnet_differs():
    clean = pt.still_test(0, DURATION, magnet=False)
    md = pt.still_test(0, DURATION, magnet=True)
    assert np.all(clean.quat == clean.quat[0]) and np.all(md.quat == clean.quat)
    # still: the gyro reads its bias plus white noise only, the accelerometer g only
    assert np.allclose(clean.gyr.mean(axis=0), pt.GYR_BIAS, atol=4 * 0.005 / math.sqrt(len(clean.t)))
    assert abs(np.linalg.norm(clean.acc.mean(axis=0)) - 9.81) < 0.01
    # the same noise in both: the difference is exactly the magnet's field seen by the sensor
    assert np.allclose(md.mag - clean.mag, qt.rotate_inverse(md.quat, md.disturbance), atol=1e-9)
    assert np.array_equal(md.gyr, clean.gyr) and np.array_equal(md.acc, clean.acc)
    # the magnet changes ‖m‖ by a measurable amount during the sways and not at all between them
    assert md.windows and md.score_from == md.windows[0][0]
    inside = np.zeros(md.t.shape, bool)
    for a, b in md.windows:
        inside |= (md.t >= a + 2.0) & (md.t < b - 2.0)
    added = np.linalg.norm(md.disturbance, axis=1)
    assert np.median(added[inside]) > 5.0 and 10.0 < added.max() < 60.0  # a few to tens of µT
    change = np.abs(np.linalg.norm(md.mag, axis=1) - np.linalg.norm(earth_field()))
    # much of the added field is across the earth's, so ‖m‖ moves less, but beyond AGOF's ε_m = 2 µT
    assert np.median(change[inside]) > 2.0 and change.max() > 8.0
    assert np.max(np.linalg.norm(md.disturbance[md.t < md.windows[0][0]], axis=1)) < 0.1
    assert np.median(change[md.t < md.windows[0][0]]) < 1.0  # noise only


@pytest.mark.parametrize("axis", pt.ANGLES)
def test_test_two_moves_one_euler_angle_about_one_axis(axis):
    rec = pt.slow_test(0, DURATION, axis)
    euler = np.degrees(qt.to_euler_zyx(rec.quat)[:, ::-1])  # roll, pitch, yaw
    k = pt.ANGLES.index(axis)
    assert np.ptp(euler[:, k]) == pytest.approx(2 * pt.AMPLITUDE_DEG[axis], rel=0.02)
    others = np.delete(euler, k, axis=1)
    assert np.ptp(others, axis=0).max() < 1e-6
    rate = body_rate(rec.t, rec.quat)
    speed = np.linalg.norm(rate, axis=1)
    moving = speed > 1e-3
    assert rec.t[moving].min() >= pt.LEAD and math.degrees(speed.max()) < 40.0  # still lead-in, slow
    direction = rate[moving] / speed[moving, None]
    assert np.abs(np.cross(direction, direction[0])).max() < 1e-6  # one fixed axis throughout


def test_test_three_is_sudden_and_returns_to_the_start():
    rec = pt.fast_test(0, DURATION)
    assert rec.windows
    speed = np.degrees(np.linalg.norm(body_rate(rec.t, rec.quat), axis=1))
    assert speed.max() > 200.0 and speed[rec.t < pt.LEAD].max() < 1e-6
    lin = qt.rotate(rec.quat, rec.acc) - [0.0, 0.0, 9.81]  # earth-frame linear acceleration plus noise
    assert np.linalg.norm(lin, axis=1).max() > 8.0
    after = rec.t >= rec.windows[-1][1]
    assert float(qt.angle_between(rec.quat[after], rec.quat[0]).max()) < 1e-9


def _still(q_true: np.ndarray, n: int = 800) -> tuple[np.ndarray, ...]:
    t = np.arange(n) / pt.RATE
    acc = np.tile(qt.rotate_inverse(q_true, [0.0, 0.0, 9.81]), (n, 1))
    mag = np.tile(qt.rotate_inverse(q_true, earth_field()), (n, 1))
    return t, np.zeros((n, 3)), acc, mag


@pytest.mark.parametrize("name", PEERS)
def test_peers_report_a_still_known_pose_in_enu(name):
    """Tilted and turned away from every axis, so a wrong frame or a conversion on the wrong side shows."""
    q_true = qt.from_euler_zyx(math.radians(130.0), math.radians(-15.0), math.radians(20.0))
    t, gyr, acc, mag = _still(q_true)
    q = pt.FILTERS[name].run(t, gyr, acc, mag)
    assert math.degrees(float(qt.angle_between(q[-1], q_true))) < 0.5
    if name != "vqf":  # ahrs's own output is in another frame: the rotation above is needed
        import ahrs.filters

        raw = {"ekf": lambda: ahrs.filters.EKF(gyr=gyr, acc=acc, mag=mag, frequency=pt.RATE,
                                               magnetic_ref=60.0).Q,
               "madgwick": lambda: ahrs.filters.Madgwick(gyr=gyr, acc=acc, mag=mag, frequency=pt.RATE).Q,
               "fqa": lambda: ahrs.filters.FQA(acc=acc, mag=mag).Q}[name]()
        assert math.degrees(float(qt.angle_between(np.asarray(raw)[-1], q_true))) > 10.0


@pytest.mark.parametrize("name", PEERS)
def test_peers_track_a_turning_sensor(name):
    """A still pose cannot tell a sign error of the gyro model: ahrs's EKF 'ENU' mode passes it and is
    over 100° off once the sensor turns. Every peer must follow the slow yaw test closely."""
    rec = pt.slow_test(0, 20.0, "yaw")  # one cycle
    q = pt.FILTERS[name].run(rec.t, rec.gyr, rec.acc, rec.mag)
    assert rmse_deg(q, rec.quat, rec.t >= 5.0) < 3.0


@pytest.mark.parametrize("name", [n for n in PEERS if n != "vqf"])
def test_ahrs_takes_the_field_in_any_unit(name):
    """ahrs documents nT but normalises the magnetometer, so µT (ours) and nT give the same answer."""
    rec = pt.still_test(0, DURATION, magnet=True)
    w = slice(int(14 * pt.RATE), int(24 * pt.RATE))  # with the magnet's first approach
    run = pt.FILTERS[name].run
    q_ut = run(rec.t[w], rec.gyr[w], rec.acc[w], rec.mag[w])
    q_nt = run(rec.t[w], rec.gyr[w], rec.acc[w], rec.mag[w] * 1000.0)
    assert float(qt.angle_between(q_ut, q_nt).max()) < 1e-6


def test_euler_errors_are_per_angle_and_wrapped():
    truth = qt.from_euler_zyx(np.radians([179.0, 0.0]), np.radians([10.0, 0.0]), np.radians([5.0, 0.0]))
    est = qt.from_euler_zyx(np.radians([-179.0, 0.0]), np.radians([10.0, 3.0]), np.radians([5.0, -4.0]))
    err = pt.euler_errors(est, truth)
    assert err[0] == pytest.approx([0.0, 0.0, 2.0], abs=1e-9)  # 358° apart the long way round
    assert err[1] == pytest.approx([-4.0, 3.0, 0.0], abs=1e-9)


def _payload(scale: float) -> dict:
    """A payload whose figures are the paper's times ``scale`` (one filter per paper column)."""
    names = {"agof": "AGOF", "ekf": "KF", "madgwick": "GDA", "fqa": "FQA"}
    tests = {row: {"paper_row": row,
                   "filters": {n: {a: scale * v for a, v in zip(pt.ANGLES, pt.PAPER[row][c], strict=True)}
                               for n, c in names.items()}}
             for row in pt.PAPER}
    return {"columns": names, "tests": tests}


def test_verdicts_follow_the_numbers():
    same = pt.verdicts(_payload(1.0))
    assert set(same) == {"agof", "ekf", "madgwick", "fqa"}
    assert all("agrees with the paper on static without MD" in s and "lower" not in s and "higher" not in s
               for s in same.values())
    assert "on 3 of 3 rows" in same["agof"]
    worse = pt.verdicts(_payload(3.0))
    assert all("is higher than the paper on static without MD" in s for s in worse.values())
    assert "lower than the paper" in pt.verdicts(_payload(0.1))["ekf"]


def test_bench_runs_and_writes_its_fields(bench):
    data, stdout = bench
    names = [n for n in pt.DEFAULT_FILTERS if pt.available(n)]
    assert set(data["tests"]) == {"I", "I_md", "II_roll", "II_pitch", "II_yaw", "III", "dynamic"}
    assert data["seed"] == 3 and data["rate_hz"] == pt.RATE and data["duration_s"] == DURATION
    assert set(data["settle_s"]) == set(names) and set(data["verdicts"]) == set(names)
    assert sorted(data["skipped"]) == sorted(set(pt.DEFAULT_FILTERS) - set(names))
    for entry in data["tests"].values():
        assert set(entry["filters"]) == set(names)
        for cells in entry["filters"].values():
            assert set(cells) == set(pt.ANGLES) and all(math.isfinite(v) and v >= 0 for v in cells.values())
    assert data["paper"]["static_md"]["FQA"]["yaw"] == pytest.approx(20.8124)
    assert data["tests"]["I_md"]["magnet_peak_ut"] > 10.0
    for label in ("I   still, no magnet", "paper: static with MD", "II+III pooled", "paper: dynamic"):
        assert label in stdout
    for sentence in data["verdicts"].values():
        assert sentence in stdout


def test_agof_recommended_stays_below_two_degrees(bench):
    """The paper's claim for AGOF ("less than 2°"); measured ≤ 0.8° on seeds 0–5 at 30 and 60 s."""
    data, _ = bench
    worst = max(v for entry in data["tests"].values() for v in entry["filters"]["agof"].values())
    assert worst < 2.0


def test_unknown_filters_and_short_tests_are_refused(capsys):
    for extra in (["--filters", "agof,kalman"], ["--duration", "10"]):
        assert bench_main(["paper-table", *extra]) == 2
        assert capsys.readouterr().out


def test_missing_packages_are_reported_as_skipped(monkeypatch, capsys):
    monkeypatch.setattr(pt, "available", lambda name: name != "vqf")
    payload = pt.evaluate(0, DURATION, ["agof", "vqf"])
    assert payload["skipped"] == ["vqf"] and set(payload["settle_s"]) == {"agof"}
    pt.print_table(payload)
    assert "vqf: skipped" in capsys.readouterr().out
