"""The viewer in a real headless Chromium (Debian's, driven by Playwright): what a user sees and does.

Written for a loaded machine: nothing waits a fixed time. Every step waits for a condition, either in the
page (Playwright's ``expect`` and ``wait_for_function``, which poll inside the browser) or on the Python
side (``wait_until`` on the pipeline's public state), with generous explicit timeouts: a condition that
holds returns at once, so a long timeout costs nothing when the machine is idle. The assertions are on
what a user sees: labelled controls, texts, and the canvas's pixels.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from helpers import broad_dir, wait_until

from agof_viz.bench.live import free_port
from agof_viz.pipeline import Pipeline
from agof_viz.sources.virtual_board import BoardEncoder, PtyPort
from agof_viz.viewer import browser
from agof_viz.viewer.app import PortInUseError, ViewerApp

pytestmark = [
    pytest.mark.skipif(not browser.available(),
                       reason="needs Debian's chromium at /usr/bin/chromium and playwright"),
    pytest.mark.browser,
    pytest.mark.slow,
]
ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"
PAGE = 60_000  # ms: the page's own waits (a software-rendered page on two busy cores is slow)
PY = 60.0  # s: waits on the Python side


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("viewer")
    pipeline = Pipeline("sim://arm", recordings=tmp / "recordings", calibrations=tmp / "calibration").start()
    app = ViewerApp(pipeline, port=free_port())
    # a small page: software WebGL on two busy cores renders it at a few frames a second as it is
    with browser.page(app.url, width=800, height=500) as pg:
        pg.wait_for_function("() => window.__viserMutable && "
                             "window.__viserMutable.nodeRefFromName['/arm/forearm']", timeout=120_000)
        yield app, pipeline, pg, tmp
    app.close()
    pipeline.close()


def shows(pg, text: str | re.Pattern[str], timeout: int = PAGE) -> None:
    """Wait until the page's text contains ``text`` (polled in the browser)."""
    from playwright.sync_api import expect

    expect(pg.locator("body")).to_contain_text(text, timeout=timeout)


SCENE_JS = """() => {
    // the control panel: the widest ancestor of a control label that is still narrower than the page
    let panel = document.querySelector('label');
    for (let e = panel; e; e = e.parentElement)
        if (e.getBoundingClientRect().width < 0.6 * innerWidth) panel = e;
    const left = panel ? Math.floor(panel.getBoundingClientRect().left) : 0;
    return {x: 0, y: 0, width: left > 100 ? left : innerWidth, height: innerHeight};
}"""


def canvas_png(pg, path: Path) -> np.ndarray:
    """A picture of the 3D scene where the panel does not cover it (the panel's text changes all the time)."""
    from PIL import Image

    notice = pg.get_by_role("alert").filter(has_text="Software WebGL rendering detected")
    if notice.count():  # viser's notice over the scene (no GPU here): closed, as a user would
        notice.get_by_role("button").first.click(timeout=PAGE)
        notice.wait_for(state="detached", timeout=PAGE)
    path.parent.mkdir(parents=True, exist_ok=True)
    pg.screenshot(path=str(path), clip=pg.evaluate(SCENE_JS), timeout=PAGE)
    return np.asarray(Image.open(path).convert("RGB"), dtype=np.int16)


def changed_share(a: np.ndarray, b: np.ndarray) -> float:
    """Share of pixels that changed clearly between two pictures of the canvas."""
    return float(np.mean(np.any(np.abs(a - b) > 30, axis=2)))


def canvas_changes(pg, before: np.ndarray, path: Path, timeout: float = PY,
                   between: Callable[[], None] | None = None) -> np.ndarray:
    """Screenshots of the canvas until one differs from ``before`` (≥ 0.1 % of the pixels); that one."""
    end = time.monotonic() + timeout
    while True:
        if between is not None:
            between()
        now = canvas_png(pg, path)
        if changed_share(before, now) > 0.001 or time.monotonic() > end:
            return now


def labelled(pg, label: str):
    """The row of the control whose label reads ``label`` (viser puts label and control in one row; its
    ``for`` attribute does not always point at the input, so tests find the row instead)."""
    key = f"row-{abs(hash(label))}"
    pg.wait_for_function("""(text) => [...document.querySelectorAll('label')]
                                         .some(e => e.innerText.trim() === text)""", arg=label, timeout=PAGE)
    found = pg.evaluate("""([text, key]) => {
        const l = [...document.querySelectorAll('label')].find(e => e.innerText.trim() === text);
        if (!l) return false;
        let row = l;
        while (row && !row.querySelector('input, [role=slider], button')) row = row.parentElement;
        row.setAttribute('data-agof-row', key);
        return true; }""", [label, key])
    assert found, f"no control labelled {label!r} in the page"
    return pg.locator(f"[data-agof-row='{key}']")


