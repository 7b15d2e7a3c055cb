"""The paper's Table I on synthetic data: Tests I–III, roll/pitch/yaw RMSE of AGOF, KF, GDA, FQA and vqf.

Tian, Wei & Tan (§V-B, Table I) score four filters by the RMS error of the Euler angles on a still sensor
without and with a magnet swayed nearby (Test I, "static"), slow single roll, pitch and yaw movements
(Test II) and a sudden fast movement (Test III; II and III together are the table's "dynamic" rows).
Here the tests are synthesised with :func:`agof_viz.synthetic.marg_from_motion` at the paper's 40 Hz
(white noise, a small constant gyro bias, one seeded generator per test), each starting with a still
lead-in from which every filter initialises itself: no filter is handed the true orientation.

KF is ``ahrs.filters.EKF``, GDA ``ahrs.filters.Madgwick`` with the paper's β = 0.0756, FQA
``ahrs.filters.FQA`` (a per-sample static estimate); vqf (9D) is added as a present-day reference. Euler
angles are the z-y′-x″ sequence of sensor → ENU (:func:`agof_viz.quaternion.to_euler_zyx`); another earth
frame with z up (the paper's NWU) only moves yaw's zero, so the errors are the same. Each difference is
wrapped into ±180° and scored after the filter's settling window (:data:`FILTERS`)."""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.filters import peers
from agof_viz.filters.agof import AgofParams, agof_batch, enu_from
from agof_viz.synthetic import earth_field, marg_from_motion

FloatArray = npt.NDArray[np.float64]
Runner = Callable[[FloatArray, FloatArray, FloatArray, FloatArray], FloatArray]

RATE = 40.0
"""Sampling rate (Hz) of the paper's sensor (§V-A)."""
LEAD = 10.0
"""Still lead-in (s) every test starts with: the filters initialise from it."""
MIN_DURATION = 30.0
START_DEG = (4.0, -3.0, 30.0)
"""Start pose (roll, pitch, heading from east towards north; degrees): nearly level, like a sensor on a
table, but not aligned with any frame so that a frame mistake cannot hide."""
GYR_BIAS = (0.003, -0.004, 0.005)
"""Constant gyro bias (rad/s, 0.17–0.29 °/s): the paper's calibrated chip "still has bias" (§V-B4)."""
MAGNET_MOMENT = 0.5
"""Dipole moment (A·m²) of the swayed magnet: 17 µT on its axis at 18 cm, 1.6 µT at 40 cm."""
MAGNET_NEAR = 0.18
"""Closest distance (m) of the magnet during a sway."""
GDA_BETA = 0.0756
"""Madgwick's β; the paper sets its own β = 0.0756 by Madgwick's rule, so both get the same gain."""

# Table I as printed (OCR of the paper; degrees): row → column → (roll, pitch, yaw).
PAPER: dict[str, dict[str, tuple[float, float, float]]] = {
    "static": {"AGOF": (0.2316, 0.2664, 0.5322), "KF": (0.7890, 0.8191, 1.1572),
               "GDA": (0.5811, 0.5023, 1.0734), "FQA": (1.2311, 1.3813, 1.5193)},
    "static_md": {"AGOF": (0.2910, 0.2742, 0.9496), "KF": (8.2316, 8.5142, 11.1532),
                  "GDA": (9.1831, 9.2472, 10.5811), "FQA": (9.4256, 9.0811, 20.8124)},
    "dynamic": {"AGOF": (0.6645, 0.6018, 0.8182), "KF": (3.8695, 3.3471, 8.5451),
                "GDA": (2.8252, 2.6680, 10.1101), "FQA": (12.5791, 13.2781, 15.1125)},
}
PAPER_ROWS = {"static": "static without MD", "static_md": "static with MD", "dynamic": "dynamic"}
ANGLES = ("roll", "pitch", "yaw")


# ---------------------------------------------------------------------------------------------------------
# The tests.


