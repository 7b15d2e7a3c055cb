"""A timeline run: a recording on the timeline (:class:`~agof_viz.recordings.player.SessionPlayer`), seen
at its playhead in the same form as a live run (frames, history, snapshots).

Why its own kind of run: a timeline has every instant at once, so the sliders re-filter the whole
recording, the comparison is computed over it in the background, and there is nothing to calibrate or
record; the pipeline asks the run and never which kind it is.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from agof_viz import offline
from agof_viz import quaternion as qt
from agof_viz.core import FORE, UPPER
from agof_viz.filters.agof import AgofParams
from agof_viz.joints import Joint
from agof_viz.limb import LimbCalibration, facing_of
from agof_viz.pipeline.run import COMPARE_LABELS, FloatArray, Run, RunContext
from agof_viz.pipeline.views import (
    HISTORY_RATE,
    HISTORY_SECONDS,
    SERIES,
    Frame,
    Outcome,
    SensorView,
    pose_row,
    sensor_series,
    uncalibrated_arm,
)
from agof_viz.recordings.player import SessionPlayer, TimelineView
from agof_viz.recordings.writer import RecordingInfo
from agof_viz.sources.source import SourceStats
from agof_viz.validity import Reason


class TimelineRun(Run):
    """A recording on the timeline, paused at 0: its recorded estimates, else filtered whole with the
    parameters in force; the sliders then show (and change) the recording's own parameters."""

    def __init__(self, ctx: RunContext, run_id: int, player: SessionPlayer,
                 post: Callable[[Callable[[], None]], None], kept: LimbCalibration | None = None) -> None:
        super().__init__(ctx, run_id)
        self.player = player
        self._kept = kept  # the live limb calibration carried over, for the run after this one
        self._post = post  # a request for the pipeline thread (the comparison computed beside it)
        self._frame: tuple[int, Frame] | None = None
        self._state = ""
        self.closed = False
        ctx.params.open_timeline(player.params)

    @classmethod
    def open(cls, ctx: RunContext, run_id: int, url: str, post: Callable[[Callable[[], None]], None],
             kept: LimbCalibration | None = None) -> TimelineRun:
        """The recording at ``url`` on a timeline (ValueError or OSError if it cannot be read)."""
        pl = SessionPlayer(url, ctx.params.live.base, ctx.arm.uncalibrated(), ctx.facing, ctx.joint)
        run = cls(ctx, run_id, pl, post, kept)
        line = (f"opened {pl.path.name} on the timeline: {pl.duration:.1f} s, {len(pl.tracks)} sensor(s), "
                f"ready in {pl.refilter_seconds:.2f} s")
        ctx.say(line)
        ctx.reply("source", Outcome.DONE, line)
        for n in pl.notes:
            ctx.say(n)
        if ctx.compare is not None:
            run.set_compare(ctx.compare)
        return run

    def what(self) -> str | None:
        return self.player.path.name

    def close(self) -> None:
        self.closed = True
        self.ctx.params.close_timeline()  # back to the live settings

    def step(self, elapsed: float, stop: threading.Event) -> None:
        with self.ctx.lock:
            if self.player.playing:
                self.player.advance(elapsed)
                self.ctx.changed()
        stop.wait(1.0 / 120.0)

    # --- requests -------------------------------------------------------------------------------------
    def params_changed(self, params: AgofParams, sensor: int | None) -> None:
        with self.ctx.lock:  # the message with the new estimates: a reader never sees one alone
            seconds = self.player.refilter(params, sensor)
            self.ctx.changed()
            self.ctx.say(f"re-filtered the whole recording in {seconds:.2f} s")

    def set_joint(self, joint: Joint | None) -> None:
        self.player.set_joint(joint)

    def timeline_action(self, action: Callable[[object], None]) -> bool:
        action(self.player)
        return True

    def calibrate_npose(self, countdown: float, duration: float, facing: float, at: float | None) -> None:
        self._state = ("N-pose is for a live source: a replayed recording is calibrated on its recorded "
                       "N-pose (or its first still second)")
        self.ctx.say(self._state)

    def recording_refused(self) -> str | None:
        return "not recording: a replayed recording is already saved; export it instead"

    def export_source(self, info: RecordingInfo | None) -> tuple[Path | None, dict[str, object], str]:
        pl = self.player
        options: dict[str, object] = {}
        shown = list(self.ctx.params.current.of(sid) for sid in pl.tracks)
        if shown and all(p == shown[0] for p in shown) and not all(e.recorded for e in pl.estimates.values()):
            options["params"] = shown[0]  # what the timeline shows, not what was recorded
        return pl.path, options, ""

    def set_compare(self, mode: str | None) -> None:
        """The comparison over the whole replayed recording, in batch (``offline.estimate_peer``), beside
        the pipeline thread (Madgwick in Python takes ≈ 0.1 ms a sample); attached by a request once done,
        if the recording and the choice are still the same."""
        ctx, pl = self.ctx, self.player
        with ctx.lock:
            pl.set_compare(None)
            ctx.changed()
        if mode is None:
            ctx.reply("filter", Outcome.DONE, "A/B comparison off")
            return
        label = COMPARE_LABELS[mode]
        ctx.reply("filter", Outcome.WORKING, f"A/B comparison: computing {label} over the recording…")

        def job() -> None:
            start = time.perf_counter()
            try:
                estimates = offline.estimate_peer(pl.trial, mode)
            except Exception as exc:  # whatever went wrong, the answer must not stay "computing…"
                ctx.reply("filter", Outcome.FAILED, f"A/B comparison not computed: {exc}")
                return
            seconds = time.perf_counter() - start

            def attach() -> None:
                if self.closed or ctx.compare != mode:
                    return  # another recording or another choice since
                with ctx.lock:
                    pl.set_compare(mode, estimates)
                    ctx.changed()
                ctx.reply("filter", Outcome.DONE, f"A/B comparison: {label} over the whole recording "
                                    f"(computed in {seconds:.2f} s)")

            self._post(attach)

        threading.Thread(target=job, name="compare", daemon=True).start()

    # --- what readers get -----------------------------------------------------------------------------
    def calibration(self) -> LimbCalibration | None:
        """The live calibration carried over (the recording's own is the player's: ``player.limb``)."""
        return self._kept

    @property
    def calibration_state(self) -> str:
        return self._state

    def sensor_ids(self) -> list[int]:
        return list(self.player.tracks)

    def stats(self) -> tuple[SourceStats | None, int]:
        return None, sum(tr.t.size for tr in self.player.tracks.values())

    def timeline(self) -> TimelineView | None:
        return self.player.timeline()

    def arrival_wall(self, frame: Frame) -> float:
        return time.time()

    def history(self) -> dict[str, FloatArray]:
        return player_history(self.player)

    def frame(self, seq: int) -> Frame:
        if self._frame is None or self._frame[0] != seq:
            self._frame = (seq, _with_player_compare(frame_of_player(self.player, seq, self.id), self.player))
        return self._frame[1]


