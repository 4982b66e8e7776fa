"""The world process (``rotorswarm world``): physics and sensing for every vehicle of the swarm.

It is the single-process formation simulation of :mod:`rotorswarm.sim.formation` — the same vehicles
(mismatch, crooked rotors), wind, motion capture, IMU and estimator, from the same seed — with the
controller replaced by the network: at every control instant (100 Hz) the world publishes each vehicle's
sensor data (the output of its sensing chain: pose, filtered velocity, attitude and rates) and applies the
newest rotor-speed command each agent has sent (zero-order hold).

* Real time (default): the world's clock follows the wall clock; commands are taken as they come.
* Lock-step: at each control instant the world waits until every live agent has answered that instant
  (bounded by ``command_timeout``), so a run is repeatable and equals the single-process run.

A vehicle whose agent is silent for ``command_timeout`` is treated as landed by its autopilot's failsafe:
the world puts it on the ground below where it was (z = 0, level, rotors stopped) and keeps publishing
its sensor data, so that a restarted agent finds it there and takes off again. The ground is a plane
z = 0 that vehicles cannot sink through.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.control.base import Command, StateEstimate
from rotorswarm.formation.balancing import balance_error, cycle_neighbours
from rotorswarm.formation.shapes import MovingShape
from rotorswarm.sim.runner import Simulation
from rotorswarm.swarm.config import SwarmConfig, is_planar
from rotorswarm.swarm.messages import Kind, Message, encode, sensor_body
from rotorswarm.swarm.transport import Inbox, key, open_session
from rotorswarm.trajectory import Hover


class World(Simulation):
    def __init__(self, cfg: SwarmConfig, log, session=None) -> None:
        from rotorswarm.sim.formation import formation_parts
        from rotorswarm.swarm.agent import case_of

        self.cfg, self.log = cfg, log
        self.case = case_of(cfg)
        plant, ctrl, alloc, est, dist = formation_parts(self.case)
        super().__init__(plant, ctrl, alloc, Hover(np.zeros(3)), est, dist)
        n = cfg.n
        self.nonce = int.from_bytes(os.urandom(4), "little")
        self.n_rotors = plant.params.n_rotors
        self.seq = 0
        self.landed = np.zeros(n, bool)
        self.ever_commanded = np.zeros(n, bool)
        self.last_cmd_stamp = np.full(n, -np.inf)
        self.last_cmd_wall = np.full(n, -np.inf)
        self.agent_nonce: dict[int, int] = {}
        self.events: list[dict[str, Any]] = []
        self.session = session or open_session(cfg.endpoint("world"), [])
        self.motors = Inbox(self._accept_motor, on_reject=lambda w: log.warning("motor message rejected: %s", w))
        self.states = Inbox(self._accept_state, on_reject=lambda w: log.warning("state message rejected: %s", w))
        self._subs = [self.session.declare_subscriber(key(cfg.name, "motor", "*"), self.motors)]
        self.states_sub = self.session.declare_subscriber(key(cfg.name, "state", "*"), self.states)
        self._subs.append(self.session.declare_subscriber(key(cfg.name, "operator", "command"), self._on_command))
        self.shapes: list[dict[str, Any]] = [{"t": 0.0, "shape": cfg.shape, "altitude": cfg.altitude}]
        self.sensor_pubs = [self.session.declare_publisher(key(cfg.name, "sensor", i), express=True) for i in range(n)]
        self.control_pub = self.session.declare_publisher(key(cfg.name, "control"))
        from rotorswarm.swarm.process import Status

        self.status = Status(self.session, key(cfg.name, "status", "world"), "world", log)
        self.wall0: float | None = None
        self.late_ticks = 0
        self.late_commands = np.zeros(n, int)
        self._t = 0.0

    # -- message checks ------------------------------------------------------------------------------
    def _accept_motor(self, msg: Message) -> str | None:
        if msg.kind != Kind.MOTOR:
            return f"{msg.kind.name} on a motor key"
        i = msg.sender
        if i >= self.cfg.n:
            return f"unknown agent id {i} (the swarm has {self.cfg.n})"
        if len(msg.body) != self.n_rotors:
            return f"agent {i}: {len(msg.body)} rotor speeds for a {self.n_rotors}-rotor vehicle"
        owner = self.agent_nonce.get(i)
        silent = time.monotonic() - self.last_cmd_wall[i] > self.cfg.command_timeout
        if owner is not None and owner != msg.nonce and not silent:
            return f"a second process sends commands as agent {i}; keeping the first"
        if owner is not None and owner != msg.nonce:
            self.log.info("agent %d restarted: taking commands from its new process", i)
        self.agent_nonce[i] = msg.nonce
        if msg.stamp >= self.last_cmd_stamp[i] - 1e-9 or owner != msg.nonce:
            self.last_cmd_stamp[i] = msg.stamp
            self.last_cmd_wall[i] = time.monotonic()
        return None

    def _accept_state(self, msg: Message) -> str | None:
        if msg.kind != Kind.STATE:
            return f"{msg.kind.name} on a state key"
        if msg.sender >= self.cfg.n:
            return f"unknown agent id {msg.sender} (the swarm has {self.cfg.n})"
        return None

    def _on_command(self, sample) -> None:
        """The world follows the operator's accepted shapes too, to report the formation against them."""
        from rotorswarm.errors import ConfigError
        from rotorswarm.swarm.operator import parse_command

        try:
            cmd = parse_command(sample.payload.to_bytes(), self.cfg)
        except ConfigError as e:
            self.log.info("operator command refused: %s", e)
            return
        if cmd.type == "shape":
            self.shapes.append({"t": self._t, "shape": cmd.spec, "altitude": cmd.altitude})
            self.log.info("t = %.2f s: operator command %d, new shape %s", self._t, cmd.seq, cmd.spec)

    # -- start and stop --------------------------------------------------------------------------------
    def warm_up(self) -> None:
        """Load the compiled kernels before the clock starts, so that the first steps are on time."""
        p = self.plant
        saved = p.state.copy()
        p.step(self.rotor_cmd, 1)
        p.state[:] = saved

    def wait_for_agents(self, timeout: float = 60.0) -> list[int]:
        """Block until every agent has said it is there (its first STATE), or ``timeout``; returns the missing."""
        ok = self.states.wait(lambda: len(self.states.latest) >= self.cfg.n, timeout)
        missing = [i for i in range(self.cfg.n) if i not in self.states.latest]
        if not ok:
            self.log.warning("starting without agents %s", missing)
        return missing

    def _control_msg(self, code: int) -> None:
        self.seq += 1
        self.control_pub.put(encode(Kind.CONTROL, 0, self.seq, 0.0, time.time(), self.nonce, np.array([code])))

    # -- the control instant -------------------------------------------------------------------------
    def _control(self, t: float) -> None:
        cfg = self.cfg
        self._t = t
        if self.wall0 is None:
            self.wall0 = time.monotonic()
        if not cfg.lockstep:
            lag = self.wall0 + t - time.monotonic()
            if lag > 0:
                time.sleep(lag)
            elif lag < -2.0 / cfg.control_hz:
                # Behind by more than two control periods: let the clock slip instead of catching up in
                # a burst (a burst would hand every agent a run of samples it cannot answer in time).
                self.late_ticks += 1
                self.wall0 -= lag
        self._ground()
        est, _ = self._sense(t)
        self._publish(t, est)
        live = np.flatnonzero(~self.landed).tolist()
        if cfg.lockstep:
            self.motors.wait(lambda: all(self._answered(i, t) for i in live), cfg.command_timeout)
        else:
            # Real time: the agents have until the deadline (by default one control period) to answer
            # this instant; the physics of the coming period then runs with the answers that made it,
            # applied from the instant of their sample — the latency within the deadline is not modelled,
            # as in lock-step — while late agents hold their last command and are counted. Integrating a
            # period takes far less wall time than a period, so the world keeps up with the clock.
            deadline = self.wall0 + t + cfg.deadline / cfg.control_hz
            self.motors.wait(lambda: all(self._answered(i, t) for i in live), max(0.0, deadline - time.monotonic()))
            for i in live:
                if not self._answered(i, t) and self.ever_commanded[i]:
                    self.late_commands[i] += 1
        now = time.monotonic()
        for i in range(cfg.n):
            got = self.motors.get(i)
            if got is not None and now - self.last_cmd_wall[i] <= cfg.command_timeout:
                if self.landed[i]:
                    self.landed[i] = False
                    self._event("took off", i, "its agent sends commands again")
                self.ever_commanded[i] = True
                self.rotor_cmd[i] = got[0].body
            elif self.ever_commanded[i] and not self.landed[i]:
                self.landed[i] = True
                self._event("landed", i, f"no command for {cfg.command_timeout:.2f} s (failsafe)")
        self._ground()
        w = self.allocator.speeds_to_wrench(self.rotor_cmd)
        self.command = Command(w[:, 0], w[:, 1:])

    def _answered(self, i: int, t: float) -> bool:
        return self.last_cmd_stamp[i] >= t - 1e-9

    def _ground(self) -> None:
        p = self.plant
        for i in np.flatnonzero(self.landed):
            yaw = np.arctan2(p.attitude[i, 1, 0], p.attitude[i, 0, 0])
            c, s = np.cos(yaw), np.sin(yaw)
            p.position[i, 2] = 0.0
            p.velocity[i] = 0.0
            p.attitude[i] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
            p.angular_velocity[i] = 0.0
            p.rotor_speed[i] = 0.0
            self.rotor_cmd[i] = 0.0
        below = p.position[:, 2] < 0
        if below.any():
            p.position[below, 2] = 0.0
            p.velocity[below, 2] = np.maximum(p.velocity[below, 2], 0.0)

    def _publish(self, t: float, est: StateEstimate) -> None:
        acc = est.acceleration if est.acceleration is not None else np.zeros((self.cfg.n, 3))
        sent = time.time()
        self.seq += 1
        for i, pub in enumerate(self.sensor_pubs):
            body = sensor_body(est.position[i], est.velocity[i], est.attitude[i], est.angular_velocity[i], acc[i])
            pub.put(encode(Kind.SENSOR, i, self.seq, t, sent, self.nonce, body))

    def _event(self, what: str, i: int, why: str) -> None:
        t = self._t
        self.events.append({"t": t, "event": what, "vehicle": i, "reason": why})
        self.status.event(what, f"vehicle {i}: {why}", vehicle=i, t=t)

    def close(self) -> None:
        try:
            self._control_msg(2)
            time.sleep(0.05)
            self.session.close()
        except Exception:
            pass


