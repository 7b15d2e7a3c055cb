"""launch.py's command line: sources by name, one-line errors, the terminal mode, the viewer's port."""

from __future__ import annotations

import socket
import subprocess
import sys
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


def test_a_csv_that_is_no_recording_is_refused_at_start(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("this,is\nnot,a recording\n")
    assert cli.main(["--replay", str(bad), "--recordings", str(tmp_path), "--calibration",
                     str(tmp_path / "cal")]) == 2
    assert "cannot open" in capsys.readouterr().err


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
