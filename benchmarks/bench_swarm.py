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

``--security``: instead, 16 agents at 50 Hz with the swarm's security on (mutual TLS on every link and
Zenoh access control, swarm/security.py, keys made for the run) against off, ``--repeat`` runs of each,
alternating (off, on, off, on, …) so that both see the same machine ([swarm-safety]).

Run: ``python benchmarks/bench_swarm.py [--security] [--repeat 2]`` (or ``make bench``).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from common import save
from rotorswarm.formation.case import grid_start
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.launch import SwarmProcesses, free_base_port, number_along_shape


def fly(n: int, duration: float, control_hz: float = 100.0, security: bool = False) -> dict:
    radius = max(1.2, 0.2 * n)
    spec = {"type": "circle", "center": [0, 0], "radius": radius}
    start = number_along_shape(spec, grid_start(n, 1.0, spacing=1.0))
    with tempfile.TemporaryDirectory() as tmp:
        cfg = SwarmConfig(
            n=n,
            shape=spec,
            altitude=1.0,
            start=start.tolist(),
            base_port=free_base_port(n),
            duration=duration,
            control_hz=control_hz,
            security=security,
            keys=str(Path(tmp) / "keys") if security else "",
        )
        if security:
            from rotorswarm.swarm.security import make_swarm_keys

            make_swarm_keys(cfg, Path(tmp) / "keys")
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
        "security": security,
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


def line(k: str, v: dict) -> str:
    return (
        f"- {k}: neighbour age p50 {v['age_ms_p50_median']:.2f} ms (median agent), p99 {v['age_ms_p99_worst']:.2f} ms "
        f"(worst agent); step p50 {v['step_ms_p50_median']:.2f} ms, p99 {v['step_ms_p99_worst']:.2f} ms; "
        f"missed deadlines {100 * v['missed_deadlines_worst']:.2f} % (worst agent); world late ticks "
        f"{v['world_late_ticks']}; formation {100 * (v['shape_error_m'] or np.nan):.1f} cm, balance "
        f"{100 * (v['balance_error'] or np.nan):.1f} %"
    )


def security(repeat: int = 2, n: int = 16, duration: float = 20.0) -> dict:
    """16 agents at 50 Hz, security off and on alternately, ``repeat`` runs each."""
    runs: dict[str, list[dict]] = {"off": [], "on": []}
    for _ in range(repeat):
        for mode in ("off", "on"):
            runs[mode].append(fly(n, duration, 50.0, security=mode == "on"))
    print("## swarm runtime, security off against on (bench_swarm.py --security)")
    for mode, vs in runs.items():
        for k, v in enumerate(vs):
            print(line(f"{n} agents, 50 Hz, security {mode}, run {k + 1}", v))
    med = {
        mode: {
            key: float(np.median([v[key] for v in vs]))
            for key in ("age_ms_p50_median", "age_ms_p99_worst", "missed_deadlines_worst", "step_ms_p50_median")
        }
        for mode, vs in runs.items()
    }
    for mode, m in med.items():
        print(
            f"- median over runs, security {mode}: age p50 {m['age_ms_p50_median']:.2f} ms, p99 "
            f"{m['age_ms_p99_worst']:.2f} ms; missed {100 * m['missed_deadlines_worst']:.2f} %; step p50 "
            f"{m['step_ms_p50_median']:.2f} ms"
        )
    out = {"runs": runs, "median": med}
    save("bench_swarm_security", out)
    return out


def main() -> dict:
    out = {f"agents_{n}_{hz:g}hz": fly(n, 20.0, hz) for n, hz in ((6, 100.0), (16, 50.0), (16, 100.0))}
    print("## swarm runtime (bench_swarm.py)")
    for k, v in out.items():
        print(line(k, v))
    save("bench_swarm", out)
    out["security"] = security(1)  # one run of each in `make bench`; --security --repeat N for more
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--security", action="store_true", help="16 agents with security off against on")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each with --security (default 2)")
    args = ap.parse_args()
    security(args.repeat) if args.security else main()
