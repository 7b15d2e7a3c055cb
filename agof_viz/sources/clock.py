"""Mapping a board's device clock onto the host clock, for two boards on two ports.

Each board stamps samples with its own oscillator; two boards drift apart by tens of ppm. Arrival times
on the host carry a positive, variable latency (USB and Bluetooth deliver samples in bursts), so the fit
is the drift from a running least-squares slope and the offset from the lower envelope of
``t_host − slope · t_device`` (the samples that arrived fastest).
"""

from __future__ import annotations

import collections
import math

SLOPE_TAU = 60.0  # s of device time over which the drift estimate forgets
BLOCK = 1.0  # s of device time per lower-envelope block
BLOCKS = 10  # blocks kept for the offset


class ClockSync:
    """Running linear fit t_host ≈ offset + slope · t_device, monotonic in its output."""

    def __init__(self) -> None:
        self._x0: float | None = None
        self._y0 = 0.0
        self._sw = self._sx = self._sy = self._sxx = self._sxy = 0.0
        self._last_x = 0.0
        self._slope = 1.0
        self._blocks: collections.deque[tuple[int, float]] = collections.deque()
        self._last_out = -math.inf

    @property
    def slope(self) -> float:
        """Host seconds per device second (1 + drift)."""
        return self._slope

    def add(self, t_device: float, t_host: float) -> None:
        """One (device time, host arrival time) pair."""
        if self._x0 is None:
            self._x0, self._y0 = t_device, t_host
        x, y = t_device - self._x0, t_host - self._y0
        decay = math.exp(-max(x - self._last_x, 0.0) / SLOPE_TAU)
        self._last_x = max(self._last_x, x)
        self._sw = self._sw * decay + 1.0
        self._sx = self._sx * decay + x
        self._sy = self._sy * decay + y
        self._sxx = self._sxx * decay + x * x
        self._sxy = self._sxy * decay + x * y
        var = self._sxx * self._sw - self._sx * self._sx
        span = math.sqrt(max(var, 0.0)) / self._sw if self._sw > 0 else 0.0
        if span > 1.0:  # at least about a second of spread before trusting a slope
            slope = (self._sxy * self._sw - self._sx * self._sy) / var
            if 0.99 < slope < 1.01:  # no real oscillator is off by more than 1 %
                self._slope = slope
        residual = y - self._slope * x
        block = int(x // BLOCK)
        if self._blocks and self._blocks[-1][0] == block:
            if residual < self._blocks[-1][1]:
                self._blocks[-1] = (block, residual)
        else:
            self._blocks.append((block, residual))
            while len(self._blocks) > BLOCKS:
                self._blocks.popleft()

    def to_host(self, t_device: float) -> float:
        """Host time of a device timestamp (strictly increasing over successive calls)."""
        if self._x0 is None:
            return t_device
        offset = min(r for _, r in self._blocks)
        out = self._y0 + offset + self._slope * (t_device - self._x0)
        if out <= self._last_out:
            out = self._last_out + 1e-6
        self._last_out = out
        return out
