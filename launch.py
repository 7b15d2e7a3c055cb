"""What a user runs: ``python launch.py`` opens the viewer on the built-in simulated arm and prints its URL.

    python launch.py                                   # simulator, http://localhost:8080
    python launch.py --port /dev/ttyUSB0 --baud 115200 [--format marg|motioncal|ximu3]
    python launch.py --replay recordings/session.csv
    python launch.py --host 0.0.0.0 --http-port 8081   # reachable from other machines (only if you want)
    python launch.py --config my-setup.json            # the same options as JSON keys
    python launch.py --terminal                        # no browser: a status line per second
    python launch.py --demo                            # batch demo on the synthetic scenario
"""

from __future__ import annotations

import sys

if __name__ == "__main__":
    from agof_viz.cli import main

    sys.exit(main(sys.argv[1:]))
