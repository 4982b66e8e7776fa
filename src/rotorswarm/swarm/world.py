"""The world process (``rotorswarm world``): physics and sensing for every vehicle of the swarm.

It is the single-process formation simulation of :mod:`rotorswarm.sim.formation` — the same vehicles
(mismatch, crooked rotors), wind, motion capture, IMU and estimator, from the same seed — with the
controller replaced by the network: at every control instant (100 Hz) the world publishes each vehicle's
sensor data (the output of its sensing chain: pose, filtered velocity, attitude and rates) and applies the
newest rotor-speed command each agent has sent (zero-order hold).

* Real time (default): the world's clock follows the wall clock; commands are taken as they come.
* Lock-step: at each control instant the world waits until every live agent has answered that instant
  (bounded by ``command_timeout``), so a run is repeatable and equals the single-process run.

Each vehicle has a flight controller under its agent (:mod:`.autopilot`), on the simulation's clock: a
command that answers a sample more than one control period old is not held open loop — the vehicle holds
its position, level, closed loop; after ``command_timeout`` without a fresh command it descends to a
physical landing on the plant's ground (z = 0, vehicle/dynamics.py; its touchdown speed is reported) and
stops its motors; a fresh command (a restarted agent) takes it back, from the air or the ground. The world
keeps publishing every vehicle's sensor data throughout. In attitude mode each setpoint is flown a fixed
delay after the sample it answers (:mod:`.playout`, ``playout_delay``), so that a link whose delay varies
is flown as one whose delay is fixed.

Every message is checked before use (:mod:`.messages`, :class:`~.transport.Inbox`): a rotor command must
come from the agent's process (its nonce; another is taken only once the first is silent), within its
replay window, with finite speeds no more than twice the rotor's largest, and answer an instant the world
has reached; operator commands pass the same gate as on board (:class:`~.node.CommandGate`). A refused
message is counted per reason (``rejected``, ``rejected_by_reason`` in ``world.json``) and dropped.

The world is a :class:`~rotorswarm.sim.runner.Simulation` whose rotor-speed commands come from the
agents (its ``command_source``) and whose clock is a :class:`~rotorswarm.sim.clock.WallClock` in real
time. The formation is judged by the one definition of its errors, :mod:`rotorswarm.formation.metrics`.
"""

from __future__ import annotations

import os
import time
from collections import Counter, deque
from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.atomic import write_json_atomically
from rotorswarm.control.base import Command, Reference, StateEstimate
from rotorswarm.control.laws import AttitudeSetpoint
from rotorswarm.errors import ConfigError
from rotorswarm.formation.case import onboard_model
from rotorswarm.formation.metrics import formation_metrics
from rotorswarm.formation.specs import shape_from_spec
from rotorswarm.sim.clock import SimulatedClock, WallClock
from rotorswarm.sim.formation import formation_parts
from rotorswarm.sim.runner import Simulation
from rotorswarm.swarm.autopilot import Autopilot, AutopilotSettings, Flight
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.ground import ROLL_CALL_S, accept_state, roll_call
from rotorswarm.swarm.messages import (
    CONTROL_START,
    CONTROL_STOP,
    CONTROL_WAITING,
    Kind,
    Message,
    MessageError,
    ReplayWindow,
    encode,
    sensor_body,
    split_setpoint,
)
from rotorswarm.swarm.node import CommandGate, case_of
from rotorswarm.swarm.operator import MAX_COMMAND_BYTES, parse_command
from rotorswarm.swarm.playout import Playout
from rotorswarm.swarm.process import Status
from rotorswarm.swarm.security import session_security
from rotorswarm.swarm.transport import (
    Inbox,
    close_session,
    guarded,
    key,
    open_session,
    payload_bytes,
    stream_publisher,
)
from rotorswarm.trajectory import Hover

