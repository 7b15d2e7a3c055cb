"""Live tracking in the terminal: a source, one AGOF per sensor, a status line per second.

``python launch.py --terminal``: the whole live path (source thread → filters → consumer) on the
simulator, a serial board or a replayed recording, without a browser.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from agof_viz import quaternion as qt
from agof_viz.calibration import load_calibrations
from agof_viz.filters.agof import Agof, AgofParams
from agof_viz.sources import open_source
from agof_viz.sources.source import ThreadedSource


def saved_calibrations(folder: str | Path) -> dict[str, object] | None:
    """Calibrations saved in ``folder`` (by sensor name), or None when there is no such folder."""
    path = Path(folder)
    return dict(load_calibrations(path)) if path.is_dir() else None


def track(source: ThreadedSource, params: AgofParams, seconds: float = 0.0,
          report: Callable[[str], None] = print) -> dict[int, Agof]:
    """Filter every sample of ``source``; report once a second; stop after ``seconds`` (0 = never)."""
    filters: dict[int, Agof] = {}
    errors: dict[int, list[float]] = {}
    rejected: dict[int, list[int]] = {}
    start = time.monotonic()
    next_report = start + 1.0
    while True:
        batch = source.read(timeout=0.1)
        for s in batch:
            f = filters.get(s.sensor)
            if f is None:
                f = filters[s.sensor] = Agof(params)
                errors[s.sensor], rejected[s.sensor] = [], [0, 0, 0]
            q = f.update(s.t, s.gyr, s.acc, s.mag)
            r = rejected[s.sensor]
            r[0] += 1
            r[1] += f.acc_rejected
            r[2] += f.mag_rejected
            if s.truth is not None and f.initialised:
                errors[s.sensor].append(float(qt.angle_between(q, s.truth)))
        now = time.monotonic()
        if now >= next_report:
            next_report += 1.0
            report(_status(source, filters, errors, rejected, now - start))
            for sid in errors:
                errors[sid].clear()
                rejected[sid] = [0, 0, 0]
        if seconds and now - start >= seconds:
            return filters
        if not batch and source.stats.state in ("finished", "closed"):  # a recording played to its end
            report(_status(source, filters, errors, rejected, now - start))
            return filters


def _status(source: ThreadedSource, filters: dict[int, Agof], errors: dict[int, list[float]],
            rejected: dict[int, list[int]], elapsed: float) -> str:
    stats = source.stats
    parts = [f"{elapsed:6.1f} s  {stats.state:12s}"]
    for sid, sensor in stats.sensors.items():
        f = filters.get(sid)
        text = f"{sensor.name}: {sensor.rate_hz:5.0f} Hz"
        if f is not None:
            yaw, pitch, roll = np.degrees(qt.to_euler_zyx(f.quat))
            text += f" yaw {yaw:7.1f} pitch {pitch:6.1f} roll {roll:7.1f}"
            n, acc_rej, mag_rej = rejected[sid]
            if n:
                text += f" rej acc {100 * acc_rej / n:3.0f}% mag {100 * mag_rej / n:3.0f}%"
            if errors.get(sid):
                text += f" err {math.degrees(float(np.sqrt(np.mean(np.square(errors[sid]))))):5.2f}°"
        if sensor.dropped or sensor.parse_errors or sensor.checksum_errors:
            text += f" (dropped {sensor.dropped}, bad {sensor.parse_errors + sensor.checksum_errors})"
        parts.append(text)
    if stats.last_error and stats.state != "connected":
        parts.append(f"last error: {stats.last_error}")
    return " | ".join(parts)


def run_terminal(cfg: dict[str, object], params: AgofParams, seconds: float = 0.0) -> int:
    """``launch.py --terminal``: track the configured source and print a status line per second."""
    from agof_viz.cli import source_url

    url, options = source_url(cfg)
    source = open_source(url, calibrations=saved_calibrations(str(cfg["calibration"])), **options)  # type: ignore[arg-type]
    print(f"agof-viz: tracking {source.url} with AGOF {cfg['mode']} mode (Ctrl-C to stop)")
    try:
        track(source, params, seconds)
    except KeyboardInterrupt:
        pass
    finally:
        source.close()
    return 0
