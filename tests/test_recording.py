"""Session recordings: exact round trip, crash and full-disk safety, the pipeline's recorder, the CLI."""

from __future__ import annotations

import dataclasses
import errno
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import wait_until

import agof_viz.recordings.format as session_format
import agof_viz.recordings.writer as session_writer
from agof_viz.calibration import SensorCalibration
from agof_viz.filters.agof import AgofParams
from agof_viz.limb import SegmentCalibration, UpperLimb
from agof_viz.pipeline import Outcome, Pipeline, recording_path
from agof_viz.recordings.command import main as record_main
from agof_viz.recordings.format import params_from_dict, params_to_dict
from agof_viz.recordings.raw import CsvRecordingWriter, read_recording
from agof_viz.recordings.reader import load_session
from agof_viz.recordings.writer import SessionWriter
from agof_viz.sources.base import MargSample

REPO = Path(__file__).resolve().parents[1]
NASTY = (math.inf, -math.inf, math.nan, -0.0, 5e-324, 1e300, 0.1 + 0.2, -1.0 / 3.0)


def bits(values: object) -> bytes:
    """Float64 bits (NaN compares equal to itself here, as it must for 'exactly')."""
    return np.asarray(values, dtype=np.float64).tobytes()


def same_sample(a: MargSample, b: MargSample) -> bool:
    return (a.sensor == b.sensor and bits(a.t) == bits(b.t) and bits(a.gyr) == bits(b.gyr)
            and bits(a.acc) == bits(b.acc)
            and (a.mag is None) == (b.mag is None) and (a.mag is None or bits(a.mag) == bits(b.mag))
            and (a.truth is None) == (b.truth is None)
            and (a.truth is None or bits(a.truth) == bits(b.truth)))


def synthetic(rng: np.random.Generator, n: int = 60) -> list[MargSample]:
    out = []
    for i in range(n):
        v = rng.normal(size=14) * 10.0 ** rng.integers(-8, 8, size=14)
        if i % 7 == 3:
            v[:3] = NASTY[i % len(NASTY)]
        mag = None if i % 3 == 0 else ((math.nan,) * 3 if i % 5 == 1 else tuple(v[6:9]))  # none / NaN row
        truth = None if i % 4 == 0 else tuple(v[9:13])
        out.append(MargSample(i % 2, i * 0.01 + 1e-7 * v[13], tuple(v[:3]), tuple(v[3:6]), mag, truth))  # type: ignore[arg-type]
    return out


def write_session(path: Path) -> dict[str, object]:
    """A session of awkward values written by hand; returns what went in."""
    rng = np.random.default_rng(7)
    samples = synthetic(rng)
    estimates = [(s.sensor, s.t, rng.normal(size=4), rng.normal(size=3) * 1e-3, bool(i % 2), bool(i % 3 == 0))
                 for i, s in enumerate(samples)]
    estimates[5][2][1] = math.nan
    estimates[6][3][0] = math.inf
    names = session_format.default_angle_names()
    angle_rows = []
    for i in range(25):
        a = {k: float(x) for k, x in zip(names, rng.normal(size=len(names)) * 90.0, strict=True)}
        a["elbow_flexion"] = NASTY[i % len(NASTY)]
        u = {k: bool(rng.random() < 0.3) for k in names}
        pos = {k: rng.normal(size=3) for k in session_format.POSITIONS}
        seg = {k: rng.normal(size=4) for k in session_format.SEGMENTS}
        angle_rows.append((i * 0.01, a, u, pos, seg))
    params = [(0.0, None, AgofParams.paper()),  # bias_max and dt_max inf, eps_dip None
              (0.2, None, AgofParams.recommended(beta=1, eps_mag_rel=0.1 + 0.2, eps_acc=math.inf)),
              (0.3, 1, AgofParams.recommended(zeta=5e-324, frame="NED"))]
    cal = SensorCalibration("upper_arm", 0, gyr_bias=[1e-3, -0.0, 1.0 / 3.0], mag_h=[10.0, -5.5, 0.1 + 0.2],
                            mag_field=49.5, quality={"mag_coverage_pct": 87.5, "note": "x"})
    ident = np.array([1.0, 0.0, 0.0, 0.0])
    limb = UpperLimb("left", 0.31, 0.26, 0.19, SegmentCalibration(
        np.array([0.5, 0.5, 0.5, 0.5]), rng.normal(size=4), ident, pose="t_pose", method="static",
        notes=("facing 0.0°",)))
    w = SessionWriter(path, source="sim://arm?seed=7", sensors={0: "upper_arm"},
                      calibrations={"upper_arm": cal}, limb=limb)
    for s in samples:
        w.write_sample(s)
    for e in estimates:
        w.write_estimate(*e)
    for row in angle_rows:
        w.write_angles(*row)
    for t, sensor, p in params:
        w.write_params(t, sensor, p)
    w.update_sidecar(sensors={0: "upper_arm", 1: "forearm"})
    w.close()
    return {"samples": samples, "estimates": estimates, "angles": angle_rows, "params": params, "cal": cal,
            "limb": limb}


