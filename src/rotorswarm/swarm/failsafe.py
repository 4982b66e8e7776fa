"""The onboard failsafe: an agent's STARTING → FLYING ⇄ HOLDING → LANDING → LANDED state machine.

Driven by explicit times (``now``, the agent's monotonic wall clock in s) so that it is tested without a
network or a clock. The agent process asks it, each time it wakes, what to do (:class:`Action`):

* before the first own sensor sample, STARTING: announce itself;
* on each new sample: run the control step (STARTING becomes FLYING; the onboard node then decides
  between FLYING and HOLDING from its ring, 5.4 with erratum 14, see :meth:`Failsafe.follow`);
* own sensor data missing for ``sensor_timeout`` → HOLDING, for at most ``hold_time``;
* then LANDING (also on the operator's land command), LANDED after ``landing_time``, and the process ends;
* except after a loss of the link (no sensor data): the agent **rejoins** when its samples come back —
  while landing, or landed within ``rejoin_s`` — and flies on (FLYING, event "rejoined"), without a
  restart; only when the link stays away that long does the process end. An operator's land is final.

In HOLDING and LANDING the agent sends **no** motor command: the vehicle's autopilot (the world's,
``swarm/autopilot.py``, on simulation time and with the true state) holds it level 50 ms after its last
command and lands it physically after ``command_timeout``, as a flight controller does when its offboard
computer goes silent. (Until 2026-12-17 the agent flew these modes itself, open loop at its *nominal*
hover thrust and 0.8 of it; with a model lighter than the vehicle that open-loop descent hit the ground at
2.2 m/s when a flood of forged messages and a CPU hog starved one agent of its sensor data.) The
``thrust`` of each action is kept as what these modes would ask of a vehicle without that layer.
"""

from __future__ import annotations

from collections.abc import Callable
from enum import Enum

from rotorswarm.swarm.messages import Mode

LANDING_TIME_S = 2.0  # open-loop descent before the motors are switched off
LANDING_THRUST = 0.8  # the descent's thrust, as a fraction of hover thrust


class Action(Enum):
    """What the agent does when it wakes: its open-loop thrust (fraction of hover) where it has one."""

    ANNOUNCE = "announce"  # no sensor data yet: say "I am here"
    STEP = "step"  # a new sample: run the control step
    WAIT = "wait"  # nothing new, and not yet time to hold
    HOVER = "hover"  # own sensor data lost: no motor command, the autopilot holds the vehicle
    DESCEND = "descend"  # landing: no motor command, the autopilot lands the vehicle
    GROUNDED = "grounded"  # landed after losing the link: motors off, waiting for the link to return
    STOP = "stop"  # landed: motors off, the loop ends

    @property
    def thrust(self) -> float | None:
        """The open-loop thrust as a fraction of hover thrust, or None for the closed-loop actions."""
        return {Action.HOVER: 1.0, Action.DESCEND: LANDING_THRUST, Action.GROUNDED: 0.0, Action.STOP: 0.0}.get(self)


class Failsafe:
    """The mode of one agent and its timers.

    Parameters
    ----------
    sensor_timeout
        Seconds without an own sensor sample before the agent holds (open-loop hover).
    hold_time
        Seconds of holding before it lands.
    landing_time
        Seconds of open-loop descent before the motors are switched off.
    rejoin_s
        After a landing for lost sensor data: seconds on the ground waiting for the link to return.
    on_event
        Called with ``(event, reason)`` on "holding" (sensor loss), "landing", "landed" and "rejoined".
    """

    def __init__(
        self,
        sensor_timeout: float,
        hold_time: float,
        landing_time: float = LANDING_TIME_S,
        on_event: Callable[[str, str], None] | None = None,
        rejoin_s: float = 0.0,
    ) -> None:
        self.sensor_timeout, self.hold_time, self.landing_time = sensor_timeout, hold_time, landing_time
        self.rejoin_s = rejoin_s
        self.link_lost = False  # the landing under way (or done) is for lost sensor data, not a command
        self.landed_at: float | None = None
        self.on_event = on_event or (lambda event, reason: None)
        self.mode = Mode.STARTING
        self.reason = ""
        self.last_sample: float | None = None  # when the newest own sensor sample arrived
        self.hold_since: float | None = None  # sensor loss: when the open-loop hover began
        self.land_since: float | None = None

    def wait_timeout(self, now: float, period: float) -> float:
        """How long the agent may wait for its next sample before it must wake and ask again."""
        if self.last_sample is None or self.hold_since is not None or self.mode in (Mode.LANDING, Mode.LANDED):
            return period
        return max(0.0, self.last_sample + self.sensor_timeout - now)

    def update(self, now: float, sample: bool) -> Action:
        """What to do at ``now``; ``sample`` says whether a new own sensor sample has arrived."""
        if self.link_lost and sample and self.mode in (Mode.LANDING, Mode.LANDED):
            return self._rejoin(now)
        if self.mode == Mode.LANDED:
            waiting = self.link_lost and self.landed_at is not None and now - self.landed_at <= self.rejoin_s
            return Action.GROUNDED if waiting else Action.STOP
        if self.mode == Mode.LANDING:
            assert self.land_since is not None
            if now - self.land_since > self.landing_time:
                self.mode = Mode.LANDED
                self.landed_at = now
                self.on_event("landed", self.reason)
                return Action.GROUNDED if self.link_lost and self.rejoin_s > 0 else Action.STOP
            return Action.DESCEND
        if sample:
            self.last_sample = now
            if self.mode == Mode.STARTING or self.hold_since is not None:
                self.mode = Mode.FLYING
            self.hold_since = None
            return Action.STEP
        if self.last_sample is None:
            return Action.ANNOUNCE
        if now - self.last_sample < self.sensor_timeout - 1e-9 and self.hold_since is None:
            return Action.WAIT
        if self.hold_since is None:
            self.hold_since = now
            self.mode = Mode.HOLDING
            self.reason = f"no sensor data for {self.sensor_timeout:.2f} s"
            self.on_event("holding", self.reason)
        if now - self.hold_since > self.hold_time:
            self.land(now, f"no sensor data for {self.sensor_timeout + self.hold_time:.2f} s")
            self.link_lost = True
            return Action.DESCEND
        return Action.HOVER

    def _rejoin(self, now: float) -> Action:
        """Sensor data are back after a landing for their loss: fly on."""
        lost = self.reason
        self.mode, self.reason = Mode.FLYING, ""
        self.link_lost, self.hold_since, self.land_since, self.landed_at = False, None, None, None
        self.last_sample = now
        self.on_event("rejoined", f"sensor data back after: {lost}")
        return Action.STEP

    def follow(self, now: float, mode: Mode, reason: str = "") -> bool:
        """Take the onboard node's verdict after a control step at ``now``: FLYING or HOLDING (its ring), or
        LANDING (the operator's command; ``reason`` says why). Returns whether the mode changed."""
        if self.mode in (Mode.LANDING, Mode.LANDED) or mode == self.mode:
            return False
        if mode == Mode.LANDING:
            self.land(now, reason)
            return True
        self.mode, self.reason = mode, reason
        return True

    def land(self, now: float, why: str) -> None:
        """Begin landing at ``now`` (if not landing already; a command to land makes a landing for lost
        data final)."""
        self.link_lost = False
        if self.mode in (Mode.LANDING, Mode.LANDED):
            return
        self.mode, self.reason, self.land_since = Mode.LANDING, why, now
        self.on_event("landing", why)
