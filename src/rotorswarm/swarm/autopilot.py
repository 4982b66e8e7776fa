"""The flight controller under each agent: what a vehicle does when its agent's commands are late or stop.

On a real vehicle the formation software runs on a companion computer and a flight controller (PX4,
Betaflight) flies the airframe; when the companion's setpoints stop, the flight controller's failsafe
holds, then lands. The world gives each simulated vehicle that layer, on the *simulation's* clock
(the stamp of the sample a command answers, never the wall clock):

* a command that answers a sample at most ``hold_after_s`` old is applied as it is (the thesis's mode:
  the agent commands rotor speeds);
* an older one is not held open loop (a stale rotor command flips a vehicle within a second): the
  vehicle **holds** the position where the hold began, level, closed loop at every control instant —
  the net acceleration ``a = k_p (p_hold − p) − k_v v`` through the attitude law shared with the
  formation stack (:func:`~rotorswarm.control.mpc.acceleration_to_command`, (4.5)–(4.8));
* after ``land_after_s`` without a fresh command it **descends** at ``descent_m_s`` over the hold point
  (``final_descent_m_s`` for the last ``final_height_m``, as PX4's landing does; an integral on the
  vertical velocity error takes up a wrong mass) until the plant's ground stops it (vehicle/dynamics.py: a physical touchdown, its speed recorded), and
  then stops its motors (**landed**);
* a fresh command takes the vehicle back (``agent``), from the air or from the ground.

Pure maths and a small state machine, vectorised over the vehicles; the world (:mod:`.world`) calls it
at each control instant.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from rotorswarm.control.base import StateEstimate, VehicleModel
from rotorswarm.control.mpc import acceleration_to_command
from rotorswarm.control.pid import wrap_angle
from rotorswarm.errors import ConfigError
from rotorswarm.geometry import yaw_of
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

    def __post_init__(self) -> None:
        for name in ("hold_after_s", "descent_m_s", "final_descent_m_s", "k_p", "k_v", "max_accel_m_s2", "k_rot"):
            val = getattr(self, name)
            if not (np.isfinite(val) and val > 0):
                raise ConfigError(f"autopilot.{name}", f"must be > 0, got {val!r}")
        if not self.land_after_s >= self.hold_after_s:
            raise ConfigError("autopilot.land_after_s", f"must be ≥ hold_after_s ({self.hold_after_s:g} s)")


class Autopilot:
    """The autopilot of ``n`` vehicles that the software believes are ``model`` (allocated by ``allocator``).

    Attributes
    ----------
    flight : ndarray of Flight, shape (N,)
        Who flies each vehicle.
    hold_point : ndarray, shape (N, 3)
        Where a holding or descending vehicle holds (m).
    """

    def __init__(self, model: VehicleModel, allocator: Allocator, n: int, settings: AutopilotSettings) -> None:
        self.model, self.allocator, self.n, self.s = model, allocator, n, settings
        self.flight = np.full(n, Flight.HOLD)  # before its agent's first command a vehicle holds
        self.hold_point = np.full((n, 3), np.nan)
        self._kw = np.asarray(settings.k_omega, float)
        self._iz = np.zeros(n)  # the integral of the vertical velocity error (m/s)
        self._t = None

    def __call__(
        self, t: float, est: StateEstimate, agent_cmd: np.ndarray, answered: np.ndarray, on_ground: np.ndarray
    ) -> tuple[np.ndarray, list[tuple[int, Flight, Flight]]]:
        """The rotor speeds ``(N, M)`` at control instant ``t`` and the changes of who flies.

        Parameters
        ----------
        t : float
            The control instant (s, simulation time).
        est : StateEstimate
            The vehicles' estimated state (what the flight controller senses).
        agent_cmd : ndarray, shape (N, M)
            Each agent's newest rotor-speed command (rad/s).
        answered : ndarray, shape (N,)
            The simulation time of the sample each newest command answers (−inf: none yet).
        on_ground : ndarray of bool, shape (N,)
            Whether each vehicle rests on the ground.

        Returns
        -------
        speeds : ndarray, shape (N, M)
        changes : list of (vehicle, from, to)
        """
        age = t - np.asarray(answered, float)
        want = np.where(
            age <= self.s.hold_after_s,
            Flight.AGENT,
            np.where(age <= self.s.land_after_s, Flight.HOLD, Flight.DESCEND),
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
        dt = 0.0 if self._t is None else max(0.0, t - self._t)
        self._t = t
        self.flight = want.astype(int)
        speeds = np.array(agent_cmd, float, copy=True)
        own = np.flatnonzero((want == Flight.HOLD) | (want == Flight.DESCEND))
        if len(own):
            speeds[own] = self._fly(est, own, want[own] == Flight.DESCEND, dt)
        speeds[want == Flight.LANDED] = 0.0
        return speeds, changes

    def _fly(self, est: StateEstimate, idx: np.ndarray, descend: np.ndarray, dt: float) -> np.ndarray:
        """Hold (or descend over) the hold point, level: rotor speeds of vehicles ``idx``."""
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
        norm = np.linalg.norm(a, axis=1, keepdims=True)
        a = a * np.minimum(1.0, s.max_accel_m_s2 / np.maximum(norm, 1e-12))
        sub = StateEstimate(p, v, est.attitude[idx], est.angular_velocity[idx], None)
        yaw = yaw_of(est.attitude[idx])
        zeros = np.zeros((len(idx), 3))
        cmd, _ = acceleration_to_command(self.model, a, sub, wrap_angle(yaw), s.k_rot, self._kw, zeros, zeros)
        return self.allocator(cmd.thrust, cmd.torque)
