"""The one offline path from a recording to joint angles, shared by the timeline player, the exporter and
the benchmarks::

    load ──▶ estimate ──▶ align ──▶ N-pose ──▶ poses
    (Trial)  (SensorEstimates)  (Aligned)  (NPose)  (LimbPose per aligned row)   — all in :class:`Offline`

* :func:`load` (:mod:`agof_viz.trial`): a session, a plain v1 or Fusion CSV, a BROAD trial or samples
  already in memory, as a :class:`~agof_viz.trial.Trial`.
* :func:`estimate`: per sensor, **the estimates the session recorded** — they are the truth of that
  session — turned into ENU where the parameters in force said NED or NWU. A sensor without recorded
  estimates is filtered here with :func:`agof_batch`, and so is every sensor when re-filtering is asked for
  (``refilter=True``; the player's sliders do that). Re-filtering uses the parameters given, else the
  recorded ones with their changes replayed at their sample times, else the recommended defaults. The
  estimates file has no "initialised" column: for recorded estimates it is found by running the filter's
  initialisation over the raw samples with the recorded parameters (and every row from the recorded limb
  calibration on counts as initialised: the live app calibrates only once both filters are).
* :func:`align`: **one timeline**, the forearm sensor's timestamps (the lowest sensor id's without a
  forearm sensor), from the first moment every sensor has sent a sample to the last sample of the sensor
  that ended first; every other sensor contributes its last sample at or before each time (sample and
  hold, as the live limb does: no interpolation, so a recorded estimate is never altered).
* :func:`npose`: the recorded limb calibration as it is when the estimates are the recorded ones; else a
  new N-pose on the recorded calibration's window (the second before the first joint-angle row, the live
  app's automatic step), facing where the recorded calibration faced; else on the first still second
  (:func:`agof_viz.limb.first_still_window`) with the given facing (default north). Notes say which.
* :func:`assemble` (from estimates on) and :func:`process` (the whole path) give an :class:`Offline`:
  a :class:`~agof_viz.limb.LimbPose` for every aligned row, and ``start``, the first row worth exporting
  (the recorded calibration moment, else the first row with every filter initialised).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz import validity
from agof_viz.calibration import CalibrationError
from agof_viz.core import FORE, UPPER
from agof_viz.filters.agof import Agof, AgofParams, agof_batch, enu_from
from agof_viz.joints import (
    CONVERGED,
    HEADING_DRIFT,
    Joint,
    JointTracker,
    PairResult,
    joint_quat,
    pair_result,
)
from agof_viz.joints.kernel import SEARCHING, TRACKING
from agof_viz.limb import (
    LimbPose,
    SegmentCalibration,
    UpperLimb,
    calibrate_through_joint,
    facing_of,
    first_still_window,
)
from agof_viz.recordings.raw import Recording, SensorArrays
from agof_viz.trial import Schedule, Trial, load

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.intp]
ParamsArg = AgofParams | Mapping[int, AgofParams] | None
"""Parameters to filter with: one set for every sensor, or one per sensor id."""

__all__ = ["Aligned", "NPose", "Offline", "SensorEstimates", "Trial", "align", "angle_validity", "assemble",
           "describe", "describe_params", "estimate", "estimate_peer", "filter_sensor", "load", "npose",
           "process"]


# --- estimate ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SensorEstimates:
    """One sensor's orientation estimates, one row per sample."""

    sensor: int
    t: FloatArray
    quat: FloatArray
    """(N, 4) sensor → ENU, w ≥ 0."""
    bias: FloatArray
    """(N, 3) gyro bias, rad/s."""
    acc_rejected: BoolArray
    mag_rejected: BoolArray
    initialised: BoolArray
    """The filter's initial still window was complete (inferred for recorded estimates, see the module)."""
    params: AgofParams | None
    """The parameters in force at the start (None: recorded without a params file, so unknown)."""
    recorded: bool
    """True: as the session recorded them; False: filtered here."""
    changes: int = 0
    """Parameter changes after the start that these estimates went through."""


