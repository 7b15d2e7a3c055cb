"""Issue 20's page items, in headless Chromium at 1600 × 1000 as in the screenshots they were found in.

One page on the paced simulator for the whole module (a page start costs seconds on two cores); each test
walks the tabs a user would and checks several items. Every wait is on a condition (in the page, or on the
pipeline's public state), never a fixed time.
"""

from __future__ import annotations

import math
import re
import threading

import numpy as np
import pytest
from helpers import wait_until
from test_viewer import PAGE, PY, labelled, shows

from agof_viz.bench.live import free_port
from agof_viz.filters.fields import preset_fields
from agof_viz.pipeline import Pipeline
from agof_viz.viewer import browser
from agof_viz.viewer.app import ViewerApp
from agof_viz.viewer.panels.plots import LANE_NAMES

pytestmark = [
    pytest.mark.skipif(not browser.available(),
                       reason="needs Debian's chromium at /usr/bin/chromium and playwright"),
    pytest.mark.browser,
    pytest.mark.slow,
]
WIDTH, HEIGHT = 1600, 1000
READY = "() => window.__viserMutable && window.__viserMutable.nodeRefFromName['/arm/forearm']"


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("page")
    # the simulator at twice real time: the tests wait on its loop's minute (sample-time conditions)
    pipeline = Pipeline("sim://arm?speed=2", recordings=tmp / "recordings",
                        calibrations=tmp / "calibration").start()
    app = ViewerApp(pipeline, port=free_port())
    with browser.page(app.url, width=WIDTH, height=HEIGHT) as pg:
        pg.wait_for_function(READY, timeout=120_000)
        yield app, pipeline, pg, tmp
    app.close()
    pipeline.close()


def tab(pg, name: str) -> None:
    """Click the panel's tab ``name`` where it is drawn (as a person does)."""
    box = pg.get_by_role("tab", name=name).bounding_box(timeout=PAGE)
    pg.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    pg.wait_for_function("(n) => [...document.querySelectorAll('[role=tab]')]"
                         ".some(e => e.title === n && e.getAttribute('aria-selected') === 'true')",
                         arg=name, timeout=PAGE)


def hidden(pg, text: str) -> None:
    """Wait until the page's text no longer contains ``text``."""
    from playwright.sync_api import expect

    expect(pg.locator("body")).not_to_contain_text(text, timeout=PAGE)


CHARTS_JS = """() => Object.values(window.__viserTestpoints?.uplots || {}).map(({chart}) => {
    const title = chart.root.querySelector('.u-title');
    return {
        title: title ? title.textContent : '',
        cut: title ? title.scrollWidth > title.clientWidth + 1 : false,
        y: [chart.scales.y.min, chart.scales.y.max],
        finite: chart.data.slice(1).map(s => Array.from(s).filter(Number.isFinite).length),
        values: chart.data.slice(1).map(s => Array.from(s).filter(Number.isFinite)),
        widths: chart.series.slice(1).map(s => s.width),
        legend: chart.root.querySelector('.u-legend') ? chart.root.querySelector('.u-legend').innerText : '',
        yticks: (chart.axes[1] && chart.axes[1]._values) ? Array.from(chart.axes[1]._values) : null,
    };
})"""


def chart(pg, title: str) -> dict:
    found = [c for c in pg.evaluate(CHARTS_JS) if c["title"].startswith(title)]
    assert found, f"no chart titled {title!r}"
    return found[0]


def angles_drawn(pg, fewer_than: int | None = None) -> bool:
    """The joint-angle chart has a y range and elbow flexion values (fewer than ``fewer_than``: a history
    that began since)."""
    c = chart(pg, "Joint angles")
    n = c["finite"][0] if c["finite"] else 0
    return all(math.isfinite(v) for v in c["y"]) and n > 0 and (fewer_than is None or n < fewer_than)


