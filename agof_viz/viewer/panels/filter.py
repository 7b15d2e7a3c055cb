"""The Filter folder: one control per row of :data:`agof_viz.filters.fields.FIELDS`, for both sensors
(linked) or one.

The controls show the parameters of the latest snapshot (``base_params`` when linked, else the edited
sensor's ``params``); a change becomes :meth:`Pipeline.change_params` and the line below shows the
pipeline's answer. The panel keeps no parameters of its own: only the id of its newest request, so that
while that request is pending a snapshot from before it does not put the controls back.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from decimal import Decimal
from typing import Any

import viser

from agof_viz.filters.agof import AgofParams
from agof_viz.filters.fields import FIELDS, MODES, Field, by_name, describe, mode_of, preset_fields
from agof_viz.pipeline import Pipeline, Snapshot
from agof_viz.viewer.panels.base import (
    Feedback,
    md,
    on_change,
    on_click,
    origin,
    quietly,
    sensor_choices,
    sensor_id,
    show,
    touched,
    update_choices,
)


def limited(field: Field, params: AgofParams) -> str:
    """What a control that acts only in part does with ``params``, in the table's labels ('' when it acts
    as its help says). β in the recommended mode: the proportional correction turns the estimate at the
    tilt and heading gains times the error, capped at 2β, so above what the gains ask β changes nothing."""
    if field.name == "beta" and params.correction == "proportional":
        return (f"β only caps each correction rate at 2β; below the cap {by_name('k_tilt').symbol} and "
                f"{by_name('k_heading').symbol} act ({by_name('correction').describe('proportional')})")
    return ""


def step_digits(step: float) -> int:
    """Decimals of a field's step (0.01 → 2, 50 → 0): what its number box shows."""
    return max(0, -int(Decimal(repr(float(step))).normalize().as_tuple().exponent))


PAPER_MARK = (0.15, 0.85)
"""The part of a slider's range (as fractions) where the paper's value is labelled "paper"; nearer an end
the label would overlap the end's number, so it is an unlabelled dot there (the hint gives the value)."""


def slider_marks(low: float, top: float, paper: float | None) -> tuple[float | tuple[float, str], ...]:
    """The ends, numbered; the paper's value "paper" (a dot near an end)."""
    marks: list[float | tuple[float, str]] = [(low, f"{low:g}"), (top, f"{top:g}")]
    if paper is not None and low <= paper <= top:
        at = (paper - low) / (top - low) if top > low else 0.0
        marks.append((paper, "paper") if PAPER_MARK[0] <= at <= PAPER_MARK[1] else paper)
    return tuple(sorted(marks, key=lambda m: m if isinstance(m, float) else m[0]))


