"""The state predictor through the commands in flight (control/prediction.py): its definition checked against an
independent integration of (2.1), its equilibria and closed forms, and the motor model's lag."""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from rotorswarm.control.base import StateEstimate, VehicleModel
from rotorswarm.control.prediction import predict

J = np.diag([0.0315, 0.0414, 0.0675])
MODEL = VehicleModel(1.43, J)
DT = 0.02


def _state(rng: np.random.Generator, n: int = 3) -> StateEstimate:
    R = Rotation.from_rotvec(rng.normal(0.0, 0.3, (n, 3))).as_matrix()
    return StateEstimate(rng.normal(0, 1, (n, 3)), rng.normal(0, 0.5, (n, 3)), R, rng.normal(0, 0.5, (n, 3)))


def _reference(model: VehicleModel, est: StateEstimate, wrenches, dt, force, torque) -> StateEstimate:
    """(2.1) by solve_ivp with the attitude as a quaternion (x, y, z, w): independent of the predictor's steps."""
    out = []
    for i in range(est.n):
        q0 = Rotation.from_matrix(est.attitude[i]).as_quat()
        x = np.concatenate([est.position[i], est.velocity[i], q0, est.angular_velocity[i]])
        for u in wrenches:

            def f(_t, x, u=u, i=i):
                v, q, w = x[3:6], x[6:10], x[10:13]
                R = Rotation.from_quat(q).as_matrix()
                a = R[:, 2] * u[i, 0] / model.mass - np.array([0, 0, model.gravity]) + force[i] / model.mass
                dw = np.linalg.solve(J, u[i, 1:] - np.cross(w, J @ w) + torque[i])
                qx, qy, qz, qw = q
                wx, wy, wz = w  # q̇ = ½ q ⊗ (ω, 0), body rates
                dq = 0.5 * np.array(
                    [
                        qw * wx + qy * wz - qz * wy,
                        qw * wy + qz * wx - qx * wz,
                        qw * wz + qx * wy - qy * wx,
                        -qx * wx - qy * wy - qz * wz,
                    ]
                )
                return np.concatenate([v, a, dq, dw])

            x = solve_ivp(f, (0.0, dt), x, rtol=1e-10, atol=1e-12).y[:, -1]
        out.append(x)
    x = np.array(out)
    R = Rotation.from_quat(x[:, 6:10]).as_matrix()
    return StateEstimate(x[:, :3], x[:, 3:6], R, x[:, 10:13])


def test_no_command_in_flight_is_the_estimate_itself():
    est = _state(np.random.default_rng(0))
    assert predict(MODEL, est, [], DT) is est


def test_hover_is_an_equilibrium():
    """Level, at rest, thrust m g minus the estimated push: nothing moves over four periods."""
    n = 2
    force = np.array([[0.3, -0.2, -1.5], [0.0, 0.0, 0.8]])
    est = StateEstimate(np.ones((n, 3)), np.zeros((n, 3)), np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3)))
    hover = np.zeros((n, 4))
    hover[:, 0] = MODEL.mass * MODEL.gravity - force[:, 2]
    force[:, :2] = 0.0
    out = predict(MODEL, est, [hover] * 4, DT, force=force)
    np.testing.assert_allclose(out.position, est.position, atol=1e-12)
    np.testing.assert_allclose(out.velocity, 0.0, atol=1e-12)
    np.testing.assert_allclose(out.attitude, est.attitude, atol=1e-12)
    np.testing.assert_allclose(out.angular_velocity, 0.0, atol=1e-12)


def test_free_fall_is_exact():
    est = _state(np.random.default_rng(1))
    out = predict(MODEL, est, [np.zeros((3, 4))] * 3, DT)
    T = 3 * DT
    g = np.array([0.0, 0.0, -MODEL.gravity])
    np.testing.assert_allclose(out.position, est.position + est.velocity * T + 0.5 * g * T**2, atol=1e-12)
    np.testing.assert_allclose(out.velocity, est.velocity + g * T, atol=1e-12)


def test_matches_an_independent_integration_of_the_rigid_body():
    """Random states, wrenches and external wrenches over 1–5 periods: within 10 µm, 2e-5 m/s, 0.001° and
    1e-5 rad/s of solve_ivp on (2.1) with quaternions (the predictor: four midpoint steps per period; measured
    errors ≤ 2.4 µm, 6e-6 m/s, 1e-4°, 2e-6 rad/s)."""
    rng = np.random.default_rng(2)
    for d in (1, 3, 5):
        est = _state(rng)
        wrenches = [np.column_stack([rng.uniform(8, 22, 3), rng.normal(0, 0.15, (3, 3))]) for _ in range(d)]
        force, torque = rng.normal(0, 1.0, (3, 3)), rng.normal(0, 0.05, (3, 3))
        out = predict(MODEL, est, wrenches, DT, force=force, torque=torque)
        ref = _reference(MODEL, est, wrenches, DT, force, torque)
        np.testing.assert_allclose(out.position, ref.position, atol=1e-5)
        np.testing.assert_allclose(out.velocity, ref.velocity, atol=2e-5)
        err = Rotation.from_matrix(np.swapaxes(out.attitude, 1, 2) @ ref.attitude).magnitude()
        assert np.degrees(err).max() < 0.001, (d, np.degrees(err))
        np.testing.assert_allclose(out.angular_velocity, ref.angular_velocity, atol=1e-5)


def test_motor_lag_delays_the_thrust_as_the_first_order_model_says():
    """From hover thrust, a thrust step through motors of τ_m: the vertical velocity after t is the integral of
    (ΔT/m)(1 − e^(−s/τ_m)), i.e. (ΔT/m)(t − τ_m(1 − e^(−t/τ_m))), not (ΔT/m) t."""
    tau = 0.03
    model = VehicleModel(1.43, J, motor_time_constant=tau)
    est = StateEstimate(np.zeros((1, 3)), np.zeros((1, 3)), np.eye(3)[None], np.zeros((1, 3)))
    hover = np.array([[model.mass * model.gravity, 0.0, 0.0, 0.0]])
    step = hover + np.array([[2.0, 0.0, 0.0, 0.0]])
    out = predict(model, est, [step] * 3, DT, produced=hover)
    t = 3 * DT
    expected = 2.0 / model.mass * (t - tau * (1 - np.exp(-t / tau)))
    assert abs(out.velocity[0, 2] - expected) < 1e-9
    instant = predict(model, est, [step] * 3, DT, produced=step)  # already there: no lag left
    assert abs(instant.velocity[0, 2] - 2.0 / model.mass * t) < 1e-9


def test_a_per_vehicle_inertia_is_used_row_by_row():
    rng = np.random.default_rng(3)
    est = _state(rng, 2)
    Js = np.stack([J, 2 * J])
    wrench = [np.column_stack([np.full(2, 14.0), np.tile([0.05, -0.02, 0.01], (2, 1))])]
    both = predict(VehicleModel(np.array([1.43, 1.43]), Js), est, wrench, DT)
    for i, Ji in enumerate(Js):
        one = StateEstimate(
            est.position[i : i + 1], est.velocity[i : i + 1], est.attitude[i : i + 1], est.angular_velocity[i : i + 1]
        )
        alone = predict(VehicleModel(1.43, Ji), one, [wrench[0][i : i + 1]], DT)
        np.testing.assert_allclose(both.angular_velocity[i], alone.angular_velocity[0], atol=1e-12)
