"""The formation across emulated links, in one process on simulated time (issue #20, "across hosts").

The real world (:class:`rotorswarm.swarm.world.World`: plant, wind, sensing, each vehicle's autopilot and
the setpoint playout buffer) and the real onboard nodes (:class:`rotorswarm.swarm.node.OnboardNode`) of a
4-agent circle in attitude mode, with the network replaced by emulated links: every message (sample,
setpoint, state) is delayed by a uniform draw from ``delay`` and lost with probability ``loss``, in order
within its flow (a datagram never overtakes the one before it on the same link, as in the netns relay,
``rotorswarm.swarm.netem``). An agent that finds two samples at once takes the newer (as the agent process
does); it answers 2 ms after a sample arrives. Nothing depends on the wall clock, so a run is repeatable,
and a condition is flown from several link seeds.

What it separates, which the netns test (tests/test_swarm_netns.py, six processes and a relay on a
2-core machine) cannot: the links' delay, jitter and loss, the playout buffer (``playout_delay``) and the
observer's gain scheduling (control/delay_margin.py), without the machine's load.

Reported per condition (means over the seeds): each vehicle's gap to the next along the circle, its
standard deviation (mm) for t > 15 s; the instantaneous balance ((largest − smallest gap)/mean gap), its
mean and 90th percentile; and the test's figures, the balance and shape errors over the windows 15–24.8 s
and 30–45 s (:func:`rotorswarm.swarm.world.swarm_metrics`), their largest.

Run: ``python benchmarks/link_study.py`` (6 conditions × 3 seeds, about 4 min on 2 cores), or
``python benchmarks/link_study.py --conditions playout scheduled --seeds 1 2 3 4 5``. Writes
``benchmarks/results/link_study.json``.
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import json
import logging
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rotorswarm.formation.case import grid_start
from rotorswarm.sim.clock import SimulatedClock
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.launch import number_along_shape
from rotorswarm.swarm.messages import Kind, Mode, decode, encode, state_body
from rotorswarm.swarm.node import OnboardNode
from rotorswarm.swarm.world import World, swarm_metrics

CIRCLE = {"type": "circle", "center": [0.0, 0.0], "radius": 1.2}  # the netns test's shape
N = 4
DURATION_S = 45.0
COMPUTE_S = 0.002  # an agent's answer leaves this long after its sample arrived
WINDOWS = ((15.0, 24.8), (30.0, 45.0))
STALL_UNTIL_S = 10.0


@dataclass(frozen=True)
class Condition:
    """One way of linking the processes: delay range (s, each way), loss, the world's playout delay, and the
    agents' observer: ``"scheduled"`` (on the loop delay), ``"nominal"`` (5 1/s throughout) or a fixed gain."""

    name: str
    delay: tuple[float, float]
    loss: float
    playout: float | str = "auto"
    observer: str | float = "scheduled"
    stall: float = 0.0  # the first STALL_UNTIL_S: each of agent 2's samples and setpoints held 0.2 s with this
    # probability, and every later one on its flow behind it (TCP's resend: its streams on a tcp/ link)


CONDITIONS = {
    c.name: c
    for c in (
        Condition("no-delay", (0.0, 0.0), 0.0),  # loopback-like
        Condition("fixed-30", (0.03, 0.03), 0.0),  # 30 ms each way, no jitter, no loss
        Condition("on-arrival", (0.02, 0.04), 0.05, 0.0, "nominal"),  # the netns links, as before 2026-12-18
        Condition("playout", (0.02, 0.04), 0.05, "auto", "nominal"),  # ... with the playout buffer
        Condition("scheduled", (0.02, 0.04), 0.05),  # ... and the observer's gain scheduled (the default)
        Condition("k10", (0.02, 0.04), 0.05, "auto", 10.0),  # ... with a faster observer instead
        Condition("stalls", (0.02, 0.04), 0.05, stall=0.05),  # ... agent 2's streams on TCP for 10 s
    )
}
DESCRIBED = {
    "no-delay": "no delay",
    "fixed-30": "30 ms fixed, no loss",
    "on-arrival": "20-40 ms, 5 % loss; on arrival, k = 5",
    "playout": "20-40 ms, 5 % loss; playout, k = 5",
    "scheduled": "20-40 ms, 5 % loss; playout, k scheduled",
    "k10": "20-40 ms, 5 % loss; playout, k = 10",
    "stalls": "... and agent 2's streams stalling 10 s",
}


