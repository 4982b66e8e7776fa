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
import logging
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from rotorswarm.swarm.messages import MAX_MESSAGE_BYTES, Message, MessageError, ReplayWindow, decode
from rotorswarm.swarm.security import TlsIdentity

MAX_REASONS = 64  # distinct rejection texts kept per inbox; beyond, a text is counted under its category
INTERNAL_ERROR = "internal error in a message handler"


def key(swarm: str, *parts: object) -> str:
    return "/".join(["rs", swarm, *map(str, parts)])


def open_session(listen: str | Iterable[str] | None, connect: Iterable[str], tls: TlsIdentity | None = None):
    """A Zenoh peer on explicit endpoints: no multicast scouting, no gossip.

    ``listen`` is one endpoint or several. With ``udp/`` endpoints beside the ``tcp/`` ones (the swarm's
    ``transport = "tcp+udp"``) a peer's transport has two links: Zenoh sends the best-effort messages (the
    control streams, :func:`stream_publisher`) on the ``udp/`` link and everything reliable — declarations
    included — on the ``tcp/`` one. (On ``udp/`` links alone, a lost or reordered declaration is never sent
    again: seen here through 5 % loss, one run in three had a peer's subscription, or the key expression it
    refers to, never reach the publisher, which then never sent it anything.)

    With ``tls`` (:func:`rotorswarm.swarm.security.session_security`), its links are Zenoh's mutual-TLS
    links (the endpoints must be ``tls/...``) and Zenoh's access control decides, by the peers' certificate
    names, what each peer may put and subscribe to (:mod:`rotorswarm.swarm.security`).
    """
    import zenoh

    listen = [listen] if isinstance(listen, str) else list(listen or [])
    connect = sorted(set(connect))
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    if any(e.startswith("udp/") for e in [*listen, *connect]):
        conf.insert_json5("transport/unicast/max_links", "2")  # a tcp/ and a udp/ link per peer
        # A lost handshake datagram is tried again soon (the default waits 1, 2, then 4 s).
        conf.insert_json5(
            "connect/retry", '{"period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 2}'
        )
        # A handshake that lost a datagram is given up after 1 s, on both sides, instead of 10 s (a
        # half-open one kept a peer's retries from getting through: agents joined a minute late).
        conf.insert_json5("transport/unicast/accept_timeout", "1000")
        conf.insert_json5("transport/unicast/open_timeout", "1000")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    # Fail at once if our own port is taken (e.g. a second agent with the same id).
    conf.insert_json5("listen/exit_on_failure", "true")
    for item, value in tls.zenoh_items() if tls is not None else ():
        conf.insert_json5(item, value)
    session = zenoh.open(conf)
    if any(e.startswith("udp/") for e in connect) and any(e.startswith("tcp/") for e in connect):
        await_reliable_links(session)
    return session


RELIABLE_LINK_WAIT_S = 1.0  # s: how long open_session waits for a linked peer's tcp/ link beside its udp/ one
FIRST_LINK_WAIT_S = 0.3  # s: ... and for a first link at all (peers that are not up are not waited for)


def await_reliable_links(session, timeout: float = RELIABLE_LINK_WAIT_S) -> bool:
    """Wait until every peer ``session`` has a link to also has a reliable (``tcp/``) one, at most ``timeout``.

    A peer's transport opens on whichever of its links comes up first, and what is declared while the
    ``udp/`` link is its only one goes out on it: sent once, and through a lossy link sometimes never
    delivered (a subscriber its publisher never hears of, so one direction stays deaf for good: one trial in
    about thirty through 5 % loss, tests/test_lossy_links.py). The caller declares its subscribers right after
    :func:`open_session`; waiting here for the ``tcp/`` link puts those declarations on it. With no link at
    all after ``FIRST_LINK_WAIT_S`` nothing more is waited for (the peers may not be up yet); True if every
    linked peer had its reliable link in time."""
    import zenoh

    start = time.monotonic()
    while True:
        peers: dict[str, bool] = {}
        for link in session.info.links():
            key = str(link.zid)
            peers[key] = peers.get(key, False) or link.reliability == zenoh.Reliability.RELIABLE
        if peers and all(peers.values()):
            return True
        waited = time.monotonic() - start
        if waited >= timeout or (not peers and waited >= min(timeout, FIRST_LINK_WAIT_S)):
            return not peers
        time.sleep(0.01)


CLOSE_TIMEOUT_S = 1.5  # s: a process does not wait longer than this for its Zenoh session to close


def close_session(session, timeout: float = CLOSE_TIMEOUT_S, log: logging.Logger | None = None) -> bool:
    """Close ``session`` within ``timeout`` seconds; False (and a warning) if it had not closed by then.

    A link close can block (a TCP close with unsent data lingers): a process that is being stopped must
    still write its record and exit, so the close runs in a daemon thread and is not waited for longer."""

    def close() -> None:
        try:
            session.close()
        except Exception:  # closing a session whose peers are gone
            pass

    worker = threading.Thread(target=close, name="zenoh-close", daemon=True)
    worker.start()
    worker.join(timeout)
    if worker.is_alive() and log is not None:
        log.warning("the Zenoh session did not close within %.1f s; going on without it", timeout)
    return not worker.is_alive()


