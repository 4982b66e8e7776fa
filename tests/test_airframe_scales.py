"""Airframes across scales (issue #13): a 30 g nano quadrotor with 75 ms motors to a 3 kg quadrotor, all
flown by the same default controllers, whose gains follow one rule from mass, inertia and the motors' lag;
the wrench observer learns the wrench the motors produce, not the one commanded."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import rotorswarm as rs
from rotorswarm.control.base import (
    ACTUATOR_PHASE_BUDGET,
    DESIGN_ATTITUDE_BANDWIDTH,
    StateEstimate,
    VehicleModel,
    actuator_time_scale,
)
from rotorswarm.control.observer import WrenchObserver
from rotorswarm.control.registry import make_controller
from rotorswarm.errors import ConfigError
from rotorswarm.vehicle.airframe import list_airframes, load_airframe

SCALES = ("crazyflie", "quad500g", "quad3kg", "hexarotor_physical", "quadroxl")


def test_every_built_in_airframe_but_the_printed_hexarotor_is_a_physical_rigid_body():
    for name in list_airframes():
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            af = load_airframe(name)
        assert bool(caught) == (name == "hexarotor"), (name, [str(w.message) for w in caught])
        assert af.max_thrust() > 1.5 * af.mass * 9.81, name  # room to manoeuvre above hover
    masses = [load_airframe(n).mass for n in SCALES]
    assert min(masses) == pytest.approx(0.03) and max(masses) == pytest.approx(3.0)
    spins = [r.spin for r in load_airframe("hexarotor_physical").rotors]
    assert spins == [1, -1, 1, -1, 1, -1]  # alternating around the frame, unlike the printed (2.9)


def test_the_gain_rule_slows_only_vehicles_whose_motors_lag():
    for name in ("quadroxl", "quadroxl_camera", "quadrol", "hexarotor", "hexarotor_physical", "quad500g"):
        assert actuator_time_scale(VehicleModel.of(load_airframe(name))) == 1.0, name
    cf = VehicleModel.of(load_airframe("crazyflie"))
    s = actuator_time_scale(cf)
    assert s == pytest.approx(ACTUATOR_PHASE_BUDGET / (0.075 * DESIGN_ATTITUDE_BANDWIDTH)) and 0.5 < s < 0.7
    geo = make_controller("geotrack", cf, 1, {}, 100.0)
    # The whole cascade slowed by s: stiffnesses by s², rates by s (damping ratios kept).
    assert geo._KR / np.diag(cf.inertia) == pytest.approx(120.0 * s**2)
    assert geo._KW / np.diag(cf.inertia) == pytest.approx(18.0 * s)
    assert geo._Kx / cf.mass == pytest.approx(8.0 * s**2) and geo._Kv / cf.mass == pytest.approx(5.0 * s)
    robor = make_controller("robor", cf, 1, {}, 100.0)
    assert robor._kw == pytest.approx(np.array([14.0, 14.0, 8.0]) * s) and robor._krot == pytest.approx(12.0 * s)
    given = make_controller("robor", cf, 1, {"k_rot": 12.0, "k_omega": [14.0, 14.0, 8.0]}, 100.0)
    assert given._krot == 12.0 and given._kw == pytest.approx([14.0, 14.0, 8.0])  # explicit gains as given
    with pytest.raises(ConfigError, match=r"geotrack\.acceleration_feedforward"):
        make_controller("geotrack", cf, 1, {"acceleration_feedforward": "filtered"}, 100.0)


def _lagged_climb(tau: float, rate_hz: float = 100.0, seconds: float = 0.6):
    """A vehicle hovering at rest whose thrust command steps by +1 N at the second sample (t = Δt), its motors
    answering with lag ``tau``; no external force. Yields (t, estimate, commanded wrench) at the control
    rate, from the exact response."""
    m, g, dt = 0.5, 9.81, 1.0 / rate_hz
    for k in range(int(seconds * rate_hz) + 1):
        t = k * dt
        s = max(t - dt, 0.0)  # time since the step
        # Produced thrust mg + (1 − e^(−s/τ)) N: velocity = ∫ (produced − mg)/m.
        v = (s - tau * (1.0 - np.exp(-s / tau))) / m
        est = StateEstimate(np.zeros((1, 3)), np.array([[0.0, 0.0, v]]), np.eye(3)[None], np.zeros((1, 3)))
        yield t, est, np.array([[m * g + (1.0 if k >= 1 else 0.0), 0.0, 0.0, 0.0]])


def test_the_observer_learns_the_wrench_the_lagging_motors_produce():
    """A thrust step through 75 ms motors with no external force: an observer that takes the command as the
    wrench sees the lag as a force (about −0.5 N of the 1 N step, through its 20/s filter); with the nominal
    motor model it sees ~nothing."""
    peak = {}
    for tau_model in (0.0, 0.075):
        model = VehicleModel(0.5, np.eye(3) * 1e-3, motor_time_constant=tau_model)
        obs = WrenchObserver(model, 1, 100.0, k_force=20.0, k_torque=20.0)
        worst = 0.0
        for t, est, wrench in _lagged_climb(0.075):
            f, _ = obs.update(t, est)
            worst = max(worst, float(np.abs(f).max()))
            obs.applied(t, est, wrench)
        peak[tau_model] = worst
    assert peak[0.0] > 0.3, peak  # the lag taken for an external force (the filtered −1 N of the step)
    assert peak[0.075] < 0.02 * peak[0.0], peak


@pytest.mark.parametrize("name", SCALES)
def test_one_set_of_default_gains_flies_every_scale(name):
    """A 1 m circle at 1 m/s with realistic sensing: every controller within 10 cm RMS, RobOR+ the best."""
    af = load_airframe(name)
    rmse = {}
    for ctrl in ("geotrack", "robor", "robor+"):
        ref = rs.Circle(center=np.array([0.0, 0.0, 1.0]), radius=1.0, speed=1.0, ramp_s=1.0)
        spec = rs.FlightSpec(
            airframe=af,
            controller=ctrl,
            reference=ref,
            start=np.array([[1.0, 0.0, 1.0]]),
            sensing=rs.SensingSpec(realistic=True),
            seed=1,
        )
        res = rs.assemble(spec).run(8.0)
        e = np.linalg.norm(res.log["position"] - res.log["ref_position"], axis=2)[:, 0]
        rmse[ctrl] = float(np.sqrt(np.mean(e[res.log["t"] > 3.0] ** 2)))
    assert max(rmse.values()) < 0.10, rmse
    assert rmse["robor+"] <= min(rmse["geotrack"], rmse["robor"]), rmse


def test_rotor_telemetry_corrects_a_wrong_motor_time_constant():
    """The same 1 N thrust step through 75 ms motors, but the model believes 40 ms: predicting the motors
    alone, the observer sees the model's error as a force; with the rotor speeds measured at each step
    (the wrench of the true lagged thrust, ``applied(..., measured=)``) only one interval is predicted, and
    the phantom force falls several-fold. Without a motor model the measurement is ignored."""
    tau_true, m, g, dt = 0.075, 0.5, 9.81, 0.01
    peak = {}
    for telemetry in (False, True):
        model = VehicleModel(m, np.eye(3) * 1e-3, motor_time_constant=0.040)
        obs = WrenchObserver(model, 1, 100.0, k_force=20.0, k_torque=20.0)
        worst = 0.0
        for t, est, wrench in _lagged_climb(tau_true):
            f, _ = obs.update(t, est)
            worst = max(worst, float(np.abs(f).max()))
            s = max(t - dt, 0.0)
            produced = np.array([[m * g + (1.0 - np.exp(-s / tau_true)) * (t >= dt), 0.0, 0.0, 0.0]])
            obs.applied(t, est, wrench, produced if telemetry else None)
        peak[telemetry] = worst
    assert peak[False] > 0.05, peak  # a 35 ms error in τ, seen as a force
    assert peak[True] < 0.3 * peak[False], peak


def test_a_scenario_with_rotor_telemetry_gives_the_plants_rotor_speeds_to_the_observer():
    # End to end: the Crazyflie (75 ms motors) flies a circle with RobOR+ with and without
    # `sensing.rotor_telemetry`. With telemetry the controller is told the wrench of the plant's rotor speeds
    # at every step, and the observer's motor state after the last step is exactly that wrench; without, it
    # is the model's prediction, which differs (the plant lags each rotor's speed, not its thrust: ω² follows
    # a first-order lag only to first order).
    from rotorswarm.control.robor import RobORPlus

    af = load_airframe("crazyflie")
    seen = []
    for telemetry in (False, True):
        ref = rs.Circle(center=np.array([0.0, 0.0, 1.0]), radius=0.5, speed=0.5, ramp_s=1.0)
        spec = rs.FlightSpec(
            airframe=af,
            controller="robor+",
            reference=ref,
            start=np.array([[0.5, 0.0, 1.0]]),
            sensing=rs.SensingSpec(realistic=True, rotor_telemetry=telemetry),
            seed=2,
        )
        sim = rs.assemble(spec)
        assert sim.rotor_telemetry is telemetry
        res = sim.run(3.0)
        ctrl = sim.controller
        assert isinstance(ctrl, RobORPlus)
        produced = ctrl.observer.produced
        truth = sim.allocator.speeds_to_wrench(sim.plant.rotor_speed)
        seen.append(float(np.abs(produced - truth).max()))
        assert res.info["nonfinite_commands"] == 0
    assert seen[1] < 1e-9 < 1e-6 < seen[0], seen
