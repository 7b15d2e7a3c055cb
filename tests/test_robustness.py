"""Bad input never propagates: NaN, inf, zeros, huge values, repeated and backwards timestamps; and the
suite itself runs on a fresh clone (the BROAD tests skip, with the reason, when the data is absent)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import BROAD_ENV, broad_missing
from hypothesis import given, settings
from hypothesis import strategies as st

from agof_viz import quaternion as qt
from agof_viz.filters.agof import ACC_LIMIT, GYR_LIMIT, MAG_LIMIT, Agof, AgofParams, agof_batch

BAD_VALUES = np.array([np.nan, np.inf, -np.inf, 0.0, 1e300, -1e300, 1e30, 5e-324])


def corrupt(rng: np.random.Generator, x: np.ndarray, share: float) -> np.ndarray:
    """Replace a share of rows by garbage: one bad component, a whole bad row, or zeros."""
    x = x.copy()
    n = x.shape[0]
    rows = rng.random(n) < share
    kind = rng.integers(0, 3, n)
    for i in np.flatnonzero(rows):
        if kind[i] == 0:
            x[i, rng.integers(0, 3)] = rng.choice(BAD_VALUES)
        elif kind[i] == 1:
            x[i] = rng.choice(BAD_VALUES)
        else:
            x[i] = 0.0
    return x


def norm(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore", invalid="ignore"):
        return np.sqrt(np.sum(x * x, axis=1))


def invalid(x: np.ndarray, limit: float) -> np.ndarray:
    """Unusable accelerometer or magnetometer readings: not finite, zero, or beyond any board's range."""
    n = norm(x)
    return ~((n > 1e-9) & (n <= limit))


@pytest.mark.slow  # a million samples twice, and a Python loop over them: 3–4 s
def test_a_million_bad_samples():
    rng = np.random.default_rng(42)
    n = 1_000_000
    # timestamps: 100 Hz with isolated repeated and backwards samples (each followed by a normal one)
    t = np.arange(n) / 100.0
    picks = rng.choice(np.arange(1, n - 1, 2), size=20_000, replace=False)
    repeat = rng.random(picks.size) < 0.5
    t[picks[repeat]] = t[picks[repeat] - 1]
    t[picks[~repeat]] = t[picks[~repeat] - 1] - rng.uniform(0.001, 100.0, (~repeat).sum())
    t[rng.choice(n, 500, replace=False)] = rng.choice([np.nan, np.inf, -np.inf], 500)
    # a moving sensor, then corrupted
    gyr = corrupt(rng, rng.normal(0.0, 1.0, (n, 3)), 0.02)
    acc = corrupt(rng, rng.normal(0.0, 1.0, (n, 3)) + [0.0, 0.0, 9.81], 0.05)
    mag = corrupt(rng, rng.normal(0.0, 1.0, (n, 3)) + [0.0, 20.0, -40.0], 0.05)
    mag[rng.random(n) < 0.05] = np.nan
    missing = np.all(np.isnan(mag), axis=1)  # a row of NaN is "no reading", not a bad one
    # the rule, sample by sample: a time must be finite and after the last *applied* sample's time
    gyr_bad = ~(norm(gyr) <= GYR_LIMIT)  # a zero rate is a valid reading
    bad_t = np.zeros(n, dtype=bool)
    last = -math.inf
    for i, ti in enumerate(t.tolist()):
        if not math.isfinite(ti) or ti <= last:
            bad_t[i] = True
        elif not gyr_bad[i]:
            last = ti
    assert bad_t.sum() > 20_000
    for params in (AgofParams.recommended(), AgofParams.paper()):
        res = agof_batch(t, gyr, acc, mag, params)
        assert np.all(np.isfinite(res.quat)) and np.all(np.isfinite(res.bias))
        assert np.allclose(np.linalg.norm(res.quat, axis=1), 1.0, atol=1e-12)
        c = res.counts
        bad_g = gyr_bad & ~bad_t
        used = ~bad_t & ~bad_g
        assert c["samples"] == n
        assert c["bad_time"] == bad_t.sum()
        assert c["bad_gyr"] == bad_g.sum()
        assert np.array_equal(res.applied, used)
        assert c["acc_invalid"] == (invalid(acc, ACC_LIMIT) & used).sum()
        mag_bad = invalid(mag, MAG_LIMIT) & ~missing
        assert c["mag_invalid"] == (mag_bad & used).sum()
        assert c["mag_missing"] == (missing & used).sum()
        # every unusable vector is flagged rejected on the samples that were applied
        assert np.all(res.acc_rejected[invalid(acc, ACC_LIMIT) & used])
        assert np.all(res.mag_rejected[mag_bad & used])
        assert not np.any(res.mag_rejected[missing & used])


def test_recovers_after_garbage():
    rng = np.random.default_rng(3)
    n = 2000
    t = np.arange(n) / 100.0
    gyr = rng.choice(BAD_VALUES, (n, 3))
    acc = rng.choice(BAD_VALUES, (n, 3))
    mag = rng.choice(BAD_VALUES, (n, 3))
    q_true = qt.from_rotvec([0.3, -0.2, 1.0])
    clean_t = t[-1] + np.arange(1, 3001) / 100.0
    clean_acc = np.tile(qt.rotate_inverse(q_true, [0, 0, 9.81]), (3000, 1))
    clean_mag = np.tile(qt.rotate_inverse(q_true, [0, 20, -40.0]), (3000, 1))
    res = agof_batch(np.r_[t, clean_t], np.r_[gyr, np.zeros((3000, 3))], np.r_[acc, clean_acc],
                     np.r_[mag, clean_mag])
    assert qt.angle_between(res.quat[-1], q_true) < math.radians(0.5)


