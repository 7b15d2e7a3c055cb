"""Sources end to end: files, replay, remap, clock sync, and the serial path over real pseudo-terminals."""

from __future__ import annotations

import math
import os
import random
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np
import pytest
from helpers import broad_dir, wait_until

from agof_viz.recordings.raw import read_broad
from agof_viz.sources import (
    AxisRemap,
    CsvRecordingWriter,
    MargSample,
    SensorMapping,
    open_source,
    read_recording,
)
from agof_viz.sources.clock import ClockSync
from agof_viz.sources.remap import all_remaps
from agof_viz.sources.source import SourceStats
from agof_viz.sources.virtual_board import BoardEncoder, PtyPort, corrupt_line

BROAD = broad_dir()  # $AGOF_BROAD, else ../shared/data/broad


def two_sensor_samples(n: int, rate: float, t0: float = 0.0) -> list[MargSample]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        t = t0 + i / rate
        for sid in (0, 1):
            g = tuple(float(v) for v in np.radians(rng.uniform(-200, 200, 3)))
            a = tuple(float(v) for v in rng.uniform(-2, 2, 3) * 9.80665)
            m = None if i % 4 == 3 else tuple(float(v) for v in rng.uniform(-60, 60, 3))
            out.append(MargSample(sid, t, g, a, m))
    return out


# -------------------------------------------------------------------------------------------- files
def test_csv_recording_round_trip(tmp_path):
    samples = two_sensor_samples(50, 100.0)
    samples[3] = MargSample(1, samples[3].t, samples[3].gyr, samples[3].acc, None, (1.0, 0.0, 0.0, 0.0))
    path = tmp_path / "rec.csv"
    with CsvRecordingWriter(path, {"subject": "test"}) as w:
        for s in samples:
            w.write(s)
    rec = read_recording(path)
    assert rec.kind == "agof-csv" and rec.skipped_rows == 0
    assert rec.samples == samples  # exact: floats are written with repr
    assert rec.metadata["subject"] == "test"


def test_csv_cut_short_reads_up_to_last_complete_row(tmp_path):
    path = tmp_path / "rec.csv"
    with CsvRecordingWriter(path) as w:
        for s in two_sensor_samples(20, 100.0):
            w.write(s)
    text = path.read_text()
    path.write_text(text[: len(text) - 25])  # a crash in the middle of the last row
    rec = read_recording(path)
    assert len(rec.samples) == 39 and rec.skipped_rows == 1


def test_fusion_csv_layout(tmp_path):
    path = tmp_path / "sensor_data.csv"
    path.write_text(
        "Time (s),Gyroscope X (deg/s),Gyroscope Y (deg/s),Gyroscope Z (deg/s),Accelerometer X (g),"
        "Accelerometer Y (g),Accelerometer Z (g),"
        "Magnetometer X (uT),Magnetometer Y (uT),Magnetometer Z (uT)\n"
        "0.00,90,0,0,0,0,1,10,20,-40\n0.01,0,-180,0,0,1,0,11,21,-41\n"
    )
    rec = read_recording(path)
    assert rec.kind == "fusion-csv" and len(rec.samples) == 2
    assert rec.samples[0].gyr == pytest.approx((math.pi / 2, 0, 0))
    assert rec.samples[1].acc == pytest.approx((0, 9.80665, 0))
    assert rec.samples[1].mag == (11.0, 21.0, -41.0)


def test_unknown_file_is_a_clear_error(tmp_path):
    path = tmp_path / "other.csv"
    path.write_text("a,b,c\n1,2,3\n")
    with pytest.raises(ValueError, match="unknown recording format"):
        read_recording(path)
    with pytest.raises(FileNotFoundError):
        open_source(str(tmp_path / "missing.csv"))


@pytest.mark.broad  # skipped with the reason where the trials are absent (conftest)
def test_broad_trial_with_truth():
    rec = read_broad(BROAD / "01_undisturbed_slow_rotation_A.mat")
    assert rec.kind == "broad" and len(rec.samples) > 10_000
    s = rec.samples[100]
    assert s.truth is not None and abs(np.linalg.norm(s.truth) - 1) < 1e-6
    assert abs(np.linalg.norm(rec.samples[0].acc) - 9.81) < 0.3  # starts at rest, m/s²
    dt = rec.samples[1].t - rec.samples[0].t
    assert abs(1 / dt - 285.714) < 0.01


