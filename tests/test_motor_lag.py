"""The slow-motor warning (control/motor_lag.py): a controller told the measured rotor speeds while its model has no
motor time constant estimates the lag and warns once; it stays quiet when there is no lag or the model has it."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import rotorswarm as rs
from rotorswarm.control.motor_lag import SlowMotorsWarning

P = 0.046 / np.sqrt(2) * np.array([[1, 1, 0], [-1, -1, 0], [1, -1, 0], [-1, 1, 0]])


def _nano(time_constant: float) -> rs.Airframe:
    motor = rs.Motor(omega_min=100.0, omega_max=2500.0, time_constant=time_constant)
    J = np.diag([1.395e-5, 1.436e-5, 2.173e-5])
    return rs.Airframe.from_rotors("nano", 0.03, J, P, spins=[1, 1, -1, -1], c_T=2.3e-8, c_Q=7.8e-11, motor=motor)


def _feed(ctrl: rs.Controller, alloc: rs.Allocator, true_tau: float, steps: int = 300, dt: float = 0.01) -> None:
    """Rotor-speed commands that wander about hover; the speeds follow them through a first-order lag of
    ``true_tau`` (exact for commands held over each step); the controller is told both wrenches each step."""
    rng = np.random.default_rng(0)
    hover = np.sqrt(0.03 * 9.81 / (4 * 2.3e-8))
    omega = np.full((1, 4), hover)
    for k in range(steps):
        cmd = hover + 150.0 * np.sin(0.3 * k + rng.uniform(0, 6, (1, 4)))
        ctrl.applied(k * dt, alloc.speeds_to_wrench(cmd), measured=alloc.speeds_to_wrench(omega))
        decay = np.exp(-dt / true_tau) if true_tau > 0 else 0.0
        omega = cmd + (omega - cmd) * decay


@pytest.mark.parametrize("true_tau", [0.03, 0.075])
def test_an_unmodelled_lag_is_estimated_and_warned_of_once(true_tau):
    af = _nano(0.0)  # the data sheet not given
    ctrl, alloc = rs.make_controller("geotrack", rs.VehicleModel.of(af)), rs.Allocator(af)
    with pytest.warns(SlowMotorsWarning, match="motor_time_constant") as got:
        _feed(ctrl, alloc, true_tau)
    assert len(got) == 1
    est = ctrl._lag_check.time_constant
    assert est == pytest.approx(true_tau, rel=0.05), est  # measured: within 0.5 % (the thrust is ∝ ω²)


def test_no_warning_without_a_lag_or_with_the_lag_modelled():
    with warnings.catch_warnings():
        warnings.simplefilter("error", SlowMotorsWarning)
        af = _nano(0.0)
        ctrl, alloc = rs.make_controller("geotrack", rs.VehicleModel.of(af)), rs.Allocator(af)
        _feed(ctrl, alloc, 0.0)  # the speeds are the commands
        assert ctrl._lag_check.time_constant == pytest.approx(0.0, abs=1e-3)
        af = _nano(0.075)  # given: nothing to check
        ctrl, alloc = rs.make_controller("robor+", rs.VehicleModel.of(af)), rs.Allocator(af)
        _feed(ctrl, alloc, 0.075)
        assert getattr(ctrl, "_lag_check", None) is None


def test_a_steady_hover_is_not_judged():
    """Commands equal to the speeds all along say nothing about a lag: no estimate, no warning."""
    af = _nano(0.0)
    ctrl, alloc = rs.make_controller("geotrack", rs.VehicleModel.of(af)), rs.Allocator(af)
    hover = alloc.speeds_to_wrench(np.full((1, 4), 1790.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error", SlowMotorsWarning)
        for k in range(300):
            ctrl.applied(k * 0.01, hover, measured=hover)
    assert ctrl._lag_check.time_constant is None
