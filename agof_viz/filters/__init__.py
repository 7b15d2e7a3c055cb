"""Orientation filters: AGOF (the project's), and adapters for peers."""

from agof_viz.filters.agof import Agof, AgofParams, AgofResult, agof_batch

__all__ = ["Agof", "AgofParams", "AgofResult", "agof_batch"]