def _param_eq(a: AgofParams, b: AgofParams, name: str) -> bool:
    x, y = getattr(a, name), getattr(b, name)
    return x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y))


def describe_params(p: AgofParams, most: int = 6) -> str:
    """``p`` in words: the preset it is closest to and the fields that differ (no '=' or line breaks, so
    it fits a file header)."""
    names = [f.name for f in dataclasses.fields(AgofParams)]
    best = min((("paper", AgofParams.paper()), ("recommended", AgofParams.recommended())),
               key=lambda kv: sum(not _param_eq(p, kv[1], n) for n in names))
    diffs = [f"{n} {getattr(p, n)!r}" for n in names if not _param_eq(p, best[1], n)]
    more = f" and {len(diffs) - most} more" if len(diffs) > most else ""
    return f"AGOF {best[0]} mode" + (f" with {', '.join(diffs[:most])}{more}" if diffs else "")


def describe(estimates: Mapping[int, SensorEstimates]) -> str:
    """Where the estimates come from, in one line: as recorded, or filtered here, and with which
    parameters."""
    parts: list[str] = []
    groups: dict[tuple[bool, str, int], list[int]] = {}
    for sid, e in sorted(estimates.items()):
        params = "parameters not recorded" if e.params is None else describe_params(e.params)
        groups.setdefault((e.recorded, params, e.changes), []).append(sid)
    for (recorded, params, changes), sids in groups.items():
        which = "" if len(groups) == 1 else f"sensor {', '.join(map(str, sids))}: "
        how = "as recorded" if recorded else "filtered here"
        later = f", then {changes} parameter change(s) at their sample times" if changes else ""
        parts.append(f"{which}{how} ({params}{later})")
    return "; ".join(parts)


def _frames_to_enu(t: FloatArray, q: FloatArray, schedule: Schedule) -> FloatArray:
    """Quaternions in the earth frame of the parameters in force on each row, turned into ENU."""
    if all(p.frame == "ENU" for _, p in schedule):
        return q
    which = np.searchsorted(np.array([s for s, _ in schedule]), t, side="left") - 1
    out = q.copy()
    for k, (_, p) in enumerate(schedule):
        rows = which == k
        if p.frame != "ENU" and rows.any():
            out[rows] = qt.canonical(qt.multiply(enu_from(p.frame), q[rows]))
    return out


def filter_sensor(sensor: int, a: SensorArrays, schedule: Schedule | AgofParams) -> SensorEstimates:
    """AGOF over one sensor's samples (the batch kernel; with parameter changes, the same kernel sample by
    sample with each change applied after its time, as the live pipeline did)."""
    sched: Schedule = [(-math.inf, schedule)] if isinstance(schedule, AgofParams) else list(schedule)
    if len(sched) == 1:
        r = agof_batch(a.t, a.gyr, a.acc, a.mag, sched[0][1])
        quat, bias, acc_rej, mag_rej, init = r.quat, r.bias, r.acc_rejected, r.mag_rejected, r.initialised
    else:
        n = a.t.size
        quat, bias = np.empty((n, 4)), np.empty((n, 3))
        acc_rej, mag_rej, init = np.empty(n, bool), np.empty(n, bool), np.empty(n, bool)
        f = Agof(sched[0][1])
        starts = np.array([s for s, _ in sched])
        which = np.searchsorted(starts, a.t, side="left") - 1
        for i in range(n):
            p = sched[int(which[i])][1]
            if p is not f.params:
                f.params = p
            m = a.mag[i]
            quat[i] = f.update(a.t[i], a.gyr[i], a.acc[i], None if np.isnan(m[0]) else m)
            bias[i] = f.bias
            acc_rej[i], mag_rej[i], init[i] = f.acc_rejected, f.mag_rejected, f.initialised
    return SensorEstimates(sensor, a.t, _frames_to_enu(a.t, quat, sched), bias, acc_rej, mag_rej, init,
                           sched[0][1], recorded=False, changes=len(sched) - 1)


