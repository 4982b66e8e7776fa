"""control/laws.py: the shared attitude-level laws — their properties, and that each is written once.

The laws are used by the controllers, the swarm's autopilot and every bridge; the tests check the maths
(Lyapunov decrease, equilibria, frames) and that the MAVLink vehicle flies GeoTrack's own gains.
"""

import ast
from pathlib import Path

import numpy as np
import pytest

from rotorswarm.control.base import StateEstimate, VehicleModel, actuator_time_scale
from rotorswarm.control.geotrack import GeoTrack
from rotorswarm.control.laws import (
    MIN_THRUST_FRACTION,
    attitude_setpoint,
    geotrack_gains,
    geotrack_torque,
    keep_thrust_up,
    rate_command,
    wrap_angle,
)
from rotorswarm.geometry import expm_so3, hat, project_to_so3, vee
from rotorswarm.vehicle.airframe import load_airframe

SRC = Path(__file__).resolve().parents[1] / "src" / "rotorswarm"


def _random_rotation(rng: np.random.Generator, angle: float) -> np.ndarray:
    axis = rng.normal(size=3)
    return expm_so3((angle * axis / np.linalg.norm(axis))[None])[0]


def test_wrap_angle_lands_in_the_half_open_interval_and_keeps_the_angle():
    a = np.linspace(-20.0, 20.0, 4001)
    w = wrap_angle(a)
    assert (w >= -np.pi).all() and (w < np.pi).all()
    assert np.allclose(np.cos(w), np.cos(a)) and np.allclose(np.sin(w), np.sin(a))


def test_keep_thrust_up_raises_only_a_too_low_vertical_component():
    F = np.array([[1.0, 2.0, -5.0], [0.0, 0.0, 20.0]])
    out = keep_thrust_up(F.copy(), 1.5, 9.81)
    assert out[0, 2] == pytest.approx(MIN_THRUST_FRACTION * 1.5 * 9.81)
    assert out[0, :2].tolist() == [1.0, 2.0] and out[1].tolist() == [0.0, 0.0, 20.0]
    per_vehicle = keep_thrust_up(np.zeros((2, 3)), np.array([1.0, 2.0]), 10.0)
    assert per_vehicle[:, 2] == pytest.approx([0.5, 1.0])


def test_attitude_setpoint_points_the_body_z_axis_along_the_thrust_vector():
    rng = np.random.default_rng(3)
    model = VehicleModel.of(load_airframe("quadrol"))
    n = 16
    R = np.array([_random_rotation(rng, 0.6) for _ in range(n)])
    est = StateEstimate(np.zeros((n, 3)), np.zeros((n, 3)), R, np.zeros((n, 3)), None)
    a = rng.normal(scale=3.0, size=(n, 3))
    b = rng.normal(scale=1.0, size=(n, 3))
    yaw_ref = rng.uniform(-np.pi, np.pi, n)
    sp = attitude_setpoint(model, a, est, yaw_ref, b)
    F = keep_thrust_up(model.mass * (a + [0, 0, model.gravity]) - b, model.mass, model.gravity)
    assert sp.thrust == pytest.approx(np.linalg.norm(F, axis=1))
    assert np.allclose(sp.attitude[:, :, 2], F / sp.thrust[:, None])
    assert np.allclose(np.linalg.det(sp.attitude), 1.0)
    assert np.allclose(np.swapaxes(sp.attitude, 1, 2) @ sp.attitude, np.eye(3), atol=1e-12)
    assert sp.rate[:, :2].tolist() == np.zeros((n, 2)).tolist()


def test_rate_command_at_zero_error_is_the_reference_rate_in_the_body_frame():
    rng = np.random.default_rng(0)
    R = np.array([_random_rotation(rng, 1.0) for _ in range(5)])
    w_ref = rng.normal(size=(5, 3))
    out = rate_command(R, R, w_ref, np.array([4.0, 4.0, 1.5]))
    assert np.allclose(out, w_ref)


