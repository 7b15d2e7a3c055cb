"""A recording as the offline path (:mod:`agof_viz.offline`) loads it: :func:`load` reads a session (any of
its files, or ``NAME``, through :func:`agof_viz.recordings.reader.load_session`), a plain v1 or Fusion CSV,
a BROAD trial (its one reader, :func:`agof_viz.recordings.raw.read_broad_trial`, with the ``movement``
flags that say which samples BROAD scores) or samples already in memory into a :class:`Trial`: raw samples
per sensor and what the recording says about them (recorded estimates row for row with the raw samples,
parameter changes, the recorded arm and when it was calibrated)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from agof_viz.filters.agof import AgofParams
from agof_viz.limb import STILL_WINDOW, UpperLimb
from agof_viz.recordings.raw import BROAD_SUFFIXES, Recording, SensorArrays, read_broad_trial, sensor_arrays
from agof_viz.recordings.reader import EstimateSeries, ParamsChange, load_session

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.intp]
Schedule = list[tuple[float, AgofParams]]
"""Parameters of one sensor over time: (from when, params); the first entry's time is −inf (from the
start), each later one applies to the samples after its time."""

__all__ = ["Schedule", "Trial", "load"]


@dataclass(frozen=True)
class Trial:
    """A recording as loaded: raw samples per sensor and what the recording says about them."""

    path: Path
    """What was opened."""
    base: Path
    """``NAME`` without suffix: outputs go next to it."""
    kind: str
    """'session' (it has a sidecar or estimates), 'recording' (raw samples only), 'broad' or 'memory'."""
    raw: dict[int, SensorArrays]
    names: dict[int, str] = field(default_factory=dict)
    recorded: dict[int, EstimateSeries] = field(default_factory=dict)
    """The session's estimates as written (earth frame of the parameters in force), row for row with
    ``raw`` (a row present in only one of the two files, e.g. cut by a crash, is left out of both)."""
    params: tuple[ParamsChange, ...] = ()
    """The session's parameter changes (``NAME.params.jsonl``)."""
    limb: UpperLimb | None = None
    """The recorded arm (side, lengths, calibration), when the sidecar has one."""
    npose_window: tuple[float, float] | None = None
    """(t0, t1]: when the subject held the N-pose, if known (a session: the second before its first
    joint-angle row; a benchmark may set the simulator's)."""
    calibrated_at: float | None = None
    """Sample time of the session's first joint-angle row: when the live app calibrated the limb."""
    scored: dict[int, BoolArray] = field(default_factory=dict)
    """Per sensor, the samples a score counts (BROAD: its movement phases); absent: every sample."""
    sidecar: dict[str, Any] = field(default_factory=dict)
    skipped: int = 0
    """Rows that could not be read (a line cut by a crash)."""
    notes: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        return self.base.name

    @property
    def sensors(self) -> list[int]:
        return sorted({*self.raw, *self.recorded})

    @property
    def t0(self) -> float:
        """The trial's time origin: its earliest sample of any sensor (0 for a session, which counts its
        times from its first sample). The timeline's 0 and the exports' (``agof_viz.export``)."""
        firsts = [float(a.t[0]) for a in self.raw.values() if a.t.size]
        firsts += [float(e.t[0]) for e in self.recorded.values() if e.t.size]
        return min(firsts, default=0.0)

    def schedule(self, sensor: int) -> Schedule | None:
        """The recorded parameters of ``sensor`` (None without a params file): those in force at the start
        (a change for all sensors replaces each one's own), then every change at its sample time."""
        if not self.params:
            return None
        t_start = self.params[0].t
        out: Schedule = []
        leading = True
        for c in self.params:
            leading = leading and c.t == t_start
            if c.sensor is not None and c.sensor != sensor:
                continue
            if leading or not out:  # in force from the start (a sensor first named later: from then)
                out[:] = [(-math.inf, c.params)]
            elif out and c.params == out[-1][1]:
                continue
            else:
                out.append((c.t, c.params))
        return out or None


