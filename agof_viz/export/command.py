"""``python -m agof_viz.export``: the command line of :func:`agof_viz.export.session.export_session`."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from agof_viz.export.opensense import NO_OPENSIM, opensim_available
from agof_viz.export.session import FORMATS, export_session
from agof_viz.filters.agof import AgofParams


def _parse_bodies(text: str) -> dict[int, str]:
    out = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        sid, sep, name = item.partition("=")
        if not sep or not sid.strip().isdigit() or not name.strip():
            raise argparse.ArgumentTypeError(f"--bodies: {item!r} is not SENSOR=BODY (e.g. 1=ulna_r)")
        out[int(sid)] = name.strip()
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m agof_viz.export RECORDING --to sto|csv|mot|bvh|opensense [-o PATH] [--units m|cm]
    [--refilter] [--model PATH] [--side right|left] [--run]``.

    Exit codes (as ``python -m agof_viz.recordings``): 0 written; 2 a bad option, a missing or unreadable
    recording, or nothing to export, with a one-line reason on stderr (``agof_viz.export: …``)."""
    parser = argparse.ArgumentParser(
        prog="python -m agof_viz.export",
        description="Export a recording: OpenSense orientations (.sto), joint angles (.csv, .mot), BVH, or "
                    "an OpenSim bundle (opensense: a folder OpenSim runs as given). "
                    "A session's estimates are exported as recorded; --refilter computes them again.")
    parser.add_argument("recording", help="NAME.csv (or any file of the session, or NAME), BROAD .mat/.hdf5")
    parser.add_argument("--to", required=True, choices=FORMATS, help="output format")
    parser.add_argument("-o", "--out", help="output file or folder (default: exports/ beside the recording)")
    parser.add_argument("--units", choices=("m", "cm"), default="m", help="BVH lengths (default m)")
    parser.add_argument("--bodies", type=_parse_bodies, default=None,
                        help="OpenSim body per sensor for .sto, e.g. 0=humerus_r,1=ulna_r")
    parser.add_argument("--refilter", action="store_true",
                        help="re-filter the raw samples instead of exporting the recorded estimates (with "
                             "the recorded parameters, or --mode); the output says so")
    parser.add_argument("--mode", choices=("recommended", "paper"), default=None,
                        help="re-filter with this AGOF mode (implies --refilter)")
    parser.add_argument("--model", help="opensense: a .osim to copy with the arm unlocked (e.g. OpenSim's "
                                        "Rajagopal 2015 OpenSense model; default: the project's own arm)")
    parser.add_argument("--side", choices=("right", "left"), default=None,
                        help="opensense: the arm (default: the recording's)")
    parser.add_argument("--run", action="store_true",
                        help="opensense: run IMUPlacer and IMU IK in the bundle (needs the opensim package)")
    args = parser.parse_args(argv)
    params = None if args.mode is None else (AgofParams.paper() if args.mode == "paper"
                                             else AgofParams.recommended())
    try:
        if args.run and args.to == "opensense" and not opensim_available():
            print(NO_OPENSIM, file=sys.stderr)
            return 2
        path = export_session(args.recording, args.to, args.out, args.units, bodies=args.bodies,
                              refilter=args.refilter, params=params, model=args.model, side=args.side,
                              run=args.run)
    except (OSError, ValueError, RuntimeError) as exc:
        print(f"agof_viz.export: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0
