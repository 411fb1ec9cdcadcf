"""The served web viewer, looked at in a real browser: headless Chromium (Debian's
package) opens the dashboard of a run, waits for the page with a real driver
(Playwright), and saves a screenshot, which is then looked at: the views are drawn
and the error map is in its colour scale. The page cannot reach anything but this
machine."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
#: PNG bytes of a 1600 x 1000 screenshot with the dashboard drawn: the viewer with no
#: data measured 66 kB here (at 1280 x 800), this dashboard about 280 kB.
DRAWN = 150_000
CHROMIUM_FLAGS = [
    "--headless=new", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--no-first-run", "--no-sandbox",
]


def _viridis_pixels(path: Path) -> float:
    """The share of the screenshot's pixels that are viridis colours (the error map and
    its colour bar), far from any grey."""
    from matplotlib import colormaps
    from matplotlib.image import imread

    image = imread(path)[..., :3].reshape(-1, 3)
    stops = np.array([colormaps["viridis"](x)[:3] for x in np.linspace(0, 1, 32)])
    saturated = image.max(axis=1) - image.min(axis=1) > 0.2
    pixels = image[saturated]
    distance = np.min(np.linalg.norm(pixels[:, None] - stops[None], axis=2), axis=1)
    return float((distance < 0.06).sum()) / len(image)


@pytest.mark.processes
@pytest.mark.slow
def test_served_dashboard_renders_in_chromium(tmp_path):
    if not Path(CHROMIUM).exists():
        pytest.skip("no Chromium: apt-get install chromium (.ci/run does)")
    playwright = pytest.importorskip("playwright.sync_api", reason="pip install playwright")
    pytest.importorskip("matplotlib")
    from agent.spec import load_spec
    from simworld.engine import run
    from simworld.truth import build_flow
    from viz.blueprint import for_run
    from viz.engine_view import engine_observer
    from viz.entities import SwarmLogger
    from viz.sinks import open_recording

    started = time.monotonic()
    spec = load_spec("fig2", [], duration=20.0)
    flow = build_flow(spec)
    sink = open_recording("serve", "0:0", "flowswarm", "browser-test",
                          blueprint=for_run(spec, flow, spec.focus_agent),
                          announce=lambda _: None)
    try:
        run(spec, observer=engine_observer(SwarmLogger(sink.recording, spec, flow,
                                                       spec.focus_agent)))
        shot = tmp_path / "dashboard.png"
        with playwright.sync_playwright() as driver:
            browser = driver.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_FLAGS)
            try:
                page = browser.new_page(viewport={"width": 1600, "height": 1000})
                page.goto(sink.viewer_url, wait_until="load", timeout=60_000)
                page.wait_for_selector("canvas", timeout=60_000)
                assert page.title() == "Rerun Viewer"
                # the viewer streams and lays out the recording after the page loads
                deadline = time.monotonic() + 90
                size, share = 0, 0.0
                while time.monotonic() < deadline and (size < DRAWN or share < 0.01):
                    time.sleep(3)
                    page.screenshot(path=str(shot))
                    size = shot.stat().st_size
                    share = _viridis_pixels(shot)
            finally:
                browser.close()
        assert size >= DRAWN, f"the viewer page looks empty ({size} bytes)"
        # the error map (51 x 51 values shown on the domain) and its colour bar
        assert share >= 0.01, f"no colour-mapped error map on the page ({share:.4f})"
    finally:
        sink.close()
    assert time.monotonic() - started < 240