def frame_of_player(pl: SessionPlayer, seq: int, run: int) -> Frame:
    """The replayed recording at its playhead, in the same form as a live frame."""
    sensors = {}
    for sid, tr in pl.tracks.items():
        i = tr.index(pl.t)
        truth = tr.truth[i].copy() if tr.truth is not None and np.all(np.isfinite(tr.truth[i])) else None
        q = tr.quat[i].copy()
        err = (None if truth is None or not tr.initialised[i]
               else math.degrees(float(qt.angle_between(q, truth))))
        sensors[sid] = SensorView(sid, tr.name, float(tr.t[i]), q, tr.bias[i].copy(),
                                  bool(tr.acc_rejected[i]), bool(tr.mag_rejected[i]), bool(tr.initialised[i]),
                                  truth, err)
    angles: dict[str, float] = {}
    unrel: dict[str, bool] = {}
    pos: dict[str, FloatArray] = {}
    seg: dict[str, FloatArray] = {}
    truth_pos = None
    valid: dict[str, Reason] = {}
    j = pl.limb_index()
    if j is not None and pl.pose is not None:
        angles, unrel, pos, seg = pose_row(pl.pose, j)
        if pl.offline.validity is not None:
            valid = {k: v[j] for k, v in pl.offline.validity.items()}
            unrel = {k: v != Reason.OK for k, v in valid.items()}
        t_up, t_fore = sensors[UPPER].truth, sensors[FORE].truth
        if t_up is not None and t_fore is not None:
            truth_pos = {k: v[0].copy() for k, v in pl.limb.pose(t_up, t_fore).positions.items()}
    elif UPPER in sensors and FORE in sensors:
        pos, seg = uncalibrated_arm(pl.limb, sensors[UPPER].quat, sensors[FORE].quat)
    cal = pl.calibration
    return Frame(seq, run, pl.t, time.time(), sensors, cal is not None, pos, seg, truth_pos, angles, unrel,
                 facing=None if cal is None else facing_of(cal.body), validity=valid)


