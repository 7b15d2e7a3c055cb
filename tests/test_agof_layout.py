"""The kernel's flat arrays are laid out from one declaration each, the parameters pack into their slots, and
numba's cache never serves a kernel compiled from other sources."""

from __future__ import annotations

import ast
import dataclasses
import importlib
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from agof_viz.filters import jit, kernel, params, state
from agof_viz.filters.agof import Agof, AgofParams, agof_batch
from agof_viz.filters.layout import Layout

LAYOUTS = {"P_": (params, params.PARAM_LAYOUT), "S_": (state, state.STATE_LAYOUT),
           "_W_": (state, state.WORK_LAYOUT)}


@pytest.mark.parametrize("prefix", list(LAYOUTS))
def test_constants_are_the_declared_offsets(prefix):
    """Each slot is bound to the constant its name gives (``P_BETA`` for 'beta'), as a plain int numba
    compiles in, and no constant of that prefix is numbered by hand outside the declaration."""
    module, layout = LAYOUTS[prefix]
    expected = layout.constants(prefix)
    found = {name: value for name, value in vars(module).items()
             if name.startswith(prefix) and name[len(prefix):].replace("_", "").isalnum()
             and name[len(prefix):].isupper()}
    assert found == expected
    assert all(type(value) is int for value in found.values())


def test_every_field_has_a_slot_in_field_order():
    fields = [f.name for f in dataclasses.fields(AgofParams)]
    assert [slot.name for slot in params.PARAM_LAYOUT] == fields


