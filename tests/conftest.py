"""Shared fixtures: the synthetic scenario of docs/filter.md §4 (cached per session); hypothesis profiles; the
markers' rules (``slow``, ``browser``, ``broad``: see pyproject's pytest options) and the BROAD folder.

``python -m pytest -q -m "not slow"`` is the quick loop (no browser, no BROAD data, nothing over ~3 s);
``python -m pytest -q`` (CI) runs everything. Tests that read BROAD skip, with the reason, when its
folder is absent (a fresh clone without ../shared); ``AGOF_BROAD=/path`` points them elsewhere.
"""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

import pytest
from hypothesis import settings

from agof_viz.synthetic import Scenario, agof_scenario

sys.path.insert(0, str(Path(__file__).parent))  # tests/madgwick.py, the baseline filter; tests/helpers.py

from helpers import broad_dir, broad_missing

pytest_plugins = ["pytester"]  # the markers' own tests run small pytest sessions

# The suite is deterministic by default: hypothesis explores from a fixed seed, so CI finds the same
# examples every run. HYPOTHESIS_PROFILE=explore searches with fresh random seeds (and more examples).
settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("explore", deadline=None, print_blob=True, max_examples=1000)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


# Slow tests in files whose owners keep their decorators, marked here by name (measured with --durations
# on 2 busy cores): over ~3 s, or a subprocess or real-time wait of 2–3 s where the quick loop keeps a
# sibling (the virtual board command stays quick in one format). A parametrised name without ``[…]``
# covers every case. A listed test that no longer exists is reported, so a rename cannot drop a mark.
SLOW_TESTS = (
    "tests/test_agof_api.py::test_compiled_equals_interpreted",  # two interpreters, one without the JIT
    "tests/test_bench.py::test_launch_tracks_the_simulator",  # launch.py for 6 s of real time
    "tests/test_bench.py::test_demo_runs",  # subprocesses that compile the kernels when the cache is cold
    "tests/test_bench.py::test_speed_bench_writes_every_line_it_prints",
    "tests/test_calibration.py::test_fit_never_raises_anything_else",
    "tests/test_export.py::test_cli_default_location_and_out",
    "tests/test_export.py::test_a_paper_mode_session_exports_its_recorded_estimates_and_refilter_says_so",
    "tests/test_limb.py::test_limb_bench_meets_targets",
    "tests/test_paper_table.py::test_bench_runs_and_writes_its_fields",  # these two share the bench run
    "tests/test_paper_table.py::test_agof_recommended_stays_below_two_degrees",
    "tests/test_pipeline.py::test_gyro_bias_step_saves_and_applies_a_calibration",  # 3 s still + 2 s moving
    # minutes of a session through the live pipeline and its elbow (4–18 s each on 2 cores)
    "tests/test_pipeline.py::test_without_magnetometers_the_elbow_angles_are_right_over_a_five_minute_session",
    "tests/test_pipeline.py::test_the_elbows_fitted_axes_set_the_segment_axes_so_a_wrong_facing_does_not_skew_"
    "the_elbow",
    "tests/test_pipeline.py::test_without_magnetometers_the_elbow_constraint_carries_the_forearm_heading",
    "tests/test_pipeline.py::test_a_flat_out_session_records_the_same_angles_whatever_its_batches",
    "tests/test_pipeline.py::test_after_the_forearm_was_lost_its_first_row_is_not_converged_until_the_tracker_"
    "checks",
    "tests/test_recording.py::test_record_cli_writes_all_five_files",
    "tests/test_recording.py::test_sigkill_leaves_a_session_that_loads_up_to_the_last_flush",
    "tests/test_recording.py::test_the_pipeline_records_parameter_changes_at_their_sample_time",
    "tests/test_recording.py::test_a_full_disk_stops_the_recording_keeps_tracking_and_what_was_written_loads",
    "tests/test_sources.py::test_pty_two_sensors_200hz_for_10s_nothing_lost",  # 10 s of real time
    "tests/test_sources.py::test_two_boards_on_two_ports_share_one_time_base",
    "tests/test_sources.py::test_pty_one_percent_corrupted_exactly_those_lost_and_counted",
    "tests/test_sources.py::test_virtual_board_over_tcp",
    *(f"tests/test_sources.py::test_virtual_board_command_serves_every_format[{f}]"
      for f in ("marr", "motioncal", "motioncal-uni", "ximu3", "ximu3-binary")),
)


def _reads_broad(item: pytest.Item) -> bool:
    """Marked ``broad``, or guarded by a skipif that names the BROAD data (the older per-file guards)."""
    if item.get_closest_marker("broad") is not None:
        return True
    return any("BROAD" in str(m.kwargs.get("reason", "")) for m in item.iter_markers("skipif"))


@pytest.hookimpl(tryfirst=True)  # before ``-m`` deselects: the markers added here count
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    listed = set(SLOW_TESTS)  # pre-deselection: every collected test
    for item in items:
        if listed & {item.nodeid, item.nodeid.split("[")[0]} and item.get_closest_marker("slow") is None:
            item.add_marker(pytest.mark.slow)
        if _reads_broad(item) and item.get_closest_marker("broad") is None:
            item.add_marker(pytest.mark.broad)
        # a browser start or a BROAD trial takes seconds: both are slow by definition
        if item.get_closest_marker("broad") or item.get_closest_marker("browser"):
            if item.get_closest_marker("slow") is None:
                item.add_marker(pytest.mark.slow)
    modules = {item.nodeid.split("::")[0]: getattr(item, "module", None) for item in items}
    for name in SLOW_TESTS:
        file, func = name.split("[")[0].split("::")
        if modules.get(file) is not None and not hasattr(modules[file], func):  # renamed or removed
            warnings.warn(f"conftest SLOW_TESTS names {name}, which does not exist", stacklevel=1)


def pytest_runtest_setup(item: pytest.Item) -> None:
    if item.get_closest_marker("broad") is not None and (reason := broad_missing()) is not None:
        pytest.skip(reason)


@pytest.fixture(scope="session")
def broad_data() -> Path:
    """The BROAD trials folder (the test skips, with the reason, when it is absent)."""
    reason = broad_missing()
    if reason is not None:
        pytest.skip(reason)
    return broad_dir()


@pytest.fixture(scope="session")
def scenario_a() -> Scenario:
    return agof_scenario(0)
