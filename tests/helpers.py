"""Small helpers shared by the tests: waiting on a condition, and where the BROAD data lives."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

BROAD_ENV = "AGOF_BROAD"
"""Environment variable naming the BROAD folder (default: ``../shared/data/broad`` beside the clone)."""


def wait_until(pred: Callable[[], object], timeout: float = 10.0, step: float = 0.02) -> bool:
    """Poll ``pred`` until it is true or ``timeout`` seconds pass; its last answer decides."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())


def _shared(env: str, name: str) -> Path:
    """``$env``, else ``../shared/data/<name>`` next to this clone (absent in a fresh clone: the tests that
    read it then skip)."""
    value = os.environ.get(env)
    return Path(value) if value else Path(__file__).resolve().parents[1].parent / "shared" / "data" / name


def broad_dir() -> Path:
    """The BROAD trials folder the ``broad`` tests read (``$AGOF_BROAD``)."""
    return _shared(BROAD_ENV, "broad")


def broad_missing(folder: Path | None = None) -> str | None:
    """Why the ``broad`` tests cannot run (the skip reason), or None when the folder is there."""
    folder = broad_dir() if folder is None else folder
    if folder.is_dir():
        return None
    return f"BROAD data not present at {folder} (set {BROAD_ENV} to the folder of BROAD trials)"


DFJIMU_ENV = "AGOF_DFJIMU"


def dfjimu_dir() -> Path:
    """The dfjimu recordings the ``broad``-marked joint tests read (``$AGOF_DFJIMU``)."""
    return _shared(DFJIMU_ENV, "dfjimu")
