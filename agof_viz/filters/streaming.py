"""Filters fed one sample at a time behind one small interface, for the viewer's A/B comparison.

The live pipeline runs a second filter on the same samples as the one being tuned; a replay shows the same
filter over the whole recording. :class:`StreamingFilter` is what both need: ``update(t, gyr, acc, mag)``,
``quat`` (sensor → ENU, [w, x, y, z], w ≥ 0) and ``initialised``. :data:`PEERS` names the filters on
offer: AGOF's paper mode, vqf and Madgwick (the last two from the ``peers`` extra; :func:`available_peers`
leaves out what is not installed). Each peer also has a batch form (:meth:`Peer.batch`) giving the numbers
its streaming form gives, so a replay shows what the live view showed; ``tests/test_streaming.py`` checks
both against the batch runners of :mod:`agof_viz.filters.peers`.

Inputs as everywhere: rad/s, m/s², µT, seconds; ``mag=None`` (or a NaN row) is no magnetometer reading. A
sample with a non-finite gyro or accelerometer reading, or a timestamp not after the last one, is skipped
(never propagated: vqf and ahrs would carry a NaN forever).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from agof_viz import quaternion as qt
from agof_viz.filters.agof import Agof, AgofParams, agof_batch, enu_from
from agof_viz.filters.peers import NWU_TO_ENU, available

__all__ = ["PEERS", "AgofStream", "MadgwickStream", "Peer", "StreamingFilter", "VqfStream",
           "available_peers"]

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
Vector = npt.ArrayLike

MADGWICK_GAIN = 0.041
"""ahrs' own MARG gain (``gain_marg``): what its batch runner uses with a magnetometer."""
MAG_WAIT = 1.0
"""s: Madgwick waits this long for a first magnetometer reading to start from (heading included), then
starts from the accelerometer alone (a 6-axis board)."""
MAX_DT = 0.25
"""s: a longer gap between two samples (a dropout) is integrated as this long, not as the whole gap."""


@runtime_checkable
class StreamingFilter(Protocol):
    """An orientation filter fed one sample at a time."""

    def update(self, t: float, gyr: Vector, acc: Vector, mag: Vector | None) -> None:
        """Apply one sample (s, rad/s, m/s², µT or None)."""
        ...

    @property
    def quat(self) -> FloatArray:
        """(4,) sensor → ENU, [w, x, y, z], w ≥ 0 (meaningful once :attr:`initialised`)."""
        ...

    @property
    def initialised(self) -> bool:
        """The filter has started from the data (before that, ``quat`` is not an estimate)."""
        ...


def _vec(v: Vector | None, zero: bool = False) -> FloatArray | None:
    """A finite (3,) float array, or None for a missing or invalid reading (an all-zero one too, unless
    ``zero``: a rate of exactly zero is a reading, a field or specific force of zero is not)."""
    if v is None:
        return None
    a = np.asarray(v, dtype=np.float64).reshape(3)
    return a if np.all(np.isfinite(a)) and (zero or np.any(a != 0.0)) else None


class AgofStream:
    """AGOF with fixed parameters (default: the paper mode), the reference a slider moves against."""

    def __init__(self, params: AgofParams | None = None) -> None:
        self.params = params or AgofParams.paper()
        self._f = Agof(self.params)

    def update(self, t: float, gyr: Vector, acc: Vector, mag: Vector | None) -> None:
        self._f.update(t, gyr, acc, mag)  # the kernel does its own validation and frame

    @property
    def quat(self) -> FloatArray:
        q = self._f.quat
        return q if self.params.frame == "ENU" else qt.canonical(qt.multiply(enu_from(self.params.frame), q))

    @property
    def initialised(self) -> bool:
        return self._f.initialised


class VqfStream:
    """vqf (Laidig & Seel), sample by sample: ``VQF(Ts)`` with Ts from the first two timestamps (vqf has a
    fixed sampling time), ``update`` then ``getQuat9D`` (``getQuat6D`` while no magnetometer reading has
    arrived). vqf's earth frame is ENU already. The first sample waits for the second, which gives Ts."""

    def __init__(self) -> None:
        self._vqf: object | None = None
        self._first: tuple[float, FloatArray, FloatArray, FloatArray | None] | None = None
        self._t = -math.inf
        self._had_mag = False
        self._quat = np.array([1.0, 0.0, 0.0, 0.0])

    def update(self, t: float, gyr: Vector, acc: Vector, mag: Vector | None) -> None:
        g, a, m = _vec(gyr, zero=True), _vec(acc), _vec(mag)
        if g is None or a is None or not t > self._t:
            return
        if self._vqf is None:
            if self._first is None:
                self._first, self._t = (t, g, a, m), t
                return
            from vqf import VQF

            self._vqf = VQF(t - self._first[0])
            self._step(*self._first[1:])
        self._t = t
        self._step(g, a, m)

    def _step(self, g: FloatArray, a: FloatArray, m: FloatArray | None) -> None:
        v = self._vqf
        if m is None:
            v.update(g, a)  # type: ignore[attr-defined]
        else:
            v.update(g, a, m)  # type: ignore[attr-defined]
            self._had_mag = True
        q = v.getQuat9D() if self._had_mag else v.getQuat6D()  # type: ignore[attr-defined]
        self._quat = qt.canonical(np.asarray(q, dtype=np.float64))

    @property
    def quat(self) -> FloatArray:
        return self._quat.copy()

    @property
    def initialised(self) -> bool:
        return self._vqf is not None


