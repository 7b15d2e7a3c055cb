"""Benchmarks: ``python -m agof_viz.bench <name>`` (``--help`` lists them)."""

from pathlib import Path


def shared_data(name: str) -> Path:
    """``shared/data/<name>`` beside the checkout or the working directory, where the benchmarks' real
    recordings live (read from there, never copied); the relative path when neither has it."""
    for base in (Path.cwd(), Path(__file__).resolve().parents[2]):
        candidate = base.parent / "shared" / "data" / name
        if candidate.is_dir():
            return candidate
    return Path("../shared/data") / name
