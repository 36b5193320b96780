"""The HTML viewer really renders: headless Chromium loads the page offline, the page reports success in
<pre id="status"> (read with --dump-dom; window.onerror writes errors there) and a screenshot of the canvas
is not a flat background. Skipped, with the reason, where no Chromium is installed."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from hybridocc.viz.viewer import write_html_viewer

pytestmark = pytest.mark.browser

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
COMMON = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
          "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-extensions",
          "--window-size=800,600", "--virtual-time-budget=5000"]
SOFTWARE_GL = (["--use-angle=swiftshader", "--enable-unsafe-swiftshader"], ["--use-gl=swiftshader"])
NO_WEBGL = "WebGL is not available"


def find_browser() -> str:
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    pytest.skip("chromium not installed: HTML viewer browser test skipped")


def run_browser(browser: str, gl_flags: list[str], profile: Path, action: list[str], url: str) -> str:
    cmd = [browser, *COMMON, *gl_flags, f"--user-data-dir={profile}", *action, url]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail(f"headless chromium did not finish within 60 s: {' '.join(cmd)}")
    return done.stdout


def page_status(browser: str, gl_flags: list[str], profile: Path, url: str, mode: str | None = None) -> str:
    """Text of <pre id="status"> after the page ran; checks its data-mode (rendering path) when given."""
    dom = run_browser(browser, gl_flags, profile, ["--dump-dom"], url)
    found = re.search(r'<pre id="status"([^>]*)>(.*?)</pre>', dom, re.S)
    assert found, f"no status element in the dumped DOM: {dom[:500]!r}"
    if mode is not None and found.group(2).startswith("ok"):
        assert f'data-mode="{mode}"' in found.group(1), found.group(0)
    return found.group(2).strip()


def scene() -> tuple[np.ndarray, np.ndarray]:
    vol = np.zeros((60, 60, 10), np.uint8)
    vol[:, :, 0] = 14
    vol[20:40, :, 0] = 11
    vol[5:15, 10:50, 1:7] = 15
    vol[45:55, 5:30, 1:5] = 16
    vol[25:29, 30:38, 1:3] = 4
    vol[31:33, 20:22, 1:4] = 7
    pred = vol.copy()
    pred[25:29, 30:38, 1:3] = 10
    return vol, pred


def test_viewer_renders_in_headless_chromium(tmp_path):
    browser = find_browser()
    gt, pred = scene()
    html = write_html_viewer(tmp_path / "viewer.html", {"GT": gt, "Prediction": pred}, (0.5, 0.5, 0.5),
                             (-15, -15, -3), title="browser test")
    blob = re.search(r'id="viewer-data">(.*?)</script>', html.read_text(), re.S).group(1)
    counts = [v["n"] for v in json.loads(blob)["volumes"]]
    url = html.resolve().as_uri()

    gl_flags = SOFTWARE_GL[0]
    status = page_status(browser, gl_flags, tmp_path / "profile", url)
    if NO_WEBGL in status:
        gl_flags = SOFTWARE_GL[1]
        status = page_status(browser, gl_flags, tmp_path / "profile", url)
        if NO_WEBGL in status:
            pytest.skip(f"{browser} has no software WebGL (SwiftShader) here: {status}")
    assert status == f"ok {counts[0]} voxels", status
    both = page_status(browser, gl_flags, tmp_path / "profile", url + "#view=3", mode="instanced")  # side by side
    assert both == f"ok {sum(counts)} voxels", both
    batched = page_status(browser, gl_flags, tmp_path / "profile", url + "#view=2&batched", mode="batched")
    assert batched == f"ok {counts[1]} voxels", batched

    shot, shots = tmp_path / "shot.png", []
    for suffix in ("", "#batched"):  # both rendering paths must draw the same picture
        shot.unlink(missing_ok=True)
        run_browser(browser, gl_flags, tmp_path / "profile", [f"--screenshot={shot}"], url + suffix)
        assert shot.is_file(), "chromium wrote no screenshot"
        with Image.open(shot) as im:
            shots.append(np.asarray(im.convert("RGB")))
    rgb = shots[0]
    differs = (np.abs(shots[0].astype(int) - shots[1].astype(int)).sum(-1) > 30).mean()
    assert differs < 0.01, f"instanced and batched renderings differ on {differs:.1%} of the pixels"
    assert rgb.shape[:2] == (600, 800)
    canvas = rgb[:, 320:]  # right of the overlay panel: only the WebGL canvas
    background = np.array([29, 32, 38])  # the page's clear colour
    not_bg = np.abs(canvas.astype(int) - background).sum(-1) > 12
    colours = len(np.unique(canvas.reshape(-1, 3), axis=0))
    assert not_bg.mean() > 0.05, f"only {not_bg.mean():.1%} of the canvas differs from the background"
    assert colours > 50, f"{colours} distinct colours in the canvas"
