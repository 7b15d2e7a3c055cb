"""Session I/O of the live app: record a run, export a session, take an upload; every file the GUI names
lands in the recordings folder.

Why apart from the thread: these are the app's only writes besides the sensor calibrations, and each has
its own rules (a safe name, never over another session, a full disk that stops the recording and not the
tracking, an export or upload beside the pipeline thread so that the samples never wait for the disk).
"""

from __future__ import annotations

import re
import threading
from pathlib import Path

from agof_viz.pipeline.run import Run, RunContext
from agof_viz.pipeline.views import Outcome
from agof_viz.recordings.format import EXPORT_SUFFIXES, EXPORTS, free_session, session_paths
from agof_viz.recordings.writer import RecordingInfo

__all__ = ["UPLOAD_MAX", "UPLOAD_SUFFIXES", "SessionIO", "recording_path", "upload_path"]

_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\- ]{0,99}$")
UPLOAD_MAX = 50 * 1024 * 1024
"""Bytes: the largest recording the viewer takes as an upload (a browser upload is for small files)."""
UPLOAD_SUFFIXES = (".csv", ".mat", ".hdf5", ".h5")


def _check_stem(stem: str, name: str) -> None:
    """The one rule for a file name the GUI gives: a safe stem (letters, digits, spaces, '-', '_', '.'; no
    folders, no '..') that does not end like a session's own files; ValueError naming ``name`` if not."""
    if not stem or "/" in stem or "\\" in stem or ".." in stem or not _SAFE_NAME.match(stem):
        raise ValueError(f"file name {name!r} not allowed: use letters, digits, spaces, '-', '_' or '.', "
                         "no folders (recordings always go into the recordings folder)")
    if stem.lower().endswith((".estimates", ".angles")):  # would read as another session's file
        raise ValueError(f"file name {name!r} not allowed: it ends like a session's own files "
                         "(.estimates, .angles)")


def recording_path(folder: Path, name: str) -> Path:
    """Where a recording called ``name`` goes (its raw ``.csv``; the session's other files sit beside it):
    always inside ``folder`` (or ValueError saying why)."""
    base = name.strip()
    if base.lower().endswith(".csv"):
        base = base[:-4]
    _check_stem(base, name)
    path = (folder / f"{base}.csv").resolve()
    if path.parent != folder.resolve():
        raise ValueError(f"file name {name!r} would leave the recordings folder")
    return path


def upload_path(folder: Path, name: str) -> Path:
    """Where an uploaded recording called ``name`` goes: inside ``folder``, under the name's own safe stem
    and suffix (one of ``UPLOAD_SUFFIXES``), never over an existing file (``name-1.csv``, … instead); a
    ValueError says why a name is refused."""
    base = Path(name.strip().replace("\\", "/")).name  # a browser may send a path: keep the file name
    stem, suffix = Path(base).stem, Path(base).suffix.lower()
    if suffix not in UPLOAD_SUFFIXES:
        raise ValueError(f"{name!r} is not a recording ({', '.join(UPLOAD_SUFFIXES)})")
    _check_stem(stem, name)
    root = folder.resolve()
    path, k = root / f"{stem}{suffix}", 0
    while path.exists():
        k += 1
        path = root / f"{stem}-{k}{suffix}"
    if path.parent != root:
        raise ValueError(f"file name {name!r} would leave the recordings folder")
    return path


