"""Shared fixtures: the synthetic scenario of agof-spec §4 (cached per session); hypothesis profiles."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
from hypothesis import settings

from agof_viz.synthetic import Scenario, agof_scenario

sys.path.insert(0, str(Path(__file__).parent))  # tests/madgwick.py, the baseline filter

# The suite is deterministic by default: hypothesis explores from a fixed seed, so CI finds the same
# examples every run. HYPOTHESIS_PROFILE=explore searches with fresh random seeds (and more examples).
settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("explore", deadline=None, print_blob=True, max_examples=1000)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(scope="session")
def scenario_a() -> Scenario:
    return agof_scenario(0)
