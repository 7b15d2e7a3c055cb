"""Command line of the benchmarks: ``python -m agof_viz.bench <name> [options]``."""

from __future__ import annotations

import argparse
import sys

from agof_viz.bench import speed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agof_viz.bench", description=__doc__)
    sub = parser.add_subparsers(dest="bench", required=True)
    speed.add_arguments(sub.add_parser("speed", help=speed.__doc__.splitlines()[0]))
    args = parser.parse_args(argv)
    if args.bench == "speed":
        return speed.run(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
