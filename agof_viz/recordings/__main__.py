"""``python -m agof_viz.recordings``: record a session without the viewer (:mod:`.command`)."""

import sys

from agof_viz.recordings.command import main

sys.exit(main())