class MadgwickStream:
    """Madgwick's gradient-descent filter (``ahrs.filters.Madgwick``, gain 0.041 as its MARG default),
    sample by sample: ``updateMARG`` with a magnetometer reading, ``updateIMU`` without, over each sample's
    own Δt. It starts from the first sample's accelerometer and magnetometer with ahrs' own ``ecompass``
    (as its batch runner does, so it does not start at the identity); ahrs works in NWU, turned into ENU
    here (``NWU_TO_ENU ⊗ q``)."""

    def __init__(self, gain: float = MADGWICK_GAIN) -> None:
        from ahrs.filters import Madgwick

        self._m = Madgwick(gain=gain)
        self._q: FloatArray | None = None  # NWU
        self._t = -math.inf
        self._t_first = math.nan

    def update(self, t: float, gyr: Vector, acc: Vector, mag: Vector | None) -> None:
        g, a, m = _vec(gyr, zero=True), _vec(acc), _vec(mag)
        if g is None or a is None or not t > self._t:
            return
        if self._q is None:
            if math.isnan(self._t_first):
                self._t_first = t
            if m is None and t - self._t_first < MAG_WAIT:
                return  # wait a little for a heading to start from
            self._q = _madgwick_start(a, m)
            self._t = t
            return
        dt = min(t - self._t, MAX_DT)
        self._t = t
        if m is None:
            self._q = self._m.updateIMU(self._q, g, a, dt=dt)
        else:
            self._q = self._m.updateMARG(self._q, g, a, m, dt=dt)

    @property
    def quat(self) -> FloatArray:
        if self._q is None:
            return np.array([1.0, 0.0, 0.0, 0.0])
        return qt.canonical(qt.multiply(NWU_TO_ENU, self._q))

    @property
    def initialised(self) -> bool:
        return self._q is not None


def _madgwick_start(acc: FloatArray, mag: FloatArray | None) -> FloatArray:
    """ahrs' own starting attitude: ``ecompass`` (its 'NED' branch, which with specific force up is NWU:
    x north, y west, z up), or the tilt alone without a magnetometer."""
    from ahrs.common.orientation import acc2q, ecompass

    q = acc2q(acc) if mag is None else ecompass(acc, mag, frame="NED", representation="quaternion")
    return np.asarray(q, dtype=np.float64)


def _stream_batch(make: Callable[[], StreamingFilter]) -> Callable[..., tuple[FloatArray, BoolArray]]:
    """A streaming filter run over arrays, row for row (a NaN row of mag: no reading)."""
    def run(t: FloatArray, gyr: FloatArray, acc: FloatArray, mag: FloatArray) -> tuple[FloatArray, BoolArray]:
        f = make()
        n = t.shape[0]
        quat, init = np.empty((n, 4)), np.zeros(n, bool)
        has_mag = ~np.all(np.isnan(mag), axis=1)
        for i in range(n):
            f.update(float(t[i]), gyr[i], acc[i], mag[i] if has_mag[i] else None)
            quat[i], init[i] = f.quat, f.initialised
        return quat, init

    return run


def _agof_batch(params: AgofParams) -> Callable[..., tuple[FloatArray, BoolArray]]:
    def run(t: FloatArray, gyr: FloatArray, acc: FloatArray, mag: FloatArray) -> tuple[FloatArray, BoolArray]:
        r = agof_batch(t, gyr, acc, mag, params)  # the kernel AgofStream calls per sample
        q = r.quat if params.frame == "ENU" else qt.canonical(qt.multiply(enu_from(params.frame), r.quat))
        return q, np.asarray(r.initialised, bool)

    return run


@dataclass(frozen=True)
class Peer:
    """A filter the A/B comparison can run: its label, the batch runner of :mod:`agof_viz.filters.peers`
    it matches (which also names the package it needs), and its streaming and batch forms."""

    name: str
    label: str
    """As the viewer names it ('paper mode', 'vqf', 'Madgwick')."""
    runner: str
    """Key of :data:`agof_viz.filters.peers.RUNNERS`."""
    make: Callable[[], StreamingFilter]
    batch: Callable[[FloatArray, FloatArray, FloatArray, FloatArray], tuple[FloatArray, BoolArray]]
    """(t, gyr, acc, mag) arrays → ((N, 4) quat sensor → ENU, (N,) initialised): the streaming form's
    numbers (AGOF: its batch kernel, equal by the filter's own tests)."""

    @property
    def available(self) -> bool:
        """Its package is installed."""
        return available(self.runner)


PEERS: dict[str, Peer] = {
    "paper": Peer("paper", "paper mode", "agof-paper", AgofStream, _agof_batch(AgofParams.paper())),
    "vqf": Peer("vqf", "vqf", "vqf", VqfStream, _stream_batch(VqfStream)),
    "madgwick": Peer("madgwick", "Madgwick", "madgwick", MadgwickStream, _stream_batch(MadgwickStream)),
}
"""Every filter the comparison knows, installed or not."""


def available_peers() -> dict[str, Peer]:
    """The :data:`PEERS` whose package is installed (what the viewer offers)."""
    return {k: p for k, p in PEERS.items() if p.available}