@dataclass(frozen=True)
class Recording:
    """One synthetic test with its ground truth."""

    key: str
    label: str
    t: FloatArray
    gyr: FloatArray
    acc: FloatArray
    mag: FloatArray
    quat: FloatArray
    """(N, 4) true orientation, sensor → ENU."""
    score_from: float = 0.0
    """Earliest scored time (s) whatever the filter's settling window (the magnet's arrival in Test I)."""
    paper_row: str | None = None
    """The Table I row this test is compared with (``dynamic`` is pooled over Tests II and III)."""
    disturbance: FloatArray | None = None
    """(N, 3) earth-frame field the magnet adds (µT), for Test I with the magnet."""
    windows: list[tuple[float, float]] = field(default_factory=list)
    """Times (s) of the movements or magnet sways."""


def _start_quat() -> FloatArray:
    roll, pitch, heading = (math.radians(v) for v in START_DEG)
    return qt.from_euler_zyx(heading, pitch, roll)


def _record(key: str, label: str, t: FloatArray, quat: FloatArray, rng: np.random.Generator, *,
            lin_acc: FloatArray | None = None, disturbance: FloatArray | None = None,
            windows: list[tuple[float, float]] | None = None, score_from: float = 0.0,
            paper_row: str | None = None) -> Recording:
    gyr, acc, mag = marg_from_motion(t, quat, rng=rng, lin_acc=lin_acc, field_enu=earth_field(),
                                     mag_disturbance=disturbance, gyr_bias=GYR_BIAS)
    return Recording(key, label, t, gyr, acc, mag, quat, score_from=score_from, paper_row=paper_row,
                     disturbance=disturbance, windows=windows or [])


def _episodes(duration: float, first: float, length: float, every: float,
              tail: float) -> list[tuple[float, float]]:
    """Non-overlapping (start, end) windows from ``first`` on, each ending ``tail`` s before the end."""
    out = []
    start = first
    while start + length <= duration - tail + 1e-9:
        out.append((start, start + length))
        start += every
    return out


