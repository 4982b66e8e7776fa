"""What authenticated links cost (issue #20, item 2): message round trip over Zenoh on loopback with the
swarm's security (mutual TLS and access control by certificate name, :mod:`rotorswarm.swarm.security`)
against plain TCP, in the same run.

Two sessions in this process play the world and agent 0 on the control path: the world puts a 202-byte
message on ``sensor/0`` (the size of a SENSOR message), the agent answers each with 82 bytes on ``motor/0``
(a hexarotor's MOTOR message), express publishers as in the runtime. Three link set-ups — ``tcp`` (security off),
``tls`` (mutual TLS, no access control) and ``tls+acl`` (both: what ``security: true`` gives) — are
measured in interleaved blocks, so that the load of the machine falls on all three alike. Reported per
set-up: round-trip p50 / p99 (ms) and the CPU time of both sessions per round trip (µs).

Run: ``python benchmarks/bench_swarm_tls.py [--messages 2000]`` (a few seconds).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

from common import pct, save
from rotorswarm.swarm.security import access_control, identity, make_keys, roles
from rotorswarm.swarm.transport import key, open_session

SETUPS = ("tcp", "tls", "tls+acl")
SENSOR_BYTES, MOTOR_BYTES = 202, 82  # a SENSOR (21 floats) and a hexarotor MOTOR message
BLOCK = 100  # round trips per block; blocks of the set-ups alternate


class Pair:
    """A world and an agent-0 session linked by one set-up, answering pings."""

    def __init__(self, setup: str, port: int, keys: Path) -> None:
        scheme = "tcp" if setup == "tcp" else "tls"
        end = f"{scheme}/127.0.0.1:{port}"
        acl = setup == "tls+acl"
        tls = {
            who: None if setup == "tcp" else identity(keys, who, access_control("bench", 1, who) if acl else None)
            for who in ("world", "agent-0")
        }
        self.world = open_session(end, [], tls["world"])
        self.agent = open_session(None, [end], tls["agent-0"])
        self.got = threading.Event()
        motor_pub = self.agent.declare_publisher(key("bench", "motor", 0), express=True)
        answer = bytes(MOTOR_BYTES)
        self._subs = [
            self.agent.declare_subscriber(key("bench", "sensor", 0), lambda s: motor_pub.put(answer)),
            self.world.declare_subscriber(key("bench", "motor", 0), lambda s: self.got.set()),
        ]
        self.pub = self.world.declare_publisher(key("bench", "sensor", 0), express=True)
        self.ping = bytes(SENSOR_BYTES)

    def round_trip(self, timeout: float = 2.0) -> float | None:
        self.got.clear()
        t0 = time.perf_counter()
        self.pub.put(self.ping)
        if not self.got.wait(timeout):
            return None
        return time.perf_counter() - t0

    def warm_up(self, timeout: float = 15.0) -> None:
        end = time.monotonic() + timeout
        while self.round_trip(0.2) is None:
            if time.monotonic() > end:
                raise RuntimeError("the link did not come up")

    def close(self) -> None:
        self.agent.close()
        self.world.close()


def run(messages: int, base_port: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        keys = Path(tmp)
        make_keys(keys, roles(1), ["127.0.0.1"], swarm="bench")
        pairs = {s: Pair(s, base_port + k, keys) for k, s in enumerate(SETUPS)}
        try:
            for p in pairs.values():
                p.warm_up()
                for _ in range(50):
                    p.round_trip()
            rtt = {s: [] for s in SETUPS}
            cpu = dict.fromkeys(SETUPS, 0.0)
            lost = dict.fromkeys(SETUPS, 0)
            for _ in range(max(1, messages // BLOCK)):
                for s, p in pairs.items():
                    c0 = time.process_time()
                    for _ in range(BLOCK):
                        dt = p.round_trip()
                        if dt is None:
                            lost[s] += 1
                        else:
                            rtt[s].append(dt)
                    cpu[s] += time.process_time() - c0
        finally:
            for p in pairs.values():
                p.close()
    out = {}
    for s in SETUPS:
        n = len(rtt[s])
        out[s] = {
            "round_trips": n,
            "lost": lost[s],
            "rtt_ms_p50": 1e3 * pct(rtt[s], 50),
            "rtt_ms_p99": 1e3 * pct(rtt[s], 99),
            "cpu_us_per_round_trip": 1e6 * cpu[s] / max(1, n + lost[s]),
        }
    return out


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark (``argv``: its options; none under ``run_all``)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=2000, help="round trips per set-up (default 2000)")
    ap.add_argument("--base-port", type=int, default=7950, help="three consecutive free ports (default 7950)")
    args = ap.parse_args([] if argv is None else argv)
    t0 = time.monotonic()
    res = run(args.messages, args.base_port)
    print(f"{'set-up':10} {'round trips':>11} {'p50 ms':>8} {'p99 ms':>8} {'CPU µs/rt':>10}")
    for s, r in res.items():
        print(
            f"{s:10} {r['round_trips']:>11} {r['rtt_ms_p50']:>8.3f} {r['rtt_ms_p99']:>8.3f} "
            f"{r['cpu_us_per_round_trip']:>10.0f}" + (f"  ({r['lost']} lost)" if r["lost"] else "")
        )
    path = save("bench_swarm_tls", {"wall_s": time.monotonic() - t0, "setups": res})
    print(f"written {path}")


if __name__ == "__main__":
    main(sys.argv[1:])
