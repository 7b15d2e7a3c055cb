"""The tuning bench: folds partition the trials, the descent finds a known optimum, the command runs end to
end on synthetic BROAD-format files (no BROAD needed) and never reports a tuned training error above the
default's."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from helpers import broad_dir
from scipy.io import savemat

from agof_viz import quaternion as qt
from agof_viz.bench.__main__ import main
from agof_viz.bench.tune import coordinate_descent, folds_from_meta, make_folds
from agof_viz.synthetic import agof_scenario, marg_from_motion

BROAD = broad_dir()  # $AGOF_BROAD, else ../shared/data/broad


def _assert_partition(folds: dict[str, list[str]], names: list[str]) -> None:
    members = [t for group in folds.values() for t in group]
    assert sorted(members) == sorted(names)  # every trial, each exactly once
    assert all(folds.values())


@pytest.mark.broad
@pytest.mark.skipif(not (BROAD / "trials.json").is_file(), reason=f"BROAD trials.json not present in {BROAD}")
def test_folds_of_the_real_trials_json_partition_the_trials():
    meta = json.loads((BROAD / "trials.json").read_text())
    names = list(meta["trials"])
    folds = folds_from_meta(meta, names)
    _assert_partition(folds, names)
    allowed = {g["name"] for g in meta["groups"]
               if g["level"] == 2 and g["category"] in ("motion", "disturbance")}
    assert set(folds) <= allowed and len(folds) >= 2
    for fold, members in folds.items():
        assert all(fold in meta["trials"][t]["groups"] for t in members)


def test_folds_of_a_synthetic_trials_json(tmp_path):
    meta = {
        "groups": [
            {"name": "all_trials", "level": 0, "category": ""},
            {"name": "fast", "level": 2, "category": "speed"},  # not a fold: another category
            {"name": "spin", "level": 2, "category": "motion"},
            {"name": "shake", "level": 2, "category": "disturbance"},
            {"name": "slide", "level": 2, "category": "motion"},
        ],
        "trials": {
            "a": {"groups": ["all_trials", "spin", "fast"]},
            "b": {"groups": ["all_trials", "spin"]},
            "c": {"groups": ["all_trials", "slide", "shake"]},  # two fold groups: the first listed
            "d": {"groups": ["all_trials", "fast"]},  # none: a fold of its own
        },
    }
    names = ["a", "b", "c", "d", "e"]  # e is not in the file
    (tmp_path / "trials.json").write_text(json.dumps(meta))
    folds, _ = make_folds(tmp_path, names)
    _assert_partition(folds, names)
    assert folds == {"spin": ["a", "b"], "shake": ["c"], "d": ["d"], "e": ["e"]}
    alone, how = make_folds(tmp_path / "missing", names)
    assert alone == {n: [n] for n in names} and "one trial" in how


def test_coordinate_descent_reaches_a_known_optimum():
    optimum = {"a": 0.35, "b": 4.0, "c": 1.0}  # 0.35 = 1 × 0.5 × 0.7 and 4 = 1 × 2 × 2: on the grid
    calls: list[int] = []

    def objective(batch: list[dict[str, float]]) -> list[float]:
        calls.append(len(batch))
        return [sum(math.log(v[k] / optimum[k]) ** 2 for k in optimum) for v in batch]

    bounds = {"a": (0.01, 100.0), "b": (0.01, 100.0), "c": (0.01, 100.0)}
    res = coordinate_descent(objective, {"a": 1.0, "b": 1.0, "c": 1.0}, bounds, passes=5)
    assert res.values == pytest.approx(optimum) and res.score == pytest.approx(0.0, abs=1e-12)
    assert res.passes_run == 3  # two passes to get there, one that moves nothing, then it stops
    assert max(calls) > 1  # candidates are scored in batches (the pool's unit of work)
    # a bound stops the walk; a tighter budget of passes stops it early
    capped = coordinate_descent(objective, {"a": 1.0, "b": 1.0, "c": 1.0}, {**bounds, "b": (0.5, 3.0)}, 5)
    assert capped.values["b"] == 3.0
    one = coordinate_descent(objective, {"a": 1.0, "b": 1.0, "c": 1.0}, bounds, passes=1)
    assert one.values == {"a": 0.5, "b": 2.0, "c": 1.0} and one.passes_run == 1


def _write_trial(path: Path, t: np.ndarray, gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray,
                 quat: np.ndarray, movement: np.ndarray) -> None:
    rate = 1.0 / float(np.median(np.diff(t)))
    savemat(path, {"imu_gyr": gyr, "imu_acc": acc, "imu_mag": mag, "opt_quat": quat,
                   "movement": movement.astype(np.uint8)[:, None], "sampling_rate": np.array([[rate]])})


def _synthetic_broad(folder: Path) -> None:
    """Three short trials in BROAD's format: two of the spec scenario, one yaw sweep with accelerations."""
    for seed, start in ((1, (0.0, 0.0, 90.0)), (2, (20.0, -15.0, 130.0))):
        sc = agof_scenario(seed, rate=50.0, duration=100.0, start=start)
        _write_trial(folder / f"scenario_{seed}.mat", sc.t, sc.gyr, sc.acc, sc.mag, sc.quat,
                     (sc.t >= 10.0) & (sc.t < 100.0))
    t = np.arange(0.0, 60.0, 0.02)
    moving = (t >= 5.0) & (t < 55.0)
    yaw = np.where(moving, 1.2 * np.sin(0.4 * (t - 5.0)), 0.0)
    tilt = np.where(moving, 0.3 * np.sin(0.9 * (t - 5.0)), 0.0)
    quat = qt.multiply(qt.from_rotvec(np.stack([0 * t, 0 * t, yaw], 1)),
                       qt.from_rotvec(np.stack([tilt, 0 * t, 0 * t], 1)))
    lin = np.zeros((t.shape[0], 3))
    lin[moving, 0] = 2.0 * np.sin(6.0 * t[moving])
    gyr, acc, mag = marg_from_motion(t, quat, rng=np.random.default_rng(3), lin_acc=lin,
                                     gyr_bias=(0.01, -0.005, 0.0))
    _write_trial(folder / "sweep.mat", t, gyr, acc, mag, quat, moving)


