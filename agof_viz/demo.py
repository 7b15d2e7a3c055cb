"""A short batch demo: AGOF paper and recommended mode on the synthetic scenario, beside gyro integration.

Run with ``python launch.py`` (until the live viewer lands) or ``python -m agof_viz.demo``."""

from __future__ import annotations

import argparse
import time

import numpy as np

from agof_viz.filters.agof import AgofParams, agof_batch
from agof_viz.synthetic import agof_scenario, gyro_integration

WINDOWS = (None, "static_start", "mag_disturbance", "acc_burst", "static_end")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seed", type=int, default=0, help="noise seed of the scenario (default 0)")
    parser.add_argument("--rate", type=float, default=40.0, help="sampling rate in Hz (default 40)")
    args = parser.parse_args(argv)

    sc = agof_scenario(args.seed, rate=args.rate)
    print(f"Synthetic scenario (docs/filter.md §4): {sc.t[-1]:.0f} s at {args.rate:g} Hz, gyro bias "
          f"{sc.gyr_bias.tolist()} rad/s, a swaying magnet at 62-77 s, shaking at 88-92 s.")
    print("RMS orientation error in degrees, 2·acos|<q, q_true>|:\n")
    header = f"{'filter':22s}" + "".join(f"{w or 'all':>16s}" for w in WINDOWS) + "   bias z at end"
    print(header)
    rows: list[tuple[str, np.ndarray, str]] = [
        ("gyro integration", gyro_integration(sc.t, sc.gyr, sc.quat[0]), "-"),
    ]
    for name, params in (("AGOF paper", AgofParams.paper()), ("AGOF recommended", AgofParams.recommended())):
        start = time.perf_counter()
        res = agof_batch(sc.t, sc.gyr, sc.acc, sc.mag, params)
        took = time.perf_counter() - start
        rows.append((name, res.quat, f"{res.bias[-1, 2]:.4f} rad/s  ({took * 1e3:.0f} ms incl. start-up)"))
    for name, quat, bias in rows:
        print(f"{name:22s}" + "".join(f"{sc.rmse_deg(quat, w):16.2f}" for w in WINDOWS) + f"   {bias}")
    print(f"\ntrue bias z: {sc.gyr_bias[2]:.4f} rad/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
