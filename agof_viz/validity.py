"""Whether a joint angle can be trusted and, if not, why: one reason code per angle and row.

Why one module: the live pipeline, the recorder, the offline path (player, export) and the readouts must
agree on what makes an angle invalid, so the rule is written once, here (design.md "Validity is data").
It imports nothing of the project (numpy only), so any layer can use it.

What an angle depends on:

* shoulder angles: the upper-arm sensor (and the limb calibration);
* elbow angles: both sensors and, with the elbow constraint on, its state — it must have taken over from
  the heading search (else ``searching``) and know the relative heading (else ``not_converged``).

A sensor without data for more than :data:`STALE_AFTER` s is lost (``sensor_lost``); every angle that
depends on it is invalid. When several reasons hold, the code is the first of :data:`PRECEDENCE` (the
cause before its consequences: a lost sensor before the search it will cause).
"""

from __future__ import annotations

import enum
from collections.abc import Iterable, Mapping

import numpy as np
import numpy.typing as npt

__all__ = ["PRECEDENCE", "STALE_AFTER", "TEXT", "Reason", "combine", "depends_on_forearm", "summary"]

BoolArray = npt.NDArray[np.bool_]
ReasonArray = npt.NDArray[np.object_]
"""(N,) of :class:`Reason` (an object array: ``codes == "sensor_lost"`` compares elementwise)."""

STALE_AFTER = 0.5
"""s without a sample before a sensor counts as lost (the pipeline's ``stale_after`` default)."""


class Reason(enum.StrEnum):
    """Why an angle is not valid (``OK`` when it is); the value is the code files carry."""

    OK = "ok"
    SENSOR_LOST = "sensor_lost"
    """A sensor the angle depends on has sent nothing for more than ``stale_after`` s."""
    SEARCHING = "searching"
    """The elbow constraint is still searching the relative heading between the two sensors."""
    NOT_CONVERGED = "not_converged"
    """The constraint tracks, but does not know the relative heading well enough (yet, or again)."""
    CALIBRATION_NOT_READY = "calibration_not_ready"
    """Without magnetometers the limb calibration waits for the constraint (its heading and, from the
    elbow's flexion axis, the facing)."""
    GIMBAL_LOCK = "gimbal_lock"
    """The Euler sequence is near its singularity: this angle is not meaningful on this row."""


PRECEDENCE: tuple[Reason, ...] = (Reason.SENSOR_LOST, Reason.SEARCHING, Reason.NOT_CONVERGED,
                                  Reason.CALIBRATION_NOT_READY, Reason.GIMBAL_LOCK)
"""Which reason an angle gets when several hold: the first of these."""

TEXT: dict[Reason, str] = {
    Reason.OK: "valid",
    Reason.SENSOR_LOST: "sensor lost: no data from a sensor this angle depends on",
    Reason.SEARCHING: "the elbow constraint is still searching the heading between the sensors: keep moving",
    Reason.NOT_CONVERGED: "the elbow constraint has not converged: move the elbow",
    Reason.CALIBRATION_NOT_READY: "not right yet: without magnetometers the angles wait for the elbow "
                                  "constraint",
    Reason.GIMBAL_LOCK: "unreliable near the gimbal lock",
}
"""Plain words per code, for people (tests compare codes, not these)."""


def depends_on_forearm(name: str) -> bool:
    """The elbow's angles need the forearm sensor (and the constraint); the shoulder's the upper arm's."""
    return name.startswith("elbow")


def combine(names: Iterable[str], n: int, *, gimbal: Mapping[str, npt.ArrayLike] | None = None,
            upper_lost: npt.ArrayLike = False, fore_lost: npt.ArrayLike = False,
            joint: tuple[npt.ArrayLike, npt.ArrayLike] | None = None,
            calibration_ready: npt.ArrayLike = True) -> dict[str, ReasonArray]:
    """Per angle in ``names``, its reason on each of ``n`` rows (each condition a bool or an (n,) array).

    ``gimbal``: per angle, rows near its gimbal lock (``LimbPose.unreliable``); ``upper_lost`` /
    ``fore_lost``: the sensor is stale; ``joint``: the elbow constraint's (acquired, converged), None when
    it is off; ``calibration_ready``: False while a 6D limb calibration waits for the constraint (it then
    holds for every angle)."""
    def rows(v: npt.ArrayLike) -> BoolArray:
        return np.broadcast_to(np.asarray(v, dtype=bool), (n,))

    up, fore, ready = rows(upper_lost), rows(fore_lost), rows(calibration_ready)
    acquired, converged = (rows(True), rows(True)) if joint is None else (rows(joint[0]), rows(joint[1]))
    out: dict[str, ReasonArray] = {}
    for name in names:
        elbow = depends_on_forearm(name)
        held = {
            Reason.SENSOR_LOST: up | fore if elbow else up,
            Reason.SEARCHING: ~acquired if elbow else rows(False),
            Reason.NOT_CONVERGED: ~converged if elbow else rows(False),
            Reason.CALIBRATION_NOT_READY: ~ready,
            Reason.GIMBAL_LOCK: rows((gimbal or {}).get(name, False)),
        }
        codes = np.empty(n, dtype=object)
        codes[:] = Reason.OK  # (np.full would store a plain str)
        for reason in reversed(PRECEDENCE):  # the first of PRECEDENCE is written last: it wins
            codes[held[reason]] = reason
        out[name] = codes
    return out


def summary(reasons: Mapping[str, Reason]) -> Reason | None:
    """The one reason every angle shares (OK included), or None when they differ (or there are none)."""
    found = set(reasons.values())
    return next(iter(found)) if len(found) == 1 else None

