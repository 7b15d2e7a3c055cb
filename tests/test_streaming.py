"""The A/B comparison's streaming filters (agof_viz.filters.streaming): each one fed sample by sample gives
what its batch runner in agof_viz.filters.peers gives on the same recording, its batch form gives the
streaming numbers, and a bad sample is skipped instead of poisoning the state."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agof_viz import quaternion as qt
from agof_viz.filters import peers, streaming
from agof_viz.filters.agof import AgofParams, agof_batch
from agof_viz.synthetic import agof_scenario


@pytest.fixture(scope="module")
def recording():
    """30 s at 128 Hz of docs/filter.md §4's scenario A (static, then roll and pitch sweeps), seeded. 128 Hz:
    every Δt is exactly 1/128 s in binary, so vqf's Ts from the first two timestamps (streaming) and from
    their median (batch) are the same number; see the 100 Hz test below for what one ulp of Ts does."""
    return agof_scenario(7, rate=128.0, duration=30.0)


def stream(f: streaming.StreamingFilter, s, mag=None) -> tuple[np.ndarray, np.ndarray]:
    mag = s.mag if mag is None else mag
    n = s.t.size
    q, init = np.empty((n, 4)), np.zeros(n, bool)
    for i in range(n):
        m = mag[i]
        f.update(float(s.t[i]), s.gyr[i], s.acc[i], None if np.isnan(m[0]) else m)
        q[i], init[i] = f.quat, f.initialised
    return q, init


@pytest.mark.parametrize("name", ["vqf", "madgwick"])
def test_each_streaming_peer_equals_its_batch_runner(recording, name):
    """Same algorithm, same start: vqf's per-sample update and Madgwick's (started with ahrs' ecompass on
    the first sample, as ahrs' batch call starts) give the batch runners' quaternions to 1e-6 rad."""
    peer = streaming.PEERS[name]
    pytest.importorskip(peers.RUNNERS[peer.runner][0], reason=f"{name} needs the peers extra")
    s = recording
    q, init = stream(peer.make(), s)
    ref = peers.RUNNERS[peer.runner][1](s.t, s.gyr, s.acc, s.mag)
    assert init[1:].all()  # both start from the data at once (vqf once the second sample gives Ts)
    err = qt.angle_between(q[1:], ref[1:])
    assert float(np.max(err)) < 1e-6, float(np.max(err))
    assert np.all(q[:, 0] >= 0.0)
    # and it is an estimate, not a constant: within a few degrees of the truth through the sweeps
    assert 0.0 < s.rmse_deg(q) < 10.0, s.rmse_deg(q)
    bq, binit = peer.batch(s.t, s.gyr, s.acc, s.mag)  # what a replay shows: the streaming numbers
    np.testing.assert_allclose(bq, q, atol=1e-12)
    np.testing.assert_array_equal(binit, init)


def test_vqf_at_100_hz_stays_within_a_hundredth_of_a_degree_of_its_batch_runner():
    """At 100 Hz the Δts differ in their last bits (0.01 is not a binary fraction): Ts from the first two
    timestamps and the median differ by ~2e-16 s, and vqf's rest detection (a threshold) turns that into
    ~1e-4 rad, never more than a hundredth of a degree here."""
    pytest.importorskip("vqf", reason="vqf needs the peers extra")
    s = agof_scenario(7, rate=100.0, duration=30.0)
    q, _ = stream(streaming.VqfStream(), s)
    ref = peers.run_vqf(s.t, s.gyr, s.acc, s.mag)
    assert math.degrees(float(np.max(qt.angle_between(q[1:], ref[1:])))) < 0.01  # row 0 waits for Ts


def test_paper_mode_stream_equals_the_batch_kernel(recording):
    s = recording
    q, init = stream(streaming.PEERS["paper"].make(), s)
    r = agof_batch(s.t, s.gyr, s.acc, s.mag, AgofParams.paper())
    np.testing.assert_allclose(q, r.quat, atol=1e-12)
    np.testing.assert_array_equal(init, r.initialised)
    assert not init[0] and init[-1]  # the paper mode initialises from its first still window


@pytest.mark.parametrize("name", ["paper", "vqf", "madgwick"])
def test_a_bad_sample_is_skipped_and_a_missing_field_reading_is_not_data(recording, name):
    peer = streaming.PEERS[name]
    pytest.importorskip(peers.RUNNERS[peer.runner][0], reason=f"{name} needs the peers extra")
    s = recording
    f = peer.make()
    for i in range(300):
        gyr = (math.nan, 0.0, 0.0) if i == 150 else s.gyr[i]
        acc = (0.0, 0.0, 0.0) if i == 151 else s.acc[i]
        f.update(float(s.t[i]), gyr, acc, None if i % 2 else s.mag[i])  # a field reading every other one
        f.update(float(s.t[i]), s.gyr[i], s.acc[i], s.mag[i])  # a repeated timestamp: skipped
    assert f.initialised
    q = f.quat
    assert np.all(np.isfinite(q)) and q[0] >= 0.0
    assert math.degrees(float(qt.angle_between(q, s.quat[299]))) < 10.0


def test_madgwick_on_a_six_axis_board_starts_from_the_tilt_after_waiting_for_a_field_reading(recording):
    pytest.importorskip("ahrs", reason="Madgwick needs the peers extra")
    s = recording
    f = streaming.MadgwickStream()
    for i in range(200):  # 2 s without any magnetometer reading
        f.update(float(s.t[i]), s.gyr[i], s.acc[i], None)
        assert f.initialised == (s.t[i] - s.t[0] >= streaming.MAG_WAIT)
    up = qt.rotate(f.quat, qt.rotate(qt.conjugate(s.quat[199]), (0.0, 0.0, 1.0)))  # sensor's up → earth
    assert up[2] > math.cos(math.radians(3.0))  # the tilt is right (heading unknown without a field)


def test_only_installed_peers_are_offered(monkeypatch):
    assert set(streaming.PEERS) == {"paper", "vqf", "madgwick"}
    monkeypatch.setattr(streaming, "available", lambda runner: runner != "vqf")
    offered = streaming.available_peers()
    assert "vqf" not in offered and {"paper", "madgwick"} <= set(offered)
    assert isinstance(streaming.AgofStream(), streaming.StreamingFilter)
