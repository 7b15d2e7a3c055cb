"""Screenshots of the viewer as a new user first sees it: ``python -m agof_viz.viewer.screenshots OUTDIR``.

Starts the viewer on the simulated arm (``sim://arm``: a pipeline and a :class:`ViewerApp` on a free
port, as ``agof_viz.bench.live`` does), waits for the N-pose calibration the simulator's first still
second triggers, then opens the page in headless Chromium at 1600 × 1000 (the default camera, nothing
moved) and writes two PNGs into OUTDIR (:func:`arm_shots`: the Live tab, and the Tune tab while a
magnet near the forearm disturbs it; the README shows both). With
``--single`` it also writes ``single-sensor.png``: a one-sensor frame (the BROAD case, board at the
shoulder with its truth ghost) on a bare scene. Prints each file's path. Needs Debian's chromium and
playwright (see :mod:`agof_viz.viewer.browser`).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import time
from dataclasses import replace
from pathlib import Path

WIDTH, HEIGHT = 1600, 1000
READY_JS = "() => window.__viserMutable && window.__viserMutable.nodeRefFromName['/arm/forearm']"


CLOSE_NOTICE_JS = """() => {
  let closed = 0;  // the software-WebGL notice of a headless browser: not what a user's GPU shows
  for (const el of document.querySelectorAll('[class*="Notification-root"]')) {
    const button = el.textContent.includes("WebGL") && el.querySelector("button");
    if (button) { button.click(); closed += 1; }
  }
  return closed;
}"""


def _wait(pred, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.05)
    raise TimeoutError(f"screenshots: timed out waiting for {what}")


def _settle(pg, seconds: float) -> None:
    """Let the software-rendered page draw a few frames (and the labels lay out)."""
    pg.wait_for_function(READY_JS, timeout=120_000)
    pg.wait_for_timeout(int(seconds * 1000))
    pg.evaluate(CLOSE_NOTICE_JS)
    pg.wait_for_timeout(500)


def _shoot(pg, path: Path) -> None:
    """PNG, or JPEG (quality 80: a tenth of the size, for the README) by the file's suffix."""
    pg.screenshot(path=str(path), **({"quality": 80} if path.suffix.lower() in (".jpg", ".jpeg") else {}))


def arm_shots(outdir: Path, tune_at: float = 30.0, suffix: str = ".png") -> list[Path]:
    """``live.png``: the Live tab just after the N-pose; ``tune.png``: the Tune tab at ``tune_at`` s of the
    simulator's loop with a magnet near the forearm, whose sweep over it the threshold plots show."""
    from agof_viz.bench.live import free_port
    from agof_viz.pipeline import Pipeline
    from agof_viz.viewer import browser
    from agof_viz.viewer.app import ViewerApp

    pipeline = Pipeline("sim://arm?magnet=60", recordings=outdir / ".recordings",
                        calibrations=outdir / ".calibration").start()
    app = ViewerApp(pipeline, port=free_port())
    paths = []
    try:
        _wait(lambda: pipeline.frame().calibrated, 60.0, "the N-pose calibration")
        with browser.page(app.url, width=WIDTH, height=HEIGHT) as pg:
            _settle(pg, 10.0)  # the scene fades in: on two busy cores 4 s left it washed out
            paths.append(outdir / f"live{suffix}")
            _shoot(pg, paths[-1])
            _wait(lambda: pipeline.frame().t >= tune_at, 120.0, f"{tune_at:g} s of the simulator's loop")
            box = pg.get_by_role("tab", name="Tune").bounding_box()  # a click where it is drawn (Playwright's
            pg.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)  # own waits hung here)
            _settle(pg, 1.5)
            pg.mouse.move(WIDTH - 150, HEIGHT // 2)
            pg.mouse.wheel(0, 1000)  # past the sliders and buttons to the plots of what the tests see
            pg.wait_for_timeout(800)
            paths.append(outdir / f"tune{suffix}")
            _shoot(pg, paths[-1])
    finally:
        app.close()
        pipeline.close()
    return paths


def single_shot(outdir: Path) -> Path:
    """The scene alone (no panel) with a one-sensor frame built from the simulator's first samples."""
    import numpy as np
    import viser

    from agof_viz import quaternion as qt
    from agof_viz.bench.live import free_port
    from agof_viz.pipeline import Pipeline
    from agof_viz.viewer import browser
    from agof_viz.viewer.scene import ArmScene

    pipeline = Pipeline("sim://arm").start()
    try:
        _wait(lambda: 0 in pipeline.frame().sensors, 60.0, "the first sensor frame")
        frame = pipeline.frame()
    finally:
        pipeline.close()
    view = frame.sensors[0]
    truth = view.quat if view.truth is None else view.truth
    est = qt.multiply(qt.from_rotvec(np.radians([0.0, 0.0, 12.0])), truth)  # an error the ghost can show
    one = replace(frame, seq=frame.seq + 1, sensors={0: replace(view, quat=est, truth=truth)},
                  calibrated=False, positions={}, segments={}, truth_positions=None)
    port = free_port()
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    try:
        scene = ArmScene(server)
        scene.update(one)
        path = outdir / "single-sensor.png"
        with browser.page(f"http://localhost:{port}", width=WIDTH, height=HEIGHT) as pg:
            _settle(pg, 4.0)
            pg.screenshot(path=str(path))
    finally:
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agof_viz.viewer.screenshots",
                                     description=(__doc__ or "").split("\n")[0])
    parser.add_argument("outdir", type=Path, help="folder for the PNGs (created if needed)")
    parser.add_argument("--single", action="store_true", help="also the one-sensor (BROAD) view")
    parser.add_argument("--jpeg", action="store_true", help="JPEG (what the README shows) instead of PNG")
    args = parser.parse_args(argv)
    from agof_viz.viewer import browser

    if not browser.available():
        print("screenshots: needs Debian's chromium (/usr/bin/chromium) and the playwright package",
              file=sys.stderr)
        return 2
    args.outdir.mkdir(parents=True, exist_ok=True)
    paths = arm_shots(args.outdir, suffix=".jpg" if args.jpeg else ".png")
    if args.single:
        paths.append(single_shot(args.outdir))
    for p in paths:
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