class _Stub:
    """A Zenoh session and publisher stand-in: what the world puts on a sensor key goes to ``sink``."""

    def __init__(self, sink, key: str = "") -> None:
        self.sink, self.key = sink, key

    def declare_publisher(self, key: str, **_) -> _Stub:
        return _Stub(self.sink, key)

    def declare_subscriber(self, key: str, _callback, **__) -> _Stub:
        return _Stub(None, key)

    def put(self, data: bytes) -> None:
        if self.sink is not None:
            self.sink(self.key, data)

    def undeclare(self) -> None:
        pass

    def close(self) -> None:
        pass


def fly(cond: Condition, seed: int, duration: float = DURATION_S) -> dict:
    """One flight under ``cond``, links drawn from ``seed``; the figures of the module docstring."""
    rng = np.random.default_rng(seed)
    start = number_along_shape(CIRCLE, grid_start(N, 1.0))
    cfg = SwarmConfig(
        n=N,
        shape=CIRCLE,
        altitude=1.0,
        start=start.tolist(),
        duration=duration,
        control_hz=50.0,
        command_mode="attitude",
        playout_delay=cond.playout,
    )
    queue: list = []  # (arrival, order, kind, payload)
    last: dict[tuple, float] = {}  # flow → its last arrival: no overtaking within a flow
    order = itertools.count()

    def send(flow: tuple, t: float, kind: str, payload) -> None:
        if rng.uniform() < cond.loss:
            return
        hold = (
            0.2
            if flow[0] in ("sample", "setpoint") and flow[1] == 2 and t < STALL_UNTIL_S and rng.uniform() < cond.stall
            else 0.0
        )
        arrival = max(t + rng.uniform(*cond.delay) + hold, last.get(flow, -np.inf))
        last[flow] = arrival
        heapq.heappush(queue, (arrival, next(order), kind, payload))

    world: World | None = None

    def sink(key: str, data: bytes) -> None:
        if world is not None and "/sensor/" in key:
            i = int(key.rsplit("/", 1)[1])
            send(("sample", i), world.time, "sample", (i, data))

    log = logging.getLogger("link_study")
    log.propagate = False
    world = World(cfg, log, session=_Stub(sink))
    world.clock = SimulatedClock()
    nodes = [OnboardNode(cfg, i) for i in range(N)]
    for node in nodes:
        node.warm_up()
        if cond.observer != "scheduled":
            node._schedule_observer = lambda: None  # the observer's gain held
            if cond.observer != "nominal":
                node.stack.obs.set_force_gain(float(cond.observer))
                node.observer_gain = float(cond.observer)
    heard: list[dict] = [{} for _ in range(N)]  # agent → the newest state of each neighbour
    seq = [0] * N

    def deliver(t: float) -> None:
        samples = {}
        while queue and queue[0][0] <= t + 1e-12:
            _, _, kind, payload = heapq.heappop(queue)
            if kind == "sample":
                samples[payload[0]] = payload[1]  # two at once: the newer is taken
            elif kind == "state":
                j, to, msg = payload
                heard[to][j] = msg
            else:
                world.motors.push(payload)
        for i, data in samples.items():
            msg, node = decode(data), nodes[i]
            if node.law_tick:
                seq[i] += 1
                body = state_body(msg.body[0:3], msg.body[3:6], Mode.FLYING)
                state = decode(encode(Kind.STATE, i, seq[i], msg.stamp, 0.0, 100 + i, body))
                for j in cfg.links(i):
                    send(("state", i, j), t + COMPUTE_S, "state", (i, j, state))
            setpoint, _ = node.step(msg.stamp, msg.body, heard[i])
            if setpoint is not None:
                seq[i] += 1
                data = encode(Kind.SETPOINT, i, seq[i], msg.stamp, 0.0, 100 + i, setpoint)
                send(("setpoint", i), t + COMPUTE_S, "setpoint", data)

    name, hz, inner = world.fast_loops[-1]
    assert name == "autopilot"

    def inner_and_links(t: float) -> None:
        deliver(t)
        inner(t)

    world.fast_loops[-1] = (name, hz, inner_and_links)
    res = world.run(duration)
    world.close()
    t, P = res.log["t"], res.log["position"]
    keep = t > 15.0
    ang = np.arctan2(P[keep][:, :, 1], P[keep][:, :, 0])
    a = np.unwrap(ang[:, np.argsort(ang[-1])], axis=0)
    gaps = np.diff(np.concatenate([a, a[:, :1] + 2 * np.pi], axis=1), axis=1) % (2 * np.pi)
    gaps *= np.hypot(P[keep][:, :, 0], P[keep][:, :, 1]).mean()
    inst = np.ptp(gaps, axis=1) / gaps.mean(axis=1)
    flying = np.ones(N, bool)
    windows = [swarm_metrics(cfg, res.log, flying, since=lo, until=hi) for lo, hi in WINDOWS if hi <= duration]
    return {
        "condition": cond.name,
        "seed": seed,
        "gap_std_mm": float(1000 * gaps.std(axis=0).mean()),
        "balance_mean": float(inst.mean()),
        "balance_p90": float(np.quantile(inst, 0.9)),
        "window_balance_max": max(w["balance_error"] for w in windows),
        "window_shape_max_m": max(w["shape_error_m"] for w in windows),
        "playout_ms": (1000 * world.playout.delay).round(1).tolist(),
        "observer_gain": [round(nd.observer_gain, 3) for nd in nodes],
        "highest_m": float(P[:, :, 2].max()),
        "events": [(round(e["t"], 2), e["event"], e["vehicle"]) for e in world.events],
    }


