"""How the AGOF kernel is compiled: numba's options for its functions, and the check that keeps numba's
on-disk cache from serving a kernel compiled from other sources.

Why the check: numba's cache follows each function's own file. The kernel is split over several modules
(:mod:`~agof_viz.filters.linalg`, :mod:`~agof_viz.filters.phases`, :mod:`~agof_viz.filters.selection`,
:mod:`~agof_viz.filters.kernel`) and compiles in the slot offsets and option codes of others
(:mod:`~agof_viz.filters.params`, :mod:`~agof_viz.filters.state`) and the rotations of
:mod:`agof_viz.quaternion`; an edit there leaves ``step`` in the cache as it was. So a checksum of all
these sources (:func:`sources_stamp`) is kept in a file beside numba's cache; at import,
:func:`drop_stale` compares it with the files as they are and, where they differ, empties the cache of
every kernel function, which then compiles afresh. (The stamp was once a compiled function's constant:
an edit of that function's own file made numba recompile it with the new stamp, so the other files'
stale caches were kept — an edit of the joint kernel and its slot layout together served a grid compiled
for the old slots.)
"""

from __future__ import annotations

import types
import zlib
from collections.abc import Iterable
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


def drop_stale(name: str, stamp: int, modules: Iterable[types.ModuleType]) -> bool:
    """Empty numba's cache of the modules' compiled functions unless the stamp file ``name`` beside it
    holds ``stamp`` (the sources the cache was compiled from), then write ``stamp`` there; True when it
    emptied. Runs before any kernel function is called, so none has loaded a stale version yet. Without
    a writable cache (numba then compiles in memory) nothing is kept, so nothing can be stale."""
    caches = [d._cache for d in dispatchers(modules)  # numba's own attribute: without it, nothing to empty
              if hasattr(getattr(d, "_cache", None), "flush")]
    if not caches:
        return False
    where = getattr(caches[0], "_cache_path", None)
    path = Path(str(where)) / f"{name}.sources-stamp" if where else None
    try:
        if path is not None and path.read_text().strip() == str(stamp):
            return False
    except OSError:
        pass  # none yet (a fresh cache, or one an older version wrote): emptied, to be sure
    for cache in caches:
        cache.flush()
    if path is None:  # nowhere to keep the stamp (another numba): emptied at every import, never stale
        return True
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(f"{stamp}\n")
    except OSError:
        pass  # a read-only install: numba cannot save there either
    return True