def test_a_session_loads_back_bit_for_bit(tmp_path):
    """Every value comes back exactly; every time as the session's (seconds since its first row, here its
    first sample), with the source's clock there in the sidecar."""
    put = write_session(tmp_path / "s1.csv")
    names = session_format.default_angle_names()
    t0 = put["samples"][0].t  # type: ignore[index]
    assert t0 != 0.0
    for given in ("s1", "s1.csv", "s1.json", "s1.estimates.csv", "s1.params.jsonl"):
        s = load_session(tmp_path / given)
        assert s.paths.base == tmp_path / "s1" and s.complete and not s.notes
        assert set(s.skipped.values()) == {0}
        assert s.source_t0 == t0 and s.info["time_base"] == "seconds since the session's first sample"
        assert len(s.samples) == len(put["samples"])  # type: ignore[arg-type]
        assert s.samples[0].t == 0.0
        assert all(same_sample(a, dataclasses.replace(b, t=b.t - t0))
                   for a, b in zip(s.samples, put["samples"], strict=True))  # type: ignore[call-overload]
        for sid in (0, 1):
            rows = [e for e in put["estimates"] if e[0] == sid]  # type: ignore[attr-defined]
            got = s.estimates[sid]
            assert bits(got.t) == bits([e[1] - t0 for e in rows])
            assert bits(got.quat) == bits([e[2] for e in rows])
            assert bits(got.bias) == bits([e[3] for e in rows])
            assert got.acc_rejected.tolist() == [e[4] for e in rows]
            assert got.mag_rejected.tolist() == [e[5] for e in rows]
        rows = put["angles"]
        assert bits(s.angles.t) == bits([r[0] - t0 for r in rows])  # type: ignore[union-attr]
        assert list(s.angles.angles) == list(names)
        for k in names:  # an unreliable angle is an empty cell, read as NaN
            want = [math.nan if r[2][k] else r[1][k] for r in rows]  # type: ignore[union-attr]
            assert bits(s.angles.angles[k]) == bits(want), k
        for k in session_format.POSITIONS:
            assert bits(s.angles.positions[k]) == bits([r[3][k] for r in rows])  # type: ignore[union-attr]
        for k in session_format.SEGMENTS:
            assert bits(s.angles.segments[k]) == bits([r[4][k] for r in rows])  # type: ignore[union-attr]
        want = [(t - t0, c, p) for t, c, p in put["params"]]  # type: ignore[attr-defined]
        assert [(c.t, c.sensor, c.params) for c in s.params] == want
        assert type(s.params[1].params.beta) is int  # an int stays an int
        assert s.params_at(0.25 - t0, 1).beta == 1  # type: ignore[union-attr]
        assert s.params_at(0.35 - t0, 1).frame == "NED"  # type: ignore[union-attr]
        assert s.params_at(0.35 - t0, 0).eps_acc == math.inf and s.params_at(-5.0, 0) == AgofParams.paper()
        assert s.sensors == {0: "upper_arm", 1: "forearm"}
        assert s.calibrations == {"upper_arm": put["cal"]}
        limb: UpperLimb = put["limb"]  # type: ignore[assignment]
        assert s.limb is not None and s.limb.calibration is not None and limb.calibration is not None
        assert (s.limb.side, s.limb.upper_arm_length, s.limb.forearm_length, s.limb.hand_length) == (
            "left", 0.31, 0.26, 0.19)
        for k in ("body", "humerus_offset", "forearm_offset"):
            assert bits(getattr(s.limb.calibration, k)) == bits(getattr(limb.calibration, k))
        assert (s.limb.calibration.pose, s.limb.calibration.notes) == ("t_pose", ("facing 0.0°",))
        assert s.info["source"] == "sim://arm?seed=7" and s.info["samples"] == {"0": 30, "1": 30}
        assert s.info["software_version"] and s.info["start_time"].endswith("Z")


