"""The agent's side of its own flight controller: pre-flight checks, arming, the IMU in the sample, setpoints out.

When an agent flies a real vehicle (``--vehicle betaflight:…`` or ``mavlink:…``, :mod:`rotorswarm.bridges.link`),
its position comes from motion capture (the ground's SENSOR samples, :mod:`.mocap`) and its flight
controller closes the attitude loop. :class:`Pilot` sits between the onboard node (:mod:`.node`, unchanged:
the same control code for every vehicle) and the link:

* :meth:`Pilot.fuse` puts the flight controller's own attitude and gyro rates into the sample where the link
  gives them fresh (the IMU runs at kHz next to the vehicle; the capture's attitude is its fallback), its
  accelerometer as the acceleration (world frame, gravity removed), and says which command the vehicle
  flies: the previous setpoint while the flight controller is armed, in the mode that takes setpoints, and
  not in its own failsafe, else −1 (the node's observer then learns nothing from the interval);
* :meth:`Pilot.preflight` refuses to arm on a stale pose stream, a vehicle outside the geofence, or anything
  the link reports (:meth:`~rotorswarm.bridges.link.VehicleLink.check`: no heartbeat, a low battery, a
  configuration that lacks what the link needs); :meth:`Pilot.ready` arms once everything passes;
* :meth:`Pilot.fly` hands each setpoint to the link (never blocking); :meth:`Pilot.kill` disarms at once
  (``rotorswarm operator kill``);
* landing (the operator's, or the end of the run): a flight controller that lands by itself (PX4, ArduPilot:
  :attr:`~rotorswarm.bridges.link.VehicleLink.lands_itself`) is told to (:meth:`Pilot.land`); one that
  cannot (Betaflight) is flown down by the agent on its poses (:meth:`Pilot.descend`), with the descent law
  of the simulated vehicles' autopilot (:class:`~.autopilot.Autopilot`: over the point where the landing
  began, at ``descent_m_s`` then ``final_descent_m_s``, the force estimate of the agent's observer in the
  thrust), and disarmed once on the ground;
* without poses (the capture lost), a rate-input flight controller is held level on its own IMU at the
  hover thrust of its recent setpoints (their vertical thrust's mean over :data:`HOVER_THRUST_S`, not the
  last one's: :meth:`Pilot.hold_level`) for the failsafe's hold time;
  then nothing more is sent, and the flight controller's own failsafe lands it (Betaflight's ``AUTO-LAND``
  on losing the MSP frames, PX4's offboard loss);
* a link that goes dead in flight (the connection closed, or no telemetry over :data:`LINK_LOST_SAMPLES`
  samples and :data:`LINK_LOST_S`: :meth:`Pilot.lost`) is given up for good: nothing the agent sends reaches
  its vehicle, whose flight controller's own failsafe lands it; the agent leaves the formation (it lands).

Times are arguments (``now``: the agent's monotonic clock, s), as in :mod:`.failsafe`.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from rotorswarm.bridges.link import LinkError, VehicleLink
from rotorswarm.control.base import StateEstimate
from rotorswarm.swarm.autopilot import Autopilot, AutopilotSettings, Flight
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.messages import split_sensor, split_setpoint

LINK_WAIT_S = 30.0  # a flight controller that does not answer yet (booting) is tried again this long
TELEMETRY_FRESH_S = 0.1  # telemetry older than this is not fused into the sample
POSE_STREAM_SAMPLES = 5  # pre-flight: this many poses, the last within POSE_FRESH_S, make a live stream
POSE_FRESH_S = 0.2
GRAVITY = 9.81
GROUND_Z_M = 0.05  # a vehicle this low and this slow is on the ground: its landing is over
GROUND_SPEED_M_S = 0.1
HOLD_LEVEL_PERIOD_S = 0.02  # the level hold's setpoints, at most this often (50 Hz)
# The level hold's thrust: the vertical thrust of the near-level setpoints, averaged with this time constant
# (s). One setpoint's varies by ±2 % from the next on the rig (the loop rejecting noise and delay): a hold at
# the last one's sank 12 cm in 0.8 s.
HOVER_THRUST_S = 0.5
# In flight, a link whose telemetry has not changed over this many samples (the vehicle's clock ran: a paused
# lock-step rig, whose flight controllers pause with it, is not a lost link) and for this long is lost; one
# whose connection has closed, as soon as its telemetry has not changed over LINK_CHECK_SAMPLES samples.
LINK_LOST_SAMPLES = 50
LINK_LOST_S = 0.5
LINK_CHECK_SAMPLES = 5
# Flight-controller modes in which it flies the companion's setpoints (MAVLink offboard / guided; Betaflight
# flies the MSP-override sticks in its rate mode).
SETPOINT_MODES = frozenset({"OFFBOARD", "GUIDED", "MSP OVERRIDE"})
# In lock-step (the firmware rig), a vehicle takes off at the first control instant at or after this time of
# the run at which its flight controller reports armed, not at the instant its arming happened to complete:
# arming is a handshake over the link (the arm frame, then the flight controller's status in its
# telemetry), whose replies come on the link's own wall-clock schedule, so it ends a different number of
# instants into the run from one run to the next; a take-off at a fixed instant makes two runs of one seed
# fly the same inputs from then on. Arming takes 0.1–0.3 s of simulated time on the rig.
LOCKSTEP_TAKEOFF_S = 1.0


class Pilot:
    """Agent ``agent_id``'s flight controller, through ``link`` (see the module's description).

    Parameters
    ----------
    link : VehicleLink
        The opened link.
    cfg : SwarmConfig
        The swarm (its geofence, its control rate).
    agent_id : int
        The agent.
    log : logging.Logger
        Where the pilot logs.
    """

    def __init__(self, link: VehicleLink, cfg: SwarmConfig, agent_id: int, log: logging.Logger) -> None:
        self.link, self.cfg, self.i, self.log = link, cfg, agent_id, log
        self.armed_requested = False
        self._took_off = False  # lock-step: past the take-off gate (may_take_off)
        self.landing_requested = False
        self.killed = False
        self.poses: list[float] = []  # arrival times (monotonic) of the first poses, for the stream check
        self.last_sent_stamp = -1.0
        self.fused = {"attitude": 0, "rates": 0, "acceleration": 0, "capture": 0}
        self.refused_setpoints = 0
        self.problems: list[str] = []
        self.hover_thrust: float | None = None  # N: the near-level setpoints' vertical thrust, averaged
        self.last_attitude = np.eye(3)
        self._descent: Autopilot | None = None
        self.touched_down = False
        self._held_at = -np.inf
        self.link_lost = ""  # why the link was given up in flight ("" while it works)
        self._telemetry_at: float | None = None  # the telemetry's time when last seen to change
        self._unchanged = 0  # samples since then

    # -- the sample ------------------------------------------------------------------------------------
    def fuse(self, body: np.ndarray, now: float) -> np.ndarray:
        """The SENSOR body ``body`` (from motion capture) with the flight controller's IMU where fresh."""
        out = np.array(body, float, copy=True)
        tm = self.link.telemetry()
        fresh = tm is not None and now - tm.received <= TELEMETRY_FRESH_S
        if fresh and tm.attitude is not None:
            out[6:15] = np.asarray(tm.attitude, float).ravel()
            self.fused["attitude"] += 1
        else:
            self.fused["capture"] += 1
        if fresh and tm.rates is not None:
            out[15:18] = tm.rates
            self.fused["rates"] += 1
        if fresh and tm.acceleration is not None:
            R = out[6:15].reshape(3, 3)
            out[18:21] = R @ np.asarray(tm.acceleration, float) - np.array([0.0, 0.0, GRAVITY])
            self.fused["acceleration"] += 1
        # Betaflight names its active modes together ("ACRO+MSP OVERRIDE"): any one that takes setpoints.
        flying = fresh and tm.armed and not tm.failsafe and any(m in tm.mode.upper() for m in SETPOINT_MODES)
        out[21] = self.last_sent_stamp if flying and self.last_sent_stamp >= 0 else -1.0
        return out

    # -- before the flight ------------------------------------------------------------------------------
    def preflight(self, body: np.ndarray, now: float) -> list[str]:
        """What forbids arming now (one line each; empty: ready) for the pose ``body`` taken at ``now``."""
        self.poses = [*self.poses[-(POSE_STREAM_SAMPLES - 1) :], now]
        out: list[str] = []
        if len(self.poses) < POSE_STREAM_SAMPLES or now - self.poses[0] > POSE_STREAM_SAMPLES * POSE_FRESH_S:
            out.append(f"pose stream not live yet ({len(self.poses)} poses)")
        p = np.asarray(body[0:3], float)
        lo, hi = np.array(self.cfg.geofence.low, float), np.array(self.cfg.geofence.high, float)
        lo[2] = -0.5  # on the ground is inside; the floor of the geofence is the formation's
        if (p < lo).any() or (p > hi).any():
            out.append(f"vehicle outside the geofence at {np.round(p, 2).tolist()}")
        out.extend(self.link.check())
        self.problems = out
        return out

    def ready(self, body: np.ndarray, now: float) -> bool:
        """Run the pre-flight check and arm once it passes; whether the vehicle may be flown."""
        if self.armed_requested:
            return True
        if self.preflight(body, now):
            return False
        self.log.info(
            "pre-flight check passed: arming %s%s", self.link.address, " (bench: not armed)" * self.link.bench
        )
        self.link.arm()
        self.armed_requested = True
        return True

    def may_take_off(self, t: float) -> bool:
        """In lock-step: whether the vehicle may leave the ground at instant ``t`` (:data:`LOCKSTEP_TAKEOFF_S`
        reached and the flight controller reporting armed; in bench mode nothing arms, and it may from then
        on). Once it has, always."""
        if self._took_off:
            return True
        tm = self.link.telemetry()
        self._took_off = t + 1e-9 >= LOCKSTEP_TAKEOFF_S and (self.link.bench or (tm is not None and tm.armed))
        if self._took_off:
            self.log.info("t = %.2f s: taking off (lock-step: armed, and from t = %g s)", t, LOCKSTEP_TAKEOFF_S)
        return self._took_off

    def idle(self, t: float, current: np.ndarray) -> None:
        """On the ground and armed (waiting for :meth:`may_take_off`): throttle low, no rate, so that the
        flight controller's receiver keeps hearing the link."""
        if self.killed or self.landing_requested or self.link_lost:
            return
        self.link.send(t, 0.0, np.asarray(current, float), np.zeros(3), np.asarray(current, float))

    # -- in flight --------------------------------------------------------------------------------------
    def fly(self, t: float, setpoint: np.ndarray, current: np.ndarray) -> None:
        """Send the node's SETPOINT body (thrust, quaternion, rates) at sample time ``t``."""
        if self.killed or self.landing_requested or self.link_lost:
            return
        thrust, R_ref, w_ref = split_setpoint(setpoint)
        self.link.send(t, float(thrust), R_ref, w_ref, current)
        self.last_sent_stamp = t
        self.last_attitude = np.asarray(current, float)
        if R_ref[2, 2] > 0.9:  # near level: its vertical thrust is what holds the vehicle up
            vertical = float(thrust) * R_ref[2, 2]
            if self.hover_thrust is None:
                self.hover_thrust = vertical
            else:
                gain = min(1.0, 1.0 / (HOVER_THRUST_S * self.cfg.control_hz))
                self.hover_thrust += gain * (vertical - self.hover_thrust)

    def lost(self, now: float) -> str:
        """Once armed, called on each sample: why the link is lost for good ("" while it works) — its
        telemetry unchanged over :data:`LINK_CHECK_SAMPLES` samples and its connection closed (its check says
        so), or unchanged over :data:`LINK_LOST_SAMPLES` samples and older than :data:`LINK_LOST_S`. Then
        nothing is sent any more (its flight controller's failsafe has the vehicle)."""
        if self.link_lost or not self.armed_requested or self.killed or self.touched_down:
            return self.link_lost
        tm = self.link.telemetry()
        at = tm.received if tm is not None else None
        if at != self._telemetry_at:
            self._telemetry_at, self._unchanged = at, 0
            return ""
        self._unchanged += 1
        if self._unchanged < LINK_CHECK_SAMPLES:
            return ""
        age = now - at if at is not None else np.inf
        dead = [line for line in self.link.check() if "connection" in line]  # lost, or closed by the other end
        if not dead and (self._unchanged < LINK_LOST_SAMPLES or age <= LINK_LOST_S):
            return ""
        self.link_lost = dead[0] if dead else f"{self.link.address}: no telemetry for {age:.1f} s"
        self.log.error("vehicle link lost: %s (its flight controller's failsafe lands it)", self.link_lost)
        return self.link_lost

    def descend(self, t: float, body: np.ndarray, force_estimate: np.ndarray, model, allocator) -> None:
        """Fly the vehicle down on pose ``body`` (a flight controller that does not land by itself); disarm on
        the ground. ``force_estimate``: the agent's b̂_F (N, world), ``model``/``allocator`` its beliefs."""
        if self.killed or self.touched_down or self.link_lost:
            return
        if self._descent is None:
            settings = AutopilotSettings(hold_after_s=1e-3, land_after_s=1e-3, inner_hz=self.cfg.control_hz)
            self._descent = Autopilot(model, allocator, 1, settings, attitude=True)
            self.log.info("landing: the agent flies its vehicle down from z = %.2f m", float(body[2]))
        p, v, R, w, a = (np.asarray(x)[None] for x in split_sensor(body))
        est = StateEstimate(p, v, R, w, a)
        ap = self._descent
        ap.force_estimate[:] = np.asarray(force_estimate, float).reshape(1, 3)
        on_ground = np.array([p[0, 2] < GROUND_Z_M and abs(v[0, 2]) < GROUND_SPEED_M_S])
        ap.decide(t, est, np.array([-np.inf]), on_ground)
        if ap.flight[0] == Flight.LANDED:
            self.log.info("landed at t = %.2f s: disarming", t)
            self.link.disarm()
            self.touched_down = True
            return
        self.link.send(t, float(ap.own.thrust[0]), ap.own.attitude[0], ap.own.rate[0], R[0])
        self.last_sent_stamp = t

    def hold_level(self, now: float) -> None:
        """No pose: hold a rate-input flight controller level on its own attitude at the hover thrust of the
        recent setpoints (:data:`HOVER_THRUST_S`)."""
        if self.killed or self.touched_down or self.link_lost or self.hover_thrust is None or self.link.lands_itself:
            return
        if now - self._held_at < HOLD_LEVEL_PERIOD_S:
            return
        self._held_at = now
        tm = self.link.telemetry()
        R = tm.attitude if tm is not None and tm.attitude is not None else self.last_attitude
        heading = np.array([R[0, 0], R[1, 0], 0.0])
        heading = heading / max(float(np.linalg.norm(heading)), 1e-9)
        level = np.column_stack([heading, [-heading[1], heading[0], 0.0], [0.0, 0.0, 1.0]])
        self.link.send(self.last_sent_stamp, self.hover_thrust, level, np.zeros(3), R)
        self.fused["held level"] = self.fused.get("held level", 0) + 1

    def land(self, why: str) -> None:
        """Ask a flight controller that lands by itself to land (once); for one that does not, from now on
        the agent flies it down (:meth:`descend`)."""
        if not self.landing_requested and not self.killed and not self.link.lands_itself:
            self.log.info("landing: %s", why)
            self.landing_requested = True
            return
        if not self.landing_requested and not self.killed:
            self.log.info("landing: %s", why)
            self.link.land()
            self.landing_requested = True

    def kill(self) -> None:
        """Disarm now (the operator's kill)."""
        if not self.killed:
            self.log.warning("kill: disarming %s", self.link.address)
            self.link.disarm()
            self.killed = True

    def summary(self) -> dict[str, Any]:
        """The link's counters, the last telemetry, what was fused, why the link was lost in flight (if it
        was) and what its check says at the end."""
        tm = self.link.telemetry()
        return {
            "vehicle": str(self.link.address),
            "bench": self.link.bench,
            "armed_requested": self.armed_requested,
            "landing_requested": self.landing_requested,
            "killed": self.killed,
            "touched_down": self.touched_down,
            "preflight_problems": self.problems,
            "link_lost": self.link_lost,
            "check": self.link.check(),
            "counters": dict(self.link.counters),
            "fused": dict(self.fused),
            "telemetry": None
            if tm is None
            else {"armed": tm.armed, "mode": tm.mode, "failsafe": tm.failsafe, "battery_v": tm.battery_v},
        }


