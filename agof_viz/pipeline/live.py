"""A live run: samples from a source (a board, the simulator, a file streamed like a board) through one
AGOF per sensor, the elbow constraint and the limb, to the frame the scene reads and the recorder.

    source ──MargSample──▶ one AGOF per sensor ──▶ Elbow ──▶ LimbCalibration ──▶ Frame / recorder
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from agof_viz import quaternion as qt
from agof_viz import validity
from agof_viz.core import FORE, UPPER, MargSample
from agof_viz.filters.agof import Agof, AgofParams
from agof_viz.filters.streaming import StreamingFilter
from agof_viz.joints import Joint, JointTracker, joint_quat
from agof_viz.limb import LimbCalibration, facing_of
from agof_viz.pipeline.elbow import Elbow, LimbCalibrator
from agof_viz.pipeline.jobs import NPoseJob
from agof_viz.pipeline.run import (
    COMPARE_LABELS,
    COMPARE_MODES,
    FloatArray,
    Run,
    RunContext,
    TimeBase,
)
from agof_viz.pipeline.views import Frame, History, JointView, SensorView, pose_row, uncalibrated_arm
from agof_viz.sources.source import SourceStats, ThreadedSource
from agof_viz.validity import Reason

NAMES_REFRESH = 1.0  # s of clock time between two reads of the source's sensor names
STALE_REFRESH = 0.1
"""s of clock time between two frames while a sensor sends nothing (its age, and the angles' validity, move
on without samples)."""


class LiveRun(Run):
    """One run on a live source (``source`` None: nothing connected, or it would not open)."""

    def __init__(self, ctx: RunContext, run_id: int, source: ThreadedSource | None, auto: bool,
                 kept: LimbCalibration | None = None) -> None:
        super().__init__(ctx, run_id)
        self._source = source
        self.filters: dict[int, Agof] = {}
        self.joint_frames: dict[int, Agof] = {}
        """Per sensor that has used its magnetometer since its filter started: the same filter without it,
        the frame the elbow constraint works in (its heading does not wander with the field; the norths
        are measured from the filters above: :meth:`JointTracker.update`)."""
        self._joint_own = False  # the elbow's tracker works in joint_frames
        self.compare: dict[int, StreamingFilter] = {}  # the A/B comparison per sensor, same samples
        self.latest: dict[int, MargSample] = {}
        self._arrived: dict[int, float] = {}  # per sensor, the clock when its last sample was processed
        self._stale_shown = -math.inf  # the clock when a frame last showed a silent sensor's age
        self._mag_seen: set[int] = set()  # sensors that gave a magnetometer reading this run
        self.time = TimeBase()
        self.elbow = Elbow()
        self.arm = LimbCalibrator(ctx.arm, kept, auto)
        self._names_read = -math.inf
        self.hist = History()
        self.processed = 0
        self._arrival_wall = 0.0
        self._frame: Frame | None = None

    # --- what it is ---------------------------------------------------------------------------------
    def what(self) -> str | None:
        return None if self._source is None else self._source.url

    @property
    def source(self) -> ThreadedSource | None:
        return self._source

    def sensor_names(self) -> dict[int, str]:
        src = self._source
        if src is not None:
            self.names.update({sid: st.name for sid, st in src.stats.sensors.items()})
            self._names_read = self.ctx.clock()
        return dict(self.names)

    def close(self) -> None:
        if self._source is not None:
            self._source.close()

    def changed(self) -> None:
        """What the frame shows has changed: built again when next read."""
        self._frame = None
        self.ctx.changed()

    # --- the thread's turn ---------------------------------------------------------------------------
    def step(self, elapsed: float, stop: threading.Event) -> None:
        if self._source is None:
            stop.wait(0.05)
            return
        batch = self._source.read(timeout=0.02)
        if batch:
            with self.ctx.lock:
                self._process(batch)
        else:
            self._silent(self.ctx.clock())

    def _clock_ages(self) -> bool:
        """A silent sensor ages on the clock only while more may come (not once a file or a finite
        simulator has ended: its last samples are the data, not a lost sensor)."""
        src = self._source
        return src is not None and src.stats.state not in ("finished", "closed")

    def _ages(self, now: float) -> dict[int, float]:
        """Per sensor, s since its last sample: on sample time, how far the newest sample of any sensor is
        ahead of it; on the clock, how long ago its last sample came (when no sample comes at all)."""
        newest = max((s.t for s in self.latest.values()), default=math.nan)
        clock = self._clock_ages()
        out = {}
        for sid, s in self.latest.items():
            age = newest - s.t
            if clock and sid in self._arrived:
                age = max(age, now - self._arrived[sid])
            out[sid] = age
        return out

    def _silent(self, now: float) -> None:
        """No batch: while a sensor is silent for longer than ``stale_after``, a new frame every
        :data:`STALE_REFRESH` s (its age grows, its angles go invalid without a sample to trigger it)."""
        if now - self._stale_shown < STALE_REFRESH or not self._arrived or not self._clock_ages():
            return
        if any(now - t > self.ctx.stale_after for t in self._arrived.values()):
            with self.ctx.lock:
                self._stale_shown = now
                self.changed()

    def _process(self, batch: list[MargSample]) -> None:
        """Filter every sample, pose the arm once per forearm sample (vectorised over the batch), record,
        and build the frame the scene reads."""
        ctx, rec = self.ctx, self.ctx.recorder
        wall = time.time()
        now = ctx.clock()
        if any(s.sensor not in self.names for s in batch) or now - self._names_read > NAMES_REFRESH:
            self.sensor_names()
        for s in batch:
            self.time.sample(s.t)
            prev = self.latest.get(s.sensor)
            f = self.filters.get(s.sensor)
            if f is None:
                f = self.filters[s.sensor] = Agof(ctx.params.live.of(s.sensor))
            mag = s.mag if ctx.use_mag else None
            if mag is not None:
                self._mag_seen.add(s.sensor)
            f.update(s.t, s.gyr, s.acc, mag)
            own = self.joint_frames.get(s.sensor)
            if own is None and mag is not None:
                own = self.joint_frames[s.sensor] = Agof(ctx.params.live.of(s.sensor))
            if own is not None:
                own.update(s.t, s.gyr, s.acc, None)
            if ctx.compare is not None:
                c = self.compare.get(s.sensor)
                if c is None:
                    c = self.compare[s.sensor] = COMPARE_MODES[ctx.compare]()
                c.update(s.t, s.gyr, s.acc, mag)
            self.latest[s.sensor] = s
            q_arm = f.quat
            if s.sensor == FORE:
                q_arm = self._joint_sample(s, f, prev is not None and s.t - prev.t > ctx.stale_after)
            if rec.active:
                rec.sample(s, f.quat, f.bias, f.acc_rejected, f.mag_rejected, self._params_in_force,
                           self.sensor_names)
            if self.arm.auto and self.arm.job is None:
                self._auto_calibration(s.t)
            if self.arm.job is not None and s.sensor in (UPPER, FORE):
                self._npose_sample(s, f.quat, now)
            if self.sensor_job is not None and s.sensor == self.sensor_job.sensor:
                self.sensor_calibration_sample(s, now)
            cal = self.arm.value
            if s.sensor == FORE and rec.started and cal is not None and UPPER in self.filters:
                upper_lost = s.t - self.latest[UPPER].t > ctx.stale_after
                rec.arm(s.t, self.filters[UPPER].quat, q_arm, cal,
                        (upper_lost, self._joint_flags(), not self.arm.waits(self.elbow.tracker)))
            if self.hist.due(s.t) and s.sensor == max(self.latest):
                jv = self._joint_state()
                row = None if jv is None else (*q_arm.tolist(), math.radians(jv.sigma_deg),
                                               math.radians(jv.correction_deg))
                self.hist.add(s.t, self.filters, self.latest, row)
        self.processed += len(batch)
        self._arrival_wall = wall
        self._arrived.update(dict.fromkeys({s.sensor for s in batch}, now))
        rec.pose_arm()  # one angle row per forearm sample of the session, posed in one call per batch
        self.changed()  # the frame is built when the scene asks, ≤ 60 times a second

    def _params_in_force(self) -> tuple[AgofParams, dict[int, AgofParams]]:
        live = self.ctx.params.live
        return live.base, dict(live.own)

    def _joint_flags(self) -> tuple[bool, bool] | None:
        return self.elbow.flags(self.ctx.joint is not None)

    def _joint_state(self) -> JointView | None:
        return self.elbow.state(self.arm.ready(self.elbow.tracker))

    def _joint_sample(self, s: MargSample, fore: Agof, gap: bool = False) -> FloatArray:
        """The forearm's orientation for the arm: through the elbow constraint from the upper arm's newest
        sample and this forearm sample (the tracker of :mod:`agof_viz.joints`, as offline), or the forearm
        filter's own while the constraint is off or either filter is still starting. ``gap``: the forearm
        sent nothing for longer than ``stale_after`` before this sample; that sample, any while the upper
        arm's newest is that old, and the first after it is fresh again reach the tracker as a gap (NaN
        rates, as offline: :meth:`agof_viz.offline.Aligned.gaps`): it does not predict across the
        silence, its uncertainty grows by what may have happened unseen, and it says converged again only
        once its measurements have brought that back down."""
        ctx, el = self.ctx, self.elbow
        up, su = self.filters.get(UPPER), self.latest.get(UPPER)
        if ctx.joint is None or up is None or su is None or not (up.initialised and fore.initialised) \
                or not ctx.joint_ready.is_set():
            el.q = el.view = None
            return fore.quat
        up6, fore6 = self.joint_frames.get(UPPER), self.joint_frames.get(FORE)
        own = up6 is not None and fore6 is not None  # the joint in the 6D frames, the norths from the 9D
        if own and not (up6.initialised and fore6.initialised):
            el.q = el.view = None
            return fore.quat
        if own != self._joint_own:  # frames of another kind (a magnetometer's first reading): afresh
            self._joint_own = own
            el.restart()
        if el.tracker is None:
            both = ctx.use_mag and {UPPER, FORE} <= self._mag_seen
            el.tracker = JointTracker(ctx.joint, magnetometers=both)
            self.arm.forget_derivation()  # derive it again
            self.arm.axis_hint(el.tracker)
        j_up, j_fore = (up6, fore6) if own else (up, fore)
        w_up = np.asarray(su.gyr) - j_up.bias
        held = s.t - su.t > ctx.stale_after
        if gap or held or el.upper_held:
            w_up = np.full(3, math.nan)
        el.upper_held = held
        w_fore = np.asarray(s.gyr) - j_fore.bias
        if own:
            turn, var = el.tracker.step(s.t, w_up, su.acc, up6.quat, w_fore, s.acc, fore6.quat, up.quat,
                                        fore.quat)
        else:
            turn, var = el.tracker.step(s.t, w_up, su.acc, up.quat, w_fore, s.acc, fore.quat)
        q = joint_quat(fore.quat, turn)
        news = el.north_news()
        if news is not None:
            ctx.say(news)
        el.q, el.view = q, None
        el.var, el.turn = var, turn
        if self.arm.basis is not None:
            before = self.arm.value
            line = self.arm.follow(s.t, el)
            if self.arm.value is not before:
                ctx.recorder.sidecar(limb=self.arm.limb())  # a replay calibrates with the latest, the best
            if line is not None:
                ctx.say(line)
        # the arm rests on the constraint's forearm once the limb calibration does too
        return q if self.arm.turn is not None or self.arm.value is None else fore.quat

    def _auto_calibration(self, t: float) -> None:
        """Start the automatic N-pose (simulator, recorder) as soon as both filters are initialised: per
        sample, because a file replayed flat out arrives in one batch."""
        f0, f1 = self.filters.get(UPPER), self.filters.get(FORE)
        if self.arm.value is None and f0 is not None and f1 is not None and f0.initialised \
                and f1.initialised:
            self.arm.job = NPoseJob(t, 1.0, self.ctx.facing, sample_clock=True)
            self.arm.auto = False

    def _npose_sample(self, s: MargSample, quat: FloatArray, now: float) -> None:
        before = self.arm.value
        if not self.arm.npose_sample(s, quat, now, self.elbow.tracker):
            return
        rec = self.ctx.recorder
        if self.arm.value is not before:
            rec.sidecar(sensors={**rec.sensors(), **self.names}, calibrations=self.ctx.calibrations.copy(),
                        limb=self.arm.limb())
        self.ctx.say(self.arm.state)

    # --- requests -------------------------------------------------------------------------------------
    def params_changed(self, params: AgofParams, sensor: int | None) -> None:
        with self.ctx.lock:
            for sid in (list(self.filters) if sensor is None else [sensor]):
                for filters in (self.filters, self.joint_frames):
                    if sid in filters:
                        filters[sid].params = params
        t = max((s.t for s in self.latest.values()), default=None)
        if t is not None:
            self.ctx.recorder.params_changed(t, sensor, params)

    def set_joint(self, joint: Joint | None) -> None:
        self.elbow.restart()
        if joint is None and self.arm.static_again():
            self.ctx.recorder.sidecar(limb=self.arm.limb())
        self.arm.forget_derivation()

    def set_use_magnetometer(self, use: bool) -> None:
        if not use:
            if self.elbow.tracker is not None:
                self.elbow.tracker.magnetometers = False
            self.elbow.view = None
            return
        for f in self.filters.values():
            f.reset()
        self.joint_frames = {}  # made again with the magnetometers' first readings
        self.elbow.restart()
        if self.arm.value is not None:
            self.arm.clear()
            self.arm.auto = self.arm.self_calibrating

    def set_compare(self, mode: str | None) -> None:
        self.compare = {}
        self._frame = None
        super().set_compare(mode)

    def restart_filters(self, sensor: int | None = None) -> None:
        if sensor is None:
            for f in self.filters.values():
                f.reset()
            self.compare = {}  # the comparison restarts with them
            self.joint_frames = {}
        elif sensor in self.filters:
            self.filters[sensor].reset()
            self.compare.pop(sensor, None)
            self.joint_frames.pop(sensor, None)

    def calibrate_npose(self, countdown: float, duration: float, facing: float, at: float | None) -> None:
        if at is None:  # the countdown on the clock (a person counting down), else on sample time
            self.arm.job = NPoseJob(self.ctx.clock() + countdown, duration, facing)
        else:
            start = (self.time.t0 or 0.0) + at + countdown
            self.arm.job = NPoseJob(start, duration, facing, sample_clock=True)
        self.arm.state = f"N-pose in {countdown:.0f} s: get into the pose"
        self.ctx.say(self.arm.state)

    def learned_biases(self) -> dict[int, FloatArray | None]:
        return {sid: (f.bias if f.initialised else None) for sid, f in sorted(self.filters.items())}

    def post_at(self, at: float, apply: Callable[[], None]) -> None:
        self.time.at(at, apply)

    # --- what readers get -----------------------------------------------------------------------------
    def calibration(self) -> LimbCalibration | None:
        return self.arm.value

    @property
    def calibration_state(self) -> str:
        return self.arm.state

    def sensor_ids(self) -> list[int]:
        return list(self.filters)

    def stats(self) -> tuple[SourceStats | None, int]:
        return (self._source.stats if self._source is not None else None), self.processed

    def history(self) -> dict[str, FloatArray]:
        return self.hist.copy(self.arm.value)

    def frame(self, seq: int) -> Frame:
        if self._frame is None:
            self._frame = self._build_frame(seq)
        return self._frame

    def _build_frame(self, seq: int) -> Frame:
        """The scene's view of the newest sample: the limb posed once (and the truth's, where known), each
        angle's validity (:func:`agof_viz.validity.combine`) and each sensor's age."""
        ctx = self.ctx
        ages = self._ages(ctx.clock())
        sensors = {}
        for sid, f in sorted(self.filters.items()):
            s = self.latest.get(sid)
            truth = None if s is None or s.truth is None else np.asarray(s.truth, float)
            q = f.quat
            err = (None if truth is None or not f.initialised
                   else math.degrees(float(qt.angle_between(q, truth))))
            c = self.compare.get(sid) if ctx.compare is not None else None
            cq = c.quat if c is not None and c.initialised else None
            c_deg = None if cq is None else math.degrees(float(qt.angle_between(q, cq)))
            age = ages.get(sid, 0.0)
            sensors[sid] = SensorView(sid, self.sensor_name(sid), s.t if s else math.nan, q, f.bias,
                                      f.acc_rejected, f.mag_rejected, f.initialised, truth, err, cq, c_deg,
                                      age > ctx.stale_after, age, bool(f.at_rest), bool(f.gyr_saturated))
        angles: dict[str, float] = {}
        unrel: dict[str, bool] = {}
        pos: dict[str, FloatArray] = {}
        seg: dict[str, FloatArray] = {}
        truth_pos = None
        compare_pos = compare_seg = None
        valid: dict[str, Reason] = {}
        joint = self._joint_state()
        lost = [v.name for sid, v in sensors.items() if v.stale and sid in (UPPER, FORE)]
        if joint is not None and lost:  # its state is as when the data stopped: no claim about now
            joint = replace(joint, converged=False, sensor_lost=" and ".join(lost))
        cal = self.arm.value
        if UPPER in sensors and FORE in sensors:
            q_up = sensors[UPPER].quat
            q_fore = self.elbow.q if joint is not None else sensors[FORE].quat
            c_up, c_fore = sensors[UPPER].compare, sensors[FORE].compare
            if cal is None:
                pos, seg = uncalibrated_arm(self.arm.arm, q_up, q_fore)
            else:
                limb = cal.limb()
                if c_up is not None and c_fore is not None:
                    _, _, compare_pos, compare_seg = pose_row(limb.pose(c_up, c_fore), 0)
                angles, unrel, pos, seg = pose_row(limb.pose(q_up, q_fore), 0)
                codes = validity.combine(angles, 1, gimbal=unrel, upper_lost=sensors[UPPER].stale,
                                         fore_lost=sensors[FORE].stale, joint=self._joint_flags(),
                                         calibration_ready=not self.arm.waits(self.elbow.tracker))
                valid = {k: v[0] for k, v in codes.items()}
                unrel = {k: v != Reason.OK for k, v in valid.items()}
                t_up, t_fore = sensors[UPPER].truth, sensors[FORE].truth
                if t_up is not None and t_fore is not None:
                    truth_pos = {k: v[0].copy() for k, v in limb.pose(t_up, t_fore).positions.items()}
        return Frame(seq, self.id, max((s.t for s in self.latest.values()), default=math.nan),
                     self._arrival_wall, sensors, cal is not None, pos, seg,
                     truth_pos, angles, unrel, compare_pos, compare_seg,
                     COMPARE_LABELS.get(ctx.compare or "", ""),
                     None if cal is None else facing_of(cal.segments.body), joint, valid)
