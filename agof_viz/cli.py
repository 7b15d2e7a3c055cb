"""The command line behind ``launch.py``: viewer (default), terminal tracking, or the batch demo."""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from agof_viz import quaternion as qt
from agof_viz.filters.agof import AgofParams
from agof_viz.recordings.format import session_paths
from agof_viz.recordings.raw import BROAD_SUFFIXES, MAGIC, is_recording_path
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
    p.add_argument("--npose-after", type=float, metavar="SECONDS",
                   help="take the N-pose calibration SECONDS into the run (3 s to get into the pose, then "
                        "2 s still), e.g. for boards in --terminal mode")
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
        unknown = set(data) - set(DEFAULTS) - {"port", "replay", "params", "npose_after"}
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
        raw = session_paths(path).raw  # any file of a session replays the session (its raw samples)
        path = raw if raw != path and raw.is_file() else path
        if not is_recording_path(str(path)):
            raise SystemExit(f"cannot replay {path}: not a recording (.csv, .mat, .hdf5, .h5)")
        if not path.is_file():
            raise SystemExit(f"cannot replay {path}: no such file")
        problem = recording_problem(path)
        if problem:
            raise SystemExit(f"cannot replay {path}: {problem}")
        return str(path), {}
    return str(cfg["sim"]), {}


def recording_problem(path: Path) -> str:
    """Why ``path`` cannot be replayed, from its first lines ('' when it looks like a recording), so the
    viewer and ``--terminal`` refuse a bad file before anything starts, with one message."""
    if path.suffix.lower() in BROAD_SUFFIXES:
        return ""  # binary: its reader says what is wrong
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            first = fh.readline().strip()
            rows = [line for line in (fh.readline() for _ in range(64)) if line.strip()
                    and not line.startswith("#")]
    except OSError as exc:
        return exc.strerror or str(exc)
    if first == MAGIC:
        return "" if len(rows) >= 2 else "no samples in it (an agof-viz CSV with only its header)"
    if first.startswith("Time (s)"):  # a Fusion sensor_data.csv
        return "" if rows else "no samples in it (a Fusion CSV with only its header)"
    return ("unknown recording format: expected an agof-viz CSV (first line "
            f"{MAGIC!r}), a Fusion sensor_data.csv or a BROAD .mat/.hdf5")


PREPARING = "preparing the filter (first start only, about a minute)"
"""Said on the terminal while numba compiles the AGOF kernel (a fresh install); the page says the same."""
LOADING = "loading the filter"
"""What the page says while the kernel loads from numba's cache (a second or two)."""

_prepared = threading.Event()
_preparing: threading.Thread | None = None
_prepare_lock = threading.Lock()


def kernel_cached() -> bool:
    """Whether numba's cache holds the kernels :func:`prepare_filter` prepares (then they load in a second
    or two instead of compiling for a minute). Reads numba's cache index of one function per source file
    (an edited file makes all its functions stale together); a numba without such an index counts as not
    cached."""
    from agof_viz.filters.kernel import update_one
    from agof_viz.quaternion import _mul_rows

    try:
        return all(f._cache._cache_file._load_index() for f in (update_one, _mul_rows))  # {}: stale
    except Exception:  # numba internals: only a message depends on it
        return False


def _prepare() -> None:
    """Compile (or load from numba's cache) the kernels the pipeline meets first: both paths of the AGOF
    kernel — the live one, which the pipeline's first sample would otherwise compile while holding the
    pipeline's lock (nothing answered for a minute), and the batch one a replay starts with — and the
    rotation kernels of :mod:`agof_viz.quaternion` (every call reaches them with one signature). numba
    compiles one function at a time, so these must be done before the elbow constraint's kernel starts
    compiling beside the running pipeline (:func:`agof_viz.joints.compiled`), or the pipeline's first
    rotation would wait for it with the pipeline's lock held."""
    from agof_viz.filters.agof import Agof, agof_batch

    try:
        t = np.array([0.0, 0.01])
        gyr, acc, mag = np.zeros((2, 3)), np.array([[0.0, 0.0, 9.81]] * 2), np.array([[0.0, 20.0, -40.0]] * 2)
        f = Agof(AgofParams.recommended())
        for i in range(2):
            f.update(float(t[i]), gyr[i], acc[i], mag[i])
        agof_batch(t, gyr, acc, mag, AgofParams.recommended())
        q = qt.from_rotvec([0.1, 0.2, 0.3])
        qt.multiply(q, q), qt.rotate(q, [1.0, 0.0, 0.0]), qt.rotate_inverse(q, [1.0, 0.0, 0.0])
        qt.from_matrix(np.eye(3))
    finally:
        _prepared.set()  # a kernel that fails to compile fails again, with its reason, in the pipeline


def prepare_filter() -> threading.Event:
    """Set once the kernels of :func:`_prepare` are compiled; the first call starts compiling them in a
    background thread."""
    global _preparing
    with _prepare_lock:
        if _preparing is None:
            _preparing = threading.Thread(target=_prepare, name="agof-compile", daemon=True)
            _preparing.start()
    return _prepared


