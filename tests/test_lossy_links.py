"""The control streams through a lossy, delaying link (issue #20, item 6): two Zenoh peers on loopback,
their links relayed by ``python -m rotorswarm.swarm.netem`` (20–40 ms one way, 5 % of UDP datagrams lost,
5 % of TCP chunks held 0.2 s as a resend), with the swarm's ``tcp+udp`` sessions (:func:`open_session`
on a ``tcp/`` and a ``udp/`` endpoint: one session, two links).

Both directions must deliver the streams, in every trial: on ``udp/`` links alone a lost or reordered
declaration is never sent again, and one start in three left a direction deaf for good (docs/swarm.md,
"Across hosts"); with the ``tcp/`` link beside it, declarations cannot be lost. And the streams must run
on the ``udp/`` link, where a lost packet is skipped: a gap in a stream stays short (no 0.2 s resend
stall once both links are up)."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import time

import pytest

from rotorswarm.swarm.transport import open_session, stream_publisher
from rotorswarm.web.testing import free_port

pytestmark = pytest.mark.serial

TRIALS = 3
FLIGHT_S = 8.0
RATE_HZ = 50.0


def _trial(tmp_path, seed: int) -> dict:
    target, relayed = free_port(), free_port()
    routes = [
        {"proto": p, "listen": ["127.0.0.1", relayed], "target": ["127.0.0.1", target], "tag": "a"}
        for p in ("tcp", "udp")
    ]
    (tmp_path / "routes.json").write_text(json.dumps(routes))
    stats = tmp_path / f"relay{seed}.json"
    relay = subprocess.Popen(
        [sys.executable, "-m", "rotorswarm.swarm.netem", str(tmp_path / "routes.json"), "--delay", "0.02", "0.04"]
        + ["--loss", "0.05", "--seed", str(seed), "--stats", str(stats)],
        stdout=subprocess.PIPE,
        text=True,
    )
    a = b = None
    got: dict[str, list[float]] = {"a": [], "b": []}
    try:
        assert relay.stdout is not None and relay.stdout.readline().strip() == "ready"
        a = open_session([f"tcp/127.0.0.1:{target}", f"udp/127.0.0.1:{target}"], [])
        b = open_session([], [f"tcp/127.0.0.1:{relayed}", f"udp/127.0.0.1:{relayed}"])
        t0 = time.monotonic()
        subs = [
            a.declare_subscriber("t/b", lambda s: got["a"].append(time.monotonic() - t0)),
            b.declare_subscriber("t/a", lambda s: got["b"].append(time.monotonic() - t0)),
        ]
        pub_a, pub_b = stream_publisher(a, "t/a"), stream_publisher(b, "t/b")
        while time.monotonic() - t0 < FLIGHT_S:
            pub_a.put(b"a")
            pub_b.put(b"b")
            time.sleep(1.0 / RATE_HZ)
        for s in subs:
            s.undeclare()
    finally:
        for s in (a, b):
            if s is not None:
                s.close()
        relay.terminate()
        relay.wait(10)
    return {"got": got, "relay": json.loads(stats.read_text())}


def test_the_streams_reach_both_ways_through_a_lossy_link_on_udp(tmp_path):
    sent_each = FLIGHT_S * RATE_HZ
    for seed in range(TRIALS):
        out = _trial(tmp_path, seed)
        relay = out["relay"]
        lost = sum(v for k, v in relay.items() if k.endswith(":lost"))
        assert lost > 0, relay  # the link really lost datagrams
        for side, times in out["got"].items():
            late = [t for t in times if t > 3.0]  # after the links are up
            gaps = [y - x for x, y in itertools.pairwise(late)]
            # Nearly every message arrives (5 % are lost; a loaded machine sends a little less often) …
            assert len(times) > 0.6 * sent_each, (seed, side, len(times), relay)
            # … and none waits for a resend: a lost datagram costs one period, not a TCP stall of 0.2 s.
            assert gaps and max(gaps) < 0.18, (seed, side, max(gaps, default=None), relay)
        udp = sum(v for k, v in relay.items() if k.endswith(":sent"))  # UDP datagrams (TCP counts chunks)
        assert udp > 0.8 * 2 * (FLIGHT_S - 3.0) * RATE_HZ, relay  # the streams ran on the udp/ link


def test_an_agent_whose_commands_are_not_flown_dials_again():
    """transport = "tcp+udp": an agent that has sent commands for RECONNECT_AFTER_S while its samples say
    the world flies none of them (or that has had no sample for DEAF_AFTER_S) closes its Zenoh session and
    opens a new one, declarations and all; then waits twice as long before the next."""
    import logging

    import numpy as np

    from rotorswarm.formation.case import grid_start
    from rotorswarm.swarm.agent import DEAF_AFTER_S, RECONNECT_AFTER_S, Agent
    from rotorswarm.swarm.config import SwarmConfig
    from rotorswarm.swarm.launch import free_base_port

    shape = {"type": "circle", "center": [0, 0], "radius": 1.0}
    cfg = SwarmConfig(
        n=3, shape=shape, start=grid_start(3, 1.0).tolist(), base_port=free_base_port(3), transport="tcp+udp"
    )
    agent = Agent(cfg, 1, logging.getLogger("test-agent"))
    try:
        first = agent.session
        now = agent._connected_at
        agent._check_link(now + 0.5 * DEAF_AFTER_S)
        assert agent.reconnects == 0  # nothing is wrong yet
        agent._send_motor(0.0, np.zeros(6))  # commanding, and no sample says these are flown
        t = agent._commanding_since
        agent._last_command_at = t + RECONNECT_AFTER_S + 0.1  # still commanding
        agent._sample_at = agent._flown_at = t  # samples come, none with our command flown
        agent._check_link(t + RECONNECT_AFTER_S + 0.2)
        assert agent.reconnects == 1 and agent.session is not first
        assert agent._reconnect_ok_at == pytest.approx(t + RECONNECT_AFTER_S + 0.2 + RECONNECT_AFTER_S)
        agent._check_link(t + RECONNECT_AFTER_S + 1.0)  # within the back-off: no second dial
        assert agent.reconnects == 1
        late = agent._connected_at + DEAF_AFTER_S + 2 * RECONNECT_AFTER_S + 0.1  # no sample, past the back-off
        agent._check_link(late)
        assert agent.reconnects == 1  # … but the world has not started: no sample is due
        agent.world_nonce = 7
        agent._check_link(late)
        assert agent.reconnects == 2
        # Once the world has started, its silence counts from the start, not from before it: an agent that
        # had waited a minute for it does not dial again at once.
        agent._world_at = agent._sample_at = late + 60.0
        agent._reconnect_ok_at = 0.0
        agent._check_link(late + 60.0 + 0.5 * DEAF_AFTER_S)
        assert agent.reconnects == 2
        agent._check_link(late + 60.0 + DEAF_AFTER_S + 0.1)
        assert agent.reconnects == 3
    finally:
        agent.close()


def test_a_session_that_will_not_close_is_not_waited_for():
    """A process being stopped does not hang on its Zenoh session's close (a TCP close can linger)."""
    import threading

    from rotorswarm.swarm.transport import close_session

    release = threading.Event()

    class Stuck:
        def close(self) -> None:
            release.wait(30.0)

    t0 = time.monotonic()
    assert close_session(Stuck(), timeout=0.2) is False
    assert time.monotonic() - t0 < 1.0
    release.set()

    class Fine:
        closed = False

        def close(self) -> None:
            Fine.closed = True

    assert close_session(Fine(), timeout=1.0) is True and Fine.closed