def test_joint_angles_plot_live_in_each_tab_and_after_a_reconnect_and_each_tab_has_its_number(page):
    """Items 10 and 14: the plot was blank while streaming (fresh start, reconnect, second tab)."""
    app, pipeline, pg, _ = page
    assert wait_until(lambda: pipeline.frame().calibrated, PY)
    tab(pg, "Plots")
    assert wait_until(lambda: angles_drawn(pg), PY), chart(pg, "Joint angles")
    shows(pg, re.compile(r"This is browser tab \d+"))
    first = re.search(r"This is browser tab (\d+)", pg.locator("body").inner_text()).group(1)
    second = pg.context.browser.new_page(viewport={"width": WIDTH, "height": HEIGHT})  # a second browser tab
    try:
        second.goto(app.url, wait_until="domcontentloaded", timeout=PAGE)
        second.wait_for_function(READY, timeout=120_000)
        tab(second, "Plots")
        assert wait_until(lambda: angles_drawn(second), PY), chart(second, "Joint angles")
        shows(second, re.compile(r"This is browser tab \d+"))
        other = re.search(r"This is browser tab (\d+)", second.locator("body").inner_text()).group(1)
        assert other != first  # each tab its own number, as the answers name them
    finally:
        second.close()
    run = pipeline.frame().run
    pipeline.connect("sim://arm?speed=2")  # a reconnect: a new run, a new history
    assert wait_until(lambda: pipeline.frame().run != run and pipeline.frame().calibrated, PY)
    assert wait_until(lambda: angles_drawn(pg, fewer_than=495), PY), chart(pg, "Joint angles")
    for title in ("Joint angles", "upper arm sensor: yaw", "forearm sensor: yaw"):  # item 19: unwrapped,
        c = chart(pg, title)                                                        # and it says so
        assert all(-180.0 <= vs[-1] <= 180.0 for vs in c["values"] if vs), title  # the newest within ±180°
    shows(pg, "Angles are drawn unwrapped")
    tab(pg, "Live")  # item 12: each sensor's state on Live, in words
    shows(pg, re.compile(r"forearm (tracking|at rest|acc rejected|mag rejected|initialising|gyro saturated)"))


def test_the_tune_tab_reads_whole_and_its_controls_say_what_they_do(page):
    """Items 17, 19, 21: number boxes, paper marks, the tab row, chart titles, legends, lanes, the ε lines,
    the dip note; Reset to recommended and the mechanisms in plain words; BVH units and upload where they
    apply."""
    app, pipeline, pg, _ = page
    tab(pg, "Tune")
    tops = pg.evaluate("() => [...document.querySelectorAll('[role=tab]')]"
                       ".map(e => Math.round(e.getBoundingClientRect().top))")
    assert len(tops) == 5 and len(set(tops)) == 1, tops  # "Plots" on the same row as the others
    heading = labelled(pg, "Heading gain (1/s)").locator("input:not([type='hidden'])").first
    assert wait_until(lambda: heading.input_value() == "0.11", PY), heading.input_value()  # not 0.11111
    gyro = labelled(pg, "Gyro range (°/s)").locator("input:not([type='hidden'])").first
    assert gyro.input_value() == "500"  # not 500.00000000000006
    overlaps = pg.evaluate("""() => {
        const bad = [];
        for (const row of document.querySelectorAll('.mantine-Slider-root')) {
            const r = [...row.querySelectorAll('.mantine-Slider-markLabel')]
                .map(e => e.getBoundingClientRect()).filter(b => b.width > 0).sort((a, b) => a.left - b.left);
            for (let i = 1; i < r.length; i++) if (r[i].left < r[i - 1].right) bad.push(row.id);
        }
        return bad; }""")
    assert not overlaps, overlaps  # no mark's label printed over another (the "paper" over a minimum)
    assert wait_until(lambda: all(len(c["values"][0]) > 10 for c in pg.evaluate(CHARTS_JS)
                                  if "test (" in c["title"]), PY)
    charts = pg.evaluate(CHARTS_JS)
    assert not [c["title"] for c in charts if c["cut"]]  # every title whole ("… (µT" was cut)
    assert not [c["title"] for c in charts if "--" in c["legend"]]  # legends without the cursor's "--"
    lanes = [c for c in charts if c["title"].endswith("states over time")]
    assert len(lanes) == 2 and all(c["yticks"] == list(LANE_NAMES) for c in lanes), lanes[0]["yticks"]
    mag = chart(pg, "Magnetometer test (µT)")
    assert mag["widths"][2] != mag["widths"][3]  # the two sensors' ε_mag lines tell apart when equal
    pipeline.change_params({"beta": 0.2, **preset_fields("paper")})
    shows(pg, "The dip test is off for upper arm and forearm")  # the empty dip chart says why
    pg.get_by_role("button", name="Reset to recommended").click(timeout=PAGE)
    assert wait_until(lambda: pipeline.params().beta == pytest.approx(0.0756)
                      and pipeline.params().eps_acc == 1.0 and pipeline.params().eps_dip is not None, PY)
    hidden(pg, "The dip test is off")
    pg.get_by_text("Mechanisms", exact=True).click(timeout=PAGE)
    labelled(pg, "Gentle below (°)")
    labelled(pg, "Gravity as read at rest")
    shows(pg, "ζ: used only when “Learn gyro bias at rest” is unticked")
    tab(pg, "Record / Replay")
    assert not pg.get_by_text("BVH units", exact=True).is_visible()  # not for sto
    labelled(pg, "Export as").locator("input").first.click(timeout=PAGE)
    pg.get_by_role("option", name="bvh").click(timeout=PAGE)
    labelled(pg, "BVH units")
    tab(pg, "Live")
    assert not pg.get_by_role("button", name="Upload a recording").is_visible()  # simulator: no upload
    try:
        app.panel.source.source_kind.value = "replay"
        pg.get_by_role("button", name="Upload a recording").wait_for(state="visible", timeout=PAGE)
    finally:
        app.panel.source.source_kind.value = "simulator"
    pg.get_by_role("button", name="Upload a recording").wait_for(state="hidden", timeout=PAGE)


