"""The viewer in a real headless Chromium (Debian's, driven by Playwright): what a user sees and does."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from helpers import wait_until

from agof_viz.bench.live import free_port
from agof_viz.pipeline import Pipeline
from agof_viz.sources.virtual_board import BoardEncoder, PtyPort
from agof_viz.viewer import browser
from agof_viz.viewer.app import PortInUseError, ViewerApp

pytestmark = pytest.mark.skipif(not browser.available(),
                                reason="needs Debian's chromium at /usr/bin/chromium and playwright")
ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("viewer")
    pipeline = Pipeline("sim://arm", recordings=tmp / "recordings", calibrations=tmp / "calibration").start()
    app = ViewerApp(pipeline, port=free_port(), recordings=tmp / "recordings",
                    calibrations=tmp / "calibration")
    with browser.page(app.url) as pg:
        pg.wait_for_function("() => window.__viserMutable && "
                             "window.__viserMutable.nodeRefFromName['/arm/forearm']", timeout=120_000)
        yield app, pipeline, pg, tmp
    app.close()
    pipeline.close()


def node_state(pg, name: str) -> list[float]:
    return pg.evaluate("""(name) => {
        const n = window.__viserMutable.nodeRefFromName[name];
        n.updateMatrixWorld(true);
        return [...n.matrixWorld.elements];
    }""", name)


def canvas_png(pg, path: Path) -> np.ndarray:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    pg.locator("canvas").first.screenshot(path=str(path), timeout=60_000)
    return np.asarray(Image.open(path).convert("RGB"), dtype=np.int16)


def test_page_renders_the_arm_and_it_moves(viewer):
    _, pipeline, pg, _ = viewer
    assert wait_until(lambda: pipeline.snapshot().calibrated, 20.0)
    first = canvas_png(pg, ARTIFACTS / "viewer_1.png")
    m1 = node_state(pg, "/arm/forearm")
    # a rendered scene, not a blank canvas: many distinct colours and a real spread of brightness
    assert first.std() > 10 and len(np.unique(first.reshape(-1, 3), axis=0)) > 100
    # the scripted arm is in motion from 4 s on, with short pauses: the forearm node moves in the page
    assert wait_until(lambda: np.max(np.abs(np.subtract(m1, node_state(pg, "/arm/forearm")))) > 0.05, 15.0)
    second = canvas_png(pg, ARTIFACTS / "viewer_2.png")
    changed = np.mean(np.any(np.abs(first - second) > 30, axis=2))
    assert changed > 0.001  # and that shows in the pixels


def labelled(pg, label: str):
    """The row of the control whose label reads ``label`` (viser puts label and control in one row; its
    ``for`` attribute does not always point at the input, so tests find the row instead)."""
    key = f"row-{abs(hash(label))}"
    found = pg.evaluate("""([text, key]) => {
        const l = [...document.querySelectorAll('label')].find(e => e.innerText.trim() === text);
        if (!l) return false;
        let row = l;
        while (row && !row.querySelector('input, [role=slider], button')) row = row.parentElement;
        row.setAttribute('data-agof-row', key);
        return true; }""", [label, key])
    assert found, f"no control labelled {label!r} in the page"
    return pg.locator(f"[data-agof-row='{key}']")


def slider(pg, label: str):
    return labelled(pg, label).locator("[role='slider']").first


def text_input(pg, label: str):
    return labelled(pg, label).locator("input:not([type='hidden'])").first


def test_moving_the_beta_slider_in_the_page_changes_the_running_filter(viewer):
    _, pipeline, pg, _ = viewer
    before = pipeline.params(0).beta
    thumb = slider(pg, "β (rad/s)")
    assert float(thumb.get_attribute("aria-valuenow")) == pytest.approx(before)
    thumb.focus()
    for _ in range(5):
        thumb.press("ArrowRight")
    assert wait_until(lambda: pipeline.params(0).beta > before + 1e-6, 10.0)
    after = pipeline.params(0).beta
    assert pipeline.params(1).beta == after  # linked by default
    assert float(thumb.get_attribute("aria-valuenow")) == pytest.approx(after, rel=1e-6)


def test_bad_recording_name_is_refused_and_writes_nothing(viewer):
    _, pipeline, pg, tmp = viewer
    name = text_input(pg, "Recording name")
    name.fill("../evil")
    name.press("Enter")
    pg.get_by_role("button", name="Start recording").click()
    assert wait_until(lambda: "not allowed" in pg.inner_text("body"), 10.0)
    assert pipeline.snapshot().recording is None
    assert not list(tmp.rglob("evil*")) and not list(tmp.parent.glob("evil*"))


def test_text_in_a_number_field_changes_nothing(viewer):
    _, pipeline, pg, _ = viewer
    url, params = pipeline.snapshot().stats.url, pipeline.params()
    facing = text_input(pg, "Facing (° compass)")
    before = facing.input_value()
    facing.press_sequentially("north")
    facing.press("Enter")
    time.sleep(0.5)
    assert "north" not in facing.input_value()  # a number field keeps numbers only
    assert facing.input_value() == before
    assert pipeline.snapshot().stats.url == url and pipeline.params() == params


def test_serial_disconnect_shows_in_the_status_panel(viewer):
    _, pipeline, pg, _ = viewer
    port = PtyPort()
    enc = BoardEncoder("marg")
    try:
        pipeline.connect(port.path, format="marg")
        assert wait_until(lambda: port.path in pg.inner_text("body"), 20.0)
        from agof_viz.sources.base import MargSample

        for i in range(100):
            port.write(enc.encode(MargSample(0, i / 100, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81), None)))
            time.sleep(0.005)
        assert wait_until(lambda: "state connected" in pg.inner_text("body"), 20.0)
    finally:
        port.close()  # unplugged
    assert wait_until(lambda: "disconnected" in pg.inner_text("body"), 20.0)
    pipeline.connect("sim://arm")
    assert wait_until(lambda: "sim://arm" in pg.inner_text("body"), 20.0)


def test_taken_http_port_fails_clearly(viewer):
    app, pipeline, _, _ = viewer
    with pytest.raises(PortInUseError, match="already in use"):
        ViewerApp(pipeline, port=app.port)


def test_a_recording_on_the_timeline_scrubs_and_plays_in_the_page(viewer):
    """Last in this file: it leaves the shared viewer on a replayed recording."""
    from agof_viz.sources.files import CsvRecordingWriter
    from agof_viz.sources.simulator import SimConfig, Simulator

    _, pipeline, pg, tmp = viewer
    path = tmp / "recordings" / "replayed.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    with CsvRecordingWriter(path) as w:
        for s in Simulator(SimConfig(rate=50.0, seed=5)).generate(30.0).samples():
            w.write(s)
    pipeline.connect(str(path))
    assert wait_until(lambda: pipeline.snapshot().timeline is not None, 20.0)
    assert wait_until(lambda: "replayed.csv" in pg.inner_text("body"), 20.0)
    m0 = node_state(pg, "/arm/forearm")
    thumb = slider(pg, "Time (s)")
    thumb.focus()
    thumb.press("End")  # scrub to the end of the recording
    assert wait_until(lambda: pipeline.snapshot().timeline.t > 29.0, 10.0)
    assert wait_until(lambda: np.max(np.abs(np.subtract(m0, node_state(pg, "/arm/forearm")))) > 0.05, 10.0)
    thumb.press("Home")
    assert wait_until(lambda: pipeline.snapshot().timeline.t < 1.0, 10.0)
    pg.get_by_role("button", name="Play").click()
    assert wait_until(lambda: pipeline.snapshot().timeline.t > 2.0, 10.0)
    assert "RMSE against the recording" in pg.inner_text("body")
