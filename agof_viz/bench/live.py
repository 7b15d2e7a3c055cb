"""End-to-end live performance: simulator → pipeline → viser → headless Chromium, per sensor rate.

For each rate the simulated arm streams two sensors into the viewer app (pipeline, viser server, push
thread) in this process. First with no browser attached for ``--idle-seconds`` (what ``python launch.py``
costs while nobody looks: the process's CPU time over that span, all threads), then for ``--seconds``
while a headless Chromium page shows the viewer. Reported: the pipeline thread's CPU share and the whole
process's, samples processed vs produced (a backlog means the pipeline fell behind), and the latency
from a sample's arrival at the pipeline to the browser applying the scene update that carries it (p50,
p95), read from the page's latency probe. Targets: no browser ≤ 25 % of a core at 2 × 100 Hz and ≤ 40 %
at 2 × 1000 Hz; no backlog at 2 × 1000 Hz; p95 latency ≤ 100 ms on this machine. Each rate runs with the
elbow constraint on (the default, ``--joints``) and off, in the same run."""

from __future__ import annotations

import argparse
import json
import socket
import time

import numpy as np

from agof_viz.viewer import browser


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=30.0, help="seconds per rate (default 30)")
    parser.add_argument("--rates", default="100,1000", help="sensor rates in Hz (default 100,1000)")
    parser.add_argument("--idle-seconds", type=float, default=20.0,
                        help="seconds per rate with no browser attached (default 20; 0 skips)")
    parser.add_argument("--json", metavar="FILE", help="write the figures per rate as JSON")
    parser.add_argument("--joints", default="2d,off",
                        help="elbow constraint settings to run, each at every rate (default 2d,off: the "
                             "default and each sensor alone, same run)")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def measure(rate: float, seconds: float, idle_seconds: float = 20.0, joint: str = "2d") -> dict[str, float]:
    """Run one rate with the elbow constraint ``joint`` ('off': each sensor alone); figures as the module
    docstring describes."""
    from agof_viz.pipeline import Pipeline
    from agof_viz.viewer.app import ViewerApp

    setting = None if joint == "off" else joint
    pipeline = Pipeline(f"sim://arm?rate={rate:g}", joint=setting).start()  # type: ignore[arg-type]
    app = ViewerApp(pipeline, port=free_port())
    idle = {"idle_process_cpu_share": float("nan"), "idle_pipeline_cpu_share": float("nan")}
    try:
        if idle_seconds > 0:
            time.sleep(2.0)  # compiled kernels loaded, the filters initialised
            cpu0, proc0, wall0 = pipeline.cpu_seconds, time.process_time(), time.monotonic()
            time.sleep(idle_seconds)
            wall = time.monotonic() - wall0
            idle = {"idle_process_cpu_share": (time.process_time() - proc0) / wall,
                    "idle_pipeline_cpu_share": (pipeline.cpu_seconds - cpu0) / wall}
        with browser.page(app.url, width=640, height=400) as pg:  # software rendering: keep it small
            pg.wait_for_function("() => window.__viserMutable && "
                                 "window.__viserMutable.nodeRefFromName['/latency_probe']", timeout=120_000)
            pg.evaluate(browser.LATENCY_JS)
            time.sleep(1.0)  # let the page settle before counting
            pg.evaluate("window.__agofLatency = []")
            cpu0, proc0, wall0 = pipeline.cpu_seconds, time.process_time(), time.monotonic()
            snap0 = pipeline.snapshot()
            time.sleep(seconds)
            lat = np.array(pg.evaluate("window.__agofLatency"), dtype=float)
            wall = time.monotonic() - wall0
            cpu = pipeline.cpu_seconds - cpu0
            proc = time.process_time() - proc0
            snap = pipeline.snapshot()
    finally:
        app.close()
        pipeline.close()
    produced = snap.stats.received if snap.stats else 0
    return {
        **idle,
        "joint": joint,  # type: ignore[dict-item]
        "rate_hz": rate,
        "seconds": wall,
        "pipeline_cpu_share": cpu / wall,
        "process_cpu_share": proc / wall,
        "produced": float(produced),
        "processed": float(snap.processed),
        "backlog": float(produced - snap.processed),
        "processed_per_s": (snap.processed - snap0.processed) / wall,
        "latency_updates": float(lat.size),
        "latency_p50_ms": float(np.percentile(lat, 50) * 1e3) if lat.size else float("nan"),
        "latency_p95_ms": float(np.percentile(lat, 95) * 1e3) if lat.size else float("nan"),
        "viewer_frames_per_s": app.frames / max(wall, 1e-9),
    }


def run(args: argparse.Namespace) -> int:
    if not browser.available():
        print("live bench: needs Debian's chromium (/usr/bin/chromium) and the playwright package")
        return 1
    results = [measure(float(r), args.seconds, args.idle_seconds, j) for r in args.rates.split(",")
               for j in args.joints.split(",")]
    print(f"Live viewer app, 2 sensors: no browser for {args.idle_seconds:g} s, then a headless browser for "
          f"{args.seconds:g} s, per rate")
    print(f"  {'joint':>5s} {'rate':>9s} {'no browser: process':>20s} {'pipeline':>9s} | "
          f"{'browser: pipeline':>18s} "
          f"{'process':>8s} {'produced':>9s} {'processed':>10s} {'backlog':>8s} {'latency p50':>12s} "
          f"{'p95':>8s} {'updates':>8s}")
    for r in results:
        print(f"  {r['joint']:>5s} {2:d}×{r['rate_hz']:<6.0f}{100 * r['idle_process_cpu_share']:19.1f}% "
              f"{100 * r['idle_pipeline_cpu_share']:8.1f}% | {100 * r['pipeline_cpu_share']:17.1f}% "
              f"{100 * r['process_cpu_share']:7.1f}% {r['produced']:9.0f} {r['processed']:10.0f} "
              f"{r['backlog']:8.0f} {r['latency_p50_ms']:10.1f}ms {r['latency_p95_ms']:6.1f}ms "
              f"{r['latency_updates']:8.0f}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(results, fh, indent=2)
    return 0
