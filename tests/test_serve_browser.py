"""A person opens the viewer in a real (headless) Chromium: the page lists the datasets, an
episode plays, and a screenshot of the canvas shows the rope in its colour."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np
import playwright.sync_api as playwright_api
import pytest
from _serve_helpers import served_folder

from dlo_data.serve import BackgroundServer

expect = playwright_api.expect

# scripts/test.sh points DLO_DATA_CHROMIUM at Playwright's own build where no chromium is on PATH
CHROMIUM = (os.environ.get("DLO_DATA_CHROMIUM") or shutil.which("chromium")
            or shutil.which("chromium-browser"))
ROPE_RGB = np.array([0xE0, 0x7B, 0x00])  # COLORS.rope in viewer.js
LEFT_RGB = np.array([0x1D, 0x4E, 0xD8])
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage"]

pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no Chromium: none on PATH and "
                                "DLO_DATA_CHROMIUM unset (scripts/test.sh finds or installs one)")


def _count(png: Path, rgb: np.ndarray, tol: int = 40) -> int:
    from PIL import Image

    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    return int((np.abs(img - rgb).max(axis=-1) <= tol).sum())


def test_viewer_plays_an_episode_and_draws_the_rope(tmp_path: Path) -> None:
    lab = served_folder(tmp_path)
    shot = tmp_path / "viewer.png"
    with BackgroundServer([lab], token="s3cret") as srv, playwright_api.sync_playwright() as p:
        # A fresh profile folder; the page's strict CSP stays on (the one evaluate() below, a
        # layout read through the devtools protocol, is not page script).
        ctx = p.chromium.launch_persistent_context(
            str(tmp_path / "chromium-profile"), executable_path=CHROMIUM, headless=True,
            args=FLAGS, viewport={"width": 1460, "height": 900})
        try:
            page = ctx.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"{srv.url}/?token=s3cret")
            rows = page.locator("#episodes tbody tr")
            expect(rows).to_have_count(12, timeout=15_000)
            status = page.locator("#status")  # nothing asked for: the first episode, paused
            first = rows.first.get_attribute("data-episode")
            expect(status).to_have_attribute("data-episode", first, timeout=15_000)
            expect(status).to_have_attribute("data-playing", "false")
            assert page.locator("link[rel=icon]").count() == 1
            options = page.locator("#dataset option").all_inner_texts()
            assert any("lab/quick" in o for o in options)
            assert any("lab/real/part1" in o for o in options)
            page.select_option("#f-source", "sim")  # only the 6 'sim' episodes of lab/quick
            expect(rows).to_have_count(6)
            rows.nth(1).click()
            expect(status).to_have_attribute("data-episode", "3", timeout=15_000)
            expect(status).to_have_attribute("data-playing", "true")
            deadline = time.monotonic() + 15
            while int(status.get_attribute("data-step") or 0) < 3:
                assert time.monotonic() < deadline, "the episode did not advance"
                time.sleep(0.1)
            page.click("#play")  # pause, so the screenshot shows one state
            expect(status).to_have_attribute("data-playing", "false")
            paused_at = int(status.get_attribute("data-step") or 0)
            page.locator("#rope").click()
            page.keyboard.press("ArrowLeft" if paused_at else "ArrowRight")
            expect(status).to_have_attribute(
                "data-step", str(paused_at - 1 if paused_at else 1))
            page.locator("#rope").screenshot(path=str(shot))
            page.set_viewport_size({"width": 1366, "height": 768})  # a laptop: nothing spills
            assert page.evaluate("document.documentElement.scrollWidth") <= 1366
            page.screenshot(path=str(tmp_path / "page.png"))
            assert not errors, errors
        finally:
            ctx.close()
    out = Path(os.environ.get("DLO_DATA_SHOT_DIR", tmp_path))
    if out != tmp_path:  # keep the pictures for a person to look at
        shutil.copy(shot, out / "viewer.png")
        shutil.copy(tmp_path / "page.png", out / "page.png")
    assert _count(shot, ROPE_RGB) > 400, "no rope-coloured pixels in the canvas"
    assert _count(tmp_path / "page.png", LEFT_RGB) > 20  # left-hand colour: legend, bars, grasp
