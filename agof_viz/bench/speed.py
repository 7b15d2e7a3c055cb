"""Speed of the AGOF kernel against vqf, in one run on the same synthetic data.

Prints µs per sample of ``agof_batch`` (recommended and paper mode) and of ``Agof.update`` called from
Python, beside vqf's C++ batch (``VQF.updateBatch``) and its per-sample call when the ``peers`` extra is
installed, with the ratios. Each figure is the best of ``--repeat`` runs (the machines are shared and
noisy: compare figures from the same run only)."""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

import numpy as np

from agof_viz.filters.agof import Agof, AgofParams, agof_batch
from agof_viz.synthetic import agof_scenario


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--samples", type=int, default=60_000, help="samples per batch run (default 60000)")
    parser.add_argument("--update-samples", type=int, default=20_000,
                        help="samples per per-sample run (default 20000)")
    parser.add_argument("--rate", type=float, default=100.0, help="sampling rate in Hz (default 100)")
    parser.add_argument("--repeat", type=int, default=5, help="runs per figure, best kept (default 5)")
    parser.add_argument("--json", metavar="FILE", help="write {name: µs_per_sample} to FILE")


def _best(fn: Callable[[], object], repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def measure(samples: int, update_samples: int, rate: float, repeat: int) -> dict[str, float]:
    """µs per sample of each filter path, measured now on the same data."""
    duration = samples / rate
    sc = agof_scenario(0, rate=rate, duration=duration)
    n = sc.t.shape[0]
    m = min(update_samples, n)
    gyr, acc, mag = (np.ascontiguousarray(x) for x in (sc.gyr, sc.acc, sc.mag))
    rows = [(sc.t[i].item(), gyr[i].tolist(), acc[i].tolist(), mag[i].tolist()) for i in range(m)]
    out: dict[str, float] = {}
    for name, params in (("agof-batch", AgofParams.recommended()), ("agof-paper-batch", AgofParams.paper())):
        agof_batch(sc.t[:10], gyr[:10], acc[:10], mag[:10], params)  # compile / load the cache
        out[name] = _best(lambda p=params: agof_batch(sc.t, gyr, acc, mag, p), repeat) / n * 1e6

    def per_sample() -> None:
        f = Agof(AgofParams.recommended())
        for t, g, a, mm in rows:
            f.update(t, g, a, mm)

    Agof().update(0.0, [0, 0, 0], [0, 0, 9.81], [0, 20, -40])
    out["agof-update"] = _best(per_sample, repeat) / m * 1e6
    try:
        import vqf
    except ImportError:
        return out
    dt = 1.0 / rate
    out["vqf-batch"] = _best(lambda: vqf.VQF(dt).updateBatch(gyr, acc, mag), repeat) / n * 1e6
    vrows = [(gyr[i], acc[i], mag[i]) for i in range(m)]

    def vqf_per_sample() -> None:
        f = vqf.VQF(dt)
        for g, a, mm in vrows:
            f.update(g, a, mm)
            f.getQuat9D()

    out["vqf-update"] = _best(vqf_per_sample, repeat) / m * 1e6
    return out


def run(args: argparse.Namespace) -> int:
    res = measure(args.samples, args.update_samples, args.rate, args.repeat)
    print(f"AGOF speed, {args.samples} samples at {args.rate:g} Hz (best of {args.repeat})")
    for name, us in res.items():
        print(f"  {name:18s} {us:8.3f} µs/sample")
    if "vqf-batch" in res:
        print(f"  ratio agof-batch / vqf-batch   {res['agof-batch'] / res['vqf-batch']:6.2f}")
        print(f"  ratio agof-update / vqf-update {res['agof-update'] / res['vqf-update']:6.2f}")
    else:
        print("  vqf: skipped (install the 'peers' extra: pip install -e '.[peers]')")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(res, fh, indent=2)
    return 0
