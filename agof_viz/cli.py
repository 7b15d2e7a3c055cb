"""The command line behind ``launch.py``: viewer (default), terminal tracking, or the batch demo."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from agof_viz import quaternion as qt
from agof_viz.filters.agof import AgofParams
from agof_viz.sources.files import is_recording_path
from agof_viz.validity import Reason

if TYPE_CHECKING:
    from agof_viz.pipeline import Pipeline, Snapshot

DEFAULTS = {"host": "127.0.0.1", "http_port": 8080, "baud": 115200, "format": "auto", "mode": "recommended",
            "sim": "sim://arm", "recordings": "recordings", "calibration": "calibration", "facing": 0.0,
            "height": 1.75, "side": "right"}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python launch.py", description=(__doc__ or "").splitlines()[0])
    p.add_argument("--port", action="append", metavar="PORT",
                   help="serial port or pyserial URL (default: the built-in simulator); twice for two boards "
                        "of one sensor each, upper arm first (x-IMU3, MotionCal)")
    p.add_argument("--baud", type=int, help="baud rate (default 115200)")
    p.add_argument("--format", choices=("auto", "marg", "motioncal", "ximu3"),
                   help="wire format (default auto)")
    p.add_argument("--replay", metavar="FILE", help="replay a recording (.csv, BROAD .mat/.hdf5)")
    p.add_argument("--sim", help="simulator URL (default sim://arm), e.g. sim://arm?seed=3&rate=100")
    p.add_argument("--host", help="address to serve on (default 127.0.0.1: this machine only)")
    p.add_argument("--http-port", type=int, help="HTTP port of the viewer (default 8080)")
    p.add_argument("--mode", choices=("recommended", "paper"), help="AGOF mode (default recommended)")
    p.add_argument("--config", metavar="FILE", help="JSON file with any of these options as keys "
                   "(command-line options win), plus 'params': {AgofParams fields}")
    p.add_argument("--recordings", help="recordings folder (default ./recordings)")
    p.add_argument("--calibration", help="calibrations folder (default ./calibration)")
    p.add_argument("--facing", type=float, help="compass bearing the subject faces at calibration (deg)")
    p.add_argument("--height", type=float, help="body height in metres for segment lengths (default 1.75)")
    p.add_argument("--side", choices=("right", "left"), help="arm side (default right)")
    p.add_argument("--terminal", action="store_true", help="no browser: print a status line per second")
    p.add_argument("--seconds", type=float, default=0.0, help="stop after N s (default: run until Ctrl-C)")
    p.add_argument("--demo", action="store_true", help="batch demo of the filter on the synthetic scenario")
    return p


def settings(args: argparse.Namespace) -> dict[str, object]:
    """Defaults, then the config file, then the command line."""
    out: dict[str, object] = dict(DEFAULTS)
    if args.config:
        try:
            data = json.loads(Path(args.config).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise SystemExit(f"cannot read config {args.config}: {exc}") from exc
        if not isinstance(data, dict):
            raise SystemExit(f"config {args.config}: expected a JSON object")
        unknown = set(data) - set(DEFAULTS) - {"port", "replay", "params"}
        if unknown:
            raise SystemExit(f"config {args.config}: unknown keys {sorted(unknown)}")
        out.update({k.replace("-", "_"): v for k, v in data.items()})
    for key, value in vars(args).items():
        if value is not None and key not in ("config", "terminal", "demo", "seconds"):
            out[key] = value
    return out


def make_params(cfg: dict[str, object]) -> AgofParams:
    base = AgofParams.paper() if cfg["mode"] == "paper" else AgofParams.recommended()
    changes = cfg.get("params") or {}
    if not isinstance(changes, dict):
        raise SystemExit("config 'params' must be an object of AgofParams fields")
    try:
        return base.replace(**changes)
    except (TypeError, ValueError) as exc:
        raise SystemExit(f"config 'params': {exc}") from exc


def source_url(cfg: dict[str, object]) -> tuple[str | list[str], dict[str, object]]:
    """The source the options name: one or two ports, a recording, or the simulator (SystemExit with a
    one-line reason for a recording that does not exist or is not one, or more than two ports)."""
    ports = cfg.get("port")
    if ports:
        names = [str(p) for p in (ports if isinstance(ports, list) else [ports])]
        if len(names) > 2:
            raise SystemExit(f"at most two ports (upper arm, forearm), got {len(names)}")
        return (names[0] if len(names) == 1 else names), {"format": cfg["format"], "baud": cfg["baud"]}
    if cfg.get("replay"):
        path = Path(str(cfg["replay"]))
        if not is_recording_path(str(path)):
            raise SystemExit(f"cannot replay {path}: not a recording (.csv, .mat, .hdf5, .h5)")
        if not path.is_file():
            raise SystemExit(f"cannot replay {path}: no such file")
        return str(path), {}
    return str(cfg["sim"]), {}


def _start_pipeline(cfg: dict[str, object], params: AgofParams, *, timeline: bool) -> Pipeline:
    """The pipeline on the configured source (it loads the saved calibrations itself); SystemExit when the
    source cannot be opened at all."""
    from agof_viz.limb import UpperLimb
    from agof_viz.pipeline import Pipeline

    url, options = source_url(cfg)
    limb = UpperLimb.from_height(float(cfg["height"]), cfg["side"])  # type: ignore[arg-type]
    pipeline = Pipeline(url, params=params, limb=limb, recordings=Path(str(cfg["recordings"])),
                        calibrations=Path(str(cfg["calibration"])), facing=float(cfg["facing"]),
                        timeline=timeline, **options).start()  # type: ignore[arg-type]
    answer = pipeline.snapshot(history=False).feedback.get("source", "")
    if answer.startswith("cannot open"):
        pipeline.close()
        raise SystemExit(answer)
    return pipeline


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    if args.demo:
        from agof_viz.demo import main as demo

        return demo([])
    try:
        cfg = settings(args)
        params = make_params(cfg)
        if args.terminal:
            return run_terminal(cfg, params, args.seconds)
        return run_viewer(cfg, params, args.seconds)
    except SystemExit as exc:
        if isinstance(exc.code, str):  # a reason: one line on stderr, exit 2
            print(f"agof-viz: {exc.code}", file=sys.stderr)
            return 2
        raise


def _wait(seconds: float, tick: Callable[[], bool] | None = None, period: float = 0.2) -> None:
    """Until Ctrl-C, ``seconds`` (0 = forever), or ``tick`` (called every ``period`` s) says it is done."""
    end = time.monotonic() + seconds if seconds else None
    try:
        while end is None or time.monotonic() < end:
            time.sleep(period)
            if tick is not None and tick():
                return
    except KeyboardInterrupt:
        pass


def run_viewer(cfg: dict[str, object], params: AgofParams, seconds: float = 0.0) -> int:
    from agof_viz.viewer.app import PortInUseError, ViewerApp

    pipeline = _start_pipeline(cfg, params, timeline=True)
    try:
        app = ViewerApp(pipeline, host=str(cfg["host"]), port=int(cfg["http_port"]))  # type: ignore[call-overload]
    except PortInUseError as exc:
        pipeline.close()
        raise SystemExit(str(exc)) from exc
    print(f"agof-viz viewer on {app.url}  (source {pipeline.snapshot(history=False).source_url}; "
          "Ctrl-C to stop)", flush=True)
    try:
        _wait(seconds)
    finally:
        app.close()
        pipeline.close()
    return 0


def status_line(snap: Snapshot, elapsed: float) -> str:
    """One line of the terminal mode: the source's state, and per sensor its rate (or, once it has sent
    nothing for longer than the pipeline's ``stale_after``, how long: never its old rate), orientation
    (Euler z-y′-x″ of sensor → ENU), rejections and error against truth, then the elbow and, when it is
    not valid, why (:mod:`agof_viz.validity`)."""
    st = snap.stats
    parts = [f"{elapsed:6.1f} s  {st.state if st is not None else 'no source':12s}"]
    for sid, view in sorted(snap.sensors.items()):
        sensor = st.sensors.get(sid) if st is not None else None
        if view.stale:
            text = f"{view.name}: stale (no data for {view.age:.1f} s)"
        else:
            text = f"{view.name}: {sensor.rate_hz:5.0f} Hz" if sensor is not None else view.name
        yaw, pitch, roll = np.degrees(qt.to_euler_zyx(view.quat))
        text += f" z-y'-x'' yaw {yaw:7.1f} pitch {pitch:6.1f} roll {roll:7.1f}"
        rejected = [k for k, r in (("acc", view.acc_rejected), ("mag", view.mag_rejected)) if r]
        if rejected:
            text += " rejected " + "+".join(rejected)
        if view.error_deg is not None:
            text += f" err {view.error_deg:5.2f}°"
        if sensor is not None and (sensor.dropped or sensor.parse_errors or sensor.checksum_errors):
            text += f" (dropped {sensor.dropped}, bad {sensor.parse_errors + sensor.checksum_errors})"
        parts.append(text)
    if "elbow_flexion" in snap.angles:
        why = snap.validity.get("elbow_flexion", Reason.OK)
        parts.append(f"elbow flexion (ISB Z-X'-Y'') {snap.angles['elbow_flexion']:6.1f}°"
                     + ("" if why == Reason.OK else f" invalid: {why.value}"))
    if st is not None and st.last_error and st.state != "connected":
        parts.append(f"last error: {st.last_error}")
    return " | ".join(parts)


def run_terminal(cfg: dict[str, object], params: AgofParams, seconds: float = 0.0,
                 report: Callable[[str], None] = print) -> int:
    """``launch.py --terminal``: the live pipeline without a browser, a status line per second; a
    recording streams through the filters as from a board."""
    pipeline = _start_pipeline(cfg, params, timeline=False)
    report(f"agof-viz: tracking {pipeline.snapshot(history=False).source_url} with AGOF {cfg['mode']} mode "
           "(Ctrl-C to stop)")
    start = time.monotonic()
    due = [start + 1.0]

    def tick() -> bool:
        now = time.monotonic()
        if now < due[0]:
            return False
        due[0] += 1.0
        snap = pipeline.snapshot(history=False)
        report(status_line(snap, now - start))
        return snap.stats is not None and snap.stats.state in ("finished", "closed")  # a recording ended

    try:
        _wait(seconds, tick, period=0.05)
    finally:
        pipeline.close()
    return 0