def open_link(address, cfg: SwarmConfig, bench: bool = False, wait_s: float = LINK_WAIT_S) -> VehicleLink:
    """The :class:`~rotorswarm.bridges.link.VehicleLink` of ``address`` (not ``sim``) for a vehicle of the
    swarm's airframe, opened; a flight controller still booting is tried again for ``wait_s`` (raises the last
    :class:`~rotorswarm.bridges.link.LinkError`, naming the address, after that)."""
    from rotorswarm.vehicle.airframe import load_airframe

    airframe = load_airframe(cfg.airframe)

    def make() -> VehicleLink:
        if address.kind == "betaflight":
            from rotorswarm.bridges.frames import ThrustScale
            from rotorswarm.bridges.msp_link import BetaflightLink

            return BetaflightLink(address, bench=bench, thrust_scale=ThrustScale.of(airframe))
        if address.kind == "mavlink":
            from rotorswarm.bridges.mavlink_link import MavlinkLink

            return MavlinkLink(address, bench=bench, airframe=airframe)
        raise ValueError(f"no link for vehicle kind {address.kind!r}")

    end = time.monotonic() + wait_s
    while True:
        link = make()
        try:
            link.open()
            return link
        except LinkError:
            link.close()
            if time.monotonic() > end:
                raise
            time.sleep(0.5)