def _recorded(trial: Trial, sid: int) -> SensorEstimates:
    e = trial.recorded[sid]
    known = trial.schedule(sid)
    schedule = known or [(-math.inf, AgofParams.recommended())]  # no params file: ENU, the defaults' start
    if sid in trial.raw:  # the flag the estimates file does not have: from the filter's own initialisation
        init = filter_sensor(sid, trial.raw[sid], schedule).initialised.copy()
    else:
        init = np.ones(e.t.size, bool)
    if trial.calibrated_at is not None:
        init |= e.t >= trial.calibrated_at
    return SensorEstimates(sid, e.t, _frames_to_enu(e.t, e.quat, schedule), e.bias, e.acc_rejected,
                           e.mag_rejected, init, None if known is None else schedule[0][1], recorded=True,
                           changes=len(schedule) - 1)


def estimate(trial: Trial, params: ParamsArg = None, *, refilter: bool = False,
             sensors: Sequence[int] | None = None) -> dict[int, SensorEstimates]:
    """Per sensor (all, or ``sensors``): the recorded estimates, unless ``refilter`` or the sensor has none;
    then AGOF over its raw samples with ``params`` (one for all, or per sensor id), else the recorded
    parameters with their changes, else the recommended defaults."""
    out: dict[int, SensorEstimates] = {}
    for sid in sensors if sensors is not None else trial.sensors:
        if sid in trial.recorded and not refilter:
            out[sid] = _recorded(trial, sid)
            continue
        if sid not in trial.raw:
            raise ValueError(f"{trial.name}: sensor {sid} has no raw samples to compute orientations from")
        given = params.get(sid) if isinstance(params, Mapping) else params
        schedule: Schedule | AgofParams = given or trial.schedule(sid) or AgofParams.recommended()
        out[sid] = filter_sensor(sid, trial.raw[sid], schedule)
    if not out:
        raise ValueError(f"{trial.name}: no samples")
    return out


def estimate_peer(trial: Trial, peer: str, *,
                  sensors: Sequence[int] | None = None) -> dict[int, SensorEstimates]:
    """Per sensor with raw samples (all, or ``sensors``): the A/B comparison filter ``peer`` (a key of
    ``agof_viz.filters.streaming.PEERS``: 'paper', 'vqf', 'madgwick') over the whole recording, in its
    batch form, which gives what its streaming form gives live. The paper mode goes through
    :func:`filter_sensor` (bias and rejections included); a peer's bias and rejections are NaN/False and
    its ``params`` None (not AGOF). ValueError for an unknown peer or one whose package is missing."""
    from agof_viz.filters.streaming import PEERS

    if peer not in PEERS:
        raise ValueError(f"unknown comparison {peer!r}: one of {', '.join(PEERS)}")
    p = PEERS[peer]
    if not p.available:
        raise ValueError(f"the {p.label} comparison needs a package that is not installed (the peers extra)")
    out: dict[int, SensorEstimates] = {}
    for sid in sensors if sensors is not None else sorted(trial.raw):
        a = trial.raw.get(sid)
        if a is None:
            continue
        if peer == "paper":
            out[sid] = filter_sensor(sid, a, AgofParams.paper())
            continue
        quat, init = p.batch(a.t, a.gyr, a.acc, a.mag)
        n = a.t.size
        out[sid] = SensorEstimates(sid, a.t, quat, np.full((n, 3), math.nan), np.zeros(n, bool),
                                   np.zeros(n, bool), init, None, recorded=False)
    return out


