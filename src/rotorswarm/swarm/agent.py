"""One UAV's onboard software as its own process (``rotorswarm agent --id I``).

The agent runs the per-UAV stack of chapter 5 (:class:`OnboardFormation`: the balancing law (5.4) on its
own and its neighbours' positions, the velocity-mode MPC, attitude control and observer) and the
allocator, on its own sensor data from the world, and sends rotor-speed commands back.

Control is triggered by each new sensor sample (100 Hz). The step never waits for the network in
real-time mode: it reads the newest state of each neighbour that the inbox holds. In lock-step mode it
waits (bounded) for its neighbours' states of the same instant, which makes a run repeatable.

Neighbours and healing (erratum 14): agent ids are numbered along the shape when the swarm starts, so
the cycle graph is the ring of ids. An agent's previous (next) neighbour is the first *live* agent
before (after) it within ``reach`` places; an agent is live while its newest state is younger than
``neighbour_timeout`` in world time. A lost agent is thereby skipped within that time, and a restarted
one is taken back as soon as its states arrive again. The agent listens outwards on each side only up
to the first live agent: normally to its two ring neighbours, and to a second neighbour only while the
first one is gone (links to all agents within reach exist from the start; subscriptions follow need,
which halves the state traffic of a healthy ring).

Faults handled on board:

* a neighbour's data missing or stale, with no live replacement → the law's velocity is zero: hold;
* own sensor data stop for ``sensor_timeout`` → HOLDING (open-loop hover) for ``hold_time``, then
  LANDING (thrust below hover, motors off after 2 s) and the process ends;
* bad messages (schema version, truncation, checksum, unknown or unlinked sender, a second process with
  this agent's id) are dropped and logged with the reason.
"""

from __future__ import annotations

import json
import os
import threading
import time
from typing import Any

import numpy as np

from rotorswarm.control.base import Reference, StateEstimate
from rotorswarm.errors import ConfigError
from rotorswarm.formation.balancing import agent_velocity
from rotorswarm.formation.shapes import MovingShape
from rotorswarm.formation.stack import FormationController, formation_limits
from rotorswarm.swarm.config import SwarmConfig, is_planar
from rotorswarm.swarm.messages import Kind, Message, MessageError, Mode, decode, encode, split_sensor
from rotorswarm.swarm.operator import parse_command
from rotorswarm.swarm.process import Status, quiet_gc
from rotorswarm.swarm.transport import Inbox, key, open_session


class OnboardFormation(FormationController):
    """The formation stack for one vehicle (``n = 1``); the runtime sets :attr:`neighbour_positions`
    (the law's graph neighbours, ``(K, 3)`` or None when they are missing) and :attr:`nearby` (every agent
    heard from, for collision avoidance) before each update."""

    def reset(self) -> None:
        super().reset()
        self.neighbour_positions: np.ndarray | None = None
        self.nearby = np.zeros((0, 3))

    def _law(self, t: float, x: np.ndarray) -> np.ndarray:
        shape = self.shape.at(t) if isinstance(self.shape, MovingShape) else self.shape
        v = agent_velocity(shape, x[0], self.neighbour_positions, k_r=self.k_r, k_b=self.k_b, v_max=self.v_max)
        return v[None, :]

    def _safe(self, x: np.ndarray, v: np.ndarray, agents: np.ndarray | None = None) -> np.ndarray:
        if not len(self.nearby) and self.obstacles is None:
            return v
        return super()._safe(np.vstack([x, self.nearby]), v, agents=np.array([0]))  # this vehicle only


def case_of(cfg: SwarmConfig):
    """The single-process :class:`FormationCase` that this swarm runs: same vehicles, sensing, seed."""
    from rotorswarm.sim.formation import FormationCase

    return FormationCase(
        cfg.name,
        cfg.target(),
        np.asarray(cfg.start, float),
        duration=cfg.duration,
        altitude=cfg.altitude if is_planar(cfg.target()) else None,
        airframe=cfg.airframe,
        realistic=cfg.realistic,
        seed=cfg.seed,
        rate_hz=cfg.control_hz,
        extra={"min_separation": cfg.min_separation, "limits": formation_limits(cfg.geofence.low, cfg.geofence.high)},
    )


