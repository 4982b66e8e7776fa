"""Take the page's mid-flight screenshot for docs/web.md: ``python docs/web_screenshot.py``.

Eight UAVs fly a drawn circle; a triangle is drawn and applied; the picture is taken while they move over.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from playwright.sync_api import sync_playwright

from rotorswarm.web.testing import draw_stroke, free_port, get_json, launch_chromium, ui_server

OUT = Path(__file__).resolve().parent / "images" / "web-midflight.png"


def main() -> None:
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    with ui_server(port, "--speed", "2"), sync_playwright() as p:
        browser = launch_chromium(p)
        page = browser.new_page(viewport={"width": 1040, "height": 960})
        page.goto(url + "/")
        page.wait_for_function("window.rotorswarm && rotorswarm.stats.connected")
        a = np.linspace(0, 2 * np.pi, 70)
        draw_stroke(page, np.column_stack([0.3 + 1.6 * np.cos(a), 0.2 + 1.6 * np.sin(a)]))
        page.wait_for_function("rotorswarm.fitted !== null")
        page.fill("#n", "8")
        page.click("#start")
        page.wait_for_function("rotorswarm.state && rotorswarm.state.converged", timeout=60000)
        tri = np.array([[0.0, 2.4], [2.3, -1.6], [-2.3, -1.6]])
        draw_stroke(page, np.vstack([np.linspace(tri[k], tri[(k + 1) % 3], 25) for k in range(3)]))
        page.wait_for_function("rotorswarm.fitted && rotorswarm.fitted.kind === 'triangle'")
        page.click("#apply")
        t0 = get_json(url + "/api/state")[1]["t"]
        while get_json(url + "/api/state")[1]["t"] < t0 + 2.5:
            time.sleep(0.05)
        OUT.parent.mkdir(exist_ok=True)
        page.screenshot(path=str(OUT))
        browser.close()
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
