"""Saved calibrations: one JSON file per sensor (:class:`SensorCalibration`, :func:`load_calibrations`)
that carries the formulas it was made for (:data:`MODEL`), because the tools disagree on conventions
(Fusion ``S (u - h)``, the x-IMU3 manual ``S u - h``, MotionCal ``invW (m - V)``); a file written for
another formula is refused on load."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import tempfile
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import numpy.typing as npt

from agof_viz.calibration.base import CalibrationError, FloatArray, _readonly
from agof_viz.calibration.mag import MagFit
from agof_viz.core import MargSample

MODEL: Mapping[str, str] = MappingProxyType({
    "gyr": "w_c = w - b_g  (rad/s)",
    "acc": "a_c = K (a - b_a)  (m/s^2)",
    "mag": "m_c = W (m - h)  (uT)",
})
"""The formulas the calibration package applies, written into every calibration file and checked on load."""

FILE_FORMAT = "agof_viz.calibration"
FILE_VERSION = 1


def _utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


def _norm_formula(s: str) -> str:
    return " ".join(str(s).split())


def calibration_file_name(name: str) -> str:
    """File name for a sensor's calibration: the name with anything outside ``A–Z a–z 0–9 . _ -``
    replaced by ``_``, plus ``.json``. Names with path separators or ``..`` are refused outright
    (rather than silently renamed) because they suggest a path, not a sensor."""
    if not isinstance(name, str) or not name.strip():
        raise CalibrationError("sensor name must be a non-empty string")
    if any(c in name for c in ("/", "\\", "\0")) or ".." in name:
        raise CalibrationError(f"sensor name {name!r} contains a path separator or '..': refusing to use it "
                               "as a file name")
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", name.strip()).strip("._")
    if not stem:
        raise CalibrationError(f"sensor name {name!r} has no usable characters for a file name")
    if stem.split(".")[0].upper() in {"CON", "PRN", "AUX", "NUL", *(f"COM{i}" for i in range(10)),
                                      *(f"LPT{i}" for i in range(10))}:
        stem = "_" + stem
    return stem + ".json"


def _vec(d: Mapping[str, Any], key: str, shape: tuple[int, ...], where: str) -> FloatArray:
    if key not in d:
        raise CalibrationError(f"{where}: missing '{key}'")
    return _readonly(d[key], shape, f"{where}.{key}")


@dataclass(frozen=True, eq=False)
class SensorCalibration:
    """Calibration of one sensor in the formulas of :data:`MODEL`:
    ``w_c = w − b_g`` (rad/s), ``a_c = K (a − b_a)`` (m/s²), ``m_c = W (m − h)`` (µT).

    ``name`` identifies the sensor (and its file), ``sensor`` the stream id if known, ``date`` is
    ISO 8601 UTC, ``mag_field`` the field strength B (µT) of the fit, ``quality`` free figures
    (coverage, fit error, …). Arrays are read-only copies, so an instance can be shared with the
    source thread. The default is the identity calibration."""

    name: str
    sensor: int | None = None
    date: str = field(default_factory=_utc_now)
    gyr_bias: FloatArray = field(default_factory=lambda: np.zeros(3))
    acc_K: FloatArray = field(default_factory=lambda: np.eye(3))  # noqa: N815 (the formula's K)
    acc_b: FloatArray = field(default_factory=lambda: np.zeros(3))
    mag_W: FloatArray = field(default_factory=lambda: np.eye(3))  # noqa: N815 (the formula's W)
    mag_h: FloatArray = field(default_factory=lambda: np.zeros(3))
    mag_field: float | None = None
    quality: Mapping[str, float | int | str] = field(default_factory=dict)
    _fast: tuple[Any, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise CalibrationError("sensor name must be a non-empty string")
        if self.sensor is not None and (isinstance(self.sensor, bool) or not isinstance(self.sensor, int)):
            raise CalibrationError(f"sensor id must be an int or None, not {self.sensor!r}")
        try:
            datetime.fromisoformat(self.date)
        except (TypeError, ValueError):
            raise CalibrationError(f"date {self.date!r} is not ISO 8601") from None
        put = object.__setattr__
        put(self, "gyr_bias", _readonly(self.gyr_bias, (3,), "gyr_bias"))
        put(self, "acc_K", _readonly(self.acc_K, (3, 3), "acc_K"))
        put(self, "acc_b", _readonly(self.acc_b, (3,), "acc_b"))
        put(self, "mag_W", _readonly(self.mag_W, (3, 3), "mag_W"))
        put(self, "mag_h", _readonly(self.mag_h, (3,), "mag_h"))
        if self.mag_field is not None:
            if not (isinstance(self.mag_field, int | float) and math.isfinite(self.mag_field)
                    and self.mag_field > 0):
                raise CalibrationError(f"mag_field must be a positive number of µT, not {self.mag_field!r}")
            put(self, "mag_field", float(self.mag_field))
        q = dict(self.quality)
        for k, v in q.items():
            if not isinstance(k, str) or not isinstance(v, str | int | float) or (
                    isinstance(v, float) and not math.isfinite(v)):
                raise CalibrationError(f"quality entry {k!r}: {v!r} is not a finite number or a string")
        put(self, "quality", MappingProxyType(q))
        put(self, "_fast", (tuple(self.gyr_bias.tolist()), tuple(map(tuple, self.acc_K.tolist())),
                            tuple(self.acc_b.tolist()), tuple(map(tuple, self.mag_W.tolist())),
                            tuple(self.mag_h.tolist())))

    @property
    def model(self) -> dict[str, str]:
        """The formulas and units these parameters are for (written into the file)."""
        return dict(MODEL)

    @classmethod
    def identity(cls, name: str, sensor: int | None = None) -> SensorCalibration:
        return cls(name=name, sensor=sensor)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SensorCalibration):
            return NotImplemented
        return (self.name == other.name and self.sensor == other.sensor and self.date == other.date
                and self.mag_field == other.mag_field and dict(self.quality) == dict(other.quality)
                and all(np.array_equal(getattr(self, k), getattr(other, k))
                        for k in ("gyr_bias", "acc_K", "acc_b", "mag_W", "mag_h")))

    __hash__ = None  # type: ignore[assignment]

    # -- updating from wizard results (new date, other parts kept) --

    def with_gyr_bias(self, bias: npt.ArrayLike) -> SensorCalibration:
        return dataclasses.replace(self, gyr_bias=np.asarray(bias, dtype=np.float64), date=_utc_now())

    def with_acc(self, K: npt.ArrayLike, b: npt.ArrayLike) -> SensorCalibration:
        return dataclasses.replace(self, acc_K=np.asarray(K, dtype=np.float64),
                                   acc_b=np.asarray(b, dtype=np.float64), date=_utc_now())

    def with_mag(self, fit: MagFit) -> SensorCalibration:
        q = {**self.quality, "mag_fit_error_pct": fit.fit_error_pct, "mag_coverage_pct": fit.coverage_pct,
             "mag_points": fit.n_points}
        return dataclasses.replace(self, mag_W=fit.W, mag_h=fit.h, mag_field=fit.B, quality=q,
                                   date=_utc_now())

    # -- applying --

    def apply(self, sample: MargSample) -> MargSample:
        """A new sample with calibrated gyr, acc and mag (a missing mag stays ``None``)."""
        bg, K, ba, W, h = self._fast
        g, a = sample.gyr, sample.acc
        gyr = (g[0] - bg[0], g[1] - bg[1], g[2] - bg[2])
        d = (a[0] - ba[0], a[1] - ba[1], a[2] - ba[2])
        acc = tuple(r[0] * d[0] + r[1] * d[1] + r[2] * d[2] for r in K)
        mag = None
        if sample.mag is not None:
            m = sample.mag
            e = (m[0] - h[0], m[1] - h[1], m[2] - h[2])
            mag = tuple(r[0] * e[0] + r[1] * e[1] + r[2] * e[2] for r in W)
        return dataclasses.replace(sample, gyr=gyr, acc=acc, mag=mag)  # type: ignore[arg-type]

    def apply_arrays(self, gyr: npt.ArrayLike, acc: npt.ArrayLike,
                     mag: npt.ArrayLike | None = None) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        """The same formulas on (N, 3) arrays (replays, batch export)."""
        g = np.asarray(gyr, dtype=np.float64) - self.gyr_bias
        a = (np.asarray(acc, dtype=np.float64) - self.acc_b) @ self.acc_K.T
        m = None if mag is None else (np.asarray(mag, dtype=np.float64) - self.mag_h) @ self.mag_W.T
        return g, a, m

    # -- files --

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FILE_FORMAT,
            "version": FILE_VERSION,
            "name": self.name,
            "sensor": self.sensor,
            "date": self.date,
            "model": dict(MODEL),
            "gyr": {"b_g": self.gyr_bias.tolist()},
            "acc": {"K": self.acc_K.tolist(), "b_a": self.acc_b.tolist()},
            "mag": {"W": self.mag_W.tolist(), "h": self.mag_h.tolist(), "B": self.mag_field},
            "quality": dict(self.quality),
        }

    def to_json(self) -> str:
        # repr-exact floats: json round-trips float64 bit for bit
        return json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n"

    @classmethod
    def from_dict(cls, d: Any, source: str = "calibration") -> SensorCalibration:
        """Parse and check a stored calibration; refuses another format, version or model formula."""
        if not isinstance(d, Mapping):
            raise CalibrationError(f"{source}: not a JSON object")
        if d.get("format") != FILE_FORMAT:
            raise CalibrationError(f"{source}: not an {FILE_FORMAT} file (format {d.get('format')!r})")
        if d.get("version") != FILE_VERSION:
            raise CalibrationError(f"{source}: unsupported version {d.get('version')!r} "
                                   f"(this program reads version {FILE_VERSION})")
        model = d.get("model")
        if not isinstance(model, Mapping):
            raise CalibrationError(f"{source}: no 'model' formulas: refusing to guess the convention")
        unknown = sorted(set(map(str, model)) - set(MODEL))
        if unknown:
            raise CalibrationError(f"{source}: unknown model entries {unknown}")
        for key, want in MODEL.items():
            got = model.get(key)
            if got is None or _norm_formula(got) != _norm_formula(want):
                raise CalibrationError(
                    f"{source}: model for '{key}' is {got!r}, but this program applies {want!r}; refusing to "
                    "apply parameters made for a different formula (convert them first)")
        try:
            gyr, acc, mag = d["gyr"], d["acc"], d["mag"]
            if not all(isinstance(x, Mapping) for x in (gyr, acc, mag)):
                raise CalibrationError(f"{source}: 'gyr', 'acc' and 'mag' must be objects")
            B = mag.get("B")
            quality = d.get("quality") or {}
            if not isinstance(quality, Mapping):
                raise CalibrationError(f"{source}: 'quality' must be an object")
            return cls(name=d["name"], sensor=d.get("sensor"), date=d["date"],
                       gyr_bias=_vec(gyr, "b_g", (3,), f"{source}: gyr"),
                       acc_K=_vec(acc, "K", (3, 3), f"{source}: acc"),
                       acc_b=_vec(acc, "b_a", (3,), f"{source}: acc"),
                       mag_W=_vec(mag, "W", (3, 3), f"{source}: mag"),
                       mag_h=_vec(mag, "h", (3,), f"{source}: mag"),
                       mag_field=B, quality=quality)
        except KeyError as exc:
            raise CalibrationError(f"{source}: missing {exc}") from None
        except CalibrationError as exc:
            msg = str(exc)
            raise CalibrationError(msg if msg.startswith(source) else f"{source}: {msg}") from None

    @classmethod
    def from_json(cls, text: str, source: str = "calibration") -> SensorCalibration:
        try:
            d = json.loads(text)
        except (json.JSONDecodeError, TypeError) as exc:
            raise CalibrationError(f"{source}: not valid JSON ({exc})") from None
        return cls.from_dict(d, source)

    def save(self, directory: str | os.PathLike[str], *, overwrite: bool = True) -> Path:
        """Write ``<directory>/<sanitised name>.json`` atomically (created if missing) and return it.

        Refuses names that are paths and any target that resolves outside ``directory`` (e.g. through a
        symlink)."""
        base = Path(directory)
        base.mkdir(parents=True, exist_ok=True)
        base_r = base.resolve()
        target = base / calibration_file_name(self.name)
        if target.resolve().parent != base_r:
            raise CalibrationError(f"refusing to write {target}: it resolves outside {base_r}")
        if target.exists() and not overwrite:
            raise CalibrationError(f"{target} exists (overwrite=False)")
        fd, tmp = tempfile.mkstemp(dir=base_r, prefix=".calib-", suffix=".tmp")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(self.to_json())
            os.replace(tmp, target)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return target

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> SensorCalibration:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise CalibrationError(f"{p}: cannot read ({exc})") from None
        return cls.from_json(text, str(p))


def load_calibrations(directory: str | os.PathLike[str], *,
                      strict: bool = True) -> dict[str, SensorCalibration]:
    """All calibrations in ``directory`` keyed by sensor name ("loaded at start").

    A missing directory gives ``{}``; JSON files that are not calibration files (no matching
    ``format``) are skipped. A broken calibration file, or two files for one name, raises
    :class:`CalibrationError` naming the file, or with ``strict=False`` is skipped with a warning, so
    a bad file never silently changes which calibration is applied."""
    base = Path(directory)
    out: dict[str, SensorCalibration] = {}
    where: dict[str, Path] = {}
    if not base.is_dir():
        return out
    for p in sorted(base.glob("*.json")):
        try:
            try:
                d = json.loads(p.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise CalibrationError(f"{p}: cannot read ({exc})") from None
            if not isinstance(d, Mapping) or d.get("format") != FILE_FORMAT:
                continue
            cal = SensorCalibration.from_dict(d, str(p))
            if cal.name in out:
                raise CalibrationError(f"{p} and {where[cal.name]} both calibrate sensor {cal.name!r}")
        except CalibrationError as exc:
            if strict:
                raise
            warnings.warn(f"calibration skipped: {exc}", stacklevel=2)
            continue
        out[cal.name] = cal
        where[cal.name] = p
    return out