@pytest.mark.parametrize("angle", [0.2, 1.0, 2.5])
def test_rate_command_decreases_the_attitude_error_function(angle):
    """Ψ = ½ tr(I − R_refᵀR) decreases along Ṙ = R hat(ω_c), with Ψ̇ = −k ‖e_R‖² (k_R = k on every axis)."""
    rng = np.random.default_rng(int(angle * 10))
    R_ref = _random_rotation(rng, 0.7)[None]
    R = R_ref @ _random_rotation(rng, angle)[None]
    k, dt = 3.0, 1e-3
    psi = []
    for _ in range(3000):
        w = rate_command(R, R_ref, np.zeros((1, 3)), np.full(3, k))
        eR = 0.5 * vee(np.swapaxes(R_ref, 1, 2) @ R - np.swapaxes(R, 1, 2) @ R_ref)
        dpsi_predicted = -k * float(np.sum(eR * eR))
        p0 = 0.5 * float(np.trace(np.eye(3) - R_ref[0].T @ R[0]))
        R = project_to_so3(R @ expm_so3(w * dt))
        p1 = 0.5 * float(np.trace(np.eye(3) - R_ref[0].T @ R[0]))
        assert (p1 - p0) / dt == pytest.approx(dpsi_predicted, rel=0.02, abs=1e-6)
        psi.append(p1)
    assert np.all(np.diff(psi) <= 1e-12)
    assert psi[-1] < 1e-4 * max(psi[0], 1e-3)


def test_geotrack_torque_is_the_printed_law_on_one_vehicle():
    rng = np.random.default_rng(7)
    model = VehicleModel.of(load_airframe("quadroxl"))
    J = model.inertia
    R, Rd = _random_rotation(rng, 0.8), _random_rotation(rng, 0.3)
    W, Wd, dWd = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
    kR, kW = np.array([3.0, 3.1, 1.2]), np.array([0.5, 0.6, 0.2])
    M, eR, eW = geotrack_torque(model, R[None], W[None], Rd[None], Wd[None], dWd[None], kR, kW)
    eR_p = 0.5 * vee((Rd.T @ R - R.T @ Rd)[None])[0]
    eW_p = W - R.T @ Rd @ Wd
    M_p = -kR * eR_p - kW * eW_p + np.cross(W, J @ W) - J @ (hat(W[None])[0] @ R.T @ Rd @ Wd - R.T @ Rd @ dWd)
    assert np.allclose(eR[0], eR_p) and np.allclose(eW[0], eW_p) and np.allclose(M[0], M_p)


def test_the_mavlink_vehicle_flies_geotracks_own_attitude_gains_on_a_slow_motor_vehicle():
    """The offboard attitude law of the simulated MAVLink vehicle used to carry its own copy of GeoTrack's gains,
    without the actuator-lag scaling: on the 75 ms Crazyflie, k_R was 1/s² ≈ 2.7 × GeoTrack's."""
    from rotorswarm.bridges.mavlink import MavlinkConfig, MavlinkVehicles

    af = load_airframe("crazyflie")
    model = VehicleModel.of(af)
    s = actuator_time_scale(model)
    assert s < 0.7  # slow motors: the defaults are slowed
    vehicles = MavlinkVehicles(af, np.zeros((1, 3)), MavlinkConfig(gcs=("127.0.0.1:14999",)))
    try:
        geo = GeoTrack(model, 1, 100.0)
        assert np.allclose(vehicles.kR, geo.gains["kR"]) and np.allclose(vehicles.kW, geo.gains["kW"])
        assert np.allclose(vehicles.kR, geotrack_gains(model)["kR"])
        old = np.diag(model.inertia) * 120.0  # the copy the bridge had
        assert np.allclose(old / vehicles.kR, 1.0 / s**2) and old[0] / vehicles.kR[0] > 2.5
    finally:
        vehicles.stop()


LAWS = {"wrap_angle", "keep_thrust_up", "attitude_setpoint", "so3_torque", "geotrack_torque", "rate_command"}


def test_each_shared_law_is_defined_once_in_the_package():
    """No module but control/laws.py defines a function of the same name, and no module writes the minimum-thrust
    clamp as a literal (``np.maximum(F[:, 2], 0.05 * …)``)."""
    found: dict[str, list[str]] = {}
    for path in SRC.rglob("*.py"):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef) and node.name in LAWS:
                found.setdefault(node.name, []).append(str(path.relative_to(SRC)))
            if isinstance(node, ast.Call) and ast.unparse(node.func) == "np.maximum" and len(node.args) == 2:
                text = ast.unparse(node)
                assert "[:, 2]" not in text or "0.05" not in text, f"{path.relative_to(SRC)}: {text}"
    for name in LAWS:
        assert found.get(name) == ["control/laws.py"], (name, found.get(name))
