"""Recording files: the project's own CSV (reader and a plain writer), BROAD trials, Fusion's CSV layout.

The project's recording format, version 1, is a CSV file that a spreadsheet opens as it is::

    # agof-viz recording v1
    # units: t s, gyr rad/s, acc m/s^2, mag uT; q = reference orientation sensor->ENU [w x y z]
    sensor,t,gx,gy,gz,ax,ay,az,mx,my,mz,qw,qx,qy,qz
    0,0.010000000,0.00123,...

Empty magnetometer cells mean "no new reading"; empty ``q`` cells mean "no reference". Further ``#``
lines may carry metadata; rows are in time order. A file cut short by a crash reads up to its last
complete row.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from agof_viz import quaternion as qt
from agof_viz.core import STANDARD_GRAVITY, MargSample

MAGIC = "# agof-viz recording v1"
COLUMNS = ("sensor", "t", "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz", "qw", "qx", "qy", "qz")
FUSION_COLUMNS = ("Time (s)", "Gyroscope X (deg/s)", "Gyroscope Y (deg/s)", "Gyroscope Z (deg/s)",
                  "Accelerometer X (g)", "Accelerometer Y (g)", "Accelerometer Z (g)")
FUSION_MAG = ("Magnetometer X (uT)", "Magnetometer Y (uT)", "Magnetometer Z (uT)")


@dataclass
class Recording:
    """Samples read from a file, in time order, with what the reader noticed."""

    samples: list[MargSample]
    kind: str
    """'agof-csv', 'broad' or 'fusion-csv'."""
    skipped_rows: int = 0
    metadata: dict[str, str] = field(default_factory=dict)
    movement: np.ndarray | None = None
    """BROAD: per sample (one sensor), True in the trial's movement phases, the samples its metric scores;
    None for the other formats."""

    @property
    def duration(self) -> float:
        return self.samples[-1].t - self.samples[0].t if self.samples else 0.0


@dataclass(frozen=True)
class SensorArrays:
    """One sensor's samples as arrays, what the batch kernel and the timeline work on."""

    t: np.ndarray
    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray
    """(N, 3); a NaN row means no magnetometer reading on that sample."""
    truth: np.ndarray | None
    """(N, 4) reference orientation (NaN rows where none), or None when no sample has one."""


def sensor_arrays(samples: list[MargSample]) -> dict[int, SensorArrays]:
    """Time-ordered samples split by sensor into arrays, in sensor-id order."""
    rows: dict[int, list[MargSample]] = {}
    for s in samples:
        rows.setdefault(s.sensor, []).append(s)
    nan3, nan4 = (math.nan,) * 3, (math.nan,) * 4
    out = {}
    for sid, rs in sorted(rows.items()):
        has_truth = any(r.truth is not None for r in rs)
        out[sid] = SensorArrays(
            t=np.array([r.t for r in rs], float), gyr=np.array([r.gyr for r in rs], float),
            acc=np.array([r.acc for r in rs], float),
            mag=np.array([r.mag if r.mag is not None else nan3 for r in rs], float),
            truth=np.array([r.truth if r.truth is not None else nan4 for r in rs], float) if has_truth
            else None)
    return out


def _fmt(v: float) -> str:
    return repr(float(v))


