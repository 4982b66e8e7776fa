"""The draw-and-fly page with many UAVs (issue [web]): WebSocket update rate and page frame rate.

The server (``rotorswarm ui``, the full vehicle simulation in real time) flies a circle; headless Chromium
(Debian's, through Playwright) shows the page. Over a 20 s window after the formation has started, the
page's own counters give: WebSocket messages per second, frames per second (requestAnimationFrame), the
p50/p99 frame interval and the p50/p99 time to draw one frame, and the server's simulation speed.

Baseline in the same run: 6 UAVs. Headless Chromium renders in software (no GPU here), so a desktop
browser with a GPU draws faster than this.

Run: ``python benchmarks/bench_web.py`` (or ``make bench``).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from common import pct, save
from rotorswarm.web.testing import free_port, get_json, launch_chromium, ui_server

WINDOW_S = 20.0


def measure(n: int, browser) -> dict:
    radius = max(1.2, 0.1 * n)  # 0.63 m between neighbours at 100
    area = ["--area", "-12", "-12", "0.2", "12", "12", "4"]
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    with tempfile.TemporaryDirectory() as tmp, ui_server(port, *area, log=Path(tmp) / "ui.log"):
        page = browser.new_page(viewport={"width": 1100, "height": 1000})
        page.goto(url + "/")
        page.wait_for_function("window.rotorswarm && rotorswarm.stats.connected", timeout=15000)
        spec = {"type": "circle", "center": [0, 0], "radius": radius}
        code, body = get_json(url + "/api/start", {"shape": spec, "n": n, "altitude": 1.5})
        assert code == 200, body
        time.sleep(5.0)  # the first frames with N UAVs, compiled kernels warm
        t_sim0 = get_json(url + "/api/state")[1]["t"]
        wall0 = time.monotonic()
        page.evaluate("rotorswarm.stats.frameT.length = 0; rotorswarm.stats.msgT.length = 0;")
        page.evaluate("rotorswarm.stats.drawMs.length = 0")
        m0, f0 = page.evaluate("[rotorswarm.stats.messages, rotorswarm.stats.frames]")
        time.sleep(WINDOW_S)
        m1, f1 = page.evaluate("[rotorswarm.stats.messages, rotorswarm.stats.frames]")
        wall = time.monotonic() - wall0
        stats = page.evaluate("({f: rotorswarm.stats.frameT, d: rotorswarm.stats.drawMs, m: rotorswarm.stats.msgT})")
        state = get_json(url + "/api/state")[1]
        page.close()
    frame_dt = np.diff(stats["f"])
    msg_dt = np.diff(stats["m"])
    return {
        "uavs": n,
        "ws_updates_per_s": (m1 - m0) / wall,
        "message_interval_ms_p50": pct(msg_dt, 50),
        "message_interval_ms_p99": pct(msg_dt, 99),
        "frames_per_s": (f1 - f0) / wall,
        "frame_interval_ms_p50": pct(frame_dt, 50),
        "frame_interval_ms_p99": pct(frame_dt, 99),
        "draw_ms_p50": pct(stats["d"], 50),
        "draw_ms_p99": pct(stats["d"], 99),
        "sim_realtime_factor": (state["t"] - t_sim0) / wall,
        "shape_error_m": state.get("shape_error_m"),
    }


def main() -> dict:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = launch_chromium(p)
        out = {f"uavs_{n}": measure(n, browser) for n in (6, 100)}
        browser.close()
    print("## draw-and-fly page (bench_web.py)")
    for k, v in out.items():
        print(
            f"- {k}: WebSocket {v['ws_updates_per_s']:.1f} updates/s (interval p50 {v['message_interval_ms_p50']:.1f} ms, "
            f"p99 {v['message_interval_ms_p99']:.1f} ms); page {v['frames_per_s']:.1f} fps (frame interval p50 "
            f"{v['frame_interval_ms_p50']:.1f} ms, p99 {v['frame_interval_ms_p99']:.1f} ms; draw p50 {v['draw_ms_p50']:.2f} ms, "
            f"p99 {v['draw_ms_p99']:.2f} ms); simulation {v['sim_realtime_factor']:.2f} × real time"
        )
    a, b = out["uavs_100"], out["uavs_6"]
    print(
        f"- ratio 100/6 UAVs: draw time p50 × {a['draw_ms_p50'] / b['draw_ms_p50']:.1f}, fps × {a['frames_per_s'] / b['frames_per_s']:.2f}"
    )
    save("bench_web", out)
    return out


if __name__ == "__main__":
    main()
