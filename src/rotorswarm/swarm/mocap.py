"""The motion-capture ground process (``rotorswarm mocap``): each agent's pose from the lab's mocap system.

A swarm whose agents fly real vehicles (or firmware-in-the-loop ones) has no world process to sense for
them. This process takes the world's place on the network — its endpoint, its certificate (``world``) and
so its access-control row — and does on the ground what the world does for simulated vehicles:

* calls the roll (every agent's "I am here" state, :func:`~.ground.roll_call`), starts the run (CONTROL
  start) and ends it (CONTROL stop, after ``duration``);
* reads the motion-capture system through the ``motioncapture`` library
  (:func:`~rotorswarm.sensing.mocap_source.open_mocap`: OptiTrack, Vicon, Qualisys, VRPN), maps each
  rigid body to its agent (:class:`~.fleet.MocapConfig` ``bodies``), stamps each frame and publishes each
  agent's pose as its SENSOR sample on the agent's sensor key — the same message, checks, replay window
  and security as the world's samples. The body carries the position, a filtered-difference velocity
  (:class:`~rotorswarm.sensing.mocap.VelocityFilter`), the attitude and a finite-difference body rate;
  acceleration 0 and ``flown = −1`` (the agent knows from its flight controller what it flies, and takes
  attitude and rates from its IMU where its link gives them: :mod:`.agent`).

Every pose is checked before it is published: a non-finite one, a rotation that is not one, or one that
jumps (faster than ``max_speed_m_s`` since the last accepted) is refused and counted per reason; a body not
seen for ``dropout_s`` is *lost* (an event) and no pose is published for it, so its agent's failsafe acts as
on a lost sample (hold, then land); a body seen again is *found* (an event). Before the start, a configured
body that the system does not stream is an error naming it.

Time: agents run on this process's stamps. libmotioncapture's Python binding exposes no frame time, so a
frame is stamped with this process's monotonic clock since the start; in the firmware rig (:mod:`.rig`) a
frame carries the index of its control instant as the x position of a reserved rigid body
(:data:`~.fleet.CLOCK_BODY`), and is stamped ``index / control_hz``, the world's simulated time exactly (a
frame from before the start, index −1, is not published).
"""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.atomic import write_json_atomically
from rotorswarm.errors import ConfigError
from rotorswarm.sensing.mocap import VelocityFilter
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.fleet import CLOCK_BODY, MocapConfig, clock_index
from rotorswarm.swarm.ground import GroundLink
from rotorswarm.swarm.messages import CONTROL_START, CONTROL_STOP, sensor_body

JUMP_MARGIN_M = 0.05  # a pose may move this much beyond max_speed · Δt (capture noise) before it is a jump
FIRST_FRAME_S = (
    90.0  # the system must stream every configured body within this long (a rig boots 8 SITLs in ~30 s loaded)
)


def check_pose(position: Any, attitude: Any) -> str | None:
    """Why a pose is not one (non-finite position, or an attitude that is not a rotation), or None."""
    p, R = np.asarray(position, float), np.asarray(attitude, float)
    if p.shape != (3,) or not np.isfinite(p).all():
        return "non-finite position"
    if R.shape != (3, 3) or not np.isfinite(R).all():
        return "non-finite attitude"
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-3) or abs(np.linalg.det(R) - 1.0) > 1e-3:
        return "attitude not a rotation"
    return None


class PoseGate:
    """Per-agent pose checks and the velocity and body-rate estimates (pure: times are arguments).

    Parameters
    ----------
    n : int
        Agents.
    config : MocapConfig
        The dropout time and the largest plausible speed.
    """

    def __init__(self, n: int, config: MocapConfig) -> None:
        self.n, self.config = n, config
        self.velocity = [VelocityFilter(1) for _ in range(n)]
        self.last: list[tuple[float, np.ndarray, np.ndarray] | None] = [None] * n  # (t, p, R) accepted
        self.rate = np.zeros((n, 3))
        self.lost = np.zeros(n, bool)
        self.refused: Counter[str] = Counter()

    def accept(self, i: int, t: float, position: np.ndarray, attitude: np.ndarray) -> np.ndarray | None:
        """The SENSOR body of agent ``i``'s pose at ``t``, or None (refused and counted)."""
        why = check_pose(position, attitude)
        last = self.last[i]
        if why is None and last is not None and t > last[0]:
            # A body found again after a dropout may be anywhere its speed allows since it was last seen.
            if np.linalg.norm(position - last[1]) > self.config.max_speed_m_s * (t - last[0]) + JUMP_MARGIN_M:
                why = "jumping pose"
        elif why is None and last is not None and t <= last[0]:
            why = "stamp not after the last"
        if why is not None:
            self.refused[why] += 1
            return None
        p, R = np.asarray(position, float), np.asarray(attitude, float)
        v = self.velocity[i].update(t, p[None])[0]
        if last is not None and t > last[0]:  # body rate from two attitudes: vee(log(R₀ᵀR))/Δt, small angle
            D = last[2].T @ R
            self.rate[i] = 0.5 * np.array([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]]) / (t - last[0])
        self.last[i] = (t, p.copy(), R.copy())
        return sensor_body(p, v, R, self.rate[i], np.zeros(3), -1.0)

    def dropouts(self, t: float) -> tuple[list[int], list[int]]:
        """The agents whose body has just been lost (not seen for ``dropout_s``) and those seen again."""
        seen = np.array([s is not None and t - s[0] <= self.config.dropout_s + 1e-9 for s in self.last])
        lost = [int(i) for i in np.flatnonzero(~seen & ~self.lost)]
        found = [int(i) for i in np.flatnonzero(seen & self.lost)]
        self.lost = ~seen
        return lost, found


