"""Re-filtering a whole recording when a slider moves: seconds for a 10-minute session of two sensors.

What the timeline does on every parameter change (``SessionPlayer.refilter``): the batch kernel over
every sample of both sensors, the elbow constraint (:class:`agof_viz.joints.JointTracker`) over the pair,
then the limb's calibration, angles and positions for every sample. The target is ≤ 0.5 s for 10 minutes
at 100 Hz and ≤ 10× vqf's batch call over the same samples, timed beside it in the same run (this machine
is shared: compare the two, not the absolute figure); the same re-filter without the constraint is timed
too."""

from __future__ import annotations

import argparse
import time

from agof_viz.filters import peers
from agof_viz.filters.agof import AgofParams
from agof_viz.recordings.player import SessionPlayer
from agof_viz.recordings.raw import Recording
from agof_viz.sources.simulator import SimConfig, Simulator

TARGET_SECONDS = 0.5
TARGET_VQF = 10.0
"""The re-filter with the limb may take this many times vqf's batch filter over the same samples."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--minutes", type=float, default=10.0, help="length of the simulated session")
    parser.add_argument("--rate", type=float, default=100.0, help="sampling rate per sensor (Hz)")
    parser.add_argument("--repeats", type=int, default=5, help="timed re-filters (best and median shown)")


def run(args: argparse.Namespace) -> int:
    sim = Simulator(SimConfig(rate=args.rate, seed=0))
    rec = sim.generate(args.minutes * 60.0)
    player = SessionPlayer(Recording(list(rec.samples()), "sim"))
    n = sum(tr.t.size for tr in player.tracks.values())
    gains = [AgofParams(k_tilt=1.0 + 0.1 * i) for i in range(args.repeats)]
    times = sorted(player.refilter(p) for p in gains)
    joint = player.joint
    player.set_joint(None)  # each sensor alone: the filters and the limb without the elbow constraint
    alone = sorted(player.refilter(p) for p in gains)
    player.set_joint(joint)
    vqf_times = []
    if peers.available("vqf"):
        for _ in range(args.repeats):
            start = time.perf_counter()
            for tr in player.tracks.values():
                peers.RUNNERS["vqf"][1](tr.t, tr.gyr, tr.acc, tr.mag)
            vqf_times.append(time.perf_counter() - start)
        vqf_times.sort()
    print(f"Re-filter of a {args.minutes:g}-minute session, 2 sensors at {args.rate:g} Hz ({n} samples), "
          f"{args.repeats} runs")
    print(f"  agof re-filter + limb   best {times[0]:.3f} s   median {times[len(times) // 2]:.3f} s   "
          f"target ≤ {TARGET_SECONDS} s: {'ok' if times[len(times) // 2] <= TARGET_SECONDS else 'MISSED'}")
    print(f"  without the constraint  best {alone[0]:.3f} s   median {alone[len(alone) // 2]:.3f} s")
    if vqf_times:
        mid = vqf_times[len(vqf_times) // 2]
        ratio = times[len(times) // 2] / mid
        verdict = "ok" if ratio <= TARGET_VQF else "MISSED"
        print(f"  vqf batch (filter only) best {vqf_times[0]:.3f} s   median {mid:.3f} s   "
              f"agof re-filter + limb = {ratio:.1f}× vqf (target ≤ {TARGET_VQF:g}×: {verdict})")
    print(f"  (python -m agof_viz.bench refilter --minutes {args.minutes:g} --rate {args.rate:g} "
          f"--repeats {args.repeats})")
    print(f"  the arm calibrated: {player.pose is not None}; RMSE vs truth per sensor: "
          + ", ".join(f"{sid}: {v:.2f}°" for sid, v in sorted(player.rmse.items())))
    return 0
