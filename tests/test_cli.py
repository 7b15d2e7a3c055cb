"""launch.py's command line: sources by name, one-line errors, the terminal mode, the viewer's port."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import urllib.request
from pathlib import Path

import pytest

from agof_viz import cli
from agof_viz.bench.live import free_port
from agof_viz.pipeline import Pipeline
from agof_viz.viewer.app import PortInUseError, check_port_free

ROOT = Path(__file__).resolve().parents[1]


def test_two_ports_make_one_two_board_source_upper_arm_first():
    cfg = cli.settings(cli.parser().parse_args(["--port", "socket://a:1", "--port", "socket://b:2"]))
    url, options = cli.source_url(cfg)
    assert url == ["socket://a:1", "socket://b:2"] and options["format"] == "auto"
    assert cli.source_url(cli.settings(cli.parser().parse_args(["--port", "/dev/ttyX"])))[0] == "/dev/ttyX"
    with pytest.raises(SystemExit, match="at most two ports"):
        cli.source_url(cli.settings(cli.parser().parse_args(["--port", "a", "--port", "b", "--port", "c"])))


@pytest.mark.parametrize("extra", [[], ["--terminal"]])
def test_replaying_a_missing_file_or_a_non_recording_says_so_and_exits_2(tmp_path, capsys, extra):
    assert cli.main(["--replay", str(tmp_path / "missing.csv"), *extra]) == 2
    assert "no such file" in capsys.readouterr().err
    (tmp_path / "notes.txt").write_text("hello")
    assert cli.main(["--replay", str(tmp_path / "notes.txt"), *extra]) == 2
    err = capsys.readouterr().err
    assert "not a recording" in err and err.count("\n") == 1  # one line, no traceback


def test_the_terminal_status_line_names_its_euler_sequence(tmp_path):
    p = Pipeline("sim://arm?seed=1&speed=0&seconds=5", recordings=tmp_path,
                 calibrations=tmp_path / "c").start()
    try:
        from helpers import wait_until

        assert wait_until(lambda: p.snapshot(history=False).calibrated, 30.0)
        line = cli.status_line(p.snapshot(history=False), 5.0)
    finally:
        p.close()
    assert "z-y'-x'' yaw" in line and "ISB Z-X'-Y''" in line and "upper_arm" in line and "err" in line


def test_a_port_left_in_time_wait_is_free_but_a_listener_is_not():
    """Restarting the viewer within a minute once failed: the port check counted TIME_WAIT as in use."""
    port = free_port()
    server = socket.socket()
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind(("127.0.0.1", port))
    server.listen()
    client = socket.create_connection(("127.0.0.1", port))
    conn, _ = server.accept()
    with pytest.raises(PortInUseError):
        check_port_free("127.0.0.1", port)  # a program really listens here
    conn.close()  # the server side closes first: its end of the connection waits in TIME_WAIT
    server.close()
    client.close()
    check_port_free("127.0.0.1", port)


@pytest.mark.slow
def test_the_viewer_prints_one_url(tmp_path):
    port = free_port()
    proc = subprocess.run([sys.executable, "launch.py", "--seconds", "2", "--http-port", str(port),
                           "--recordings", str(tmp_path / "rec"), "--calibration", str(tmp_path / "cal")],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout + proc.stderr
    assert out.count("http://") == 1 and f"http://localhost:{port}" in out, out
    assert "ws://" not in out


# --- first start: the page at once, the filter compiled beside it (issue 20, item 9) -----------------------
def _first_start_cfg(tmp_path, port: int = 0) -> dict[str, object]:
    return cli.settings(cli.parser().parse_args([
        "--http-port", str(port), "--sim", "sim://arm?seed=1&speed=0&seconds=3",
        "--recordings", str(tmp_path / "rec"), "--calibration", str(tmp_path / "cal")]))


class _Viewer:
    """``cli.run_viewer`` in a thread, with a "compile" that ends when the test says so."""

    def __init__(self, tmp_path, monkeypatch) -> None:
        self.compiled = threading.Event()
        self.stop = threading.Event()
        self.lines: list[str] = []
        self.started: list[Pipeline] = []
        self.result: list[int] = []
        monkeypatch.setattr(cli, "kernel_cached", lambda: False)
        real_start = cli._start_pipeline

        def start_pipeline(*args, **kwargs):
            self.started.append(real_start(*args, **kwargs))
            return self.started[-1]

        monkeypatch.setattr(cli, "_start_pipeline", start_pipeline)
        cfg = _first_start_cfg(tmp_path, free_port())
        self.thread = threading.Thread(target=lambda: self.result.append(cli.run_viewer(
            cfg, cli.make_params(cfg), report=self.lines.append, prepare=lambda: self.compiled,
            stop=self.stop)))
        self.thread.start()

    def said(self, text: str, timeout: float = 30.0) -> bool:
        from helpers import wait_until

        return wait_until(lambda: any(text in line for line in self.lines), timeout)

    @property
    def url(self) -> str:
        return next(line.split()[3] for line in self.lines if "viewer on" in line)

    def end(self) -> None:
        self.stop.set()
        self.thread.join(timeout=60)
        assert self.result == [0] and not self.thread.is_alive()


def test_the_viewer_serves_its_page_and_says_so_while_the_filter_compiles(tmp_path, monkeypatch):
    """A fresh clone answered nothing for a minute while numba compiled the kernel: the page must be served
    while the compile is still going (here held back by an event), with the source not yet opened."""
    viewer = _Viewer(tmp_path, monkeypatch)
    try:
        assert viewer.said("preparing the filter"), viewer.lines
        with urllib.request.urlopen(viewer.url, timeout=10) as page:  # served before the kernel is ready
            assert page.status == 200 and b"<html" in page.read().lower()
        assert "(first start only, about a minute)" in "\n".join(viewer.lines)
        assert not viewer.started  # the source waits for the filter: no sample is read, so none is lost
    finally:
        viewer.stop.set()  # stopped (Ctrl-C) while preparing: it ends without opening the source
        viewer.end()
    assert not viewer.started


@pytest.mark.slow
def test_once_the_filter_is_ready_the_viewer_opens_the_source_and_says_so(tmp_path, monkeypatch):
    viewer = _Viewer(tmp_path, monkeypatch)
    try:
        assert viewer.said("preparing the filter"), viewer.lines
        assert not viewer.started
        viewer.compiled.set()
        assert viewer.said("the filter is ready", 60.0), viewer.lines
        assert len(viewer.started) == 1 and "showing sim://arm" in viewer.lines[-1]
        with urllib.request.urlopen(viewer.url, timeout=10) as page:
            assert page.status == 200
    finally:
        viewer.end()


def test_the_page_shows_the_preparing_state_until_a_pipeline_is_attached(tmp_path):
    from agof_viz.viewer.app import ViewerApp

    app = ViewerApp(None, port=free_port(), notice=cli.PREPARING)
    try:
        assert app.preparing and app.notice == "Preparing the filter (first start only, about a minute)"
        with urllib.request.urlopen(app.url, timeout=10) as page:
            assert page.status == 200
        pipeline = Pipeline("sim://arm?seed=1&speed=0&seconds=1", recordings=tmp_path,
                            calibrations=tmp_path / "c").start()
        try:
            app.attach(pipeline)
            assert not app.preparing and app.notice == "" and app.panel is not None
            with pytest.raises(RuntimeError):
                app.attach(pipeline)
        finally:
            app.close()
            pipeline.close()
    finally:
        app.close()


def test_the_terminal_says_it_prepares_the_filter_and_then_tracks(tmp_path, monkeypatch):
    compiled = threading.Event()
    monkeypatch.setattr(cli, "kernel_cached", lambda: False)
    lines: list[str] = []

    def report(line: str) -> None:
        lines.append(line)
        if "preparing the filter" in line:
            compiled.set()  # the compile ends only once the line has been printed

    cfg = _first_start_cfg(tmp_path)
    assert cli.run_terminal(cfg, cli.make_params(cfg), 30.0, report=report, prepare=lambda: compiled) == 0
    assert lines[0].startswith("agof-viz: preparing the filter (first start only, about a minute)")
    assert "the filter is ready" in lines[1] and lines[2].startswith("agof-viz: tracking sim://arm")


def test_a_cached_kernel_says_nothing_about_preparing(tmp_path, monkeypatch):
    monkeypatch.setattr(cli, "kernel_cached", lambda: True)
    lines: list[str] = []
    ready = threading.Event()
    ready.set()
    cfg = _first_start_cfg(tmp_path)
    assert cli.run_terminal(cfg, cli.make_params(cfg), 30.0, report=lines.append, prepare=lambda: ready) == 0
    assert lines[0].startswith("agof-viz: tracking") and not any("preparing" in line for line in lines)


def test_kernel_cached_reads_numbas_index():
    cli.prepare_filter().wait(600)  # compiled (or loaded) here, so numba's cache holds it now
    assert cli.kernel_cached()


# --- messages (issue 20, item 24) ------------------------------------------------------------------------
@pytest.mark.parametrize("extra", [[], ["--terminal"]])
def test_a_file_that_is_no_recording_gets_one_message_in_both_modes(tmp_path, capsys, extra):
    bad = tmp_path / "bad.csv"
    bad.write_text("this,is\nnot,a recording\n")
    common = ["--recordings", str(tmp_path), "--calibration", str(tmp_path / "cal"), *extra]
    assert cli.main(["--replay", str(bad), *common]) == 2
    err = capsys.readouterr().err
    assert err == (f"agof-viz: cannot replay {bad}: unknown recording format: expected an agof-viz CSV "
                   "(first line '# agof-viz recording v1'), a Fusion sensor_data.csv or a BROAD .mat/.hdf5\n")
    header_only = tmp_path / "empty.csv"
    header_only.write_text("# agof-viz recording v1\nsensor,t,gx,gy,gz,ax,ay,az,mx,my,mz\n")
    assert cli.main(["--replay", str(header_only), *common]) == 2
    assert capsys.readouterr().err == (f"agof-viz: cannot replay {header_only}: no samples in it (an "
                                       "agof-viz CSV with only its header)\n")


def test_record_says_why_a_short_session_has_no_joint_angles(tmp_path, capsys):
    from agof_viz.recordings.command import main as record_main

    assert record_main(["--source", "sim://arm?seed=1&speed=0", "--seconds", "1.5", "--calibration",
                        str(tmp_path / "cal"), str(tmp_path / "short")]) == 0
    out = capsys.readouterr().out
    assert "short.angles.csv" in out and "0 rows" in out
    line = next(x for x in out.splitlines() if x.startswith("no joint angles recorded"))
    assert "N-pose calibration" in line and "2 s of standing still" in line and "(N-pose: N-pose" not in line


def test_the_no_angles_reason_tells_a_late_calibration_from_none():
    from types import SimpleNamespace

    from agof_viz.recordings.command import no_angles_reason

    late = no_angles_reason(SimpleNamespace(calibrated=True, calibration_state="N-pose done"), 2.0)  # type: ignore[arg-type]
    assert "ended (2.00 s) before the N-pose calibration was done" in late and "--seconds 5" in late
    none = no_angles_reason(SimpleNamespace(calibrated=False, calibration_state="N-pose: hold still"), 9.0)  # type: ignore[arg-type]
    assert "no N-pose calibration in the 9.00 s recorded (N-pose: hold still)" in none
