"""The setpoint playout buffer: a link whose delay varies, flown as one whose delay is fixed.

In attitude mode (:mod:`.autopilot`) each setpoint answers a sensor sample stamped ``s`` on the world's
clock. Flown the moment it arrives, a setpoint's delay is the link's: over a real network (20–40 ms each
way, order kept) the round trip wanders by tens of milliseconds from one setpoint to the next, some
setpoints are flown for a whole period and others are overtaken at once, and the vehicle flies the
agent's plan on a jittered time base. Measured across hosts (tests/test_swarm_netns.py, docs/reliability.md):
with the delay fixed at 30 ms each way the formation balanced within 1.2 %; with 20–40 ms it wandered to
2–6 %, with the same mean delay.

A playout (jitter) buffer, as in networked control (Luck & Ray, "An observer-based compensator for
distributed delays", Automatica 1990) and in voice over IP, turns the variable delay into a fixed one: the
setpoint answering sample ``s`` is flown from ``s + D`` (or on arrival, if it comes later), where ``D`` is
per vehicle. ``D`` is either fixed, or — ``"auto"`` — the ``quantile`` of the last ``window`` arrival
delays (arrival time minus ``s``, both on the world's simulation clock), rounded up to the inner loop's
period and at most ``max_delay_s``. On loopback the arrival delay is a few milliseconds, and so is ``D``.

Pure bookkeeping, no clock of its own: the world calls :meth:`Playout.push` when a setpoint arrives and
:meth:`Playout.due` at each inner-loop tick.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from rotorswarm.errors import ConfigError

PLAYOUT_QUANTILE = 0.95  # of the recent arrival delays: D covers this share of them
PLAYOUT_WINDOW = 250  # arrival delays kept per vehicle (5 s at 50 Hz)
PLAYOUT_EVERY = 25  # arrivals between two updates of an automatic D
QUEUE_MAX = 64  # setpoints kept waiting per vehicle (at 50 Hz, 1.3 s: far beyond any D)


class Playout:
    """Per-vehicle queues of setpoints waiting for their time.

    Parameters
    ----------
    n : int
        Vehicles.
    tick_s : float
        The inner loop's period (s): an automatic delay is a whole number of ticks.
    delay : float or "auto"
        The playout delay ``D`` (s, ≥ 0; 0 flies each setpoint on arrival), or ``"auto"``.
    max_delay_s : float
        The largest automatic delay (s).

    Attributes
    ----------
    delay : ndarray, shape (N,)
        Each vehicle's playout delay now (s).
    late : ndarray, shape (N,)
        Setpoints that arrived after their time ``s + D`` (flown on arrival).
    """

    def __init__(self, n: int, tick_s: float, delay: float | str = "auto", max_delay_s: float = 0.12) -> None:
        self.auto = delay == "auto"
        number = isinstance(delay, (int, float)) and not isinstance(delay, bool)
        if not self.auto and not (number and math.isfinite(delay) and 0 <= delay <= 1.0):
            raise ConfigError("playout_delay", f"must be 'auto' or 0..1 s, got {delay!r}")
        self.tick_s, self.max_delay_s = float(tick_s), float(max_delay_s)
        self.delay = np.full(n, 0.0 if self.auto else float(delay))
        self.late = np.zeros(n, int)
        self._queue: list[deque[tuple[float, Any]]] = [deque(maxlen=QUEUE_MAX) for _ in range(n)]
        self._arrivals: list[deque[float]] = [deque(maxlen=PLAYOUT_WINDOW) for _ in range(n)]
        self._since = np.zeros(n, int)

    def push(self, i: int, stamp: float, now: float, item: Any) -> None:
        """Setpoint ``item`` of vehicle ``i``, answering the sample stamped ``stamp``, arrived at ``now``."""
        q = self._queue[i]
        if q and stamp <= q[-1][0]:  # not newer than one already waiting: nothing to fly
            return
        q.append((stamp, item))
        lag = now - stamp
        if lag > self.delay[i] + 1e-9:
            self.late[i] += 1
        if self.auto and math.isfinite(lag) and lag >= 0:
            self._arrivals[i].append(lag)
            self._since[i] += 1
            if self._since[i] >= PLAYOUT_EVERY or len(self._arrivals[i]) < PLAYOUT_EVERY:
                self._since[i] = 0
                d = float(np.quantile(np.fromiter(self._arrivals[i], float), PLAYOUT_QUANTILE))
                self.delay[i] = min(math.ceil(d / self.tick_s - 1e-6) * self.tick_s, self.max_delay_s)

    def due(self, i: int, now: float) -> tuple[float, Any] | None:
        """The newest setpoint of vehicle ``i`` whose time has come at ``now`` (older ones are dropped), or
        None if none has."""
        q = self._queue[i]
        out = None
        while q and q[0][0] + self.delay[i] <= now + 1e-9:
            out = q.popleft()
        return out

    def clear(self, i: int) -> None:
        """Forget vehicle ``i``'s waiting setpoints (its agent restarted)."""
        self._queue[i].clear()