class MocapGround:
    """The ground process of a swarm of real vehicles (see the module's description).

    Parameters
    ----------
    cfg : SwarmConfig
        The swarm (its ``mocap`` says which system, where, and the rigid bodies).
    log : logging.Logger
        Where to log.
    source : optional
        A reader with ``next_stamped(timeout_s)`` → ``(frame_time or None, {name: (p, R)})`` or None (default: :func:`~rotorswarm.sensing.mocap_source.open_mocap`
        on the configuration's system).
    session : optional
        An open Zenoh session (default: one on the world's endpoint).
    """

    def __init__(self, cfg: SwarmConfig, log, source=None, session=None) -> None:
        mc = cfg.mocap_config()
        if mc is None:
            raise ConfigError("mocap", "the swarm's configuration names no motion-capture system")
        self.cfg, self.mocap, self.log = cfg, mc, log
        if source is None:
            from rotorswarm.sensing.mocap_source import open_mocap

            source = open_mocap(mc.system, mc.host, mc.options, bodies=sorted(mc.bodies))
        self.source = source
        self.gate = PoseGate(cfg.n, mc)
        self.link = GroundLink(cfg, log, session)
        self.nonce = self.link.nonce
        self.events: list[dict[str, Any]] = []
        self.frames = 0
        self.published = np.zeros(cfg.n, int)
        self.unknown_bodies: Counter[str] = Counter()
        self._t0 = time.monotonic()
        self.t = 0.0
        self.frame_clock = False  # the frames carry the firmware rig's clock (CLOCK_BODY)
        self.repeated = 0  # rig frames received again (sent again by a world that waited for them)
        self._sent: dict[int, np.ndarray] = {}  # the samples of the last frame (sent again with it)
        self._published_at = -np.inf  # the stamp of the last frame published (on the system's clock)
        self.thinned = 0  # frames not published: the system streams faster than mocap.rate_hz

    def _stamp(self, frame_time: float | None) -> float:
        if frame_time is not None:
            return float(frame_time)
        return time.monotonic() - self._t0

    def check_bodies(self, timeout_s: float = FIRST_FRAME_S) -> None:
        """Refuse to start unless every configured rigid body is in the stream within ``timeout_s``.

        Raises
        ------
        ConfigError
            ``mocap.host`` if no frame comes, ``mocap.bodies.NAME`` for a body the system does not stream.
        """
        end = time.monotonic() + timeout_s
        seen: set[str] = set()
        while time.monotonic() < end and not set(self.mocap.bodies) <= seen:
            got = self.source.next_stamped(max(0.01, min(0.5, end - time.monotonic())))
            if got is not None:
                seen |= set(got[1])
        if not seen:
            raise ConfigError("mocap.host", f"no frame from the {self.mocap.system} system at {self.mocap.host!r}")
        missing = sorted(set(self.mocap.bodies) - seen)
        if missing:
            streamed = ", ".join(sorted(seen)) or "none"
            raise ConfigError(
                f"mocap.bodies.{missing[0]}", f"the system streams no such rigid body (it streams {streamed})"
            )

    def step(self, frame_time: float | None, bodies: dict[str, tuple[np.ndarray, np.ndarray]]) -> float | None:
        """One frame: check and publish every known body's pose; note dropouts. Returns the frame's stamp, or
        None for a frame not published: a rig frame from before the start (its clock body below 0) or sent again,
        one without the rig's clock, or one sooner than ``1 / mocap.rate_hz`` after the last."""
        if CLOCK_BODY in bodies and CLOCK_BODY not in self.mocap.bodies:  # the firmware rig's frame clock
            bodies = dict(bodies)
            index = clock_index(bodies.pop(CLOCK_BODY)[0])
            if index < 0:
                return None
            frame_time = index / self.cfg.control_hz
            if self.frame_clock and abs(frame_time - self.t) < 1e-9:  # the rig sent its frame again: its world
                self.repeated += 1  # has not heard this instant's samples (a control stream drops under load)
                for i, body in self._sent.items():
                    self.link.publish_sensor(i, self.t, body)
                return None
            self.frame_clock = True
        elif self.frame_clock:  # a rig frame without its clock cannot be placed in time
            self.unknown_bodies["(frame without the rig's clock)"] += 1
            return None
        t = self._stamp(frame_time)
        if not self.frame_clock and bodies and t - self._published_at < 1.0 / self.mocap.rate_hz - 1e-3:
            self.thinned += 1  # a system faster than mocap.rate_hz: poses at that rate (the agents' control rate)
            return None
        if bodies:
            self._published_at = t
        self.t = t
        self.frames += 1 if bodies else 0
        self._sent = {}
        for name, (p, R) in bodies.items():
            i = self.mocap.bodies.get(name)
            if i is None:
                self.unknown_bodies[name[:64]] += 1
                continue
            body = self.gate.accept(i, t, p, R)
            if body is not None:
                self.link.publish_sensor(i, t, body)
                self.published[i] += 1
                self._sent[i] = body
        lost, found = self.gate.dropouts(t)
        for i in lost:
            self._event("lost rigid body", i, f"{self.mocap.body_of(i)} not seen for {self.mocap.dropout_s:g} s")
        for i in found:
            self._event("found rigid body", i, f"{self.mocap.body_of(i)} seen again")
        return t

    def _event(self, what: str, i: int, why: str) -> None:
        self.events.append({"t": round(self.t, 4), "event": what, "vehicle": i, "reason": why})
        self.link.status.event(what, f"vehicle {i}: {why}", vehicle=i, t=self.t)
        self.log.warning("t = %.2f s: %s, vehicle %d: %s", self.t, what, i, why)

    def run(self, duration: float) -> dict[str, Any]:
        """Check the bodies, call the roll, start, publish poses for ``duration`` (s of frame time), stop."""
        self.check_bodies()
        missing = self.link.roll_call()
        self.link.control(CONTROL_START)
        start_t: float | None = None
        interrupted = False
        try:
            while True:
                got = self.source.next_stamped(max(self.mocap.dropout_s, 0.05))
                if got is None:  # no frame at all: on the system's clock every body is out of date; on the
                    if not self.frame_clock:  # rig's frame clock nothing happened (its world is paused)
                        self.step(None, {})
                    continue
                if self.step(*got) is None:  # a rig frame from before the start
                    continue
                start_t = self.t if start_t is None else start_t
                if self.t - start_t >= duration:
                    break
        except KeyboardInterrupt:
            interrupted = True
        finally:
            self.link.control(CONTROL_STOP)
        return self.summary(missing, interrupted)

    def summary(self, missing: list[int], interrupted: bool) -> dict[str, Any]:
        """What the process did: frames, poses published per agent, refusals per reason, events."""
        return {
            "interrupted": interrupted,
            "missing_at_start": missing,
            "frames": self.frames,
            "repeated_frames": self.repeated,
            "thinned_frames": self.thinned,
            "published": self.published.tolist(),
            "refused": dict(self.gate.refused),
            "unknown_bodies": dict(self.unknown_bodies),
            "events": self.events,
            "complete": True,
        }

    def close(self) -> None:
        close = getattr(self.source, "close", None)
        if close is not None:
            close()
        self.link.close()


def run_mocap(cfg: SwarmConfig, run_dir: str | Path | None = None) -> dict[str, Any]:
    """The ``rotorswarm mocap`` process: run the ground of ``cfg`` for its duration; write ``mocap.json``."""
    from rotorswarm.swarm.process import ignore_interrupts, setup_logging, terminate_as_interrupt

    terminate_as_interrupt()
    run_dir = Path(run_dir) if run_dir else None
    log = setup_logging("mocap", run_dir / "logs" if run_dir else None)
    ground = MocapGround(cfg, log)
    log.info(
        "mocap up on %s: %s at %s, bodies %s",
        cfg.endpoint("world"),
        ground.mocap.system,
        ground.mocap.host,
        ground.mocap.bodies,
    )
    try:
        summary = ground.run(cfg.duration)
    finally:
        ignore_interrupts()
        ground.close()
    if run_dir:
        write_json_atomically(run_dir / "mocap.json", summary)
    return summary
