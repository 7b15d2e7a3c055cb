"""What a user runs: ``python launch.py`` tracks the built-in simulated arm (``--port``, ``--replay``
for real boards and recordings; ``--demo`` for the batch demo on the synthetic scenario).

The browser viewer is being built; until it lands this shows the live tracking in the terminal."""

from __future__ import annotations

import sys

if __name__ == "__main__":
    if "--demo" in sys.argv[1:]:
        from agof_viz.demo import main

        sys.exit(main([a for a in sys.argv[1:] if a != "--demo"]))
    from agof_viz.live import main

    sys.exit(main(sys.argv[1:]))
