"""The kernel's flat arrays (parameters, state, workspace) are laid out from one declaration each."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from numba.core.registry import CPUDispatcher

from agof_viz.filters import agof as k
from agof_viz.filters.agof import AgofParams, agof_batch
from agof_viz.filters.layout import Layout

LAYOUTS = {"P_": k.PARAM_LAYOUT, "S_": k.STATE_LAYOUT, "_W_": k.WORK_LAYOUT}


@pytest.mark.parametrize("prefix", list(LAYOUTS))
def test_slots_are_unique_and_contiguous(prefix):
    layout = LAYOUTS[prefix]
    end = 0
    for slot in layout:
        assert slot.offset == end and slot.width >= 1, slot
        end = slot.end
    assert end == layout.size
    names = [slot.name for slot in layout]
    assert len(set(names)) == len(names)


@pytest.mark.parametrize("prefix", list(LAYOUTS))
def test_constants_are_the_declared_offsets(prefix):
    """Each slot is bound to the constant its name gives (``P_BETA`` for 'beta'), as a plain int numba
    compiles in, and no constant of that prefix is left outside the declaration."""
    expected = LAYOUTS[prefix].constants(prefix)
    found = {name: value for name, value in vars(k).items()
             if name.startswith(prefix) and name[len(prefix):].replace("_", "").isalnum()
             and name[len(prefix):].isupper()}
    assert found == expected
    assert all(type(value) is int for value in found.values())


def test_arrays_have_the_declared_sizes():
    assert k.new_state().shape == (k.STATE_LAYOUT.size,) == (k._NS,)
    assert k.new_workspace().shape == (k.WORK_LAYOUT.size,) == (k._NW,)
    assert AgofParams().to_array().shape == (k.PARAM_LAYOUT.size,) == (k._NP,)
    assert AgofParams.paper().to_array().shape == (k.PARAM_LAYOUT.size,)
    # the kernel's own vector slots
    assert k.STATE_LAYOUT["q"].width == k.STATE_LAYOUT["out_q"].width == 4
    assert k.STATE_LAYOUT["bias"].width == k.STATE_LAYOUT["alp"].width == 3
    assert k.PARAM_LAYOUT["frame"].width == 4


def test_every_field_has_a_slot_in_field_order():
    fields = [f.name for f in dataclasses.fields(AgofParams)]
    assert [slot.name for slot in k.PARAM_LAYOUT] == fields


def test_numeric_fields_are_found_and_packed_in_their_slots():
    full = dataclasses.asdict(AgofParams(eps_mag_rel=0.05, gyr_range=8.7))  # every optional number set
    numeric = [name for name, v in full.items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
    assert set(k._NUMBERS) | set(k._OPTIONAL_NUMBERS) == set(numeric)
    assert len(k._NUMBERS) == 32 and set(k._OPTIONAL_NUMBERS) == {"eps_mag_rel", "eps_dip", "gyr_range"}
    distinct = {name: 0.25 + i for i, name in enumerate(numeric)}  # all valid
    p = AgofParams(**distinct).to_array()
    for name, value in distinct.items():
        assert k.PARAM_LAYOUT[name].width == 1
        assert p[k.PARAM_LAYOUT[name].offset] == value, name


def test_stand_ins_options_and_frame_are_packed():
    p = AgofParams.paper(eps_mag_rel=None, frame="NED", bias_freeze=True).to_array()
    assert math.isnan(p[k.P_EPS_MAG_REL]) and p[k.P_EPS_DIP] == math.inf
    assert p[k.P_BIAS_FREEZE] == 1.0
    assert p[k.P_JACOBIAN] == k.JAC_PAPER and p[k.P_CORRECTION] == k.CORR_FIXED
    assert tuple(p[k.P_FRAME:k.P_FRAME + 4]) == k._FRAME_QUAT["NED"]
    r = AgofParams.recommended().to_array()
    assert r[k.P_JACOBIAN] == k.JAC_TANGENT and r[k.P_MAG_CORRECTION] == k.MAG_HEADING
    assert r[k.P_EPS_DIP] == AgofParams().eps_dip
    for option, values in k._CHOICES.items():
        if option != "frame":
            for code, value in enumerate(values):
                base = {} if option == "jacobian" else {"jacobian": "tangent"}
                packed = AgofParams.paper(**base, **{option: value}).to_array()
                assert packed[k.PARAM_LAYOUT[option].offset] == code, (option, value)


def test_counters_are_the_c_slots():
    assert list(k.COUNTERS) == ["samples", "bad_time", "bad_gyr", "acc_invalid", "mag_invalid",
                                "acc_rejected", "mag_rejected", "mag_missing", "gyr_saturated"]
    res = agof_batch(np.arange(5) * 0.01, np.zeros((5, 3)), np.tile([0.0, 0.0, 9.81], (5, 1)))
    assert set(res.counts) == set(k.COUNTERS) and res.counts["samples"] == 5


def test_tested_slots_are_one_block_and_start_unknown():
    """The per-sample test outputs are one contiguous block (run_batch copies it), one AgofResult field
    and one Agof property each, NaN in a fresh state."""
    assert list(k.TESTED) == ["acc_error", "mag_error", "mag_threshold", "dip", "dip_ref"]
    start, end = k.STATE_LAYOUT.span("test_")
    assert (start, end) == (k._TESTED_START, k._TESTED_END) and end - start == len(k.TESTED)
    assert np.isnan(k.new_state()[start:end]).all()
    res = agof_batch(np.arange(5) * 0.01, np.zeros((5, 3)), np.tile([0.0, 0.0, 9.81], (5, 1)))
    fields = {f.name for f in dataclasses.fields(res)}
    for name in k.TESTED:
        assert name in fields and getattr(res, name).shape == (5,)
        assert isinstance(getattr(k.Agof, name), property)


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
    assert layout.add("a", 3) == 0 and layout.add("b") == 3 and layout.size == 4
    with pytest.raises(ValueError):
        layout.add("a")
    with pytest.raises(ValueError):
        layout.add("c", 0)
    assert layout.group("a") == {"": 0}


def test_kernel_functions_are_cached():
    """Every compiled function of the kernel keeps numba's on-disk cache (the offsets are plain ints)."""
    kernels = [obj for obj in vars(k).values() if isinstance(obj, CPUDispatcher)]
    assert {"step", "run_batch", "update_one"} <= {d.py_func.__name__ for d in kernels}
    for d in kernels:
        assert type(d._cache).__name__ == "FunctionCache", d.py_func.__name__