def _fly(args: tuple[str, int]) -> dict:
    return fly(CONDITIONS[args[0]], args[1])


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--conditions", nargs="+", choices=list(CONDITIONS), default=list(CONDITIONS), metavar="NAME")
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "link_study.json"))
    a = ap.parse_args(argv)
    jobs = [(c, s) for c in a.conditions for s in a.seeds]
    t0 = time.time()
    rows = []
    with ProcessPoolExecutor(a.workers) as pool:
        for k, row in enumerate(pool.map(_fly, jobs), 1):
            rows.append(row)
            print(
                f"[{k}/{len(jobs)}, {time.time() - t0:.0f} s] {row['condition']}, seed {row['seed']}: "
                f"balance {100 * row['balance_mean']:.2f} %, gaps ±{row['gap_std_mm']:.1f} mm",
                flush=True,
            )
    print(f"\n# link study, {time.strftime('%Y-%m-%d')}, {len(a.seeds)} seeds each (means; window figures: largest)")
    print(
        f"{'condition':<44} {'gap std mm':>10} {'balance %':>9} {'p90 %':>6} {'win bal %':>9} {'win shape cm':>12}  k"
    )
    for c in a.conditions:
        mine = [r for r in rows if r["condition"] == c]
        print(
            f"{DESCRIBED[c]:<44} {np.mean([r['gap_std_mm'] for r in mine]):>10.1f} "
            f"{100 * np.mean([r['balance_mean'] for r in mine]):>9.2f} {100 * np.mean([r['balance_p90'] for r in mine]):>6.2f} "
            f"{100 * max(r['window_balance_max'] for r in mine):>9.2f} {100 * max(r['window_shape_max_m'] for r in mine):>12.1f}  "
            f"{sorted({k for r in mine for k in r['observer_gain']})}"
        )
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps({"date": time.strftime("%Y-%m-%d"), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
