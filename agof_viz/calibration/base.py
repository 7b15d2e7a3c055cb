"""What every calibration module shares: the error type, read-only checked arrays, a matrix square root.

Units are the canonical ones of :class:`~agof_viz.core.MargSample`: rad/s, m/s² (specific force, +g on
the up axis at rest), µT, seconds.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from agof_viz.core import STANDARD_GRAVITY

__all__ = ["STANDARD_GRAVITY", "BoolArray", "CalibrationError", "FloatArray", "IntArray"]

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]


class CalibrationError(ValueError):
    """A calibration could not be computed, was refused by a quality gate, or a file is unusable.

    ``reasons`` lists every gate that failed (the message joins them), so a GUI can show them one per
    line."""

    def __init__(self, message: str, reasons: Sequence[str] = ()) -> None:
        super().__init__(message)
        self.reasons: tuple[str, ...] = tuple(reasons) if reasons else (message,)


def _readonly(a: npt.ArrayLike, shape: tuple[int, ...], what: str) -> FloatArray:
    try:
        arr = np.array(a, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{what}: not a numeric array ({exc})") from None
    if arr.shape != shape:
        raise CalibrationError(f"{what}: shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{what}: contains NaN or infinity")
    arr.setflags(write=False)
    return arr


def _sqrtm_spd(A: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Symmetric square root of a symmetric positive-definite matrix, and its eigenvalues."""
    lam, V = np.linalg.eigh(0.5 * (A + A.T))
    return (V * np.sqrt(lam)) @ V.T, lam
