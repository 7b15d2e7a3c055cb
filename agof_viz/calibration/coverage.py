"""Sphere coverage for the magnetometer wizard: MotionCal's 100 equal-area regions, the share visited and
MotionCal's "Gaps" figure."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from agof_viz.calibration.base import IntArray

N_REGIONS = 100
"""Number of equal-area sphere regions used for the coverage figure (MotionCal's layout)."""


def sphere_regions(vectors: npt.ArrayLike) -> IntArray:
    """Region index 0..99 of each direction (−1 for a zero or non-finite vector).

    MotionCal's exact equal-area partition (``quality.c``) of the unit sphere into 100 regions of
    area 4π/100 each, by the height z = sin(latitude) (a band's area is 2π·Δz): a polar cap above
    z = 0.98 (region 0), 15 sectors for 0.68 < z ≤ 0.98 (1–15), 34 sectors for 0 ≤ z ≤ 0.68
    (16–49), 34 for −0.68 ≤ z < 0 (50–83), 15 for −0.98 ≤ z < −0.68 (84–98), the south cap (99).
    Sectors are equal longitude slices starting at longitude −180°. Bands in z (not a Fibonacci
    nearest-centre partition) make the areas exact and let a GUI draw the regions as lat/long tiles."""
    v = np.asarray(vectors, dtype=np.float64).reshape(-1, 3)
    with np.errstate(all="ignore"):
        n = np.linalg.norm(v, axis=1)
        ok = np.isfinite(n) & (n > 0)
        z = np.where(ok, v[:, 2] / np.where(ok, n, 1.0), 0.0)
        lon = np.arctan2(v[:, 1], v[:, 0]) + math.pi
        lon = np.where(ok, lon, 0.0)
    s15 = np.clip(np.floor(lon * (15 / (2 * math.pi))), 0, 14).astype(np.int64)
    s34 = np.clip(np.floor(lon * (34 / (2 * math.pi))), 0, 33).astype(np.int64)
    out = np.select(
        [~ok, z > 0.98, z < -0.98, z > 0.68, z < -0.68, z >= 0.0],
        [-1, 0, 99, 1 + s15, 84 + s15, 16 + s34],
        default=50 + s34,
    )
    return out.astype(np.int64)


def region_counts(vectors: npt.ArrayLike) -> IntArray:
    """Points per region (length 100)."""
    r = sphere_regions(vectors)
    return np.bincount(r[r >= 0], minlength=N_REGIONS)


def coverage_pct(vectors: npt.ArrayLike) -> float:
    """Share (%) of the 100 equal-area regions visited by at least one direction."""
    return float(np.count_nonzero(region_counts(vectors)))


def gaps_pct(counts: npt.ArrayLike) -> float:
    """MotionCal's "Gaps" figure: each empty region counts 1 %, one with a single point 0.2 %, with
    two points 0.01 % (MotionCal enables "Send Cal" below 15 %)."""
    c = np.asarray(counts)
    return float(np.sum(c == 0) + 0.2 * np.sum(c == 1) + 0.01 * np.sum(c == 2))
