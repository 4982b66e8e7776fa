"""Capacity: can this airframe supply the thrust and the yaw torque a scenario demands?

Checked before anything flies (:meth:`rotorswarm.sim.scenario.Scenario.checked`), against the *true*
vehicle (the plant's mass, rotors and motor limits, after any model mismatch and at the battery's lowest
efficiency over the flight), so that a scenario the vehicle cannot fly is refused with the reason rather
than flown into saturation.

Demand, sampled along the reference every :data:`SAMPLE_S` seconds (a re-planning trajectory: at the
planner's acceleration limits):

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
SAMPLE_S = 0.01  # the reference is sampled this often (s)
TURBULENCE_SIGMAS = 3.0  # Dryden turbulence is counted at this many standard deviations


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


def _wind_bound(wind, duration: float) -> np.ndarray:
    """The wind's steady velocity plus every gust at its peak plus 3σ of turbulence, per axis (m/s)."""
    w = np.abs(np.asarray(wind.constant.velocity, float)).copy()
    for g in wind.gusts:
        if g.t_on < duration:
            w = w + np.abs(np.asarray(g.velocity, float))
    turb = wind.turbulence
    if turb is not None:
        w = w + TURBULENCE_SIGMAS * np.abs(np.broadcast_to(np.asarray(turb.sigma, float), (3,)))
    return w


def scenario_demand(sim, duration: float) -> Demand:
    """The peak thrust and yaw torque a built simulation's reference asks of its (first) vehicle.

    Parameters
    ----------
    sim : Simulation
        The simulation a scenario builds (its plant is the true vehicle, its trajectory the reference).
    duration : float
        How long it flies (s).

    Returns
    -------
    Demand
    """
    from rotorswarm.trajectory import Planner

    p = sim.plant.params
    m, Jzz = float(p.mass[0]), float(p.inertia[0][2, 2])
    dist = sim.disturbances
    times = np.arange(0.0, duration + 1e-9, SAMPLE_S)
    wind = _wind_bound(dist.wind, duration)
    k_lin, k_quad = p.drag_linear[0], float(p.drag_quadratic[0])
    traj = sim.trajectory
    planner_acc = None
    if isinstance(traj, Planner) and hasattr(traj, "limits"):
        planner_acc = np.asarray(traj.limits.acceleration, float)
    best_T, best_T_t, best_Y, best_Y_t, T_at_Y = 0.0, 0.0, 0.0, 0.0, m * GRAVITY
    for t in times:
        if planner_acc is not None:
            a, v, yaw_acc = planner_acc * np.array([1.0, 0.0, 1.0]), np.asarray(traj.limits.velocity, float), 0.0
        else:
            try:
                with np.errstate(over="raise", invalid="raise", divide="raise"):
                    ref = traj(float(t))
                a = np.asarray(ref.acceleration, float).reshape(-1, 3)[0]
                v = np.asarray(ref.velocity, float).reshape(-1, 3)[0]
                yaw_acc = float(np.abs(np.asarray(ref.yaw_acceleration, float)).ravel()[0])
            except (ArithmeticError, ValueError, FloatingPointError) as exc:
                raise ConfigError("reference", f"cannot be evaluated at t = {t:.2f} s: {exc}") from None
            if not (np.isfinite(a).all() and np.isfinite(v).all() and np.isfinite(yaw_acc)):
                raise ConfigError("reference", f"is not finite at t = {t:.2f} s (acceleration {a}, velocity {v})")
        f_ext, tau_ext = dist.wrench(float(t))
        air = np.abs(v) + wind  # the worst air-relative speed per axis
        drag = np.linalg.norm((k_lin + k_quad * np.linalg.norm(air)) * air)
        T = m * np.linalg.norm(a + np.array([0.0, 0.0, GRAVITY]) - np.asarray(f_ext, float) / m) + drag
        Y = Jzz * yaw_acc + abs(float(np.asarray(tau_ext, float)[2]))
        if T > best_T:
            best_T, best_T_t = float(T), float(t)
        if Y > best_Y:
            best_Y, best_Y_t, T_at_Y = float(Y), float(t), float(T)
        if planner_acc is not None:
            break  # the limits do not change along the flight
    eff = min(float(dist.battery.efficiency(float(t))) for t in (0.0, duration))
    origin = "the reference" if planner_acc is None else "the planner's acceleration limits ([planner] limits)"
    return Demand(best_T, best_T_t, best_Y, best_Y_t, T_at_Y, eff, origin)


def check_capacity(airframe, demand: Demand, source: str | None = None) -> None:
    """Refuse, with the reason, a demand the true ``airframe`` cannot supply.

    Parameters
    ----------
    airframe : Airframe
        The true vehicle (mass after mismatch).
    demand : Demand
        What the scenario asks (:func:`scenario_demand`).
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