# --- align -----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Aligned:
    """Every sensor on one timeline (see :func:`align`)."""

    t: FloatArray
    reference: int
    """The sensor whose timestamps ``t`` are."""
    rows: dict[int, IntArray]
    """Per sensor, its row (estimates and raw samples alike) at each time: the last one at or before."""
    quat: dict[int, FloatArray]
    """Per sensor, (N, 4) sensor → ENU at each time."""
    ready: BoolArray
    """Every sensor's filter initialised."""

    def gyr(self, trial: Trial, sensor: int) -> FloatArray | None:
        a = trial.raw.get(sensor)
        return None if a is None else a.gyr[self.rows[sensor]]

    def ages(self, estimates: Mapping[int, SensorEstimates]) -> dict[int, FloatArray]:
        """Per sensor, how old (s) its sample held at each time is (0 for the reference sensor)."""
        return {s: self.t - estimates[s].t[r] for s, r in self.rows.items()}

    def gaps(self, estimates: Mapping[int, SensorEstimates],
             stale_after: float = validity.STALE_AFTER) -> BoolArray:
        """Rows a joint tracker must take as a gap, as the live pipeline does: a sensor's held sample older
        than ``stale_after``, and the first row after a sensor sent nothing for that long (the reference
        sensor's next row, another's first fresh one): the tracker checks its lock again from the next."""
        held = np.logical_or.reduce([age > stale_after for age in self.ages(estimates).values()])
        gap = np.asarray(held, bool).copy()
        gap[1:] |= (np.diff(self.t) > stale_after) | held[:-1]
        return gap


def align(estimates: Mapping[int, SensorEstimates]) -> Aligned:
    """The forearm sensor's timestamps (else the lowest id's) while every sensor has data, each other
    sensor's last sample at or before (ValueError when the sensors do not overlap in time)."""
    sensors = sorted(estimates)
    ref = FORE if FORE in estimates else sensors[0]
    t_ref = estimates[ref].t
    start = max(float(estimates[s].t[0]) for s in sensors)
    end = min(float(estimates[s].t[-1]) for s in sensors)
    keep = np.flatnonzero((t_ref >= start) & (t_ref <= end))
    if keep.size == 0:
        raise ValueError("the sensors' recordings do not overlap in time")
    t = t_ref[keep]
    rows: dict[int, IntArray] = {}
    for s in sensors:
        if s == ref:
            rows[s] = keep
            continue
        ts = np.maximum.accumulate(estimates[s].t)  # a backwards timestamp does not break the search
        rows[s] = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, ts.size - 1)
    ready = np.logical_and.reduce([estimates[s].initialised[rows[s]] for s in sensors])
    return Aligned(t, ref, rows, {s: estimates[s].quat[rows[s]] for s in sensors}, np.asarray(ready, bool))


# --- N-pose ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class NPose:
    """The limb calibration the poses use, and where it came from."""

    calibration: SegmentCalibration
    t: float | None
    """When it was held (the end of its window), if known."""
    how: str
    """'recorded' (the sidecar's, as it is), 'recorded window' (again, on the recorded N-pose's window),
    or 'first still window'; either of the last two followed by ' through the joint' when derived again
    with the joint constraint (:func:`npose_through_joint`)."""
    rows: IntArray | None = None
    """The aligned rows it was computed on."""


def npose(trial: Trial, estimates: Mapping[int, SensorEstimates], aligned: Aligned, limb: UpperLimb,
          facing: float, notes: list[str]) -> NPose | None:
    """Calibrate ``limb`` (see the module); None, with a note, when no calibration can be had."""
    recorded = trial.limb.calibration if trial.limb is not None else None
    if recorded is not None and estimates[UPPER].recorded and estimates[FORE].recorded:
        limb.calibration = recorded
        return NPose(recorded, trial.calibrated_at, "recorded")
    if recorded is not None:
        facing = facing_of(recorded.body)
    t, ready = aligned.t, aligned.ready
    q_u, q_f = aligned.quat[UPPER], aligned.quat[FORE]
    g_u, g_f = aligned.gyr(trial, UPPER), aligned.gyr(trial, FORE)
    gyr = None if g_u is None or g_f is None else (g_u, g_f)
    if trial.npose_window is not None:
        t0, t1 = trial.npose_window
        sel = np.flatnonzero(ready & (t > t0) & (t <= t1))
        try:
            if sel.size < 2:
                raise CalibrationError("no samples with both filters ready in it")
            cal = limb.calibrate_static(q_u[sel], q_f[sel], facing=facing,
                                        gyr=None if gyr is None else (gyr[0][sel], gyr[1][sel]))
            return NPose(cal, float(t[sel[-1]]), "recorded window", sel)
        except CalibrationError as exc:
            notes.append(f"{trial.name}: the N-pose at {t0:.2f}–{t1:.2f} s did not calibrate ({exc}); "
                         "trying the first still second")
    if gyr is None:
        notes.append(f"{trial.name}: no raw samples to find a still second in, so the arm is not calibrated")
        return None
    sel = first_still_window(t, ready, gyr[0], gyr[1])
    if sel is None:
        notes.append(f"{trial.name}: no still second with both sensors ready, so the arm is not calibrated")
        return None
    try:
        cal = limb.calibrate_static(q_u[sel], q_f[sel], facing=facing)
    except CalibrationError as exc:
        notes.append(f"{trial.name}: calibration failed: {exc}")
        return None
    why = ("as the recorded calibration faced" if recorded is not None
           else "assuming the subject faced north (compass 0°)" if facing == 0.0 else "as given")
    what = "no limb calibration recorded; calibrated" if recorded is None else "calibrated again"
    notes.append(f"{trial.name}: {what} as an N-pose (arm hanging, elbow extended, palm forward) on the "
                 f"first still second, t = {t[sel[0]]:.2f}–{t[sel[-1]]:.2f} s, facing {facing:.0f}° ({why})")
    return NPose(cal, float(t[sel[-1]]), "first still window", sel)