class SessionIO:
    """Recording, export and upload for the pipeline; the recording and export methods run on the
    pipeline thread, with the run they concern."""

    def __init__(self, ctx: RunContext, recordings: str | Path) -> None:
        self._ctx = ctx
        self.recordings = Path(recordings)
        self._uploaded: str | None = None
        self._upload_lock = threading.Lock()

    # --- recording ----------------------------------------------------------------------------------
    def start_path(self, name: str) -> Path:
        """The raw ``.csv`` a GUI recording called ``name`` goes to (ValueError for a bad name)."""
        return recording_path(self.recordings, name)

    @staticmethod
    def raw_path(path: str | Path) -> Path:
        """The raw ``.csv`` of a session named on the command line (``NAME`` or one of its files)."""
        return session_paths(Path(path).expanduser().absolute()).raw

    @staticmethod
    def free(raw: Path) -> Path:
        """The raw ``.csv`` a new session at ``raw`` gets (the next free name)."""
        return free_session(raw).raw

    def record(self, run: Run, path: Path, source: str, *, mkdir: bool = False, seconds: float | None = None,
               next_free: bool = True) -> None:
        """Start the session at ``path`` for ``run`` (or say why not)."""
        ctx = self._ctx
        text = run.recording_refused()
        outcome = Outcome.REFUSED
        if text is None:
            try:
                if mkdir:
                    self.recordings.mkdir(parents=True, exist_ok=True)
                text = ctx.recorder.start(path, source=source, sensors=run.sensor_names(),
                                          calibrations=ctx.calibrations.copy(), limb=run.limb(),
                                          seconds=seconds, next_free=next_free)
            except OSError as exc:
                text = f"cannot record: {exc}"
            outcome = Outcome.DONE if ctx.recorder.active else Outcome.FAILED
        ctx.reply("recording", outcome, text)
        ctx.say(text)

    def stop(self, run: Run, reason: str = "") -> bool:
        """Close the session in progress with ``run``'s names, calibrations and limb (False: none)."""
        ctx, rec = self._ctx, self._ctx.recorder
        stopped = rec.stop(reason, sensors={**rec.sensors(), **run.sensor_names()},
                           calibrations=ctx.calibrations.copy(), limb=run.limb())
        if stopped:
            info = rec.info()
            saved = f"Saved {info.paths.raw.name}" if info is not None else "Saved."
            ctx.reply("recording", Outcome.DONE, saved + (f" ({reason})" if reason else ""))
        return stopped

    def info(self) -> RecordingInfo | None:
        return self._ctx.recorder.info()

    # --- export ---------------------------------------------------------------------------------------
    def export(self, run: Run, to: str, units: str) -> None:
        """Export what ``run`` offers (its recording on the timeline, else the last one recorded) beside
        the pipeline thread; the answer in ``feedback['export']``."""
        from agof_viz.export import export_session

        reply = self._ctx.reply
        source, options, refused = run.export_source(self.info())
        if source is None:
            reply("export", Outcome.REFUSED, refused)
            return
        folder = self.recordings.resolve()
        out: Path | None = None if source.resolve().parent == folder else folder / EXPORTS  # exports/ there
        if out is not None and to == "opensense":  # a folder of its own, inside exports/ all the same
            out = out / (source.with_suffix("").name + EXPORT_SUFFIXES[to])
        reply("export", Outcome.WORKING, f"Exporting {source.name} as {to}…")

        def job() -> None:
            notes: list[str] = []
            try:
                (folder / EXPORTS).mkdir(parents=True, exist_ok=True)
                path = export_session(source, to, out, units=units, log=notes.append,  # type: ignore[arg-type]
                                      **options)  # type: ignore[arg-type]
            except Exception as exc:  # whatever went wrong, the answer must not stay "Exporting…"
                reply("export", Outcome.FAILED, f"Not exported: {exc}")
                return
            reply("export", Outcome.DONE, f"Exported {path.name} into {path.parent}."
                  + "".join(f" {n}" for n in notes[-3:]))

        threading.Thread(target=job, name="export", daemon=True).start()

    # --- upload ---------------------------------------------------------------------------------------
    def upload(self, name: str, content: bytes) -> None:
        """Save an uploaded recording into the recordings folder, beside the pipeline thread; one upload at
        a time, so two of one name never pick the same free name (see :meth:`Pipeline.upload_recording`)."""
        reply = self._ctx.reply

        def job() -> None:
            try:
                if len(content) > UPLOAD_MAX:
                    raise ValueError(f"{len(content) / 1e6:.1f} MB is more than an upload takes "
                                     f"({UPLOAD_MAX / 1e6:.0f} MB): copy it into {self.recordings}")
                if not content:
                    raise ValueError("the file is empty")
                with self._upload_lock:
                    self.recordings.mkdir(parents=True, exist_ok=True)
                    path = upload_path(self.recordings, name)
                    part = path.with_name(path.name + ".part")
                    try:
                        part.write_bytes(content)
                        part.replace(path)
                    finally:
                        part.unlink(missing_ok=True)
            except (ValueError, OSError) as exc:
                reply("source", Outcome.REFUSED, f"Upload refused: {exc}")
                return
            reply("source", Outcome.DONE, f"Uploaded {path.name} ({len(content) / 1e3:.0f} kB) to the "
                  "recordings folder: Connect to replay it")
            with self._ctx.lock:
                self._uploaded = path.name

        threading.Thread(target=job, name="upload", daemon=True).start()

    def uploaded(self) -> str | None:
        with self._ctx.lock:
            return self._uploaded
