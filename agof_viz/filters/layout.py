"""Named slots of a flat float64 array: the layout of a numba kernel's parameters, state or scratch.

numba reads one flat array fastest (a tuple of arrays or a record would make every call from Python pay
a type check per member) and takes module-level ints as compile-time constants. A :class:`Layout` hands
out those ints in the order the slots are declared, so each slot is declared once, on one line, and no
offset is numbered by hand::

    _S = Layout("state")
    S_Q = _S.add("q", 4)        # the quaternion: offsets 0-3
    S_BIAS = _S.add("bias", 3)  # 4-6
    _NS = _S.size               # 7
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from itertools import pairwise


@dataclass(frozen=True)
class Slot:
    """One named run of ``width`` entries starting at ``offset``."""

    name: str
    offset: int
    width: int
    none: float | None = None
    """The packed value that stands for ``None`` (optional parameters); None: the slot has no such value."""

    @property
    def end(self) -> int:
        """One past the slot's last entry."""
        return self.offset + self.width


class Layout:
    """An ordered declaration of slots; offsets and size follow from it."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._slots: dict[str, Slot] = {}

    def add(self, name: str, width: int = 1, *, none: float | None = None) -> int:
        """Declare the next slot and return its offset (the kernel's constant)."""
        if name in self._slots:
            raise ValueError(f"{self.name} layout: slot {name!r} declared twice")
        if width < 1:
            raise ValueError(f"{self.name} layout: slot {name!r} needs a width ≥ 1, got {width}")
        slot = Slot(name, self.size, width, none)
        self._slots[name] = slot
        return slot.offset

    @property
    def size(self) -> int:
        """Length of the array (the slots so far, end to end)."""
        return sum(s.width for s in self._slots.values())

    @property
    def slots(self) -> tuple[Slot, ...]:
        """The slots in declaration (= offset) order."""
        return tuple(self._slots.values())

    def __iter__(self) -> Iterator[Slot]:
        return iter(self.slots)

    def __len__(self) -> int:
        return len(self._slots)

    def __contains__(self, name: object) -> bool:
        return name in self._slots

    def __getitem__(self, name: str) -> Slot:
        return self._slots[name]

    def group(self, prefix: str) -> dict[str, int]:
        """``{name without prefix: offset}`` of the slots named ``prefix…``, in order (e.g. counters)."""
        return {s.name[len(prefix):]: s.offset for s in self._slots.values() if s.name.startswith(prefix)}

    def span(self, prefix: str) -> tuple[int, int]:
        """``(start, end)`` of the slots named ``prefix…``, which must follow each other (a block a kernel
        copies in one loop, e.g. the per-sample outputs)."""
        slots = [s for s in self._slots.values() if s.name.startswith(prefix)]
        if not slots:
            raise ValueError(f"{self.name} layout: no slot named {prefix!r}…")
        for before, after in pairwise(slots):
            if after.offset != before.end:
                raise ValueError(f"{self.name} layout: the {prefix!r}… slots are not contiguous "
                                 f"({before.name!r}, then {after.name!r})")
        return slots[0].offset, slots[-1].end

    def constants(self, prefix: str) -> dict[str, int]:
        """The module constants the slots are bound to by convention: ``prefix + NAME`` → offset."""
        return {prefix + s.name.upper(): s.offset for s in self._slots.values()}
