"""The capacity check (vehicle/capacity.py, #13 item 1): an airframe and a scenario whose thrust or yaw
demand the vehicle cannot supply are refused, with the reason, before anything flies."""

from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest

from rotorswarm.errors import ConfigError
from rotorswarm.sim.scenario import load_scenario
from rotorswarm.vehicle.airframe import list_airframes, load_airframe
from rotorswarm.vehicle.allocation import allocation_matrix
from rotorswarm.vehicle.capacity import THRUST_RESERVE, Demand, check_capacity, torque_authority
from rotorswarm.vehicle.dynamics import GRAVITY


def _airframe(name: str):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the as-printed hexarotor's inertia warning
        return load_airframe(name)


def test_yaw_authority_of_a_quadrotor_is_the_hand_worked_value():
    """A symmetric quadrotor at hover: every rotor at u0 = T/(4 c_T); a yaw torque τ moves each by
    ±τ/(4 c_Q), so the authority is 4 c_Q min(ω_max² − u0, u0 − ω_min²)."""
    af = _airframe("quadroxl")
    T = af.mass * GRAVITY
    u0 = T / af.c_T.sum()
    lo, hi = af.motor.omega_min**2, af.motor.omega_max**2
    expected = 4 * af.c_Q[0] * min(hi - u0, u0 - lo)
    assert torque_authority(af, T)[2] == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize("name", list_airframes())
def test_the_authority_is_where_a_rotor_reaches_its_limit(name):
    """Just inside the authority every rotor is within its speed range; just outside one leaves it —
    about each axis, at the hover thrust and at 1.5 × it."""
    af = _airframe(name)
    B = allocation_matrix(af)
    P = np.linalg.pinv(B)
    lo, hi = af.motor.omega_min**2, af.motor.omega_max**2
    for T in (af.mass * GRAVITY, 1.5 * af.mass * GRAVITY):
        tau = torque_authority(af, T)
        assert (tau > 0).all(), tau
        for k in range(3):
            for sign in (1.0, -1.0):
                w = np.zeros(4)
                w[0] = T
                w[k + 1] = sign * 0.999 * tau[k]
                u = P @ w
                assert (u >= lo - 1e-9).all() and (u <= hi + 1e-9).all(), (k, sign)
            outside = []
            for sign in (1.0, -1.0):
                w = np.zeros(4)
                w[0] = T
                w[k + 1] = sign * 1.001 * tau[k]
                u = P @ w
                outside.append((u < lo - 1e-9).any() or (u > hi + 1e-9).any())
            assert any(outside), k  # the binding sign


def test_the_as_printed_hexarotor_has_a_third_of_the_physical_one_s_yaw_authority():
    """The thesis's printed spin signs (erratum 16) cost yaw authority: the check sees the difference."""
    T = _airframe("hexarotor").mass * GRAVITY
    printed = torque_authority(_airframe("hexarotor"), T)[2]
    physical = torque_authority(_airframe("hexarotor_physical"), T)[2]
    assert printed < 0.5 * physical, (printed, physical)


def test_a_thrust_beyond_the_supply_is_refused_with_the_numbers():
    af = _airframe("crazyflie")
    supply = (1 - THRUST_RESERVE) * af.max_thrust()
    ok = Demand(0.99 * supply, 1.0, 0.0, 0.0, af.mass * GRAVITY)
    check_capacity(af, ok)
    with pytest.raises(ConfigError) as e:
        check_capacity(af, Demand(1.01 * supply, 3.25, 0.0, 0.0, af.mass * GRAVITY))
    assert e.value.field == "airframe"
    msg = str(e.value)
    assert "thrust" in msg and "t = 3.25 s" in msg and "× its weight" in msg, msg


def test_a_yaw_torque_beyond_the_authority_is_refused():
    af = _airframe("quadroxl")
    T = af.mass * GRAVITY
    tau = torque_authority(af, T)[2]
    check_capacity(af, Demand(T, 0.0, 0.99 * tau, 2.0, T))
    with pytest.raises(ConfigError, match="yaw torque") as e:
        check_capacity(af, Demand(T, 0.0, 1.01 * tau, 2.0, T))
    assert "t = 2.00 s" in str(e.value)


def test_a_drained_battery_lowers_the_supply():
    af = _airframe("quadroxl")
    supply = (1 - THRUST_RESERVE) * af.max_thrust()
    check_capacity(af, Demand(0.95 * supply, 0.0, 0.0, 0.0, af.mass * GRAVITY, efficiency=1.0))
    with pytest.raises(ConfigError, match="motor efficiency"):
        check_capacity(af, Demand(0.95 * supply, 0.0, 0.0, 0.0, af.mass * GRAVITY, efficiency=0.9))


def test_every_built_in_scenario_passes_on_its_own_airframe():
    from rotorswarm.sim.scenario import list_scenarios

    for name in list_scenarios():
        load_scenario(name).checked()  # raises if its own vehicle could not fly it


def test_a_fast_circle_on_the_30_g_vehicle_is_refused_before_it_flies(tmp_path):
    """Through the CLI: a 1 m circle at 4 m/s asks 16 m/s² of centripetal acceleration, 1.9 × the weight
    in thrust, beyond the Crazyflie's 1.75 (90 % of its 1.95); at 2 m/s (1.1 ×) it flies."""
    text = (
        'name = "fast-circle"\nairframe = "crazyflie"\ncontroller = "geotrack"\nduration_s = 3.0\n'
        "[initial]\nposition_m = [1.0, 0.0, 1.0]\n"
        '[reference]\ntype = "circle"\ncenter_m = [0.0, 0.0, 1.0]\nradius_m = 1.0\nspeed_m_s = {v}\nramp_s = 1.0\n'
    )
    for v, code in ((4.0, 2), (2.0, 0)):
        path = tmp_path / f"circle_{v:g}.toml"
        path.write_text(text.format(v=v))
        out = tmp_path / f"out_{v:g}"
        res = subprocess.run(
            [sys.executable, "-m", "rotorswarm.cli", "fly", str(path), "--out", str(out), "--quiet", "--no-plots"],
            capture_output=True,
            text=True,
            timeout=300,
        )
        said = res.stdout + res.stderr
        assert res.returncode == code, said[-2000:]
        if code:
            assert "airframe" in said and "cannot supply the thrust" in said, said[-2000:]
            assert not (out / "timeseries.parquet").exists()
