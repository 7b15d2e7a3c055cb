"""The one rule for an angle's validity (agof_viz.validity): what each angle depends on, and which reason
wins when several hold."""

from __future__ import annotations

import numpy as np

from agof_viz.validity import PRECEDENCE, TEXT, Reason, combine, summary

NAMES = ("shoulder_plane", "shoulder_elevation", "elbow_flexion")


def test_each_angle_gets_the_reasons_of_what_it_depends_on():
    n = 6
    up = np.array([0, 0, 0, 0, 1, 0], bool)
    fore = np.array([0, 0, 0, 1, 0, 0], bool)
    acquired = np.array([0, 1, 1, 1, 1, 1], bool)
    converged = np.array([0, 0, 1, 1, 1, 1], bool)
    gimbal = {"shoulder_plane": np.array([1, 0, 0, 0, 0, 1], bool)}
    got = combine(NAMES, n, gimbal=gimbal, upper_lost=up, fore_lost=fore, joint=(acquired, converged))
    assert list(got["elbow_flexion"]) == ["searching", "not_converged", "ok", "sensor_lost", "sensor_lost",
                                          "ok"]
    assert list(got["shoulder_elevation"]) == ["ok", "ok", "ok", "ok", "sensor_lost", "ok"]  # upper arm only
    assert list(got["shoulder_plane"]) == ["gimbal_lock", "ok", "ok", "ok", "sensor_lost", "gimbal_lock"]
    assert all(isinstance(c, Reason) for v in got.values() for c in v)


def test_the_constraint_off_and_a_6d_calibration_not_ready():
    got = combine(NAMES, 2, joint=None, calibration_ready=np.array([False, True]))
    assert all(list(v) == ["calibration_not_ready", "ok"] for v in got.values())
    # the constraint searching comes before the calibration that waits for it
    got = combine(NAMES, 1, joint=(False, False), calibration_ready=False)
    assert got["elbow_flexion"][0] == "searching" and got["shoulder_elevation"][0] == "calibration_not_ready"


def test_every_reason_has_words_and_a_place():
    assert set(PRECEDENCE) | {Reason.OK} == set(Reason) and set(TEXT) == set(Reason)
    assert summary({"a": Reason.SENSOR_LOST, "b": Reason.SENSOR_LOST}) == Reason.SENSOR_LOST
    assert summary({"a": Reason.OK, "b": Reason.GIMBAL_LOCK}) is None
