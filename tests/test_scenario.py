"""Accuracy on the synthetic scenario of docs/filter.md §4 (fixed seeds, so the figures are reproducible)."""

from __future__ import annotations

import numpy as np
import pytest
from madgwick import madgwick

from agof_viz import quaternion as qt
from agof_viz.filters.agof import AgofParams, agof_batch
from agof_viz.synthetic import agof_scenario, gyro_integration


def test_recommended_beats_gyro_and_madgwick(scenario_a):
    sc = scenario_a
    rec = agof_batch(sc.t, sc.gyr, sc.acc, sc.mag, AgofParams.recommended())
    rmse = sc.rmse_deg(rec.quat)
    gyro = sc.rmse_deg(gyro_integration(sc.t, sc.gyr, sc.quat[0]))
    mad_q = madgwick(sc.t, sc.gyr, sc.acc, sc.mag, beta=0.0756, q0=sc.quat[0])  # a Python loop: run once
    mad = sc.rmse_deg(mad_q)
    print(f"recommended {rmse:.2f}°, gyro integration {gyro:.2f}°, Madgwick β=0.0756 {mad:.2f}°")
    assert rmse <= 2.5
    assert gyro / rmse >= 20.0
    assert rmse < mad
    # vector selection is what helps in the disturbance window (docs/filter.md §4)
    assert sc.rmse_deg(rec.quat, "mag_disturbance") < sc.rmse_deg(mad_q, "mag_disturbance")


def test_recommended_recovers_z_bias(scenario_a):
    sc = scenario_a
    rec = agof_batch(sc.t, sc.gyr, sc.acc, sc.mag, AgofParams.recommended())
    assert abs(rec.bias[-1, 2] - sc.gyr_bias[2]) <= 0.004
    assert np.all(np.abs(rec.bias[-1, :2]) <= 0.004)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_recommended_over_seeds(seed):
    sc = agof_scenario(seed)
    assert sc.rmse_deg(agof_batch(sc.t, sc.gyr, sc.acc, sc.mag).quat) <= 2.5


def test_paper_mode_converges_from_level_start():
    """Level, sensor x east: the identity the printed algorithm assumes. It converges, but near the
    identity its normalised 6×4 step is mostly radial (E7), so yaw drifts in the first static window
    until the bias is learnt: the recommended mode does not."""
    sc = agof_scenario(0, start=(0.0, 0.0, 0.0))
    rec = agof_batch(sc.t, sc.gyr, sc.acc, sc.mag, AgofParams.recommended())
    literal = AgofParams.paper(init="identity", init_window=0.0)
    for params, final_deg in ((AgofParams.paper(), 2.0), (literal, 4.0)):
        res = agof_batch(sc.t, sc.gyr, sc.acc, sc.mag, params)
        assert sc.rmse_deg(res.quat) < 5.0
        assert sc.rmse_deg(res.quat, "static_end") < final_deg
        assert abs(res.bias[-1, 2] - 0.02) < 0.004
        assert sc.rmse_deg(res.quat, "static_start") > 3 * sc.rmse_deg(rec.quat, "static_start")


def test_tilted_start_scenario_b():
    sc = agof_scenario(0, start=(20.0, -15.0, 130.0))
    assert sc.rmse_deg(agof_batch(sc.t, sc.gyr, sc.acc, sc.mag).quat) <= 2.5


def test_irregular_timing_scenario_c():
    """Jitter ±3 ms, 3 % dropped samples and a 0.5 s gap: timestamps, not the nominal rate, drive it."""
    sc = agof_scenario(0, jitter=0.003, drop=0.03, gap=(40.0, 40.5))
    res = agof_batch(sc.t, sc.gyr, sc.acc, sc.mag)
    assert sc.rmse_deg(res.quat) <= 2.5
    # with the nominal Δt instead of timestamps the same filter is worse
    nominal = np.arange(sc.t.shape[0]) / 40.0
    bad = agof_batch(nominal, sc.gyr, sc.acc, sc.mag)
    assert sc.rmse_deg(bad.quat) > sc.rmse_deg(res.quat)


def test_missing_magnetometer_keeps_tilt(scenario_a):
    sc = scenario_a
    res = agof_batch(sc.t, sc.gyr, sc.acc, None)
    assert res.counts["mag_missing"] == sc.t.shape[0]
    # inclination error: angle between estimated and true vertical, seen from the sensor
    up_est = qt.rotate_inverse(res.quat, [0.0, 0.0, 1.0])
    up_true = qt.rotate_inverse(sc.quat, [0.0, 0.0, 1.0])
    incl = np.degrees(np.arccos(np.clip(np.sum(up_est * up_true, axis=1), -1, 1)))
    assert np.sqrt(np.mean(incl**2)) < 1.5


def test_multirate_magnetometer(scenario_a):
    """A board that sends the field on every 10th sample only."""
    sc = scenario_a
    mag = sc.mag.copy()
    mag[np.arange(len(mag)) % 10 != 0] = np.nan
    res = agof_batch(sc.t, sc.gyr, sc.acc, mag)
    assert res.counts["mag_missing"] == int(np.sum(np.arange(len(mag)) % 10 != 0))
    assert sc.rmse_deg(res.quat) <= 3.0