def player_history(pl: SessionPlayer) -> dict[str, FloatArray]:
    """The plots' last 10 s before the playhead, at ≤ 100 Hz, with the keys of a live history."""
    out: dict[str, FloatArray] = {}
    ref = pl.tracks.get(FORE) or next(iter(pl.tracks.values()))
    end = ref.index(pl.t) + 1
    start = int(np.searchsorted(ref.t, pl.t - HISTORY_SECONDS, side="left"))
    period = float(np.median(np.diff(ref.t))) if ref.t.size > 1 else 1.0
    idx = np.arange(start, end, max(1, round(1.0 / (HISTORY_RATE * max(period, 1e-9)))))
    if not idx.size:
        return out
    t = ref.t[idx]
    out["t"] = t
    j = pl.limb_index()
    for name in SERIES:
        values = np.full(idx.size, math.nan)
        if j is not None and pl.pose is not None:
            rows = np.clip(np.searchsorted(pl.pose_t, t, side="right") - 1, 0, pl.pose_t.size - 1)
            values = np.where(pl.pose.unreliable.get(name, np.zeros(pl.pose_t.size, bool))[rows], math.nan,
                              pl.pose.angles[name][rows])
        out[name] = values
    for sid, tr in pl.tracks.items():
        rows = np.clip(np.searchsorted(tr.t, t, side="right") - 1, 0, tr.t.size - 1)
        c = {"acc_rej": tr.acc_rejected[rows].astype(float), "mag_rej": tr.mag_rejected[rows].astype(float),
             "init": (~tr.initialised[rows]).astype(float)}
        for k, axis in enumerate("xyz"):  # what the recording holds of the tests: the raw samples
            c[f"g{axis}"], c[f"a{axis}"], c[f"m{axis}"] = tr.gyr[rows, k], tr.acc[rows, k], tr.mag[rows, k]
        out.update(sensor_series(sid, tr.quat[rows], tr.bias[rows], c))
    return out


def _with_player_compare(fr: Frame, pl: SessionPlayer) -> Frame:
    """A replay's frame with the comparison computed over the recording (``SessionPlayer.compare``) at
    the playhead, in the fields a live comparison fills; the arm posed with the recording's calibration."""
    if pl.compare_mode is None:
        return fr
    sensors = dict(fr.sensors)
    quats: dict[int, FloatArray] = {}
    for sid, v in fr.sensors.items():
        q = pl.compare_at(sid)
        if q is None:
            continue
        quats[sid] = q
        sensors[sid] = replace(v, compare=q, compare_deg=math.degrees(float(qt.angle_between(v.quat, q))))
    pos = seg = None
    if fr.calibrated and UPPER in quats and FORE in quats:
        _, _, pos, seg = pose_row(pl.limb.pose(quats[UPPER], quats[FORE]), 0)
    return replace(fr, sensors=sensors, compare_positions=pos, compare_segments=seg,
                   compare_label=COMPARE_LABELS[pl.compare_mode])
