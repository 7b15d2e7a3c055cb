"""The benchmark commands run and write what they print (figures are measured, never asserted)."""

from __future__ import annotations

import json
import subprocess
import sys


def test_speed_bench_writes_every_line_it_prints(tmp_path):
    out = tmp_path / "speed.json"
    proc = subprocess.run(
        [sys.executable, "-m", "agof_viz.bench", "speed", "--samples", "3000", "--update-samples", "500",
         "--repeat", "1", "--json", str(out)],
        capture_output=True, text=True, check=True, timeout=300,
    )
    data = json.loads(out.read_text())
    assert {"agof-batch", "agof-paper-batch", "agof-update"} <= set(data)
    for name, value in data.items():
        assert value > 0
        assert name in proc.stdout
    try:
        import vqf  # noqa: F401
    except ImportError:
        assert "vqf: skipped" in proc.stdout
    else:
        assert {"vqf-batch", "vqf-update"} <= set(data)
        assert "ratio agof-batch / vqf-batch" in proc.stdout


def test_demo_runs():
    proc = subprocess.run([sys.executable, "launch.py", "--demo"], capture_output=True, text=True,
                          check=True, timeout=300)
    assert "AGOF recommended" in proc.stdout and "gyro integration" in proc.stdout


def test_launch_tracks_the_simulator():
    """The README's first command: the simulated arm through the live path, errors against its truth."""
    proc = subprocess.run([sys.executable, "launch.py", "--terminal", "--seconds", "6"], capture_output=True,
                          text=True, check=True, timeout=300)
    lines = [line for line in proc.stdout.splitlines() if "upper_arm" in line and "forearm" in line]
    assert len(lines) >= 2 and all("Hz" in line for line in lines)
    # a second in which a loaded machine delivered no sample has no error to show; most have one
    assert sum("err" in line for line in lines) >= 2, proc.stdout
