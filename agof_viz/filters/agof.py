"""The adaptive-gain orientation filter (AGOF) of Tian, Wei and Tan (IEEE TNSRE 2012): the Python API.

:class:`Agof` runs one filter sample by sample (the live path) and :func:`agof_batch` over arrays (the batch
path); both call the same compiled update (:mod:`agof_viz.filters.kernel`), so they always give the same
numbers. Where the rest lives: the parameters and their packed form in :mod:`agof_viz.filters.params`, the
state layout in :mod:`agof_viz.filters.state`, the phases of the update in :mod:`agof_viz.filters.phases`
and :mod:`agof_viz.filters.selection`, the small linear algebra in :mod:`agof_viz.filters.linalg`. The
algorithm, its errata (E1–E20) and the fixes are restated in ``docs/filter.md``; a bare section number (§2.3)
is that page's, a Roman one (§IV-D2) the paper's.

Two presets (:meth:`AgofParams.paper`, :meth:`AgofParams.recommended`) select the printed algorithm with
only the crash/divergence errata fixed, or the fixes of docs/filter.md §3 plus the mechanisms real recordings
need (``docs/recommended-mode.md``). Every option can also be set alone.

Conventions: quaternions ``[w, x, y, z]``; ``q`` rotates sensor vectors into the earth frame; the filter
works in ENU internally and rotates only its output into NED or NWU; rad/s, m/s², µT, seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.filters.kernel import run_batch, update_one
from agof_viz.filters.params import P_FRAME, AgofParams, enu_from
from agof_viz.filters.phases import ACC_LIMIT, GYR_LIMIT, MAG_LIMIT
from agof_viz.filters.state import (
    COUNTERS,
    S_ACC_REJ,
    S_BIAS,
    S_CORR,
    S_INITIALISED,
    S_KT,
    S_MAG_REJ,
    S_OUT_Q,
    S_Q,
    S_RECOVERING,
    S_REST,
    S_SAT,
    S_SAT_RANGE,
    S_TEST_ACC_ERROR,
    S_TEST_DIP,
    S_TEST_DIP_REF,
    S_TEST_MAG_ERROR,
    S_TEST_MAG_THRESHOLD,
    STATE_LAYOUT,
    TESTED,
    new_state,
    new_workspace,
)

__all__ = ["ACC_LIMIT", "GYR_LIMIT", "MAG_LIMIT", "Agof", "AgofParams", "AgofResult", "agof_batch",
           "enu_from"]

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class AgofResult:
    """Outputs of :func:`agof_batch`, one row per input sample (internal states as Fusion exposes them)."""

    quat: FloatArray
    """(N, 4) orientation, sensor → earth frame of ``params.frame``, w ≥ 0."""
    bias: FloatArray
    """(N, 3) gyro-bias estimate ˢω_b (rad/s)."""
    acc_rejected: BoolArray
    """(N,) the accelerometer was not used (disturbed or invalid)."""
    mag_rejected: BoolArray
    """(N,) a magnetometer reading was present but not used (disturbed or invalid)."""
    correction: FloatArray
    """(N,) ‖Δq‖ of the Gauss-Newton step (≈ half its rotation angle, rad)."""
    k_t: FloatArray
    """(N,) implicit gain k_t of eq. 17."""
    initialised: BoolArray
    """(N,) the initial still window was complete."""
    applied: BoolArray
    """(N,) the sample was applied (False: skipped for a bad timestamp or gyro reading)."""
    rest: BoolArray
    """(N,) the rest detector found the sensor at rest."""
    gyr_saturated: BoolArray
    """(N,) a gyro axis was at its range (``gyr_range``, or a flat top): the reading is short of the rate."""
    recovering: BoolArray
    """(N,) corrected with the recovery gains after a saturation (``sat_recovery``)."""
    # What the disturbance tests tested, the kernel's own numbers (for plots against the thresholds). NaN
    # on samples where the test did not run: skipped samples (bad time or gyro) and samples before
    # ``initialised`` for all of them; an invalid accelerometer for acc_error; no or an invalid
    # magnetometer reading for mag_error, mag_threshold and dip. With ``selection='off'`` they are
    # computed but reject nothing.
    acc_error: FloatArray
    """(N,) | ‖a‖ − g | (m/s²) of the vector the ε_a test tested: the low-passed accelerometer with
    ``acc_lowpass`` > 0 (the recommended mode), else the raw one. Rejected when > ``eps_acc``."""
    mag_error: FloatArray
    """(N,) | ‖m‖ − ‖m₀‖ | (µT, the magnetometer's units) tested, with ‖m‖ low-passed when
    ``mag_test_tau`` > 0. Disturbed when > ``mag_threshold``."""
    mag_threshold: FloatArray
    """(N,) ε_m in force (µT): ``eps_mag``, or ``eps_mag_rel``·‖m₀‖ when that is set."""
    dip: FloatArray
    """(N,) dip of the field tested (rad, positive below the filter's horizontal; low-passed when
    ``mag_test_tau`` > 0); also NaN while the dip test is off (``eps_dip=None``). Disturbed when
    | dip − dip_ref | > ``eps_dip``."""
    dip_ref: FloatArray
    """(N,) dip of the magnetic reference ᵉz_m (rad, positive below the horizontal), the value the dip test
    compares with; NaN until the filter has a magnetic reference (initialisation, or the first field reading
    after a start without one), given from then on, whether or not that sample was tested."""
    counts: dict[str, int] = field(default_factory=dict)
    """Totals: samples, bad_time, bad_gyr, acc_invalid, mag_invalid, acc_rejected, mag_rejected,
    mag_missing, gyr_saturated."""
    state: FloatArray | None = None
    """The filter's state after the last sample: pass it as ``agof_batch(..., state=)`` (or to
    :meth:`Agof.set_state`) to continue where this batch ended."""


def _as_rows(name: str, values: npt.ArrayLike, n: int) -> FloatArray:
    arr = np.ascontiguousarray(np.asarray(values, dtype=np.float64))
    if arr.shape != (n, 3):
        raise ValueError(f"{name} must have shape ({n}, 3), got {arr.shape}")
    return arr


def _checked_state(state: npt.ArrayLike) -> FloatArray:
    """A copy of a state from :attr:`Agof.state` or :attr:`AgofResult.state`, checked for its shape."""
    arr = np.array(state, dtype=np.float64)  # a copy: the caller's array is never written
    if arr.shape != (STATE_LAYOUT.size,):
        raise ValueError(f"a filter state has shape ({STATE_LAYOUT.size},), got {arr.shape}: "
                         "pass Agof.state or AgofResult.state")
    return arr


def agof_batch(
    t: npt.ArrayLike,
    gyr: npt.ArrayLike,
    acc: npt.ArrayLike,
    mag: npt.ArrayLike | None = None,
    params: AgofParams | None = None,
    *,
    state: npt.ArrayLike | None = None,
) -> AgofResult:
    """Run one AGOF over a whole recording.

    ``t`` (N,) in s, ``gyr`` (N, 3) rad/s, ``acc`` (N, 3) m/s², ``mag`` (N, 3) µT or ``None`` (a row of
    NaN means no reading on that sample). Same kernel as :meth:`Agof.update`, so the result equals a
    per-sample loop exactly. ``state`` (:attr:`AgofResult.state` of an earlier batch, or
    :attr:`Agof.state`) continues from there instead of a new filter: two batches in a row give the
    numbers one batch over both would (and the counts go on from that state's)."""
    times = np.ascontiguousarray(np.asarray(t, dtype=np.float64).reshape(-1))
    n = times.shape[0]
    g = _as_rows("gyr", gyr, n)
    a = _as_rows("acc", acc, n)
    m = np.full((n, 3), np.nan) if mag is None else _as_rows("mag", mag, n)
    p = (params or AgofParams()).to_array()
    s = new_state() if state is None else _checked_state(state)
    out_q = np.empty((n, 4))
    out_b = np.empty((n, 3))
    flags = np.empty(n, dtype=np.int64)
    corr = np.empty(n)
    kt = np.empty(n)
    tested = np.empty((len(TESTED), n))
    run_batch(s, p, new_workspace(), times, g, a, m, out_q, out_b, flags, corr, kt, tested)
    return AgofResult(
        quat=out_q, bias=out_b, acc_rejected=(flags & 1) > 0, mag_rejected=(flags & 2) > 0,
        correction=corr, k_t=kt, initialised=(flags & 4) > 0, applied=(flags & 8) > 0,
        rest=(flags & 16) > 0, gyr_saturated=(flags & 32) > 0, recovering=(flags & 64) > 0,
        **{name: tested[k] for k, name in enumerate(TESTED)},
        counts={name: int(s[i]) for name, i in COUNTERS.items()}, state=s,
    )


def _flag(slot: int, doc: str) -> property:
    """A read-only property: state slot ``slot`` as a bool."""
    return property(lambda self: bool(self._state[slot]), doc=doc)


def _number(slot: int, doc: str) -> property:
    """A read-only property: state slot ``slot`` as a float."""
    return property(lambda self: float(self._state[slot]), doc=doc)


class Agof:
    """One AGOF for one sensor, updated sample by sample (the live path).

    ``params`` may be replaced between two samples: the state (orientation, bias, references) is kept.
    The whole state can be read (:attr:`state`) and set (:meth:`set_state`), or its estimate alone
    (:attr:`quat`, :attr:`bias`): to continue a batch live, or to start from a known orientation.
    """

    def __init__(self, params: AgofParams | None = None, state: npt.ArrayLike | None = None) -> None:
        self._params = params or AgofParams()
        self._packed = self._params.to_array()
        self._state = new_state() if state is None else _checked_state(state)
        self._ws = new_workspace()

    @property
    def params(self) -> AgofParams:
        """The parameters in force."""
        return self._params

    @params.setter
    def params(self, value: AgofParams) -> None:
        if not isinstance(value, AgofParams):
            raise TypeError("params must be an AgofParams")
        self._packed = value.to_array()
        self._params = value

    def reset(self) -> None:
        """Forget everything: the next samples initialise the filter again."""
        self._state = new_state()

    @property
    def state(self) -> FloatArray:
        """A copy of the whole filter state (estimate, bias, references, detectors, counters): for
        :meth:`set_state`, ``Agof(params, state=)`` or ``agof_batch(..., state=)``. Its layout is
        :data:`agof_viz.filters.state.STATE_LAYOUT`."""
        return self._state.copy()

    def set_state(self, state: npt.ArrayLike) -> None:
        """Continue from ``state`` (:attr:`state` of a filter, or :attr:`AgofResult.state`), copied."""
        self._state = _checked_state(state)

    def update(
        self,
        t: float,
        gyr: npt.ArrayLike,
        acc: npt.ArrayLike,
        mag: npt.ArrayLike | None = None,
    ) -> FloatArray:
        """Apply one sample (t in s, gyr rad/s, acc m/s², mag µT or None) and return the orientation."""
        g, a = gyr, acc  # sequences of three floats (lists, tuples or arrays)
        if mag is None:
            mx = my = mz = math.nan
        else:
            mx, my, mz = float(mag[0]), float(mag[1]), float(mag[2])  # type: ignore[index]
        has_mag = not (mx != mx and my != my and mz != mz)  # all NaN: no reading
        update_one(self._state, self._packed, self._ws, float(t), float(g[0]), float(g[1]),  # type: ignore[index]
                   float(g[2]), float(a[0]), float(a[1]), float(a[2]), mx, my, mz, has_mag)  # type: ignore[index]
        return self._state[S_OUT_Q:S_OUT_Q + 4].copy()

    @property
    def quat(self) -> FloatArray:
        """Orientation [w, x, y, z], sensor → earth frame of ``params.frame``, w ≥ 0. Setting it replaces the
        estimate (normalised; the next samples correct from there); until :attr:`initialised` the
        initialisation overwrites it."""
        return self._state[S_OUT_Q:S_OUT_Q + 4].copy()

    @quat.setter
    def quat(self, value: npt.ArrayLike) -> None:
        q = np.asarray(value, dtype=np.float64).reshape(-1)
        norm = float(np.linalg.norm(q)) if q.shape == (4,) else 0.0
        if not (math.isfinite(norm) and norm > 0):
            raise ValueError(f"quat must be 4 finite numbers, not all 0, got {value!r}")
        q_enu = qt.multiply(enu_from(self._params.frame), q / norm)  # the filter works in ENU
        self._state[S_Q:S_Q + 4] = q_enu
        out = qt.multiply(self._packed[P_FRAME:P_FRAME + 4], q_enu)  # as the kernel writes its output
        self._state[S_OUT_Q:S_OUT_Q + 4] = -out if out[0] < 0 else out

    @property
    def bias(self) -> FloatArray:
        """Gyro-bias estimate ˢω_b (rad/s); setting it replaces the estimate (the next samples learn on)."""
        return self._state[S_BIAS:S_BIAS + 3].copy()

    @bias.setter
    def bias(self, value: npt.ArrayLike) -> None:
        b = np.asarray(value, dtype=np.float64).reshape(-1)
        if b.shape != (3,) or not np.isfinite(b).all():
            raise ValueError(f"bias must be 3 finite numbers (rad/s), got {value!r}")
        self._state[S_BIAS:S_BIAS + 3] = b

    acc_rejected = _flag(S_ACC_REJ, "The last sample's accelerometer was not used.")
    mag_rejected = _flag(S_MAG_REJ, "The last sample had a magnetometer reading that was not used.")
    correction = _number(S_CORR, "‖Δq‖ of the last Gauss-Newton step.")
    k_t = _number(S_KT, "Implicit gain k_t of eq. 17 on the last sample.")
    at_rest = _flag(S_REST, "The rest detector finds the sensor at rest.")
    gyr_saturated = _flag(S_SAT, "The last sample had a gyro axis at its range (``gyr_range``, or an "
                                 "inferred flat top).")
    recovering = _flag(S_RECOVERING, "The last sample was corrected with the recovery gains after a gyro "
                                     "saturation.")
    initialised = _flag(S_INITIALISED, "The initial still window is complete (until then the tests below "
                                       "are NaN).")
    # What the last sample's disturbance tests tested (NaN rules: AgofResult.acc_error and following).
    acc_error = _number(S_TEST_ACC_ERROR, "| ‖a‖ − g | (m/s²) the ε_a test tested on the last sample (the "
                                          "low-passed vector if on).")
    mag_error = _number(S_TEST_MAG_ERROR, "| ‖m‖ − ‖m₀‖ | (µT) the ε_m test tested on the last sample.")
    mag_threshold = _number(S_TEST_MAG_THRESHOLD, "ε_m (µT) in force on the last sample (``eps_mag``, or "
                                                  "``eps_mag_rel``·‖m₀‖).")
    dip = _number(S_TEST_DIP, "Dip (rad, positive below the horizontal) the dip test tested on the last "
                              "sample.")
    dip_ref = _number(S_TEST_DIP_REF, "Dip (rad, positive below the horizontal) of the magnetic reference "
                                      "the dip test compares with.")

    @property
    def gyr_range(self) -> float | None:
        """The gyro range in force (rad/s): ``params.gyr_range``, or the level of a flat top seen so far."""
        r = float(self._state[S_SAT_RANGE])
        return r if r > 0 else None

    @property
    def counts(self) -> dict[str, int]:
        """Totals since the last reset (see :attr:`AgofResult.counts`)."""
        return {name: int(self._state[i]) for name, i in COUNTERS.items()}