def test_json_has_no_infinity_so_inf_is_a_string():
    d = params_to_dict(AgofParams.paper())
    assert d["bias_max"] == "inf" and d["dt_max"] == "inf" and d["eps_dip"] is None
    assert params_from_dict(d) == AgofParams.paper()
    unknown: list[str] = []
    assert params_from_dict({"beta": 0.05, "from_the_future": 1}, unknown) == AgofParams(beta=0.05)
    assert unknown == ["from_the_future"]


def test_cut_short_last_lines_are_dropped_and_missing_files_leave_parts_empty(tmp_path):
    write_session(tmp_path / "s")
    full = load_session(tmp_path / "s")
    for suffix in (".csv", ".estimates.csv", ".angles.csv", ".params.jsonl"):
        f = tmp_path / f"s{suffix}"
        f.write_text(f.read_text()[:-2])  # the newline and a digit: the row would still parse
    cut = load_session(tmp_path / "s")
    assert len(cut.samples) == len(full.samples) - 1
    assert all(same_sample(a, b) for a, b in zip(cut.samples, full.samples, strict=False))
    assert len(cut.estimates[1].t) == len(full.estimates[1].t) - 1
    assert len(cut.angles) == len(full.angles) - 1 and len(cut.params) == len(full.params) - 1
    assert set(cut.skipped.values()) == {1}

    for suffix in (".estimates.csv", ".angles.csv", ".params.jsonl", ".json"):
        (tmp_path / f"s{suffix}").unlink()
    bare = load_session(tmp_path / "s.csv")  # a plain v1 recording
    assert len(bare.samples) == len(cut.samples) and not bare.estimates and len(bare.angles) == 0
    assert bare.params == [] and bare.info == {} and bare.limb is None and not bare.complete
    with CsvRecordingWriter(tmp_path / "plain.csv") as w:
        w.write(cut.samples[0])
    assert len(load_session(tmp_path / "plain").samples) == 1
    with pytest.raises(FileNotFoundError):
        load_session(tmp_path / "nothing")


def test_sigkill_leaves_a_session_that_loads_up_to_the_last_flush(tmp_path):
    out = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "agof_viz.recordings", "--source", "simulator",
                             "--seconds", "60", str(out)],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        angles = tmp_path / "killed.angles.csv"
        assert wait_until(lambda: angles.is_file() and angles.read_text().count("\n") > 3 + 30, 20.0), \
            proc.stderr.read1().decode() if proc.poll() is not None else "no angles yet"  # type: ignore[union-attr]
        angles_on_disk = angles.read_text().count("\n") - 4  # magic, time base, units, header
        on_disk = (tmp_path / "killed.csv").read_text().count("\n") - 6  # magic, units, 3 metadata, header
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(5.0)
    assert proc.returncode == -signal.SIGKILL
    s = load_session(out)
    assert not s.complete and s.info["format"] == "agof-viz session v1"
    assert s.source_t0 is not None and s.samples[0].t == 0.0  # the time base is on disk from the first row
    assert s.sensors == {0: "upper_arm", 1: "forearm"}
    assert s.limb is not None and s.limb.calibration is not None  # rewritten when the limb was calibrated
    assert len(s.samples) >= on_disk > 150  # every complete line that had reached the disk loads
    assert all(n <= 1 for n in s.skipped.values())  # at most the one line the kill cut short
    for sid in (0, 1):  # the files agree with each other up to the last flush of each
        t_raw = np.array([x.t for x in s.samples_of(sid)])
        t_est = s.estimates[sid].t
        n = min(len(t_raw), len(t_est))
        assert n > 50 and abs(len(t_raw) - len(t_est)) < 200 and bits(t_raw[:n]) == bits(t_est[:n])
    assert len(s.angles) >= angles_on_disk > 30 and np.all(np.diff(s.angles.t) > 0)
    assert s.angles.t[0] >= s.samples[0].t and s.params and s.params[0].params == AgofParams.recommended()