def test_restarted_device_clock_is_followed():
    """A board that reboots sends time from 0 again: after a few samples the filter follows it."""
    f = Agof()
    for i in range(300):
        f.update(100.0 + i / 100.0, [0, 0, 0], [0, 0, 9.81], [0, 20, -40])
    skipped = f.counts["bad_time"]
    for i in range(100):
        f.update(i / 100.0, [0, 0, 0.5], [0, 0, 9.81], [0, 20, -40])
    assert f.counts["bad_time"] - skipped == 5
    assert f.counts["samples"] == 400


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=10, max_size=10),
    st.booleans(),
)
def test_any_single_sample_keeps_output_unit(values, with_mag):
    f = Agof(AgofParams.recommended(init_window=0.0))
    f.update(0.0, [0, 0, 0], [0, 0, 9.81], [0, 20, -40])
    t, *rest = values
    q = f.update(t, rest[0:3], rest[3:6], rest[6:9] if with_mag else None)
    assert np.all(np.isfinite(q)) and abs(np.linalg.norm(q) - 1.0) < 1e-12
    q = f.update(1e6, [0, 0, 0], [0, 0, 9.81], [0, 20, -40])
    assert np.all(np.isfinite(q)) and abs(np.linalg.norm(q) - 1.0) < 1e-12


# --- the suite itself: a fresh clone without ../shared ----------------------------------------------------

ROOT = Path(__file__).resolve().parents[1]
INNER_TESTS = '''
import pytest

@pytest.mark.broad
def test_reads_broad(broad_data):
    assert broad_data.is_dir()

@pytest.mark.skipif(False, reason="BROAD data not present at ../shared/data/broad")
def test_guarded_the_older_way():
    pass

@pytest.mark.browser
def test_in_chromium():
    pass

def test_plain():
    pass
'''


def _inner_session(pytester: pytest.Pytester) -> None:
    """This suite's conftest, helpers and pytest options around four small tests."""
    pytester.makepyprojecttoml((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    pytester.makeconftest((ROOT / "tests" / "conftest.py").read_text(encoding="utf-8"))
    pytester.makepyfile(helpers=(ROOT / "tests" / "helpers.py").read_text(encoding="utf-8"),
                        test_inner=INNER_TESTS)


def test_broad_tests_skip_with_the_reason_when_the_folder_is_missing(pytester, monkeypatch, tmp_path):
    _inner_session(pytester)
    missing = tmp_path / "no-shared" / "data" / "broad"
    monkeypatch.setenv(BROAD_ENV, str(missing))
    assert broad_missing() is not None and str(missing) in broad_missing()
    run = pytester.runpytest_inprocess("-rs", "-p", "no:cacheprovider", "test_inner.py")
    run.assert_outcomes(passed=2, skipped=2)  # the older guard counts as a broad mark too
    run.stdout.fnmatch_lines([f"*BROAD data not present at {missing}*{BROAD_ENV}*"])
    monkeypatch.setenv(BROAD_ENV, str(tmp_path))  # a folder that exists: the test runs
    pytester.runpytest_inprocess("-p", "no:cacheprovider", "test_inner.py").assert_outcomes(passed=4)
    # both BROAD tests are marked broad (and so slow), the browser test slow; markers are strict
    quick = pytester.runpytest_inprocess("-p", "no:cacheprovider", "-m", "not slow", "test_inner.py")
    quick.assert_outcomes(passed=1, deselected=3)
    broad = pytester.runpytest_inprocess("-p", "no:cacheprovider", "-m", "broad", "test_inner.py")
    broad.assert_outcomes(passed=2, deselected=2)
    pytester.makepyfile(test_typo="import pytest\n\n@pytest.mark.browsr\ndef test_x():\n    pass\n")
    typo = pytester.runpytest_inprocess("-p", "no:cacheprovider", "test_typo.py")
    assert typo.ret != 0 and "browsr" in typo.stdout.str()
    # a test named in conftest's SLOW_TESTS that has gone is reported, not silently unmarked
    pytester.mkpydir("tests")
    (pytester.path / "tests" / "test_bench.py").write_text("def test_renamed():\n    pass\n")
    stale = pytester.runpytest_inprocess("-p", "no:cacheprovider", "tests/test_bench.py")
    assert stale.ret == 0 and stale.parseoutcomes().get("warnings", 0) >= 1
    stale.stdout.fnmatch_lines(["*SLOW_TESTS names tests/test_bench.py::test_launch_tracks_the_simulator*"])


@pytest.mark.slow
def test_the_suites_broad_tests_all_skip_without_the_data(tmp_path):
    """The real BROAD tests, run with the folder pointed at nowhere: every one skips, none fails."""
    env = {**os.environ, BROAD_ENV: str(tmp_path / "missing")}
    cmd = [sys.executable, "-m", "pytest", "-q", "-rs", "-m", "broad", "-p", "no:cacheprovider",
           str(ROOT / "tests")]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:]
    summary = proc.stdout.strip().splitlines()[-1]
    assert "skipped" in summary and "passed" not in summary and "failed" not in summary, summary
    assert int(summary.split()[0]) >= 5, summary  # accuracy, plots, player, sources, tune read BROAD
    assert f"BROAD data not present at {tmp_path / 'missing'}" in proc.stdout