# ------------------------------------------------------------------------------------------- replay
def test_replay_as_fast_as_possible_and_looping(tmp_path):
    path = tmp_path / "rec.csv"
    samples = two_sensor_samples(100, 100.0)
    with CsvRecordingWriter(path) as w:
        for s in samples:
            w.write(s)
    with open_source(str(path), speed=0) as src:
        got = list(src)
    assert got == samples
    assert src.stats.state in ("finished", "closed")
    with open_source(str(path), speed=0, loop=True) as src:
        got = []
        for s in src:
            got.append(s)
            if len(got) == 3 * len(samples):
                break
    ts = [s.t for s in got if s.sensor == 0]
    assert np.all(np.diff(ts) > 0)  # loops continue in time
    assert got[len(samples)].gyr == samples[0].gyr


def test_replay_real_speed_is_paced(tmp_path):
    path = tmp_path / "rec.csv"
    with CsvRecordingWriter(path) as w:
        for s in two_sensor_samples(50, 100.0):  # 0.5 s of data
            w.write(s)
    start = time.monotonic()
    with open_source(str(path), speed=2.0) as src:
        n = len(list(src))
    took = time.monotonic() - start
    assert n == 100
    assert 0.2 <= took < 1.5  # 0.49 s of data at twice real speed


# -------------------------------------------------------------------------------------------- remap
def test_remaps_are_the_24_rotations():
    remaps = all_remaps()
    assert len(remaps) == 24 and len({r.name for r in remaps}) == 24
    for r in remaps:
        assert np.allclose(r.matrix() @ r.matrix().T, np.eye(3))
        assert round(np.linalg.det(r.matrix())) == 1
        assert AxisRemap.parse(r.name) == r
    assert AxisRemap.parse("PYPXNZ") == AxisRemap.parse("+y+x-z")
    with pytest.raises(ValueError, match="mirror"):
        AxisRemap.parse("+y+x+z")
    with pytest.raises(ValueError):
        AxisRemap.parse("+x+x+z")


def test_remap_applied_at_the_source_edge_separately_for_mag(tmp_path):
    path = tmp_path / "rec.csv"
    s = MargSample(0, 0.0, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0), (7.0, 8.0, 9.0))
    with CsvRecordingWriter(path) as w:
        w.write(s)
    mapping = {0: SensorMapping("arm", imu=AxisRemap.parse("+y-x+z"), mag=AxisRemap.parse("+y+x-z"))}
    with open_source(str(path), speed=0, mappings=mapping) as src:
        (got,) = list(src)
    assert got.gyr == (2.0, -1.0, 3.0) and got.acc == (5.0, -4.0, 6.0)
    assert got.mag == (8.0, 7.0, -9.0)
    assert src.stats.sensors[0].name == "arm"


# -------------------------------------------------------------------------------------------- clock
def test_clock_sync_recovers_drift_and_offset():
    rng = random.Random(1)
    clock = ClockSync()
    for i in range(40_000):  # 200 s at 200 Hz, 80 ppm fast, bursty latency up to ~20 ms
        t_dev = i / 200.0
        t_host = 1000.0 + t_dev * (1 + 80e-6) + rng.expovariate(1 / 0.005)
        clock.add(t_dev, t_host)
    assert abs(clock.slope - (1 + 80e-6)) < 10e-6
    assert abs(clock.to_host(150.0) - (1000.0 + 150.0 * (1 + 80e-6))) < 0.002


# ----------------------------------------------------------------------------- serial over a pty
def board_lines(samples: list[MargSample], encoder: BoardEncoder) -> list[bytes]:
    return [encoder.encode(s) for s in samples]


def write_paced(port: PtyPort, chunks: list[bytes], rate: float) -> None:
    """Write at ``rate`` lines per second; a full pty buffer (the reader briefly descheduled on a loaded
    machine) is waited out for up to 2 s, as a board with flow control would, so only what the test
    corrupts is lost."""
    start = time.monotonic()
    for i, data in enumerate(chunks):
        due = start + i / rate
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        rest, give_up = memoryview(data), time.monotonic() + 2.0
        while rest and time.monotonic() < give_up:
            try:
                rest = rest[os.write(port.master, rest):]
            except BlockingIOError:
                time.sleep(0.001)
            except OSError:  # no reader has the port open: the bytes are lost, as on a real UART
                break
        port.lost_bytes += len(rest)


def open_pty_reader(path: str, **kw) -> tuple:
    src = open_source(path, format="marg", **kw)
    assert wait_until(lambda: src.stats.state == "connected", 5.0), src.stats
    return src


def collect(src, expected: int, timeout: float) -> list[MargSample]:
    got: list[MargSample] = []
    end = time.monotonic() + timeout
    while len(got) < expected and time.monotonic() < end:
        got.extend(src.read(timeout=0.1))
    return got