def tab(pg, name: str) -> None:
    """Open the panel's tab ``name`` (Live, Tune, Calibrate, Record / Replay, Plots), as a user clicks it."""
    pg.get_by_role("tab", name=name).click(timeout=PAGE)


def slider(pg, label: str):
    return labelled(pg, label).locator("[role='slider']").first


def text_input(pg, label: str):
    return labelled(pg, label).locator("input:not([type='hidden'])").first


def shown_value(thumb) -> float:
    return float(thumb.get_attribute("aria-valuenow", timeout=PAGE))


def test_page_renders_the_arm_and_it_moves(viewer):
    _, pipeline, pg, _ = viewer
    assert wait_until(lambda: pipeline.snapshot().calibrated, PY)  # the simulator calibrates itself
    first = canvas_png(pg, ARTIFACTS / "viewer_1.png")
    # a rendered scene, not a blank canvas: many distinct colours and a real spread of brightness
    assert first.std() > 10 and len(np.unique(first.reshape(-1, 3), axis=0)) > 100
    # the scripted arm is in motion from 4 s on, with short pauses: the picture changes
    second = canvas_changes(pg, first, ARTIFACTS / "viewer_2.png")
    assert changed_share(first, second) > 0.001


def test_moving_the_beta_slider_in_the_page_changes_the_running_filter(viewer):
    _, pipeline, pg, _ = viewer
    tab(pg, "Tune")
    thumb = slider(pg, "β (rad/s)")
    before = pipeline.params(0).beta
    assert wait_until(lambda: shown_value(thumb) == pytest.approx(pipeline.params(0).beta), PY)
    thumb.focus()
    thumb.press("ArrowRight")  # one step up
    thumb.press("ArrowRight")

    def settled() -> bool:  # the running filter has the page's new value, and the page shows it
        beta = pipeline.params(0).beta
        return beta > before + 1e-6 and shown_value(thumb) == pytest.approx(beta, rel=1e-6)

    assert wait_until(settled, PY), (before, pipeline.params(0).beta, shown_value(thumb))
    assert pipeline.params(1).beta == pipeline.params(0).beta  # linked by default


def test_bad_recording_name_is_refused_and_writes_nothing(viewer):
    _, pipeline, pg, tmp = viewer
    tab(pg, "Record / Replay")
    name = text_input(pg, "Recording name")
    name.fill("../evil")
    name.press("Enter")
    pg.get_by_role("button", name="Start recording").click(timeout=PAGE)
    shows(pg, "not allowed")
    assert pipeline.snapshot().recording is None
    assert not list(tmp.rglob("evil*")) and not list(tmp.parent.glob("evil*"))


def test_two_recordings_in_a_row_keep_both_sessions_and_the_name_moves_on(viewer):
    """Issue 20: the name field kept the app's start time, so a second Start/Stop rewrote the first session
    without a word. Now the page's name moves on after each stop, and a name typed that is taken is
    recorded as the next free one, said in the page; the first session stays as it was."""
    from playwright.sync_api import expect

    _, pipeline, pg, tmp = viewer
    folder = tmp / "recordings"
    tab(pg, "Record / Replay")
    name = text_input(pg, "Recording name")
    first = "study A"  # a name a user types (the shared page's field may hold another test's)
    name.fill(first)
    name.press("Enter")

    def record(said: str = "") -> str:
        pg.get_by_role("button", name="Start recording").click(timeout=PAGE)
        assert wait_until(lambda: pipeline.snapshot(history=False).recording is not None, PY)
        recorded = pipeline.snapshot(history=False).recording
        shows(pg, said or f"recording to {recorded}")  # the page's answer to Start
        assert wait_until(lambda: pipeline.recording_info().samples.get(1, 0) > 20, PY)  # type: ignore[union-attr]
        pg.get_by_role("button", name="Stop recording").click(timeout=PAGE)
        shows(pg, f"Saved {recorded}")
        return recorded  # type: ignore[return-value]

    assert record() == f"{first}.csv"
    expect(name).not_to_have_value(first, timeout=PAGE)  # moved on after the stop
    kept = {f.name: f.read_bytes() for f in folder.glob(f"{first}.*")}
    assert len(kept) == 5
    name.fill(first)  # typed again: the first session's name
    name.press("Enter")
    assert record(f"{first}.csv exists: a recording never overwrites another") == f"{first}-2.csv"
    assert {f.name: f.read_bytes() for f in folder.glob(f"{first}.*")} == kept  # untouched
    assert len(list(folder.glob(f"{first}-2.*"))) == 5
    expect(name).not_to_have_value(re.compile(f"^{re.escape(first)}(-2)?$"), timeout=PAGE)


