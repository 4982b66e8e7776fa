"""Sensors, estimator and disturbance models."""

import numpy as np
import pytest

from rotorswarm.disturbance.battery import Battery
from rotorswarm.disturbance.wind import DrydenTurbulence, Gust, WindField
from rotorswarm.disturbance.wrench import ScheduledWrench, WrenchStep
from rotorswarm.errors import ConfigError
from rotorswarm.geometry import expm_so3, rotation_angle
from rotorswarm.sensing.attitude import ComplementaryFilter
from rotorswarm.sensing.imu import IMU
from rotorswarm.sensing.mocap import MotionCapture, VelocityFilter


def test_mocap_rate_noise_and_latency():
    rng = np.random.default_rng(0)
    mc = MotionCapture(1, rate_hz=120, latency_s=0.01, position_noise_m=0.001, rng=rng)
    mc.sample(0.0, np.array([[1.0, 2.0, 3.0]]), np.eye(3)[None])
    assert mc.latest(0.005) is None  # not arrived yet
    t, p, _ = mc.latest(0.0101)
    assert t == 0.0 and np.abs(p - [1, 2, 3]).max() < 0.01
    samples = []
    for k in range(2000):
        mc.sample(k / 120, np.zeros((1, 3)), np.eye(3)[None])
        samples.append(mc.latest(k / 120 + 0.02)[1][0])
    assert abs(np.std(np.array(samples)[:, 0]) - 0.001) < 1e-4


def test_velocity_filter_recovers_a_constant_velocity():
    vf = VelocityFilter(1, cutoff_hz=20)
    for k in range(200):
        t = k / 120
        vf.update(t, np.array([[2.0 * t, -1.0 * t, 0.5]]))
    np.testing.assert_allclose(vf.velocity, [[2.0, -1.0, 0.0]], atol=1e-9)


def test_imu_reads_gravity_at_rest_and_bias_drifts():
    imu = IMU(
        1,
        rate_hz=200,
        gyro_bias_init=0.0,
        accel_bias_init=0.0,
        gyro_noise_density=0.0,
        accel_noise_density=0.0,
        accel_bias_walk=0.0,
        gyro_bias_walk=0.01,
        rng=np.random.default_rng(1),
    )
    R = expm_so3(np.array([0.3, 0.0, 0.0]))[None]
    g, a = imu.measure(np.zeros((1, 3)), np.zeros((1, 3)), R)
    np.testing.assert_allclose(a[0], R[0].T @ [0, 0, 9.81], atol=1e-12)  # no accel noise or bias
    for _ in range(2000):
        g, _ = imu.measure(np.zeros((1, 3)), np.zeros((1, 3)), R)
    assert np.abs(g).max() > 0  # bias random walk


def test_complementary_filter_removes_gyro_bias_and_tracks_attitude():
    rng = np.random.default_rng(2)
    cf = ComplementaryFilter(1, k_p=5.0, k_i=1.0)
    bias = np.array([[0.05, -0.03, 0.02]])
    R = np.eye(3)[None]
    w = np.array([[0.2, 0.1, -0.3]])
    dt = 1 / 120
    for _ in range(120 * 30):
        R = R @ expm_so3(w * dt)
        cf.propagate(w + bias + 0.003 * rng.standard_normal((1, 3)), dt)
        cf.correct(R @ expm_so3(0.002 * rng.standard_normal((1, 3))), dt)
    np.testing.assert_allclose(cf.gyro_bias, bias, atol=0.01)
    assert np.rad2deg(rotation_angle(np.swapaxes(cf.attitude, 1, 2) @ R))[0] < 0.5


def test_dryden_turbulence_has_the_requested_standard_deviation():
    sigma = np.array([0.5, 0.3, 0.2])
    d = DrydenTurbulence(sigma, np.array([5.0, 5.0, 2.0]), mean_speed=2.0, dt=0.01, n=200, rng=np.random.default_rng(3))
    out = np.array([d.step() for _ in range(3000)])[500:]  # 200 vehicles × 25 s
    np.testing.assert_allclose(out.std(axis=(0, 1)), sigma, rtol=0.08)
    # Correlated in time: the lag-one autocorrelation of u is close to exp(−V dt / L).
    u = out[:, :, 0]
    rho = np.mean(u[1:] * u[:-1]) / np.mean(u * u)
    assert abs(rho - np.exp(-2.0 * 0.01 / 5.0)) < 0.01


def test_gust_switches_on_and_off_smoothly():
    g = Gust(1.0, 3.0, np.array([2.0, 0.0, 0.0]), ramp_s=0.5)
    assert g(0.9)[0] == 0 and g(2.0)[0] == 2.0 and g(3.1)[0] == 0
    assert 0 < g(1.25)[0] < 2.0
    wf = WindField(gusts=(g,), n=3)
    assert wf(2.0).shape == (3, 3)


def test_scheduled_wrench_adds_up():
    w = ScheduledWrench(
        (
            WrenchStep(1.0, 5.0, np.array([0, 0, -1.0])),
            WrenchStep(2.0, 3.0, np.array([1.0, 0, 0]), np.array([0, 0, 0.1])),
        )
    )
    f, tau = w(2.5)
    np.testing.assert_allclose(f, [1, 0, -1])
    np.testing.assert_allclose(tau, [0, 0, 0.1])
    assert not w(6.0)[0].any()
    with pytest.raises(ConfigError, match="t_off_s"):
        WrenchStep(2.0, 1.0)


def test_battery_drains_across_trials():
    eta = [Battery(1.0, 0.85, 13, k).efficiency() for k in range(13)]
    assert eta[0] == 1.0 and abs(eta[-1] - 0.85) < 1e-12 and np.all(np.diff(eta) < 0)
    with pytest.raises(ConfigError, match="trial"):
        Battery(1.0, 0.9, 13, 13)


def test_compiled_filter_steps_are_the_printed_update():
    # One propagate and one correct of the compiled filter against the module docstring's equations,
    # written with numpy: R̂ exp(hat((ω − b̂)Δt)); σ = vee(P_a(R̂ᵀR_meas)), R̂ exp(hat(k_P σ Δt)) with one
    # Newton re-orthonormalisation step, b̂ − k_I σ Δt. Three vehicles, one filter.
    from rotorswarm.geometry import reorthonormalize, vee

    rng = np.random.default_rng(11)
    cf = ComplementaryFilter(3, k_p=4.0, k_i=0.7)
    R0 = expm_so3(rng.normal(size=(3, 3)))
    cf.correct(R0, 0.0)
    assert cf.initialised and np.array_equal(cf.attitude, R0)
    cf.gyro_bias[:] = rng.normal(size=(3, 3)) * 0.05
    b0 = cf.gyro_bias.copy()
    gyro, dt = rng.normal(size=(3, 3)), 1 / 120
    cf.propagate(gyro, dt)
    R1 = R0 @ expm_so3((gyro - b0) * dt)
    np.testing.assert_allclose(cf.attitude, R1, atol=1e-15)
    Rm = R1 @ expm_so3(rng.normal(size=(3, 3)) * 0.05)
    cf.correct(Rm, dt)
    sigma = vee(np.swapaxes(R1, 1, 2) @ Rm)
    np.testing.assert_allclose(cf.attitude, reorthonormalize(R1 @ expm_so3(4.0 * dt * sigma)), atol=1e-15)
    np.testing.assert_allclose(cf.gyro_bias, b0 - 0.7 * dt * sigma, atol=1e-15)