class FullDisk:
    """A text file on a disk with ``budget`` bytes left (shared by all files): the write that does not
    fit stores what fits, then fails with ENOSPC, as the kernel does."""

    def __init__(self, fh, budget: list[int]) -> None:
        self._fh, self._budget = fh, budget

    def write(self, text: str) -> int:
        room = self._budget[0]
        if len(text) > room:
            self._fh.write(text[:room])
            self._budget[0] = 0
            raise OSError(errno.ENOSPC, "No space left on device")
        self._budget[0] -= len(text)
        return self._fh.write(text)

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> FullDisk:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def test_a_full_disk_stops_the_recording_keeps_tracking_and_what_was_written_loads(tmp_path, monkeypatch):
    budget = [150_000]  # about a second and a half of the simulator's session
    real_open = session_writer._open_text
    monkeypatch.setattr(session_writer, "_open_text",
                        lambda path, mode="w": FullDisk(real_open(path, mode), budget))
    p = Pipeline("sim://arm?seed=3", recordings=tmp_path / "rec", calibrations=tmp_path / "cal").start()
    try:
        path = p.start_recording("full")
        assert wait_until(lambda: any("recording stopped" in m for m in p.snapshot().messages), 10.0)
        snap = p.snapshot()
        assert snap.recording is None and any("No space left on device" in m for m in snap.messages)
        assert any("kept what was written" in m for m in snap.messages)
        n = snap.processed
        assert wait_until(lambda: p.snapshot().processed > n + 50, 3.0)  # tracking goes on
        info = p.recording_info()
        assert info is not None and not info.active and "No space left" in (info.error or "")
    finally:
        p.close()
    s = load_session(path)
    assert not s.complete  # the final sidecar did not fit either: the first one stays
    assert len(s.samples) > 50 and {x.sensor for x in s.samples} == {0, 1}
    assert all(n <= 1 for n in s.skipped.values()) and not s.notes
    assert len(read_recording(path).samples) == len(s.samples)  # the raw file replays as it is


def test_a_disk_full_from_the_start_refuses_to_record_and_tracking_goes_on(tmp_path, monkeypatch):
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full")
    rec = tmp_path / "rec"
    rec.mkdir()
    real_open = session_writer._open_text

    def full(path: Path, mode: str = "w"):  # the estimates on /dev/full: ENOSPC on the first flush
        on_full = path.name.endswith(".estimates.csv")
        return real_open(Path("/dev/full"), "w") if on_full else real_open(path, mode)

    monkeypatch.setattr(session_writer, "_open_text", full)
    p = Pipeline("sim://arm?seed=3", recordings=rec, calibrations=tmp_path / "cal").start()
    try:
        p.start_recording("x")
        assert wait_until(lambda: p.snapshot().outcomes.get("recording") == Outcome.FAILED, 5.0)
        assert any("No space left" in m for m in p.snapshot().messages) and p.snapshot().recording is None
        n = p.snapshot().processed
        assert wait_until(lambda: p.snapshot().processed > n, 3.0)
    finally:
        p.close()
    assert not any(rec.iterdir())  # the refused session's empty files are not left behind


def test_the_pipeline_records_parameter_changes_at_their_sample_time(tmp_path):
    p = Pipeline("sim://arm?seed=5", recordings=tmp_path / "rec", calibrations=tmp_path / "cal")
    path = p.start_recording("params")  # before start: the session begins with the first sample
    p.start()
    try:
        assert wait_until(lambda: p.snapshot().calibrated, 10.0)
        p.set_params(AgofParams.recommended(beta=0.05))
        assert wait_until(lambda: p.params().beta == 0.05, 2.0)
        time.sleep(0.1)
        p.set_params(AgofParams.recommended(beta=0.05, zeta=0.01), sensor=1)
        assert wait_until(lambda: p.params(1).zeta == 0.01, 2.0)
        time.sleep(0.3)
        p.stop_recording()
        assert wait_until(lambda: any("recording saved" in m for m in p.snapshot().messages), 3.0)
    finally:
        p.close()
    s = load_session(path)
    assert s.complete and s.sensors == {0: "upper_arm", 1: "forearm"}
    assert [(c.sensor, c.params.beta, c.params.zeta) for c in s.params] == [
        (None, 0.0756, 0.003), (None, 0.05, 0.003), (1, 0.05, 0.01)]
    times = {x.t for x in s.samples}
    assert s.params[0].t == s.samples[0].t
    assert s.params[1].t in times and s.params[1].t < s.params[2].t in times  # the latest sample's time
    assert s.params_at(s.params[2].t, 0).zeta == 0.003 and s.params_at(s.params[2].t, 1).zeta == 0.01  # type: ignore[union-attr]
    assert {k: len(v.t) for k, v in s.estimates.items()} == {0: len(s.samples_of(0)), 1: len(s.samples_of(1))}
    fore_t = np.array([x.t for x in s.samples_of(1)])  # one angle row per forearm sample, once calibrated
    assert len(s.angles) > 20 and np.array_equal(s.angles.t, fore_t[fore_t >= s.angles.t[0]])
    assert s.limb is not None and s.limb.calibration is not None
    finite = [k for k, v in s.angles.angles.items() if np.isfinite(v).all()]
    assert "elbow_flexion" in finite and "shoulder_elevation" in finite


