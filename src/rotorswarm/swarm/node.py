"""One UAV's onboard control, with no network, threads or clock: the node that the agent process runs.

:class:`OnboardNode` holds the per-UAV stack of chapter 5 (:class:`OnboardFormation`: the balancing law
(5.4) on its own and its neighbours' positions, the velocity-mode MPC, attitude control and observer,
(5.15)–(5.24)) and the allocator, built on what the UAV's software believes about its vehicle
(:func:`~rotorswarm.formation.case.onboard_model`). Each control step maps the vehicle's own sensor sample
and the newest states of its neighbours to a rotor-speed command and a mode:

* the law runs on every ``control_hz / mpc_rate_hz``-th step (50 Hz); on those *law ticks* the node picks
  its ring neighbours among the live agents (healing, erratum 14, and the order repair: :mod:`.ring`) —
  for a 3D shape every live agent — and holds (the law's velocity is zero: HOLDING) when a side of the
  ring is missing;
* operator commands are admitted by the command gate (:class:`CommandGate`: a window per operator, a
  time stamp no older than 10 s) and applied at the next step: a new shape, or landing.

The UAV's software imports nothing from :mod:`rotorswarm.sim`; its failsafe timers are in
:mod:`.failsafe`, its network I/O in :mod:`.agent`.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np

from rotorswarm.control.base import Reference, StateEstimate
from rotorswarm.control.delay_margin import observer_gain_for_delay
from rotorswarm.errors import ConfigError
from rotorswarm.formation.balancing import agent_velocity, arc_positions
from rotorswarm.formation.case import FormationCase, onboard_model
from rotorswarm.formation.metrics import holds_altitude, shape_at, uses_cycle
from rotorswarm.formation.shapes import Shape
from rotorswarm.formation.stack import FormationController, formation_limits
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.messages import Message, Mode, sensor_flown, setpoint_body, split_sensor
from rotorswarm.swarm.operator import DEFAULT_OPERATOR, OperatorCommand
from rotorswarm.swarm.ring import FULL_LINKS_MAX, RingRecord, arc_neighbours, live_states, ring_neighbours, wanted

STALE_COMMAND = "stale command sequence"
FAR_FUTURE_COMMAND = "far-future command sequence"
OLD_COMMAND = "old command stamp"
FUTURE_COMMAND = "command stamp in the future"
UNSTAMPED_COMMAND = "command without a time stamp"
COMMAND_WINDOW = 600_000  # ms: an operator's number may run ahead of its last (and of the clock) by 10 min
COMMAND_MAX_AGE_S = 10.0  # s: a command older than this (or stamped this far ahead) is refused
LISTEN_WIDE_S = 2.0  # s: the order repair listens to every agent this long after anything changes
GAIN_EVERY = 50  # loop delays measured between two schedulings of the observer's gain
GAIN_WINDOW = 250  # the loop delays (5 s at 50 Hz) whose median schedules it
# The commands in flight the node predicts through (rotor-speed mode, control/prediction.py): at most this much
# of the loop's delay is compensated; a longer one is the late-command failsafe's (the vehicle's autopilot holds).
MAX_PREDICTION_S = 0.1
DELAY_MARGIN_DEG = 60.0  # the position loop's phase margin kept under the loop delay (control/delay_margin.py)


def case_of(cfg: SwarmConfig) -> FormationCase:
    """The single-process :class:`FormationCase` that this swarm runs: same vehicles, sensing, seed."""
    shape = cfg.target()
    return FormationCase(
        cfg.name,
        shape,
        np.asarray(cfg.start, float),
        duration=cfg.duration,
        altitude=cfg.altitude if holds_altitude(shape) else None,
        airframe=cfg.airframe,
        realistic=cfg.realistic,
        seed=cfg.seed,
        rate_hz=cfg.control_hz,
        extra={
            "min_separation": cfg.min_separation,
            "limits": formation_limits(cfg.geofence.low, cfg.geofence.high),
            "spacing": cfg.spacing,
            "spacing_s": cfg.spacing_s,
        },
    )


class OnboardFormation(FormationController):
    """The formation stack for one vehicle (``n = 1``); the node sets :attr:`neighbour_positions` (the law's
    graph neighbours, ``(K, 3)``, or None when they are missing) and :attr:`nearby` (every live agent, for
    collision avoidance) before each law tick."""

    def reset(self) -> None:
        super().reset()
        self.neighbour_positions: np.ndarray | None = None
        self.nearby = np.zeros((0, 3))

    def _law(self, t: float, x: np.ndarray) -> np.ndarray:
        shape = shape_at(self.shape, t)
        spacing = "thesis" if uses_cycle(shape) else self.spacing  # a sphere's spacing term (formation/spread.py)
        v = agent_velocity(
            shape,
            x[0],
            self.neighbour_positions,
            k_r=self.k_r,
            k_b=self.k_b,
            v_max=self.v_max,
            spacing=spacing,
            spacing_s=self.spacing_s,
        )
        return v[None, :]

    def _safe(self, x: np.ndarray, v: np.ndarray, agents: np.ndarray | None = None) -> np.ndarray:
        if not len(self.nearby) and self.obstacles is None:
            return v
        return super()._safe(np.vstack([x, self.nearby]), v, agents=np.array([0]))  # this vehicle only


class CommandGate:
    """The receiving side of the operators' command-sequence rule
    (:func:`~rotorswarm.swarm.operator.next_command_seq`), with a window per operator ([swarm-safety] 3).

    A command of operator ``op`` is accepted only if

    * it carries a time stamp no more than ``max_age_s`` older, nor ``max_age_s`` newer, than the
      receiver's wall clock ``now`` (a command recorded and replayed later is refused);
    * its sequence number is above the last one accepted from ``op`` (:data:`STALE_COMMAND`);
    * and at most ``window`` above both that one and the receiver's clock in milliseconds — the numbers are
      milliseconds since the epoch — so that a forged far-future number (2⁵³) is refused and locks nobody
      out: the operator's next genuine command is still above its last accepted one.

    At most ``max_operators`` operators are remembered (the one accepted from least recently is forgotten
    first). Refusals are counted per reason in :attr:`rejected`; :attr:`last_seq` is the newest accepted
    command's number (of any operator). ``now=None`` (no clock: unit tests of the sequence rule alone)
    skips the checks that need one.
    """

    def __init__(
        self, window: int = COMMAND_WINDOW, max_age_s: float = COMMAND_MAX_AGE_S, max_operators: int = 64
    ) -> None:
        self.window, self.max_age_s, self.max_operators = window, max_age_s, max_operators
        self.last: dict[str, int] = {}  # operator → its last accepted sequence number (oldest accepted first)
        self.last_seq = -1
        self.rejected: dict[str, int] = {}

    def refuse(self, reason: str) -> None:
        """Count a refused command under ``reason``."""
        if reason not in self.rejected and len(self.rejected) >= 64:
            reason = "other"
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def admit(
        self, seq: int, op: str = DEFAULT_OPERATOR, stamp: float | None = None, now: float | None = None
    ) -> str | None:
        """Accept operator ``op``'s command ``seq`` stamped ``stamp`` at wall time ``now`` (None), or count the
        refusal and say why it is refused."""
        if now is not None:
            if stamp is None:
                self.refuse(UNSTAMPED_COMMAND)
                return f"command seq {seq} carries no time stamp"
            if stamp < now - self.max_age_s:
                self.refuse(OLD_COMMAND)
                return f"command seq {seq} was sent {now - stamp:.1f} s ago (at most {self.max_age_s:g} s)"
            if stamp > now + self.max_age_s:
                self.refuse(FUTURE_COMMAND)
                return f"command seq {seq} is stamped {stamp - now:.1f} s in the future"
        last = self.last.get(op)
        if last is not None and seq <= last:
            self.refuse(STALE_COMMAND)
            return f"command seq {seq} is not above the last accepted {last}"
        bound = max(-1 if last is None else last, -1 if now is None else int(now * 1000))
        if (last is not None or now is not None) and seq > bound + self.window:
            self.refuse(FAR_FUTURE_COMMAND)
            return f"command seq {seq} is beyond the window ({bound} + {self.window})"
        self.last.pop(op, None)
        self.last[op] = seq
        while len(self.last) > self.max_operators:
            self.last.pop(next(iter(self.last)))
        self.last_seq = seq
        return None


class OnboardNode:
    """The onboard control of agent ``agent_id`` of the swarm ``cfg``.

    Parameters
    ----------
    cfg
        The swarm's configuration (shape, vehicles, rates, ring reach, timeouts).
    agent_id
        This UAV's id, ``0..cfg.n − 1`` (numbered along the shape: the ring of ids is the cycle graph).

    Attributes
    ----------
    mode
        FLYING, HOLDING (no live neighbour on one side of the ring) or LANDING (the operator's command).
    reason
        Why the node is in its mode ("" when flying).
    ring
        The ring flown on and its changes (:class:`~rotorswarm.swarm.ring.RingRecord`).
    ring_now
        The ring neighbours found at the last law tick (None: a side is missing, or a 3D shape): the live
        agents nearest behind and ahead along the curve in a swarm that links every pair (the order
        repair), else the first live ones around the ring of ids within ``reach``.
    new_changes
        The ring changes of the last step (for the agent to report).
    wanted
        The linked agents whose states the node needs (the agent subscribes to these).
    commands
        The command-sequence gate.
    """

    def __init__(self, cfg: SwarmConfig, agent_id: int) -> None:
        if not (isinstance(agent_id, int) and 0 <= agent_id < cfg.n):
            raise ConfigError("id", f"must be 0..{cfg.n - 1} for a swarm of {cfg.n}, got {agent_id!r}")
        self.cfg, self.i = cfg, agent_id
        case = case_of(cfg)
        self.model, self.allocator = onboard_model(case)
        self.n_rotors = self.allocator.B.shape[1]
        self.stack = OnboardFormation(
            self.model,
            1,
            cfg.control_hz,
            shape=case.shape,
            altitude=case.altitude,
            min_separation=cfg.min_separation,
            limits=case.extra["limits"],
            spacing=cfg.spacing,
            spacing_s=cfg.spacing_s,
        )
        # The law runs on every `law_every`-th control step, as in the single-process stack.
        self.law_every = max(1, round(cfg.control_hz / self.stack.mpc_rate_hz))
        self.steps = 0
        self.links = cfg.links(agent_id)
        self.planar = uses_cycle(case.shape)  # the ring of ids is the cycle graph
        self.mode = Mode.FLYING
        self.reason = ""
        self.killed = False  # the operator's kill: the agent disarms its vehicle
        self.ring = RingRecord()
        self.ring_now: tuple[int, int] | None = None
        self._listen_wide_until = -1.0  # the order repair listens to everyone until then (world time)
        self.new_changes: list[dict[str, Any]] = []
        self.wanted: set[int] = set(self.links)
        self.commands = CommandGate()
        self._pending: deque[OperatorCommand] = deque(maxlen=1)  # written by the agent's network thread
        self._schedule = deque(cfg.scheduled_shapes())  # the mission's shape changes, by world time
        self.loop_delays: list[float] = []  # s, world time: a sample's stamp minus that of the command flown
        self.uncompensated: list[float] = []  # s: the same, less the part the prediction flies through
        self.k_force = float(np.max(self.stack.k_force))  # the observer's nominal force gain (1/s)
        # The wrench of each command sent, by the stamp of the sample it answered: the samples say which one
        # the vehicle flew, for the observer, and which are still in flight, for the prediction. Rotor-speed
        # mode only: the vehicle flies the node's rotor speeds as sent. In attitude mode its own loop makes the
        # torque and the thrust lags R_ref; there the observer told the thrust flown doubled the altitude
        # jitter, and a predictor through the setpoints made the hover worse (docs/swarm.md, "Command modes").
        self.sent: dict[float, np.ndarray] = {}
        self.exact_wrench = cfg.command_mode == "rotor_speeds"
        self.predicts = self.exact_wrench
        self.max_in_flight = max(1, round(MAX_PREDICTION_S * cfg.control_hz))
        self.observer_gain = self.k_force  # ... and the one it runs with (scheduled on the loop delay)

    # -- operator commands ------------------------------------------------------------------------------
    def offer(self, cmd: OperatorCommand, now: float | None = None) -> str | None:
        """Queue an operator command for the next step if the command gate admits it at wall time ``now``
        (:class:`CommandGate`); else the reason."""
        why = self.commands.admit(cmd.seq, cmd.op, cmd.stamp, now)
        if why is None:
            self._pending.append(cmd)
        return why

    # -- the control step ---------------------------------------------------------------------------------
    @property
    def law_tick(self) -> bool:
        """Whether the next :meth:`step` runs the balancing law. The agent then publishes its state first
        (and, in lock-step, waits for its neighbours' states of the same instant)."""
        landing = bool(self._pending) and self._pending[0].type in ("land", "kill")
        return self.steps % self.law_every == 0 and not landing

    def step(self, t: float, sensor: np.ndarray, neighbours: Mapping[int, Message]) -> tuple[np.ndarray | None, Mode]:
        """One control step at world time ``t``.

        Parameters
        ----------
        t
            The sample's time (s, the world's clock).
        sensor
            The own SENSOR body (:func:`~rotorswarm.swarm.messages.split_sensor`).
        neighbours
            The newest STATE message of each linked agent heard from (read on law ticks only).

        Returns
        -------
        command, mode
            The command body: rotor speeds ``(M,)`` in the swarm's ``rotor_speeds`` mode, the SETPOINT
            body (thrust, attitude quaternion, rates: :func:`~rotorswarm.swarm.messages.setpoint_body`) in
            its ``attitude`` mode; None when an operator's land command was taken (the failsafe lands, and
            the vehicle's autopilot flies it down). And the node's mode.
        """
        self.new_changes = []
        while self._schedule and t + 1e-9 >= self._schedule[0][0]:  # the mission's next shape is due
            _, shape, altitude, _ = self._schedule.popleft()
            if shape is None:  # the mission's landing
                self.mode, self.reason = Mode.LANDING, "the mission lands"
                return None, self.mode
            self._set_shape(shape, altitude)
        cmd = self._pending.popleft() if self._pending else None
        if cmd is not None:
            if cmd.type in ("land", "kill"):
                self.killed = cmd.type == "kill"
                self.mode = Mode.LANDING
                self.reason = "the operator killed the motors" if self.killed else "the operator asked to land"
                return None, self.mode
            self._set_shape(cmd.shape, cmd.altitude)
        p, v, R, w, a = split_sensor(sensor)
        if self.steps % self.law_every == 0:
            self._law_inputs(t, p, neighbours)
        self.steps += 1
        est = StateEstimate(p[None], v[None], R[None], w[None], a[None])
        flown = sensor_flown(sensor)
        if flown is None and self.stack.obs is not None and self.steps > 1:
            # The vehicle's autopilot flies it (a hold, a descent, the ground), not this node's commands: the
            # observer learns nothing from the interval and keeps its estimate for when they are flown again.
            self.stack.obs.rebase()
        if flown is not None and t >= flown:  # the loop's delay on the world's clock: sample out → its command flown
            compensated = self._late_commands(t, flown)
            self.loop_delays.append(t - flown)
            self.uncompensated.append(t - flown - compensated)
            if len(self.loop_delays) > 100_000:
                del self.loop_delays[:50_000], self.uncompensated[:50_000]
            if len(self.loop_delays) % GAIN_EVERY == 0:
                self._schedule_observer()
        out = self.stack.safe_update(t, est, Reference.hold(p[None], 0.0))
        self.stack.in_flight = []
        speeds = self.allocator(out.thrust, out.torque)
        wrench = self.allocator.speeds_to_wrench(speeds)
        self.stack.applied(t, wrench)
        self.sent[t] = wrench
        while len(self.sent) > 2 * self.max_in_flight + 2:
            del self.sent[next(iter(self.sent))]
        if self.cfg.command_mode == "attitude":
            sp = self.stack.setpoint
            return setpoint_body(sp.thrust[0], sp.attitude[0], sp.rate[0]), self.mode
        return speeds[0], self.mode

    def _late_commands(self, t: float, flown: float) -> float:
        """What a late command means for this step, in rotor-speed mode: the observer integrates the wrench the vehicle flew over
        the interval that just ended (the command answering ``flown``, not necessarily the last one sent:
        :meth:`WrenchObserver.flown <rotorswarm.control.observer.WrenchObserver.flown>`), and the stack
        computes this command for the state the commands sent since will have brought
        (:func:`~rotorswarm.control.prediction.predict`; at most ``MAX_PREDICTION_S`` of them, the newest).
        Returns the time predicted through (s)."""
        if not self.exact_wrench:
            return 0.0
        stamps = [s for s in self.sent if abs(s - flown) <= 1e-9]
        if stamps and self.stack.obs is not None:
            self.stack.obs.flown(self.sent[stamps[0]])
        if not self.predicts:
            return 0.0
        pending = [w for s, w in self.sent.items() if flown + 1e-9 < s < t - 1e-9]
        self.stack.in_flight = pending[-self.max_in_flight :]
        return len(self.stack.in_flight) / self.cfg.control_hz

    def _schedule_observer(self) -> None:
        """The observer's force gain for the loop delay measured (:mod:`rotorswarm.control.delay_margin`): the
        nominal gain while the position loop keeps ``DELAY_MARGIN_DEG`` of phase margin, less when the delay
        (the median of the last ``GAIN_WINDOW`` samples, sample to command flown, less the part the prediction
        flies through) would take it below."""
        obs = self.stack.obs
        if obs is None or len(self.uncompensated) < GAIN_EVERY:
            return
        delay = float(np.median(self.uncompensated[-GAIN_WINDOW:]))
        k = observer_gain_for_delay(self.k_force, self.stack.velocity_gain, delay, DELAY_MARGIN_DEG)
        if abs(k - self.observer_gain) > 0.01 * self.k_force:
            obs.set_force_gain(k)
            self.observer_gain = k

    def _set_shape(self, shape: Shape, altitude: float | None) -> None:
        self.stack.set_shape(shape, altitude)
        self.planar = uses_cycle(shape)
        self._listen_wide_until = -1.0  # a new shape may reorder the agents: listen to everyone again
        self.wanted = set(self.links)

    def _listen(self, t: float, arcs: Mapping[int, float], length: float, nb: tuple[int, int] | None) -> None:
        """Whom to hear under the order repair: every linked agent for ``LISTEN_WIDE_S`` after the start, a
        shape switch or a change of ring (when any agent may become a neighbour), else the two agents
        nearest on each side along the curve (the neighbours and the next ones, which a change needs) and
        the agents not live (so that one coming back is heard)."""
        if self._listen_wide_until < 0 or self.new_changes or nb is None:
            self._listen_wide_until = t + LISTEN_WIDE_S
        if t < self._listen_wide_until:
            self.wanted = set(self.links)
            return
        others = [j for j in arcs if j != self.i]
        ahead = sorted(others, key=lambda j: (arcs[j] - arcs[self.i]) % length)
        # ... and every linked agent that is not live now: silent ones cost nothing, and one coming back
        # (a restarted agent) is heard at once.
        self.wanted = set(ahead[:2]) | set(ahead[-2:]) | set(nb) | (set(self.links) - set(arcs))

    @property
    def repairs(self) -> bool:
        """Whether the node picks its ring neighbours along the curve (the order repair: a swarm that links
        every pair, :data:`~.ring.FULL_LINKS_MAX`) rather than around the ring of ids."""
        return self.stack.order_repair and self.cfg.n <= FULL_LINKS_MAX

    def _law_inputs(self, t: float, x: np.ndarray, neighbours: Mapping[int, Message]) -> None:
        """The law's neighbours (ring healing) and the agents to keep away from, and the mode they give."""
        cfg, stack = self.cfg, self.stack
        live = live_states(neighbours, t, cfg.neighbour_timeout, order=self.links)
        stack.nearby = np.array([m.body[:3] for m in live.values()]).reshape(-1, 3)
        if self.planar:
            if self.repairs:  # neighbours along the curve among every live agent (the order repair)
                ids = list(live)
                s, length = arc_positions(shape_at(stack.shape, t), np.array([x, *(live[j].body[:3] for j in ids)]))
                arcs = {self.i: s[0], **dict(zip(ids, s[1:], strict=True))}
                nb = arc_neighbours(self.i, arcs, length, self.ring_now)
            else:  # the ring of ids within reach (healing)
                nb = ring_neighbours(self.i, cfg.n, cfg.reach, live)
                self.wanted = wanted(self.i, cfg.n, cfg.reach, live)
            stack.neighbour_positions = None if nb is None else np.array([live[j].body[:3] for j in nb])
            self.new_changes = self.ring.update(t, nb, {j: m.stamp for j, m in neighbours.items()})
            self.ring_now = nb
            if self.repairs:
                self._listen(t, arcs, length, nb)
        else:  # a 3D shape: every linked agent is a neighbour of the spacing law, so hear them all
            stack.neighbour_positions = stack.nearby if len(live) else None
            self.wanted = set(self.links)
        holding = stack.neighbour_positions is None
        self.mode = Mode.HOLDING if holding else Mode.FLYING
        self.reason = "no live neighbour on one side of the ring" if holding else ""

    def warm_up(self) -> None:
        """Three steps of the stack on a made-up hover, then a reset: compiled kernels and the QP solver are
        loaded before the first real sample, so that the first steps meet their deadlines."""
        alt = self.stack.altitude or 1.0
        est = StateEstimate(
            np.array([[0.0, 0.0, alt]]), np.zeros((1, 3)), np.eye(3)[None], np.zeros((1, 3)), np.zeros((1, 3))
        )
        for k in range(3):
            cmd = self.stack.safe_update(0.01 * k, est, Reference.hold(est.position, 0.0))
            speeds = self.allocator(cmd.thrust, cmd.torque)
            self.stack.applied(0.01 * k, self.allocator.speeds_to_wrench(speeds))
        self.stack.reset()
        self.steps = 0
        self.sent.clear()
        self.allocator.command_count = self.allocator.saturated_count = self.allocator.yaw_limited_count = 0