def test_text_in_a_number_field_changes_nothing(viewer):
    _, pipeline, pg, _ = viewer
    url, params = pipeline.snapshot().stats.url, pipeline.params()
    tab(pg, "Calibrate")
    facing = text_input(pg, "Facing (° compass)")
    before = facing.input_value()
    facing.press_sequentially("north")
    facing.press("Enter")
    # a barrier instead of a pause: a later change from the page has arrived, so the typing has too
    tab(pg, "Tune")
    thumb = slider(pg, "β (rad/s)")
    thumb.focus()
    thumb.press("ArrowLeft")
    assert wait_until(lambda: pipeline.params().beta != params.beta, PY)
    assert "north" not in facing.input_value()  # a number field keeps numbers only
    assert facing.input_value() == before
    assert pipeline.snapshot().stats.url == url
    assert pipeline.params().replace(beta=params.beta) == params  # nothing but the barrier's β changed


class Board(threading.Thread):
    """A board on a pseudo-terminal sending still samples at about 100 Hz until stopped."""

    def __init__(self, port: PtyPort) -> None:
        super().__init__(daemon=True)
        self.port, self.enc, self.halt = port, BoardEncoder("marg"), threading.Event()

    def run(self) -> None:
        from agof_viz.sources.base import MargSample

        i = 0
        while not self.halt.wait(0.01):  # the board's own rate, not a wait for anything
            self.port.write(self.enc.encode(MargSample(0, i / 100, (0.0, 0.0, 0.0), (0.0, 0.0, 9.81), None)))
            i += 1


def test_serial_disconnect_shows_in_the_status_panel(viewer):
    _, pipeline, pg, _ = viewer
    port = PtyPort()
    board = Board(port)
    try:
        tab(pg, "Live")
        pipeline.connect(port.path, format="marg")
        shows(pg, port.path)
        board.start()
        shows(pg, "state connected")
        shows(pg, re.compile(r"sensor 0\).*received [1-9]"))  # the board's samples are counted
    finally:
        board.halt.set()
        if board.is_alive():
            board.join(5.0)
        port.close()  # unplugged
    shows(pg, "disconnected")
    pipeline.connect("sim://arm")
    shows(pg, "sim://arm")


COLUMN_JS = """() => {
    // the tallest scrolling column of the panel: the height of everything a user would scroll through
    let tallest = 0;
    for (const e of document.querySelectorAll('*')) {
        const st = getComputedStyle(e);
        if ((st.overflowY === 'auto' || st.overflowY === 'scroll') && e.scrollHeight > e.clientHeight)
            tallest = Math.max(tallest, e.scrollHeight);
    }
    return Math.max(tallest, document.documentElement.scrollHeight);
}"""


def test_every_tab_fits_in_one_short_column_and_the_tune_tab_plots_the_tests(viewer):
    """Issue: the panel was one ≈ 4 000 px column; the tests' quantities were never plotted."""
    _, pipeline, pg, _ = viewer
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    heights = {}
    for name in ("Live", "Tune", "Calibrate", "Record / Replay", "Plots"):
        tab(pg, name)
        pg.wait_for_timeout(300)  # one layout pass after the click (not a wait for data)
        heights[name] = pg.evaluate(COLUMN_JS)
    assert max(heights.values()) <= 2200, heights
    tab(pg, "Tune")
    shows(pg, "Accelerometer test (m/s²): | ‖a‖ − g | against ε_acc")  # the unit first: never cut off
    shows(pg, "Magnetometer test (µT): | ‖m‖ − ‖m₀‖ | against ε_mag")
    shows(pg, "Dip test (°): dip against reference ± threshold")
    history = pipeline.history()
    assert np.isfinite(history["acc_error_0"]).any() and np.isfinite(history["eps_acc_0"]).all()
    assert not errors, errors


