"""What a user runs: ``python launch.py``.

The live viewer is not built yet; until it is, this runs the batch demo of the filter on the synthetic
scenario (``agof_viz.demo``)."""

from __future__ import annotations

import sys

from agof_viz.demo import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
