"""RobOR and RobOR+: the Lyapunov properties of chapter 3 and the analytic derivatives (errata 3–6)."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from rotorswarm.control import make_controller
from rotorswarm.control.base import Reference, StateEstimate, VehicleModel
from rotorswarm.control.laws import so3_torque as attitude_torque
from rotorswarm.control.laws import v_att
from rotorswarm.control.observer import WrenchObserver
from rotorswarm.control.robor import (
    position_errors,
    reference_attitude,
    thrust_vector,
    thrust_vector_derivatives,
    v_pos,
)
from rotorswarm.errors import ConfigError
from rotorswarm.geometry import expm_so3, gram_schmidt_reference, hat, project_to_so3, rot_x, vee
from rotorswarm.trajectory import Circle

K0 = np.array([1.2, 1.0, 1.5])
K = np.array([2.5, 3.0, 2.0])
M, G = 1.45, 9.81
J = np.diag([0.027, 0.026, 0.047])


def _ref_at(traj, t):
    return traj(t)


def _est(x, v, R=None, w=None, a=None):
    R = np.eye(3)[None] if R is None else R
    w = np.zeros((1, 3)) if w is None else w
    return StateEstimate(x[None], v[None], R, w, None if a is None else a[None])


@pytest.mark.parametrize("seed", range(4))
def test_v_pos_decreases_with_exact_disturbance_knowledge(seed):
    """(3.10)–(3.11): with R = R_ref (the force F' is applied) and b known, V_pos never increases."""
    rng = np.random.default_rng(seed)
    traj = Circle(np.array([0.0, 0.0, 1.0]), 1.0, 1.5)
    b = rng.normal(0, 2.0, 3)

    def rhs(t, s):
        x, v = s[:3], s[3:]
        F = thrust_vector(M, G, K0, K, _est(x, v), traj(t), b[None])[0]
        return np.concatenate([v, (F + b) / M - G * np.array([0, 0, 1.0])])

    s0 = np.concatenate([rng.normal(0, 2, 3), rng.normal(0, 2, 3)])
    sol = solve_ivp(rhs, (0, 6), s0, rtol=1e-10, atol=1e-12, dense_output=True)
    ts = np.linspace(0, 6, 1500)
    V = []
    for t in ts:
        s = sol.sol(t)
        ep, ev = position_errors(K0, _est(s[:3], s[3:]), traj(t))
        V.append(v_pos(K0, ep, ev)[0])
    V = np.array(V)
    assert V[0] > 1.0 and V[-1] < 1e-3 * V[0]
    assert np.all(np.diff(V) <= 1e-9 * V[0])


@pytest.mark.parametrize("seed", range(3))
def test_robor_v_pos1_is_nonincreasing_with_the_integral_estimate(seed):
    """(3.30)–(3.34): V_pos,1 = V_pos + Σ e_b,i²/(2 K_b,i), e_b = (b_est − b_F)/m, never increases."""
    rng = np.random.default_rng(10 + seed)
    Kb = np.array([0.6, 0.8, 1.0])
    traj = Circle(np.array([0.0, 0.0, 1.0]), 1.0, 1.0)
    bF = rng.normal(0, 2.0, 3)

    def rhs(t, s):
        x, v, be = s[:3], s[3:6], s[6:]
        est = _est(x, v)
        F = thrust_vector(M, G, K0, K, est, traj(t), be[None])[0]
        _, ev = position_errors(K0, est, traj(t))
        return np.concatenate([v, (F + bF) / M - G * np.array([0, 0, 1.0]), M * Kb * ev[0]])

    s0 = np.concatenate([rng.normal(0, 1, 6), np.zeros(3)])
    sol = solve_ivp(rhs, (0, 30), s0, rtol=1e-10, atol=1e-12, dense_output=True)
    V = []
    for t in np.linspace(0, 30, 3000):
        s = sol.sol(t)
        ep, ev = position_errors(K0, _est(s[:3], s[3:6]), traj(t))
        eb = (s[6:] - bF) / M
        V.append(v_pos(K0, ep, ev)[0] + np.sum(eb**2 / (2 * Kb)))
    V = np.array(V)
    assert np.all(np.diff(V) <= 1e-9 * V[0])
    assert np.allclose(sol.sol(30)[6:], bF, atol=0.05)  # and the estimate converges to b_F


def _exogenous_reference(t, c):
    """A smooth attitude reference with known ω_ref and ω̇_ref: R_ref = exp(hat(a(t))) R0 is awkward,
    so integrate Ṙ_ref = R_ref Q(ω_ref) alongside with ω_ref(t) = c0 + c1 sin(t) + c2 cos(2t)."""
    w = c[0] + c[1] * np.sin(t) + c[2] * np.cos(2 * t)
    dw = c[1] * np.cos(t) - 2 * c[2] * np.sin(2 * t)
    return w, dw


@pytest.mark.parametrize("angle_deg", [30.0, 90.0, 150.0, 170.0])
@pytest.mark.parametrize("seed", range(2))
def test_v_att_decreases_from_large_errors(angle_deg, seed):
    """(3.20), erratum 5: V_att = ½‖e_ω‖² + 3 − tr(E) never increases, attitude errors up to 170°."""
    rng = np.random.default_rng(seed)
    c = rng.normal(0, 0.8, (3, 3))
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R0_ref = expm_so3(rng.normal(size=3))
    R0 = R0_ref @ expm_so3(np.deg2rad(angle_deg) * axis)
    w0 = rng.normal(0, 1.0, 3)
    k_rot, k_w = 12.0, np.array([14.0, 14.0, 8.0])

    def unpack(s):
        return s[:9].reshape(3, 3), s[9:12], s[12:].reshape(3, 3)

    def rhs(t, s):
        R, w, Rr = unpack(s)
        wr, dwr = _exogenous_reference(t, c)
        tau, _ = attitude_torque(J, R[None], w[None], Rr[None], wr[None], dwr[None], k_rot, k_w, np.zeros((1, 3)))
        dw = np.linalg.solve(J, tau[0] - np.cross(w, J @ w))
        return np.concatenate([(R @ hat(w)).ravel(), dw, (Rr @ hat(wr)).ravel()])

    s0 = np.concatenate([R0.ravel(), w0, R0_ref.ravel()])
    T = 8.0
    sol = solve_ivp(rhs, (0, T), s0, method="DOP853", rtol=1e-11, atol=1e-12, dense_output=True)
    V = []
    for t in np.linspace(0, T, 2000):
        R, w, Rr = unpack(sol.sol(t))
        R, Rr = project_to_so3(R), project_to_so3(Rr)
        wr, dwr = _exogenous_reference(t, c)
        _, ew = attitude_torque(J, R[None], w[None], Rr[None], wr[None], dwr[None], k_rot, k_w, np.zeros((1, 3)))
        V.append(v_att(R[None], Rr[None], ew)[0])
    V = np.array(V)
    assert V[0] > 3.0 - 1 - 2 * np.cos(np.deg2rad(angle_deg)) - 1e-9
    assert np.all(np.diff(V) <= 1e-8)
    assert V[-1] < 1e-3


def test_fdot_matches_finite_differences():
    """Erratum 3: the full analytic Ḟ' of (3.7) against a central difference along a trajectory."""
    rng = np.random.default_rng(5)
    traj = Circle(np.array([0.0, 0.0, 1.0]), 1.0, 1.3)
    b = rng.normal(0, 1, 3)
    db = rng.normal(0, 0.5, 3)

    def state(t):  # any smooth vehicle motion with known velocity and acceleration
        x = np.array([np.sin(t), 0.3 * t**2, 1 + 0.2 * np.cos(3 * t)])
        v = np.array([np.cos(t), 0.6 * t, -0.6 * np.sin(3 * t)])
        a = np.array([-np.sin(t), 0.6, -1.8 * np.cos(3 * t)])
        return x, v, a

    def F(t):
        x, v, a = state(t)
        return thrust_vector(M, G, K0, K, _est(x, v, a=a), traj(t), (b + db * t)[None])[0]

    for t in (0.3, 1.1, 2.7):
        x, v, a = state(t)
        dF, _ = thrust_vector_derivatives(M, K0, K, _est(x, v, a=a), traj(t), db[None], np.zeros((1, 3)))
        h = 1e-5
        np.testing.assert_allclose(dF[0], (F(t + h) - F(t - h)) / (2 * h), rtol=1e-6, atol=1e-6)


def test_the_thesis_printed_fdot_misses_a_term():
    """(3.22) as printed omits −2mK₀(v − v_ref); the difference is exactly that term."""
    traj = Circle(np.array([0.0, 0.0, 1.0]), 1.0, 1.0)
    x, v, a = np.array([0.2, 0.1, 1.0]), np.array([0.5, -0.2, 0.1]), np.array([0.1, 0.0, 0.2])
    ref = traj(0.4)
    dF, _ = thrust_vector_derivatives(M, K0, K, _est(x, v, a=a), ref, np.zeros((1, 3)), np.zeros((1, 3)))
    printed = -M * (2 * K0 + K) * (a - ref.acceleration[0]) - 2 * M * K0 * K * (v - ref.velocity[0]) + M * ref.jerk[0]
    np.testing.assert_allclose(dF[0] - printed, -2 * M * K0 * (v - ref.velocity[0]), atol=1e-12)


def test_rdot_ref_is_the_derivative_of_the_gram_schmidt_reference():
    """With R following R_ref (the derivation's assumption), Ṙ_ref = R_ref Q(ω_ref) from (3.23)–(3.24),
    erratum 4, keeps R equal to the Gram–Schmidt reference (3.8)–(3.9) built from F'(t); and the analytic
    ω̇_ref matches a central difference of ω_ref."""
    c = np.array([[0.3, -0.2, 14.0], [1.0, 0.5, 0.3], [-0.8, 0.6, 0.4], [0.5, -1.0, 0.2]])

    def Fs(t):
        F = c[0] + c[1] * t + c[2] * t**2 / 2 + c[3] * t**3 / 6
        dF = c[1] + c[2] * t + c[3] * t**2 / 2
        ddF = c[2] + c[3] * t
        return F[None], dF[None], ddF[None]

    ref = Reference.hold(np.zeros((1, 3)), yaw=0.0)

    def omega(t, R):
        F, dF, ddF = Fs(t)
        return reference_attitude(F, dF, ddF, R[None], np.zeros((1, 3)), ref)

    R0 = gram_schmidt_reference((Fs(0.0)[0] / np.linalg.norm(Fs(0.0)[0]))[0], np.eye(3))

    def rhs(t, s):
        R = s.reshape(3, 3)
        _, w, _ = omega(t, R)
        return (R @ hat(w[0])).ravel()

    sol = solve_ivp(rhs, (0, 2.0), R0.ravel(), method="DOP853", rtol=1e-12, atol=1e-13, dense_output=True)
    for t in (0.5, 1.0, 1.9):
        R = sol.sol(t).reshape(3, 3)
        F = Fs(t)[0][0]
        Rgs = gram_schmidt_reference(F / np.linalg.norm(F), R)
        np.testing.assert_allclose(Rgs, R, atol=1e-7)
        # ω̇_ref against the derivative of ω_ref along this trajectory.
        h = 1e-5
        _, w_p, _ = omega(t + h, sol.sol(t + h).reshape(3, 3))
        _, w_m, _ = omega(t - h, sol.sol(t - h).reshape(3, 3))
        _, _, dw = omega(t, R)
        # With R = R_ref the body yaw rate is ω_ref,z itself, so ṙ_ref = ½(0 − ψ̇).
        dw_fd = (w_p - w_m) / (2 * h)
        np.testing.assert_allclose(dw[0, :2], dw_fd[0, :2], rtol=1e-5, atol=1e-6)


def test_observer_converges_to_a_constant_wrench():
    """(3.38): the residual converges to the external wrench; with perfect data, exactly."""
    model = VehicleModel(1.45, J)
    obs = WrenchObserver(model, 1, 100.0, 20.0, 20.0)
    bF, bT = np.array([0.5, -0.3, 1.2]), np.array([0.05, -0.02, 0.01])
    v, w = np.zeros(3), np.zeros(3)
    R = np.eye(3)[None]
    T, tau = 14.0, np.array([0.01, 0.0, -0.02])
    dt = 0.01
    for k in range(300):
        est = StateEstimate(np.zeros((1, 3)), v[None].copy(), R, w[None].copy())
        obs.update(k * dt, est)
        obs.applied(k * dt, est, np.array([[T, *tau]]))
        # Exact nominal dynamics over the interval (constant inputs, ω×Jω ≈ 0 for these small rates).
        v = v + dt * (np.array([0, 0, T]) - np.array([0, 0, M * G]) + bF) / M
        w = w + dt * np.linalg.solve(J, tau - np.cross(w, J @ w) + bT)
    np.testing.assert_allclose(obs.force[0], bF, atol=1e-6)
    np.testing.assert_allclose(obs.torque[0], bT, atol=1e-4)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"k_force": 250.0}, "observer.k_force"),
        ({"k_torque": -1.0}, "observer.k_torque"),
    ],
)
def test_unstable_observer_gain_is_refused(kwargs, field):
    with pytest.raises(ConfigError) as exc:
        WrenchObserver(VehicleModel(1.45, J), 1, 100.0, **kwargs)
    assert (exc.value.field == field and "unstable" in str(exc.value)) or "> 0" in str(exc.value)


