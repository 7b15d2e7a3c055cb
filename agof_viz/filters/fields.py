"""One table of the AGOF parameters a person sees: the viewer's filter controls and the lines that describe
a change are built from :data:`FIELDS`, and a session file stores parameters through
:func:`params_to_dict` / :func:`params_from_dict`.

Why one table: labels, units, ranges, the paper's values and which mode a field acts in were written
out once per control and again for the session format, and drifted apart. Here each shown field is one
row; everything else (the paper's value, the kind of each stored field) is read from
:class:`~agof_viz.filters.agof.AgofParams` itself, so the table cannot disagree with the filter.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from agof_viz.filters.agof import AgofParams

__all__ = ["FIELDS", "MODES", "PRESET_FIELDS", "Field", "by_name", "describe", "mode_of", "params_from_dict",
           "params_to_dict", "preset_fields"]

Kind = Literal["slider", "toggle", "number"]
Mode = Literal["paper", "recommended", "both"]
MODES: tuple[Literal["paper", "recommended"], ...] = ("paper", "recommended")

_PAPER = AgofParams.paper()
_RECOMMENDED = AgofParams.recommended()
DEG = math.degrees(1.0)


@dataclass(frozen=True)
class Field:
    """One parameter as a person sees it.

    Shown values are in display units: ``shown = stored × scale`` (radians shown in degrees). A
    ``toggle`` switches between two stored values ``options = (off, on)``. A field with ``optional``
    may be ``None`` (off): the control is a slider plus a tick box with that label."""

    name: str
    label: str
    """The control's label, with its unit (e.g. 'β (rad/s)'); unique in the viewer."""
    kind: Kind
    help: str
    """One line: what the field does, with the paper's equation or the spec's section."""
    mode: Mode = "both"
    """The preset in which it acts: in the other one the viewer hides it."""
    unit: str = ""
    scale: float = 1.0
    low: float = 0.0
    high: float = 1.0
    step: float = 0.01
    options: tuple[object, object] = (False, True)
    optional: str = ""
    off_value: float | None = None
    """The stored value an optional field's control shows while it is off, where the recommended mode has
    it off too (the gyro range: none given)."""
    needs: tuple[str, object] | None = None
    """(other field, stored value): this one has an effect only while the other has that value."""
    advanced: bool = False
    """A mechanism's switch or time constant rather than a gain or threshold: the viewer keeps it in a
    folder of its own, closed at first."""

    @property
    def paper(self) -> object:
        """The paper's value (from :meth:`AgofParams.paper`)."""
        return getattr(_PAPER, self.name)

    @property
    def in_paper(self) -> bool:
        """Whether the paper's algorithm uses this field at all (the tilt gain of the proportional
        correction, say, has no paper's value)."""
        return self.needs is None or getattr(_PAPER, self.needs[0]) == self.needs[1]

    @property
    def paper_text(self) -> str:
        """The paper's value as shown ('0.0756 rad/s', 'off'), or 'none' for a field it lacks."""
        return self.text(self.paper) if self.in_paper else "none"

    @property
    def fallback(self) -> object:
        """What the control shows while an optional field is off: the recommended mode's value (or
        ``off_value`` where that is off as well)."""
        value = getattr(_RECOMMENDED, self.name)
        return self.off_value if value is None else value

    def shown(self, stored: object) -> Any:
        """The control's value for a stored value (``None`` for an optional field that is off)."""
        if self.kind == "toggle":
            return stored == self.options[1]
        if stored is None:
            return None
        return float(stored) * self.scale  # type: ignore[arg-type]

    def stored(self, shown: object) -> object:
        """The parameter's value for a control's value (``None`` turns an optional field off)."""
        if self.kind == "toggle":
            return self.options[1] if shown else self.options[0]
        if shown is None:
            return None
        return float(shown) / self.scale  # type: ignore[arg-type]

    def text(self, stored: object) -> str:
        """A stored value as shown, with its unit: '0.0756 rad/s', '5°', 'on', 'off'."""
        if self.kind == "toggle":
            return "on" if self.shown(stored) else "off"
        return "off" if stored is None else _number(self.shown(stored), self.unit)

    def describe(self, stored: object) -> str:
        """A stored value in words, e.g. 'β = 0.1 rad/s', 'Dip test off', 'Proportional correction on'."""
        if self.kind == "toggle":
            return f"{self.label} {self.text(stored)}"
        if stored is None:
            return f"{self.optional} off"
        return f"{self.symbol} = {self.text(stored)}"

    @property
    def symbol(self) -> str:
        """The label without its unit."""
        return self.label.rsplit(" (", 1)[0] if self.label.endswith(")") else self.label

    def in_mode(self, params: AgofParams) -> bool:
        """Whether it belongs to the mode of ``params`` (the viewer hides it otherwise)."""
        return self.mode == "both" or mode_of(params) == self.mode

    def inactive(self, params: AgofParams) -> str:
        """Why this field does nothing with ``params`` ('' when it acts)."""
        if not self.in_mode(params):
            return f"only in the {self.mode} mode"
        if self.optional and getattr(params, self.name) is None:
            return f"used only when “{self.optional}” is ticked"
        if self.needs is not None:
            other, value = self.needs
            if getattr(params, other) != value:
                need = by_name(other)
                if need.kind == "toggle":
                    return f"used only when “{need.label}” is {'ticked' if need.shown(value) else 'unticked'}"
                return f"used only with {need.describe(value)}"
        return ""


