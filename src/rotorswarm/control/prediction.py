"""The state a delayed command will meet: the rigid body (2.1) integrated through the commands in flight.

A controller whose commands reach the vehicle ``D`` control periods after the sample they answer (a swarm
agent that closes the attitude loop over a network, issue #32: 40–60 ms on a loaded 2-core machine at
50 Hz, against the one period the laws are tuned for) computes each command for a state that is already
``D`` periods old when the command is flown. The attitude loop (k_R = 12, k_ω = 14) loses its phase margin
to that: with one period more, a hexarotor's torques chatter between the rotors' bounds, the thrust cannot
come down and the vehicle climbs out of the flight area; with two it diverges.

The cure is the prediction half of a Smith predictor (Smith 1957; for networked control, e.g. Hespanha,
Naghshtabrizi and Xu 2007, §IV): the commands already sent and not yet flown are known to the controller,
so it integrates the nominal model through them, from the state measured, and computes its command for the
state it will meet. With the wrench ``(T, τ)`` held over each period and the observer's estimates
``b̂_F`` (world) and ``b̂_τ`` (body) as the external wrench (3.35)–(3.40):

    ṗ = v,    m v̇ = R T e3 − m g e3 + b̂_F,    Ṙ = R [ω]×,    J ω̇ = τ − ω × Jω + b̂_τ        (2.1)

integrated with ``SUBSTEPS`` steps per period by the midpoint rule (second order): the rates at the step's
middle ``ω_½ = ω + ω̇(ω) h/2`` give ``ω⁺ = ω + ω̇(ω_½) h`` and ``R⁺ = R exp([ω_½]× h)``; the thrust acts along
the body axis at the step's middle, and position and velocity are exact for that constant acceleration;
and, for a model with motor lag τ_m > 0, each command through the observer's first-order motor model
(the mean of ``y⁺ = u + (y − u) e^(−h/τ_m)`` over the step), from the wrench the observer believes the
rotors produce now. Without commands in flight the prediction is the estimate itself.

The prediction is only as good as the model; what it gets wrong is an error of ``D`` periods' integration
(a few millimetres and tenths of a degree here), which the feedback then sees as it would any model error.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rotorswarm.control.base import StateEstimate, VehicleModel
from rotorswarm.control.observer import motor_response
from rotorswarm.geometry import E3, cross, expm_so3

SUBSTEPS = 4  # integration steps per held command


def _inverse_inertia_times(model: VehicleModel, x: np.ndarray) -> np.ndarray:
    """``J⁻¹ x`` for rows ``x`` ``(N, 3)``, with the model's one inertia or one per vehicle."""
    J = np.asarray(model.inertia, float)
    if J.ndim == 2:
        return np.linalg.solve(J, x.T).T
    return np.linalg.solve(J, x[:, :, None])[:, :, 0]


def _angular_acceleration(model: VehicleModel, w: np.ndarray, torque: np.ndarray) -> np.ndarray:
    """``ω̇ = J⁻¹ (τ − ω × Jω)`` (2.1), ``torque`` the sum of the command's and the external one."""
    return _inverse_inertia_times(model, torque - cross(w, model.times_inertia(w)))


def predict(
    model: VehicleModel,
    est: StateEstimate,
    wrenches: Sequence[np.ndarray],
    dt: float,
    force: np.ndarray | None = None,
    torque: np.ndarray | None = None,
    produced: np.ndarray | None = None,
) -> StateEstimate:
    """The state after the wrenches ``wrenches`` (each ``(N, 4)``: thrust, torque), held ``dt`` each in order.

    Parameters
    ----------
    model
        The nominal model (mass, inertia, gravity, motor time constant).
    est
        The state measured now.
    wrenches
        The commands in flight, oldest first (each flown for ``dt`` before the next).
    dt
        The control period (s).
    force, torque
        The external force (world, N) and torque (body, N m) estimated, ``(N, 3)`` each; default zero.
    produced
        With motor lag: the ``(N, 4)`` wrench the rotors produce now (the observer's motor model), default the
        first command.

    Returns
    -------
    StateEstimate
        The predicted state; its ``acceleration`` is the last step's (world, gravity removed). ``est`` itself
        when ``wrenches`` is empty.
    """
    if len(wrenches) == 0:
        return est
    n = est.n
    m, g = model.mass_column, model.gravity
    F = np.zeros((n, 3)) if force is None else np.asarray(force, float)
    tq = np.zeros((n, 3)) if torque is None else np.asarray(torque, float)
    p, v = est.position.astype(float).copy(), est.velocity.astype(float).copy()
    R, w = est.attitude.astype(float).copy(), est.angular_velocity.astype(float).copy()
    h = dt / SUBSTEPS
    tau = float(model.motor_time_constant)
    y = None if produced is None else np.asarray(produced, float).copy()
    a = np.zeros((n, 3))
    for u in wrenches:
        u = np.asarray(u, float)
        for _ in range(SUBSTEPS):
            mean, y = motor_response(u, y, h, tau) if tau > 0.0 else (u, y)
            dw1 = _angular_acceleration(model, w, mean[:, 1:] + tq)
            w_half = w + 0.5 * h * dw1
            dw = _angular_acceleration(model, w_half, mean[:, 1:] + tq)  # the midpoint rule (second order)
            R_half = R @ expm_so3((w + 0.25 * h * dw1) * (0.5 * h))
            a = R_half[:, :, 2] * mean[:, :1] / m - g * E3 + F / m
            p += v * h + 0.5 * a * h * h
            v += a * h
            R = R @ expm_so3(w_half * h)
            w += dw * h
    return StateEstimate(p, v, R, w, a)