class FieldControl:
    """The control of one table row (slider, tick box or number), with a tick box for an optional field.

    Its first value is rounded to the field's step: viser fixes a number box's decimals from the values
    it is created with, and 1/9 or 500.00000000000006 (500° in radians and back) filled the box with
    digits."""

    def __init__(self, gui: viser.GuiApi, field: Field, value: object) -> None:
        self.field = field
        paper = field.paper
        self._hint = f"{field.help} Paper: {field.paper_text}."
        self.toggle: viser.GuiCheckboxHandle | None = None
        if field.optional:
            self.toggle = gui.add_checkbox(field.optional, value is not None, hint=self._hint)
        shown = field.shown(field.fallback if value is None else value)
        self.handle: viser.GuiInputHandle[Any]
        if field.kind == "toggle":
            self.handle = gui.add_checkbox(field.label, bool(shown), hint=self._hint)
        elif field.kind == "number":
            shown = round(float(shown), step_digits(field.step))
            self.handle = gui.add_number(field.label, shown, min=field.low, max=field.high, step=field.step,
                                         hint=self._hint)
        else:
            shown = round(float(shown), step_digits(field.step))
            top = max(field.high, shown)
            at = round(field.shown(paper), step_digits(field.step)) \
                if field.in_paper and isinstance(paper, float) else None
            self.handle = gui.add_slider(field.label, field.low, top, field.step, shown, hint=self._hint,
                                         marks=slider_marks(field.low, top, at))
        # a line right under a control that may act only in part (β: a cap under proportional correction)
        self.note = gui.add_markdown("") if field.name == "beta" else None

    @property
    def handles(self) -> tuple[viser.GuiInputHandle[Any], ...]:
        return (self.handle,) if self.toggle is None else (self.toggle, self.handle)

    def value(self) -> object:
        """The stored value the controls say (``None``: an optional field ticked off)."""
        if self.toggle is not None and not self.toggle.value:
            return None
        return self.field.stored(self.handle.value)

    def touched(self) -> bool:
        """A person moved it a moment ago (its request may not even be posted yet)."""
        return any(touched(h) for h in self.handles)

    def show(self, params: AgofParams) -> None:
        """Put the controls to ``params`` (call quietly)."""
        value = getattr(params, self.field.name)
        if self.toggle is not None:
            self.toggle.value = value is not None
        if value is not None:
            shown = self.field.shown(value)
            if isinstance(self.handle, viser.GuiSliderHandle) and shown > self.handle.max:
                self.handle.max = shown
            self.handle.value = shown

    def activity(self, params: AgofParams) -> str:
        """Hide the controls outside their mode, grey them out where they do nothing with ``params``, and
        say why in the hint; returns the reason for a greyed-out control ('' when it acts or is hidden)."""
        reason = self.field.inactive(params)
        visible = self.field.in_mode(params)
        for h in self.handles:
            h.visible = visible
        self.handle.disabled = bool(reason)
        part = "" if reason else limited(self.field, params)
        self.handle.hint = self._hint + (f" Inactive now: {reason}." if reason else "") + (
            f" Now: {part}." if part else "")
        if self.note is not None:
            show(self.note, f"_{md(part)}._" if part and visible else "")
        return reason if visible else ""


def recommended_fields() -> dict[str, object]:
    """Every field of the table and every preset-specific one at the recommended mode's value."""
    rec = AgofParams.recommended()
    return {**preset_fields("recommended"), **{f.name: getattr(rec, f.name) for f in FIELDS}}