# A rotor command answering a sample up to this old is applied as it is (zero-order hold): five control
# periods of a stale command cannot tip a vehicle over, while taking over at the first late instant made
# the formation jitter under the ordinary deadline misses of a loaded machine.
HOLD_AFTER_S = 0.05
ANSWERING_PERIODS = 3  # real time: an agent that answered none of the last 3 samples is not waited for
# An attitude setpoint is flown closed loop by the autopilot's inner loop, so one this old still flies the
# vehicle level and on course (PX4 leaves offboard mode after 0.5 s): it rides out network delay and loss.
SETPOINT_HOLD_AFTER_S = 0.25
PLAYOUT_MAX_S = 0.12  # s: the largest automatic playout delay (swarm/playout.py), half the setpoint hold
# A setpoint's thrust above this multiple of the vehicle's largest, or body rates above this (rad/s), are
# not a command but a forgery.
MAX_SETPOINT_RATE = 20.0
SENT_KEPT = 512  # sample send times kept to time the round trips (5 s at 100 Hz)
MAX_ROUND_TRIPS = 200_000  # round trips kept per agent (33 min at 100 Hz)
# An agent's rotor speeds above this multiple of the plant's largest are not a command but a forgery.
MAX_SPEED_FACTOR = 2.0
# A vehicle tilted past this is upside down (the single-vehicle metrics' rule, sim/metrics.py): "flipped".
FLIP_TILT_DEG = 90.0
# A touchdown faster than this is not a landing but a crash (the autopilot lands at 0.25 m/s): "crashed".
CRASH_SPEED_M_S = 1.0
# A vehicle this far beyond the geofence is not in formation flight: its autopilot lands it.
FENCE_MARGIN_M = 1.0


class VehicleWatch:
    """Flips and crashes of the plant's vehicles, from the true state: the world's record of a vehicle lost.

    Attributes
    ----------
    flipped : ndarray of bool
        Past :data:`FLIP_TILT_DEG` (reported once, again only after it righted past 60°).
    crashed : ndarray of bool
        A touchdown faster than :data:`CRASH_SPEED_M_S`, until the vehicle flies again.
    """

    def __init__(self, plant) -> None:
        self.flipped = np.zeros(plant.n, bool)
        self.crashed = np.zeros(plant.n, bool)
        self._touchdowns = plant.touchdowns.copy()

    def update(self, p) -> list[tuple[str, int, str]]:
        """The new events ``(what, vehicle, why)`` since the last call."""
        out: list[tuple[str, int, str]] = []
        up = p.attitude[:, 2, 2]  # cos(tilt): body z against world z
        over = up < np.cos(np.deg2rad(FLIP_TILT_DEG))
        for i in np.flatnonzero(over & ~self.flipped):
            out.append(("flipped", int(i), f"tilted {np.degrees(np.arccos(np.clip(up[i], -1, 1))):.0f}° (past 90°)"))
        self.flipped = over | (self.flipped & (up < 0.5))  # righted: past 60° the other way
        new = np.flatnonzero(p.touchdowns > self._touchdowns)
        self._touchdowns = p.touchdowns.copy()
        for i in new:
            speed = float(p.touchdown_speed[i])
            if speed > CRASH_SPEED_M_S:
                self.crashed[i] = True
                out.append(("crashed", int(i), f"hit the ground at {speed:.2f} m/s"))
        self.crashed &= p.on_ground
        return out


