"""What every folder of the control panel shares: quiet writes to controls, markdown that is only sent when
it changed, and a feedback line that shows the pipeline's answers.

Why quiet writes: viser runs a control's ``on_update`` callbacks for Python assignments too, synchronously
in the assigning thread, so a thread-local flag tells the panel's own writes (showing a snapshot) apart
from a person's (which become requests). A browser's change runs the callbacks on viser's thread pool.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, Protocol

import viser

from agof_viz.pipeline import FORE, UPPER, Snapshot

_local = threading.local()
_MD_SPECIAL = str.maketrans({c: "\\" + c for c in "\\`*_[]<>#|~"})
SENSOR_NAMES = {UPPER: "upper arm", FORE: "forearm"}
TOUCHED = 0.3  # s after a person moved a control during which a snapshot does not overwrite it


class Section(Protocol):
    """One folder of the panel: it only ever reads snapshots."""

    def refresh(self, snap: Snapshot) -> None: ...


def md(text: object) -> str:
    """Text shown verbatim in markdown (file names and error messages contain '_' and '*')."""
    return " ".join(str(text).split()).translate(_MD_SPECIAL)


def deg(value: float) -> str:
    """Degrees as a clinician reads them: one decimal and a real minus sign (never "−0.0°")."""
    shown = round(value, 1) + 0.0  # + 0.0 turns −0.0 into 0.0
    return f"{shown:.1f}°".replace("-", "−")


@contextlib.contextmanager
def quietly() -> Iterator[None]:
    """Assign control values without acting on them."""
    before = getattr(_local, "quiet", False)
    _local.quiet = True
    try:
        yield
    finally:
        _local.quiet = before


def on_change(handle: viser.GuiInputHandle[Any], action: Callable[[], None]) -> None:
    """Run ``action`` when a person (not the panel itself) changes ``handle``."""
    def callback(event: viser.GuiEvent) -> None:
        if not getattr(_local, "quiet", False):
            _local.client = event.client_id
            action()

    handle.on_update(callback)


def on_click(button: viser.GuiButtonHandle, action: Callable[[], None]) -> None:
    def callback(event: viser.GuiEvent) -> None:
        _local.client = event.client_id
        action()

    button.on_click(callback)


def on_upload(button: viser.GuiUploadButtonHandle, action: Callable[[], None]) -> None:
    def callback(event: viser.GuiEvent) -> None:
        _local.client = event.client_id
        action()

    button.on_upload(callback)


def origin() -> str:
    """Who made the change being handled, for the answer every tab shows: all browser tabs share one panel
    and steer one filter, so a change says which tab it came from."""
    client = getattr(_local, "client", None)
    return "" if client is None else f"browser tab {client}"


def touched(handle: viser.GuiInputHandle[Any]) -> bool:
    """A person moved ``handle`` a moment ago: viser has set its value but the callback that turns it into
    a request may not have run yet, so showing an older snapshot now would undo the move."""
    return time.time() - handle.update_timestamp < TOUCHED


def show(handle: viser.GuiMarkdownHandle, text: str) -> None:
    """Send markdown only when it changed (the panel refreshes 10 times a second)."""
    if handle.content != text:
        handle.content = text


def sensor_choices(snap: Snapshot) -> tuple[str, ...]:
    """'0: upper_arm', '1: forearm': the ids with the names the source gives."""
    names = {sid: f"sensor {sid}" for sid in SENSOR_NAMES} | {sid: v.name for sid, v in snap.sensors.items()}
    return tuple(f"{sid}: {name}" for sid, name in sorted(names.items()))


def sensor_id(choice: str) -> int:
    return int(choice.split(":", 1)[0])


def update_choices(dropdown: viser.GuiDropdownHandle[str], snap: Snapshot) -> None:
    """New sensor names into a sensor dropdown, keeping the chosen id."""
    choices = sensor_choices(snap)
    if choices == tuple(dropdown.options):
        return
    keep = sensor_id(dropdown.value)
    with quietly():
        dropdown.options = choices
        dropdown.value = next((c for c in choices if sensor_id(c) == keep), choices[0])


_UNSET = object()


class Feedback:
    """The pipeline's answer to the last request of one topic (``Snapshot.feedback``), or a refusal the
    panel gave at once (a bad value never becomes a request), shown until the next answer arrives.

    An answer belongs to the state it arrived in (``context`` of :meth:`refresh`: the run, say, or the
    run and the recording): once that state has changed, the answer is stale and no longer shown ("Nothing
    to export" after a session was saved, an A/B line of a replay after going back to live)."""

    def __init__(self, gui: viser.GuiApi, topic: str, snap: Snapshot) -> None:
        self.topic = topic
        self._answer = snap.feedback.get(topic, "")
        self._note: tuple[str, str] | None = None  # (markdown, the answer it was written over)
        self._seen: tuple[str, object] = (self._answer, _UNSET)  # an answer and the context it came in
        self._stale = False
        self.handle = gui.add_markdown(md(self._answer))

    @property
    def content(self) -> str:
        return self.handle.content

    def note(self, text: str) -> None:
        """Show ``text`` (markdown) now, in place of the pipeline's answer until that changes."""
        self._note = (text, self._answer)
        show(self.handle, text)

    def asked(self) -> None:
        """A request of this topic was posted: its answer is what to show next (the same words again
        too: they answer a request made in the state of now)."""
        self._note = None
        self._seen, self._stale = (self._answer, _UNSET), False

    def refresh(self, snap: Snapshot, context: object = None) -> None:
        self._answer = answer = snap.feedback.get(self.topic, "")
        seen, where = self._seen
        if answer != seen or where is _UNSET:  # a new answer: it belongs to the state it arrived in
            self._seen, self._stale = (answer, context), False
        elif context != where:
            self._stale = True
        note = self._note
        if note is not None and note[1] != answer:
            self._note = note = None
        show(self.handle, note[0] if note is not None else "" if self._stale else md(answer))