def swarm_metrics(
    cfg: SwarmConfig,
    log: dict[str, np.ndarray],
    flying: np.ndarray,
    shape_spec: dict | None = None,
    altitude: float | None = None,
    since: float = 0.0,
    until: float | None = None,
) -> dict[str, Any]:
    """The formation over the vehicles ``flying`` (ids are the ring order) against ``shape_spec`` (default:
    the configuration's), judged on the part of the run from ``since`` to ``until``."""
    from rotorswarm.swarm.config import shape_from_spec

    altitude = cfg.altitude if shape_spec is None else altitude
    shape = shape_from_spec(shape_spec or cfg.shape, altitude=altitude)[0]
    keep = (log["t"] >= since - 1e-9) & (log["t"] <= (until if until is not None else np.inf) + 1e-9)
    log = {k: v[keep] for k, v in log.items()}
    P = log["position"]
    ids = np.flatnonzero(flying)
    out: dict[str, Any] = {"flying": ids.tolist(), "final_position": P[-1].tolist() if len(P) else []}
    if len(P) == 0 or len(ids) < 2:
        return out
    t = log["t"]
    planar = is_planar(shape)
    ring = cycle_neighbours(np.arange(len(ids)))

    def errors(k: int) -> tuple[float, float]:
        x = P[k, ids]
        s = shape.at(float(t[k])) if isinstance(shape, MovingShape) else shape
        d = s.retract(x) - x
        if planar and altitude is not None:
            e = np.hypot(np.linalg.norm(d[:, :2], axis=1), x[:, 2] - altitude)  # vertical error counted once
            return float(e.max()), balance_error(s, x, ring)
        return float(np.linalg.norm(d, axis=1).max()), 0.0

    out["shape_error_m"], bal = errors(len(t) - 1)
    if planar:
        out["balance_error"] = bal
    # Converged: the first time (on a 10 Hz grid) from which both errors stay within 5 cm and 3 %.
    step = max(1, round(0.1 / (t[1] - t[0]))) if len(t) > 1 else 1
    ks = list(range(0, len(t), step))
    ok = np.array([e < 0.05 and b < 0.03 for e, b in map(errors, ks)])
    bad = np.flatnonzero(~ok)
    first = 0 if not len(bad) else int(bad[-1]) + 1
    out["converged_at_s"] = float(t[ks[first]]) if first < len(ks) else None
    Pf = P[:, ids]
    d = np.linalg.norm(Pf[:, :, None] - Pf[:, None, :], axis=3)
    iu = np.triu_indices(len(ids), 1)
    out["min_separation_m"] = float(d[:, iu[0], iu[1]].min())
    return out


