"""Capacity: can this airframe supply the thrust and the yaw torque a scenario demands?

Checked before anything flies (:meth:`rotorswarm.sim.scenario.Scenario.checked`), against the *true*
vehicle (the plant's mass, rotors and motor limits, after any model mismatch and at the battery's lowest
efficiency over the flight), so that a scenario the vehicle cannot fly is refused with the reason rather
than flown into saturation. This module is the maths of it; :func:`rotorswarm.sim.demand.scenario_demand`
samples a built simulation's reference and disturbances (every :data:`~rotorswarm.sim.demand.SAMPLE_S`
seconds; a re-planning trajectory: at the planner's acceleration limits) and keeps the peaks.

Demand at one instant (:func:`instant_demand`):

* **thrust** ``T(t) = m ‖a_ref(t) + g e3 − f_ext(t)/m‖ + ‖f_drag(t)‖``, the collective thrust of the flat
  outputs (3.1b) with the scheduled external force and the drag at the air-relative speed
  ``v_ref − w`` (the wind's steady part, gusts at their peak, Dryden turbulence at 3σ);
* **yaw torque** ``τ_z(t) = J_zz |ψ̈_ref(t)| + |τ_ext,z(t)|``.

Supply, from the allocation the controller flies with (:class:`~rotorswarm.vehicle.allocation.Allocator`,
the pseudo-inverse of (2.8)/(2.10)):

* **thrust**: ``(1 − THRUST_RESERVE)`` of every rotor at ``ω_max`` (times the battery's efficiency), the
  rest kept for attitude control;
* **yaw torque** at a collective thrust ``T``: the largest ``|τ_z|`` the allocation reaches with zero roll
  and pitch torque before a rotor leaves ``[ω_min, ω_max]`` (:func:`torque_authority`).

What this does not check: the roll and pitch torque a manoeuvre's body-rate changes need (they come from
the reference's jerk and snap and the attitude loop's gains), and the thrust a feedback controller spends
correcting errors (a step in a waypoint reference asks for what the controller decides).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rotorswarm.errors import ConfigError
from rotorswarm.vehicle.allocation import allocation_matrix
from rotorswarm.vehicle.dynamics import GRAVITY

THRUST_RESERVE = 0.10  # the share of the largest thrust kept for attitude control


def torque_authority(airframe, thrust: float) -> np.ndarray:
    """The largest body torque ``(3,)`` (N m) about each axis alone that the allocation adds to ``thrust``.

    Parameters
    ----------
    airframe : Airframe
        The rotors (positions, spins, coefficients) and motor limits.
    thrust : float
        The collective thrust (N).

    Returns
    -------
    ndarray, shape (3,)
        For roll, pitch and yaw: the largest ``|τ|`` (both signs) with the other two torques zero and every
        rotor within ``[ω_min², ω_max²]``; zeros if ``thrust`` itself is out of reach.
    """
    B = allocation_matrix(airframe)
    P = np.linalg.pinv(B)
    lo, hi = airframe.motor.omega_min**2, airframe.motor.omega_max**2
    u0 = P @ np.array([float(thrust), 0.0, 0.0, 0.0])
    if (u0 < lo - 1e-12).any() or (u0 > hi + 1e-12).any():
        return np.zeros(3)
    # A torque s moves the rotors along d = P[:, k + 1]; both signs stay inside the box while, for every
    # rotor that moves, s |d_i| is within its room both ways: min(ω_max² − u0_i, u0_i − ω_min²).
    room = np.minimum(hi - u0, u0 - lo)
    d = np.abs(P[:, 1:])  # (M, 3)
    with np.errstate(divide="ignore"):
        return np.maximum(0.0, np.where(d > 1e-15, room[:, None] / d, np.inf).min(axis=0))


@dataclass(frozen=True)
class Demand:
    """A scenario's peak demands on its vehicle.

    Parameters
    ----------
    thrust_N : float
        The largest collective thrust the reference asks for (N).
    thrust_at_s : float
        When (s).
    yaw_torque_Nm : float
        The largest yaw torque it asks for (N m).
    yaw_at_s : float
        When (s).
    thrust_with_yaw_N : float
        The collective thrust at that instant (N).
    efficiency : float
        The battery's lowest motor efficiency over the flight (the supply is scaled by it).
    origin : str
        What asks for it: ``"the reference"`` or ``"the planner's limits"``.
    """

    thrust_N: float
    thrust_at_s: float
    yaw_torque_Nm: float
    yaw_at_s: float
    thrust_with_yaw_N: float
    efficiency: float = 1.0
    origin: str = "the reference"


def instant_demand(
    mass: float,
    yaw_inertia: float,
    acceleration: np.ndarray,
    velocity: np.ndarray,
    yaw_acceleration: float,
    force: np.ndarray,
    torque: np.ndarray,
    wind: np.ndarray,
    drag_linear: np.ndarray,
    drag_quadratic: float,
) -> tuple[float, float]:
    """The collective thrust and the yaw torque one instant of a reference asks of a vehicle.

    Parameters
    ----------
    mass : float
        The vehicle's mass (kg).
    yaw_inertia : float
        Its ``J_zz`` (kg m²).
    acceleration, velocity : ndarray, shape (3,)
        The reference's acceleration (m/s²) and velocity (m/s).
    yaw_acceleration : float
        ``|ψ̈_ref|`` (rad/s²).
    force, torque : ndarray, shape (3,)
        The external force (N) and torque (N m) acting then.
    wind : ndarray, shape (3,)
        The largest wind speed per axis (m/s), added to ``|velocity|`` for the worst air-relative speed.
    drag_linear : ndarray, shape (3,)
        Linear drag coefficients (N s/m).
    drag_quadratic : float
        Quadratic drag coefficient (N s²/m²).

    Returns
    -------
    thrust : float
        ``m ‖a + g e3 − f/m‖ + ‖f_drag‖`` (N).
    yaw_torque : float
        ``J_zz |ψ̈| + |τ_z|`` (N m).
    """
    air = np.abs(velocity) + wind  # the worst air-relative speed per axis
    drag = np.linalg.norm((drag_linear + drag_quadratic * np.linalg.norm(air)) * air)
    T = mass * np.linalg.norm(acceleration + np.array([0.0, 0.0, GRAVITY]) - np.asarray(force, float) / mass) + drag
    Y = yaw_inertia * yaw_acceleration + abs(float(np.asarray(torque, float)[2]))
    return float(T), float(Y)


def check_capacity(airframe, demand: Demand, source: str | None = None) -> None:
    """Refuse, with the reason, a demand the true ``airframe`` cannot supply.

    Parameters
    ----------
    airframe : Airframe
        The true vehicle (mass after mismatch).
    demand : Demand
        What the scenario asks (:func:`rotorswarm.sim.demand.scenario_demand`).
    source : str, optional
        The scenario's file, for the error.

    Raises
    ------
    ConfigError
        ``airframe``: the peak thrust above ``(1 − THRUST_RESERVE)`` of the largest, or the yaw torque
        above the allocation's authority at that instant's thrust; the message gives both numbers and when.
    """
    eff = demand.efficiency
    supply = (1.0 - THRUST_RESERVE) * airframe.max_thrust() * eff
    weight = airframe.mass * GRAVITY
    if demand.thrust_N > supply:
        raise ConfigError(
            "airframe",
            f"{airframe.name!r} cannot supply the thrust {demand.origin} demands: {demand.thrust_N:.3g} N "
            f"({demand.thrust_N / weight:.2f} × its weight) at t = {demand.thrust_at_s:.2f} s, against "
            f"{supply:.3g} N ({supply / weight:.2f} × weight: {100 * (1 - THRUST_RESERVE):.0f} % of its "
            f"largest thrust{'' if eff == 1.0 else f' at {eff:.2f} motor efficiency'}, the rest kept for "
            "attitude control)",
            source,
        )
    if demand.yaw_torque_Nm > 0:
        # The battery's efficiency scales every rotor's thrust and torque alike: the speeds it takes grow.
        authority = torque_authority(airframe, demand.thrust_with_yaw_N / eff)[2] * eff
        if demand.yaw_torque_Nm > authority:
            raise ConfigError(
                "airframe",
                f"{airframe.name!r} cannot supply the yaw torque this scenario demands: "
                f"{demand.yaw_torque_Nm:.3g} N m at t = {demand.yaw_at_s:.2f} s, against {authority:.3g} N m "
                f"that its rotors reach at that instant's thrust ({demand.thrust_with_yaw_N:.3g} N) with "
                "zero roll and pitch torque",
                source,
            )
