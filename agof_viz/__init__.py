"""agof-viz: live 3D upper-limb motion capture with MARG sensors and the adaptive-gain orientation filter.

The notebook API (docs/api.md): the filter (:class:`Agof` sample by sample, :func:`agof_batch` over arrays,
both continuing from a state if given), the joint between two sensors (:func:`track_pair`,
:class:`JointTracker`) and the arm they drive (:class:`UpperLimb`)."""

from agof_viz.filters.agof import Agof, AgofParams, AgofResult, agof_batch
from agof_viz.joints import JointTracker, track_pair
from agof_viz.limb import UpperLimb

__version__ = "0.1.0"
__all__ = ["Agof", "AgofParams", "AgofResult", "JointTracker", "UpperLimb", "__version__", "agof_batch",
           "track_pair"]