def _number(value: float, unit: str) -> str:
    text = f"{value:.4g}".replace("-", "−")
    if not unit:
        return text
    if unit == "°":
        return text + unit
    return text + unit[1:] if unit.startswith("1/") else f"{text} {unit}"


FIELDS: tuple[Field, ...] = (
    Field("beta", "β (rad/s)", "slider", "Correction rate: the vector observations turn the estimate by at "
          "most 2β rad/s (eq. 20); with proportional correction only the cap of its rates.", unit="rad/s",
          high=0.5, step=0.0001),
    Field("zeta", "ζ (rad/s²)", "slider", "Gyro-bias learning rate of the paper's integrator (eq. 19, 21).",
          unit="rad/s²", high=0.05, step=0.0001, needs=("bias_rule", "eq19")),
    Field("rho_acc", "ρ_acc (weight)", "slider", "Weight of the accelerometer rows of ε (eq. 11).",
          high=5.0, step=0.05),
    Field("rho_mag", "ρ_mag (weight)", "slider", "Weight of the magnetometer rows of ε (eq. 11).",
          high=5.0, step=0.05),
    Field("eps_acc", "ε_acc (m/s²)", "slider", "The accelerometer is used only while | ‖a‖ − g | ≤ ε_acc "
          "(the paper's §IV-D2).", unit="m/s²", high=5.0, step=0.01),
    Field("eps_mag", "ε_mag (µT)", "slider", "The magnetometer is used only while | ‖m‖ − ‖m₀‖ | ≤ ε_mag "
          "(the paper's 0.02 gauss = 2 µT).", unit="µT", high=20.0, step=0.1),
    Field("gravity", "g (m/s²)", "number", "The g of the accelerometer test | ‖a‖ − g | ≤ ε_acc (local "
          "gravity, 9.78 at the equator to 9.83 at the poles).", unit="m/s²", low=0.0, high=20.0, step=0.01),
    Field("eps_dip", "Dip threshold (°)", "slider", "Also reject the magnetometer when its dip angle differs "
          "from the reference dip by more than this (docs/filter.md §3.5).", mode="recommended", unit="°",
          scale=DEG, low=0.5, high=30.0, step=0.5, optional="Dip test"),
    Field("delta_floor", "Gentle below (°)", "slider", "Errors smaller than this are corrected in "
          "proportion to their size instead of by a full step (docs/filter.md §3.6); 0 = always the full "
          "step (the paper's Δ/‖Δ‖).", mode="recommended", unit="°",
          scale=DEG, high=10.0, step=0.1, needs=("correction", "fixed"), advanced=True),
    Field("bias_freeze", "No bias learning while rejected", "toggle", "Do not learn the gyro bias from "
          "samples whose accelerometer or magnetometer reading was rejected (docs/filter.md §3.7).",
          mode="recommended", needs=("bias_rule", "eq19"), advanced=True),
    Field("mag_correction", "Magnetometer sets heading only", "toggle", "The magnetometer may only turn "
          "the estimate about the vertical; tilt comes from the accelerometer alone (docs/filter.md §3.3).",
          mode="recommended", options=("full", "heading_only"), advanced=True),
    Field("mag_ref", "North kept, dip followed", "toggle", "The magnetic north is the one found at the "
          "start; how steeply the field points down (the dip) is taken from each sample (docs/filter.md "
          "§3.3).", mode="recommended", options=("fixed", "dip_adaptive"), advanced=True),
    Field("correction", "Proportional correction", "toggle", "Correct tilt and heading in proportion to "
          "their errors, each rate capped at 2β, instead of a fixed 2β step.", mode="recommended",
          options=("fixed", "proportional"), advanced=True),
    Field("k_tilt", "Tilt gain (1/s)", "slider", "How fast the accelerometer pulls the tilt.",
          mode="recommended", unit="1/s", high=5.0, step=0.05, needs=("correction", "proportional")),
    Field("k_heading", "Heading gain (1/s)", "slider", "How fast the magnetometer turns the heading.",
          mode="recommended", unit="1/s", high=1.0, step=0.01, needs=("correction", "proportional")),
    Field("acc_lowpass", "Accelerometer low-pass (s)", "slider", "Time constant of the accelerometer "
          "low-pass in a gyro-propagated frame; 0 uses each raw sample.", mode="recommended", unit="s",
          high=10.0, step=0.1),
    Field("bias_rule", "Learn gyro bias at rest", "toggle", "Learn the gyro bias from the gyro itself "
          "while the sensor lies still, instead of the paper's integrator (eq. 19).", mode="recommended",
          options=("eq19", "rest"), advanced=True),
    Field("bias_motion_tau", "Learn bias in motion (s)", "slider", "Also learn the gyro bias while "
          "moving, where the accelerometer (and a trusted magnetometer) show it, over about this many "
          "seconds; 0 = off.", mode="recommended", unit="s", high=120.0, step=1.0,
          advanced=True),
    Field("predict_first", "Predict, then correct", "toggle", "Turn the estimate by the new gyro reading "
          "first, then compare it with the sample's accelerometer and magnetometer (one sample less lag; "
          "errata E13/E17).",
          mode="recommended", advanced=True),
    Field("gravity_ref", "Gravity as read at rest", "toggle", "The accelerometer test compares ‖a‖ with "
          "what this accelerometer reads at rest instead of g, so its scale error is not taken for "
          "acceleration.",
          mode="recommended", options=("fixed", "initial"), advanced=True),
    Field("gyr_range", "Gyro range (°/s)", "slider", "Readings at the range are saturated; off: the range "
          "is inferred from flat tops in the data.", unit="°/s", scale=DEG, low=100.0, high=4000.0,
          step=50.0, optional="Given gyro range", off_value=math.radians(500.0)),
    Field("sat_recovery", "Saturation recovery (s)", "slider", "After a saturated gyro: reconstruct the "
          "clipped rotation, then pull the tilt faster for this long; 0 = flag only.", mode="recommended",
          unit="s", high=5.0, step=0.1, advanced=True),
)