def test_taken_http_port_fails_clearly(viewer):
    app, pipeline, _, _ = viewer
    with pytest.raises(PortInUseError, match="already in use"):
        ViewerApp(pipeline, port=app.port)


LABELS_JS = """() => [...document.querySelectorAll('label')].filter(l => l.getBoundingClientRect().height > 0)
    .map(l => [l.innerText.trim(), l.getBoundingClientRect().height,
               parseFloat(getComputedStyle(l.parentElement).lineHeight)])"""


def test_the_tune_tabs_labels_with_units_stay_on_one_line_at_1600_by_1000(viewer):
    """Issue: 'Heading gain (1/ s)' wrapped in viser's narrow label column."""
    _, _, pg, _ = viewer
    pg.set_viewport_size({"width": 1600, "height": 1000})
    try:
        tab(pg, "Tune")
        labelled(pg, "Heading gain (1/s)")
        pg.get_by_text("Mechanisms", exact=True).click(timeout=PAGE)  # the switches' folder, closed at first
        labelled(pg, "Proportional correction")
        heights = {text: (h, line) for text, h, line in pg.evaluate(LABELS_JS)}
        for name in ("Heading gain (1/s)", "Tilt gain (1/s)", "Dip threshold (°)", "Proportional correction"):
            h, line = heights[name]
            assert h < 1.5 * line, (name, h, line)  # one line, not two
    finally:
        pg.set_viewport_size({"width": 800, "height": 500})


def test_the_npose_overlay_counts_down_in_the_page(viewer, monkeypatch):
    """The countdown, then the result for OVERLAY_AFTER (4 s), in a modal over the scene."""
    from playwright.sync_api import expect

    from agof_viz.viewer.panels import calibration

    # The countdown runs on the wall clock: a longer one than 3 s, so that a busy machine's slow page
    # still sees it before the result replaces it.
    monkeypatch.setattr(calibration, "NPOSE_COUNTDOWN", 12.0)
    _, _, pg, _ = viewer
    tab(pg, "Calibrate")
    pg.get_by_role("button", name="N-pose calibration").click(timeout=PAGE)
    overlay = pg.get_by_role("dialog")
    expect(overlay).to_contain_text(re.compile(r"N-pose in \d"), timeout=PAGE)  # the countdown, large
    expect(overlay.locator("h1")).to_contain_text("N-pose in", timeout=PAGE)
    expect(overlay).to_contain_text(re.compile("done|failed"), timeout=PAGE)  # then the result
    expect(overlay).to_have_count(0, timeout=PAGE)  # and it goes, leaving the panel usable


def test_the_replay_list_in_the_page_offers_recordings_only(viewer):
    from playwright.sync_api import expect

    app, _, pg, tmp = viewer
    folder = tmp / "recordings"
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("listed.csv", "listed.estimates.csv", "listed.angles.csv", "notes.txt"):
        (folder / name).write_text("t\n")
    tab(pg, "Live")
    labelled(pg, "Source kind").locator("input").first.click(timeout=PAGE)
    pg.get_by_role("option", name="replay").click(timeout=PAGE)
    try:
        labelled(pg, "Recordings").locator("input").first.click(timeout=PAGE)
        options = pg.get_by_role("option")
        expect(options.first).to_be_visible(timeout=PAGE)
        offered = options.all_inner_texts()  # (the module's page is shared: earlier tests' recordings too)
        assert "listed.csv" in offered and not {"listed.estimates.csv", "listed.angles.csv", "notes.txt"} \
            & set(offered), offered  # not the session's own files, not notes
        pg.keyboard.press("Escape")
    finally:  # back as it was, from the server's side (a page action costs seconds here)
        app.panel.source.source_kind.value = "simulator"