@pytest.mark.parametrize(
    ("name", "params", "field"),
    [
        ("robor", {"kb": 0.0}, "robor.kb"),
        ("robor+", {"k0": [1.0, -1.0, 1.0]}, "robor+.k0"),
        ("backstepping", {"k_rot": 0.0}, "backstepping.k_rot"),
        ("robor+", {"k_force": 300.0}, "observer.k_force"),
    ],
)
def test_nonpositive_gains_are_refused(name, params, field):
    with pytest.raises(ConfigError) as exc:
        make_controller(name, VehicleModel(1.45, J), 1, params)
    assert exc.value.field == field


def test_vee_of_s_is_the_attitude_error():
    R_ref = rot_x(0.0)
    R = rot_x(0.3)
    s = vee(R_ref.T @ R - R.T @ R_ref)
    np.testing.assert_allclose(s, [2 * np.sin(0.3), 0, 0])


def _printed_torque(J, R, w, R_ref, w_ref, dw_ref, k_rot, k_w, b_tau):
    """(3.21)/(3.42) in erratum 5's form, written as the matrix products of the module docstring."""
    T = lambda M: np.swapaxes(M, -1, -2)  # noqa: E731
    S = T(R_ref) @ R - T(R) @ R_ref
    dR, dR_ref = R @ hat(w), R_ref @ hat(w_ref)
    dS = T(dR_ref) @ R + T(R_ref) @ dR - T(dR) @ R_ref - T(R) @ dR_ref
    e_w = w - (-0.5 * k_rot * vee(S) + w_ref)
    alpha = -0.5 * k_rot * vee(dS) + dw_ref - k_w * e_w - vee(S)
    Jm = np.broadcast_to(J, R.shape)
    return np.einsum("nij,nj->ni", Jm, alpha) + np.cross(w, np.einsum("nij,nj->ni", Jm, w)) - b_tau, e_w


