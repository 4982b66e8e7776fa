"""The draw-and-fly page end to end, in a real headless Chromium (Debian's ``chromium``, driven by Playwright):
draw with the mouse, fly, and check on screenshots that the canvas shows the UAVs on the shape."""

from __future__ import annotations

import time

import numpy as np
import pytest

from rotorswarm.formation.shapes import Circle, polygon
from rotorswarm.web.testing import (
    canvas_png,
    draw_stroke,
    find_markers,
    free_port,
    get_json,
    launch_chromium,
    to_world,
    ui_server,
)

pytestmark = pytest.mark.slow
N = 6


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = launch_chromium(p)
        yield b
        b.close()


@pytest.fixture
def server(tmp_path):
    port = free_port()
    # Three times real time keeps the test short; the full vehicle simulation (sensing included) runs.
    with ui_server(port, "--speed", "3", log=tmp_path / "ui.log") as proc:
        yield f"http://127.0.0.1:{port}", proc, port


def open_page(browser, url):
    page = browser.new_page(viewport={"width": 1100, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url + "/")
    page.wait_for_function("window.rotorswarm && rotorswarm.stats.connected", timeout=15000)
    return page, errors


def wait_converged(url: str, version: int, timeout: float = 90.0) -> dict:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        _, s = get_json(url + "/api/state")
        if s["shape_version"] == version and s.get("converged"):
            return s
        time.sleep(0.25)
    raise AssertionError(f"no convergence within {timeout} s: {s.get('shape_error_m')} m, {s.get('balance_error')}")


def markers_in_world(page) -> np.ndarray:
    # Two animation frames after the state we compare with, so the canvas shows it.
    page.evaluate("new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
    view = page.evaluate("rotorswarm.view.top")
    return to_world(view, find_markers(canvas_png(page)))


def check_markers_on(page, url: str, shape, tol: float = 0.08) -> None:
    """N markers on the canvas, each on ``shape`` (within ``tol``, m) and at a UAV the API reports."""
    xy = markers_in_world(page)
    _, s = get_json(url + "/api/state")
    assert len(xy) == N, f"{len(xy)} UAV markers on the canvas, expected {N}"
    on3 = np.column_stack([xy, np.full(len(xy), s["altitude"])])
    off = np.linalg.norm(shape.retract(on3) - on3, axis=1)
    assert off.max() < tol, f"markers {off.round(3)} m off the shape"
    api = np.array(s["positions"])[:, :2]
    gap = np.linalg.norm(xy[:, None] - api[None], axis=2).min(axis=1)
    assert gap.max() < 0.1, f"markers {gap.round(3)} m from the nearest UAV of /api/state"


def test_draw_a_circle_fly_it_then_switch_to_a_drawn_triangle(browser, server, tmp_path):
    url, _, _ = server
    page, errors = open_page(browser, url)
    # 1. Draw a circle (a shaky hand: 2 % noise on the radius), fit it, fly 6 UAVs to it.
    rng = np.random.default_rng(3)
    a = np.linspace(0, 2 * np.pi, 70)
    r = 1.4 * (1 + 0.02 * rng.standard_normal(len(a)))
    draw_stroke(page, np.column_stack([0.5 + r * np.cos(a), 0.3 + r * np.sin(a)]))
    page.wait_for_function("rotorswarm.fitted !== null", timeout=5000)
    fitted = page.evaluate("rotorswarm.fitted")
    assert fitted["kind"] == "circle"
    assert np.allclose(fitted["center"], [0.5, 0.3], atol=0.1) and abs(fitted["size_m"] - 1.4) < 0.1
    page.fill("#n", str(N))
    page.fill("#alt", "1.2")
    page.click("#start")
    s = wait_converged(url, 1)
    assert s["n"] == N and s["min_separation_m"] >= 0.6
    circle = Circle((*s["spec"]["center"], 1.2), s["spec"]["radius"])
    check_markers_on(page, url, circle)
    page.screenshot(path=tmp_path / "circle.png")

    # 2. Draw a triangle in flight and apply it: the formation switches and converges again.
    tri = np.array([[0.0, 1.8], [1.7, -1.2], [-1.7, -1.2]])
    edges = [np.linspace(tri[k], tri[(k + 1) % 3], 25, endpoint=k == 2) for k in range(3)]
    page.click("#mode-draw")
    draw_stroke(page, np.vstack(edges))
    page.wait_for_function("rotorswarm.fitted && rotorswarm.fitted.kind === 'triangle'", timeout=5000)
    page.click("#apply")
    s = wait_converged(url, 2)
    verts = np.array(s["spec"]["vertices"])
    triangle = polygon(np.column_stack([verts, np.full(3, 1.2)]))
    check_markers_on(page, url, triangle)
    assert not errors, errors


def test_the_page_refuses_bad_strokes_and_shapes_with_a_message(browser, server):
    url, _, _ = server
    page, errors = open_page(browser, url)
    msg = page.locator("#message")
    # An open stroke (a "C"): the server's fit refuses it and the page says why.
    a = np.linspace(0.3, 2 * np.pi - 0.9, 40)
    draw_stroke(page, np.column_stack([np.cos(a), np.sin(a)]))
    page.wait_for_function("document.getElementById('message').textContent.includes('not closed')", timeout=5000)
    # A good circle, then moved out of the flight area: refused before anything flies.
    a = np.linspace(0, 2 * np.pi, 60)
    draw_stroke(page, np.column_stack([np.cos(a), np.sin(a)]))
    page.wait_for_function("rotorswarm.fitted !== null", timeout=5000)
    page.fill("#cx", "4.5")
    page.click("#start")
    assert "flight area" in msg.text_content()
    # More UAVs than the circle holds at the minimum separation.
    page.fill("#cx", "0")
    page.fill("#n", "40")
    page.click("#start")
    assert "holds" in msg.text_content()
    _, s = get_json(url + "/api/state")
    assert not s["running"], "nothing may fly after refusals"
    # The server refuses the same on its own (the page cannot be bypassed): no UAV flies.
    code, body = get_json(url + "/api/start", {"shape": {"type": "circle", "center": [4.5, 0], "radius": 1}, "n": 6})
    assert code == 400 and "flight area" in body["detail"]
    assert not errors, errors


def test_a_lost_websocket_reconnects_by_itself(browser, tmp_path):
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    with ui_server(port, log=tmp_path / "ui1.log"):
        page, errors = open_page(browser, url)
        before = page.evaluate("rotorswarm.stats.messages")
        assert before > 0
    # The server is gone: the page says so and keeps trying.
    page.wait_for_function("!rotorswarm.stats.connected", timeout=10000)
    assert "reconnecting" in page.locator("#conn").text_content()
    with ui_server(port, log=tmp_path / "ui2.log"):
        page.wait_for_function("rotorswarm.stats.connected", timeout=15000)
        m0 = page.evaluate("rotorswarm.stats.messages")
        page.wait_for_function(f"rotorswarm.stats.messages > {m0 + 10}", timeout=10000)
        assert page.locator("#conn").text_content() == "live"
    assert page.evaluate("rotorswarm.stats.reconnects") >= 1
    assert not errors, errors
