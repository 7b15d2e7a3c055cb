"""How the AGOF kernel is compiled: numba's options for its functions, and the check that keeps numba's
on-disk cache from serving a kernel compiled from other sources.

Why the check: numba's cache follows each function's own file. The kernel is split over several modules
(:mod:`~agof_viz.filters.linalg`, :mod:`~agof_viz.filters.phases`, :mod:`~agof_viz.filters.selection`,
:mod:`~agof_viz.filters.kernel`) and compiles in the slot offsets and option codes of others
(:mod:`~agof_viz.filters.params`, :mod:`~agof_viz.filters.state`) and the rotations of
:mod:`agof_viz.quaternion`; an edit there leaves ``step`` in the cache as it was. So the kernel compiles
in one more constant, a checksum of all these sources (:func:`sources_stamp`); at import,
:func:`drop_stale` compares the cached one with the files as they are and, where they differ, empties the
cache of every kernel function, which then compiles afresh.
"""

from __future__ import annotations

import types
import zlib
from collections.abc import Callable, Iterable
from pathlib import Path

from numba.core.cpu import CPUTargetOptions
from numba.core.registry import CPUDispatcher

# The kernel allocates nothing and touches only arrays its caller holds for the whole call, so numba's
# reference counting (NRT) has nothing to protect here; left on, it costs an atomic incref/decref pair per
# array at every function boundary, ~10 % of a sample. The phases of ``step`` are inlined into it, as
# fast as one long function; as plain calls, which pass every array field by field, up to 20 % slower.
# ``_nrt`` is numba's own (underscored) target option; a numba without it just keeps NRT on.
KERNEL: dict[str, object] = {"cache": True, **({"_nrt": False} if hasattr(CPUTargetOptions, "_nrt") else {})}
"""Options of every compiled function of the kernel."""
PHASE = {**KERNEL, "inline": "always"}
"""Options of a phase of ``step``: inlined into it."""


def sources_stamp(modules: Iterable[types.ModuleType]) -> int:
    """A checksum (CRC-32) of the modules' source files, in the order given."""
    crc = 0
    for module in modules:
        crc = zlib.crc32(Path(str(module.__file__)).read_bytes(), crc)
    return crc


def dispatchers(modules: Iterable[types.ModuleType]) -> list[CPUDispatcher]:
    """The compiled functions defined in the modules (not those they import)."""
    return [obj for m in modules for obj in vars(m).values()
            if isinstance(obj, CPUDispatcher) and obj.py_func.__module__ == m.__name__]


def drop_stale(compiled_stamp: Callable[[], int], stamp: int, modules: Iterable[types.ModuleType]) -> bool:
    """Empty numba's cache of the modules' compiled functions when ``compiled_stamp()`` (a compiled
    function that returns the stamp it was compiled with) is not ``stamp``; True when it did. Runs before
    any kernel function is called, so none has loaded a stale version yet."""
    if compiled_stamp() == stamp:
        return False
    for d in dispatchers(modules):
        cache = getattr(d, "_cache", None)  # numba's own attribute; without it there is nothing to empty
        if cache is not None and hasattr(cache, "flush"):
            cache.flush()
    return True
