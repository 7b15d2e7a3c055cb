"""agof-viz: live 3D upper-limb motion capture with MARG sensors and the adaptive-gain orientation filter."""

from agof_viz.filters.agof import Agof, AgofParams, AgofResult, agof_batch

__version__ = "0.1.0"
__all__ = ["Agof", "AgofParams", "AgofResult", "__version__", "agof_batch"]