def test_a_recording_uploaded_in_the_page_is_saved_in_the_recordings_folder(viewer):
    """Replay by choosing, from another computer: the upload button's file lands in the recordings folder
    (and nowhere else) and is offered, ready to Connect."""
    app, _, pg, tmp = viewer
    made = tmp / "from-laptop.csv"
    made.write_text("# agof-viz recording v1\nsensor,t,gx,gy,gz,ax,ay,az,mx,my,mz,qw,qx,qy,qz\n"
                    "0,0.0,0,0,0,0,0,9.81,20,0,-40,,,,\n")
    tab(pg, "Live")
    labelled(pg, "Source kind").locator("input").first.click(timeout=PAGE)
    pg.get_by_role("option", name="replay").click(timeout=PAGE)
    try:
        pg.locator("input[type='file']").first.set_input_files(str(made), timeout=PAGE)
        saved = tmp / "recordings" / "from-laptop.csv"
        assert wait_until(lambda: saved.is_file(), PY)
        assert saved.read_bytes() == made.read_bytes()
        assert wait_until(lambda: app.panel.source.replay_file.value == "from-laptop.csv", PY)
    finally:  # back as it was, from the server's side
        app.panel.source.source_kind.value = "simulator"


def test_a_magnet_set_in_the_disturbances_folder_reaches_the_simulator(viewer):
    app, pipeline, pg, _ = viewer
    tab(pg, "Live")
    assert wait_until(lambda: pipeline.disturbances() is not None, PY)  # the simulator runs
    if not labelled(pg, "Magnet near the forearm (µT)").is_visible():
        pg.get_by_text("Simulator disturbances", exact=True).click(timeout=PAGE)  # a closed folder
    thumb = slider(pg, "Magnet near the forearm (µT)")
    thumb.focus()
    thumb.press("ArrowRight")  # one 5 µT step
    try:
        assert wait_until(lambda: pipeline.disturbances().magnet == 5.0, PY), pipeline.disturbances()
    finally:
        app.panel.disturbances.magnet.value = 0.0  # back to no magnet, from the server's side
        assert wait_until(lambda: pipeline.disturbances().magnet == 0.0, PY)


def test_the_legend_names_each_ghost_and_goes_with_its_toggle(viewer):
    app, pipeline, pg, _ = viewer
    truth, compare = "magenta wire = truth (reference)", "teal wire = paper mode (A/B)"
    assert wait_until(lambda: truth in app.scene.legends, PY)  # the simulator has truth
    pipeline.set_compare("paper")
    try:
        assert wait_until(lambda: compare in app.scene.legends, PY)
        tab(pg, "Live")  # each toggle unticked in the page, ticked again from the server's side
        labelled(pg, "Show truth (magenta wire)").locator("input[type='checkbox']").first.click(timeout=PAGE)
        assert wait_until(lambda: truth not in app.scene.legends and compare in app.scene.legends, PY)
        app.show_truth.value = True
        assert wait_until(lambda: truth in app.scene.legends, PY)
        labelled(pg, "Show A/B comparison (teal wire)").locator("input[type='checkbox']").first.click(
            timeout=PAGE)
        assert wait_until(lambda: compare not in app.scene.legends and truth in app.scene.legends, PY)
        app.show_compare.value = True
        assert wait_until(lambda: compare in app.scene.legends, PY)
    finally:
        pipeline.set_compare(None)
    assert wait_until(lambda: compare not in app.scene.legends, PY)


def test_a_recording_on_the_timeline_scrubs_and_plays_in_the_page(viewer):
    """Last in this file: it leaves the shared viewer on a replayed recording."""
    from agof_viz.recordings.raw import CsvRecordingWriter
    from agof_viz.sources.simulator import SimConfig, Simulator

    _, pipeline, pg, tmp = viewer
    path = tmp / "recordings" / "replayed.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    with CsvRecordingWriter(path) as w:
        for s in Simulator(SimConfig(rate=50.0, seed=5)).generate(30.0).samples():
            w.write(s)
    pipeline.connect(str(path))
    tab(pg, "Record / Replay")
    shows(pg, "replayed.csv")
    assert wait_until(lambda: pipeline.snapshot().timeline is not None, PY)
    thumb = slider(pg, "Time (s)")
    assert wait_until(lambda: float(thumb.get_attribute("aria-valuemax")) > 29.0, PY)  # the recording's span
    start = canvas_png(pg, ARTIFACTS / "viewer_timeline_0.png")  # paused at 0 s: the arm hangs
    thumb.focus()
    thumb.press("End")  # scrub to the end of the recording (elbow bent, forearm pronated)
    assert wait_until(lambda: pipeline.snapshot().timeline.t > 29.0, PY)
    assert wait_until(lambda: shown_value(thumb) > 29.0, PY)
    end = canvas_changes(pg, start, ARTIFACTS / "viewer_timeline_1.png")
    assert changed_share(start, end) > 0.001  # the arm moved to where the recording is at its end
    thumb.press("Home")
    assert wait_until(lambda: pipeline.snapshot().timeline.t < 1.0, PY)
    pg.get_by_role("button", name="Play").click(timeout=PAGE)
    assert wait_until(lambda: pipeline.snapshot().timeline.t > 2.0, PY)
    from playwright.sync_api import expect

    expect(pg.get_by_role("button", name="Pause")).to_be_visible(timeout=PAGE)  # what the button does now
    shows(pg, "RMSE against the recording")