def stream_publisher(session, key_expr: str):
    """A publisher for a control stream (sensor, state, motor): express, best effort and dropping under
    congestion — a late sample is worth less than the next one, so nothing waits for a lost or queued one
    (on a ``udp/`` link a lost packet is skipped; the receivers keep the newest, :class:`Inbox`)."""
    import zenoh

    return session.declare_publisher(
        key_expr,
        express=True,
        reliability=zenoh.Reliability.BEST_EFFORT,
        congestion_control=zenoh.CongestionControl.DROP,
    )


def payload_bytes(sample, limit: int | None = None) -> bytes:
    """A sample's payload; with ``limit``, a :class:`MessageError` (``"oversized"``) instead if it is longer,
    found from its length before it is copied or read."""
    if limit is not None:
        size = len(sample.payload)
        if size > limit:
            raise MessageError(f"oversized: {size} bytes, no message is above {limit}", "oversized")
    return sample.payload.to_bytes()


def count(counts: dict[str, int], why: str, cap: int = MAX_REASONS, category: str | None = None) -> bool:
    """Count ``why`` in ``counts`` (a text per reason; beyond ``cap`` distinct texts, under ``category``,
    so that forged senders cannot grow it without bound). True if it was the first of its kind."""
    if why not in counts and len(counts) >= cap:
        why = f"{category or 'other'} (more reasons)"
    counts[why] = counts.get(why, 0) + 1
    return counts[why] == 1


def guarded(handler: Callable[[Any], None], counts: dict[str, int], log: logging.Logger | None = None):
    """``handler`` as a Zenoh callback that never raises: an unexpected exception is counted in ``counts``
    under :data:`INTERNAL_ERROR` (and its type) and logged once per type; the process flies on."""
    lock = threading.Lock()

    def callback(sample) -> None:
        try:
            handler(sample)
        except Exception as e:  # a message must never take a process down
            why = f"{INTERNAL_ERROR}: {type(e).__name__}"
            with lock:
                first = count(counts, why, category=INTERNAL_ERROR)
            if first and log is not None:
                log.error("%s: %s", why, e, exc_info=True)

    return callback


class Inbox:
    """The newest message from each sender, filled by Zenoh's callback thread, read without blocking.

    ``loss`` drops each arriving message with that probability; ``delay = (lo, hi)`` holds it back for a
    uniform random time before it becomes visible: the fault injection of [swarm] 5. ``accept`` returns None
    for a message it takes, else the reason: a text, or (category, text). With ``window`` (a
    :class:`~rotorswarm.swarm.messages.ReplayWindow`) each sender's sequence numbers are checked before
    ``accept`` is asked. Rejected messages (oversized — refused from their length, unread —, bad schema,
    replayed, far-future, unknown sender, …) are counted per reason text in :attr:`rejected` and per
    category in :attr:`reasons`, and the first of each text is passed to ``on_reject``. The callback never
    raises (an unexpected exception is counted as :data:`INTERNAL_ERROR`).
    """

    def __init__(
        self,
        accept: Callable[[Message], str | tuple[str, str] | None] | None = None,
        loss: float = 0.0,
        delay: tuple[float, float] = (0.0, 0.0),
        seed: int = 0,
        on_reject: Callable[[str], None] | None = None,
        clock: Callable[[], float] = time.time,
        window: ReplayWindow | None = None,
    ) -> None:
        self.accept = accept
        self.window = window
        self.loss = loss
        self.delay = delay
        self.rng = np.random.default_rng(seed)
        self.on_reject = on_reject
        self.clock = clock
        self.latest: dict[int, tuple[Message, float]] = {}  # sender → (message, wall time it became visible)
        self.rejected: dict[str, int] = {}
        self.reasons: dict[str, int] = {}  # per category ("oversized", "replayed/old", …)
        self.received = 0
        self.dropped = 0
        self.ages: list[float] = []  # wall-clock age (s) of each message when it became visible
        self._pending: list[tuple[float, int, Message]] = []
        self._count = 0
        self._lock = threading.RLock()
        self.changed = threading.Condition(self._lock)

    def __call__(self, sample) -> None:
        try:
            self.push(payload_bytes(sample, MAX_MESSAGE_BYTES))
        except MessageError as e:
            self._reject(str(e), e.reason)
        except Exception as e:  # never raise in Zenoh's thread
            self._reject(f"{INTERNAL_ERROR}: {type(e).__name__}", INTERNAL_ERROR)

    def push(self, data: bytes) -> None:
        try:
            msg = decode(data)
        except MessageError as e:
            self._reject(str(e), e.reason)
            return
        with self._lock:  # several subscriptions may share the inbox: one message at a time
            now = self.clock()
            if self.window is not None:
                bad = self.window.check(msg, now)
                if bad is not None:
                    self._reject(bad[1], bad[0])
                    return
            if self.accept is not None:
                why = self.accept(msg)
                if why:
                    category, text = why if isinstance(why, tuple) else ("refused by the receiver", why)
                    self._reject(text, category)
                    return
            if self.window is not None:
                self.window.commit(msg, now)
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

    def _reject(self, why: str, reason: str = "other") -> None:
        with self._lock:
            first = count(self.rejected, why, category=reason)
            self.reasons[reason] = self.reasons.get(reason, 0) + 1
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