def test_pty_two_sensors_200hz_for_10s_nothing_lost():
    port = PtyPort()
    try:
        src = open_pty_reader(port.path)
        samples = two_sensor_samples(2000, 200.0)  # 10 s of two sensors at 200 Hz
        chunks = board_lines(samples, BoardEncoder("marg", rate_hz=200.0))
        write_paced(port, chunks, 400.0)  # one record every 2.5 ms: 200 Hz per sensor
        got = collect(src, len(samples), 5.0)
        stats: SourceStats = src.stats
        src.close()
    finally:
        port.close()
    assert port.lost_bytes == 0
    assert len(got) == len(samples)
    for sid in (0, 1):
        ts = [s.t for s in got if s.sensor == sid]
        assert len(ts) == 2000 and np.all(np.diff(ts) > 0)
        assert stats.sensors[sid].dropped == 0 and stats.sensors[sid].parse_errors == 0
        assert 150 < stats.sensors[sid].rate_hz < 250
    assert stats.total_checksum_errors == 0 and stats.total_parse_errors == 0
    # values survive the wire within the format's quantisation (3 dp °/s, 4 dp g, 2 dp µT)
    for a, b in zip(samples, got, strict=True):
        assert a.sensor == b.sensor
        assert np.allclose(a.gyr, b.gyr, atol=math.radians(0.0006))
        assert np.allclose(a.acc, b.acc, atol=0.0001 * 9.80665)
        assert (a.mag is None) == (b.mag is None)


