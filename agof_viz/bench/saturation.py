"""Gyro saturation: how long each filter carries the rotation a clipped gyro missed.

Two parts, every filter on the same data in one run:

* the synthetic forearm flick of :func:`agof_viz.synthetic.swing_scenario` (15 rad/s, a ±8.73 rad/s =
  ±500 °/s gyro, 9D): the error when the swing ends, 2 s later, and the time until it stays below 2°;
* the BROAD trials whose gyro exceeds a range, clipped to it (real motion; the truth is the optical
  reference): BROAD's total RMSE, beside the same trial unclipped.

AGOF runs with the range given (``gyr_range``, as a board's metadata would), with the range inferred
from flat tops (the default), and without its response (``sat_recovery=0``); Fusion is given the same
range (its own angular-rate recovery).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.bench.broad import broad_errors, load_trial
from agof_viz.filters import peers
from agof_viz.filters.agof import AgofParams, agof_batch
from agof_viz.synthetic import recovery_time, swing_scenario

FloatArray = npt.NDArray[np.float64]
Runner = Callable[[FloatArray, FloatArray, FloatArray, FloatArray], FloatArray]
RANGE_500 = math.radians(500.0)
RANGES = (RANGE_500, math.radians(1000.0))
BELOW = 2.0
"""Degrees: 'recovered' once the error stays below this."""


def _agof(params: AgofParams) -> Runner:
    return lambda t, g, a, m: agof_batch(t, g, a, m, params).quat


def runners(gyr_range: float) -> dict[str, Runner]:
    """The filters compared for a gyro of range ``gyr_range`` (rad/s); peers only where installed."""
    out: dict[str, Runner] = {
        "agof (range given)": _agof(AgofParams(gyr_range=gyr_range)),
        "agof (inferred)": _agof(AgofParams()),
        "agof (no response)": _agof(AgofParams(sat_recovery=0.0)),
    }
    if peers.available("vqf"):
        out["vqf"] = peers.run_vqf
    if peers.available("imufusion"):
        dps = math.degrees(gyr_range)
        out["imufusion (range given)"] = lambda t, g, a, m: peers.run_imufusion(t, g, a, m, dps)
    if peers.available("madgwick"):
        out["madgwick"] = peers.RUNNERS["madgwick"][1]
    return out


def swing(rate: float = 100.0, peak: float = 15.0,
          gyr_range: float = RANGE_500) -> dict[str, dict[str, float]]:
    """The synthetic flick at ``rate`` Hz: per filter, error (°) at the swing's end, the largest in the 2 s
    after, at +2 s, and the recovery time (s; inf: not within the recording)."""
    sc = swing_scenario(rate=rate, peak=peak, gyr_range=gyr_range, duration=40.0)
    end = sc.windows["swing"][1]
    i_end, i_2 = (int(np.searchsorted(sc.t, x)) for x in (end, end + 2.0))
    out = {}
    for name, run in runners(gyr_range).items():
        err = np.degrees(qt.angle_between(run(sc.t, sc.gyr, sc.acc, sc.mag), sc.quat))
        out[name] = {"at_end": float(err[i_end]), "max_2s": float(err[i_end:i_2].max()),
                     "at_2s": float(err[i_2]), "recovery_s": recovery_time(sc.t, err, end, BELOW)}
    return out


def clipped_broad(files: list[Path], gyr_range: float) -> dict[str, dict[str, float]]:
    """BROAD total RMSE (°) per filter on every trial of ``files`` whose gyro exceeds ``gyr_range``, the gyro
    clipped to it; 'agof (unclipped)' and 'vqf (unclipped)' for reference."""
    out: dict[str, dict[str, float]] = {}
    for path in files:
        a, movement = load_trial(path)
        if not np.abs(a.gyr).max() >= gyr_range:
            continue
        clipped = np.clip(a.gyr, -gyr_range, gyr_range)
        row = {"agof (unclipped)": broad_errors(agof_batch(a.t, a.gyr, a.acc, a.mag).quat, a.truth,
                                                movement)["total"]}
        if peers.available("vqf"):
            row["vqf (unclipped)"] = broad_errors(peers.run_vqf(a.t, a.gyr, a.acc, a.mag), a.truth,
                                                  movement)["total"]
        for name, run in runners(gyr_range).items():
            row[name] = broad_errors(run(a.t, clipped, a.acc, a.mag), a.truth, movement)["total"]
        row["saturated %"] = 100.0 * float(np.mean(np.any(np.abs(clipped) >= 0.995 * gyr_range, axis=1)))
        out[path.stem] = row
    return out


def report(files: list[Path]) -> None:
    """Print both parts."""
    print(f"\nSaturation, synthetic flick (swing_scenario: 15 rad/s on a ±{RANGE_500:.2f} rad/s gyro, 9D): "
          f"error (°) at the swing's end, max in the next 2 s, at +2 s, and time (s) until it stays "
          f"< {BELOW:g}°")
    for rate in (100.0, 50.0):
        res = swing(rate)
        print(f"  {rate:g} Hz  {'filter':26s}{'at end':>9s}{'max 2 s':>9s}{'+2 s':>9s}{'recovery':>10s}")
        for name, r in res.items():
            rec = f"{r['recovery_s']:.2f}" if math.isfinite(r["recovery_s"]) else "> 30"
            print(f"          {name:26s}{r['at_end']:9.2f}{r['max_2s']:9.2f}{r['at_2s']:9.2f}{rec:>10s}")
    for gyr_range in RANGES:
        res = clipped_broad(files, gyr_range)
        if not res:
            continue
        names = [n for n in next(iter(res.values())) if n != "saturated %"]
        print(f"\nSaturation, BROAD trials clipped to ±{math.degrees(gyr_range):.0f} °/s "
              "(total RMSE, degrees)")
        print(f"  {'trial':32s}{'sat %':>7s}" + "".join(f"{n[:14]:>15s}" for n in names))
        for trial, row in res.items():
            print(f"  {trial[:32]:32s}{row['saturated %']:7.1f}" + "".join(f"{row[n]:15.2f}" for n in names))
        print(f"  {'mean':32s}{'':7s}" + "".join(
            f"{np.mean([row[n] for row in res.values()]):15.2f}" for n in names))