def _pair(a: FloatArray, b: FloatArray) -> tuple[IntArray, IntArray]:
    """Rows of two per-sample files of one sensor that belong together (equal times, in order)."""
    n = min(a.size, b.size)
    if np.array_equal(a[:n], b[:n]):
        return np.arange(n), np.arange(n)
    ia: list[int] = []
    ib: list[int] = []
    j = 0
    for k, tb in enumerate(b.tolist()):  # a row missing on either side: look a little ahead
        hit = np.flatnonzero(a[j:j + 64] == tb)
        if hit.size:
            j += int(hit[0])
            ia.append(j)
            ib.append(k)
            j += 1
    return np.array(ia, dtype=np.intp), np.array(ib, dtype=np.intp)


def _take_raw(a: SensorArrays, rows: IntArray | BoolArray) -> SensorArrays:
    return SensorArrays(a.t[rows], a.gyr[rows], a.acc[rows], a.mag[rows],
                        None if a.truth is None else a.truth[rows])


def _take_est(e: EstimateSeries, rows: IntArray | BoolArray) -> EstimateSeries:
    return EstimateSeries(e.t[rows], e.quat[rows], e.bias[rows], e.acc_rejected[rows], e.mag_rejected[rows])


def _cut(trial: Trial, max_seconds: float) -> Trial:
    """Only the first ``max_seconds`` of sample time (from the earliest sample of any sensor)."""
    end = trial.t0 + max_seconds
    return dataclasses.replace(
        trial, raw={s: _take_raw(a, a.t < end) for s, a in trial.raw.items()},
        recorded={s: _take_est(e, e.t < end) for s, e in trial.recorded.items()},
        scored={s: m[trial.raw[s].t < end] for s, m in trial.scored.items() if s in trial.raw})


def load(source: str | Path | Recording, *, max_seconds: float | None = None) -> Trial:
    """A session, a plain recording, a BROAD trial or samples in memory, as a :class:`Trial` (optionally only
    its first ``max_seconds``). FileNotFoundError when there is nothing; ValueError for an unreadable
    file."""
    if isinstance(source, Recording):
        raw = sensor_arrays(source.samples)
        scored = {0: source.movement} if source.movement is not None and 0 in raw else {}
        path = Path(source.metadata.get("path", "recording"))
        trial = Trial(path, path.with_suffix(""), "memory", raw, scored=scored,
                      skipped=source.skipped_rows)
    elif Path(source).suffix.lower() in BROAD_SUFFIXES:
        p = Path(source)
        if not p.is_file():
            raise FileNotFoundError(f"no such recording: {p}")
        broad = read_broad_trial(p)
        trial = Trial(p, p.with_suffix(""), "broad", {0: broad.arrays}, scored={0: broad.movement})
    else:
        trial = _from_session(Path(source))
    return trial if max_seconds is None else _cut(trial, max_seconds)


def _from_session(path: Path) -> Trial:
    try:
        session = load_session(path)
    except FileNotFoundError as exc:
        if str(exc).startswith("no such recording"):
            raise
        raise FileNotFoundError(f"no such recording: {path} ({exc})") from None
    raw = sensor_arrays(session.samples)
    recorded: dict[int, EstimateSeries] = {}
    notes = list(session.notes)
    for sid, est in session.estimates.items():
        if not est.t.size:
            continue
        if sid not in raw:
            recorded[sid] = est
            continue
        i_raw, i_est = _pair(raw[sid].t, est.t)
        dropped = raw[sid].t.size - i_raw.size + est.t.size - i_est.size
        if dropped:
            notes.append(f"{session.paths.base.name}: sensor {sid}: {dropped} row(s) of the raw samples and "
                         "the estimates have no counterpart in the other file and are left out")
        raw[sid], recorded[sid] = _take_raw(raw[sid], i_raw), _take_est(est, i_est)
    angles_t = session.angles.t[np.isfinite(session.angles.t)]
    calibrated_at = float(angles_t[0]) if angles_t.size else None
    window = None if calibrated_at is None else (calibrated_at - STILL_WINDOW, calibrated_at)
    kind = "session" if session.info or recorded else "recording"
    return Trial(path, session.paths.base, kind, raw, dict(session.sensors), recorded, tuple(session.params),
                 session.limb, window, calibrated_at, {}, dict(session.info), sum(session.skipped.values()),
                 tuple(notes))