def test_a_session_waits_for_its_peers_reliable_link_before_anything_is_declared():
    """open_session's wait (transport.await_reliable_links) on a session whose links come up one by one: a peer
    linked on udp/ only is waited for until its tcp/ link is there (declarations then go on tcp/), a session
    with no link at all is not held past FIRST_LINK_WAIT_S, and a tcp/ link that never comes is given up at the
    timeout (False). The CI run of 2026-12-25 lost one direction for good in this file's first test (b heard
    nothing in 8 s): its transport had opened on the udp/ link and its subscriber was declared there."""
    from types import SimpleNamespace

    import zenoh

    from rotorswarm.swarm.transport import FIRST_LINK_WAIT_S, await_reliable_links

    udp = SimpleNamespace(zid="peer-1", reliability=zenoh.Reliability.BEST_EFFORT)
    tcp = SimpleNamespace(zid="peer-1", reliability=zenoh.Reliability.RELIABLE)

    class Session:
        def __init__(self, plan):
            self.plan, self.calls = plan, 0
            self.info = SimpleNamespace(links=self.links)

        def links(self):
            self.calls += 1
            return self.plan(self.calls)

    late_tcp = Session(lambda k: [udp] if k < 20 else [udp, tcp])
    assert await_reliable_links(late_tcp, timeout=5.0) and late_tcp.calls == 20
    t0 = time.monotonic()
    assert await_reliable_links(Session(lambda k: []), timeout=5.0)  # nobody up: not held
    assert time.monotonic() - t0 < FIRST_LINK_WAIT_S + 0.5
    t0 = time.monotonic()
    assert not await_reliable_links(Session(lambda k: [udp]), timeout=0.3)
    assert 0.3 <= time.monotonic() - t0 < 1.0
