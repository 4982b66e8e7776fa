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
