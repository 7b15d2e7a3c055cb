"""Record a session without the viewer: ``python -m agof_viz.recordings --source simulator --seconds 10 OUT``.

The same live pipeline as the viewer (source → one AGOF per sensor → limb) writes the five files of a
session (``docs/recording-format.md``) to ``OUT`` (``NAME`` or ``NAME.csv``; a missing folder is created,
as ``python -m agof_viz.export -o`` does).

* ``--source``: ``simulator`` (= ``sim://arm``) or any ``sim://…`` URL, played in real time; a serial
  port or pyserial URL; or a recording FILE, replayed as fast as the data allows (``--speed 0``, the
  default: a recording is converted, not watched) or paced with ``--speed 1``.
* ``--seconds N``: N seconds of *sample* time from the first recorded sample; a file that ends earlier
  stops the recording with it.
* The N-pose calibration happens by itself in the first still second (stand still, arm hanging, palm
  forward), as in the viewer with the simulator; its window is measured in sample time, so a FILE
  replayed flat out is calibrated too. ``--no-calibrate`` turns it off.
* A FILE that is a session keeps its sensor names (from its sidecar) in the new session.
* Never over another session: ``OUT`` is the name the user chose, so one that is taken (any of its files,
  its exports included, exists) is refused with the next free name in the message; ``--next-free`` takes
  that name instead (and says so). The files are created exclusively, so a race cannot overwrite either.

Exit codes, the same convention as ``python -m agof_viz.export``: 0 recorded (also when stopped with
Ctrl-C, or when a FILE ends before ``--seconds``: the session is complete, and the last line says so); 2 a
bad source, output or option, or nothing recorded, with a one-line reason on stderr
(``agof_viz.recordings: …``); 1 only here: the recording stopped early (a full disk, a source that went
silent) and what was written is kept.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

from agof_viz.filters.agof import AgofParams
from agof_viz.limb import UpperLimb
from agof_viz.pipeline import Pipeline, Snapshot
from agof_viz.recordings.format import SessionPaths, free_session, session_paths
from agof_viz.recordings.raw import is_recording_path
from agof_viz.recordings.reader import load_session
from agof_viz.recordings.writer import RecordingInfo
from agof_viz.sources import is_simulator_url
from agof_viz.sources.remap import SensorMapping

POLL = 0.05  # s between looks at the pipeline


class UsageError(Exception):
    """A bad option, source or output: exit code 2 with this message."""


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m agof_viz.recordings",
                                description="Record a session (raw samples, estimates, joint angles, "
                                            "parameters, sidecar) without the viewer.")
    p.add_argument("--source", default="simulator",
                   help="simulator (= sim://arm), a sim://… URL, a serial port or pyserial URL, or a "
                        "recording FILE (.csv, .mat, .hdf5) (default simulator)")
    p.add_argument("--seconds", type=float, required=True, help="seconds of sample time to record")
    p.add_argument("--baud", type=int, default=115200, help="serial baud rate (default 115200)")
    p.add_argument("--format", choices=("auto", "marg", "motioncal", "ximu3"), default="auto",
                   help="serial wire format (default auto)")
    p.add_argument("--facing", type=float, default=0.0,
                   help="compass bearing the subject faces at the N-pose calibration (deg, default 0)")
    p.add_argument("--speed", type=float, default=0.0,
                   help="FILE replay speed: 0 = as fast as the data allows (default), 1 = real time")
    p.add_argument("--no-calibrate", action="store_true", help="no N-pose calibration (no joint angles)")
    p.add_argument("--mode", choices=("recommended", "paper"), default="recommended",
                   help="AGOF mode (default recommended)")
    p.add_argument("--height", type=float, default=1.75, help="body height (m) for segment lengths")
    p.add_argument("--side", choices=("right", "left"), default="right", help="arm side (default right)")
    p.add_argument("--calibration", default="calibration",
                   help="sensor calibrations folder, applied when present (default ./calibration)")
    p.add_argument("--timeout", type=float, default=10.0,
                   help="stop when no sample arrives for this long (s, default 10)")
    p.add_argument("--next-free", action="store_true",
                   help="if OUT is taken, record as the next free name (OUT-2, …) instead of refusing; a "
                        "session is never overwritten")
    p.add_argument("out", metavar="OUT",
                   help="the session: NAME or NAME.csv (writes NAME.csv, NAME.estimates.csv, NAME.angles.csv,"
                        " NAME.params.jsonl, NAME.json)")
    return p


def _source(args: argparse.Namespace) -> tuple[str, dict[str, object], str]:
    """URL, open_source options and kind ('simulator', 'file' or 'port')."""
    text = args.source.strip()
    if not text:
        raise UsageError("--source is empty: simulator, a sim:// URL, a port or a recording file")
    if text in ("simulator", "sim"):
        return "sim://arm", {}, "simulator"
    if is_simulator_url(text):
        return text, {}, "simulator"
    if is_recording_path(text):
        if not Path(text).is_file():
            raise UsageError(f"no such recording: {text}")
        if not args.speed >= 0:
            raise UsageError(f"--speed must be ≥ 0, got {args.speed}")
        options: dict[str, object] = {"speed": args.speed}
        names = _recorded_names(text)
        if names:
            options["mappings"] = {sid: SensorMapping(name=name) for sid, name in names.items()}
        return text, options, "file"
    return text, {"format": args.format, "baud": args.baud}, "port"


def _recorded_names(path: str) -> dict[int, str]:
    """The sensor names a session's sidecar gives its sensors ({} for a plain recording or a BROAD trial)."""
    try:
        return load_session(path, parts=("sidecar",)).sensors
    except (OSError, ValueError):
        return {}