def _until_ready(ready: threading.Event, compiling: bool, report: Callable[[str], None], end: float | None,
                 stop: threading.Event | None) -> bool:
    """Wait for the filter, saying so when it compiles; False when the user stopped first (Ctrl-C,
    ``--seconds``, ``stop``)."""
    if ready.is_set():
        return True
    start = time.monotonic()
    if compiling:
        report(f"agof-viz: {PREPARING}: numba compiles the filter's kernels once; the source opens when "
               "they are ready, so no sample is lost")
    if not _wait(0.0 if end is None else max(1e-3, end - start),
                 lambda: ready.is_set() or (stop is not None and stop.is_set()), period=0.05):
        return False
    return not (stop is not None and stop.is_set())


def _start_pipeline(cfg: dict[str, object], params: AgofParams, *, timeline: bool) -> Pipeline:
    """The pipeline on the configured source (it loads the saved calibrations itself); SystemExit when the
    source cannot be opened at all."""
    from agof_viz.limb import UpperLimb
    from agof_viz.pipeline import Outcome, Pipeline

    url, options = source_url(cfg)
    limb = UpperLimb.from_height(float(cfg["height"]), cfg["side"])  # type: ignore[arg-type]
    pipeline = Pipeline(url, params=params, limb=limb, recordings=Path(str(cfg["recordings"])),
                        calibrations=Path(str(cfg["calibration"])), facing=float(cfg["facing"]),
                        timeline=timeline, **options).start()  # type: ignore[arg-type]
    snap = pipeline.snapshot(history=False)
    if snap.outcomes.get("source") == Outcome.FAILED:
        pipeline.close()
        raise SystemExit(snap.feedback["source"])
    if cfg.get("npose_after") is not None:
        pipeline.calibrate_npose(at=float(cfg["npose_after"]))  # type: ignore[arg-type]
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


def _wait(seconds: float, tick: Callable[[], bool] | None = None, period: float = 0.2) -> bool:
    """Until Ctrl-C, ``seconds`` (0 = forever), or ``tick`` (called every ``period`` s) says it is done;
    True only in the last case."""
    end = time.monotonic() + seconds if seconds else None
    try:
        while end is None or time.monotonic() < end:
            time.sleep(period)
            if tick is not None and tick():
                return True
    except KeyboardInterrupt:
        pass
    return False


def _source_text(cfg: dict[str, object]) -> str:
    url, _ = source_url(cfg)
    return " + ".join(url) if isinstance(url, list) else url


def run_viewer(cfg: dict[str, object], params: AgofParams, seconds: float = 0.0, *,
               report: Callable[[str], None] | None = None,
               prepare: Callable[[], threading.Event] = prepare_filter,
               stop: threading.Event | None = None) -> int:
    """The viewer: the page is served at once (a "preparing the filter" state on a first start, while numba
    compiles the kernel), then the pipeline opens the source and the page fills in. ``stop`` ends it as
    Ctrl-C does."""
    from agof_viz.viewer.app import PortInUseError, ViewerApp

    say = report or (lambda line: print(line, flush=True))
    text = _source_text(cfg)  # a bad --replay is refused before anything starts
    start = time.monotonic()
    end = start + seconds if seconds else None
    compiling = not kernel_cached()
    ready = prepare()
    try:
        app = ViewerApp(None, host=str(cfg["host"]), port=int(cfg["http_port"]),  # type: ignore[call-overload]
                        notice=PREPARING if compiling else LOADING)
    except PortInUseError as exc:
        raise SystemExit(str(exc)) from exc
    say(f"agof-viz viewer on {app.url}  (source {text}; Ctrl-C to stop)")
    pipeline = None
    try:
        if not _until_ready(ready, compiling, say, end, stop):
            return 0
        pipeline = _start_pipeline(cfg, params, timeline=True)
        app.attach(pipeline)
        if compiling:
            say(f"agof-viz: the filter is ready after {time.monotonic() - start:.0f} s; showing {text}")
        left = 0.0 if end is None else end - time.monotonic()
        if end is None or left > 0:
            _wait(left, None if stop is None else stop.is_set)
    finally:
        app.close()
        if pipeline is not None:
            pipeline.close()
    return 0


def status_line(snap: Snapshot, elapsed: float) -> str:
    """One line of the terminal mode: the source's state, and per sensor its rate (or, once it has sent
    nothing for longer than the pipeline's ``stale_after``, how long: never its old rate), orientation
    (Euler z-y′-x″ of sensor → ENU), rejections and error against truth, then the elbow and, when it is
    not valid, why (:mod:`agof_viz.validity`)."""
    st = snap.stats
    parts = [f"{elapsed:6.1f} s  {st.state if st is not None else 'no source':12s}"]
    if st is not None and len(st.boards) > 1:  # several boards: each one's own state, in --port's order
        parts.append("boards " + ", ".join(f"{url} {state}" for url, state in st.boards))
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
                 report: Callable[[str], None] = print,
                 prepare: Callable[[], threading.Event] = prepare_filter) -> int:
    """``launch.py --terminal``: the live pipeline without a browser, a status line per second; a
    recording streams through the filters as from a board. On a first start it says that it prepares the
    filter, and opens the source once that is done."""
    _source_text(cfg)  # a bad --replay is refused before anything starts
    start = time.monotonic()
    compiling = not kernel_cached()
    if not _until_ready(prepare(), compiling, report, start + seconds if seconds else None, None):
        return 0
    pipeline = _start_pipeline(cfg, params, timeline=False)
    if compiling:
        report(f"agof-viz: the filter is ready after {time.monotonic() - start:.0f} s")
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
