"""The first start of a fresh install: how long until the page is served, the filter is ready and the elbow
constraint's kernel is compiled, with an empty numba cache.

Runs ``python launch.py`` of this checkout (the simulator, on ``--http-port``) with ``NUMBA_CACHE_DIR`` set to
a new empty folder, so numba compiles everything as on a fresh clone. The page is polled with HTTP GETs; the
filter is ready when the app prints so; the constraint is compiled when numba's cache holds the joint
kernel's ``_track``. Then the same again on the now-filled cache (a later start). Compile times depend on the
machine's load: report the load average beside them (printed)."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--http-port", type=int, default=8093, help="the viewer's port (default 8093)")
    parser.add_argument("--timeout", type=float, default=400.0, help="give up after (s, default 400)")


def _constraint_cached(cache: Path) -> bool:
    return any("joints" in str(f.parent) for f in cache.rglob("kernel._track-*.nbi"))


def start_once(cache: Path, port: int, timeout: float) -> dict[str, float | None]:
    """One start of the app on ``cache``: seconds until the page answers, the filter is ready (None: the
    app said nothing, as on a cached start) and the constraint's kernel is in the cache."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), PYTHONUNBUFFERED="1")
    t0 = time.monotonic()
    times: dict[str, float | None] = {"page": None, "filter": None, "constraint": None}
    proc = subprocess.Popen([sys.executable, "launch.py", "--http-port", str(port)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            if "the filter is ready" in line:
                times["filter"] = time.monotonic() - t0

    threading.Thread(target=read, daemon=True).start()
    cached_before = _constraint_cached(cache)
    try:
        while time.monotonic() - t0 < timeout and proc.poll() is None:
            if times["page"] is None:
                try:
                    urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=1).read()
                    times["page"] = time.monotonic() - t0
                except OSError:
                    pass
            if times["constraint"] is None and not cached_before and _constraint_cached(cache):
                times["constraint"] = time.monotonic() - t0
            if times["page"] is not None and (cached_before or times["constraint"] is not None):
                break
            time.sleep(0.2)
    finally:
        proc.terminate()
        proc.wait(10)
    return times


def _show(value: float | None) -> str:
    return "—" if value is None else f"{value:.1f} s"


def run(args: argparse.Namespace) -> int:
    print(f"load average {' / '.join(f'{x:.1f}' for x in os.getloadavg())} (1/5/15 min)")
    with tempfile.TemporaryDirectory(prefix="agof-numba-") as folder:
        for name in ("first start (empty numba cache)", "later start (the same cache)"):
            times = start_once(Path(folder), args.http_port, args.timeout)
            line = f"{name}: page served {_show(times['page'])}"
            if times["filter"] is not None or times["constraint"] is not None:
                line += (f", filter ready {_show(times['filter'])}, elbow constraint compiled "
                         f"{_show(times['constraint'])}")
            else:
                line += ", the kernels loaded from the cache (the app says nothing of it)"
            print(line)
    return 0