def _output(out: str, next_free: bool) -> tuple[SessionPaths, Path | None]:
    """The session's files (the next free name with ``next_free``, else refused when taken), and the folder
    made for them (None when it existed)."""
    p = Path(out).expanduser()
    if p.is_dir():
        raise UsageError(f"OUT {out} is a folder: give a session name in it, e.g. {p / 'session'}")
    paths = session_paths(p.absolute())
    folder = paths.base.parent
    made = None
    if not folder.exists():
        made = next(f for f in (folder, *folder.parents) if f.parent.exists())  # the top folder made
        try:
            folder.mkdir(parents=True)
        except OSError as exc:
            raise UsageError(f"cannot create folder {folder}: {exc.strerror or exc}") from None
    if not folder.is_dir():
        raise UsageError(f"{folder} is not a folder")
    if not os.access(folder, os.W_OK):
        raise UsageError(f"folder {folder} is not writable")
    taken = paths.taken()
    if taken:
        free = free_session(paths.base)
        if not next_free:
            raise UsageError(f"{taken[0]} exists and a session is never overwritten: choose another name, or "
                             f"pass --next-free to record as {free.base.name}")
        print(f"{paths.base.name} is taken ({taken[0].name} exists): recording as {free.base.name}",
              file=sys.stderr)
        paths = free
    return paths, made


def _new(prev: tuple[str, ...], cur: tuple[str, ...]) -> tuple[str, ...]:
    """Messages in ``cur`` that ``prev`` did not end with (the pipeline keeps the last 8)."""
    for k in range(min(len(prev), len(cur)), 0, -1):
        if prev[-k:] == cur[:k]:
            return cur[k:]
    return cur


def _record(pipeline: Pipeline, url: str, kind: str, timeout: float) -> tuple[int, str]:
    """Wait until the session ends; (exit code, why it ended)."""
    shown: tuple[str, ...] = ()
    last_processed, last_data = 0, time.monotonic()
    while True:
        time.sleep(POLL)
        snap = pipeline.snapshot()
        for m in _new(shown, snap.messages):
            print(f"  {m}", file=sys.stderr, flush=True)
            if m.startswith("cannot record"):
                return 2, m
        shown = snap.messages
        info = pipeline.recording_info()
        st = snap.stats
        if st is None:  # the source could not be opened
            return 2, next((m for m in reversed(snap.messages) if m.startswith("cannot open")),
                           f"cannot open {url}")
        if info is not None and not info.active:  # N seconds recorded, or stopped by an error
            return (1, f"recording stopped: {info.error}") if info.error else (0, "done")
        n = sum(info.samples.values()) if info is not None else 0
        if st.state == "disconnected" and n == 0 and st.last_error:
            return 2, st.last_error  # a port that never opened
        if kind == "file" and st.state == "finished" and snap.processed >= st.received:
            pipeline.stop_recording()  # the file ended, maybe before N seconds
            wait_until_stopped(pipeline)
            return 0, "the file ended"
        now = time.monotonic()
        if snap.processed > last_processed:
            last_processed, last_data = snap.processed, now
        elif now - last_data > timeout:
            pipeline.stop_recording()
            wait_until_stopped(pipeline)
            return (1 if n else 2), f"no samples from {url} for {timeout:g} s"