_BY_NAME = {f.name: f for f in FIELDS}
_STORED = dataclasses.fields(AgofParams)
_NUMERIC = frozenset(f.name for f in _STORED if "float" in str(f.type))
# The fields in which the two presets differ: switching the mode replaces exactly these, so the gains and
# anything else the user set (frame, gravity, init) stay.
PRESET_FIELDS: tuple[str, ...] = tuple(f.name for f in _STORED if getattr(_PAPER, f.name) != getattr(
    _RECOMMENDED, f.name))

_unknown = set(_BY_NAME) - {f.name for f in _STORED}
if _unknown or len(_BY_NAME) != len(FIELDS) or len({f.label for f in FIELDS}) != len(FIELDS):
    raise RuntimeError(f"FIELDS must name AgofParams fields once each, with unique labels ({_unknown})")


def by_name(name: str) -> Field:
    """The table's row for ``name`` (KeyError for a field the viewer does not show)."""
    return _BY_NAME[name]


def mode_of(params: AgofParams) -> Literal["paper", "recommended"]:
    """'paper' when every preset-specific field has the paper's value, else 'recommended'."""
    same = all(getattr(params, k) == getattr(_PAPER, k) for k in PRESET_FIELDS)
    return "paper" if same else "recommended"


def preset_fields(mode: str) -> dict[str, object]:
    """The preset-specific fields of ``mode`` (what switching the mode changes)."""
    ref = _PAPER if mode == "paper" else _RECOMMENDED
    return {k: getattr(ref, k) for k in PRESET_FIELDS}


def describe(changes: Mapping[str, object]) -> str:
    """Changed fields in words with the table's labels and units ('β = 0.1 rad/s, Dip test off'); a whole
    preset is named as such, a field the table does not show by its name."""
    for mode in MODES:
        if changes and dict(changes) == preset_fields(mode):
            return f"the {mode} mode"
    return ", ".join(_BY_NAME[k].describe(v) if k in _BY_NAME else f"{k} = {v!r}" for k, v in changes.items())


def params_to_dict(params: AgofParams) -> dict[str, Any]:
    """Every field, JSON-ready: JSON has no infinity, so non-finite floats become ``"inf"``/``"nan"``."""
    out: dict[str, Any] = {}
    for f in _STORED:
        v = getattr(params, f.name)
        out[f.name] = repr(float(v)) if isinstance(v, float) and not math.isfinite(v) else v
    return out


_PAPER_STORED = params_to_dict(_PAPER)  # the paper preset as a file stores it ("inf" for infinity)


def params_from_dict(d: Mapping[str, Any], unknown: list[str] | None = None) -> AgofParams:
    """:func:`params_to_dict` reversed (validated by AgofParams). Missing fields take their defaults, so an
    older file still loads: a preset-specific field the file lacks takes the value of the file's own mode
    (a paper-mode session written before a mechanism existed stays the paper mode), any other the
    recommended default. Fields this version does not know are left out and listed in ``unknown``."""
    known = {f.name for f in _STORED}
    present = [k for k in PRESET_FIELDS if k in d]
    paper = bool(present) and all(d[k] == _PAPER_STORED[k] for k in present)
    kw: dict[str, Any] = {k: v for k, v in preset_fields("paper").items() if k not in d} if paper else {}
    for k, v in d.items():
        if k not in known:
            if unknown is not None:
                unknown.append(k)
            continue
        if isinstance(v, str) and k in _NUMERIC:  # "inf", "-inf", "nan" of a numeric field
            v = float(v)
        kw[k] = v
    return AgofParams(**kw)
