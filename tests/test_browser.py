"""The served web viewer, looked at in a real browser: headless Chromium (Debian's
package) opens it, waits for the page with a real driver (Playwright), and saves a
screenshot. The page cannot reach anything but this machine."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import pytest

from tests.test_viz import _scenario

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
#: PNG bytes of a 1280 x 800 screenshot with the swarm drawn: the viewer with no
#: data measured 66 kB here, with this recording 169 kB.
DRAWN = 120_000
CHROMIUM_FLAGS = [
    "--headless=new", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--no-first-run", "--no-sandbox",
]


def test_served_viewer_renders_the_swarm_in_chromium(tmp_path):
    if not Path(CHROMIUM).exists():
        pytest.skip("no Chromium: apt-get install chromium (.ci/run does)")
    playwright = pytest.importorskip("playwright.sync_api", reason="pip install playwright")
    from simworld.engine import run
    from viz.cli import engine_observer
    from viz.entities import SwarmLogger
    from viz.sinks import open_recording

    sink = open_recording("serve", "0:0", "flowswarm", "browser-test", announce=lambda _: None)
    try:
        scenario = _scenario(duration=10.0)
        run(scenario, observer=engine_observer(SwarmLogger(sink.recording, scenario, 5)))
        shot = tmp_path / "viewer.png"
        with playwright.sync_playwright() as driver:
            browser = driver.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS)
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 800})
                page.goto(sink.viewer_url, wait_until="load", timeout=60_000)
                page.wait_for_selector("canvas", timeout=60_000)
                assert page.title() == "Rerun Viewer"
                # the viewer streams and lays out the recording after the page loads
                deadline = time.monotonic() + 60
                size = 0
                while time.monotonic() < deadline and size < DRAWN:
                    time.sleep(2)
                    page.screenshot(path=str(shot))
                    size = shot.stat().st_size
            finally:
                browser.close()
        assert size >= DRAWN, f"the viewer page looks empty ({size} bytes)"
    finally:
        sink.close()