def wait_until_stopped(pipeline: Pipeline, timeout: float = 5.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        info = pipeline.recording_info()
        if info is None or not info.active:
            return
        time.sleep(POLL)


def _plural(n: int, word: str, words: str = "") -> str:
    return f"{n} {word if n == 1 else words or word + 's'}"


def summary(info: RecordingInfo, url: str) -> str:
    """What was written, file by file."""
    p = info.paths
    per = ", ".join(f"{info.names.get(sid, f'sensor {sid}')} {n}" for sid, n in sorted(info.samples.items()))
    rows = [(p.raw, _plural(sum(info.samples.values()), "sample") + (f" ({per})" if per else "")),
            (p.estimates, _plural(info.estimates, "row")),
            (p.angles, _plural(info.angles, "row")),
            (p.params, _plural(info.params, "entry", "entries")),
            (p.sidecar, "sidecar, " + ("complete" if info.error is None else f"incomplete: {info.error}"))]
    width = max(len(str(f)) for f, _ in rows)
    lines = [f"recorded {info.seconds:.2f} s of sample time from {url}:"]
    lines += [f"  {f!s:<{width}}  {what}" for f, what in rows]
    return "\n".join(lines)


def no_angles_reason(snap: Snapshot, seconds: float) -> str:
    """Why a session has no joint-angle rows: they begin only at the N-pose calibration, which needs the
    filters started (their first still second) and then one more still second in the pose."""
    need = "joint angles begin at the N-pose calibration, after about 2 s of standing still in the N-pose"
    if snap.calibrated:  # the pipeline ran on after the recording and calibrated then
        return (f"no joint angles recorded: the recording ended ({seconds:.2f} s) before the N-pose "
                f"calibration was done; {need} (1 s for the filters to start, 1 s for the pose): record "
                "longer (e.g. --seconds 5), standing in the N-pose at the start")
    state = snap.calibration_state or "no still second in the N-pose"
    return (f"no joint angles recorded: no N-pose calibration in the {seconds:.2f} s recorded ({state}); "
            f"{need}: stand still in the N-pose at the start, or record longer")


def _interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt  # SIGTERM stops as cleanly as Ctrl-C


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        if not (args.seconds > 0 and math.isfinite(args.seconds)):
            raise UsageError(f"--seconds must be a positive number, got {args.seconds}")
        if not args.timeout > 0:
            raise UsageError(f"--timeout must be > 0, got {args.timeout}")
        url, options, kind = _source(args)
        limb = UpperLimb.from_height(args.height, args.side)
        paths, made = _output(args.out, args.next_free)
    except (UsageError, ValueError) as exc:
        print(f"agof_viz.recordings: {exc}", file=sys.stderr)
        return 2
    params = AgofParams.paper() if args.mode == "paper" else AgofParams.recommended()
    auto = not args.no_calibrate
    pipeline = Pipeline(url, params=params, limb=limb, recordings=paths.base.parent,
                        calibrations=args.calibration, auto_calibrate=auto, facing=args.facing,
                        timeline=False, **options)  # type: ignore[arg-type]
    # queued before start: from the first sample on; never over a session made since the check above
    pipeline.record_to(paths.base, seconds=args.seconds, next_free=False)
    print(f"recording {args.seconds:g} s from {url} to {paths.base}.*"
          + ("; N-pose calibration in the first still second" if auto else ""), file=sys.stderr, flush=True)
    main_thread = threading.current_thread() is threading.main_thread()  # signals only go there
    previous = signal.signal(signal.SIGTERM, _interrupt) if main_thread else None
    try:
        pipeline.start()
        code, why = _record(pipeline, url, kind, args.timeout)
    except KeyboardInterrupt:
        code, why = 0, "stopped by the user"
    finally:
        pipeline.close()  # closes the session if it is still open
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    info = pipeline.recording_info()
    if info is None or (code == 2 and not sum(info.samples.values())):
        if info is not None:  # a session without a single sample (a port that never opened): no litter
            for f in info.paths.all():
                f.unlink(missing_ok=True)
        _remove_empty(made)
        print(f"agof_viz.recordings: {why if info is not None else f'nothing recorded ({why})'}",
              file=sys.stderr)
        return 2
    print(summary(info, url))
    if info.angles == 0 and not args.no_calibrate:
        print(no_angles_reason(pipeline.snapshot(history=False), info.seconds))
    if why == "the file ended":  # say it only when it cut the recording short
        short = args.seconds - info.seconds
        if short > _period(info):
            print(f"agof_viz.recordings: the file ended after {info.seconds:.2f} s of the {args.seconds:g} s "
                  "asked for", file=sys.stderr)
    elif code != 0 or why != "done":
        print(f"agof_viz.recordings: {why}", file=sys.stderr)
    return 1 if code == 2 else code


def _period(info: RecordingInfo) -> float:
    """One sample period of the recording (s), from its counts: how far short of ``--seconds`` a file's
    end may fall and still count as the full length."""
    n = max(info.samples.values(), default=0)
    return info.seconds / (n - 1) if n > 1 else 0.0


def _remove_empty(folder: Path | None) -> None:
    """Remove the folders made for a session that recorded nothing (only if still empty)."""
    if folder is None:
        return
    for f in sorted((p for p in folder.rglob("*") if p.is_dir()), key=lambda p: -len(p.parts)):
        try:
            f.rmdir()
        except OSError:
            return
    try:
        folder.rmdir()
    except OSError:
        pass


if __name__ == "__main__":
    sys.exit(main())