def test_every_field_is_packed_in_its_own_slot():
    """Distinct values in every numeric field land each in its own slot (none packed over another)."""
    full = dataclasses.asdict(AgofParams())
    numeric = [name for name, v in full.items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
    numeric += ["eps_mag_rel", "gyr_range"]  # the optional numbers off by default
    distinct: dict[str, float | int] = {name: 1.25 + i for i, name in enumerate(numeric)}
    distinct.update({name: 2 + i for i, name in enumerate(params._COUNTS)}, sat_level=0.5)  # their ranges
    p = AgofParams(**distinct).to_array()  # type: ignore[arg-type]
    for name, value in distinct.items():
        assert params.PARAM_LAYOUT[name].width == 1
        assert p[params.PARAM_LAYOUT[name].offset] == value, name
    assert len(set(distinct.values())) == len(distinct)


def test_stand_ins_options_and_frame_are_packed():
    p = AgofParams.paper(eps_mag_rel=None, frame="NED", bias_freeze=True).to_array()
    assert math.isnan(p[params.P_EPS_MAG_REL]) and p[params.P_EPS_DIP] == math.inf
    assert p[params.P_BIAS_FREEZE] == 1.0
    assert p[params.P_JACOBIAN] == params.code("jacobian", "paper")
    assert tuple(p[params.P_FRAME:params.P_FRAME + 4]) == params._FRAME_QUAT["NED"]
    r = AgofParams.recommended().to_array()
    assert r[params.P_JACOBIAN] == params.JAC_TANGENT and r[params.P_MAG_CORRECTION] == params.MAG_HEADING
    assert r[params.P_EPS_DIP] == AgofParams().eps_dip


@pytest.mark.parametrize("option", [name for name in params.CHOICES if name != "frame"])
def test_every_option_value_is_accepted_and_packed_as_its_code(option):
    """Every value the annotation lists is valid and packs to a distinct code; anything else is refused."""
    base = {} if option == "jacobian" else {"jacobian": "tangent"}
    codes = [AgofParams.paper(**base, **{option: value}).to_array()[params.PARAM_LAYOUT[option].offset]
             for value in params.CHOICES[option]]
    assert codes == list(range(len(params.CHOICES[option])))
    with pytest.raises(ValueError, match=option):
        AgofParams.paper(**base, **{option: "no-such-option"})


@pytest.mark.parametrize("changes", [{"sat_infer_run": 0}, {"resync_samples": 2.5}, {"sat_level": 1.5},
                                     {"recovery_gain": -1.0}, {"sat_max_span": math.nan}])
def test_tunables_are_validated(changes):
    with pytest.raises(ValueError):
        AgofParams(**changes)


def test_counters_are_the_c_slots():
    assert list(state.COUNTERS) == ["samples", "bad_time", "bad_gyr", "acc_invalid", "mag_invalid",
                                    "acc_rejected", "mag_rejected", "mag_missing", "gyr_saturated"]
    res = agof_batch(np.arange(5) * 0.01, np.zeros((5, 3)), np.tile([0.0, 0.0, 9.81], (5, 1)))
    assert set(res.counts) == set(state.COUNTERS) and res.counts["samples"] == 5


def test_tested_slots_are_exposed_and_start_unknown():
    """The per-sample test outputs are one contiguous block (run_batch copies it), one AgofResult field
    and one Agof property each, NaN before any sample."""
    assert list(state.TESTED) == ["acc_error", "mag_error", "mag_threshold", "dip", "dip_ref"]
    res = agof_batch(np.arange(5) * 0.01, np.zeros((5, 3)), np.tile([0.0, 0.0, 9.81], (5, 1)))
    fresh = Agof()
    for name in state.TESTED:
        assert getattr(res, name).shape == (5,)
        assert math.isnan(getattr(fresh, name)), name


def test_span_needs_contiguous_slots():
    layout = Layout("x")
    layout.add("out_a")
    layout.add("out_b", 2)
    layout.add("other")
    assert layout.span("out_") == (0, 3)
    layout.add("out_c")
    with pytest.raises(ValueError, match="not contiguous"):
        layout.span("out_")
    with pytest.raises(ValueError, match="no slot"):
        layout.span("none_")


def test_layout_refuses_duplicates_and_empty_slots():
    layout = Layout("x")
    layout.add("a", 3)
    with pytest.raises(ValueError, match="twice"):
        layout.add("a")
    with pytest.raises(ValueError, match="width"):
        layout.add("c", 0)


def _package_imports(path: Path) -> set[str]:
    """The agof_viz modules (not packages) a source file imports, or imports names from."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("agof_viz"):
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)  # `from agof_viz.filters import x`
    return {m for m in found if m in sys.modules and not hasattr(sys.modules[m], "__path__")}  # no packages


def test_the_kernel_stamp_covers_every_module_the_kernel_compiles_in():
    """numba's cache watches only each function's own file, so the kernel's stamp must cover every module
    whose code or constants its modules import (else an edit there would leave a stale kernel cached)."""
    stamped = {m.__name__ for m in kernel.SOURCES}
    compiled = {"agof_viz.filters.linalg", "agof_viz.filters.phases", "agof_viz.filters.selection",
                "agof_viz.filters.kernel"}
    assert compiled <= stamped
    for name in compiled:
        assert _package_imports(Path(str(sys.modules[name].__file__))) <= stamped, name


def test_a_stale_stamp_empties_the_cache(tmp_path, monkeypatch):
    """drop_stale empties numba's on-disk cache of the functions it is given unless the stamp file beside
    it holds the sources' stamp: the next load compiles. The stamp lives in that file, not in a compiled
    constant, so it is checked whichever of the sources changed."""
    (tmp_path / "stamped_probe.py").write_text(
        "from numba import njit\n\n\n@njit(cache=True)\ndef plus_one(x):\n    return x + 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    probe = importlib.import_module("stamped_probe")
    assert probe.plus_one(1) == 2  # compiled and saved
    probe = importlib.reload(probe)
    assert probe.plus_one(1) == 2 and sum(probe.plus_one.stats.cache_hits.values()) == 1
    assert jit.drop_stale("probe", 7, [probe])  # no stamp yet: emptied, to be sure, and 7 written
    stamp = tmp_path / "__pycache__" / "probe.sources-stamp"
    assert stamp.read_text().strip() == "7"
    probe = importlib.reload(probe)
    assert probe.plus_one(1) == 2 and sum(probe.plus_one.stats.cache_hits.values()) == 0  # compiled again
    probe = importlib.reload(probe)
    assert not jit.drop_stale("probe", 7, [probe])  # the stamp agrees: kept
    probe = importlib.reload(probe)
    assert probe.plus_one(1) == 2 and sum(probe.plus_one.stats.cache_hits.values()) == 1
    assert jit.drop_stale("probe", 8, [probe])  # compiled from other sources: emptied
    probe = importlib.reload(probe)
    assert probe.plus_one(1) == 2 and sum(probe.plus_one.stats.cache_hits.values()) == 0
    assert stamp.read_text().strip() == "8"
    sys.modules.pop("stamped_probe", None)
