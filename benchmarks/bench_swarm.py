"""Swarm runtime on this machine (issue [swarm]): one process per UAV over Zenoh on loopback, real time.

16 agents and a world (17 processes on 2 cores) fly a circle for 20 s. Each agent runs the stack of
chapter 5 — attitude control and observer at 100 Hz, the balancing law and velocity MPC at 50 Hz — on each
sensor sample, and sends its state to its ring neighbours at 50 Hz. Reported:

* neighbour-message age (wall clock from the sender's ``put`` to the receiver's inbox): the median of the
  agents' p50 and the worst agent's p99;
* control deadlines: a step misses its deadline when its command leaves more than one control period
  (10 ms) after the world sent the sample; the worst agent's fraction;
* the world's late ticks (control instants it reached more than 20 ms behind the wall clock).

Baseline in the same run: 6 agents (the integration tests' swarm), to show the scaling.

Run: ``python benchmarks/bench_swarm.py`` (or ``make bench``).
"""

from __future__ import annotations

import tempfile
import time

import numpy as np

from common import save
from rotorswarm.formation.case import grid_start
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.launch import SwarmProcesses, free_base_port, number_along_shape


def fly(n: int, duration: float, control_hz: float = 100.0) -> dict:
    radius = max(1.2, 0.2 * n)
    spec = {"type": "circle", "center": [0, 0], "radius": radius}
    start = number_along_shape(spec, grid_start(n, 1.0, spacing=1.0))
    cfg = SwarmConfig(
        n=n,
        shape=spec,
        altitude=1.0,
        start=start.tolist(),
        base_port=free_base_port(n),
        duration=duration,
        control_hz=control_hz,
    )
    with tempfile.TemporaryDirectory() as tmp:
        sw = SwarmProcesses(cfg, tmp)
        t0 = time.monotonic()
        sw.start()
        code = sw.wait_world(duration + 120)
        sw.stop()
        wall = time.monotonic() - t0
        res = sw.results()
    agents = [res[f"agent-{i}"] for i in range(n) if f"agent-{i}" in res]
    ages = [a["neighbour_age_ms"] for a in agents if a["neighbour_age_ms"]]
    world = res.get("world", {})
    return {
        "agents": n,
        "control_hz": control_hz,
        "world_exit": code,
        "wall_s": wall,
        "age_ms_p50_median": float(np.median([a["p50"] for a in ages])),
        "age_ms_p99_worst": float(max(a["p99"] for a in ages)),
        "step_ms_p50_median": float(np.median([a["step_ms"]["p50"] for a in agents])),
        "step_ms_p99_worst": float(max(a["step_ms"]["p99"] for a in agents)),
        "missed_deadlines_worst": float(max(a["missed_fraction"] for a in agents)),
        "skipped_samples_total": int(sum(a["skipped_samples"] for a in agents)),
        "world_late_ticks": world.get("late_ticks"),
        "shape_error_m": world.get("shape_error_m"),
        "balance_error": world.get("balance_error"),
    }


def main() -> dict:
    out = {f"agents_{n}_{hz:g}hz": fly(n, 20.0, hz) for n, hz in ((6, 100.0), (16, 50.0), (16, 100.0))}
    print("## swarm runtime (bench_swarm.py)")
    for k, v in out.items():
        print(
            f"- {k}: neighbour age p50 {v['age_ms_p50_median']:.2f} ms (median agent), p99 {v['age_ms_p99_worst']:.2f} ms "
            f"(worst agent); step p50 {v['step_ms_p50_median']:.2f} ms, p99 {v['step_ms_p99_worst']:.2f} ms; "
            f"missed deadlines {100 * v['missed_deadlines_worst']:.2f} % (worst agent); world late ticks "
            f"{v['world_late_ticks']}; formation {100 * (v['shape_error_m'] or np.nan):.1f} cm, balance "
            f"{100 * (v['balance_error'] or np.nan):.1f} %"
        )
    save("bench_swarm", out)
    return out


if __name__ == "__main__":
    main()