def magnet_field(t: FloatArray, sways: list[tuple[float, float]], moment: float = MAGNET_MOMENT,
                 near: float = MAGNET_NEAR) -> FloatArray:
    """Earth-frame field (µT) of a bar magnet swayed by hand near a still sensor, as in the paper's Fig. 4(d).

    A point dipole is brought in from 2 m over 1.5 s, swung sideways (±6 cm at 0.6 Hz) while its axis rocks
    ±40° and its distance breathes ±3 cm, and taken away again; one such sway per (start, end). The field
    is the dipole's, B = μ₀/4π · (3(m·r̂)r̂ − m)/r³, so it changes direction and magnitude together."""
    env = np.zeros_like(t)
    for a, b in sways:
        ramp = np.clip(np.minimum(t - a, b - t) / 1.5, 0.0, 1.0)
        env = np.maximum(env, 0.5 - 0.5 * np.cos(np.pi * ramp))
    bearing = np.array([1.0, 0.4, 0.3]) / math.sqrt(1.25)  # where the magnet is, seen from the sensor
    side = np.cross(bearing, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    ph = 2 * np.pi * 0.6 * t
    dist = 2.0 + (near - 2.0) * env + 0.03 * env * np.sin(0.5 * ph)
    pos = dist[:, None] * bearing + (0.06 * env * np.sin(ph))[:, None] * side
    rock = math.radians(40.0) * np.sin(ph + 0.7)
    axis = -np.cos(rock)[:, None] * bearing + np.sin(rock)[:, None] * side
    r = -pos  # from the magnet to the sensor
    rn = np.linalg.norm(r, axis=1, keepdims=True)
    rh = r / rn
    # μ₀/4π = 1e-7 T·m/A; ×1e6 for µT
    b = 0.1 * moment * (3.0 * np.sum(axis * rh, axis=1, keepdims=True) * rh - axis) / rn**3
    return np.asarray(b, dtype=np.float64)


def still_test(seed: int, duration: float, magnet: bool) -> Recording:
    """Test I: the sensor lies still; with ``magnet`` a magnet is swayed near it for 8 s every 12 s.

    Both variants use the same generator, so their noise is identical and only the magnet differs. With the
    magnet the score starts at its first approach (and includes the recoveries between the sways)."""
    rng = np.random.default_rng([seed, 1])
    t = np.arange(0.0, duration, 1.0 / RATE)
    quat = np.tile(_start_quat(), (t.shape[0], 1))
    if not magnet:
        return _record("I", "I   still, no magnet", t, quat, rng, paper_row="static")
    sways = _episodes(duration, LEAD + 5.0, 8.0, 12.0, 2.0)
    return _record("I_md", "I   still, magnet swayed", t, quat, rng, disturbance=magnet_field(t, sways),
                   score_from=sways[0][0] if sways else 0.0, paper_row="static_md", windows=sways)


AMPLITUDE_DEG = {"roll": 40.0, "pitch": 35.0, "yaw": 60.0}
PERIOD = 10.0  # s; the fastest rate of the roll test is 2π·40°/10 s ≈ 25 °/s


def slow_test(seed: int, duration: float, axis: str) -> Recording:
    """Test II: after the lead-in, whole sine cycles of one Euler angle only (roll, pitch or yaw), then still.

    Only that angle of the truth moves, about one fixed axis (body x for roll, the start heading's y for
    pitch, the vertical for yaw), slowly enough for every filter (≤ 38 °/s); the field is clean."""
    rng = np.random.default_rng([seed, 2, ANGLES.index(axis)])
    t = np.arange(0.0, duration, 1.0 / RATE)
    cycles = max(1, int((duration - LEAD - 5.0) // PERIOD))
    end = LEAD + cycles * PERIOD
    moving = (t >= LEAD) & (t < end)
    delta = np.zeros_like(t)
    delta[moving] = math.radians(AMPLITUDE_DEG[axis]) * np.sin(2 * np.pi * (t[moving] - LEAD) / PERIOD)
    roll, pitch, heading = (np.full_like(t, math.radians(v)) for v in START_DEG)
    {"roll": roll, "pitch": pitch, "yaw": heading}[axis][:] += delta
    quat = qt.canonical(qt.from_euler_zyx(heading, pitch, roll))
    return _record(f"II_{axis}", f"II  slow {axis}", t, quat, rng, windows=[(LEAD, end)])


FAST_DEG = (50.0, -30.0, 40.0)  # roll, pitch, yaw of the sudden movement
FAST_MOVE = (0.15, -0.20, 0.10)  # m: the sensor is also carried this far (and back)
FAST_T = 0.35  # s out, and again back
FAST_HOLD = 0.6  # s held away


def _min_jerk(tau: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The minimum-jerk step s(τ) on [0, 1] and its second derivative d²s/dτ²."""
    tau = np.clip(tau, 0.0, 1.0)
    return (10 * tau**3 - 15 * tau**4 + 6 * tau**5, 60 * tau - 180 * tau**2 + 120 * tau**3)


def fast_test(seed: int, duration: float) -> Recording:
    """Test III: sudden fast movements (≈ 270 °/s, ≈ 13 m/s² of linear acceleration) out and back to the
    start pose, one every 8 s after the lead-in, still in between; the field is clean.

    The paper notes the other filters "had obvious drifts after returning to the initial state", so the
    still parts after each movement are scored too."""
    rng = np.random.default_rng([seed, 3])
    t = np.arange(0.0, duration, 1.0 / RATE)
    length = 2 * FAST_T + FAST_HOLD
    moves = _episodes(duration, LEAD + 5.0, length, 8.0, 5.0)
    prof = np.zeros_like(t)
    prof_dd = np.zeros_like(t)  # d²prof/dt²
    for a, b in moves:
        up, up_dd = _min_jerk((t - a) / FAST_T)
        down, down_dd = _min_jerk((t - (b - FAST_T)) / FAST_T)
        w = (t >= a) & (t < b)
        prof[w] = (up - down)[w]
        prof_dd[w] = ((up_dd - down_dd) / FAST_T**2)[w]
    roll, pitch, heading = (math.radians(v) + math.radians(d) * prof for v, d in zip(START_DEG, FAST_DEG,
                                                                                        strict=True))
    quat = qt.canonical(qt.from_euler_zyx(heading, pitch, roll))
    lin = prof_dd[:, None] * np.asarray(FAST_MOVE)
    return _record("III", "III sudden fast", t, quat, rng, lin_acc=lin, windows=moves)


def recordings(seed: int = 0, duration: float = 60.0) -> list[Recording]:
    """All tests in table order."""
    if duration < MIN_DURATION:
        raise ValueError(f"duration must be ≥ {MIN_DURATION:g} s, got {duration:g}")
    return [still_test(seed, duration, False), still_test(seed, duration, True),
            *(slow_test(seed, duration, axis) for axis in ANGLES), fast_test(seed, duration)]


# ---------------------------------------------------------------------------------------------------------
# The filters. ahrs takes the same units as we do where it matters: it normalises the magnetometer
# (its docstrings say nT, but only the direction is used) and takes rad/s and m/s².


def _period(t: FloatArray) -> float:
    return float(np.median(np.diff(t)))


def still_dip(t: FloatArray, acc: FloatArray, mag: FloatArray, window: float = 1.0) -> float:
    """Magnetic dip (rad, positive down) from the first ``window`` s, which every test keeps still.

    ahrs's EKF needs the field's direction in its earth frame; taking it from the data (like its initial
    attitude) keeps the no-truth rule."""
    w = t < t[0] + window
    a, m = acc[w].mean(axis=0), mag[w].mean(axis=0)
    return math.asin(float(np.clip(-(a @ m) / (np.linalg.norm(a) * np.linalg.norm(m)), -1.0, 1.0)))


def run_ekf(t: FloatArray, gyr: FloatArray, acc: FloatArray, mag: FloatArray) -> FloatArray:
    """ahrs's EKF in its 'NED' mode, which compares the normalised accelerometer with [0 0 1]: for a
    specific-force accelerometer (+g up at rest) its earth z is therefore up, and with the field given as
    [cos dip, 0, −sin dip] it works in NWU, rotated into ENU here. (Its 'ENU' mode passes a still pose but
    is over 100° off as soon as the sensor turns: not used.) Initial attitude: its own, from sample 0;
    noise variances: ahrs's defaults."""
    import ahrs.filters

    dip = still_dip(t, acc, mag)
    ref = [math.cos(dip), 0.0, -math.sin(dip)]
    q = ahrs.filters.EKF(gyr=gyr, acc=acc, mag=mag, frequency=1.0 / _period(t), frame="NED",
                         magnetic_ref=ref).Q
    return qt.multiply(peers.NWU_TO_ENU, np.asarray(q))


def run_madgwick(t: FloatArray, gyr: FloatArray, acc: FloatArray, mag: FloatArray) -> FloatArray:
    """ahrs's Madgwick MARG filter (no bias learning) with β = 0.0756; it works in NWU."""
    import ahrs.filters

    q = ahrs.filters.Madgwick(gyr=gyr, acc=acc, mag=mag, frequency=1.0 / _period(t), gain=GDA_BETA).Q
    return qt.multiply(peers.NWU_TO_ENU, np.asarray(q))


def run_fqa(t: FloatArray, gyr: FloatArray, acc: FloatArray, mag: FloatArray) -> FloatArray:
    """ahrs's FQA, one static solution per sample (no gyro). It works in NED (a level sensor reads
    [0 0 −g]), with north along the horizontal part of ``mag_ref`` only, so [cos dip, 0, sin dip]."""
    import ahrs.filters

    dip = still_dip(t, acc, mag)
    q = ahrs.filters.FQA(acc=acc, mag=mag, mag_ref=[math.cos(dip), 0.0, math.sin(dip)]).Q
    return qt.multiply(enu_from("NED"), np.asarray(q))


def _agof(params: Callable[[], AgofParams]) -> Runner:
    def run(t: FloatArray, gyr: FloatArray, acc: FloatArray, mag: FloatArray) -> FloatArray:
        return agof_batch(t, gyr, acc, mag, params()).quat

    return run


@dataclass(frozen=True)
class Filter:
    """One column of the table."""

    module: str
    """The package it needs (reported as skipped when missing)."""
    column: str | None
    """The Table I column it stands for."""
    settle: float
    """Seconds not scored at the start of each test, for initialisation and convergence."""
    run: Runner


FILTERS: dict[str, Filter] = {
    # AGOF averages the first still second (init_window) and starts there; one more second for margin.
    "agof-paper": Filter("agof_viz", "AGOF", AgofParams.paper().init_window + 1.0, _agof(AgofParams.paper)),
    "agof": Filter("agof_viz", "AGOF", AgofParams().init_window + 1.0, _agof(AgofParams)),
    # Measured on the lead-ins of seeds 0–2: Madgwick has left its one-sample e-compass start behind within
    # 2 s; the EKF too, after which its error grows for ≈ 15 s to the offset the gyro bias leaves it (it has
    # no bias state; that part is its accuracy and is scored); vqf's heading settles by ≈ 4 s; FQA has no
    # state at all.
    "ekf": Filter("ahrs", "KF", 5.0, run_ekf),
    "madgwick": Filter("ahrs", "GDA", 3.0, run_madgwick),
    "fqa": Filter("ahrs", "FQA", 0.0, run_fqa),
    "vqf": Filter("vqf", None, 5.0, peers.run_vqf),
}
DEFAULT_FILTERS = tuple(FILTERS)


def available(name: str) -> bool:
    """Whether the package behind ``name`` is installed."""
    return importlib.util.find_spec(FILTERS[name].module) is not None


# ---------------------------------------------------------------------------------------------------------
# Scoring.


def euler_errors(quat: FloatArray, truth: FloatArray) -> FloatArray:
    """(N, 3) roll, pitch and yaw errors in degrees (z-y′-x″ of sensor → ENU), wrapped into ±180°."""
    est = qt.to_euler_zyx(quat)[:, ::-1]
    ref = qt.to_euler_zyx(truth)[:, ::-1]
    return np.asarray((np.degrees(est - ref) + 180.0) % 360.0 - 180.0)


def _rms(err: FloatArray) -> dict[str, float]:
    v = np.sqrt(np.mean(err**2, axis=0))
    return {a: float(x) for a, x in zip(ANGLES, v, strict=True)}


def evaluate(seed: int = 0, duration: float = 60.0, names: list[str] | None = None) -> dict[str, object]:
    """Run every filter on every test; the JSON payload of the command (see :func:`add_arguments`)."""
    names = list(DEFAULT_FILTERS) if names is None else names
    skipped = [n for n in names if not available(n)]
    names = [n for n in names if n not in skipped]
    recs = recordings(seed, duration)
    tests: dict[str, dict[str, object]] = {}
    pooled: dict[str, list[FloatArray]] = {n: [] for n in names}
    for rec in recs:
        scores: dict[str, dict[str, float]] = {}
        for n in names:
            err = euler_errors(FILTERS[n].run(rec.t, rec.gyr, rec.acc, rec.mag), rec.quat)
            scored = err[rec.t >= max(FILTERS[n].settle, rec.score_from)]
            scores[n] = _rms(scored)
            if rec.key.startswith(("II", "III")):
                pooled[n].append(scored)
        entry: dict[str, object] = {"label": rec.label, "paper_row": rec.paper_row,
                                    "score_from_s": rec.score_from, "windows_s": rec.windows,
                                    "filters": scores}
        if rec.disturbance is not None:
            clean = np.linalg.norm(earth_field())
            entry["magnet_peak_ut"] = float(np.max(np.linalg.norm(rec.disturbance, axis=1)))
            entry["norm_change_peak_ut"] = float(np.max(np.abs(np.linalg.norm(earth_field() + rec.disturbance,
                                                                              axis=1) - clean)))
        tests[rec.key] = entry
    tests["dynamic"] = {"label": "II+III pooled", "paper_row": "dynamic", "score_from_s": 0.0,
                        "windows_s": [], "filters": {n: _rms(np.vstack(pooled[n])) for n in names}}
    payload: dict[str, object] = {
        "seed": seed, "rate_hz": RATE, "duration_s": duration, "lead_in_s": LEAD,
        "settle_s": {n: FILTERS[n].settle for n in names},
        "columns": {n: FILTERS[n].column for n in names},
        "tests": tests, "skipped": skipped,
        "paper": {row: {col: dict(zip(ANGLES, v, strict=True)) for col, v in cols.items()}
                  for row, cols in PAPER.items()},
    }
    payload["verdicts"] = verdicts(payload)
    return payload


def _row_means(payload: dict[str, object], name: str) -> dict[str, float]:
    """Mean of roll/pitch/yaw RMSE of one filter on each paper row."""
    tests: dict[str, dict[str, object]] = payload["tests"]  # type: ignore[assignment]
    out = {}
    for entry in tests.values():
        row = entry["paper_row"]
        if row is not None:
            cells: dict[str, float] = entry["filters"][name]  # type: ignore[index]
            out[str(row)] = float(np.mean([cells[a] for a in ANGLES]))
    return out


def _compare(ours: float, paper: float) -> str:
    ratio = ours / paper
    return "agrees" if 0.5 <= ratio <= 2.0 else ("lower" if ratio < 0.5 else "higher")


def verdicts(payload: dict[str, object]) -> dict[str, str]:
    """One sentence per filter: where our figures agree with the paper's (within a factor of 2, on the
    mean of roll/pitch/yaw per row), where they are lower or higher, how much the magnet raises the error
    (against the paper's factor) and whether AGOF beats the filter on each row as the paper claims."""
    columns: dict[str, str | None] = payload["columns"]  # type: ignore[assignment]
    means = {n: _row_means(payload, n) for n in columns}
    paper_means = {row: {col: float(np.mean(v)) for col, v in cols.items()} for row, cols in PAPER.items()}
    agofs = [n for n in ("agof", "agof-paper") if n in columns]
    out = {}
    for name, col in columns.items():
        ref = col or "AGOF"
        groups: dict[str, list[str]] = {"agrees": [], "lower": [], "higher": []}
        for row, label in PAPER_ROWS.items():
            p = paper_means[row][ref]
            groups[_compare(means[name][row], p)].append(f"{label} ({means[name][row]:.2f}° vs {p:.2f}°)")
        words = {"agrees": "agrees with the paper on", "lower": "is lower than the paper on",
                 "higher": "is higher than the paper on"}
        parts = [f"{words[k]} {' and '.join(v)}" for k, v in groups.items() if v]
        ours_md = means[name]["static_md"] / means[name]["static"]
        paper_md = paper_means["static_md"][ref] / paper_means["static"][ref]
        who = f"{name} ({col})" if col else f"{name} (not in the paper; compared with its AGOF)"
        sentence = (f"{who}: {'; '.join(parts)}; the magnet raises its error ×{ours_md:.1f} "
                    f"(paper's {ref} ×{paper_md:.1f})")
        if col == "AGOF":
            others = [n for n in columns if columns[n] not in (None, "AGOF")]
            wins = sum(all(means[name][r] < means[o][r] for o in others) for r in PAPER_ROWS)
            if others:
                sentence += (f"; it beats {', '.join(others)} on {wins} of {len(PAPER_ROWS)} rows "
                             "(paper: AGOF best on all 3)")
        elif agofs:
            beaten = {a: sum(means[a][r] < means[name][r] for r in PAPER_ROWS) for a in agofs}
            sentence += "; " + ", ".join(f"{a} beats it on {k} of {len(PAPER_ROWS)} rows"
                                         for a, k in beaten.items())
            if col is not None:
                sentence += " (paper: AGOF beats it on all 3)"
        out[name] = sentence + "."
    return out


# ---------------------------------------------------------------------------------------------------------
# Command line.


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic tests (default 0)")
    parser.add_argument("--duration", type=float, default=60.0,
                        help=f"length of each test in s, ≥ {MIN_DURATION:g} (default 60)")
    parser.add_argument("--filters", default=",".join(DEFAULT_FILTERS),
                        help=f"comma-separated, from {', '.join(FILTERS)}")
    parser.add_argument("--json", metavar="FILE",
                        help='write {"tests": {test: {"filters": {filter: {"roll", "pitch", "yaw"}}, …}}, '
                             '"paper", "verdicts", "settle_s", "skipped", …} (degrees)')


def _cell(v: dict[str, float] | tuple[float, ...] | None) -> str:
    if v is None:
        return "—"
    vals = [v[a] for a in ANGLES] if isinstance(v, dict) else list(v)
    return "/".join(f"{x:.2f}" for x in vals)


def print_table(payload: dict[str, object]) -> None:
    columns: dict[str, str | None] = payload["columns"]  # type: ignore[assignment]
    tests: dict[str, dict[str, object]] = payload["tests"]  # type: ignore[assignment]
    names = list(columns)
    heads = [f"{n} ({columns[n]})" if columns[n] and columns[n] != "AGOF" else n for n in names]
    print(f"Table I on synthetic data: seed {payload['seed']}, {payload['rate_hz']:g} Hz, "
          f"{payload['duration_s']:g} s per test ({payload['lead_in_s']:g} s still lead-in); "
          "RMS error roll/pitch/yaw in degrees")
    print(f"  {'test':26s}" + "".join(f"{h:>19s}" for h in heads))
    for entry in tests.values():
        cells = entry["filters"]
        print(f"  {entry['label']:26s}" + "".join(f"{_cell(cells[n]):>19s}" for n in names))  # type: ignore[index]
        row = entry["paper_row"]
        if row is not None:
            paper = PAPER[str(row)]
            label = f"  paper: {PAPER_ROWS[str(row)]}"
            print(f"  {label:26s}" + "".join(
                f"{_cell(paper[columns[n]] if columns[n] else None):>19s}" for n in names))  # type: ignore[index]
    settle = payload["settle_s"]
    print("\n  Not scored: each filter's first seconds of every test (" +  # type: ignore[union-attr]
          ", ".join(f"{n} {s:g} s" for n, s in settle.items()) + "); with the magnet, "  # type: ignore[union-attr]
          "scoring starts at its first approach.")
    md = tests.get("I_md", {})
    if "magnet_peak_ut" in md:
        print(f"  Magnet: up to {md['magnet_peak_ut']:.1f} µT added, ‖m‖ off its clean value by up to "
              f"{md['norm_change_peak_ut']:.1f} µT.")
    print("  Dynamic (paper) = Tests II and III pooled; the II and III rows alone have no printed figure.")
    print("  Below, a row's figure is the mean of its roll/pitch/yaw RMSE; 'agrees': within a factor 2.\n")
    for sentence in payload["verdicts"].values():  # type: ignore[union-attr]
        print(f"  {sentence}")
    for n in payload["skipped"]:  # type: ignore[union-attr]
        print(f"  {n}: skipped (install the 'peers' extra for {FILTERS[n].module})")


def run(args: argparse.Namespace) -> int:
    names = [n for n in args.filters.split(",") if n]
    unknown = [n for n in names if n not in FILTERS]
    if unknown:
        print(f"unknown filters {unknown}; choose from {', '.join(FILTERS)}")
        return 2
    if args.duration < MIN_DURATION:
        print(f"--duration must be ≥ {MIN_DURATION:g} s")
        return 2
    payload = evaluate(args.seed, args.duration, names)
    print_table(payload)
    if args.json:
        Path(args.json).write_text(json.dumps(payload, indent=2), encoding="utf-8")
    return 0