def test_tune_command_end_to_end_on_synthetic_trials(tmp_path, capsys):
    _synthetic_broad(tmp_path)
    reports = []
    for jobs in (2, 1):  # the pool and the in-process path give the same numbers
        out = tmp_path / f"tune{jobs}.json"
        assert main(["tune", "--broad", str(tmp_path), "--params", "k_tilt,k_heading", "--passes", "1",
                     "--jobs", str(jobs), "--json", str(out)]) == 0
        reports.append(json.loads(out.read_text()))
    data = reports[0]
    for key in ("folds", "held_out_mean", "all"):
        assert data[key] == reports[1][key]
    names = ["scenario_1", "scenario_2", "sweep"]
    assert data["trials"] == names and "one trial" in data["fold_method"]  # no trials.json here
    assert sorted(t for f in data["folds"] for t in f["held_out"]) == names
    for fold in data["folds"]:
        assert set(fold["tuned"]) <= {"k_tilt", "k_heading"}
        assert fold["train_error"]["tuned"] <= fold["train_error"]["default"]
        assert set(fold["held_out_trials"]) == set(fold["held_out"])
    assert data["all"]["train_error"]["tuned"] <= data["all"]["train_error"]["default"]
    assert data["all"]["agof_params"].startswith("AgofParams(")
    assert set(data["held_out_mean"]) == {"default", "tuned"}
    printed = capsys.readouterr().out
    assert data["all"]["agof_params"] in printed and "µs/sample" in printed and "held out" in printed
