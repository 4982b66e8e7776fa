"""Zenoh transport for the swarm runtime: sessions on explicit endpoints, key expressions, and a
non-blocking inbox (with optional loss and delay injection).

Topology. Every process is a Zenoh *peer* that listens on its own endpoint and connects to the
endpoints of the processes it must talk to; multicast scouting and gossip are off, so nothing is
discovered and nothing is routed through third parties: a link exists only where the configuration asks
for it. An agent links to the world (its sensors and motors) and to its graph neighbours — on the cycle,
the agents within ``reach`` places (``reach = 2``: second neighbours, so that the ring heals around a
lost agent); on 3D shapes (complete graph) to every agent. The operator links to everyone.

Key expressions (``<swarm>`` is the configuration's ``name``):

=================================  ==================  =========================================
key                                from → to           payload
=================================  ==================  =========================================
``rs/<swarm>/sensor/<i>``          world → agent i     SENSOR (binary, :mod:`.messages`)
``rs/<swarm>/state/<i>``           agent i → links     STATE (binary)
``rs/<swarm>/motor/<i>``           agent i → world     MOTOR (binary)
``rs/<swarm>/control``             world → everyone    CONTROL (binary): start, stop
``rs/<swarm>/operator/command``    operator → agents   JSON command (:mod:`.operator`)
``rs/<swarm>/status/<who>``        everyone → operator JSON status and refusals
=================================  ==================  =========================================
"""

from __future__ import annotations

import heapq
import json
import threading
import time
from collections.abc import Callable, Iterable

import numpy as np

from rotorswarm.swarm.messages import Message, MessageError, decode


def key(swarm: str, *parts: object) -> str:
    return "/".join(["rs", swarm, *map(str, parts)])


def open_session(listen: str | None, connect: Iterable[str]):
    """A Zenoh peer on explicit endpoints: no multicast scouting, no gossip."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([listen] if listen else []))
    conf.insert_json5("connect/endpoints", json.dumps(sorted(set(connect))))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    # Fail at once if our own port is taken (e.g. a second agent with the same id).
    conf.insert_json5("listen/exit_on_failure", "true")
    return zenoh.open(conf)


def payload_bytes(sample) -> bytes:
    return sample.payload.to_bytes()


class Inbox:
    """The newest message from each sender, filled by Zenoh's callback thread, read without blocking.

    ``loss`` drops each arriving message with that probability; ``delay = (lo, hi)`` holds it back for a
    uniform random time before it becomes visible: the fault injection of [swarm] 5. Rejected messages
    (bad schema, unknown sender) are counted per reason and passed to ``on_reject``.
    """

    def __init__(
        self,
        accept: Callable[[Message], str | None] | None = None,
        loss: float = 0.0,
        delay: tuple[float, float] = (0.0, 0.0),
        seed: int = 0,
        on_reject: Callable[[str], None] | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.accept = accept
        self.loss = loss
        self.delay = delay
        self.rng = np.random.default_rng(seed)
        self.on_reject = on_reject
        self.clock = clock
        self.latest: dict[int, tuple[Message, float]] = {}  # sender → (message, wall time it became visible)
        self.rejected: dict[str, int] = {}
        self.received = 0
        self.dropped = 0
        self.ages: list[float] = []  # wall-clock age (s) of each message when it became visible
        self._pending: list[tuple[float, int, Message]] = []
        self._count = 0
        self._lock = threading.RLock()
        self.changed = threading.Condition(self._lock)

    def __call__(self, sample) -> None:
        self.push(payload_bytes(sample))

    def push(self, data: bytes) -> None:
        try:
            msg = decode(data)
        except MessageError as e:
            self._reject(str(e))
            return
        if self.accept is not None:
            why = self.accept(msg)
            if why:
                self._reject(why)
                return
        now = self.clock()
        with self._lock:
            self.received += 1
            if self.loss > 0 and self.rng.random() < self.loss:
                self.dropped += 1
                return
            if self.delay[1] > 0:
                release = now + self.rng.uniform(*self.delay)
                self._count += 1
                heapq.heappush(self._pending, (release, self._count, msg))
                return
            self._store(msg, now)

    def _store(self, msg: Message, now: float) -> None:
        old = self.latest.get(msg.sender)
        if old is not None and old[0].nonce == msg.nonce and msg.seq < old[0].seq:
            return  # an older message overtaken by a newer one (reordering by the delay)
        self.latest[msg.sender] = (msg, now)
        self.ages.append(now - msg.sent)
        self.changed.notify_all()

    def _reject(self, why: str) -> None:
        with self._lock:
            first = why not in self.rejected
            self.rejected[why] = self.rejected.get(why, 0) + 1
        if first and self.on_reject is not None:
            self.on_reject(why)

    def poll(self) -> None:
        """Make the delayed messages whose time has come visible."""
        if not self._pending:
            return
        now = self.clock()
        with self._lock:
            while self._pending and self._pending[0][0] <= now:
                _, _, msg = heapq.heappop(self._pending)
                self._store(msg, now)

    def get(self, sender: int) -> tuple[Message, float] | None:
        self.poll()
        return self.latest.get(sender)

    def forget(self, sender: int) -> None:
        with self._lock:
            self.latest.pop(sender, None)

    def wait(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Block until ``predicate()`` holds or ``timeout`` passes (lock-step mode only)."""
        end = time.monotonic() + timeout
        with self._lock:
            while not predicate():
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self.changed.wait(left)
            return True