class CsvRecordingWriter:
    """Writes samples as they arrive (a plain writer: the flushing, the other files and the sidecar of a
    session are :class:`agof_viz.recordings.writer.SessionWriter`'s).

    ``file``: an already open text file to write into instead of opening ``path`` (the session writer
    opens all its files in one place, so a test can make them fail like a full disk)."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None, *,
                 file: TextIO | None = None) -> None:
        self.path = Path(path)
        self._fh = file if file is not None else open(self.path, "w", encoding="utf-8", newline="")
        self._fh.write(MAGIC + "\n")
        self._fh.write("# units: t s, gyr rad/s, acc m/s^2, mag uT; q = reference orientation sensor->ENU"
                       " [w x y z]\n")
        for key, value in (metadata or {}).items():
            self._fh.write(f"# {key}: {value}\n")
        self._fh.write(",".join(COLUMNS) + "\n")
        self.rows = 0

    def write(self, s: MargSample) -> None:
        mag = ("", "", "") if s.mag is None else tuple(_fmt(v) for v in s.mag)
        truth = ("", "", "", "") if s.truth is None else tuple(_fmt(v) for v in s.truth)
        cells = (str(s.sensor), _fmt(s.t), *(_fmt(v) for v in s.gyr), *(_fmt(v) for v in s.acc), *mag, *truth)
        self._fh.write(",".join(cells) + "\n")
        self.rows += 1

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self) -> CsvRecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _floats(cells: list[str], finite: bool = True) -> tuple[float, ...] | None:
    """Empty cells → None (all empty) ; partly empty, or non-finite when ``finite``, → ValueError."""
    if all(c == "" for c in cells):
        return None
    values = tuple(float(c) for c in cells)
    if finite and not all(math.isfinite(v) for v in values):
        raise ValueError("non-finite value")
    return values


def read_agof_csv(path: str | Path, *, exact: bool = False) -> Recording:
    """The project's own recordings (rows that cannot be read, e.g. a last line cut by a crash, are
    skipped and counted).

    ``exact`` (session loading): keep non-finite values as written, so a recording loads back bit for
    bit, and drop a last line without its newline even if it parses: a crash can cut a number short
    (``0.7071`` of ``0.70710678``) and leave a valid-looking row."""
    text = Path(path).read_text(encoding="utf-8", errors="replace")
    lines = text.splitlines()
    cut = 0
    if exact and lines and not text.endswith("\n"):
        lines, cut = lines[:-1], 1
    if not lines or lines[0].strip() != MAGIC:
        raise ValueError(f"{path}: not an agof-viz recording (first line must be {MAGIC!r})")
    metadata: dict[str, str] = {}
    body = []
    for line in lines[1:]:
        if line.startswith("#"):
            key, _, value = line[1:].partition(":")
            metadata[key.strip()] = value.strip()
        else:
            body.append(line)
    samples: list[MargSample] = []
    skipped = cut
    reader = csv.reader(io.StringIO("\n".join(body)))
    header = next(reader, None)
    if header is None or tuple(header[:11]) != COLUMNS[:11]:
        raise ValueError(f"{path}: unexpected columns {header}")
    has_truth = len(header) >= 15
    for row in reader:
        try:
            if len(row) != len(header):
                raise ValueError("wrong number of cells")
            finite = not exact
            gyr, acc = _floats(row[2:5], finite), _floats(row[5:8], finite)
            if gyr is None or acc is None:
                raise ValueError("missing gyro or accelerometer")
            truth = _floats(row[11:15], finite) if has_truth else None
            samples.append(MargSample(int(row[0]), float(row[1]), gyr, acc, _floats(row[8:11], finite),  # type: ignore[arg-type]
                                      truth))  # type: ignore[arg-type]
        except ValueError:
            skipped += 1
    return Recording(samples, "agof-csv", skipped, metadata)


def _row(x: np.ndarray, i: int) -> tuple[float, float, float]:
    return (float(x[i, 0]), float(x[i, 1]), float(x[i, 2]))


BROAD_SUFFIXES = (".mat", ".hdf5", ".h5")
_BROAD_FIELDS = ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "sampling_rate")


@dataclass(frozen=True)
class BroadTrial:
    """A BROAD trial as arrays (what the benchmarks and the offline path work on; :func:`read_broad`
    turns it into samples for a replay)."""

    name: str
    rate: float
    """Hz; the timestamps are ``i / rate``."""
    arrays: SensorArrays
    """The one sensor's samples; ``truth`` is the optical reference (sensor → ENU), NaN rows where the
    markers were lost."""
    movement: np.ndarray
    """(N,) bool: the trial's movement phases, the only samples BROAD's metric scores (all True when the
    file has no ``movement`` field)."""

    @property
    def duration(self) -> float:
        return float(self.arrays.t[-1] - self.arrays.t[0]) if self.arrays.t.size else 0.0


def read_broad_trial(path: str | Path, max_seconds: float | None = None) -> BroadTrial:
    """The one BROAD reader: a trial (``.mat`` with scipy, ``.hdf5``/``.h5`` with h5py) as arrays, optionally
    only its first ``max_seconds``."""
    p = Path(path)
    if p.suffix.lower() == ".mat":
        from scipy.io import loadmat

        data = loadmat(p)
        fields = {k: np.asarray(data[k]) for k in (*_BROAD_FIELDS, "movement") if k in data}
    else:
        try:
            import h5py
        except ImportError as exc:
            raise ValueError(f"{p}: reading BROAD .hdf5 needs h5py (pip install h5py)") from exc
        with h5py.File(p, "r") as f:
            fields = {k: np.asarray(f[k]) for k in (*_BROAD_FIELDS, "movement") if k in f}
    missing = [k for k in _BROAD_FIELDS if k not in fields]
    if missing:
        raise ValueError(f"{p}: not a BROAD trial (no {', '.join(missing)})")
    gyr, acc, mag, quat = (np.asarray(fields[k], dtype=float) for k in _BROAD_FIELDS[:4])
    movement = fields.get("movement")
    if gyr.shape[0] != acc.shape[0] and gyr.shape[1] == acc.shape[0]:  # column-major files
        gyr, acc, mag, quat = gyr.T, acc.T, mag.T, quat.T
    n = gyr.shape[0]
    rate = float(np.ravel(fields["sampling_rate"])[0])
    moving = np.ones(n, bool) if movement is None else np.asarray(movement).astype(bool).ravel()
    if moving.shape[0] != n:
        raise ValueError(f"{p}: {moving.shape[0]} movement flags for {n} samples")
    t = np.arange(n) / rate
    keep = slice(None) if max_seconds is None else t < max_seconds
    mag = np.where(np.all(np.isfinite(mag), axis=1)[:, None], mag, np.nan)  # a partial row: no reading
    arrays = SensorArrays(t=t[keep], gyr=gyr[keep], acc=acc[keep], mag=mag[keep], truth=quat[keep])
    return BroadTrial(p.stem, rate, arrays, moving[keep])


def read_broad(path: str | Path) -> Recording:
    """A BROAD trial as samples (one sensor, the optical reference as ``truth``, None where the markers
    were lost), with its ``movement`` flags."""
    trial = read_broad_trial(path)
    a = trial.arrays
    samples = []
    for i in range(a.t.shape[0]):
        q = a.truth[i]  # type: ignore[index]
        truth = (float(q[0]), float(q[1]), float(q[2]), float(q[3])) if np.all(np.isfinite(q)) else None
        m = a.mag[i]
        samples.append(MargSample(0, float(a.t[i]), _row(a.gyr, i), _row(a.acc, i),
                                  _row(a.mag, i) if np.isfinite(m[0]) else None, truth))
    return Recording(samples, "broad", metadata={"sampling_rate": f"{trial.rate}", "trial": trial.name},
                     movement=trial.movement)


def read_fusion_csv(path: str | Path) -> Recording:
    """Fusion's ``sensor_data.csv`` layout (seconds, deg/s, g, optional µT)."""
    with open(path, encoding="utf-8", newline="") as fh:
        reader = csv.reader(fh)
        header = [h.strip() for h in next(reader)]
        try:
            idx = [header.index(c) for c in FUSION_COLUMNS]
        except ValueError as exc:
            raise ValueError(f"{path}: not a Fusion sensor_data.csv ({exc})") from exc
        midx = [header.index(c) for c in FUSION_MAG] if all(c in header for c in FUSION_MAG) else None
        samples = []
        skipped = 0
        d2r = math.pi / 180.0
        for row in reader:
            try:
                v = [float(row[i]) for i in idx]
                mag = tuple(float(row[i]) for i in midx) if midx else None
                if not all(math.isfinite(x) for x in v):
                    raise ValueError("non-finite")
            except (ValueError, IndexError):
                skipped += 1
                continue
            samples.append(MargSample(0, v[0], (v[1] * d2r, v[2] * d2r, v[3] * d2r),
                                      (v[4] * STANDARD_GRAVITY, v[5] * STANDARD_GRAVITY,
                                       v[6] * STANDARD_GRAVITY), mag))  # type: ignore[arg-type]
    return Recording(samples, "fusion-csv", skipped)


