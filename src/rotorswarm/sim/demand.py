"""A scenario's peak demand on its vehicle: a built simulation's reference and disturbances, sampled.

:meth:`rotorswarm.sim.scenario.Scenario.checked` hands the result to
:func:`rotorswarm.vehicle.capacity.check_capacity`, which refuses what the true airframe cannot supply.
The reference is sampled every :data:`SAMPLE_S` seconds and each sample's thrust and yaw torque are those of
:func:`rotorswarm.vehicle.capacity.instant_demand`, against the scheduled external wrench and the worst
wind (its steady part, every gust at its peak, Dryden turbulence at :data:`TURBULENCE_SIGMAS` σ). A
re-planning trajectory (a :class:`~rotorswarm.trajectory.Planner` with ``limits``) is not known before it
flies: its demand is that of the planner's acceleration limits.
"""

from __future__ import annotations

import numpy as np

from rotorswarm.errors import ConfigError
from rotorswarm.trajectory import Planner
from rotorswarm.vehicle.capacity import Demand, instant_demand
from rotorswarm.vehicle.dynamics import GRAVITY

SAMPLE_S = 0.01  # the reference is sampled this often (s)
TURBULENCE_SIGMAS = 3.0  # Dryden turbulence is counted at this many standard deviations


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

    Raises
    ------
    ConfigError
        ``reference``: it cannot be evaluated, or is not finite, at a sample.
    """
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
        T, Y = instant_demand(m, Jzz, a, v, yaw_acc, f_ext, tau_ext, wind, k_lin, k_quad)
        if T > best_T:
            best_T, best_T_t = T, float(t)
        if Y > best_Y:
            best_Y, best_Y_t, T_at_Y = Y, float(t), T
        if planner_acc is not None:
            break  # the limits do not change along the flight
    eff = min(float(dist.battery.efficiency(float(t))) for t in (0.0, duration))
    origin = "the reference" if planner_acc is None else "the planner's acceleration limits ([planner] limits)"
    return Demand(best_T, best_T_t, best_Y, best_Y_t, T_at_Y, eff, origin)
