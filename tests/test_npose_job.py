"""The N-pose job waits for the wearer to hold still (issue 20, item 13), on sample time: no sleeps, no clock.

Samples are made here at 100 Hz per sensor: a wearer who moves (a 1.5 rad/s swing about the arm's axis)
for a few seconds, then holds the N-pose. The job must say "hold still…" while they move, not fail, and
calibrate on a window from the still part only.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agof_viz import quaternion as qt
from agof_viz.calibration import CalibrationError
from agof_viz.core import FORE, UPPER, MargSample
from agof_viz.limb import UpperLimb
from agof_viz.pipeline.jobs import NPoseJob

RATE = 100.0


def samples(moving_until: float, until: float):
    """Both sensors, interleaved: turning (and their orientation with it) before ``moving_until``, still
    after; each with the orientation a filter would report."""
    for k in range(int(until * RATE)):
        t, w = k / RATE, 2.0 * math.pi * 0.7
        rate = 1.5 * math.sin(w * t) if t < moving_until else 0.0
        angle = 1.5 / w * (1.0 - math.cos(w * t)) if t < moving_until else 0.0
        quat = qt.from_rotvec(np.array([0.0, angle, 0.0]))
        for sid in (UPPER, FORE):
            yield MargSample(sid, t, (0.0, rate, 0.0), (0.0, 0.0, 9.81), (20.0, 0.0, -40.0)), quat


def run(job: NPoseJob, moving_until: float, until: float) -> tuple[list[tuple[float, str]], float | None]:
    """Feed the job; its state lines with their sample time, and the sample time it completed at."""
    states: list[tuple[float, str]] = []
    for s, quat in samples(moving_until, until):
        state, complete = job.add(s, quat, now=0.0)  # the clock stands still: only sample time runs
        states.append((s.t, state))
        if complete:
            return states, s.t
    return states, None


def test_the_npose_waits_for_the_wearer_to_hold_still_then_calibrates_on_the_still_window() -> None:
    job = NPoseJob(start=0.0, duration=1.0, facing=0.0, sample_clock=True)
    states, done_at = run(job, moving_until=4.0, until=10.0)
    assert done_at is not None and 5.0 <= done_at < 5.3, done_at  # one still second after the motion ends
    moving = [line for t, line in states if 1.5 < t < 4.0]
    assert moving and all(line.startswith("N-pose: hold still…") for line in moving)
    assert any("°/s" in line for line in moving)  # it says how much the wearer moves
    assert min(min(job.t[s]) for s in (UPPER, FORE)) >= 4.0 - 1.0 / RATE  # the window: the still part only
    limb = UpperLimb()
    assert job.finish(limb) == "N-pose calibration done" and limb.calibration is not None
    upper, _, _ = job.means()
    assert qt.angle_between(upper, qt.from_rotvec(np.zeros(3))) < 1e-6  # the pose held, not the swing


def test_the_npose_gives_up_after_its_patience_with_the_reason() -> None:
    job = NPoseJob(start=0.0, duration=1.0, facing=0.0, sample_clock=True, patience=5.0)
    states, done_at = run(job, moving_until=60.0, until=60.0)
    assert done_at is not None and 5.0 < done_at < 5.2
    assert "hold still…" in states[-2][1]
    with pytest.raises(CalibrationError, match=r"not still for 1 s within 5 s \(moving \(\d+ °/s\)\)"):
        job.finish(UpperLimb())


def test_the_countdown_runs_on_the_clock_and_the_hold_on_sample_time() -> None:
    job = NPoseJob(start=100.0, duration=0.5, facing=90.0)  # the countdown ends at clock time 100
    s = MargSample(UPPER, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81), None)
    state, complete = job.add(s, np.array([1.0, 0.0, 0.0, 0.0]), now=97.0)
    assert state.startswith("N-pose in 3 s") and not complete
    done = None
    for k in range(200):  # the clock stands at 100 from now on: the still half second is counted in samples
        for sid in (UPPER, FORE):
            sample = MargSample(sid, k / RATE, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81), None)
            if job.add(sample, np.array([1.0, 0.0, 0.0, 0.0]), now=100.0)[1]:
                done = done if done is not None else k / RATE
    assert done == pytest.approx(0.5, abs=0.02)