def test_pty_one_percent_corrupted_exactly_those_lost_and_counted():
    rng = random.Random(5)
    port = PtyPort()
    try:
        src = open_pty_reader(port.path)
        samples = two_sensor_samples(2000, 200.0)
        encoder = BoardEncoder("marg", rate_hz=200.0)
        chunks = board_lines(samples, encoder)
        bad = set(rng.sample(range(1, len(chunks)), k=len(chunks) // 100))
        for i in bad:
            chunks[i] = corrupt_line(chunks[i], rng)
        write_paced(port, chunks, 2000.0)  # 5× real time
        got = collect(src, len(samples) - len(bad), 5.0)
        time.sleep(0.2)
        got.extend(src.read(timeout=0.05))
        stats = src.stats
        src.close()
    finally:
        port.close()
    assert port.lost_bytes == 0
    expected = [s for i, s in enumerate(samples) if i not in bad]
    assert [(s.sensor, s.gyr) for s in got] == [(s.sensor, pytest.approx(s.gyr, abs=2e-5)) for s in expected]
    assert stats.total_checksum_errors + stats.total_parse_errors == len(bad)
    # each lost record shows as a sequence gap of its sensor (unless it was that sensor's last record)
    assert stats.dropped <= len(bad) and stats.dropped >= len(bad) - 2


def test_pty_reopened_behind_symlink_reader_reconnects():
    link = os.path.join(tempfile.mkdtemp(), "ttyV0")
    port = PtyPort(link)
    encoder = BoardEncoder("marg", rate_hz=100.0)
    src = open_pty_reader(link)
    try:
        first = two_sensor_samples(50, 100.0)
        write_paced(port, board_lines(first, encoder), 1000.0)
        assert len(collect(src, 100, 3.0)) == 100
        port.close()  # unplugged
        assert wait_until(lambda: src.stats.state == "disconnected", 5.0)
        assert "disconnected" in src.stats.last_error or "cannot open" in src.stats.last_error
        port = PtyPort(link)  # plugged in again: a new pty under the same name
        assert wait_until(lambda: src.stats.state == "connected", 5.0)
        second = two_sensor_samples(50, 100.0, t0=10.0)
        write_paced(port, board_lines(second, encoder), 1000.0)
        got = collect(src, 100, 3.0)
        assert len(got) == 100 and got[0].t >= 10.0
        assert src.stats.reconnects == 1
    finally:
        src.close()
        port.close()


def test_nonexistent_port_reports_and_keeps_trying():
    src = open_source("/dev/does-not-exist-agof", format="marg")
    try:
        assert wait_until(lambda: src.stats.state == "disconnected", 3.0)
        assert "cannot open" in src.stats.last_error
        assert src.read(timeout=0.05) == []
    finally:
        src.close()
    assert src.stats.state == "closed"


def test_loop_url_and_socket_url():
    """pyserial URLs go through the same reader (loop:// echoes what is written to it)."""
    src = open_source("loop://", format="marg")
    try:
        assert wait_until(lambda: src.stats.state == "connected", 3.0)
        encoder = BoardEncoder("marg")
        for s in two_sensor_samples(10, 100.0):
            src.write(encoder.encode(s))
        got = collect(src, 20, 3.0)
        assert len(got) == 20
    finally:
        src.close()


def test_two_boards_on_two_ports_share_one_time_base():
    """Each board stamps with its own clock (offset by 1000 s and 50 s, one 100 ppm fast): after the
    running fit, samples taken at the same moment carry nearly the same time."""
    ports = [PtyPort(), PtyPort()]
    src = open_source([p.path for p in ports], format="marg")
    try:
        assert wait_until(lambda: src.stats.state == "connected", 5.0)
        enc = [BoardEncoder("marg", rate_hz=100.0), BoardEncoder("marg", rate_hz=100.0)]
        offsets, rates = (1000.0, 50.0), (1.0, 1.0 + 100e-6)
        start = time.monotonic()
        for i in range(400):  # 4 s at 100 Hz
            due = start + i / 100.0
            time.sleep(max(0.0, due - time.monotonic()))
            for k, port in enumerate(ports):
                t_dev = offsets[k] + i / 100.0 * rates[k]
                port.write(enc[k].encode(MargSample(k, t_dev, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81), None)))
        got = collect(src, 800, 5.0)
    finally:
        src.close()
        for p in ports:
            p.close()
    assert len(got) == 800
    t0 = np.array([s.t for s in got if s.sensor == 0])
    t1 = np.array([s.t for s in got if s.sensor == 1])
    assert np.all(np.diff(t0) > 0) and np.all(np.diff(t1) > 0)
    # same instants on both boards map to host times within a few ms of each other (after settling)
    assert np.max(np.abs(t0[200:] - t1[200:])) < 0.02
    assert abs(t0[-1] - time.monotonic()) < 5.0  # host time base, not device time


def test_simulator_source_by_name():
    with open_source("sim://arm?seed=2&rate=50&speed=0") as src:
        got = []
        for s in src:
            got.append(s)
            if len(got) >= 1000:
                break
        stats = src.stats
    assert {s.sensor for s in got} == {0, 1}
    assert all(s.truth is not None for s in got)
    assert [stats.sensors[i].name for i in (0, 1)] == ["upper_arm", "forearm"]
    ts = [s.t for s in got if s.sensor == 0]
    assert np.all(np.diff(ts) > 0) and abs(np.median(np.diff(ts)) - 0.02) < 1e-3
    with pytest.raises(ValueError):
        open_source("sim://arm?no_such_option=1")


@pytest.mark.parametrize("fmt", ["marg", "marr", "motioncal", "motioncal-uni", "ximu3", "ximu3-binary"])
def test_virtual_board_command_serves_every_format(fmt, tmp_path):
    """The virtual board CLI on a pty (stable symlink) read back with auto-detection."""
    import subprocess
    import sys

    link = str(tmp_path / "ttyV0")
    proc = subprocess.Popen([sys.executable, "-m", "agof_viz.sources.virtual_board", "--format", fmt,
                             "--link", link, "--seconds", "20", "--rate", "100"],
                            stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert "virtual board" in line and link in line
        src = open_source(link)  # format auto
        got = collect(src, 150, 10.0)
        stats = src.stats
        src.close()
    finally:
        proc.terminate()
        proc.wait(10)
    assert len(got) >= 150
    assert stats.format == ("marg" if fmt.startswith("mar") else fmt.split("-")[0])
    sensors = {s.sensor for s in got}
    assert sensors == ({0, 1} if fmt.startswith("mar") else {0})
    s = got[-1]
    assert 5.0 < np.linalg.norm(s.acc) < 20.0  # about 1 g: units converted at the edge


def test_virtual_board_over_tcp():
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "agof_viz.sources.virtual_board", "--tcp", "0",
                             "--seconds", "20"], stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        url = line.split(" on ")[1].split()[0]
        assert url.startswith("socket://127.0.0.1:")
        src = open_source(url)
        got = collect(src, 100, 10.0)
        src.close()
    finally:
        proc.terminate()
        proc.wait(10)
    assert len(got) >= 100


def test_saved_calibration_applied_by_sensor_name(tmp_path):
    """Calibrations saved per sensor are found by the sensor's name and applied at the source edge."""
    from agof_viz.calibration import SensorCalibration, load_calibrations

    cal = SensorCalibration("forearm").with_gyr_bias(np.array([0.01, -0.02, 0.03]))
    cal.save(tmp_path)
    loaded = load_calibrations(tmp_path)
    with open_source("sim://arm?noise=false&speed=0", calibrations=loaded) as src:
        raw = open_source("sim://arm?noise=false&speed=0")
        got, ref = [], []
        for s in src:
            got.append(s)
            if len(got) >= 10:
                break
        for s in raw:
            ref.append(s)
            if len(ref) >= 10:
                break
        raw.close()
    for g, r in zip(got, ref, strict=True):
        if g.sensor == 1:
            assert np.allclose(np.subtract(r.gyr, g.gyr), [0.01, -0.02, 0.03], atol=1e-12)
        else:
            assert g.gyr == r.gyr


def test_margsample_lives_in_core_and_is_reexported():
    from agof_viz import core
    from agof_viz.sources import base

    assert MargSample is base.MargSample is core.MargSample
    assert (core.UPPER, core.FORE) == (0, 1)


def test_a_board_encoder_for_one_sensor_serves_that_sensor_alone_in_every_format():
    """``--sensor 1``: one board of a two-board rig sends the forearm's records only (and names only it)."""
    samples = two_sensor_samples(20, 100.0)
    marg = b"".join(board_lines(samples, BoardEncoder("marg", sensor=1)))
    records = [ln for ln in marg.decode().splitlines() if ln.startswith("$MARG")]
    assert len(records) == 20 and all(ln.split(",")[1] == "1" for ln in records)
    assert "#SENSOR 1 name=forearm" in marg.decode() and "#SENSOR 0" not in marg.decode()
    for fmt in ("ximu3", "ximu3-binary"):
        out = [BoardEncoder(fmt, sensor=1).encode(s) for s in samples]
        assert [bool(b) for b in out] == [s.sensor == 1 for s in samples], fmt


def _board(*args: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-m", "agof_viz.sources.virtual_board", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert "virtual board" in proc.stdout.readline()  # type: ignore[union-attr]
    return proc


@pytest.mark.slow
def test_two_virtual_boards_with_one_sensor_each_make_the_two_board_source(tmp_path):
    """The README's recipe without hardware: two boards (``--sensor 0``, ``--sensor 1``) on two links, read
    as ``launch.py --port A --port B`` reads them: upper arm and forearm, each from its own board."""
    links = [str(tmp_path / "ttyV0"), str(tmp_path / "ttyV1")]
    procs = [_board("--sensor", "0", "--link", links[0], "--seconds", "20"),
             _board("--sensor", "1", "--format", "motioncal", "--link", links[1], "--seconds", "20")]
    try:
        src = open_source(links)
        got: list[MargSample] = []
        end = time.monotonic() + 20.0  # each board from its own start on: until both have sent 100
        while min(sum(x.sensor == k for x in got) for k in (0, 1)) <= 100 and time.monotonic() < end:
            got.extend(src.read(timeout=0.1))
        stats = src.stats
        procs[1].terminate()  # the forearm's board goes: the upper arm's streams on, and the state says so
        procs[1].wait(10)
        gone = lambda: src.read(timeout=0.05) is not None and src.stats.boards[1][1] != "connected"  # noqa: E731
        assert wait_until(gone, 20.0)
        boards = src.stats.boards
        src.close()
    finally:
        for p in procs:
            p.terminate()
            p.wait(10)
    assert boards[0] == (links[0], "connected") and boards[1][1] in ("disconnected", "connecting"), boards
    counts = [sum(s.sensor == k for s in got) for k in (0, 1)]
    assert min(counts) > 100, counts
    assert stats.format == "marg+motioncal"  # each board in its own format, one sensor each
    # named by the order of --port, as the README says (they once read "sensor 0" / "sensor 1" everywhere)
    assert {sid: st.name for sid, st in stats.sensors.items()} == {0: "upper_arm", 1: "forearm"}
    assert stats.boards == ((links[0], "connected"), (links[1], "connected"))  # each board's own state
    assert all(not os.path.lexists(link) for link in links)


@pytest.mark.parametrize("sig", [signal.SIGTERM, pytest.param(signal.SIGINT, marks=pytest.mark.slow)])
def test_a_virtual_board_stopped_by_a_signal_removes_its_link_and_says_so(tmp_path, sig):
    link = tmp_path / "ttyV0"
    proc = _board("--link", str(link))
    assert link.is_symlink() and os.path.exists(link)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0
    assert not os.path.lexists(link)  # no dangling link left for the next launch.py --port
    assert err.strip().splitlines() == [f"virtual board stopped ({sig.name}); removed link {link}; "
                                        f"{err.split('; ')[-1].strip()}"]
    assert err.strip().endswith("bytes found no reader")
