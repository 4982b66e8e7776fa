"""The flight controller under each agent: what a vehicle does when its agent's commands are late or stop.

On a real vehicle the formation software runs on a companion computer and a flight controller (PX4,
Betaflight) flies the airframe; when the companion's setpoints stop, the flight controller's failsafe
holds, then lands. The world gives each simulated vehicle that layer, on the *simulation's* clock
(the stamp of the sample a command answers, never the wall clock):

* a command that answers a sample at most ``hold_after_s`` old is flown. It is either rotor speeds (the
  thesis's mode, ``command_mode = "rotor_speeds"``: the agent closes every loop, over the network, and
  the speeds are applied as they are) or an **attitude setpoint** (``"attitude"``: thrust, R_ref and
  ω_ref, :class:`~rotorswarm.control.laws.AttitudeSetpoint`, as PX4's offboard attitude input): the
  autopilot's **inner loop** then closes the attitude loop next to the vehicle at ``inner_hz`` (≥ 500 Hz),
  with the SO(3) law (3.21)/(3.42) (:func:`~rotorswarm.control.laws.so3_torque`) on its own
  sensing and its own torque-disturbance estimate b̂_τ (the 6D observer of (3.35)–(3.40) at the inner rate,
  fed the wrench it commands). The agent's position loop then tolerates network delay and loss: a
  late setpoint is still a level, closed-loop attitude, where a late rotor command is an open-loop push;
* an older one is not held open loop (a stale rotor command flips a vehicle within a second): the
  vehicle **holds** the position where the hold began, level — the net acceleration
  ``a = k_p (p_hold − p) − k_v v`` at every control instant as an attitude setpoint
  (:func:`~rotorswarm.control.laws.attitude_setpoint`, (4.5)–(4.8)), flown by the inner loop. Its thrust
  ``F' = m (a + g e3) − b̂_F`` takes the force estimate b̂_F of the autopilot's own 6D observer, which runs
  at the inner rate whoever flies (it is fed the wrench actually sent, the agent's or its own): a
  vehicle heavier than the model believes (the swarm's software believes 90 % of the mass) is held at
  its altitude from the first instant. (Without it, every hold began 10 % of the weight short until the
  integral below caught up, and that integral starts from zero at each hold: on a loaded machine, where
  late commands put vehicles in a hold every few tenths of a second, the 16-agent swarm sank by 0.1–0.4 m
  and one vehicle settled onto the ground, docs/reliability.md.) The estimate is bounded to
  ``max_force_fraction`` of the weight, so a ground contact (which the observer sees as an upward push)
  or a collision cannot take the hold's thrust away;
* after ``land_after_s`` without a fresh command it **descends** at ``descent_m_s`` over the hold point
  (``final_descent_m_s`` for the last ``final_height_m``, as PX4's landing does; with b̂_F as in the hold,
  and an integral on the vertical velocity error for what the estimate leaves) until the plant's ground stops it (vehicle/dynamics.py: a physical touchdown, its speed recorded), and
  then stops its motors (**landed**);
* a fresh command takes the vehicle back (``agent``), from the air or from the ground, **bumplessly**:
  over ``handback_s`` the rotor speeds pass linearly from the autopilot's own (its hold, still computed)
  to those of the agent's command, so the hand-back is no step in thrust or torque. (A vehicle its
  agent has never flown is handed over at once: the first command at t = 0 is the flight itself.)

Pure maths and a small state machine, vectorised over the vehicles. The world (:mod:`.world`) calls
:meth:`Autopilot.decide` at each control instant and :meth:`Autopilot.inner` at ``inner_hz``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from rotorswarm.control.base import StateEstimate, VehicleModel
from rotorswarm.control.laws import AttitudeSetpoint, attitude_setpoint, so3_torque, wrap_angle
from rotorswarm.control.observer import WrenchObserver
from rotorswarm.errors import ConfigError
from rotorswarm.geometry import saturate, yaw_of
from rotorswarm.vehicle.allocation import Allocator


class Flight(IntEnum):
    """Who flies a vehicle."""

    AGENT = 0  # the agent's rotor-speed commands
    HOLD = 1  # the autopilot holds position, level
    DESCEND = 2  # the autopilot descends to the ground
    LANDED = 3  # on the ground, motors off


@dataclass(frozen=True)
class AutopilotSettings:
    """When the autopilot takes over and how it flies.

    Parameters
    ----------
    hold_after_s : float
        A command answering a sample older than this (simulation time) is not applied: hold (s).
    land_after_s : float
        Without a fresh command for this long, descend and land (s); at least ``hold_after_s``.
    descent_m_s : float
        Descent speed (m/s).
    final_descent_m_s : float
        Descent speed below ``final_height_m`` (m/s): the touchdown speed the landing aims at.
    final_height_m : float
        Height (m, above z = 0) below which the final descent speed applies.
    k_i : float
        Integral gain on the vertical velocity error (1/s²).
    k_p : float
        Position-hold gain (1/s²).
    k_v : float
        Velocity damping (1/s).
    max_accel_m_s2 : float
        Bound on the hold's commanded acceleration (m/s²).
    k_rot : float
        Attitude gain of the SO(3) law (as the formation stack's).
    k_omega : tuple of float
        Rate gains of the SO(3) law.
    inner_hz : float
        Rate of the inner (attitude) loop (Hz, simulation time); at least the agents' control rate.
    handback_s : float
        Hand-back to the agent: the blend's length (s); 0 hands back at once.
    k_torque : float
        Gain of the inner loop's wrench observer, force and torque (1/s; ``k_torque / inner_hz < 2``).
    max_force_fraction : float
        Bound on the force estimate the hold and the descent compensate, as a fraction of the model's
        weight (0 turns the compensation off).
    """

    hold_after_s: float = 0.015
    land_after_s: float = 0.5
    descent_m_s: float = 0.5
    final_descent_m_s: float = 0.25
    final_height_m: float = 0.8
    k_i: float = 4.0
    k_p: float = 4.0
    k_v: float = 4.0
    max_accel_m_s2: float = 4.0
    k_rot: float = 12.0
    k_omega: tuple[float, float, float] = (14.0, 14.0, 8.0)
    inner_hz: float = 500.0
    handback_s: float = 0.25
    k_torque: float = 10.0
    max_force_fraction: float = 0.5

    def __post_init__(self) -> None:
        if not (np.isfinite(self.handback_s) and self.handback_s >= 0):
            raise ConfigError("autopilot.handback_s", f"must be ≥ 0, got {self.handback_s!r}")
        names = ("hold_after_s", "descent_m_s", "final_descent_m_s", "k_p", "k_v", "max_accel_m_s2", "k_rot")
        for name in (*names, "inner_hz", "k_torque"):
            val = getattr(self, name)
            if not (np.isfinite(val) and val > 0):
                raise ConfigError(f"autopilot.{name}", f"must be > 0, got {val!r}")
        if not (np.isfinite(self.max_force_fraction) and 0.0 <= self.max_force_fraction < 1.0):
            raise ConfigError("autopilot.max_force_fraction", f"must be in [0, 1), got {self.max_force_fraction!r}")
        if not self.land_after_s >= self.hold_after_s:
            raise ConfigError("autopilot.land_after_s", f"must be ≥ hold_after_s ({self.hold_after_s:g} s)")


class Autopilot:
    """The autopilot of ``n`` vehicles that the software believes are ``model`` (allocated by ``allocator``).

    ``attitude``: the agents send attitude setpoints (:class:`~rotorswarm.control.laws.AttitudeSetpoint`)
    instead of rotor speeds.

    Attributes
    ----------
    flight : ndarray of Flight, shape (N,)
        Who flies each vehicle.
    hold_point : ndarray, shape (N, 3)
        Where a holding or descending vehicle holds (m).
    force_estimate : ndarray, shape (N, 3)
        The inner loop's b̂_F (N, world): the external force and the model's errors (a wrong mass).
    torque_estimate : ndarray, shape (N, 3)
        The inner loop's b̂_τ (N·m, body).
    fenced : ndarray of bool, shape (N,)
        Vehicles sent down whatever their agents command (the world sets it for a vehicle out of the
        flight area).
    """

    def __init__(
        self, model: VehicleModel, allocator: Allocator, n: int, settings: AutopilotSettings, attitude: bool = False
    ) -> None:
        self.model, self.allocator, self.n, self.s = model, allocator, n, settings
        self.attitude = bool(attitude)
        self.flight = np.full(n, Flight.HOLD)  # before its agent's first command a vehicle holds
        self.hold_point = np.full((n, 3), np.nan)
        self._kw = np.asarray(settings.k_omega, float)
        self._iz = np.zeros(n)  # the integral of the vertical velocity error (m/s)
        self._t: float | None = None
        self._t0: float | None = None  # the first instant decided
        self.own = AttitudeSetpoint(np.zeros(n), np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3)))  # the hold's
        self.flown = np.zeros(n, bool)  # its agent has flown it (the hand-back blends only then)
        self.fenced = np.zeros(n, bool)  # out of the flight area: landed whatever its agent sends
        self.handback_from = np.full(n, -np.inf)  # when the last hand-back to the agent began (s)
        self.observer = WrenchObserver(
            model, n, settings.inner_hz, k_force=settings.k_torque, k_torque=settings.k_torque
        )
        self.force_estimate = np.zeros((n, 3))
        self.torque_estimate = np.zeros((n, 3))

    def __call__(
        self, t: float, est: StateEstimate, agent_cmd, answered: np.ndarray, on_ground: np.ndarray
    ) -> tuple[np.ndarray, list[tuple[int, Flight, Flight]]]:
        """:meth:`decide` then :meth:`inner` at one instant: the rotor speeds ``(N, M)`` and the changes."""
        changes = self.decide(t, est, answered, on_ground)
        return self.inner(t, est, agent_cmd), changes

    def decide(
        self, t: float, est: StateEstimate, answered: np.ndarray, on_ground: np.ndarray
    ) -> list[tuple[int, Flight, Flight]]:
        """Who flies each vehicle from control instant ``t`` on, and the hold's setpoints; the changes.

        Parameters
        ----------
        t : float
            The control instant (s, simulation time).
        est : StateEstimate
            The vehicles' estimated state (what the flight controller senses).
        answered : ndarray, shape (N,)
            The simulation time of the sample each newest command answers (−inf: none yet; such a vehicle
            holds, and lands after ``land_after_s`` from the first instant).
        on_ground : ndarray of bool, shape (N,)
            Whether each vehicle rests on the ground.

        Returns
        -------
        list of (vehicle, from, to)
        """
        answered = np.asarray(answered, float)
        if self._t0 is None:
            self._t0 = t
        heard = np.isfinite(answered)
        # A vehicle whose agent has never answered is not the agent's (its command is no command yet); its
        # silence counts from the first instant.
        age = t - np.where(heard, answered, self._t0)
        want = np.where(
            heard & (age <= self.s.hold_after_s) & ~self.fenced,
            Flight.AGENT,
            np.where((age <= self.s.land_after_s) & ~self.fenced, Flight.HOLD, Flight.DESCEND),
        )
        want = np.where(
            (want == Flight.DESCEND) & (np.asarray(on_ground) | (self.flight == Flight.LANDED)), Flight.LANDED, want
        )
        # A vehicle that has landed stays so until its agent commands it again; one descending keeps descending.
        want = np.where((self.flight == Flight.LANDED) & (want != Flight.AGENT), Flight.LANDED, want)
        changes = [(int(i), Flight(self.flight[i]), Flight(want[i])) for i in np.flatnonzero(want != self.flight)]
        entering = (want != Flight.AGENT) & ((self.flight == Flight.AGENT) | ~np.isfinite(self.hold_point).all(axis=1))
        self.hold_point[entering] = est.position[entering]
        self._iz[entering] = 0.0
        # From a hold or a descent; a landed vehicle's motors are off and spin up with the agent's command.
        back = (want == Flight.AGENT) & ((self.flight == Flight.HOLD) | (self.flight == Flight.DESCEND)) & self.flown
        self.handback_from[back] = t
        self.flown |= want == Flight.AGENT
        dt = 0.0 if self._t is None else max(0.0, t - self._t)
        self._t = t
        self.flight = want.astype(int)
        # The hold's setpoint for every vehicle the autopilot flies, or hands back and still blends from.
        blending = (want == Flight.AGENT) & (t - self.handback_from < self.s.handback_s)
        own = np.flatnonzero((want == Flight.HOLD) | (want == Flight.DESCEND) | blending)
        if len(own):
            sp = self._hold(est, own, want[own] == Flight.DESCEND, dt)
            self.own.thrust[own], self.own.attitude[own], self.own.rate[own] = sp
        return changes

    def passes_through(self, t: float) -> bool:
        """Whether the inner loop at ``t`` would only pass the agents' rotor speeds on: rotor-speed mode,
        every vehicle flown by its agent (or landed, motors off) and no hand-back blending. Between control
        instants its output is then the last instant's, and the caller may skip the tick; the torque
        observer then integrates over the longer interval, with the same held wrench."""
        if self.attitude:
            return False
        settled = t - self.handback_from >= self.s.handback_s
        return bool(np.all(((self.flight == Flight.AGENT) & settled) | (self.flight == Flight.LANDED)))

    def inner(self, t: float, est: StateEstimate, agent_cmd) -> np.ndarray:
        """The rotor speeds ``(N, M)`` at inner-loop instant ``t``: the agents' (rotor speeds as they are, or
        their attitude setpoints flown by the SO(3) law), the hold's for the vehicles the autopilot flies,
        a blend of both during a hand-back, and zero for the landed."""
        self.force_estimate, self.torque_estimate = self.observer.update(t, est)
        agent = self.flight == Flight.AGENT
        if self.attitude:
            speeds = np.zeros((self.n, self.allocator.B.shape[1]))
            idx = np.flatnonzero(agent)
            if len(idx):
                speeds[idx] = self._fly(est, idx, AttitudeSetpoint(*(np.asarray(a)[idx] for a in agent_cmd)))
        else:
            speeds = np.array(agent_cmd, float, copy=True)
        blend = np.clip((t - self.handback_from) / max(self.s.handback_s, 1e-12), 0.0, 1.0)
        own = np.flatnonzero(~agent | (blend < 1.0))
        if len(own):
            mine = self._fly(est, own, AttitudeSetpoint(*(a[own] for a in self.own)))
            w = np.where(agent[own], blend[own], 0.0)[:, None]  # the agent's share: 0 while held, rising in a blend
            speeds[own] = w * speeds[own] + (1.0 - w) * mine
        speeds[self.flight == Flight.LANDED] = 0.0
        self.observer.applied(t, est, self.allocator.speeds_to_wrench(speeds))
        return speeds

    def _fly(self, est: StateEstimate, idx: np.ndarray, sp: AttitudeSetpoint) -> np.ndarray:
        """Rotor speeds of vehicles ``idx`` flying the attitude setpoints ``sp``: (3.21)/(3.42) with b̂_τ."""
        J = self.model.inertia if np.ndim(self.model.inertia) == 2 else self.model.inertia[idx]
        zeros = np.zeros((len(idx), 3))
        torque, _ = so3_torque(
            J,
            est.attitude[idx],
            est.angular_velocity[idx],
            sp.attitude,
            sp.rate,
            zeros,
            self.s.k_rot,
            self._kw,
            self.torque_estimate[idx],
        )
        return self.allocator(sp.thrust, torque)

    def _hold(self, est: StateEstimate, idx: np.ndarray, descend: np.ndarray, dt: float) -> AttitudeSetpoint:
        """Hold (or descend over) the hold point, level: the attitude setpoints of vehicles ``idx``."""
        s = self.s
        p, v = est.position[idx], est.velocity[idx]
        target_v = np.zeros((len(idx), 3))
        err = self.hold_point[idx] - p
        speed = np.where(p[:, 2] > s.final_height_m, s.descent_m_s, s.final_descent_m_s)
        target_v[descend, 2] = -speed[descend]
        err[descend, 2] = 0.0  # descending: follow the speed, not a height
        vz_err = target_v[:, 2] + s.k_p / s.k_v * err[:, 2] - v[:, 2]  # what the vertical loop asks for
        self._iz[idx] = np.clip(self._iz[idx] + vz_err * dt, -1.0, 1.0)
        a = s.k_p * err + s.k_v * (target_v - v)
        a[:, 2] += s.k_i * self._iz[idx]
        a = saturate(a, s.max_accel_m_s2)
        sub = StateEstimate(p, v, est.attitude[idx], est.angular_velocity[idx], None)
        yaw = yaw_of(est.attitude[idx])
        return attitude_setpoint(self.model, a, sub, wrap_angle(yaw), self._bounded_force(idx))

    def _bounded_force(self, idx: np.ndarray) -> np.ndarray:
        """b̂_F of vehicles ``idx``, its norm bounded to ``max_force_fraction`` of the model's weight."""
        mass = np.asarray(self.model.mass, float)
        weight = (mass[idx] if mass.ndim else mass) * self.model.gravity
        return saturate(self.force_estimate[idx], self.s.max_force_fraction * np.broadcast_to(weight, len(idx)))