def run_world(cfg: SwarmConfig, run_dir: str | Path | None = None, progress=None) -> dict[str, Any]:
    from rotorswarm.swarm.process import ignore_interrupts, quiet_gc, setup_logging, terminate_as_interrupt

    terminate_as_interrupt()
    run_dir = Path(run_dir) if run_dir else None
    log = setup_logging("world", run_dir / "logs" if run_dir else None)
    world = World(cfg, log)
    log.info(
        "world up on %s: %d vehicles, %s", cfg.endpoint("world"), cfg.n, "lock-step" if cfg.lockstep else "real time"
    )
    interrupted = False
    try:
        world.warm_up()
        quiet_gc()
        missing = world.wait_for_agents()
        world.states_sub.undeclare()  # the states were needed for the roll call only
        world._control_msg(1)
        log.info("started: %d of %d agents present", cfg.n - len(missing), cfg.n)
        res = world.run(cfg.duration, progress=progress)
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
        flying = ~world.landed
        last = world.shapes[-1]
        summary.update(swarm_metrics(cfg, res.log, flying, last["shape"], last["altitude"], since=last["t"]))
        summary["shapes"] = world.shapes
        summary["realtime_factor"] = res.info["realtime_factor"]
        summary["late_ticks"] = world.late_ticks
        summary["late_commands"] = world.late_commands.tolist()
        summary["control_instants"] = round(res.info["sim_time_s"] * cfg.control_hz) + 1
        summary["rejected"] = dict(world.motors.rejected, **world.states.rejected)
        if run_dir:
            from rotorswarm.sim.results import write_timeseries

            write_timeseries(res, run_dir / "world.csv")
    if run_dir:
        (run_dir / "world.json").write_text(json.dumps(summary, indent=2, default=float))
    log.info("world done: %s", {k: summary.get(k) for k in ("shape_error_m", "balance_error", "min_separation_m")})
    return summary