def test_answers_go_when_their_state_changes_and_every_calibrate_button_answers(page):
    """Items 15 and 16: stale messages after a save, after going back to live, during replay; the timeline's
    end with no recording; "fit and save" with nothing collected."""
    from agof_viz.recordings.raw import CsvRecordingWriter
    from agof_viz.sources.simulator import SimConfig, Simulator

    _, pipeline, pg, tmp = page
    tab(pg, "Calibrate")
    pg.get_by_role("button", name="Magnetometer: fit and save").click(timeout=PAGE)
    shows(pg, "nothing to fit: press “Magnetometer: collect” first")
    tab(pg, "Record / Replay")
    pg.get_by_role("button", name="Export").click(timeout=PAGE)
    shows(pg, "Nothing to export")
    pg.get_by_role("button", name="Start recording").click(timeout=PAGE)
    assert wait_until(lambda: pipeline.snapshot(history=False).recording is not None, PY)
    hidden(pg, "Nothing to export")  # a session is being recorded: that answer is of before
    assert wait_until(lambda: pipeline.recording_info().samples.get(1, 0) > 20, PY)  # type: ignore[union-attr]
    pg.get_by_role("button", name="Stop recording").click(timeout=PAGE)
    shows(pg, "Saved")
    hidden(pg, "Nothing to export")
    path = tmp / "recordings" / "stale.csv"
    with CsvRecordingWriter(path) as w:
        for s in Simulator(SimConfig(rate=50.0, seed=3)).generate(20.0).samples():
            w.write(s)
    pipeline.connect(str(path))
    assert wait_until(lambda: (tl := pipeline.snapshot(history=False).timeline) is not None
                      and "stale" in tl.path, PY)
    pipeline.set_compare("paper")
    shows(pg, "over the whole recording")  # the A/B answer of the replay
    thumb = labelled(pg, "Time (s)").locator("[role='slider']").first
    assert wait_until(lambda: float(thumb.get_attribute("aria-valuemax")) > 19.0, PY)
    tab(pg, "Live")
    shows(pg, "Replay: the whole recording is filtered again with this joint")
    hidden(pg, "Waiting for both sensors' filters to start")
    pipeline.set_compare(None)
    pipeline.connect("sim://arm?speed=2")  # back to live
    hidden(pg, "over the whole recording")
    tab(pg, "Record / Replay")
    assert wait_until(lambda: float(thumb.get_attribute("aria-valuemax")) == 1.0, PY)  # no recording's end


SEEN_JS = """() => {
    // every heading the N-pose overlay shows, however briefly (the page may be seconds behind the server)
    window.__agofSeen = new Set();
    new MutationObserver(() => {
        for (const h of document.querySelectorAll('.agof-npose h1')) window.__agofSeen.add(h.textContent);
    }).observe(document.body, {childList: true, subtree: true, characterData: true});
}"""
WORLD_JS = """(names) => names.map(
    n => Array.from(window.__viserMutable.nodeRefFromName[n].matrixWorld.elements))"""
"""Each node's world matrix in the page (column-major 4 × 4)."""


