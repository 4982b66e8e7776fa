"""Across hosts (issue #20, "Must show"): the world and each of 4 agents in a network namespace of its own,
every link through a user-space relay (swarm/netem.py: this kernel has no ``tc netem``) in a bridge
namespace that adds 30 ± 10 ms of one-way delay and 5 % loss, then cuts one agent off for 3 s.

Topology, made by the test and torn down after it: namespace ``<p>b`` holds the relay and one veth end
per process; process k (the world is 1, agent i is i + 2) sits in ``<p>k`` at 10.77.k.2 and listens there
on TCP and UDP port 7447; the others reach it at 10.77.k.1:7447, the relay's address in the bridge
namespace, which forwards to 10.77.k.2 after the delay (and drops 5 % of the UDP datagrams; a TCP chunk
waits a resend's 0.2 s instead). The swarm flies with ``transport = "tcp+udp"`` (the control streams on
UDP, best effort) and ``command_mode = "attitude"`` (the vehicles' autopilots close the attitude loop at
500 Hz next to them). Needs root and ``ip netns`` (CI runs as root); skipped otherwise.

Two tests share one flight (module fixture ``flight``):

* ``test_four_agents_fly_across_hosts_through_delay_loss_and_a_partition`` (in ``make test``, serial): no
  vehicle lost or tilted past 35°, every agent's streams up, the partitioned agent held by its autopilot
  and rejoining by itself, the others unaffected by the cut link (no hold, no descent), shape error < 5 cm before the cut and at the end, separation kept;
* ``test_across_hosts_the_formation_is_balanced_within_3_percent`` (in ``make test``, serial): the
  issue's balance bound, < 3 % before the cut and at the end. Until 2026-12-18 it held in 4 of 10 runs
  (1–2 cm of gap wander); it held in 21 of 23 once the world played each setpoint out at a fixed delay
  (swarm/playout.py) and each agent scheduled its observer's gain on the loop delay
  (control/delay_margin.py). One of the two failures, in CI, was a formation settled rotating and 54 %
  unbalanced: one agent was deaf to a neighbour all run (a declaration lost on a ``udp/`` link) and
  healed its ring around it while the others flew with it. Since 2026-12-18 an agent that does not hear
  a neighbour another agent hears dials again (swarm/hearing.py; docs/reliability.md, "Across hosts").

Until 2026-12-18 the control streams had a ``udp/``-only Zenoh session of their own, and one agent's
streams stayed deaf in most runs (a lost or reordered declaration is never resent on ``udp/``); now each
pair of processes has a ``tcp/`` and a ``udp/`` link in one session (docs/swarm.md, "Across hosts").
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from rotorswarm.formation.case import grid_start
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.launch import SwarmProcesses, number_along_shape
from rotorswarm.swarm.world import swarm_metrics
from test_faults import _record
from test_swarm_runtime import CIRCLE, RT_HZ, _finish, _wait_started

N = 4
PORT = 7447
DELAY = tuple(float(x) for x in os.environ.get("RS_DELAY", "0.02,0.04").split(","))  # 30 ± 10 ms one way
LOSS = float(os.environ.get("RS_LOSS", "0.05"))  # RS_DELAY=0.03,0.03 RS_LOSS=0: the control experiment
PARTITION_S = 3.0

pytestmark = [
    pytest.mark.serial,
    pytest.mark.skipif(
        os.geteuid() != 0 or shutil.which("ip") is None, reason="needs root and iproute2 (network namespaces)"
    ),
]


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


class Namespaces:
    """A private network of one namespace per process and a bridge namespace for the relay."""

    def __init__(self, n_procs: int) -> None:
        self.p = f"rs{os.getpid() % 100000}"
        self.bridge = f"{self.p}b"
        self.procs = [f"{self.p}n{k}" for k in range(1, n_procs + 1)]
        self.made: list[str] = []

    def up(self) -> None:
        _ip("netns", "add", self.bridge)
        self.made.append(self.bridge)
        _ip("-n", self.bridge, "link", "set", "lo", "up")
        for k, ns in enumerate(self.procs, start=1):
            _ip("netns", "add", ns)
            self.made.append(ns)
            inner, outer = f"{self.p}v{k}", f"{self.p}r{k}"
            _ip("link", "add", inner, "type", "veth", "peer", "name", outer)
            _ip("link", "set", inner, "netns", ns)
            _ip("link", "set", outer, "netns", self.bridge)
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "addr", "add", f"10.77.{k}.2/24", "dev", inner)
            _ip("-n", ns, "link", "set", inner, "up")
            _ip("-n", ns, "route", "add", "10.77.0.0/16", "via", f"10.77.{k}.1")
            _ip("-n", self.bridge, "addr", "add", f"10.77.{k}.1/24", "dev", outer)
            _ip("-n", self.bridge, "link", "set", outer, "up")

    def down(self) -> None:
        for ns in reversed(self.made):  # deleting a namespace deletes its veth ends
            subprocess.run(["ip", "netns", "delete", ns], capture_output=True)
        self.made.clear()

    def exec(self, ns: str) -> list[str]:
        return ["ip", "netns", "exec", ns]


@pytest.fixture(scope="module")
def network():
    net = Namespaces(N + 1)
    try:
        net.up()
    except subprocess.CalledProcessError as e:
        net.down()
        pytest.skip(f"network namespaces unavailable here: {e.stderr.decode(errors='replace').strip()}")
    yield net
    net.down()


def _index(name: str) -> int:
    return 1 if name == "world" else int(name.split("-")[1]) + 2


@pytest.fixture(scope="module")
def flight(network, tmp_path_factory):
    """Fly the world and 4 agents across the namespaces, through the relay, cutting agent 3 off for 3 s."""
    tmp_path = tmp_path_factory.mktemp("netns")
    names = ["world", *(f"agent-{i}" for i in range(N))]
    who = {"world": "world", **{f"agent-{i}": str(i) for i in range(N)}}
    routes = [
        {"proto": proto, "listen": [f"10.77.{k}.1", PORT], "target": [f"10.77.{k}.2", PORT], "tag": name}
        for name in names
        for k in [_index(name)]
        for proto in ("tcp", "udp")
    ]
    hosts = {f"10.77.{_index(name)}.2": name for name in names}
    (tmp_path / "routes.json").write_text(json.dumps({"routes": routes, "hosts": hosts}))
    control = tmp_path / "partition.json"
    control.write_text("{}")
    relay = subprocess.Popen(
        [
            *network.exec(network.bridge),
            sys.executable,
            "-m",
            "rotorswarm.swarm.netem",
            str(tmp_path / "routes.json"),
            "--delay",
            *map(str, DELAY),
            "--loss",
            str(LOSS),
            "--control",
            str(control),
            "--stats",
            str(tmp_path / "relay.json"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    sw = None
    try:
        assert relay.stdout is not None and relay.stdout.readline().strip() == "ready"
        start = number_along_shape(CIRCLE, grid_start(N, 1.0))
        cfg = SwarmConfig(
            n=N,
            shape=CIRCLE,
            altitude=1.0,
            start=start.tolist(),
            duration=45.0,
            control_hz=RT_HZ,
            command_mode="attitude",
            transport=os.environ.get("RS_TRANSPORT", "tcp+udp"),
            endpoints={who[name]: f"tcp/10.77.{_index(name)}.1:{PORT}" for name in names},
            listen={who[name]: f"tcp/10.77.{_index(name)}.2:{PORT}" for name in names},
        )
        sw = SwarmProcesses(cfg, tmp_path / "run", wrap=lambda name: network.exec(network.procs[_index(name) - 1]))
        sw.start()
        _wait_started(sw, timeout=90)
        time.sleep(25.0)  # formed through the impaired links
        cut = [time.time()]
        control.write_text(json.dumps({"partition": ["agent-3"]}))
        time.sleep(PARTITION_S)
        control.write_text("{}")
        cut.append(time.time())
        res, world = _finish(sw, 90)
    finally:
        if sw is not None:
            sw.stop(grace=3.0)
        relay.terminate()
        relay.wait(10)
    log = _record(sw)
    events = world["events"]
    # Vehicle 3's events from the cut on (world time ≈ 25 s; one in eight runs also had it held for a few
    # seconds at the start, its setpoints unheard: printed below, see docs/reliability.md).
    mine = [e for e in events if e["vehicle"] == 3 and e["t"] > 15.0]
    # The cut-off agent's vehicle is held by its autopilot; its first event, "descending", comes
    # command_timeout after the cut in the world's time (which a loaded machine lets slip behind the wall).
    t_cut = mine[0]["t"] - cfg.command_timeout if mine else float("nan")
    t_end = log["t"][-1]
    flying = np.ones(N, bool)
    out = {
        "cfg": cfg,
        "res": res,
        "world": world,
        "log": log,
        "events": events,
        "mine": mine,
        "cut_wall": cut,
        "relay": json.loads((tmp_path / "relay.json").read_text()),
        "logs": {i: (sw.run / "logs" / f"agent-{i}.log").read_text() for i in range(N)},
        "before": swarm_metrics(cfg, log, flying, since=t_cut - 5.0, until=t_cut - 0.2),
        "after": swarm_metrics(cfg, log, flying, since=t_end - 6.0),
    }
    print(
        "across hosts:",
        {
            k: {m: out[k][m] for m in ("shape_error_m", "balance_error", "min_separation_m")}
            for k in ("before", "after")
        },
        "round trips (ms):",
        world.get("round_trip_ms"),
        "events:",
        [(round(e["t"], 2), e["event"], e["vehicle"]) for e in events],
        "redials:",
        {i: res[f"agent-{i}"].get("reconnect_log") for i in range(N)},
        "neighbour messages:",
        [res[f"agent-{i}"].get("neighbour_messages") for i in range(N)],
    )
    return out


def _holds_during(text: str, start: float, end: float) -> list[str]:
    """The agent log's "holding" lines stamped (the log's local time of day) within [start, end]."""
    day = time.strftime("%Y-%m-%d", time.localtime(start))
    out = []
    for line in text.splitlines():
        if "holding" in line:
            stamp = time.mktime(time.strptime(f"{day} {line[:8]}", "%Y-%m-%d %H:%M:%S")) + float(line[8:12])
            if start <= stamp <= end:
                out.append(line)
    return out


def test_four_agents_fly_across_hosts_through_delay_loss_and_a_partition(flight):
    f = flight
    cfg, world, events, mine, log = f["cfg"], f["world"], f["events"], f["mine"], f["log"]
    counts = f["relay"]
    lost = sum(v for k, v in counts.items() if k.endswith(":lost"))
    sent = sum(v for k, v in counts.items() if k.endswith(":sent"))  # totals (":sent:<ip>" are per client)
    assert sent > 10_000 and 0.03 < lost / (lost + sent) < 0.07, counts  # the links really were lossy
    assert sum(v for k, v in counts.items() if k.endswith(":partitioned")) > 100, counts
    # Every agent's streams ran on UDP: each agent's host sent datagrams through the relay.
    for i in range(N):
        ip = f"10.77.{_index(f'agent-{i}')}.2"
        assert sum(v for k, v in counts.items() if k.endswith(f":sent:{ip}")) > 1000, (i, counts)

    why = {"events": events, "agent-3": f["logs"][3][-3000:]}
    assert not [e for e in events if e["event"] in ("flipped", "crashed", "left the flight area")], why
    assert world["flying"] == list(range(N)), why
    assert log["tilt"].max() < 35.0
    # The cut-off agent's vehicle was held by its autopilot, and the agent rejoined by itself, no restart.
    assert mine and mine[0]["event"] == "descending" and mine[-1]["event"] in ("resumed", "took off"), why
    assert "rejoined" in f["logs"][3] or mine[-1]["event"] == "resumed", why
    assert f["res"]["agent-3"]["reason"] == "the world ended the run", f["res"]["agent-3"]
    # A cut link to one agent stalls no other: while agent 3 was cut off, no other agent went
    # `sensor_timeout` (0.2 s) without its samples, and no other vehicle was held or landed. (Their round
    # trips are printed, not bounded: in the first seconds, until a pair's udp/ handshake has got through
    # the loss, its streams run on the tcp/ link and can stall 0.2 s; p99 87–235 ms over a run.)
    start, end = f["cut_wall"]
    for i in range(N - 1):
        held = _holds_during(f["logs"][i], start, end + 0.5)
        assert not held, (i, held)
    assert not [e for e in events if e["vehicle"] != 3 and e["t"] > 15.0], events
    # Through delay, jitter and loss the shape holds, before the cut and after the rejoin.
    for when in ("before", "after"):
        m = f[when]
        assert m["shape_error_m"] < 0.05, (when, m, why)
        assert m["min_separation_m"] >= cfg.min_separation - 0.05, (when, m)


def test_across_hosts_the_formation_is_balanced_within_3_percent(flight):
    # What holds it (docs/swarm.md, "Command modes"): each vehicle flies its setpoints a fixed delay after
    # their samples (the playout buffer, 80–84 ms through these links), and each agent has slowed its
    # observer for the loop delay it measured (to keep 60° of phase margin: 0.89 1/s at 100 ms).
    world, res = flight["world"], flight["res"]
    assert all(40.0 <= d <= 120.0 for d in world["playout_delay_ms"]), world["playout_delay_ms"]
    gains = [res[f"agent-{i}"]["observer_gain"] for i in range(N)]
    assert all(g < 5.0 for g in gains), gains
    for when in ("before", "after"):
        assert flight[when]["balance_error"] < 0.03, (when, flight[when])
