"""The benchmark plots: ``accuracy --plot`` and ``diagnose --plot`` write real PNGs; the per-sample metric
behind them is BROAD's (figures are measured, never asserted: AGOF's numbers change with its tuning)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import broad_dir

from agof_viz import quaternion as qt
from agof_viz.bench import plots
from agof_viz.bench.broad import broad_errors, broad_sample_errors
from agof_viz.bench.diagnose import parse_params
from agof_viz.filters.agof import AgofParams

BROAD = broad_dir()  # $AGOF_BROAD, else ../shared/data/broad
needs_broad = pytest.mark.broad  # skipped with the reason where the trials are absent (conftest)
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _bench(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "agof_viz.bench", *args], capture_output=True, text=True,
                          check=True, timeout=120)


def _assert_png(path: Path, min_width: int, min_height: int) -> None:
    import matplotlib.image

    assert path.read_bytes()[:8] == PNG_SIGNATURE
    assert path.stat().st_size > 20_000  # drawn, not an empty canvas
    height, width = matplotlib.image.imread(path).shape[:2]
    assert width >= min_width and height >= min_height
    assert width <= 4000 and height <= 4000


def test_per_sample_errors_split_heading_and_inclination():
    rng = np.random.default_rng(1)
    ref = qt.normalize(rng.normal(size=(200, 4)))
    heading = qt.multiply(qt.from_rotvec([0.0, 0.0, math.radians(10.0)]), ref)  # earth-frame yaw offset
    e = broad_sample_errors(heading, ref)
    np.testing.assert_allclose(e["total"], 10.0, atol=1e-6)
    np.testing.assert_allclose(e["heading"], 10.0, atol=1e-6)
    np.testing.assert_allclose(e["inclination"], 0.0, atol=1e-5)
    tilt = qt.multiply(qt.from_rotvec([0.0, math.radians(4.0), 0.0]), ref)
    e = broad_sample_errors(tilt, ref)
    np.testing.assert_allclose(e["inclination"], 4.0, atol=1e-6)
    np.testing.assert_allclose(e["heading"], 0.0, atol=1e-5)
    # a missing reference is NaN there only, and the RMSE is the RMS of the per-sample errors it scores
    ref[:20] = np.nan
    e = broad_sample_errors(heading, ref)
    assert np.isnan(e["total"][:20]).all() and np.isfinite(e["total"][20:]).all()
    moving = np.zeros(200, bool)
    moving[50:] = True
    assert broad_errors(heading, ref, moving)["heading"] == pytest.approx(10.0)
    assert math.isnan(broad_errors(heading, ref, np.zeros(200, bool))["total"])  # nothing scored


def test_params_overrides_parse_as_the_fields_types():
    p = parse_params(["beta=0.05", "eps_acc=0.5", "bias_freeze=false", "eps_dip=none", "init=tilt"])
    assert (p.beta, p.eps_acc, p.bias_freeze, p.eps_dip, p.init) == (0.05, 0.5, False, None, "tilt")
    assert parse_params([]) == AgofParams.recommended()
    assert parse_params(["beta=0.1"], paper=True) == AgofParams.paper(beta=0.1)
    with pytest.raises(ValueError, match="KEY one of"):
        parse_params(["no_such_field=1"])
    with pytest.raises(ValueError):
        parse_params(["init=sideways"])  # AgofParams validates its options


def test_missing_matplotlib_names_the_plot_extra(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "matplotlib"
                        else real(name, *a))
    assert "plot" in (plots.plot_unavailable() or "")


@needs_broad
def test_accuracy_plot_is_a_png_of_the_worst_trial(tmp_path):
    out, data = tmp_path / "acc.png", tmp_path / "acc.json"
    proc = _bench("accuracy", "--broad", str(BROAD), "--trials", "02_undisturbed,08_undisturbed",
                  "--filters", "agof,vqf", "--max-seconds", "45", "--json", str(data), "--plot", str(out),
                  "--sections", "broad")
    _assert_png(out, 800, 600)
    results = json.loads(data.read_text())
    if "vqf" in results:  # the default trial is where agof is worst relative to vqf
        ratio = {tr: e["total"] / results["vqf"][tr]["total"] for tr, e in results["agof"].items()}
        assert f"error over time: {max(ratio, key=ratio.__getitem__)}" in proc.stdout
    _bench("accuracy", "--broad", str(BROAD), "--trials", "08_undisturbed", "--filters", "agof",
           "--max-seconds", "35", "--plot", str(out), "--plot-trial", "08", "--sections", "broad")
    _assert_png(out, 800, 600)


@needs_broad
def test_diagnose_prints_and_plots_one_trial(tmp_path):
    out = tmp_path / "diag.png"
    proc = _bench("diagnose", "--broad", str(BROAD), "--trial", "08_undisturbed", "--max-seconds", "45",
                  "--params", "beta=0.05", "--plot", str(out))
    _assert_png(out, 1000, 1000)
    for text in ("RMSE", "acc rejected", "mag rejected", "Max ‖bias‖", "Error at the end", "beta=0.05"):
        assert text in proc.stdout
