"""The sensor calibrations in force: the calibrations folder, what is applied at the source edge, and the
one place that applies them.

Precedence (explicit since the folder and the setup could both give one): a sensor's calibration comes
from, first, the ``calibration`` of its :class:`~agof_viz.sources.remap.SensorMapping` (the setup's own,
given with ``mappings=`` to :class:`~agof_viz.pipeline.Pipeline`), else the folder's file of the sensor's
name. A mapping's calibration is the caller's choice for that port, so it wins; the pipeline says so in its
messages whenever it hides a file of the folder, instead of ignoring the file silently.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path

import numpy.typing as npt

from agof_viz.calibration import SensorCalibration, load_calibrations
from agof_viz.core import sensor_name
from agof_viz.pipeline.jobs import compose
from agof_viz.sources.remap import SensorMapping
from agof_viz.sources.source import ThreadedSource

__all__ = ["CalibrationStore", "mapped_calibrations"]


def mapped_calibrations(mappings: object) -> dict[str, int]:
    """Sensor name → id of the sensors whose mapping carries its own calibration (which wins)."""
    if not isinstance(mappings, Mapping):
        return {}
    return {(m.name or sensor_name(sid)): sid for sid, m in mappings.items()
            if isinstance(m, SensorMapping) and m.calibration is not None}


class CalibrationStore:
    """The calibrations of the folder ``folder``, applied by sensor name; the pipeline thread writes it."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self._by_name: dict[str, SensorCalibration] = {}
        if self.folder.is_dir():  # saved calibrations are loaded at start
            self._by_name = dict(load_calibrations(self.folder, strict=False))

    def copy(self) -> dict[str, SensorCalibration]:
        return dict(self._by_name)

    def names(self) -> tuple[str, ...]:
        return tuple(sorted(self._by_name))

    def __bool__(self) -> bool:
        return bool(self._by_name)

    def load(self) -> dict[str, SensorCalibration]:
        """What the folder holds (CalibrationError names the bad files; nothing is applied then)."""
        return dict(load_calibrations(self.folder)) if self.folder.is_dir() else {}

    def replace_all(self, calibrations: Mapping[str, SensorCalibration]) -> None:
        self._by_name = dict(calibrations)

    def save(self, name: str, sensor: int, *, gyr_bias: npt.ArrayLike | None = None, mag: object = None,
             note: str | None = None) -> Path:
        """Compose a new result with the calibration applied to ``name`` (its samples were corrected by it),
        save it in the folder and keep it (CalibrationError or OSError: nothing kept)."""
        base = self._by_name.get(name) or SensorCalibration.identity(name, sensor)
        cal = compose(base, gyr_bias=gyr_bias, mag=mag)
        if note is not None:
            cal = replace(cal, quality={**cal.quality, "gyr_bias_from": note})
        path = cal.save(self.folder)
        self._by_name = {**self._by_name, name: cal}  # a new dict: a reader never sees one change under it
        return path

    def source_options(self, options: Mapping[str, object]) -> dict[str, object]:
        """The options to open a source with: these calibrations unless the options give their own."""
        out = dict(options)
        if self._by_name:
            out.setdefault("calibrations", self.copy())
        return out

    def apply(self, source: ThreadedSource | None) -> None:
        """The one place calibrations reach a source: from its next sample on."""
        if source is not None:
            source.set_calibrations(self.copy())

    def hidden(self, mappings: object) -> list[str]:
        """The folder's calibrations that a mapping's own hides (see the module's precedence)."""
        return sorted(set(mapped_calibrations(mappings)) & set(self._by_name))
