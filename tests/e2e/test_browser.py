"""The Rerun web viewer, in a real browser: a finished run's run.rrd served through the `rerun` CLI on
127.0.0.1, loaded in headless Debian chromium (Playwright with executable_path, SwiftShader), screenshot.

The screenshot is kept as a test artifact (``$TESTBED_ARTIFACTS`` or tests/artifacts/viewer.png).
The viewer draws into one canvas, so "rendered the recording" is checked on the pixels: the plot
lines and vehicle boxes use the colours of testbed.record.rerun_sink (PALETTE, SOURCE_COLORS), which
neither the loading screen nor the welcome screen has.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
         "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update",
         "--disable-sync",
         # the viewer's WebAssembly runs on V8's baseline compiler alone: the same code, without the
         # optimising re-compilation of the whole module in the background (about 10 s of CPU on 2 cores)
         "--js-flags=--no-wasm-tier-up"]
# SwiftShader draws on the CPU, so every frame (and screenshot) costs in proportion to the pixels:
# 1280 x 800 is 0.64 of the 1600 x 1000 once used, and the recording still fills the panels
VIEWPORT = {"width": 1280, "height": 800}
RENDER_TIMEOUT_S = 150.0
MIN_PIXELS = 400  # of the recording's own colours


def recording_pixels(png: Path) -> int:
    """How many pixels are (close to) one of the colours the recording draws with."""
    import numpy as np
    from PIL import Image

    from testbed.record.rerun_sink import PALETTE, SOURCE_COLORS

    img = np.asarray(Image.open(png).convert("RGB")).astype(np.int32).reshape(-1, 3)
    colours = np.array(sorted({*PALETTE[:5], SOURCE_COLORS["v2x"], SOURCE_COLORS["script"]}), dtype=np.int32)
    near = np.zeros(len(img), dtype=bool)
    for c in colours:
        near |= np.abs(img - c).max(axis=1) <= 12
    return int(near.sum())


def artifact_path() -> Path:
    root = Path(os.environ.get("TESTBED_ARTIFACTS", Path(__file__).resolve().parents[1] / "artifacts"))
    root.mkdir(parents=True, exist_ok=True)
    return root / "viewer.png"


@pytest.mark.long  # minutes of real runs (pytest -m long; .ci/run runs them)
@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (.ci/run installs it)")
def test_the_web_viewer_renders_a_finished_run(tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api")
    pytest.importorskip("PIL")
    from testbed.record.viewer import WebViewer

    run = tmp_path / "run"
    recording = subprocess.Popen([sys.executable, "-m", "testbed", "run", "lossy-v2x", "--duration-s", "40", "--rerun",
                                  "save", "--out", str(run)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    shot = tmp_path / "viewer.png"
    try:
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch_persistent_context(  # started while the run records
                str(tmp_path / "profile"), executable_path=CHROMIUM, args=FLAGS, headless=True, viewport=VIEWPORT)
            try:
                _, err = recording.communicate(timeout=180)
                assert recording.returncode == 0, err
                with WebViewer((run / "run.rrd",), log=tmp_path / "viewer.log") as viewer:
                    assert viewer.url.startswith("http://127.0.0.1:")
                    page = browser.new_page()
                    page.goto(viewer.url, timeout=RENDER_TIMEOUT_S * 1000)
                    page.wait_for_selector("canvas", timeout=RENDER_TIMEOUT_S * 1000)
                    deadline = time.monotonic() + RENDER_TIMEOUT_S
                    pixels = 0
                    while time.monotonic() < deadline:  # poll the rendering (no readiness event in a canvas)
                        page.screenshot(path=str(shot))
                        pixels = recording_pixels(shot)
                        if pixels >= MIN_PIXELS:
                            page.wait_for_timeout(2000)  # let the last panels fill in for the artifact
                            page.screenshot(path=str(shot))
                            break
                        page.wait_for_timeout(1000)
            finally:
                browser.close()
    finally:
        if recording.poll() is None:
            recording.kill()
            recording.wait()
    shutil.copyfile(shot, artifact_path())
    assert pixels >= MIN_PIXELS, f"the viewer did not render the recording (screenshot: {artifact_path()})"