def test_gui_names_still_stay_in_the_recordings_folder(tmp_path):
    for bad in ("../x", "a/b", "x.estimates", "y.ANGLES.csv"):
        with pytest.raises(ValueError, match="not allowed"):
            recording_path(tmp_path, bad)
    assert recording_path(tmp_path, "trial.1").name == "trial.1.csv"


def test_record_cli_writes_all_five_files(tmp_path, capsys):
    out = tmp_path / "cli"
    assert record_main(["--source", "simulator", "--seconds", "3.5", "--calibration", str(tmp_path / "cal"),
                        str(out)]) == 0
    printed = capsys.readouterr().out
    for suffix in (".csv", ".estimates.csv", ".angles.csv", ".params.jsonl", ".json"):
        assert (tmp_path / f"cli{suffix}").is_file() and f"cli{suffix}" in printed
    assert "upper_arm" in printed and "forearm" in printed and "complete" in printed
    s = load_session(out)
    assert s.complete and s.sensors == {0: "upper_arm", 1: "forearm"} and not s.notes
    span = s.samples[-1].t - s.samples[0].t
    assert 3.4 < span <= 3.5  # seconds of sample time, cut exactly
    assert {k: len(v.t) for k, v in s.estimates.items()} == {0: len(s.samples_of(0)), 1: len(s.samples_of(1))}
    assert len(s.angles) > 50 and s.limb is not None and s.limb.calibration is not None  # auto N-pose
    assert all(x.truth is not None for x in s.samples) and len(s.params) == 1

    copy = tmp_path / "copy.csv"  # a FILE source: flat out, ends with the file
    assert record_main(["--source", str(tmp_path / "cli.csv"), "--seconds", "100", "--calibration",
                        str(tmp_path / "cal"), str(copy)]) == 0
    c = load_session(copy)
    assert c.complete and all(same_sample(a, b) for a, b in zip(c.samples, s.samples, strict=True))
    assert c.sensors == s.sensors  # the recorded names, not the replay's "sensor 0"
    # the automatic N-pose is timed in sample time, so a file replayed flat out is calibrated too
    assert len(c.angles) > 50 and c.limb is not None and c.limb.calibration is not None