class World(Simulation):
    """The swarm's vehicles, sensing and wind (``session``: an open Zenoh session, or one is opened on
    the world's endpoint)."""

    def __init__(self, cfg: SwarmConfig, log, session=None) -> None:
        self.cfg, self.log = cfg, log
        self.case = case_of(cfg)
        plant, ctrl, alloc, est, dist = formation_parts(self.case)
        # Real time: behind by more than two control periods, the clock slips instead of catching up in a
        # burst (a burst would hand every agent a run of samples it cannot answer in time).
        clock = SimulatedClock() if cfg.lockstep else WallClock(max_lag_s=2.0 / cfg.control_hz)
        super().__init__(
            plant, ctrl, alloc, Hover(np.zeros(3)), est, dist, clock=clock, command_source=self._agents_command
        )
        self.before_control.append(self._begin_instant)
        n = cfg.n
        self.nonce = int.from_bytes(os.urandom(4), "little")
        self.n_rotors = plant.params.n_rotors
        self.omega_max = np.asarray(plant.params.omega_max, float)  # (N, M)
        self.seq = 0
        self.landed = np.zeros(n, bool)
        self.ever_commanded = np.zeros(n, bool)
        model, allocator = onboard_model(self.case)  # what the vehicle's flight controller believes
        self.attitude_mode = cfg.command_mode == "attitude"
        hold_after = SETPOINT_HOLD_AFTER_S if self.attitude_mode else HOLD_AFTER_S
        self.autopilot = Autopilot(
            model,
            allocator,
            n,
            AutopilotSettings(
                hold_after_s=hold_after, land_after_s=max(cfg.command_timeout, hold_after), inner_hz=cfg.inner_hz
            ),
            attitude=self.attitude_mode,
        )
        self.max_thrust = self.allocator.speeds_to_wrench(self.omega_max)[:, 0]  # (N,) at every rotor's largest
        if self.attitude_mode and est is not None:
            # The flight controller's gyro feeds its inner loop: sampled at least at the loop's rate.
            est.imu.rate_hz = max(est.imu.rate_hz, cfg.inner_hz)
        self.fast_loops.append(("autopilot", cfg.inner_hz, self._inner))
        self.playout = Playout(n, 1.0 / cfg.inner_hz, cfg.playout_delay, max_delay_s=PLAYOUT_MAX_S)
        self._inner_t = -1.0
        self.held_instants = np.zeros(n, int)  # control instants a vehicle was flown by its autopilot
        self.watch = VehicleWatch(plant)  # flips and crashes, from the true state
        self.agent_cmd = self.rotor_cmd.copy()  # each agent's newest rotor-speed command (rotor-speed mode)
        # Each agent's newest attitude setpoint (attitude mode): thrust, R_ref, ω_ref.
        self.agent_sp = AttitudeSetpoint(np.zeros(n), np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3)))
        self.last_cmd_stamp = np.full(n, -np.inf)
        self._taken_cmd: list[Any] = [None] * n  # the message each vehicle's command was last taken from
        self.flown_stamp = np.full(n, -np.inf)  # the sample answered by the command each vehicle's autopilot has
        self.last_cmd_wall = np.full(n, -np.inf)
        self.agent_nonce: dict[int, int] = {}
        self.events: list[dict[str, Any]] = []
        # With transport = "tcp+udp" the session has a udp/ link beside each tcp/ one, for the control streams.
        self.session = session or open_session(cfg.listen_endpoints("world"), [], session_security(cfg, "world"))
        # A second process under an agent's id is taken once the first has been silent (RESTART_AFTER_S).
        self.motors = Inbox(
            self._accept_motor,
            on_reject=lambda w: log.warning("motor message rejected: %s", w),
            window=ReplayWindow(max_regress=1.0),
        )
        self.states = Inbox(
            self._accept_state,
            on_reject=lambda w: log.warning("state message rejected: %s", w),
            window=ReplayWindow(),
        )
        self.handler_errors: dict[str, int] = {}  # unexpected exceptions in the command handler, counted
        self._subs = [self.session.declare_subscriber(key(cfg.name, "motor", "*"), self.motors)]
        self.states_sub: Any = self.session.declare_subscriber(key(cfg.name, "state", "*"), self.states)
        self.shapes: list[dict[str, Any]] = [{"t": 0.0, "shape": cfg.shape, "altitude": cfg.altitude}]
        self._schedule = deque(cfg.schedule)  # the mission's shape changes (checked by the configuration)
        self.commands = CommandGate()
        self.late_commands = np.zeros(n, int)
        self._sent_at: dict[float, float] = {}  # sample stamp → when it was published (monotonic, s)
        self.round_trips: list[list[float]] = [[] for _ in range(n)]  # s: sample out → its command back
        self._t = 0.0
        self.sensor_pubs = [stream_publisher(self.session, key(cfg.name, "sensor", i)) for i in range(n)]
        self.control_pub = self.session.declare_publisher(key(cfg.name, "control"))
        self.status = Status(self.session, key(cfg.name, "status", "world"), "world", log)
        self._subs.append(
            self.session.declare_subscriber(
                key(cfg.name, "operator", "command"), guarded(self._on_command, self.handler_errors, log)
            )
        )
        # Ground stations: ROTORSWARM_MAVLINK=host:port[,host:port] shows every vehicle as a MAVLink system
        # (rotorswarm.bridges.mavlink.MavlinkTelemetry, watch only); unset, nothing is imported or sent.
        self.mavlink = None
        if os.environ.get("ROTORSWARM_MAVLINK"):
            from rotorswarm.bridges.mavlink import MavlinkTelemetry

            self.mavlink = MavlinkTelemetry.from_env(self, landed=lambda: self.landed)

    @property
    def late_ticks(self) -> int:
        """Real time: how often the world fell behind the wall clock and let it slip."""
        return self.clock.slips

    # -- message checks ------------------------------------------------------------------------------
    def _accept_motor(self, msg: Message) -> str | tuple[str, str] | None:
        want = Kind.SETPOINT if self.attitude_mode else Kind.MOTOR
        if msg.kind != want:
            return f"{msg.kind.name} on a motor key (the swarm's command mode is {self.cfg.command_mode})"
        i = msg.sender
        if i >= self.cfg.n:
            return f"unknown agent id {i} (the swarm has {self.cfg.n})"
        if want == Kind.MOTOR:
            if len(msg.body) != self.n_rotors:
                return f"agent {i}: {len(msg.body)} rotor speeds for a {self.n_rotors}-rotor vehicle"
            if (msg.body > MAX_SPEED_FACTOR * self.omega_max[i]).any():
                return "out of range", f"agent {i}: rotor speeds beyond {MAX_SPEED_FACTOR:g} × the largest"
        elif msg.body[0] > MAX_SPEED_FACTOR**2 * self.max_thrust[i] or np.abs(msg.body[5:8]).max() > MAX_SETPOINT_RATE:
            return "out of range", f"agent {i}: a setpoint's thrust or rates beyond what the vehicle can fly"
        # A command answers a sample the world has sent: a stamp ahead of the world's clock is forged (it
        # would count as an answer to every instant until then).
        if msg.stamp > self._t + 2.0 / self.cfg.control_hz:
            return "stamp ahead", f"agent {i}: command stamped ahead of the world's clock"
        owner = self.agent_nonce.get(i)
        silent = time.monotonic() - self.last_cmd_wall[i] > self.cfg.command_timeout
        if owner is not None and owner != msg.nonce and not silent:
            return "second process", f"a second process sends commands as agent {i}; keeping the first"
        if owner is not None and owner != msg.nonce:
            self.log.info("agent %d restarted: taking commands from its new process", i)
        self.agent_nonce[i] = msg.nonce
        if msg.stamp >= self.last_cmd_stamp[i] - 1e-9 or owner != msg.nonce:
            self.last_cmd_stamp[i] = msg.stamp
            self.last_cmd_wall[i] = time.monotonic()
        out = self._sent_at.get(round(msg.stamp, 6))
        if out is not None and len(self.round_trips[i]) < MAX_ROUND_TRIPS:
            rtt = time.monotonic() - out
            self.round_trips[i].append(rtt)
            if self.attitude_mode and rtt > self.cfg.deadline / self.cfg.control_hz:
                self.late_commands[i] += 1  # attitude mode does not wait for answers: late counted on arrival
        return None

    def _accept_state(self, msg: Message) -> str | None:
        return accept_state(msg, self.cfg.n)

    def _on_command(self, sample) -> None:
        """The world follows the operator's accepted shapes too (by the agents' rules: a well-formed,
        fresh command within its operator's window), to report the formation against them. Each kind of
        refusal is logged once and counted."""
        try:
            cmd = parse_command(payload_bytes(sample, MAX_COMMAND_BYTES), self.cfg)
        except MessageError as e:  # refused from its length, unread
            self._refuse_command("oversized command", str(e))
            return
        except ConfigError as e:
            self._refuse_command(str(e), str(e))
            return
        n_before = sum(self.commands.rejected.values())
        why = self.commands.admit(cmd.seq, cmd.op, cmd.stamp, time.time())
        if why is not None:
            if n_before < 20:
                self.log.info("operator command refused: %s", why)
            return
        if cmd.type == "shape":
            self.shapes.append({"t": self._t, "shape": cmd.spec, "altitude": cmd.altitude})
            self.log.info("t = %.2f s: operator command %d, new shape %s", self._t, cmd.seq, cmd.spec)

    def _refuse_command(self, reason: str, text: str) -> None:
        self.commands.refuse(reason)
        if self.commands.rejected.get(reason) == 1:
            self.log.info("operator command refused: %s", text)

    # -- start and stop --------------------------------------------------------------------------------
    def warm_up(self) -> None:
        """Load the compiled kernels before the clock starts, so that the first steps are on time."""
        p = self.plant
        saved = p.state.copy()
        p.step(self.rotor_cmd, 1)
        p.state[:] = saved

    def wait_for_agents(self, timeout: float = ROLL_CALL_S) -> list[int]:
        """Block until every agent has said it is there (its first STATE), or ``timeout``; returns the missing
        (:func:`~.ground.roll_call`: every second the world says whom it is still waiting for; a declaration
        lost on a ``udp/`` link had the world wait its whole minute for one agent in 2 of 10 runs across hosts)."""
        return roll_call(self.states, self.cfg.n, lambda i: self._control_msg(CONTROL_WAITING, i), self.log, timeout)

    def _control_msg(self, code: int, *args: float) -> None:
        self.seq += 1
        body = np.array([code, *args], float)
        self.control_pub.put(encode(Kind.CONTROL, 0, self.seq, 0.0, time.time(), self.nonce, body))

    # -- the control instant -------------------------------------------------------------------------
    def _begin_instant(self, t: float) -> None:
        """Before control instant ``t`` is sensed: note the time, and the mission's shapes now due."""
        self._t = t
        while self._schedule and t + 1e-9 >= self._schedule[0]["t"]:
            entry = self._schedule.popleft()
            if "land" in entry:  # the mission's landing: the agents land, the shape stays
                continue
            self.shapes.append({"t": t, "shape": entry["shape"], "altitude": entry.get("altitude", self.cfg.altitude)})
            self.log.info("t = %.2f s: scheduled shape %s", t, entry["shape"])

    def _agents_command(self, t: float, est: StateEstimate, ref: Reference) -> np.ndarray:
        """The rotor speeds at control instant ``t``: publish every vehicle's sensor data, wait for the
        agents' answers, and pass them through each vehicle's autopilot (:mod:`.autopilot`: a late agent's
        vehicle holds, a silent one's lands)."""
        cfg = self.cfg
        self._watch()
        self._publish(t, est)
        live = np.flatnonzero(~self.landed).tolist()
        if cfg.lockstep:
            self.motors.wait(lambda: all(self._answered(i, t) for i in live), cfg.command_timeout)
        elif self.attitude_mode:
            pass  # the autopilots close the fast loop: setpoints are taken as they come, nothing waits for them
        else:
            # Real time: the agents have until the deadline (by default one control period after the
            # sample went out) to answer this instant; the physics of the coming period then runs with the
            # answers that made it, applied from the instant of their sample — the latency within the
            # deadline is not modelled, as in lock-step — while late agents hold their last command and are
            # counted. Integrating a period takes far less wall time than a period, so the world keeps up
            # with the clock. The deadline counts from the sample's sending, not from the instant's due
            # time: a world catching up after a stall of its own still gives every agent its period to
            # answer each sample (counted from the due time, a 40 ms stall left the agents no time at all
            # for two instants, and six vehicles flew open loop at once: 5 cm altitude bumps).
            # Only the agents that are answering are waited for: one silent for more than ANSWERING_PERIODS
            # instants (stopped, gone) would cost every instant its whole deadline, and the world's clock
            # would slip for everyone (a 1.0 s stop of one agent let simulation time run 30 % slow); its
            # first command after the silence answers a recent sample, and from the next instant on it is
            # waited for again.
            assert isinstance(self.clock, WallClock)
            sent = time.monotonic()
            deadline = max(self.clock.wall_at(t), sent) + cfg.deadline / cfg.control_hz
            recent = t - ANSWERING_PERIODS / cfg.control_hz - 1e-9
            waited = [i for i in live if self.last_cmd_stamp[i] >= recent]
            self.motors.wait(lambda: all(self._answered(i, t) for i in waited), max(0.0, deadline - time.monotonic()))
            for i in live:
                if not self._answered(i, t) and self.ever_commanded[i]:
                    self.late_commands[i] += 1
        self._take_commands(t)
        p = self.plant
        # A vehicle whose agent has not spoken yet holds, and counts its silence from the start (t = 0).
        # In attitude mode a vehicle is its agent's from the first setpoint flown (a received one may still
        # wait in the playout buffer), and a setpoint's age is that of the one flown.
        answered = self.flown_stamp if self.attitude_mode else self.last_cmd_stamp
        changes = self.autopilot.decide(t, est, answered, p.on_ground)
        speeds = self._inner_at(t, est)
        for i, before, now in changes:
            if now == Flight.LANDED:
                speed = p.touchdown_speed[i]
                self._event(
                    "landed",
                    i,
                    f"no command for {cfg.command_timeout:.2f} s (failsafe); touched down at {speed:.2f} m/s",
                )
            elif now == Flight.DESCEND:
                self._event("descending", i, f"no command for {cfg.command_timeout:.2f} s (failsafe)")
            elif before == Flight.LANDED:
                self._event("took off", i, "its agent sends commands again")
            elif before == Flight.DESCEND:
                self._event("resumed", i, "its agent sends commands again")
        self.landed = self.autopilot.flight == Flight.LANDED
        self.held_instants += (self.autopilot.flight != Flight.AGENT) & self.ever_commanded
        return speeds

    def _take_commands(self, t: float) -> None:
        """Each agent's newest command at ``t``, as the vehicle's autopilot will fly it: in rotor-speed mode
        the newest that has arrived; in attitude mode the newest whose playout time has come (:mod:`.playout`:
        the setpoint answering sample s is flown from s + D, a variable link delay made a fixed one)."""
        for i in range(self.cfg.n):
            got = self.motors.get(i)
            if got is not None and got[0] is not self._taken_cmd[i]:  # new since the last take (500 Hz in
                self._taken_cmd[i] = got[0]  # attitude mode: each setpoint is decoded once)
                if self.attitude_mode:
                    self.playout.push(i, got[0].stamp, t, split_setpoint(got[0].body))
                else:
                    self.ever_commanded[i] = True
                    self.flown_stamp[i] = got[0].stamp
                    self.agent_cmd[i] = got[0].body
            if self.attitude_mode and (due := self.playout.due(i, t)) is not None:
                self.ever_commanded[i] = True
                self.flown_stamp[i] = due[0]
                self.agent_sp.thrust[i], self.agent_sp.attitude[i], self.agent_sp.rate[i] = due[1]

    def _inner_at(self, t: float, est: StateEstimate) -> np.ndarray:
        """The autopilot's inner loop at ``t`` (once per instant): the rotor speeds it sends."""
        self._inner_t = t
        return self.autopilot.inner(t, est, self.agent_sp if self.attitude_mode else self.agent_cmd)

    def _inner(self, t: float) -> None:
        """The inner-loop task between control instants (at a control instant it has already run)."""
        if t == self._inner_t:
            return
        if self.autopilot.passes_through(t):  # rotor-speed mode, all on their agents' commands: nothing changes
            return
        if self.attitude_mode:  # a setpoint is flown from the inner tick after it arrives, as a flight controller does
            self._take_commands(t)
        self.rotor_cmd = self._inner_at(t, self._estimated(t))
        w = self.allocator.speeds_to_wrench(self.rotor_cmd)
        self.command = Command(w[:, 0], w[:, 1:])

    @property
    def flipped(self) -> np.ndarray:
        return self.watch.flipped

    @property
    def crashed(self) -> np.ndarray:
        return self.watch.crashed

    def _watch(self) -> None:
        """Flips and crashes (:class:`VehicleWatch`), and the fence, as events."""
        p = self.plant
        for what, i, why in self.watch.update(p):
            self._event(what, i, why)
        # Out of the flight area by more than FENCE_MARGIN_M (true position): the autopilot lands it where it
        # is, whatever its agent sends, and the run reports it.
        lo, hi = np.array(self.cfg.geofence.low), np.array(self.cfg.geofence.high)
        lo[2] = -np.inf  # the ground is the floor; z_min is the formation's, not a wall
        out = ((p.position < lo - FENCE_MARGIN_M) | (p.position > hi + FENCE_MARGIN_M)).any(axis=1)
        for i in np.flatnonzero(out & ~self.autopilot.fenced):
            where = np.round(p.position[i], 2).tolist()
            self._event(
                "left the flight area", int(i), f"at {where}, beyond the geofence by > {FENCE_MARGIN_M} m: landed"
            )
        self.autopilot.fenced |= out

    def _answered(self, i: int, t: float) -> bool:
        return self.last_cmd_stamp[i] >= t - 1e-9

    def _publish(self, t: float, est: StateEstimate) -> None:
        acc = est.acceleration if est.acceleration is not None else np.zeros((self.cfg.n, 3))
        sent = time.time()
        self._sent_at[round(t, 6)] = time.monotonic()  # the round trip is timed on the world's own clock
        while len(self._sent_at) > SENT_KEPT:
            self._sent_at.pop(next(iter(self._sent_at)))
        self.seq += 1
        # Which of its agent's commands each vehicle flies now (the sample it answered), or −1: its autopilot's,
        # or a blend of both during a hand-back (the agent's observer must not take its command as applied
        # then: through a link that stalls every few tenths of a second the vehicle is handed back again and
        # again, flies mostly the hold's thrust, and an observer told otherwise wound up −15 N, then climbed it
        # out of the flight area).
        ap = self.autopilot
        settled = t - ap.handback_from >= ap.s.handback_s
        ours = (ap.flight == Flight.AGENT) & settled & np.isfinite(self.flown_stamp)
        flown = np.where(ours, self.flown_stamp, -1.0)
        for i, pub in enumerate(self.sensor_pubs):
            body = sensor_body(
                est.position[i], est.velocity[i], est.attitude[i], est.angular_velocity[i], acc[i], flown[i]
            )
            pub.put(encode(Kind.SENSOR, i, self.seq, t, sent, self.nonce, body))

    def _event(self, what: str, i: int, why: str) -> None:
        t = self._t
        self.events.append({"t": t, "event": what, "vehicle": i, "reason": why})
        self.status.event(what, f"vehicle {i}: {why}", vehicle=i, t=t)

    def close(self) -> None:
        if self.mavlink is not None:
            self.mavlink.close()
        try:
            self._control_msg(CONTROL_STOP)
            time.sleep(0.05)
        except Exception:
            pass
        close_session(self.session, log=self.log)  # bounded: the record is written after it


