"""The filter parameters in force: one store, with a live slot and a timeline slot.

Why one store: the sliders tune whatever the app shows. Live, that is the settings of the boards (kept
across runs); while a recording is on the timeline, the recording's own parameters (what its estimates were
filtered with), which the sliders then change; the live settings come back with the next source. Before,
four places held parameters and a stash swapped them in and out; now the pipeline thread writes this
store alone, and each filter (or the player's re-filter) is told what it holds.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

from agof_viz.filters.agof import AgofParams

__all__ = ["ParamSet", "ParamStore"]


@dataclass(frozen=True)
class ParamSet:
    """Shared parameters and the sensors tuned alone (a value: changes make a new one)."""

    base: AgofParams
    own: Mapping[int, AgofParams] = field(default_factory=dict)
    """Per sensor, where one is tuned alone."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "own", MappingProxyType(dict(self.own)))

    def of(self, sensor: int | None) -> AgofParams:
        """The parameters of ``sensor`` (``None``: the shared ones)."""
        return self.base if sensor is None else self.own.get(sensor, self.base)

    def with_params(self, params: AgofParams, sensor: int | None) -> ParamSet:
        """``params`` for ``sensor`` alone, or for every sensor (``None``: the sensors tuned alone join)."""
        return ParamSet(params) if sensor is None else ParamSet(self.base, {**self.own, sensor: params})

    @classmethod
    def of_sensors(cls, params: Mapping[int, AgofParams], base: AgofParams) -> ParamSet:
        """Per-sensor parameters as a set: shared when all are equal, else each its own over ``base``."""
        values = list(params.values())
        if values and all(p == values[0] for p in values):
            return cls(values[0])
        return cls(base, params)


class ParamStore:
    """The live parameters, and while a recording is on the timeline its own (:attr:`current` then)."""

    def __init__(self, params: AgofParams) -> None:
        self.live = ParamSet(params)
        self.timeline: ParamSet | None = None

    @property
    def current(self) -> ParamSet:
        """What the sliders show and change: the timeline's while a recording is on it, else the live ones."""
        return self.timeline if self.timeline is not None else self.live

    def set(self, params: AgofParams, sensor: int | None) -> None:
        """``params`` for ``sensor`` (or all) in the current slot."""
        new = self.current.with_params(params, sensor)
        if self.timeline is not None:
            self.timeline = new
        else:
            self.live = new

    def open_timeline(self, recorded: Mapping[int, AgofParams]) -> None:
        """A recording comes on the timeline with the parameters its estimates were filtered with."""
        self.timeline = ParamSet.of_sensors(recorded, self.live.base)

    def close_timeline(self) -> None:
        """Back to the live settings."""
        self.timeline = None