def npose_through_joint(limb: UpperLimb, cal: NPose, own: Aligned, pair: PairResult, elbow: bool, mags: bool,
                        notes: list[str]) -> NPose:
    """The N-pose again with the joint constraint, as the live pipeline derives it, from the whole
    recording (offline): the forearm turned as the constraint turned it when it knew the N-pose's relative
    heading best (its variance plus the filters' drift since), then, for an elbow, the facing from its
    flexion axis (without magnetometers) and the segment axes from its axes, as fitted at the end."""
    rows = cal.rows
    assert rows is not None
    t_npose = float(own.t[rows[-1]])
    after = np.flatnonzero((own.t >= t_npose) & np.isfinite(pair.heading_sigma))
    if after.size == 0:
        return cal
    u = pair.heading_sigma[after] ** 2 + HEADING_DRIFT**2 * (own.t[after] - t_npose)
    k = int(after[np.argmin(u)])
    turn = qt.multiply(pair.quat2[k], qt.conjugate(own.quat[FORE][k]))
    q_u = qt.mean(own.quat[UPPER][rows])
    q_f = joint_quat(qt.mean(own.quat[FORE][rows]), turn)
    fitted = elbow and bool(np.isfinite(pair.axis1[-1]).all())
    recent_rows = np.flatnonzero(own.t > own.t[-1] - 60.0)[::8]
    recent = (own.quat[UPPER][recent_rows], pair.quat2[recent_rows]) if fitted and not mags else None
    try:
        done = calibrate_through_joint(limb, q_u, q_f, facing_of(cal.calibration.body),
                                       pair.axis1[-1] if fitted else None, pair.axis2[-1] if fitted else None,
                                       recent)
    except CalibrationError as exc:
        notes.append(f"the N-pose was not derived again with the elbow constraint: {exc}")
        limb.calibration = cal.calibration
        return cal
    how = ", ".join([f"the elbow constraint's heading (at {own.t[k]:.1f} s, "
                     f"± {math.degrees(math.sqrt(u.min())):.1f}°)", *done])
    notes.append(f"N-pose derived again with {how} (offline: the elbow's axes as fitted at the end)")
    new = limb.calibration
    assert new is not None
    return NPose(new, cal.t, cal.how + " through the joint", rows)


