"""The benches' plots: matplotlib imported only when a plot is drawn (the ``plot`` extra), on the Agg canvas,
one colour per filter in every plot."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from agof_viz.filters import peers

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


PLOT_HINT = "plotting needs matplotlib: pip install 'agof-viz[plot]' (the plot extra)"


def plot_unavailable() -> str | None:
    """Why ``--plot`` cannot work here (matplotlib missing), checked before a long run, else None."""
    import importlib.util

    return None if importlib.util.find_spec("matplotlib") is not None else PLOT_HINT


def new_figure(width: float, height: float) -> Figure:
    """A figure on the Agg canvas, matplotlib imported only now: no display, no pyplot state."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise RuntimeError(PLOT_HINT) from exc
    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def shade(ax: Axes, t: FloatArray, mask: BoolArray, label: str | None = "movement", color: str = "0.5",
          alpha: float = 0.15) -> None:
    """Shade the spans where ``mask`` holds, full height of ``ax``: one artist however many spans."""
    ax.fill_between(t, 0.0, 1.0, where=mask, step="post", transform=ax.get_xaxis_transform(), color=color,
                    alpha=alpha, linewidth=0.0, label=label)


def filter_colors(names: list[str]) -> dict[str, str]:
    """One colour per filter, the same in every panel and plot whichever filters are run."""
    order = list(peers.RUNNERS)
    return {n: f"C{(order.index(n) if n in order else len(order) + i) % 10}" for i, n in enumerate(names)}
