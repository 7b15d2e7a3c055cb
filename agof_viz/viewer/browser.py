"""Headless Chromium (Debian's, driven by Playwright) for the viewer's browser tests and the live bench.

Playwright's own browser download is not used (and not reachable here): ``/usr/bin/chromium`` is, with
the flags that keep it from phoning home on a closed network."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]

# Reads the latency probe (see agof_viz.viewer.scene): each time its x changes, record now − x, both as
# wall-clock seconds modulo 1000 (the page and the server share this machine's clock).
LATENCY_JS = """
(() => {
  window.__agofLatency = [];
  let last = null;
  const tick = () => {
    const refs = window.__viserMutable && window.__viserMutable.nodeRefFromName;
    const node = refs && refs["/latency_probe"];
    if (node && node.position) {
      const x = node.position.x;
      if (x !== last) {
        last = x;
        let d = (Date.now() / 1000) % 1000 - x;
        if (d < -500) d += 1000;
        window.__agofLatency.push(d);
      }
    }
    requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);
})();
"""


def available() -> bool:
    """Whether Debian's chromium and the Playwright package are installed."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return False
    return shutil.which(CHROMIUM) is not None


@contextmanager
def page(url: str, width: int = 1280, height: int = 800) -> Iterator[Any]:
    """A headless Chromium page opened at ``url``."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
        try:
            pg = browser.new_page(viewport={"width": width, "height": height})
            pg.goto(url, wait_until="domcontentloaded", timeout=60_000)
            yield pg
        finally:
            browser.close()