def ring_neighbours(i: int, n: int, reach: int, live) -> tuple[int, int] | None:
    """(previous, next) live agents of agent ``i`` around the ring of ids ``0..n−1``, looking at most
    ``reach`` places each way; None if one side has no live agent in reach (the agent then holds)."""
    prev = next((j for k in range(1, reach + 1) if (j := (i - k) % n) in live), None)
    nxt = next((j for k in range(1, reach + 1) if (j := (i + k) % n) in live), None)
    if prev is None or nxt is None:
        return None
    return prev, nxt


class Agent:
    def __init__(self, cfg: SwarmConfig, agent_id: int, log, session=None) -> None:
        from rotorswarm.sim.formation import onboard_model

        if not (isinstance(agent_id, int) and 0 <= agent_id < cfg.n):
            raise ConfigError("id", f"must be 0..{cfg.n - 1} for a swarm of {cfg.n}, got {agent_id!r}")
        self.cfg, self.i, self.log = cfg, agent_id, log
        self.nonce = int.from_bytes(os.urandom(4), "little")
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
        )
        self.links = cfg.links(agent_id)
        self.planar = is_planar(case.shape)
        self.mode = Mode.STARTING
        self.reason = ""
        self.seq = 0
        self.last_sensor_seq = -1
        self.stop = threading.Event()
        self.world_nonce: int | None = None
        self.peer_nonce: dict[int, int] = {}
        self.suspect: set[int] = set()  # lock-step: neighbours that did not answer in time
        self.pending_command = None
        self.last_command_seq = -1
        self.ring: tuple[int, int] | None = None
        self.ring_changes: list[dict[str, Any]] = []
        self.stats: dict[str, Any] = {
            "steps": 0,
            "missed_deadlines": 0,
            "skipped_samples": 0,
            "step_s": [],
            "missed_at": [],
        }
        self.hover_speed = float(np.sqrt(self.model.mass * self.model.gravity / self.allocator.B[0].sum()))
        # -- network --
        ends = [cfg.endpoint("world")] + [cfg.endpoint(j) for j in self.links]
        try:
            self.session = session or open_session(cfg.endpoint(agent_id), ends)
        except Exception as e:
            raise ConfigError(
                "id",
                f"agent {agent_id} cannot listen on {cfg.endpoint(agent_id)} ({e}); is agent {agent_id} already running?",
            ) from None
        name = cfg.name
        self.sensor = Inbox(self._accept_sensor, on_reject=lambda w: log.warning("sensor message rejected: %s", w))
        self.peers = Inbox(
            self._accept_peer,
            loss=cfg.loss,
            delay=cfg.delay,
            seed=cfg.seed * 1000 + agent_id,
            on_reject=lambda w: log.warning("neighbour message rejected: %s", w),
        )
        self._subs = [self.session.declare_subscriber(key(name, "sensor", agent_id), self.sensor)]
        import zenoh

        self._peer_subs: dict[int, Any] = {}
        self._listen_to(set(self.links))  # until the first neighbours are heard from
        # Our own key too, from other processes only: a second process with this id is noticed.
        self._subs.append(
            self.session.declare_subscriber(
                key(name, "state", agent_id), self.peers, allowed_origin=zenoh.Locality.REMOTE
            )
        )
        self._subs.append(self.session.declare_subscriber(key(name, "control"), self._on_control))
        self._subs.append(self.session.declare_subscriber(key(name, "operator", "command"), self._on_command))
        self.state_pub = self.session.declare_publisher(key(name, "state", agent_id), express=True)
        self.motor_pub = self.session.declare_publisher(key(name, "motor", agent_id), express=True)
        self.status = Status(self.session, key(name, "status", f"agent-{agent_id}"), f"agent/{agent_id}", log)

    # -- message checks (Zenoh's thread) -----------------------------------------------------------
    def _accept_sensor(self, msg: Message) -> str | None:
        if msg.kind != Kind.SENSOR:
            return f"{msg.kind.name} on the sensor key"
        if msg.sender != self.i:
            return f"sensor data for vehicle {msg.sender} on agent {self.i}'s key"
        return None

    def _accept_peer(self, msg: Message) -> str | None:
        if msg.kind != Kind.STATE:
            return f"{msg.kind.name} on a state key"
        j = msg.sender
        if j == self.i:
            self.duplicate = True
            return f"another process is publishing as agent {self.i}"
        if j not in self.links:
            return f"unknown agent id {j} (agent {self.i} links to {self.links})"
        old = self.peer_nonce.get(j)
        if old is not None and old != msg.nonce:
            self.log.info("agent %d restarted (new nonce); taking it back into the ring", j)
        self.peer_nonce[j] = msg.nonce
        return None

    def _on_control(self, sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes())
        except MessageError as e:
            self.log.warning("control message rejected: %s", e)
            return
        if msg.kind == Kind.CONTROL and int(msg.body[0]) == 2:
            self.reason = "the world ended the run"
            self.stop.set()
            with self.sensor.changed:  # wake the loop
                self.sensor.changed.notify_all()

    def _on_command(self, sample) -> None:
        try:
            cmd = parse_command(sample.payload.to_bytes(), self.cfg)
        except ConfigError as e:
            self.status.event("refused", str(e))
            return
        if cmd.seq <= self.last_command_seq:
            return
        self.last_command_seq = cmd.seq
        self.pending_command = cmd
        self.status.event("accepted", f"command {cmd.seq} ({cmd.type})", seq=cmd.seq)

    # -- the ring ---------------------------------------------------------------------------------------
    def _live(self, t: float) -> dict[int, Message]:
        out = {}
        for j in self.links:
            got = self.peers.get(j)
            if got is None:
                continue
            msg = got[0]
            if Mode(int(msg.body[6])) in (Mode.FLYING, Mode.HOLDING) and t - msg.stamp <= self.cfg.neighbour_timeout:
                out[j] = msg
        return out

    def ring_neighbours(self, live: dict[int, Message]) -> tuple[int, int] | None:
        return ring_neighbours(self.i, self.cfg.n, self.cfg.reach, live)

    # -- publishing ---------------------------------------------------------------------------------------
    def _send_state(self, t: float, position: np.ndarray, velocity: np.ndarray) -> None:
        body = np.concatenate([position, velocity, [float(self.mode)]])
        self.seq += 1
        self.state_pub.put(encode(Kind.STATE, self.i, self.seq, t, time.time(), self.nonce, body))

    def _send_motor(self, t: float, speeds: np.ndarray) -> None:
        self.seq += 1
        self.motor_pub.put(encode(Kind.MOTOR, self.i, self.seq, t, time.time(), self.nonce, speeds))

    # -- the control step -----------------------------------------------------------------------------------
    def step(self, msg: Message) -> None:
        t = msg.stamp
        p, v, R, w, a = split_sensor(msg.body)
        est = StateEstimate(p[None], v[None], R[None], w[None], a[None])
        stack = self.stack
        if self.pending_command is not None:
            cmd, self.pending_command = self.pending_command, None
            if cmd.type == "land":
                self._begin_landing("the operator asked to land")
                return
            stack.set_shape(cmd.shape, cmd.altitude)
            self.planar = is_planar(cmd.shape)
        law_tick = stack._tick % stack._every == 0
        if law_tick:
            self._send_state(t, p, v)
            if self.cfg.lockstep:
                self._wait_for_neighbours(t)
            live = self._live(t)
            stack.nearby = np.array([m.body[:3] for m in live.values()]).reshape(-1, 3)
            if self.planar:
                nb = self.ring_neighbours(live)
                stack.neighbour_positions = None if nb is None else np.array([live[j].body[:3] for j in nb])
                if nb is not None and nb != self.ring:
                    if self.ring is not None:
                        self._ring_changed(t, nb)
                    self.ring = nb
                self._listen_to(self._wanted(live))
            else:
                stack.neighbour_positions = stack.nearby if len(live) else None
            holding = stack.neighbour_positions is None
            new_mode = Mode.HOLDING if holding else Mode.FLYING
            if new_mode != self.mode:
                self.mode = new_mode
                self.reason = "no live neighbour on one side of the ring" if holding else ""
                self.log.info("mode %s %s", self.mode.name, self.reason)
        cmd = stack.safe_update(t, est, Reference.hold(p[None], 0.0))
        speeds = self.allocator(cmd.thrust, cmd.torque)
        stack.applied(t, self.allocator.speeds_to_wrench(speeds))
        self._send_motor(t, speeds[0])

    def _wanted(self, live) -> set[int]:
        """On each side of the ring, the agents up to and including the first live one (within reach)."""
        want = set()
        for side in (-1, 1):
            for k in range(1, self.cfg.reach + 1):
                j = (self.i + side * k) % self.cfg.n
                want.add(j)
                if j in live:
                    break
        return want

    def _listen_to(self, want: set[int]) -> None:
        for j in want - set(self._peer_subs):
            self._peer_subs[j] = self.session.declare_subscriber(key(self.cfg.name, "state", j), self.peers)
        for j in set(self._peer_subs) - want:
            self._peer_subs.pop(j).undeclare()

    def _ring_changed(self, t: float, nb: tuple[int, int]) -> None:
        """Log a healed or restored ring: who was lost (and how long after its last message), who joined."""
        old = set(self.ring or ()) - set(nb or ())
        for j in sorted(old):
            got = self.peers.latest.get(j)
            heard = got[0].stamp if got is not None else float("nan")
            change = {"t": t, "lost": j, "last_heard": heard, "detected_after_s": t - heard, "ring": nb}
            self.ring_changes.append(change)
            self.status.event("neighbour lost", f"agent {j} silent since t = {heard:.2f} s; ring now {nb}", **change)
        for j in sorted(set(nb or ()) - set(self.ring or ())):
            self.ring_changes.append({"t": t, "joined": j, "ring": nb})
            self.log.info("t = %.2f s: agent %d is a neighbour; ring now %s", t, j, nb)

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

    def _begin_landing(self, why: str) -> None:
        self.mode = Mode.LANDING
        self.reason = why
        self.status.event("landing", why)

    def _open_loop(self, factor: float) -> None:
        self._send_motor(self.last_t, np.full(self.n_rotors, self.hover_speed * np.sqrt(factor)))

    def warm_up(self) -> None:
        """One step of the stack on a made-up hover, then a reset: compiled kernels and the QP solver are
        loaded before the first real sample, so the first steps meet their deadlines."""
        alt = self.stack.altitude or 1.0
        est = StateEstimate(
            np.array([[0.0, 0.0, alt]]), np.zeros((1, 3)), np.eye(3)[None], np.zeros((1, 3)), np.zeros((1, 3))
        )
        for k in range(3):
            cmd = self.stack.safe_update(0.01 * k, est, Reference.hold(est.position, 0.0))
            speeds = self.allocator(cmd.thrust, cmd.torque)
            self.stack.applied(0.01 * k, self.allocator.speeds_to_wrench(speeds))
        self.stack.reset()
        self.allocator.command_count = self.allocator.saturated_count = self.allocator.yaw_limited_count = 0

    # -- the loop ------------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        cfg = self.cfg
        period = 1.0 / cfg.control_hz
        self.duplicate = False
        self.last_t = 0.0
        last_sensor_wall = None
        hold_since = None
        land_since = None
        last_status = last_hello = 0.0
        self.warm_up()
        quiet_gc()
        cpu0, main0, wall0 = time.process_time(), time.thread_time(), time.monotonic()
        self.log.info("agent %d up: links %s, nonce %08x", self.i, self.links, self.nonce)
        try:
            while not self.stop.is_set():
                got = self.sensor.wait(
                    lambda: (
                        self.stop.is_set()
                        or ((m := self.sensor.latest.get(self.i)) is not None and m[0].seq > self.last_sensor_seq)
                    ),
                    period
                    if self.mode in (Mode.HOLDING, Mode.LANDING) or last_sensor_wall is None
                    else cfg.sensor_timeout,
                )
                if self.stop.is_set():
                    break
                now = time.monotonic()
                if self.duplicate and self.mode == Mode.STARTING:
                    self.reason = f"another process already flies as agent {self.i}"
                    self.log.error("%s: refusing to fly", self.reason)
                    self.status.event("refused", self.reason)
                    break
                if now - last_status > 0.5:
                    self._report()
                    last_status = now
                if self.mode == Mode.LANDING:
                    if land_since is None:
                        land_since = now
                    if now - land_since > 2.0:
                        self._open_loop(0.0)
                        self.mode = Mode.LANDED
                        self.log.info("landed (%s)", self.reason)
                        break
                    self._open_loop(0.8)
                    continue
                if got:
                    msg, _ = self.sensor.latest[self.i]
                    if self.world_nonce is not None and msg.nonce != self.world_nonce:
                        self.log.info("the world restarted (new nonce)")
                    self.world_nonce = msg.nonce
                    if self.last_sensor_seq >= 0 and msg.seq > self.last_sensor_seq + 1:
                        self.stats["skipped_samples"] += msg.seq - self.last_sensor_seq - 1
                    self.last_sensor_seq = msg.seq
                    last_sensor_wall = now
                    hold_since = None
                    if self.mode == Mode.STARTING:
                        self.mode = Mode.FLYING
                    self.last_t = msg.stamp
                    t0 = time.monotonic()
                    self.step(msg)
                    dt = time.monotonic() - t0
                    self.stats["steps"] += 1
                    self.stats["step_s"].append(dt)
                    # Deadline: the command must be out within `deadline` of a period after the sample.
                    if time.time() - msg.sent > cfg.deadline * period:
                        self.stats["missed_deadlines"] += 1
                        if len(self.stats["missed_at"]) < 200:
                            self.stats["missed_at"].append(round(msg.stamp, 3))
                    continue
                if last_sensor_wall is None:
                    if now - last_hello > 0.1:  # "I am here", at 10 Hz, before the start
                        self._send_state(0.0, np.zeros(3), np.zeros(3))
                        last_hello = now
                    continue
                # No new sensor sample in time: hold (open-loop hover), then land.
                if hold_since is None:
                    hold_since = now
                    self.mode = Mode.HOLDING
                    self.status.event("holding", f"no sensor data for {cfg.sensor_timeout:.2f} s")
                if now - hold_since > cfg.hold_time:
                    self._begin_landing(f"no sensor data for {cfg.sensor_timeout + cfg.hold_time:.2f} s")
                    continue
                self._open_loop(1.0)
        except KeyboardInterrupt:
            self.reason = self.reason or "stopped"
        wall = max(time.monotonic() - wall0, 1e-9)
        self.stats["cpu"] = {
            "process_percent": 100 * (time.process_time() - cpu0) / wall,
            "control_thread_percent": 100 * (time.thread_time() - main0) / wall,
        }
        return self.summary()

    def _report(self) -> None:
        nb = self.ring_neighbours(self._live(self.last_t)) if self.planar else None
        self.status.report(
            mode=self.mode.name.lower(),
            t=self.last_t,
            neighbours=list(nb) if nb else None,
            rejected=dict(self.peers.rejected, **self.sensor.rejected),
            command=self.last_command_seq,
        )

    def summary(self) -> dict[str, Any]:
        ages = np.array(self.peers.ages) * 1e3
        steps = np.array(self.stats["step_s"]) * 1e3
        n = max(self.stats["steps"], 1)
        return {
            "id": self.i,
            "mode": self.mode.name.lower(),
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
            "rejected": dict(self.peers.rejected, **self.sensor.rejected),
            "mpc_failures": self.stack.failures,
            "ring_changes": self.ring_changes,
            "cpu": self.stats.get("cpu"),
        }

    def close(self) -> None:
        try:
            self.session.close()
        except Exception:
            pass


def _percentiles(a: np.ndarray) -> dict[str, float] | None:
    if not len(a):
        return None
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def run_agent(cfg: SwarmConfig, agent_id: int, run_dir=None) -> int:
    from pathlib import Path

    from rotorswarm.swarm.process import ignore_interrupts, setup_logging, terminate_as_interrupt

    terminate_as_interrupt()
    log = setup_logging(f"agent-{agent_id}", Path(run_dir) / "logs" if run_dir else None)
    try:
        agent = Agent(cfg, agent_id, log)
    except ConfigError as e:
        log.error("%s", e)
        raise
    try:
        summary = agent.run()
    except KeyboardInterrupt:  # stopped before or after the loop proper
        agent.reason = agent.reason or "stopped"
        summary = agent.summary()
    finally:
        ignore_interrupts()
        agent.close()
    if run_dir:
        (Path(run_dir) / f"agent-{agent_id}.json").write_text(json.dumps(summary, indent=2))
    log.info("agent %d done: %s", agent_id, summary["reason"])
    return 1 if summary["reason"].startswith("another process") else 0
