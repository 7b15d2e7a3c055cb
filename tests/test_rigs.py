"""The random rigs' physics (agof_viz.rigs) and the rigs bench's judgement (agof_viz.bench.rigs)."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from agof_viz import quaternion as qt
from agof_viz.bench import rigs as bench
from agof_viz.joints import CONVERGED, TRACKING, PairResult
from agof_viz.rigs import ideal, random_rig, simulate


def _short(seed: int, joint: str, **changes: object):
    return dataclasses.replace(random_rig(seed, joint), duration=30.0, **changes)


def _centre(t, gyr, acc, lever):
    """The joint centre's specific force from a sensor's readings and its lever arm (sensor frame)."""
    dw = np.gradient(gyr, t, axis=0)
    return acc + np.cross(gyr, np.cross(gyr, lever)) + np.cross(dw, lever)


def _moving_rig(joint: str):
    """The first rig of this joint type whose joint centre accelerates in the first 30 s."""
    for seed in range(40):
        rig = ideal(_short(seed, joint, rate=200.0))
        rec = simulate(rig)
        j1 = qt.rotate(rec.q1, _centre(rec.t, rec.gyr1, rec.acc1, rec.lever1))
        if np.sqrt(np.mean(np.sum((j1 - [0.0, 0.0, 9.81]) ** 2, axis=1))) > 0.2:
            return rig, rec, j1
    raise AssertionError("no rig moves its joint centre")


@pytest.mark.parametrize("joint", ["1d", "2d", "3d"])
def test_both_sensors_feel_the_same_joint_centre_acceleration(joint):
    rig, rec, j1 = _moving_rig(joint)
    j2 = qt.rotate(rec.q2, _centre(rec.t, rec.gyr2, rec.acc2, rec.lever2))
    signal = np.sqrt(np.mean(np.sum((j1 - [0.0, 0.0, 9.81]) ** 2, axis=1)))
    diff = np.sqrt(np.mean(np.sum((j1 - j2) ** 2, axis=1)))
    assert diff < 0.03 * signal, (rig.describe(), diff, signal)
    # without the lever arms the two sensors' accelerations do not agree: the check can fail
    raw = np.sqrt(np.mean(np.sum((qt.rotate(rec.q1, rec.acc1) - qt.rotate(rec.q2, rec.acc2)) ** 2, axis=1)))
    assert raw > 10 * diff


@pytest.mark.parametrize("joint", ["1d", "2d", "3d"])
def test_gyro_is_the_true_body_rate(joint):
    rec = simulate(ideal(_short(3, joint, rate=200.0)))
    most = max(np.abs(rec.gyr1).max(), np.abs(rec.gyr2).max())
    assert most > 0.5
    for q, gyr in ((rec.q1, rec.gyr1), (rec.q2, rec.gyr2)):
        central = qt.to_rotvec(qt.multiply(qt.conjugate(q[:-2]), q[2:])) * 200.0 / 2.0
        assert np.max(np.abs(central - gyr[1:-1])) < 0.01 * most


def test_accelerometer_at_rest_reads_gravity_times_its_scale():
    scales = []
    for seed in range(6):
        rig = _short(seed, "2d", acc_noise=0.0)
        rec = simulate(rig)
        rest = rec.t < rig.motion_onset - 0.05
        assert rest.sum() > 10
        for acc, scale in ((rec.acc1, rig.acc_scale[0]), (rec.acc2, rig.acc_scale[1])):
            assert np.allclose(np.linalg.norm(acc[rest], axis=1), 9.81 * scale, atol=1e-6)
            scales.append(scale)
    assert all(0.95 <= s <= 1.05 for s in scales) and np.ptp(scales) > 0.02


def test_magnetometers_are_in_fields_apart_by_the_drawn_angle():
    most = []
    for seed in range(8):
        rig = dataclasses.replace(_short(seed, "1d"), mag_noise=0.0, mag_misalign=((0.0,) * 3, (0.0,) * 3))
        rec = simulate(rig)
        b1 = qt.rotate(rec.q1, rec.mag1 / rig.mag_units[0])
        b2 = qt.rotate(rec.q2, rec.mag2 / rig.mag_units[1])
        cos = np.sum(b1 * b2, axis=1) / (np.linalg.norm(b1, axis=1) * np.linalg.norm(b2, axis=1))
        angle = np.arccos(np.clip(cos, -1.0, 1.0))
        assert np.allclose(angle, rec.field_angle, atol=1e-6)
        assert np.allclose(np.linalg.norm(b1, axis=1), 50.0) and np.allclose(np.linalg.norm(b2, axis=1), 50.0)
        assert 0.01 <= rig.mag_units[0] <= 1000.0
        most.append(float(rec.field_angle.max()))
    assert max(most) <= math.radians(30.0) + 1e-9 and max(most) > math.radians(10.0)


def test_each_seed_draws_and_simulates_one_rig():
    a, b = random_rig(5, "2d"), random_rig(5, "2d")
    assert a == b
    ra, rb = simulate(dataclasses.replace(a, duration=20.0)), simulate(dataclasses.replace(b, duration=20.0))
    for name in ("gyr1", "acc1", "mag1", "gyr2", "acc2", "mag2", "q1", "q2", "rel"):
        assert np.array_equal(getattr(ra, name), getattr(rb, name)), name
    assert random_rig(6, "2d") != a


def test_vertical_and_horizontal_hinges_stay_so_and_are_hinges():
    found = set()
    for seed in range(60):
        rig = random_rig(seed, "1d")
        if rig.hinge_class not in ("vertical", "horizontal") or rig.hinge_class in found:
            continue
        found.add(rig.hinge_class)
        rec = simulate(ideal(dataclasses.replace(rig, duration=40.0)))
        axis = qt.rotate(rec.q1, np.broadcast_to(rec.axis1, rec.q1.shape[:1] + (3,)))
        if rig.hinge_class == "vertical":
            assert np.allclose(np.abs(axis[:, 2]), 1.0, atol=1e-9)
        else:
            assert np.allclose(axis[:, 2], 0.0, atol=1e-9)
        # the same axis in sensor 2, and the relative rate lies along it
        assert np.allclose(qt.rotate(rec.rel, np.broadcast_to(rec.axis2, axis.shape)),
                           np.broadcast_to(rec.axis1, axis.shape), atol=1e-9)
        wrel = qt.rotate(rec.rel, rec.gyr2) - rec.gyr1
        off = wrel - np.outer(wrel @ rec.axis1, rec.axis1)
        assert np.abs(wrel).max() > 0.5 and np.abs(off).max() < 1e-6
    assert found == {"vertical", "horizontal"}


def test_an_elbows_axes_keep_their_drawn_angle():
    rig = random_rig(2, "2d")
    rec = simulate(ideal(dataclasses.replace(rig, duration=30.0)))
    n = rec.t.shape[0]
    flex = qt.rotate(rec.q1, np.broadcast_to(rec.axis1, (n, 3)))
    pron = qt.rotate(rec.q2, np.broadcast_to(rec.axis2, (n, 3)))
    assert np.allclose(np.arccos(np.sum(flex * pron, axis=1)), rig.elbow_angle, atol=1e-9)
    assert math.radians(70) <= rig.elbow_angle <= math.radians(110)


def test_sensor_2s_time_offset_is_a_lag():
    rig = ideal(_short(7, "2d"))
    tau = 0.015
    zero, late = simulate(rig), simulate(dataclasses.replace(rig, time_offset=tau))
    assert np.array_equal(zero.gyr1, late.gyr1) and np.array_equal(zero.acc1, late.acc1)
    shifted = np.stack([np.interp(zero.t + tau, zero.t, zero.gyr2[:, i]) for i in range(3)], axis=1)
    inner = slice(5, -5)
    assert np.abs(late.gyr2 - zero.gyr2)[inner].max() > 0.01  # it does move
    assert np.abs(late.gyr2 - shifted)[inner].max() < 0.2 * np.abs(late.gyr2 - zero.gyr2)[inner].max()
    assert np.allclose(late.q2, qt.multiply(late.q1, late.rel))


def test_rigs_draw_their_ranges():
    rigs = [random_rig(s, j) for s in range(30) for j in ("1d", "2d", "3d")]
    levers = np.array([np.linalg.norm(v) for r in rigs for v in (r.lever1, r.lever2)])
    assert levers.min() >= 0.02 and levers.max() <= 0.30
    assert {r.rate for r in rigs} == {50.0, 100.0, 125.0, 200.0}
    assert all(60.0 <= r.duration <= 120.0 and abs(r.time_offset) <= 0.02 for r in rigs)
    assert {r.style for r in rigs} == {"human", "robot"} and {r.first for r in rigs} == {"distal", "proximal"}
    assert {r.hinge_class for r in rigs} == {"vertical", "horizontal", "tilted", "turning"}
    assert all(np.linalg.norm(b) <= math.radians(1.0) + 1e-12 for r in rigs for b in r.gyr_bias)


def _result(quat1, quat2, sigma, converged) -> PairResult:
    n = quat1.shape[0]
    nan = np.full((n, 3), np.nan)
    return PairResult(quat1=quat1, quat2=quat2, heading_offset=np.zeros(n), heading_sigma=sigma,
                      converged=converged, status=np.where(converged, CONVERGED, TRACKING).astype(np.int8),
                      lever1=nan, lever2=nan, axis1=nan, axis2=nan)


def test_the_judge_counts_errors_flags_and_coverage():
    rig = _short(1, "1d")
    rec = simulate(rig)
    n = rec.t.shape[0]
    sigma = np.full(n, math.radians(2.0))
    flag = rec.t >= rig.motion_onset + 2.0
    perfect = bench.judge(rig, rec, _result(rec.q1, rec.q2, sigma, flag))
    assert perfect["rmse_converged"] < 1e-5 and perfect["over5"] == 0
    assert perfect["covered"] == perfect["flagged"] == int(flag.sum())
    assert perfect["t_converged"] == pytest.approx(rec.t[flag][0])
    # sensor 2 turned 8° about the vertical: 8° off, outside 3σ = 6°, the heading error is the 8°
    turned = qt.multiply(qt.from_rotvec([0.0, 0.0, math.radians(8.0)]), rec.q2)
    off = bench.judge(rig, rec, _result(rec.q1, turned, sigma, flag))
    assert off["rmse_converged"] == pytest.approx(8.0, abs=1e-6)
    assert off["over5"] == off["flagged"] and off["over10"] == 0
    assert off["covered"] == 0 and off["covered_heading"] == 0
    assert not off["converged_in_time"]


@pytest.mark.slow
def test_the_bench_runs_and_writes_finite_figures(tmp_path):
    out = tmp_path / "rigs.json"
    proc = subprocess.run(
        [sys.executable, "-m", "agof_viz.bench", "rigs", "--n", "2", "--joint", "1d", "--mag", "--duration",
         "20", "--workers", "1", "--json", str(out)], capture_output=True, text=True, check=True, timeout=600)
    assert "1d joint, 6D: 2 rigs" in proc.stdout and "1d joint, 9D" in proc.stdout
    assert "targets:" in proc.stdout and "command: python -m agof_viz.bench rigs" in proc.stdout
    data = json.loads(out.read_text())
    rows = data["joints"]["1d"]["rigs"]
    assert [r["seed"] for r in rows] == [0, 1]
    for r in rows:
        for mode in ("6d", "9d"):
            for key in ("rmse_tail", "max_flagged_error", "flagged", "over5", "covered"):
                assert math.isfinite(r[mode][key]), (mode, key)
        assert math.isfinite(r["mag_ratio"])
    assert set(data["joints"]["1d"]["9d"]["targets"]) >= {"no flagged sample > 10°"}
    one = subprocess.run([sys.executable, "-m", "agof_viz.bench", "rigs", "--only", "0", "--joint", "1d",
                          "--duration", "20"], capture_output=True, text=True, check=True, timeout=600)
    assert "rig 0 (1d)" in one.stdout and one.stdout.count("\n") > 10


def test_a_hinge_on_a_still_or_only_yawing_base_tells_no_heading():
    """Sensor 1 sees only gravity, sensor 2 turns about an axis any heading fits: never informative. A base
    that turns only about the vertical tells nothing either, whatever its joint centre's acceleration: the
    rig turned about the vertical through the pivot reads the same. A base that tilts does."""
    still = yawing = tilting = None
    for seed in range(80):
        rig = random_rig(seed, "1d")
        m = dict(rig.motion)
        yaws = np.ptp(m["yaw"][1]) > 0.1
        tilts = "tilt_x" in m and max(np.ptp(m["tilt_x"][1]), np.ptp(m["tilt_y"][1])) > 0.1
        if rig.hinge_class == "horizontal" and not yaws and still is None:
            still = rig
        elif rig.hinge_class in ("horizontal", "vertical") and yaws and yawing is None:
            yawing = rig
        elif rig.hinge_class == "tilted" and tilts and tilting is None:
            tilting = rig
    assert still is not None and yawing is not None and tilting is not None
    rec = simulate(still)
    assert np.ptp(rec.gyr2, axis=0).max() > 1.0  # the hinge does move
    assert not rec.informative.any() and rec.informative_onset == math.inf
    rec = simulate(yawing)
    assert np.ptp(rec.gyr1, axis=0).max() > 0.5  # the base does turn, and its joint centre accelerates
    assert not rec.informative.any()
    assert simulate(tilting).informative.any()


@pytest.mark.parametrize("seed", [68, 166, 183])
def test_an_elbow_is_not_confidently_wrong_where_its_axes_or_lever_arms_were(seed):
    """Three elbow rigs the tracker once confirmed 15–27° off (3σ 5–8°): axes fitted on the grid's rows
    during acquisition (rig 166: 32° off, held by the filter after), axes that only confirmed a drifting
    heading while the upper arm merely yawed (68, 183), lever arms bent by the accelerometers' scale
    difference. Now every sample flagged converged is within 10° and within 3σ for ≥ 95 % of them, and on
    the first two the heading is right by the end."""
    rig = random_rig(seed, "2d")
    rec = simulate(rig)
    res = bench._pair(rec, "2d", False)
    figures = bench.judge(rig, rec, res)
    assert figures["max_flagged_error"] <= 10.0, figures
    if figures["flagged"]:
        assert figures["covered"] >= 0.95 * figures["flagged"], figures
    if seed != 183:
        assert figures["rmse_tail"] < 3.0, figures