def test_the_npose_overlay_is_large_drawn_and_waits_for_stillness_and_the_scene_keeps_labels_on_boards(
        page, monkeypatch):
    """Item 13 (the overlay, and waiting while the wearer moves), 11 (labels with their boards when the arm
    is raised), 20 (the wrist trail named and ending at the wrist)."""

    from agof_viz.core import FORE, UPPER
    from agof_viz.limb import body_frame
    from agof_viz.quaternion import rotate
    from agof_viz.viewer.geometry import TORSO_AXIS
    from agof_viz.viewer.panels import calibration
    from agof_viz.viewer.scene import SHOULDER, TRAIL_LEGEND

    app, pipeline, pg, _ = page
    monkeypatch.setattr(calibration, "NPOSE_COUNTDOWN", 1.0)
    assert wait_until(lambda: pipeline.frame().calibrated, PY)
    tab(pg, "Calibrate")
    # the simulator's loop: forward flexion to −90° held at 6.5–7.5 s; reaching 39–50 s (short holds); at
    # rest from 50 s (the turn of plane and axial rotation at 51–52 s cancel at elevation 0)
    assert wait_until(lambda: pipeline.frame().angles.get("shoulder_elevation", 0.0) < -70.0, 90.0)
    # the arm raised: each label (at its place in its board's frame) beside its board as the page draws it,
    # and, across the line of sight of the initial camera, clear of the body's midline (torso 29 cm wide)
    axis = np.array(SHOULDER) + rotate(body_frame(app.scene.facing), np.array([0.0, 0.0, TORSO_AXIS]))
    view = np.asarray(app.scene._view)
    up = np.array([0.0, 0.0, 1.0]) - view[2] * view
    across = np.cross(up / np.linalg.norm(up), view)  # the screen's horizontal, in the world
    for sid, elements in zip((UPPER, FORE), pg.evaluate(WORLD_JS, [f"/sensors/{s}" for s in (UPPER, FORE)]),
                             strict=True):
        m = np.array(elements).reshape(4, 4).T
        board = m[:3, 3]
        label = (m @ np.r_[app.scene._sensors.labels[sid].position, 1.0])[:3]
        assert np.linalg.norm(label - board) < 0.4  # it follows its board
        assert abs(float(np.dot(label - axis, across))) > 0.24  # and is off the body as the camera sees it
    # clicked while reaching (43–45 s): the hold begins in the motion whatever the page's delay, and the
    # first still 2 s (NPOSE_HOLD) are those of the rest from 50 s
    assert wait_until(lambda: 43.0 <= pipeline.frame().t % 60.0 <= 45.0, 90.0)
    shown: dict[str, float] = {}  # what the overlay is given, and the loop's time when first given (the
    # page, seconds behind here, may skip a step)
    stop = threading.Event()

    def watch() -> None:
        while not stop.wait(0.02):
            overlay = app.panel.calibration._overlay_text
            if overlay is not None and overlay.content not in shown:
                shown[overlay.content] = pipeline.frame().t % 60.0

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    pg.evaluate(SEEN_JS)
    pg.get_by_role("button", name="N-pose calibration").click(timeout=PAGE)
    pg.wait_for_selector(".agof-npose", timeout=PAGE)
    # measured once the overlay is whole (it is re-rendered as its words change: a moment without its parts)
    size = pg.wait_for_function("""() => {
        const modal = document.querySelector('.mantine-Modal-content:has(.agof-npose)');
        const o = document.querySelector('.agof-npose');
        const svg = o && o.querySelector('svg');
        if (!modal || !svg) return null;
        const box = modal.getBoundingClientRect();
        return {area: box.width * box.height, svg: svg.getBoundingClientRect().height,
                fonts: [...o.querySelectorAll('h1, p')].map(e => parseFloat(getComputedStyle(e).fontSize))};
    }""", timeout=PAGE).json_value()
    assert size["area"] >= WIDTH * HEIGHT / 3.0, size  # a third of the page at least
    assert size["fonts"] and min(size["fonts"]) >= 32.0 and size["svg"] > 300.0, size  # words, a drawing

    def result() -> str:
        return pipeline.snapshot(history=False).calibration_state

    try:
        assert wait_until(lambda: "done" in result() or "failed" in result(), 60.0), result()
        done_at = pipeline.frame().t % 60.0  # at once: the waits below may take the loop past its minute
    finally:
        stop.set()
        watcher.join(5.0)
    said = {re.sub(r"<[^>]+>", " ", c.split("</svg>")[-1]).strip(): at for c, at in shown.items()}
    # a hold begun in the reaching says the arm moves (on a busy machine the click may reach the pipeline
    # only in the rest, whose hold has nothing to say: then only the rest's hold is checked, below)
    if any("Hold still…" in c and at < 46.0 for c, at in said.items()):
        assert any("Hold still…" in c and "moving (" in c for c in said), (said, pipeline.frame().t % 60.0)
    assert any("Hold still…" in c for c in said), said
    assert wait_until(lambda: "Hold still…" in pg.evaluate("() => [...window.__agofSeen]"), PY), \
        pg.evaluate("() => [...window.__agofSeen]")  # and the page showed it
    # calibrated in the rest, not before: the loop's rest from 50 s runs on into the next loop's first 4 s
    # (its N-pose), where a click that reached the pipeline late completes
    assert "done" in result() and (done_at >= 50.0 or done_at < 4.0), (result(), done_at)
    # the wrist trail: named in the scene, and its newest point is the wrist of now
    assert wait_until(lambda: TRAIL_LEGEND in app.scene.legends, PY)  # (a scene label: not in the page text)
    assert wait_until(lambda: np.allclose(app.scene._trail.handle.points[-1][1],
                                          app.scene._arm.segments["hand"].position, atol=1e-4), PY)
