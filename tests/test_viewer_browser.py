"""The web viewer in a real browser: `start_server(..., "web")`, some logged steps, headless Chromium.

Needs Debian's chromium and the playwright Python package (never `playwright install`, which
downloads a browser):

    apt-get install -y chromium
    pip install playwright

The page is loaded in a fresh profile, given ~15 s (WebGL on SwiftShader), screenshotted, and
checked for what only a loaded recording shows: the robots' state colours in the arena view,
the page title, and no page errors. FLOWFL_VIEWER_SCREENSHOT=path keeps the screenshot.
"""

from __future__ import annotations

import base64
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from flowfl import viewer, viz
from flowfl.learning import LearningStats

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
SETTLE_S = float(os.environ.get("FLOWFL_VIEWER_SETTLE", "15"))
K = 8
STEPS = 120
STATES = ["IDLE", "BARRIER", "LEARNING", "SHARING"]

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


PIXEL_STATS_JS = """
async ([b64, colours, tol]) => {
  const img = new Image();
  img.src = "data:image/png;base64," + b64;
  await img.decode();
  const c = document.createElement("canvas");
  c.width = img.width; c.height = img.height;
  const g = c.getContext("2d");
  g.drawImage(img, 0, 0);
  const d = g.getImageData(0, 0, c.width, c.height).data;
  const counts = colours.map(() => 0);
  let sum = 0, sum2 = 0;
  const n = d.length / 4;
  for (let i = 0; i < d.length; i += 4) {
    const v = (d[i] + d[i + 1] + d[i + 2]) / 3;
    sum += v; sum2 += v * v;
    for (let k = 0; k < colours.length; k++) {
      const [r, gg, b] = colours[k];
      if (Math.abs(d[i] - r) <= tol && Math.abs(d[i + 1] - gg) <= tol && Math.abs(d[i + 2] - b) <= tol) counts[k]++;
    }
  }
  const mean = sum / n;
  return {counts, std: Math.sqrt(Math.max(0, sum2 / n - mean * mean)), width: c.width, height: c.height};
}
"""


def rgb(rgba: int) -> list[int]:
    return [(rgba >> 24) & 255, (rgba >> 16) & 255, (rgba >> 8) & 255]


def pixel_stats(ctx, png: bytes, colours: list[int], tol: int = 30) -> dict:
    """Decode the screenshot in the browser itself; count pixels near each colour, and the grey std."""
    page = ctx.new_page()
    try:
        return page.evaluate(PIXEL_STATS_JS, [base64.b64encode(png).decode(), [rgb(c) for c in colours], tol])
    finally:
        page.close()


def log_demo(rec, steps: int = STEPS) -> None:
    """A little run: a real arena, robots doing a random walk, states cycling, two rounds."""
    from world.sim import Sim

    sim = Sim("avoidance", K, seed=1)
    geometry = sim.geometry()
    viz.log_arena(rec, geometry)
    rng = np.random.default_rng(0)
    wheels = rng.uniform(0.05, 0.15, (K, 2))
    trails = viz.Trails(K)
    batch = viz.Batch(rec)
    prev: dict[int, LearningStats] = {}
    for step in range(steps):
        if step % 20 == 0:
            wheels = rng.uniform(0.0, 0.2, (K, 2))
        sim.step(wheels)
        p = sim.poses()
        d = np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1])
        ii, jj = np.nonzero((d < 1.2) & (d > 0))
        live = set(range(K)) - ({K - 1} if step > steps // 2 else set())
        states = {r: STATES[(r + step // 15) % 4] for r in range(K)}
        viz.log_world_step(batch, step, p, np.stack([ii, jj], axis=1), live, states, trails)
        for r in range(K):
            s = LearningStats(state=states[r], round=1 + step // 40, completed=step // 40, samples=(step + r) % 12,
                              quota=10, quorum=5, ready_seen=min(5, (step % 40) // 6), rejected_updates=0,
                              bytes_sent=0, bytes_received=0)
            prev[r] = viz.log_robot_step(batch, r, step, s, prev.get(r))
        if step % 40 == 39:
            rnd = 1 + step // 40
            for r in range(K):
                viz.log_round(batch, r, rnd, 0.2 / rnd + 0.01 * r, learner=r % 3 != 0, step=step)
            viz.log_federated_loss(batch, rnd, 0.15 / rnd, step=step)
    t = np.linspace(0, 2, 80)[:, None]
    xy = np.hstack([t, 0.4 * np.sin(2 * t)])
    viz.log_prediction(batch, 0, 1, steps - 1, xy[:32], xy[32:] + 0.05 * t[32:], xy[32:])
    batch.flush()


@pytest.fixture
def browser_profile(tmp_path: Path):
    d = tmp_path / "chromium-profile"
    d.mkdir()
    yield d
    shutil.rmtree(d, ignore_errors=True)


def test_the_web_viewer_shows_the_run(tmp_path: Path, browser_profile: Path) -> None:
    from playwright.sync_api import sync_playwright

    with viewer.start_server(tmp_path / "run", "web") as srv:
        assert srv.url.startswith("http://127.0.0.1:") and "rerun%2Bhttp%3A%2F%2F127.0.0.1" in srv.url
        rec = viewer.open_recording("flowfl_browser_test", viewer.new_recording_id(), srv.grpc_url,
                                    blueprint=viz.blueprint(4.0, K))
        assert rec.is_enabled()
        log_demo(rec)
        rec.flush(timeout_sec=5)

        errors: list[str] = []
        console: list[str] = []
        shot = Path(os.environ.get("FLOWFL_VIEWER_SCREENSHOT", tmp_path / "viewer.png"))
        with sync_playwright() as pw:
            ctx = pw.chromium.launch_persistent_context(
                str(browser_profile), executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS,
                viewport={"width": 1280, "height": 720})
            try:
                page = ctx.pages[0] if ctx.pages else ctx.new_page()
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.on("console", lambda m: console.append(f"{m.type}: {m.text}"))
                page.goto(srv.url, wait_until="load", timeout=60_000)
                time.sleep(SETTLE_S)
                title = page.title()
                n_canvas = page.evaluate("document.querySelectorAll('canvas').length")
                png = page.screenshot(path=str(shot), timeout=120_000)
                stats = pixel_stats(ctx, png, [viz.STATE_COLORS[s] for s in STATES])
            finally:
                ctx.close()
        viewer.close_recording(rec, srv.grpc_url)

    found = dict(zip(STATES, stats["counts"], strict=True))
    detail = (f"title={title!r} canvases={n_canvas} pixels={found} std={stats['std']:.1f} "
              f"errors={errors[:3]} console={console[-8:]}")
    assert not errors, detail
    assert "rerun" in title.lower(), detail
    assert n_canvas >= 1, detail
    assert stats["std"] > 10, "blank page: " + detail
    # Robots drawn in their state colours: only a loaded recording shows these.
    assert sum(v > 30 for v in found.values()) >= 3, "robots not seen: " + detail
