"""The ground side of a swarm on the network: what the world process and the mocap process both do.

The process that senses for the vehicles (the world for simulated ones, ``rotorswarm mocap`` for real
ones: :mod:`.mocap`) listens on the world's endpoint with the world's certificate, calls the roll before
the start, starts and stops the run, and publishes each agent's SENSOR samples. :func:`roll_call` and
:class:`GroundLink` are that, once.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable

import numpy as np

from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.messages import CONTROL_WAITING, Kind, Message, ReplayWindow, encode
from rotorswarm.swarm.process import Status
from rotorswarm.swarm.security import session_security
from rotorswarm.swarm.transport import Inbox, close_session, key, open_session, stream_publisher

ROLL_CALL_S = 60.0  # the longest wait for every agent before the start


def roll_call(
    states: Inbox, n: int, waiting: Callable[[int], None], log: logging.Logger, timeout: float = ROLL_CALL_S
) -> list[int]:
    """Block until each of the ``n`` agents has said it is there (its first STATE in ``states``), or
    ``timeout``; returns the missing. Every second of the wait, ``waiting(i)`` is called for each agent not
    heard yet (a CONTROL "waiting": an agent that announces itself and hears it knows its link to the ground
    is deaf, and dials again, :meth:`~.agent.Agent._check_link`)."""
    end = time.monotonic() + timeout
    ok = False
    while not ok and time.monotonic() < end:
        ok = states.wait(lambda: len(states.latest) >= n, min(1.0, end - time.monotonic()))
        for i in [] if ok else [i for i in range(n) if i not in states.latest]:
            waiting(i)
    missing = [i for i in range(n) if i not in states.latest]
    if not ok:
        log.warning("starting without agents %s", missing)
    return missing


def accept_state(msg: Message, n: int) -> str | None:
    """Why an agent's STATE (its roll-call "I am here") is refused by the ground, or None."""
    if msg.kind != Kind.STATE:
        return f"{msg.kind.name} on a state key"
    if msg.sender >= n:
        return f"unknown agent id {msg.sender} (the swarm has {n})"
    return None


class GroundLink:
    """The ground process's Zenoh session: sensor publishers, the control key, status, the roll call.

    Parameters
    ----------
    cfg : SwarmConfig
        The swarm.
    log : logging.Logger
        Where refusals are logged.
    session : optional
        An open Zenoh session (default: one on the world's endpoints, with the world's security identity).
    """

    def __init__(self, cfg: SwarmConfig, log: logging.Logger, session=None) -> None:
        self.cfg, self.log = cfg, log
        self.nonce = int.from_bytes(os.urandom(4), "little")
        self.seq = 0
        self.session = session or open_session(cfg.listen_endpoints("world"), [], session_security(cfg, "world"))
        self.states = Inbox(
            self._accept_state,
            on_reject=lambda w: log.warning("state message rejected: %s", w),
            window=ReplayWindow(),
        )
        self._states_sub = self.session.declare_subscriber(key(cfg.name, "state", "*"), self.states)
        self.sensor_pubs = [stream_publisher(self.session, key(cfg.name, "sensor", i)) for i in range(cfg.n)]
        self.control_pub = self.session.declare_publisher(key(cfg.name, "control"))
        self.status = Status(self.session, key(cfg.name, "status", "world"), "world", log)

    def _accept_state(self, msg: Message) -> str | None:
        return accept_state(msg, self.cfg.n)

    def control(self, code: int, *args: float) -> None:
        """Send a CONTROL message (start, stop, or waiting for agent ``args[0]``)."""
        self.seq += 1
        body = np.array([code, *args], float)
        self.control_pub.put(encode(Kind.CONTROL, 0, self.seq, 0.0, time.time(), self.nonce, body))

    def roll_call(self, timeout: float = ROLL_CALL_S) -> list[int]:
        """:func:`roll_call` on this session; the states are not listened to after it."""
        missing = roll_call(self.states, self.cfg.n, lambda i: self.control(CONTROL_WAITING, i), self.log, timeout)
        self._states_sub.undeclare()
        return missing

    def publish_sensor(self, i: int, t: float, body: np.ndarray) -> None:
        """Agent ``i``'s SENSOR sample at (ground) time ``t``."""
        self.seq += 1
        self.sensor_pubs[i].put(encode(Kind.SENSOR, i, self.seq, t, time.time(), self.nonce, body))

    def close(self) -> None:
        close_session(self.session, log=self.log)
