"""One UAV's onboard software as its own process (``rotorswarm agent --id I``): its network I/O.

The agent connects the onboard node (:mod:`.node`: the per-UAV stack of chapter 5 and the allocator,
5.4) and the failsafe machine (:mod:`.failsafe`) to the world and the neighbours over Zenoh: it waits for
its own sensor samples, feeds them and the newest neighbour states to the node, publishes the node's
state and commands (rotor speeds, or attitude setpoints in the ``attitude`` command mode), follows the ring's subscriptions (:mod:`.ring`, erratum 14) and reports
status, refusals and a summary.

Control is triggered by each new sensor sample (100 Hz). The step never waits for the network in
real-time mode: it reads the newest state of each neighbour that the inbox holds. In lock-step mode it
waits (bounded) for its neighbours' states of the same instant, which makes a run repeatable.

Subscriptions follow need: links to all agents within reach exist from the start, but the agent listens
outwards on each side of the ring only up to the first live agent, which halves the state traffic of a
healthy ring.

Faults handled on board:

* a neighbour's data missing or stale, with no live replacement → the law's velocity is zero: hold;
* own sensor data stop for ``sensor_timeout`` → HOLDING for ``hold_time``, then LANDING (no command is
  sent: the vehicle's autopilot holds it level and lands it physically); when the data return — while
  landing, or within ``rejoin_timeout`` of the landing — the agent rejoins and flies on without a restart,
  else the process ends;
* a deaf link (connected, yet one way nothing arrives: a declaration lost on a ``udp/`` link) → the
  agent dials again (:meth:`Agent._check_link`): when the world flies none of its commands or sends no
  samples, when another agent reports hearing a neighbour this one does not hear (the *heard* mask of
  every STATE, :mod:`.hearing`), or when, before the start, the world keeps saying it waits for this agent;
* bad messages (oversized — refused from their length —, schema version, truncation, checksum,
  non-finite numbers, an unknown mode, a replayed or far-future sequence number, unknown or unlinked
  sender, a second process with this agent's id, a CONTROL stop not from the world's process) are dropped,
  logged once and counted per reason; refused operator commands (oversized, malformed, unstamped or too
  old, or a sequence number outside the operator's window: :class:`~.node.CommandGate`) are counted and
  reported with the reason. No message can raise in a Zenoh callback (:func:`~.transport.guarded`).
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections import Counter
from typing import Any

import numpy as np

from rotorswarm.atomic import write_json_atomically
from rotorswarm.bridges.link import LinkError, VehicleLink
from rotorswarm.errors import ConfigError
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.failsafe import Action, Failsafe
from rotorswarm.swarm.fleet import vehicle_of
from rotorswarm.swarm.hearing import DeafWatch, heard_mask
from rotorswarm.swarm.messages import (
    CONTROL_START,
    CONTROL_STOP,
    CONTROL_WAITING,
    MAX_MESSAGE_BYTES,
    Kind,
    Message,
    MessageError,
    Mode,
    ReplayWindow,
    decode,
    encode,
    sensor_flown,
    setpoint_body,
    state_body,
)
from rotorswarm.swarm.node import OnboardNode
from rotorswarm.swarm.operator import MAX_COMMAND_BYTES, parse_command
from rotorswarm.swarm.pilot import Pilot, open_link
from rotorswarm.swarm.process import Status, quiet_gc
from rotorswarm.swarm.ring import FLYING_MODES
from rotorswarm.swarm.security import session_security
from rotorswarm.swarm.transport import (
    Inbox,
    close_session,
    count,
    guarded,
    key,
    open_session,
    payload_bytes,
    stream_publisher,
)

# transport = "tcp+udp": an agent whose commands have not been the ones flown for this long (while it sent
# them), or that has had no sample for DEAF_AFTER_S, dials again (Agent._reconnect); then waits twice as long
# before the next, up to RECONNECT_MAX_S.
RECONNECT_AFTER_S = 2.0
DEAF_AFTER_S = 4.0
RECONNECT_MAX_S = 30.0
# … or that has been deaf for DEAF_PEER_S to an agent it subscribes to while another agent hears that one
# (swarm/hearing.py), checked every DEAF_CHECK_S.
DEAF_PEER_S = 3.0
DEAF_CHECK_S = 0.1
# … or, before the start, that has announced itself for WORLD_UNHEARD_S while the world said, all along,
# that it was still waiting for this agent (CONTROL "waiting": the world is deaf to its states).
WORLD_UNHEARD_S = 3.0
RECONNECT_LOG_MAX = 50  # the redials kept in the summary, with their reasons
# The stamp of the "I am here" states before the start: before any instant of the world's clock, so that
# in lock-step a neighbour's hello is never taken for its state of the first instant.
HELLO_STAMP = -1.0
# A new process of a neighbour (a new nonce) whose states are this much older than the last ones heard from
# its id is a replay, not a restart (a restarted agent's states carry the world's current time).
RESTART_REGRESS_S = 1.0
LANDING_MAX_S = 60.0  # the longest an agent flies its real vehicle down before it ends anyway
LANDING_NO_POSE_S = 1.0  # ... or without a pose for this long (its flight controller's failsafe lands it)
PREFLIGHT_S = 5.0  # a real vehicle whose pre-flight check has not passed this long after the first pose: refused
REFUSALS_PER_S = 20  # refused commands reported on the status channel per second, at most (all are counted)


class Agent:
    """Agent ``agent_id`` of the swarm ``cfg`` on the network (``session``: an open Zenoh session, or
    one is opened on the agent's endpoint, linked to the world and the agent's graph neighbours)."""

    def __init__(self, cfg: SwarmConfig, agent_id: int, log, session=None, vehicle: VehicleLink | None = None) -> None:
        self.node = OnboardNode(cfg, agent_id)
        # A real vehicle's flight controller (swarm/pilot.py), or None: the world's simulated vehicle.
        self.pilot = Pilot(vehicle, cfg, agent_id, log) if vehicle is not None else None
        self._first_sample_at: float | None = None
        self._last_command: tuple[float, np.ndarray] | None = None  # (stamp, body) of the last command sent
        self._landing_since: float | None = None  # when the agent began to fly its real vehicle down
        self.cfg, self.i, self.log = cfg, agent_id, log
        self.links = self.node.links
        self.nonce = int.from_bytes(os.urandom(4), "little")
        self.failsafe = Failsafe(
            cfg.sensor_timeout, cfg.hold_time, on_event=self._on_failsafe, rejoin_s=cfg.rejoin_timeout
        )
        self.reason = ""  # why the run ended
        self.seq = 0
        self.last_sensor_seq = -1
        self._taken: Message | None = None  # the sensor sample last taken
        self.last_t = 0.0
        self.stop = threading.Event()
        # Written by Zenoh's callbacks:
        self.duplicate = False  # another process publishes states as this agent
        self.world_nonce: int | None = None
        self.peer_nonce: dict[int, int] = {}
        self.suspect: set[int] = set()  # lock-step: neighbours that did not answer in time
        self.world_waits_for: set[int] = set()  # the agents the world said, before the start, it waited for
        self.control_rejected: dict[str, int] = {}  # CONTROL and operator messages refused, and handler errors
        self._refusal_window = [0.0, 0]  # (start, refusals reported) of the current second
        self.stats: dict[str, Any] = {
            "steps": 0,
            "missed_deadlines": 0,
            "skipped_samples": 0,
            "step_s": [],
            "missed_at": [],
        }
        # -- network --
        self.sensor = Inbox(
            self._accept_sensor,
            on_reject=lambda w: log.warning("sensor message rejected: %s", w),
            window=ReplayWindow(),  # a restarted world starts its clock again: no stamp check across nonces
        )
        self.peers = Inbox(
            self._accept_peer,
            loss=cfg.loss,
            delay=cfg.delay,
            seed=cfg.seed * 1000 + agent_id,
            on_reject=lambda w: log.warning("neighbour message rejected: %s", w),
            window=ReplayWindow(max_regress=RESTART_REGRESS_S),
        )
        self._peer_subs: dict[int, Any] = {}
        self.reconnects = 0
        self.reconnect_log: list[dict[str, Any]] = []
        self.deaf_watch = DeafWatch({k: cfg.links(k) for k in range(cfg.n)}, cfg.neighbour_timeout, DEAF_PEER_S)
        self._deaf_checked_at = -np.inf
        self._reconnect_wait = RECONNECT_AFTER_S
        self._reconnect_ok_at = 0.0
        self._world_at = -np.inf  # when the world's start (or its first sample) was learned (monotonic)
        try:
            self._connect(session, set(self.links))  # every neighbour until the first are heard from
        except Exception as e:
            raise ConfigError(
                "id",
                f"agent {agent_id} cannot listen on {cfg.endpoint(agent_id)} ({e}); is agent {agent_id} already running?",
            ) from None

    def _connect(self, session, listen_to: set[int]) -> None:
        """Open the Zenoh session (or take ``session``) and declare the publishers and subscriptions."""
        import zenoh

        cfg, agent_id, name, log = self.cfg, self.i, self.cfg.name, self.log
        # With transport = "tcp+udp" every link has a udp/ twin for the control streams (one Zenoh session,
        # two links per peer), and one side opens each pair's links: the higher id (the agents open theirs to
        # the world), so that no pair ends with two tcp/ links and no udp/ one.
        # In the firmware rig the rig's world (swarm/rig.py) hears every command too, for the lock-step.
        ground = ["world", "rig"] if cfg.firmware else ["world"]
        opens = [*ground, *(j for j in self.links if cfg.transport == "tcp" or j < agent_id)]
        tls = session_security(cfg, agent_id)  # a missing key is reported as `keys`, not as a taken port
        self.session = session or open_session(
            cfg.listen_endpoints(agent_id), [e for who in opens for e in cfg.endpoints_of(who)], tls
        )
        self.state_pub = stream_publisher(self.session, key(name, "state", agent_id))
        self.motor_pub = stream_publisher(self.session, key(name, "motor", agent_id))
        self.status = Status(self.session, key(name, "status", f"agent-{agent_id}"), f"agent/{agent_id}", log)
        self._subs = [self.session.declare_subscriber(key(name, "sensor", agent_id), self.sensor)]
        self._peer_subs = {}
        self._listen_to(listen_to)
        # Our own key too, from other processes only: a second process with this id is noticed.
        self._subs.append(
            self.session.declare_subscriber(
                key(name, "state", agent_id), self.peers, allowed_origin=zenoh.Locality.REMOTE
            )
        )
        self._subs.append(
            self.session.declare_subscriber(key(name, "control"), guarded(self._on_control, self.control_rejected, log))
        )
        self._subs.append(
            self.session.declare_subscriber(
                key(name, "operator", "command"), guarded(self._on_command, self.control_rejected, log)
            )
        )
        now = time.monotonic()
        self._connected_at = self._flown_at = self._sample_at = now
        self._commanding_since: float | None = None  # since when this agent has been sending commands
        self._last_command_at = -np.inf
        self._announcing_since: float | None = None  # the first "I am here" state on this session
        self._unheard: tuple[float, float] | None = None  # (first, last) "waiting for me" from the world

    def _check_link(self, now: float) -> None:
        """With ``transport = "tcp+udp"``: dial again (:meth:`_reconnect`) when the world has not flown this
        agent's commands for RECONNECT_AFTER_S while it sent them, or, once the world has started, no sample
        came for DEAF_AFTER_S (counted from the start, the last sample or the last dial, whichever is
        latest: counted from before the start, a world that had waited for another agent made every agent
        dial again at t = 0), or, while flying, this agent has been deaf for DEAF_PEER_S to an agent it
        subscribes to while another agent it hears reports hearing that one (:class:`~.hearing.DeafWatch`),
        or, before the start, the world has said for WORLD_UNHEARD_S that it is still waiting for this
        agent while it announced itself (:meth:`_world_deaf_for`)."""
        if self.cfg.transport != "tcp+udp" or now < self._reconnect_ok_at:
            return
        why = None
        commanding = self._commanding_since is not None and now - self._last_command_at < 0.5
        unflown = now - max(self._flown_at, self._commanding_since or now)
        silent = now - max(self._sample_at, self._connected_at, self._world_at)
        if commanding and unflown > RECONNECT_AFTER_S:
            why = f"the world has not flown my commands for {unflown:.1f} s"
        elif self.world_nonce is not None and silent > DEAF_AFTER_S:
            # (the world has started: its start, or its samples, came; before that no sample is due)
            why = f"no sample for {silent:.1f} s"
        elif self.world_nonce is None and (unheard := self._world_deaf_for(now)) is not None:
            why = f"the world has not heard me for {unheard:.1f} s (it says it is waiting for me)"
        elif self.world_nonce is not None and now - self._deaf_checked_at >= DEAF_CHECK_S:
            self._deaf_checked_at = now
            if self.failsafe.mode not in FLYING_MODES:
                self.deaf_watch.reset()  # deafness counts while flying only
            elif got := self.deaf_watch.check(now, self._peer_subs, self._neighbour_states(), self.last_t):
                why = f"agent {got[0]} unheard for {got[2]:.1f} s while agent {got[1]} hears it"
        if why is not None:
            self._reconnect(why)
            self._reconnect_ok_at = now + self._reconnect_wait
            self._reconnect_wait = min(2.0 * self._reconnect_wait, RECONNECT_MAX_S)

    def _world_deaf_for(self, now: float) -> float | None:
        """Before the start: how long the world has said it is waiting for this agent while it announced
        itself, if that is WORLD_UNHEARD_S or more and the world still says so (its last "waiting" is
        under 2 s old), else None."""
        if self._unheard is None or self._announcing_since is None or now - self._unheard[1] > 2.0:
            return None
        since = now - max(self._unheard[0], self._announcing_since)
        return since if since >= WORLD_UNHEARD_S else None

    def _reconnect(self, why: str) -> None:
        """Close the session and open a new one: new transports, on which every declaration is sent again.

        With ``transport = "tcp+udp"`` a pair's ``udp/`` link can come up before its ``tcp/`` one, and the
        declarations sent on it then are lost for good if a datagram is (Zenoh sends each once): one side
        never learns of the other's subscription (seen about once in eight 4-agent runs through 5 % loss:
        an agent's setpoints unheard for 9 s); and an acceptor can keep a ``udp/`` link whose opener gave
        up its handshake, and send into it until the link's lease ends. The agent notices from its samples
        — its commands are not the ones flown, or no sample comes —, from its neighbours — one it does not
        hear is heard by another (:mod:`.hearing`: a pair deaf one way from the start in 5 of 20 bare
        4-peer trials through 5 % loss here) —, or, before the start, from the world's "waiting" messages,
        and dials again."""
        self.reconnects += 1
        self.log.warning("reconnecting (%d): %s", self.reconnects, why)
        if len(self.reconnect_log) < RECONNECT_LOG_MAX:
            self.reconnect_log.append({"t": round(self.last_t, 3), "why": why})
        self.deaf_watch.reset()
        listen_to = set(self._peer_subs)
        for sub in [*self._subs, *self._peer_subs.values()]:
            try:
                sub.undeclare()
            except Exception:
                pass
        close_session(self.session, log=self.log)
        self._connect(None, listen_to)

    # -- message checks (Zenoh's thread) -----------------------------------------------------------
    def _accept_sensor(self, msg: Message) -> str | None:
        if msg.kind != Kind.SENSOR:
            return f"{msg.kind.name} on the sensor key"
        if msg.sender != self.i:
            return f"sensor data for vehicle {msg.sender} on agent {self.i}'s key"
        return None

    def _accept_peer(self, msg: Message) -> str | tuple[str, str] | None:
        if msg.kind != Kind.STATE:
            return f"{msg.kind.name} on a state key"
        j = msg.sender
        if j == self.i:
            self.duplicate = True
            return "second process", f"another process is publishing as agent {self.i}"
        if j not in self.links:
            return f"unknown agent id {j} (agent {self.i} links to {self.links})"
        old = self.peer_nonce.get(j)
        if old is not None and old != msg.nonce:
            self.log.info("agent %d restarted (new nonce); taking it back into the ring", j)
        self.peer_nonce[j] = msg.nonce
        return None

    def _refuse_control(self, why: str) -> None:
        if count(self.control_rejected, why, category="control message"):
            self.log.warning("control message rejected: %s", why)

    def _on_control(self, sample) -> None:
        """The world's start and stop. A stop is obeyed only from the world's process: sender 0 with the
        nonce of the world whose sensor samples (or start) this agent took."""
        try:
            msg = decode(payload_bytes(sample, MAX_MESSAGE_BYTES))
        except MessageError as e:
            self._refuse_control(str(e))
            return
        if msg.kind != Kind.CONTROL:
            self._refuse_control(f"{msg.kind.name} on the control key")
            return
        code = int(msg.body[0])
        if code == CONTROL_WAITING:  # before the start: the world has not heard agent body[1] yet
            who = int(msg.body[1])
            if msg.sender == 0 and self.world_nonce is None and who < self.cfg.n:
                self.world_waits_for.add(who)
                if who == self.i:
                    now = time.monotonic()
                    self._unheard = (self._unheard[0] if self._unheard else now, now)
            return
        if code == CONTROL_START and msg.sender == 0 and self.world_nonce is None:
            self.world_nonce = msg.nonce  # the world as learned at the start
            self._world_at = time.monotonic()
            return
        if code != CONTROL_STOP:
            return
        if msg.sender != 0 or self.world_nonce is None or msg.nonce != self.world_nonce:
            self._refuse_control("CONTROL stop not from the world's process")
            return
        self.reason = "the world ended the run"
        self.stop.set()
        with self.sensor.changed:  # wake the loop
            self.sensor.changed.notify_all()

    def _refused(self, why: str, **fields: Any) -> None:
        """Report a refused command on the status channel — at most :data:`REFUSALS_PER_S` a second (a
        flood of bad commands is counted, not echoed)."""
        now = time.monotonic()
        if now - self._refusal_window[0] >= 1.0:
            self._refusal_window = [now, 0]
        self._refusal_window[1] += 1
        if self._refusal_window[1] <= REFUSALS_PER_S:
            self.status.event("refused", why, **fields)

    def _on_command(self, sample) -> None:
        try:
            cmd = parse_command(payload_bytes(sample, MAX_COMMAND_BYTES), self.cfg)
        except MessageError as e:  # refused from its length, unread
            self.node.commands.refuse("oversized command")
            self._refused(f"command: {e}")
            return
        except ConfigError as e:
            self.node.commands.refuse(str(e))
            self._refused(str(e))
            return
        why = self.node.offer(cmd, time.time())
        if why is not None:
            self._refused(why, seq=cmd.seq)
            return
        self.status.event("accepted", f"command {cmd.seq} ({cmd.type})", seq=cmd.seq)

    def _on_failsafe(self, event: str, reason: str) -> None:
        if event == "landed":
            self.log.info("landed (%s)", reason)
        else:
            self.status.event(event, reason)

    # -- subscriptions -------------------------------------------------------------------------------------
    def _listen_to(self, want: set[int]) -> None:
        for j in want - set(self._peer_subs):
            self._peer_subs[j] = self.session.declare_subscriber(key(self.cfg.name, "state", j), self.peers)
        for j in set(self._peer_subs) - want:
            self._peer_subs.pop(j).undeclare()

    def _neighbour_states(self) -> dict[int, Message]:
        return {j: got[0] for j in self.links if (got := self.peers.get(j)) is not None}

    def _wait_for_neighbours(self, t: float) -> None:
        want = [j for j in self._peer_subs if j not in self.suspect]

        def fresh(j: int) -> bool:
            got = self.peers.latest.get(j)
            return got is not None and got[0].stamp >= t - 1e-9

        def ready() -> bool:
            return all(fresh(j) for j in want)

        if not self.peers.wait(ready, self.cfg.command_timeout):
            for j in want:
                if not fresh(j):
                    self.suspect.add(j)
                    self.log.warning("lock-step: agent %d did not answer at t = %.2f s", j, t)
        for j in list(self.suspect):
            if fresh(j):
                self.suspect.discard(j)

    # -- publishing ---------------------------------------------------------------------------------------
    def _send_state(self, t: float, position: np.ndarray, velocity: np.ndarray) -> None:
        self.seq += 1
        heard = heard_mask(self.links, self._neighbour_states(), t, self.cfg.neighbour_timeout)
        body = state_body(position, velocity, self.failsafe.mode, heard)
        self.state_pub.put(encode(Kind.STATE, self.i, self.seq, t, time.time(), self.nonce, body))

    def _send_motor(self, t: float, body: np.ndarray) -> None:
        """The command on the motor key: rotor speeds (MOTOR) or, in attitude mode, a SETPOINT."""
        self._last_command = (t, body)
        self.seq += 1
        now = time.monotonic()
        if self._commanding_since is None or now - self._last_command_at > 0.5:  # commanding again
            self._commanding_since = now
        self._last_command_at = now
        kind = Kind.SETPOINT if self.cfg.command_mode == "attitude" else Kind.MOTOR
        self.motor_pub.put(encode(kind, self.i, self.seq, t, time.time(), self.nonce, body))

    def _report_ring(self, changes: list[dict[str, Any]]) -> None:
        for c in changes:
            if "lost" in c:
                why = f"agent {c['lost']} silent since t = {c['last_heard']:.2f} s; ring now {c['ring']}"
                self.status.event("neighbour lost", why, **c)
            else:
                self.log.info("t = %.2f s: agent %d is a neighbour; ring now %s", c["t"], c["joined"], c["ring"])

    # -- the loop ------------------------------------------------------------------------------------------
    def _new_sample(self) -> bool:
        """Whether the inbox holds a sample not taken yet (by identity, not by its number: a sequence jump
        cannot starve the loop; the inbox's replay window has checked the numbers)."""
        got = self.sensor.latest.get(self.i)
        if got is None or got[0] is self._taken:
            return False
        old = self._taken
        if old is not None and got[0].nonce == old.nonce and got[0].stamp == old.stamp:
            # The same instant sent again: the firmware rig's world has not heard this instant's answers (a control
            # stream drops under load). Not a new sample; the answer goes out again.
            self._taken = got[0]
            if self._last_command is not None:
                self._send_motor(*self._last_command)
            return False
        return True

    def _take_sample(self) -> Message:
        msg, _ = self.sensor.latest[self.i]
        if self.world_nonce is not None and msg.nonce != self.world_nonce:
            self.log.info("the world restarted (new nonce)")
        elif self.last_sensor_seq >= 0 and msg.seq > self.last_sensor_seq + 1:
            self.stats["skipped_samples"] += msg.seq - self.last_sensor_seq - 1
        self.world_nonce = msg.nonce
        self._taken = msg
        self._sample_at = time.monotonic()
        if sensor_flown(msg.body) is not None:
            self._flown_at = self._sample_at
        self.last_sensor_seq = msg.seq
        self.last_t = msg.stamp
        return msg

    def _step(self, msg: Message, now: float) -> None:
        """The control step on sample ``msg``: state out (law ticks), node, motor command out."""
        t0 = time.monotonic()
        t, node = msg.stamp, self.node
        body = msg.body
        if self.pilot is not None:  # a real vehicle: its IMU into the pose, and nothing flies before it is armed
            if self._first_sample_at is None:
                self._first_sample_at = now
            body = self.pilot.fuse(msg.body, now)
            if not self.pilot.ready(body, now):
                if self.cfg.lockstep:  # answered, nothing flown: the lock-step moves on while the check runs
                    self._send_motor(t, setpoint_body(0.0, np.eye(3), np.zeros(3)))
                if now - self._first_sample_at > PREFLIGHT_S:
                    self.reason = f"pre-flight check failed: {'; '.join(self.pilot.problems)}"
                    self.log.error("%s: refusing to arm", self.reason)
                    self.status.event("refused", self.reason)
                    self.stop.set()
                return
            if why := self.pilot.lost(now):  # its vehicle no longer hears it: out of the formation, landing
                self.status.event("vehicle link lost", why)
                self.failsafe.land(now, f"vehicle link lost: {why}")
                return
            self.pilot.link.forward_pose(t, msg.body[0:3], msg.body[6:15].reshape(3, 3))
        law = node.law_tick
        if law:
            self._send_state(t, body[0:3], body[3:6])
            if self.cfg.lockstep:
                self._wait_for_neighbours(t)
        speeds, mode = node.step(t, body, self._neighbour_states())
        if law:
            self._report_ring(node.new_changes)
            self._listen_to(node.wanted)
        if self.failsafe.follow(now, mode, node.reason) and mode != Mode.LANDING:
            self.log.info("mode %s %s", mode.name, node.reason)
        if speeds is not None:
            # In lock-step an armed vehicle stays on the ground at idle until the take-off instant (the node runs
            # meanwhile, so that an operator's land or kill is taken at once: swarm/pilot.py LOCKSTEP_TAKEOFF_S).
            grounded = self.pilot is not None and self.cfg.lockstep and not self.pilot.may_take_off(t)
            # With a real vehicle: the setpoint flown, for the record (and lock-step).
            self._send_motor(t, setpoint_body(0.0, np.eye(3), np.zeros(3)) if grounded else speeds)
            if grounded:
                self.pilot.idle(t, body[6:15].reshape(3, 3))
            elif self.pilot is not None:
                self.pilot.fly(t, speeds, body[6:15].reshape(3, 3))
        elif self.pilot is not None:
            if node.killed:
                self.pilot.kill()
            else:
                self.pilot.land(node.reason)
        self.stats["steps"] += 1
        self.stats["step_s"].append(time.monotonic() - t0)
        # Deadline, on this host's clock only: the command must be out within `deadline` of a period after
        # the sample arrived (the world times the whole round trip on its own clock, `round_trip_ms`).
        arrived = self.sensor.latest.get(self.i)
        if (
            arrived is not None
            and arrived[0] is msg
            and time.time() - arrived[1] > self.cfg.deadline / self.cfg.control_hz
        ):
            self.stats["missed_deadlines"] += 1
            if len(self.stats["missed_at"]) < 200:
                self.stats["missed_at"].append(round(msg.stamp, 3))

    def _pilot_failsafe(self, action: Action, msg: Message | None, now: float) -> None:
        """The failsafe's hold and landing on a real vehicle (:mod:`.pilot`): no pose → held level on its IMU,
        then left to its flight controller's own failsafe; a landing with poses → told to land, or flown down;
        a vehicle link lost in flight → nothing (its flight controller's own failsafe lands it)."""
        p = self.pilot
        assert p is not None
        if p.link_lost:
            return
        if action == Action.HOVER:
            p.hold_level(now)
            return
        if p.link.lands_itself or msg is None:
            if p.link.lands_itself:
                p.land(self.failsafe.reason or self.node.reason or "landing")
            return
        if self._landing_since is None:
            self._landing_since = now
        p.land(self.node.reason or self.failsafe.reason or "landing")
        obs = self.node.stack.obs
        force = obs.force[0] if obs is not None else np.zeros(3)
        p.descend(msg.stamp, p.fuse(msg.body, now), force, self.node.model, self.node.allocator)

    def _landing_over(self, now: float) -> bool:
        """Whether a real vehicle's landing is over (touched down, killed, left to its flight controller — it
        lands by itself, or its link is lost —, or LANDING_MAX_S since it began), so that the agent may end."""
        p = self.pilot
        if p is None or p.killed or p.touched_down or p.link.lands_itself or p.link_lost or not p.armed_requested:
            return True
        if self._landing_since is None or now - self._sample_at > LANDING_NO_POSE_S:
            return True  # no pose to fly it down on: its flight controller's failsafe lands it
        return now - self._landing_since > LANDING_MAX_S

    def run(self) -> dict[str, Any]:
        """Fly until the world ends the run, the agent has landed, or it is stopped; returns the summary."""
        period = 1.0 / self.cfg.control_hz
        last_status = last_hello = 0.0
        self.node.warm_up()
        quiet_gc()
        cpu0, main0, wall0 = time.process_time(), time.thread_time(), time.monotonic()
        self.log.info("agent %d up: links %s, nonce %08x", self.i, self.links, self.nonce)
        try:
            while not self.stop.is_set():
                timeout = self.failsafe.wait_timeout(time.monotonic(), period)
                got = self.sensor.wait(lambda: self.stop.is_set() or self._new_sample(), timeout)
                if self.stop.is_set():
                    break
                now = time.monotonic()
                if self.duplicate and self.failsafe.mode == Mode.STARTING:
                    self.reason = f"another process already flies as agent {self.i}"
                    self.log.error("%s: refusing to fly", self.reason)
                    self.status.event("refused", self.reason)
                    break
                if now - last_status > 0.5:
                    self._report()
                    last_status = now
                msg = self._take_sample() if got else None
                self._check_link(now)
                action = self.failsafe.update(now, got)
                if action == Action.STEP:
                    assert msg is not None
                    self._step(msg, now)
                elif action == Action.ANNOUNCE:
                    if now - last_hello > 0.1:  # "I am here", at 10 Hz, before the start
                        self._send_state(HELLO_STAMP, np.zeros(3), np.zeros(3))
                        last_hello = now
                        if self._announcing_since is None:
                            self._announcing_since = now
                elif action.thrust is not None:  # hold, land, or done: the failsafe's own actions
                    if self.pilot is not None:  # a real vehicle: its flight controller, or the agent, lands it
                        self._pilot_failsafe(action, msg, now)
                        if action == Action.STOP and not self._landing_over(now):
                            continue
                    # No motor command: an open-loop guess of hover thrust from the agent's nominal model
                    # (which may be the wrong mass) would override the vehicle's autopilot, which has the
                    # true state and holds the vehicle level, then lands it physically (swarm/autopilot.py),
                    # as a flight controller does when its offboard computer goes silent.
                    if action == Action.STOP:
                        self.reason = self.failsafe.reason
                        break
        except KeyboardInterrupt:
            self.interrupted()
        if self.pilot is not None and self.pilot.armed_requested:  # a real vehicle lands when its run ends
            self.pilot.land(self.reason or "the run ended")
        wall = max(time.monotonic() - wall0, 1e-9)
        self.stats["cpu"] = {
            "process_percent": 100 * (time.process_time() - cpu0) / wall,
            "control_thread_percent": 100 * (time.thread_time() - main0) / wall,
        }
        return self.summary()

    def interrupted(self) -> None:
        """The process was stopped (Ctrl-C, SIGTERM): the run ends for the reason of the current mode."""
        self.reason = self.reason or self.failsafe.reason or "stopped"

    # -- reports -------------------------------------------------------------------------------------------
    def _rejected(self) -> dict[str, int]:
        """Every refused message and command, per reason text."""
        return dict(
            Counter(self.peers.rejected)
            + Counter(self.sensor.rejected)
            + Counter(self.node.commands.rejected)
            + Counter(self.control_rejected)
        )

    def _rejected_by_reason(self) -> dict[str, int]:
        """The rejections per category: the control path's (oversized, replayed/old, far-future, …), and
        the operator commands and CONTROL messages refused, in total."""
        out = Counter(self.peers.reasons) + Counter(self.sensor.reasons)
        out.update(
            {
                "operator command": sum(self.node.commands.rejected.values()),
                "control message": sum(self.control_rejected.values()),
            }
        )
        return {k: v for k, v in out.items() if v}

    def _report(self) -> None:
        nb = self.node.ring_now if self.node.planar else None
        self.status.report(
            mode=self.failsafe.mode.name.lower(),
            t=self.last_t,
            neighbours=list(nb) if nb else None,
            rejected=self._rejected_by_reason(),  # per category: a few keys, whatever is sent
            command=self.node.commands.last_seq,
        )

    def summary(self) -> dict[str, Any]:
        """What the agent did: its mode and why, steps and deadlines, traffic, rejections, ring changes."""
        ages = np.array(self.peers.ages) * 1e3
        steps = np.array(self.stats["step_s"]) * 1e3
        n = max(self.stats["steps"], 1)
        return {
            "id": self.i,
            "mode": self.failsafe.mode.name.lower(),
            "reason": self.reason,
            "steps": self.stats["steps"],
            "missed_deadlines": self.stats["missed_deadlines"],
            "missed_fraction": self.stats["missed_deadlines"] / n,
            "missed_at_s": self.stats["missed_at"],
            "skipped_samples": self.stats["skipped_samples"],
            "neighbour_messages": self.peers.received,
            "dropped_by_injection": self.peers.dropped,
            "neighbour_age_ms": _percentiles(ages),
            "step_ms": _percentiles(steps),
            # Attitude mode: each sample's stamp minus that of the setpoint its vehicle flew (the world's clock).
            "loop_delay_ms": _percentiles(1000.0 * np.asarray(self.node.loop_delays)),
            "observer_gain": round(self.node.observer_gain, 3),  # the force gain the loop delay left (1/s)
            "reconnects": self.reconnects,
            "reconnect_log": self.reconnect_log,  # world time and reason of each redial (the first 50)
            "rejected": self._rejected(),
            "rejected_by_reason": self._rejected_by_reason(),
            "mpc_failures": self.node.stack.failures,
            "ring_changes": self.node.ring.changes,
            "cpu": self.stats.get("cpu"),
            "vehicle": self.pilot.summary() if self.pilot is not None else {"vehicle": "sim"},
        }

    def close(self) -> None:
        if self.pilot is not None:
            self.pilot.link.close()
        close_session(self.session, log=self.log)


def _percentiles(a: np.ndarray) -> dict[str, float] | None:
    if not len(a):
        return None
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def run_agent(cfg: SwarmConfig, agent_id: int, run_dir=None, vehicle: str | None = None, bench: bool = False) -> int:
    """The ``rotorswarm agent`` process: fly agent ``agent_id``, write its summary to ``run_dir``; the exit
    code is 1 if another process already flies as this agent, 2 if its vehicle link cannot be used or its
    pre-flight check refused to arm (one line says why, before anything arms), else 0.

    ``vehicle`` (``KIND:ADDRESS``, :func:`~rotorswarm.bridges.link.parse_vehicle`) overrides the config's
    ``vehicles``; ``bench``: connect and read telemetry, never arm (every message not sent is logged to
    ``<run>/agent-I.bench.jsonl``)."""
    from pathlib import Path

    from rotorswarm.swarm.process import ignore_interrupts, setup_logging, terminate_as_interrupt

    terminate_as_interrupt()
    log = setup_logging(f"agent-{agent_id}", Path(run_dir) / "logs" if run_dir else None)
    address = vehicle_of(cfg.vehicles, agent_id, vehicle)
    link = None
    if address.kind != "sim":
        if cfg.command_mode != "attitude":
            raise ConfigError(
                "command_mode", f"{address.kind} flies attitude setpoints: the config must say 'attitude'"
            )
        try:
            link = open_link(address, cfg, bench=bench)
        except LinkError as e:
            log.error("vehicle: %s", e)
            print(f"error: vehicle: {e}", flush=True)
            return 2
    elif bench:
        raise ConfigError("bench", "bench mode needs a real vehicle (--vehicle betaflight:… or mavlink:…)")
    try:
        agent = Agent(cfg, agent_id, log, vehicle=link)
    except ConfigError as e:
        log.error("%s", e)
        if link is not None:
            link.close()
        raise
    try:
        summary = agent.run()
    except KeyboardInterrupt:  # stopped before or after the loop proper
        agent.interrupted()
        summary = agent.summary()
    finally:
        ignore_interrupts()
        agent.close()
    if run_dir:
        write_json_atomically(Path(run_dir) / f"agent-{agent_id}.json", summary)
        if link is not None and link.bench:
            with (Path(run_dir) / f"agent-{agent_id}.bench.jsonl").open("w") as f:
                f.writelines(json.dumps(m, default=float) + "\n" for m in link.bench_log)
    log.info("agent %d done: %s", agent_id, summary["reason"])
    if summary["reason"].startswith("pre-flight check failed"):
        return 2  # refused to arm: the one line is in the log and the status channel
    return 1 if summary["reason"].startswith("another process") else 0
