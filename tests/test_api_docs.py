"""docs/api.md is runnable: its Python blocks, executed in order in one namespace, run without error (each
block asserts what it shows)."""

from __future__ import annotations

import re
from pathlib import Path

PAGE = Path(__file__).resolve().parents[1] / "docs" / "api.md"
BLOCK = re.compile(r"^```python\n(.*?)^```", re.DOTALL | re.MULTILINE)


def test_the_page_has_examples_for_each_part_of_the_api():
    code = "\n".join(BLOCK.findall(PAGE.read_text(encoding="utf-8")))
    for name in ("agof_batch", "state=", "Agof(", "track_pair", "JointTracker", "UpperLimb"):
        assert name in code, name


def test_every_code_block_runs(capsys):
    namespace: dict[str, object] = {}
    blocks = BLOCK.findall(PAGE.read_text(encoding="utf-8"))
    assert len(blocks) >= 4
    for i, block in enumerate(blocks):
        exec(compile(block, f"{PAGE.name} block {i + 1}", "exec"), namespace)
    assert "relative orientation off by" in capsys.readouterr().out