# --- the whole path ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Offline:
    """A recording through the whole path: estimates, one timeline, the N-pose and the arm on every row."""

    trial: Trial
    estimates: dict[int, SensorEstimates]
    aligned: Aligned
    limb: UpperLimb
    """The arm the poses use (the recorded one's side and lengths when there is one), calibrated when
    ``npose`` is not None."""
    npose: NPose | None
    pose: LimbPose | None
    """Every aligned row (None without both sensors or a calibration)."""
    start: float | None
    """The first time worth exporting: the recorded calibration moment, else the first row with every
    filter initialised (None: never)."""
    start_why: str
    notes: tuple[str, ...]
    joint: PairResult | None = None
    """The joint constraint's result on the aligned rows (None: off or not two arm sensors)."""
    validity: dict[str, validity.ReasonArray] | None = None
    """Per angle of ``pose``, its :class:`~agof_viz.validity.Reason` on each aligned row (None with
    ``pose``)."""

    def rows(self) -> BoolArray:
        """The aligned rows worth exporting: every filter initialised, from ``start`` on."""
        a = self.aligned
        return a.ready & (a.t >= self.start) if self.start is not None else np.zeros(a.t.size, bool)

    @property
    def described(self) -> str:
        return describe(self.estimates)


def _limb(trial: Trial, limb: UpperLimb | None) -> UpperLimb:
    """A fresh arm to calibrate: the recorded subject's when there is one, else ``limb``'s (or a right arm
    of Winter's lengths for 1.75 m)."""
    base = trial.limb or limb or UpperLimb()
    return UpperLimb(base.side, base.upper_arm_length, base.forearm_length, base.hand_length)


def track_joint(trial: Trial, estimates: Mapping[int, SensorEstimates], aligned: Aligned,
                joint: Joint, hint: FloatArray | None = None) -> PairResult | None:
    """The upper-arm/forearm pair through the joint constraint (:class:`agof_viz.joints.JointTracker`) on
    the aligned rows: each forearm sample with the upper arm's last sample at or before it, on the rows
    where both filters are initialised (with magnetometers, the joint's 6D frames too), as the live pipeline
    pairs them (elsewhere the forearm's own
    estimate); None without both sensors' raw samples. ``hint``: the forearm's long axis in its sensor
    (an elbow's, from the N-pose; default: the recorded calibration's). Rows where a sensor had no data
    (:meth:`Aligned.gaps`) reach the tracker as gaps (NaN rates): it does not predict across them, and
    its uncertainty grows by what may have happened unseen."""
    if UPPER not in trial.raw or FORE not in trial.raw or UPPER not in estimates or FORE not in estimates:
        return None
    mags = all(bool(np.isfinite(trial.raw[sid].mag).any()) for sid in (UPPER, FORE))
    ready_rows = aligned.ready.copy()
    joint_estimates = dict(estimates)
    if mags:  # the joint in each sensor's 6D frame, as live (LiveRun.joint_frames); the norths from the 9D
        for sid in (UPPER, FORE):
            raw, e = trial.raw[sid], estimates[sid]
            own = filter_sensor(sid, dataclasses.replace(raw, mag=np.full_like(raw.mag, np.nan)),
                                trial.schedule(sid) or e.params or AgofParams.recommended())
            joint_estimates[sid] = dataclasses.replace(e, quat=own.quat, bias=own.bias)
            ready_rows &= own.initialised[aligned.rows[sid]]  # live tracks once both 6D frames are too
    ready = np.flatnonzero(ready_rows)
    cols, fields = {}, {}
    for sid in (UPPER, FORE):
        rows, raw, e = aligned.rows[sid][ready], trial.raw[sid], joint_estimates[sid]
        fields[sid] = estimates[sid].quat[rows]
        cols[sid] = (raw.gyr[rows] - e.bias[rows], raw.acc[rows], e.quat[rows])
    gap = aligned.gaps(estimates)[ready]
    if gap.any():
        w = cols[UPPER][0].copy()
        w[gap] = math.nan
        cols[UPPER] = (w, *cols[UPPER][1:])
    n = aligned.t.size
    turn, var = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)), np.full(n, math.inf)
    levers, axes = np.full((n, 6), np.nan), np.full((n, 6), np.nan)
    status = np.full(n, SEARCHING, dtype=np.int8)
    tracker = JointTracker(joint, magnetometers=mags)
    recorded = trial.limb.calibration if trial.limb is not None else None
    if hint is None and recorded is not None:
        hint = recorded.forearm_axis()
    if hint is not None and joint == "2d":  # the elbow's pronation axis, roughly: see fit_axes
        tracker.set_axis_hint(hint)
    turn[ready], var[ready], levers[ready], axes[ready], status[ready] = tracker.update(
        aligned.t[ready], *cols[UPPER], *cols[FORE], *((fields[UPPER], fields[FORE]) if mags else ()))
    return pair_result(aligned.quat[UPPER], aligned.quat[FORE], turn, var, levers, axes, status)