def swarm_metrics(
    cfg: SwarmConfig,
    log: dict[str, np.ndarray],
    flying: np.ndarray,
    shape_spec: dict | None = None,
    altitude: float | None = None,
    since: float = 0.0,
    until: float | None = None,
) -> dict[str, Any]:
    """The formation over the vehicles ``flying`` (their ids are the ring order) against ``shape_spec``
    (default: the configuration's), judged on the part of the run from ``since`` to ``until`` by
    :func:`~rotorswarm.formation.metrics.formation_metrics` (thesis 5.4).

    Returns ``flying`` (ids), ``final_position`` (every vehicle), and for two or more flying vehicles
    ``converged``, ``converged_at_s`` (None if not), ``shape_error_m``, ``balance_error`` and
    ``balance_error_peak`` over the window's last 2 s, and ``min_separation_m``.
    """
    altitude = cfg.altitude if shape_spec is None else altitude
    shape = shape_from_spec(shape_spec or cfg.shape, altitude=altitude)[0]
    keep = (log["t"] >= since - 1e-9) & (log["t"] <= (until if until is not None else np.inf) + 1e-9)
    t, P = log["t"][keep], log["position"][keep]
    ids = np.flatnonzero(flying)
    out: dict[str, Any] = {"flying": ids.tolist(), "final_position": P[-1].tolist() if len(P) else []}
    if len(P) == 0 or len(ids) < 2:
        return out
    # Balance physically (formation/metrics.py): the gaps between the agents in their order along the curve
    # at the window's end, not along the ring of ids, which the order repair does not follow.
    m = formation_metrics(t, P[:, ids], shape, altitude, spacing=cfg.spacing, spacing_s=cfg.spacing_s)
    out.update(
        converged=m["converged"],
        converged_at_s=m["time_s"],
        shape_error_m=m["shape_error_m"],
        balance_error=m["balance_error"],
        balance_error_peak=m["balance_error_peak"],
        min_separation_m=m["min_separation_m"],
    )
    return out