def read_recording(path: str | Path) -> Recording:
    """Any recording the project reads, chosen by suffix and first line."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such recording: {p}")
    suffix = p.suffix.lower()
    if suffix in BROAD_SUFFIXES:
        return read_broad(p)
    with open(p, encoding="utf-8", errors="replace") as fh:
        first = fh.readline().strip()
    if first == MAGIC:
        return read_agof_csv(p)
    if first.startswith("Time (s)"):
        return read_fusion_csv(p)
    raise ValueError(f"{p}: unknown recording format (expected an agof-viz CSV, a BROAD .mat/.hdf5 "
                     "or a Fusion sensor_data.csv)")


def is_recording_path(url: str) -> bool:
    """Whether ``open_source`` should treat ``url`` as a file to replay."""
    p = Path(url)
    return p.suffix.lower() in (".csv", *BROAD_SUFFIXES) and "://" not in url


@dataclass(frozen=True)
class JointTrial:
    """A dfjimu recording (``shared/data/dfjimu``): two sensors on segments joined by a 1-, 2- or 3-DoF
    joint, accelerometer and gyroscope only, with an optical reference per sensor."""

    name: str
    rate: float
    """Hz; the timestamps are ``i / rate``."""
    sensors: tuple[SensorArrays, SensorArrays]
    """Sensor 1 and sensor 2 (``mag`` all NaN: no magnetometer); ``truth`` the reference, sensor → the
    rig's global frame, advanced by one sample (the gyro lags the reference by about one sample), with
    NaN rows where the reference flips 180° for a single sample."""
    dof: int
    """Degrees of freedom of the joint (from the file name, ``data_2D_07`` → 2; 0 when not named)."""
    levers: tuple[np.ndarray, np.ndarray] | None = None
    """The rig's measured lever arms (m), each sensor → the joint centre in its own frame, for peers that
    need them (a tracker here must not: real users do not know them); None when the file has none."""


def read_joint_trial(path: str | Path) -> JointTrial:
    """A dfjimu ``.mat`` file with its documented quirks handled: the reference is shifted so that row
    i+1 of the sensors meets row i of the reference, and isolated reference samples more than 20° from
    both neighbours are dropped (NaN)."""
    from scipy.io import loadmat

    p = Path(path)
    try:
        d = loadmat(p, squeeze_me=True, struct_as_record=False)["data"]
        data, ref, rate = np.asarray(d.sensorData, float), np.asarray(d.ref, float), float(d.rate)
        levers = ((np.asarray(d.r_12, float), np.asarray(d.r_21, float))
                  if hasattr(d, "r_12") and hasattr(d, "r_21") else None)
    except (KeyError, AttributeError) as exc:
        raise ValueError(f"{p}: not a dfjimu recording (no data.sensorData/ref/rate)") from exc
    n = data.shape[0]
    t = np.arange(n) / rate
    sensors = []
    for k in range(2):
        q = np.full((n, 4), np.nan)
        q[1:] = ref[:-1, 4 * k:4 * k + 4]  # estimate[i + 1] against reference[i]
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        step = np.zeros(n)
        step[1:] = qt.angle_between(q[1:], q[:-1])
        jump_in, jump_out = step > np.radians(20), np.r_[step[1:], 0.0] > np.radians(20)
        q[jump_in & jump_out] = np.nan
        sensors.append(SensorArrays(t=t, acc=np.ascontiguousarray(data[:, 6 * k:6 * k + 3]),
                                    gyr=np.ascontiguousarray(data[:, 6 * k + 3:6 * k + 6]),
                                    mag=np.full((n, 3), np.nan), truth=q))
    digits = [c for c in p.stem.split("_")[1] if c.isdigit()] if "_" in p.stem else []
    return JointTrial(p.stem, rate, (sensors[0], sensors[1]), int(digits[0]) if digits else 0, levers)