class FilterPanel:
    """Linked/Sensor, Mode, the table's controls, Reset to recommended, Reset to paper values, Reset filter
    and the answer."""

    def __init__(self, gui: viser.GuiApi, pipeline: Pipeline, snap: Snapshot) -> None:
        self.pipeline = pipeline
        self._lock = threading.RLock()  # posting a request and showing a snapshot do not interleave
        self._pending = 0  # id of the newest parameter request this panel posted
        p = snap.base_params
        self.linked = gui.add_checkbox("Linked (both sensors)", True,
                                       hint="one set of parameters for both sensors; untick to tune one")
        self.sensor_select = gui.add_dropdown("Sensor", sensor_choices(snap), visible=False)
        self.mode = gui.add_dropdown("Mode", MODES, initial_value=mode_of(p),
                                     hint="paper: the printed algorithm with only the crash/divergence "
                                          "errata fixed; recommended: the fixes of docs/filter.md §3 and the "
                                          "mechanisms for real recordings (docs/recommended-mode.md)")
        self.marks_note = gui.add_markdown("_Under a slider, **paper** (or a dot near its end) marks the "
                                           "paper's value._")
        # gains and thresholds first; the mechanisms' switches in a folder closed at first (short column)
        self.controls = {f.name: FieldControl(gui, f, getattr(p, f.name)) for f in FIELDS if not f.advanced}
        with gui.add_folder("Mechanisms", expand_by_default=False):
            for f in (f for f in FIELDS if f.advanced):
                self.controls[f.name] = FieldControl(gui, f, getattr(p, f.name))
        self.inactive = gui.add_markdown("")
        self.reset_recommended = gui.add_button("Reset to recommended",
                                                hint="every field and switch back to the recommended mode's "
                                                     "values (switching the mode alone keeps the gains)")
        self.reset_paper = gui.add_button("Reset to paper values",
                                          hint="the fields of both modes (β, ζ, ρ, ε, g) back to the paper's "
                                               "values; the mode stays")
        self.reset_filter = gui.add_button("Reset filter",
                                           hint="restart both filters: initialise again from a still window")
        self.feedback = Feedback(gui, "filter", snap)
        with quietly():
            self._show(p, force=True)
        for control in self.controls.values():
            for h in control.handles:
                on_change(h, lambda c=control: self._post({c.field.name: c.value()}))
        on_change(self.mode, lambda: self._post(preset_fields(self.mode.value)))
        on_change(self.linked, self._on_linked)
        on_change(self.sensor_select, self._on_sensor)
        on_click(self.reset_recommended, lambda: self._post(recommended_fields()))
        on_click(self.reset_paper, lambda: self._post({f.name: f.paper for f in FIELDS if f.mode == "both"}))
        on_click(self.reset_filter, self._reset_filter)

    # --- what the controls edit ---------------------------------------------------------------------
    def _target(self) -> int | None:
        """The sensor the controls edit; ``None`` for both (linked)."""
        return None if self.linked.value else sensor_id(self.sensor_select.value)

    def _target_name(self) -> str:
        target = self._target()
        if target is None:
            return "both sensors"
        return next((c.split(": ", 1)[-1] for c in self.sensor_select.options if sensor_id(c) == target),
                    f"sensor {target}")

    @staticmethod
    def _params_of(snap: Snapshot, target: int | None) -> AgofParams:
        return snap.base_params if target is None else snap.params.get(target, snap.base_params)

    # --- requests ----------------------------------------------------------------------------------
    def _post(self, changes: Mapping[str, object]) -> None:
        """Ask the pipeline for ``changes``; a value the parameters refuse is refused here at once and its
        control put back, so nothing is posted."""
        with self._lock:
            target = self._target()
            current = self.pipeline.params(target)
            try:
                current.replace(**changes)
            except (ValueError, TypeError) as exc:
                self.feedback.note(f"**Not applied:** {md(describe(changes))}: {md(exc)}")
                with quietly():
                    for name in changes:
                        if name in self.controls:
                            self.controls[name].show(current)
                return
            self._pending = self.pipeline.change_params(changes, target, origin=origin())
            self.feedback.asked()

    def _on_linked(self) -> None:
        with self._lock:
            self.sensor_select.visible = not self.linked.value
            if self.linked.value:  # the sensor shown so far gives both its parameters
                shown = self.pipeline.params(sensor_id(self.sensor_select.value))
                self._pending = self.pipeline.set_params(shown, sensor=None, origin=origin())
                self.feedback.asked()
            else:
                self._on_sensor()

    def _on_sensor(self) -> None:
        with self._lock, quietly():
            self._show(self.pipeline.params(self._target()), force=True)
        self.feedback.note(f"Parameters per sensor: editing {md(self._target_name())}.")

    def _reset_filter(self) -> None:
        self.pipeline.reset_filters()
        self.feedback.asked()

    # --- showing a snapshot ---------------------------------------------------------------------------
    def refresh(self, snap: Snapshot) -> None:
        with self._lock:
            update_choices(self.sensor_select, snap)
            if self._pending <= snap.applied_request:
                with quietly():
                    self._show(self._params_of(snap, self._target()))
        self.feedback.refresh(snap)

    def _show(self, p: AgofParams, force: bool = False) -> None:
        """Every control to ``p`` (call quietly), except one a person is moving; greyed ones say why."""
        self.mode.value = mode_of(p)
        lines = []
        for c in self.controls.values():
            if force or not c.touched():
                c.show(p)
            why = c.activity(p)
            if why:
                lines.append(f"- {md(c.field.symbol)}: {md(why)}")
        text = "_Paper mode: the recommended mode's options are hidden._" if mode_of(p) == "paper" else ""
        if lines:
            text += ("\n\n" if text else "") + "**Inactive now** (greyed out):\n" + "\n".join(lines)
        show(self.inactive, text)