@pytest.mark.parametrize("per_vehicle_inertia", [False, True])
def test_compiled_attitude_torque_is_the_printed_law(per_vehicle_inertia):
    rng = np.random.default_rng(11)
    n = 64
    R = expm_so3(rng.normal(0, 1.5, (n, 3)))
    R_ref = expm_so3(rng.normal(0, 1.5, (n, 3)))
    w, w_ref, dw_ref, b_tau = (rng.normal(0, 3, (n, 3)) for _ in range(4))
    J = np.diag([0.02, 0.025, 0.04]) + 0.002 * np.ones((3, 3))
    if per_vehicle_inertia:
        J = J * rng.uniform(0.5, 2.0, (n, 1, 1))
    k_w = np.array([14.0, 13.0, 8.0])
    tau, e_w = attitude_torque(J, R, w, R_ref, w_ref, dw_ref, 12.0, k_w, b_tau)
    tau0, e_w0 = _printed_torque(J, R, w, R_ref, w_ref, dw_ref, 12.0, k_w, b_tau)
    np.testing.assert_allclose(tau, tau0, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(e_w, e_w0, rtol=1e-12, atol=1e-12)
    one, _ = attitude_torque(
        J[0] if per_vehicle_inertia else J, R[0], w[0], R_ref[0], w_ref[0], dw_ref[0], 12.0, k_w, b_tau[0]
    )
    np.testing.assert_allclose(one, tau[0], rtol=1e-12, atol=1e-12)