def assemble(trial: Trial, estimates: Mapping[int, SensorEstimates], *, limb: UpperLimb | None = None,
             facing: float = 0.0, pose: bool = True, joint: Joint | None = "2d") -> Offline:
    """From estimates on: align, the forearm through the ``joint`` constraint (None: each sensor alone),
    then (``pose``, with both arm sensors) the N-pose and the arm on every aligned row."""
    est = dict(estimates)
    aligned = own = align(est)
    arm = _limb(trial, limb)
    notes: list[str] = []
    cal = None
    poses = None
    if pose and UPPER in est and FORE in est:  # the N-pose on the filters' own orientations, which (as
        cal = npose(trial, est, own, arm, facing, notes)  # live) tells the tracker the forearm's long axis
    hint = None if cal is None else cal.calibration.forearm_axis()
    pair = track_joint(trial, est, aligned, joint, hint) if joint is not None else None
    if pair is not None:  # the arm rests on the constraint's forearm, as live, and so does the N-pose
        aligned = dataclasses.replace(aligned, quat={**aligned.quat, FORE: pair.quat2})
        if cal is not None and cal.how != "recorded" and cal.rows is not None:
            mags = all(bool(np.isfinite(trial.raw[sid].mag).any()) for sid in (UPPER, FORE))
            cal = npose_through_joint(arm, cal, own, pair, joint == "2d", mags, notes)
    valid = None
    if cal is not None:
        poses = arm.pose(aligned.quat[UPPER], aligned.quat[FORE])
        valid = angle_validity(aligned, est, poses, pair)
    if trial.calibrated_at is not None:
        start, why = trial.calibrated_at, "the limb calibration (N-pose)"
    elif aligned.ready.any():
        start, why = float(aligned.t[np.argmax(aligned.ready)]), "every filter initialised"
    else:
        start, why = None, ""
    return Offline(trial, est, aligned, arm, cal, poses, start, why, tuple(notes), pair, valid)


def angle_validity(aligned: Aligned, estimates: Mapping[int, SensorEstimates], pose: LimbPose,
                   pair: PairResult | None,
                   stale_after: float = validity.STALE_AFTER) -> dict[str, validity.ReasonArray]:
    """Each angle's :class:`~agof_viz.validity.Reason` on every aligned row, by the live rule
    (:func:`agof_viz.validity.combine`): a sensor's held sample older than ``stale_after`` is lost; the
    constraint holds a lock and is converged as its status says (:attr:`PairResult.status`). Offline the
    limb calibration is derived from the whole recording, so it is ready on every row."""
    ages = aligned.ages(estimates)
    joint = None
    if pair is not None:
        joint = (np.isin(pair.status, (TRACKING, CONVERGED)), pair.converged)
    return validity.combine(pose.angles, aligned.t.size, gimbal=pose.unreliable,
                            upper_lost=ages[UPPER] > stale_after, fore_lost=ages[FORE] > stale_after,
                            joint=joint)


def process(source: str | Path | Recording | Trial, params: ParamsArg = None, *, refilter: bool = False,
            limb: UpperLimb | None = None, facing: float = 0.0, pose: bool = True,
            joint: Joint | None = "2d") -> Offline:
    """The whole path: :func:`load` (unless given a :class:`Trial`), :func:`estimate`, :func:`assemble`."""
    trial = source if isinstance(source, Trial) else load(source)
    return assemble(trial, estimate(trial, params, refilter=refilter), limb=limb, facing=facing, pose=pose,
                    joint=joint)
