"""The command line behind ``launch.py``: viewer (default), terminal tracking, or the batch demo."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from agof_viz.filters.agof import AgofParams

DEFAULTS = {"host": "127.0.0.1", "http_port": 8080, "baud": 115200, "format": "auto", "mode": "recommended",
            "sim": "sim://arm", "recordings": "recordings", "calibration": "calibration", "facing": 0.0,
            "height": 1.75, "side": "right"}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python launch.py", description=(__doc__ or "").splitlines()[0])
    p.add_argument("--port", help="serial port or pyserial URL (default: the built-in simulator)")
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


def source_url(cfg: dict[str, object]) -> tuple[str, dict[str, object]]:
    if cfg.get("port"):
        return str(cfg["port"]), {"format": cfg["format"], "baud": cfg["baud"]}
    if cfg.get("replay"):
        return str(cfg["replay"]), {}
    return str(cfg["sim"]), {}


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    if args.demo:
        from agof_viz.demo import main as demo

        return demo([])
    cfg = settings(args)
    params = make_params(cfg)
    if args.terminal:
        from agof_viz.live import run_terminal

        return run_terminal(cfg, params, args.seconds)
    return run_viewer(cfg, params, args.seconds)


def run_viewer(cfg: dict[str, object], params: AgofParams, seconds: float = 0.0) -> int:
    from agof_viz.limb import UpperLimb
    from agof_viz.pipeline import Pipeline
    from agof_viz.viewer.app import PortInUseError, ViewerApp

    url, options = source_url(cfg)  # the pipeline loads the saved calibrations itself
    limb = UpperLimb.from_height(float(cfg["height"]), cfg["side"])  # type: ignore[arg-type]
    pipeline = Pipeline(url, params=params, limb=limb, recordings=Path(str(cfg["recordings"])),
                        calibrations=Path(str(cfg["calibration"])), facing=float(cfg["facing"]),
                        **options).start()  # type: ignore[arg-type]
    try:
        app = ViewerApp(pipeline, host=str(cfg["host"]), port=int(cfg["http_port"]),  # type: ignore[call-overload]
                        recordings=Path(str(cfg["recordings"])), calibrations=Path(str(cfg["calibration"])))
    except PortInUseError as exc:
        pipeline.close()
        print(f"agof-viz: {exc}", file=sys.stderr)
        return 2
    print(f"agof-viz viewer on {app.url}  (source {url}; Ctrl-C to stop)", flush=True)
    try:
        end = time.monotonic() + seconds if seconds else None
        while end is None or time.monotonic() < end:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        app.close()
        pipeline.close()
    return 0
