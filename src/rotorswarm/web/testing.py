"""Driving the draw-and-fly page from Python: the server in a subprocess, Debian's Chromium through
Playwright, mouse strokes in world coordinates, and UAV markers found on a screenshot.

Used by the end-to-end tests (``tests/test_web_e2e.py``) and the page benchmark (``benchmarks/bench_web.py``).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

# Chromium as root on a machine with a closed network: no sandbox, no GPU, no calls home.
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
MARKER_RGB = (230, 0, 122)  # app.js MARKER


def chromium_path() -> str:
    """Debian's Chromium (``make install-browser`` installs it); CHROMIUM overrides the path."""
    path = os.environ.get("CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
    if not Path(path).exists():
        raise FileNotFoundError(f"no Chromium at {path}: run `make install-browser` (Debian package chromium)")
    return path


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def get_json(url: str, body: dict | None = None, timeout: float = 5.0) -> tuple[int, Any]:
    """(status, decoded JSON) of a GET, or of a POST when ``body`` is given."""
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"null")


@contextlib.contextmanager
def ui_server(port: int, *args: str, log: Path | None = None) -> Iterator[subprocess.Popen]:
    """``rotorswarm ui --port port *args`` in a subprocess, up and answering, stopped on exit."""
    out = open(log, "ab") if log else subprocess.DEVNULL
    proc = subprocess.Popen(
        [sys.executable, "-m", "rotorswarm.cli", "ui", "--port", str(port), *args],
        stdout=out,
        stderr=subprocess.STDOUT,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    try:
        end = time.monotonic() + 60
        while True:
            try:
                if get_json(f"http://127.0.0.1:{port}/api/info", timeout=1.0)[0] == 200:
                    break
            except OSError:
                pass
            if proc.poll() is not None or time.monotonic() > end:
                raise RuntimeError(f"rotorswarm ui did not start (exit code {proc.poll()})")
            time.sleep(0.2)
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        if log:
            out.close()  # type: ignore[union-attr]


def to_pixels(view: dict, xy: np.ndarray) -> np.ndarray:
    """World (x, y) → top-view canvas pixels, with the page's own transform (``rotorswarm.view.top``)."""
    xy = np.atleast_2d(xy)
    return np.column_stack([view["ox"] + xy[:, 0] * view["scale"], view["oy"] - xy[:, 1] * view["scale"]])


def to_world(view: dict, px: np.ndarray) -> np.ndarray:
    px = np.atleast_2d(px)
    return np.column_stack([(px[:, 0] - view["ox"]) / view["scale"], (view["oy"] - px[:, 1]) / view["scale"]])


def canvas_box(page, selector: str = "#top") -> dict[str, float]:
    """Where a canvas's drawing is on the page (inside its border), in CSS pixels."""
    return page.evaluate(
        """(sel) => { const c = document.querySelector(sel); const r = c.getBoundingClientRect();
           return {x: r.left + c.clientLeft, y: r.top + c.clientTop, width: c.clientWidth, height: c.clientHeight}; }""",
        selector,
    )


def canvas_png(page, selector: str = "#top") -> bytes:
    """A screenshot of exactly the canvas's drawing (one screenshot pixel per canvas pixel at DPR 1)."""
    return page.screenshot(clip=canvas_box(page, selector))


def draw_stroke(page, points: np.ndarray) -> None:
    """Draw a stroke through world points (m) on the top view with the mouse, as a person would."""
    box = canvas_box(page)
    view = page.evaluate("rotorswarm.view.top")
    px = to_pixels(view, np.asarray(points, float))
    page.mouse.move(box["x"] + px[0, 0], box["y"] + px[0, 1])
    page.mouse.down()
    for x, y in px[1:]:
        page.mouse.move(box["x"] + x, box["y"] + y, steps=2)
    page.mouse.up()


def find_markers(png: bytes, min_pixels: int = 30) -> np.ndarray:
    """Centres (pixels) of the UAV markers on a screenshot of the top view: blobs of the marker colour."""
    from PIL import Image
    from scipy import ndimage

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    mask = (np.abs(r - MARKER_RGB[0]) < 40) & (g < 70) & (np.abs(b - MARKER_RGB[2]) < 45)
    labels, n = ndimage.label(mask)
    if n == 0:
        return np.zeros((0, 2))
    idx = np.arange(1, n + 1)
    sizes = ndimage.sum(mask, labels, idx)
    centres = np.array(ndimage.center_of_mass(mask, labels, idx))[:, ::-1]  # (row, col) → (x, y)
    return centres[sizes >= min_pixels]


def launch_chromium(playwright):
    return playwright.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
