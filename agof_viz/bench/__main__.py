"""Command line of the benchmarks: ``python -m agof_viz.bench <name> [options]``."""

from __future__ import annotations

import argparse
import sys

from agof_viz.bench import (
    accuracy,
    diagnose,
    first_start,
    joints,
    limb,
    live,
    mechanisms,
    paper_table,
    parsers,
    refilter,
    rigs,
    speed,
    tune,
)

BENCHES = {"speed": speed, "parsers": parsers, "limb": limb, "live": live, "accuracy": accuracy,
           "diagnose": diagnose, "paper-table": paper_table, "mechanisms": mechanisms,
           "tune": tune, "refilter": refilter, "joints": joints, "rigs": rigs,
           "first-start": first_start}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agof_viz.bench", description=__doc__)
    sub = parser.add_subparsers(dest="bench", required=True)
    for name, module in BENCHES.items():
        module.add_arguments(sub.add_parser(name, help=(module.__doc__ or "").strip().splitlines()[0]))
    args = parser.parse_args(argv)
    return BENCHES[args.bench].run(args)


if __name__ == "__main__":
    sys.exit(main())
