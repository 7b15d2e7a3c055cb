"""``python -m agof_viz.export``."""

import sys

from agof_viz.export.command import main

sys.exit(main())