def test_record_cli_refuses_a_bad_output_or_source_with_the_reason(tmp_path, capsys):
    cal = ["--calibration", str(tmp_path / "cal")]
    (tmp_path / "file").write_text("")
    assert record_main(["--seconds", "1", *cal, str(tmp_path / "file" / "x")]) == 2
    assert "file" in capsys.readouterr().err
    assert record_main(["--seconds", "1", *cal, str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert record_main(["--source", "/dev/does-not-exist-agof", "--seconds", "1", *cal,
                        str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err
    assert "cannot open /dev/does-not-exist-agof" in err
    assert err.strip().splitlines()[-1].startswith("agof_viz.recordings: ")  # the one-line reason, last
    assert not list(tmp_path.glob("p*"))  # nothing recorded, nothing left behind
    assert record_main(["--source", "/dev/does-not-exist-agof", "--seconds", "1", *cal,
                        str(tmp_path / "made" / "for" / "p")]) == 2
    assert not (tmp_path / "made").exists()  # not even the folders it made for it
    assert record_main(["--source", str(tmp_path / "missing.csv"), "--seconds", "1", *cal,
                        str(tmp_path / "m")]) == 2
    assert "no such recording" in capsys.readouterr().err
    assert record_main(["--seconds", "0", *cal, str(tmp_path / "z")]) == 2
    assert "--seconds" in capsys.readouterr().err
    (tmp_path / "taken.json").write_text("{}")
    assert record_main(["--seconds", "1", *cal, str(tmp_path / "taken")]) == 2
    assert "exists" in capsys.readouterr().err


def _session_file(folder: Path, names: dict[int, str], seconds: float = 4.0) -> Path:
    """A short session of the simulated arm whose sidecar names its sensors ``names``."""
    from agof_viz.sources.simulator import SimConfig, Simulator

    rec = Simulator(SimConfig(rate=100.0, seed=1)).generate(seconds)
    with SessionWriter(folder / "src", source="test", sensors=names) as w:
        for s in rec.samples():
            w.write_sample(s)
    return folder / "src.csv"


def test_record_from_a_file_into_a_new_folder_keeps_the_sensor_names(tmp_path, capsys):
    src = _session_file(tmp_path, {0: "left biceps", 1: "left wrist"})
    out = tmp_path / "recordings" / "trial-1"  # the folder does not exist yet: made, as export -o does
    assert record_main(["--source", str(src), "--seconds", "2", "--no-calibrate", "--calibration",
                        str(tmp_path / "cal"), str(out)]) == 0
    captured = capsys.readouterr()
    s = load_session(out)
    assert s.complete and s.sensors == {0: "left biceps", 1: "left wrist"}
    assert "left biceps" in captured.out and "ended" not in captured.err  # a full run: nothing to say
    assert 1.98 < s.samples[-1].t - s.samples[0].t <= 2.0


def test_record_says_the_file_ended_only_when_it_cut_the_recording_short(tmp_path, capsys):
    src = _session_file(tmp_path, {0: "a", 1: "b"}, seconds=3.0)
    cal = ["--no-calibrate", "--calibration", str(tmp_path / "cal")]
    assert record_main(["--source", str(src), "--seconds", "100", *cal, str(tmp_path / "long")]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("agof_viz.recordings: the file ended after 2.99 s of the 100 s asked for")
    assert record_main(["--source", str(src), "--seconds", "2.99", *cal, str(tmp_path / "exact")]) == 0
    assert "ended" not in capsys.readouterr().err  # the whole file was asked for: a full run


@pytest.mark.slow
def test_a_session_started_mid_run_counts_from_its_first_sample_and_its_exports_and_timeline_agree(tmp_path):
    """Issue 20's "two time bases": a recording started 4 s into a run once exported t = 4… while the
    timeline showed 0…; now the session's files, the timeline and every export count from the session's
    first sample, and the sidecar keeps the source's clock there."""
    from bvh_reader import read_bvh

    from agof_viz.export import export_session, read_angles_csv, read_mot, read_sto
    from agof_viz.recordings.player import SessionPlayer

    p = Pipeline("sim://arm?seed=2&speed=4&seconds=14", recordings=tmp_path / "rec",
                 calibrations=tmp_path / "cal").start()
    try:
        assert wait_until(lambda: p.snapshot(history=False).t > 4.0, 60.0)
        path = p.start_recording("mid")
        assert wait_until(lambda: p.snapshot(history=False).stats.state == "finished", 60.0)  # type: ignore[union-attr]
        p.stop_recording()
        assert wait_until(lambda: not p.recording_info().active, 10.0)  # type: ignore[union-attr]
    finally:
        p.close()
    s = load_session(path)
    assert s.source_t0 is not None and s.source_t0 > 4.0  # the simulator's clock at the first sample
    assert s.samples[0].t == 0.0 and min(x.t for x in s.samples) == 0.0 and s.samples[-1].t < 10.5
    assert s.params[0].t == 0.0 and 0.0 <= s.angles.t[0] < 0.1  # calibrated before: angles from the start
    for suffix in (".csv", ".estimates.csv", ".angles.csv"):  # each file says what t is
        head = path.with_name(f"mid{suffix}").read_text().splitlines()[:3]
        assert any("t = seconds since the session's first sample" in line for line in head), (suffix, head)

    player = SessionPlayer(path)
    assert player.t0 == 0.0  # the timeline's 0 is the session's 0
    first_row = float(player.pose_t[0]) - player.t0  # where the first joint-angle row sits on the timeline
    _, t_mot, _ = read_mot(export_session(path, "mot", log=lambda _: None))
    t_csv, _ = read_angles_csv(export_session(path, "csv", log=lambda _: None))
    header, t_sto, _ = read_sto(export_session(path, "sto", log=lambda _: None))
    notes: list[str] = []
    read_bvh(export_session(path, "bvh", log=notes.append))
    assert t_mot[0] == t_csv[0] == t_sto[0] == first_row == s.angles.t[0]
    np.testing.assert_array_equal(t_mot, s.angles.t)  # row for row the session's own times
    assert float(header["source_t0"]) == s.source_t0
    assert any(f"BVH frame 0 is at t = {first_row:.3f} s" in n for n in notes), notes


def test_a_taken_name_is_never_overwritten_from_any_path(tmp_path, capsys, monkeypatch):
    """A session is all its files, exports included: the writer refuses a taken name, create_session and
    the pipeline take the next free one, the record CLI refuses an explicit OUT unless --next-free."""
    from agof_viz.recordings.format import free_session
    from agof_viz.recordings.writer import SessionExistsError, create_session

    (tmp_path / "exports").mkdir()
    (tmp_path / "exports" / "old.sto").write_text("x")  # only an export of it is left: still taken
    (tmp_path / "legacy_angles.csv").write_text("x")  # an export under the name used before exports/
    for name in ("old", "legacy"):
        with pytest.raises(SessionExistsError, match="never overwrites"):
            SessionWriter(tmp_path / name)
        assert free_session(tmp_path / name).base.name == f"{name}-2"
    assert sorted(f.name for f in tmp_path.iterdir()) == ["exports", "legacy_angles.csv"]  # nothing made
    w = create_session(tmp_path / "old.csv", source="test")
    w.close()
    assert w.paths.base.name == "old-2" and free_session(tmp_path / "old").base.name == "old-3"
    with pytest.raises(SessionExistsError):
        create_session(tmp_path / "old-2", next_free=False)
    (tmp_path / "race.params.jsonl").write_text("x")  # made by another writer after the check passed:
    with monkeypatch.context() as m:  # the exclusive open still refuses, and the writer removes its own
        m.setattr(session_format.SessionPaths, "taken", lambda self: [])
        with pytest.raises(SessionExistsError, match=r"race\.params\.jsonl"):
            SessionWriter(tmp_path / "race")
    assert sorted(f.name for f in tmp_path.glob("race*")) == ["race.params.jsonl"]
    assert (tmp_path / "race.params.jsonl").read_text() == "x"

    src = _session_file(tmp_path, {0: "a", 1: "b"}, seconds=2.0)
    cal = ["--no-calibrate", "--calibration", str(tmp_path / "cal")]
    assert record_main(["--source", str(src), "--seconds", "1", *cal, str(tmp_path / "old")]) == 2
    err = capsys.readouterr().err
    assert "old.sto exists and a session is never overwritten" in err
    assert "--next-free to record as old-3" in err
    assert record_main(["--source", str(src), "--seconds", "1", *cal, "--next-free",
                        str(tmp_path / "old")]) == 0
    captured = capsys.readouterr()
    assert "recording as old-3" in captured.err and "old-3.csv" in captured.out
    assert load_session(tmp_path / "old-3").complete and (tmp_path / "exports" / "old.sto").read_text() == "x"


def test_another_boards_sample_older_than_the_sessions_first_is_not_part_of_it(tmp_path):
    """Two boards' samples cross by a few ms: the session starts at its first sample (t = 0), so an older
    one of the other board is left out and no time in the session is negative."""
    from agof_viz.recordings.live_recorder import LiveRecorder

    said: list[str] = []
    rec = LiveRecorder(said.append)
    limb = UpperLimb()
    assert rec.start(tmp_path / "x", source="test", sensors={0: "upper_arm", 1: "forearm"}, calibrations={},
                     limb=limb) == "recording to x.csv"
    q, b = np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3)
    params = lambda: (AgofParams(), {})  # noqa: E731
    names = lambda: {0: "upper_arm", 1: "forearm"}  # noqa: E731
    for sensor, t in ((0, 100.0), (1, 99.995), (1, 100.005), (0, 100.01)):
        rec.sample(MargSample(sensor, t, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81), None), q, b, False, False, params,
                   names)
    rec.stop()
    s = load_session(tmp_path / "x")
    assert [(x.sensor, x.t) for x in s.samples] == [(0, 0.0), (1, 100.005 - 100.0), (0, 100.01 - 100.0)]
    assert s.source_t0 == 100.0 and s.params[0].t == 0.0 and len(s.estimates[1].t) == 1
    assert said == ["recording saved: x.csv (3 samples)"]


def test_angle_rows_carry_their_validity_and_old_files_still_load(tmp_path):
    """Each angle's ``_valid`` column beside it: the reason codes come back as written; a cell that is not
    a code loses only its row; a v1 angles file (no flags) loads with no validity."""
    from agof_viz.validity import Reason

    w = SessionWriter(tmp_path / "v")
    names = w.angle_names
    w.write_angles(1.0, dict.fromkeys(names, 10.0), {"shoulder_plane": True}, None, None,
                   {**dict.fromkeys(names, Reason.OK), "elbow_flexion": Reason.SENSOR_LOST,
                    "shoulder_plane": Reason.GIMBAL_LOCK})
    w.write_angles(2.0, dict.fromkeys(names, 20.0), None, None, None,
                   {**dict.fromkeys(names, Reason.OK), "elbow_flexion": Reason.NOT_CONVERGED})
    w.write_angles(3.0, dict.fromkeys(names, 30.0))  # no validity given: from the gimbal flags alone
    w.close()
    header = w.paths.angles.read_text().splitlines()[3].split(",")  # after the time base's and units' lines
    assert header[:5] == ["t", names[0], f"{names[0]}_valid", names[1], f"{names[1]}_valid"]
    angles = load_session(w.paths.raw).angles
    assert list(angles.validity["elbow_flexion"]) == ["sensor_lost", "not_converged", "ok"]
    assert list(angles.validity["shoulder_plane"]) == ["gimbal_lock", "ok", "ok"]
    assert np.isnan(angles.angles["shoulder_plane"][0]) and angles.angles["elbow_flexion"][0] == 10.0
    text = w.paths.angles.read_text()
    w.paths.angles.write_text(text.replace("not_converged", "maybe"))
    s = load_session(w.paths.raw)
    assert list(s.angles.t) == [0.0, 2.0] and s.skipped[w.paths.angles.name] == 1  # from the first row
    v1 = [ln for ln in text.splitlines() if not ln.startswith("#")]
    keep = [i for i, c in enumerate(v1[0].split(",")) if not c.endswith("_valid")]
    w.paths.angles.write_text("# agof-viz joint angles v1\n" + "\n".join(
        ",".join(ln.split(",")[i] for i in keep) for ln in v1) + "\n")
    old = load_session(w.paths.raw).angles
    assert old.validity == {} and list(old.t) == [0.0, 1.0, 2.0] and old.angles["elbow_flexion"][1] == 20.0


def test_each_angle_row_is_posed_with_the_limb_calibration_it_was_handed(tmp_path):
    """A recalibration in the middle of a batch: the rows before it keep the old calibration's angles, the
    rows after it get the new one's (the calibration is a value handed with each row, not a shared arm)."""
    from agof_viz.limb import LimbCalibration
    from agof_viz.recordings.live_recorder import LiveRecorder

    rec = LiveRecorder(lambda _: None)
    rec.start(tmp_path / "c", source="test", sensors={0: "upper_arm", 1: "forearm"}, calibrations={},
              limb=UpperLimb())
    ident = np.array([1.0, 0.0, 0.0, 0.0])
    rec.sample(MargSample(0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81), None), ident, np.zeros(3), False, False,
               lambda: (AgofParams(), {}), lambda: {0: "upper_arm", 1: "forearm"})
    arm = UpperLimb()
    arm.calibrate_static(ident, ident, facing=0.0)
    first = LimbCalibration.of(arm, 0.0)
    raised = np.array([math.cos(0.35), math.sin(0.35), 0.0, 0.0])  # the upper arm 40° about east
    arm.calibrate_static(raised, ident, facing=0.0)  # changing the arm leaves ``first`` as it was
    second = LimbCalibration.of(arm, 0.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        first.calibrated_at = 1.0  # type: ignore[misc]
    for k in range(4):
        rec.arm(0.01 * (k + 1), ident, ident, first if k < 2 else second)
    rec.stop()
    elevation = load_session(tmp_path / "c").angles.angles["shoulder_elevation"]
    expected = [c.pose(ident, ident).angles["shoulder_elevation"][0] for c in (first, second)]
    assert abs(expected[0]) < 1e-6 and abs(expected[1]) > 30.0
    assert np.allclose(elevation, [expected[0]] * 2 + [expected[1]] * 2)
