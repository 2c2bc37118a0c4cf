"""The web viewer in a real browser: a live `flowfl up --viewer web` run, headless Chromium.

Needs Debian's chromium and the playwright Python package (never `playwright install`, which
downloads a browser):

    apt-get install -y chromium
    pip install playwright

The page is loaded in a fresh profile and screenshotted every couple of seconds (WebGL on
SwiftShader) until it shows what only a loaded recording shows, or up to WAIT_S: the robots'
state colours in the arena view, the forecasts drawn in the arena (observed and predicted paths,
in their colours, inside the arena view's part of the page); then the page title and no page
errors are checked too. The screenshot's pixels are counted here, with Pillow and numpy.
FLOWFL_VIEWER_SCREENSHOT=path keeps the screenshot (docs/viewer.png is one, see docs/viewer.md).
"""

from __future__ import annotations

import io
import os
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from flowfl.viewer import viz

#: The same rule as .ci/run: FLOWFL_CHROMIUM if set, else chromium on PATH.
CHROMIUM = os.environ.get("FLOWFL_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
#: How long the test looks for the robots and the first forecasts, at most, and how often.
WAIT_S = float(os.environ.get("FLOWFL_VIEWER_WAIT", "90"))
POLL_S = 2.0
#: The least time the page is given before a screenshot counts (0: the first that shows it all).
SETTLE_S = float(os.environ.get("FLOWFL_VIEWER_SETTLE", "0"))
#: Pixels of a colour that count as drawn.
SEEN = 30
VIEWPORT = tuple(int(v) for v in os.environ.get("FLOWFL_VIEWER_VIEWPORT", "1280x800").split("x"))
STATES = ["IDLE", "BARRIER", "LEARNING", "SHARING"]
FORECAST_COLOURS = [viz.OBSERVED_COLOR, viz.PREDICTED_COLOR]

try:
    import playwright.sync_api  # noqa: F401

    HAVE_PLAYWRIGHT = True
except ImportError:
    HAVE_PLAYWRIGHT = False

pytestmark = [
    pytest.mark.skipif(not Path(CHROMIUM).exists(),
                       reason=f"{CHROMIUM} missing: apt-get install -y chromium"),
    pytest.mark.skipif(not HAVE_PLAYWRIGHT, reason="playwright missing: pip install playwright "
                       "(the browser is Debian's chromium; do not run `playwright install`)"),
]


def rgb(rgba: int) -> list[int]:
    return [(rgba >> 24) & 255, (rgba >> 16) & 255, (rgba >> 8) & 255]


#: The arena view's part of the page (fractions of width and height; `viz.blueprint`'s columns 3:2:1.5).
ARENA_REGION = (0.0, 0.0, 0.44, 1.0)


def pixel_stats(png: bytes, colours: list[int], tol: int = 30,
                region: tuple[float, float, float, float] = (0.0, 0.0, 1.0, 1.0)) -> dict:
    """Count the screenshot's pixels near each colour inside `region` (x0, y0, x1, y1 as fractions
    of the page), and the grey std of the whole page."""
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)
    h, w, _ = img.shape
    x0, y0, x1, y1 = region
    part = img[round(y0 * h):round(y1 * h), round(x0 * w):round(x1 * w)]
    counts = [int((np.abs(part - np.array(rgb(c), np.int16)).max(axis=2) <= tol).sum()) for c in colours]
    return {"counts": counts, "std": float(img.mean(axis=2).std()), "width": w, "height": h}


@pytest.fixture
def browser_profile(tmp_path: Path):
    d = tmp_path / "chromium-profile"
    d.mkdir()
    yield d
    shutil.rmtree(d, ignore_errors=True)


SMOKE = """
[run]
name = "browser"
behavior = "avoidance"
robots = 6
steps = 100000
seed = 2

[clock]
mode = "realtime"
speed = 3.0

[learning]
mode = "flowfl"
model = "delta"
quota = 3
q_f = 0.5

[viewer]
forecast_every = 1
"""


def test_the_web_viewer_shows_a_live_run(run_factory, browser_profile: Path) -> None:
    """`flowfl up --viewer web`: open the printed viewer during the run, screenshot, check it.

    The run goes in realtime at 3x (30 steps/s): software WebGL on 2 cores cannot also keep up
    with a lockstep swarm at full speed, and a screenshot then waits for a frame that never comes.
    It forecasts every sample (forecast_every 1) with the delta model, whose untrained forecast
    is a fitted straight line: readable from the first rounds, where the paper model's early
    forecasts all fall near the observer's start position.
    """
    from playwright.sync_api import sync_playwright

    run = run_factory(SMOKE, "browser", "--viewer", "web")
    info = run.processes(timeout=90)
    url = info.get("viewer_url")
    assert url and url.startswith("http://127.0.0.1:") and "rerun%2Bhttp%3A%2F%2F127.0.0.1" in url, info
    errors: list[str] = []
    console: list[str] = []
    shot = Path(os.environ.get("FLOWFL_VIEWER_SCREENSHOT", run.out / "viewer.png"))
    with sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(
            str(browser_profile), executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS,
            viewport={"width": VIEWPORT[0], "height": VIEWPORT[1]})
        try:
            page = ctx.pages[0] if ctx.pages else ctx.new_page()
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("console", lambda m: console.append(f"{m.type}: {m.text}"))
            page.goto(url, wait_until="load", timeout=60_000)
            # The robots show once the viewer has loaded the recording; the first forecasts once the
            # first samples are complete, later on a slow or loaded machine.
            settled = time.monotonic() + SETTLE_S
            give_up = settled + WAIT_S
            while True:
                png = page.screenshot(timeout=120_000, animations="disabled", caret="hide")
                stats = pixel_stats(png, [viz.STATE_COLORS[s] for s in STATES])
                forecast = pixel_stats(png, FORECAST_COLOURS, region=ARENA_REGION)
                shows = max(stats["counts"]) > SEEN and min(forecast["counts"]) > SEEN
                if (shows and time.monotonic() >= settled) or time.monotonic() > give_up:
                    break
                time.sleep(POLL_S)
            shot.parent.mkdir(parents=True, exist_ok=True)
            shot.write_bytes(png)
            title = page.title()
            n_canvas = page.evaluate("document.querySelectorAll('canvas').length")
        finally:
            ctx.close()
    assert run.proc.poll() is None, "the run was still going while the page was looked at"
    os.kill(run.proc.pid, signal.SIGINT)
    assert run.wait(90) == 130

    found = dict(zip(STATES, stats["counts"], strict=True))
    drawn = dict(zip(("observed", "predicted"), forecast["counts"], strict=True))
    detail = (f"title={title!r} canvases={n_canvas} pixels={found} forecast pixels in the arena={drawn} "
              f"std={stats['std']:.1f} errors={errors[:3]} console={console[-8:]}")
    assert not errors, detail
    assert "rerun" in title.lower(), detail
    assert n_canvas >= 1, detail
    assert stats["std"] > 10, "blank page: " + detail
    # Robots drawn in a learning-tier state colour: only a loaded recording shows these.
    assert max(found.values()) > SEEN, "robots not seen: " + detail
    # Forecasts drawn in the arena view itself: observed and predicted paths.
    assert min(drawn.values()) > SEEN, "no forecasts in the arena: " + detail