def test_a_magnet_near_the_forearm_lights_its_band_and_the_dip_test_keeps_the_error_down(viewer):
    """Last in this file too: on a simulated session with a magnet near the forearm, the Tune tab's
    magnetometer band lights while the magnet is near, and unticking the dip test in the page re-filters the
    whole recording with a larger forearm error (the Timeline's RMSE against truth)."""
    from agof_viz.recordings.raw import CsvRecordingWriter
    from agof_viz.sources.simulator import SimConfig, Simulator

    app, pipeline, pg, tmp = viewer
    path = tmp / "recordings" / "magnet.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    with CsvRecordingWriter(path) as w:
        for s in Simulator(SimConfig(rate=50.0, seed=0, magnet=60.0)).generate(40.0).samples():
            w.write(s)
    pipeline.connect(str(path))
    assert wait_until(lambda: (tl := pipeline.snapshot().timeline) is not None and "magnet" in tl.path
                      and 1 in tl.rmse, PY)
    with_dip = pipeline.snapshot().timeline.rmse[1]
    pipeline.seek(30.0)  # the forearm has swept over the magnet in the last 10 s
    tab(pg, "Tune")
    shows(pg, "Magnetometer test")
    assert wait_until(lambda: np.nanmax(app.panel.plots.states[1].handle.data[4]) > 3.5, PY)  # band lit
    labelled(pg, "Dip test").locator("input[type='checkbox']").first.click(timeout=PAGE)
    assert wait_until(lambda: pipeline.params(1).eps_dip is None, PY)
    assert wait_until(lambda: pipeline.snapshot().timeline.rmse[1] > 1.2 * with_dip, PY), \
        (with_dip, pipeline.snapshot().timeline.rmse)
    tab(pg, "Record / Replay")
    shows(pg, "RMSE against the recording")


@pytest.mark.broad
def test_a_broad_trial_shows_its_one_sensor_and_says_why_there_are_no_joint_angles(viewer):
    """After the tests above (it leaves the viewer on a BROAD trial): one sensor, so no arm."""
    _, pipeline, pg, _ = viewer
    trial = sorted(broad_dir().glob("*.mat"))[0]
    pipeline.connect(str(trial))
    assert wait_until(lambda: (tl := pipeline.snapshot().timeline) is not None and trial.name in tl.path, PY)
    tab(pg, "Live")
    shows(pg, "No joint angles: this source has one sensor")
    pg.wait_for_function("() => window.__viserMutable.nodeRefFromName['/solo'].visible", timeout=PAGE)
    assert not pg.evaluate("() => window.__viserMutable.nodeRefFromName['/arm/forearm'].visible")


def test_the_elbow_constraint_folder_shows_its_state_and_turns_it_off(viewer):
    """Live → Elbow constraint: the joint, the magnetometer switch, and what the constraint is doing; choosing
    'off' reaches the pipeline and the folder says each sensor is filtered alone."""
    from agof_viz.joints import compiled

    _, pipeline, pg, _ = viewer
    assert compiled().wait(180.0)
    pipeline.connect("sim://arm")  # an earlier test may have left a one-sensor replay on
    assert wait_until(lambda: pipeline.snapshot(history=False).joint is not None, PY)
    tab(pg, "Live")
    shows(pg, "Elbow constraint")
    labelled(pg, "Joint")
    labelled(pg, "Use magnetometers")
    shows(pg, re.compile(r"converged|tracking, not converged|searching"))  # the simulator moves the arm
    try:
        labelled(pg, "Joint").locator("input").first.click(timeout=PAGE)
        pg.get_by_role("option", name="off", exact=True).click(timeout=PAGE)
        assert wait_until(lambda: pipeline.joint is None, PY)
        shows(pg, "Off: each sensor is filtered alone")
    finally:
        pipeline.set_joint("2d")
        assert wait_until(lambda: pipeline.joint == "2d", PY)