RECORD_EVERY_S = 1.0  # wall-clock seconds between the world's log parts and partial summaries


def run_world(cfg: SwarmConfig, run_dir: str | Path | None = None, progress=None) -> dict[str, Any]:
    """Run the world of ``cfg`` (the ``rotorswarm world`` process) and return its summary.

    With ``run_dir``, the log is written as it goes (``world.parts/``, one part per second of wall time,
    and a partial ``world.json`` with ``"complete": false``); at the end ``world.parquet``, the full
    ``world.json`` (``"complete": true``) and a ``COMPLETE`` marker replace them. A world killed with
    ``kill -9`` leaves the parts (:func:`rotorswarm.sim.chunks.read_log` reads them) and the partial summary.
    """
    from rotorswarm.swarm.process import ignore_interrupts, quiet_gc, setup_logging, terminate_as_interrupt

    terminate_as_interrupt()
    run_dir = Path(run_dir) if run_dir else None
    log = setup_logging("world", run_dir / "logs" if run_dir else None)
    world = World(cfg, log)
    log.info(
        "world up on %s: %d vehicles, %s", cfg.endpoint("world"), cfg.n, "lock-step" if cfg.lockstep else "real time"
    )
    interrupted = False
    missing: list[int] = []
    chunks = None
    if run_dir:  # the log as it goes: a kill -9 loses at most RECORD_EVERY_S of it (sim/chunks.py)
        from rotorswarm.sim.chunks import ChunkedLog

        for stale in ("COMPLETE", "world.json"):
            (run_dir / stale).unlink(missing_ok=True)
        chunks = ChunkedLog(world, run_dir, "world", RECORD_EVERY_S, {"swarm": cfg.name})

    def record(t: float) -> None:
        if chunks is not None and chunks.due():
            chunks.flush()
            partial = {"complete": False, "logged_until_s": t, "missing_at_start": missing, "events": world.events}
            write_json_atomically(run_dir / "world.json", partial)
        if progress is not None:
            progress(t)

    try:
        world.warm_up()
        quiet_gc()
        missing = world.wait_for_agents()
        world.states_sub.undeclare()  # the states were needed for the roll call only
        world.states_sub = None
        world._control_msg(CONTROL_START)
        log.info("started: %d of %d agents present", cfg.n - len(missing), cfg.n)
        res = world.run(cfg.duration, progress=record)
        interrupted = bool(res.info["interrupted"])
    except KeyboardInterrupt:
        interrupted = True
        res = None
        missing = []
    finally:
        ignore_interrupts()
        world.close()
    summary: dict[str, Any] = {"interrupted": interrupted, "missing_at_start": missing, "events": world.events}
    if res is not None:
        flying = ~world.landed & ~world.crashed & ~world.flipped & ~world.autopilot.fenced
        summary["lost"] = np.flatnonzero(world.crashed | world.flipped).tolist()  # at the end of the run
        summary["left_area"] = np.flatnonzero(world.autopilot.fenced).tolist()
        last = world.shapes[-1]
        summary.update(swarm_metrics(cfg, res.log, flying, last["shape"], last["altitude"], since=last["t"]))
        summary["shapes"] = world.shapes
        summary["realtime_factor"] = res.info["realtime_factor"]
        summary["late_ticks"] = world.late_ticks
        summary["late_commands"] = world.late_commands.tolist()
        # The world's own clock, both ways: a sample published → the command answering it accepted (ms).
        summary["round_trip_ms"] = [
            {"p50": round(1e3 * float(np.percentile(r, 50)), 2), "p99": round(1e3 * float(np.percentile(r, 99)), 2)}
            if r
            else None
            for r in world.round_trips
        ]
        summary["autopilot_instants"] = world.held_instants.tolist()  # instants flown by the autopilot
        if world.attitude_mode:  # the playout buffer (swarm/playout.py): each vehicle's delay at the end, and
            summary["playout_delay_ms"] = np.round(1e3 * world.playout.delay, 1).tolist()  # the setpoints
            summary["late_setpoints"] = world.playout.late.tolist()  # that came after their time
        summary["control_instants"] = round(res.info["sim_time_s"] * cfg.control_hz) + 1
        summary["rejected"] = dict(
            Counter(world.motors.rejected)
            + Counter(world.states.rejected)
            + Counter(world.commands.rejected)
            + Counter(world.handler_errors)
        )
        summary["rejected_by_reason"] = dict(Counter(world.motors.reasons) + Counter(world.states.reasons))
        if chunks is not None:
            chunks.complete(res)
    summary["complete"] = True
    if run_dir:
        write_json_atomically(run_dir / "world.json", summary)
        (run_dir / "COMPLETE").write_text("world.json world.parquet\n")
    log.info("world done: %s", {k: summary.get(k) for k in ("shape_error_m", "balance_error", "min_separation_m")})
    return summary
