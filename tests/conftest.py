"""Shared fixtures: the synthetic scenario of agof-spec §4 (cached per session)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from agof_viz.synthetic import Scenario, agof_scenario


@pytest.fixture(scope="session")
def scenario_a() -> Scenario:
    return agof_scenario(0)
