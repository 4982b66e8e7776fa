"""The autopilot under each agent (swarm/autopilot.py): fresh commands pass, late ones give a level hold on
simulation time, silence gives a physical landing on the plant's ground, and a fresh command takes over."""

from __future__ import annotations

import numpy as np
import pytest

from rotorswarm.control.base import StateEstimate
from rotorswarm.errors import ConfigError
from rotorswarm.formation.case import FormationCase, grid_start, onboard_model
from rotorswarm.formation.shapes import Circle
from rotorswarm.swarm.autopilot import Autopilot, AutopilotSettings, Flight
from rotorswarm.vehicle.airframe import load_airframe
from rotorswarm.vehicle.allocation import Allocator
from rotorswarm.vehicle.dynamics import Multirotors, PlantParameters, make_state

RATE = 100.0


def _setup(n: int = 2, **kw):
    case = FormationCase("ap", Circle((0, 0, 1.0), 1.0), grid_start(n, 1.5), realistic=False)
    model, _ = onboard_model(case)
    af = load_airframe(case.airframe)
    plant = Multirotors(
        PlantParameters.from_airframes(af, n),
        make_state(n, af.n_rotors, position=case.start, rotor_speed=af.hover_speed()),
    )
    return plant, Autopilot(model, Allocator(af), n, AutopilotSettings(**kw)), af


def _est(plant: Multirotors) -> StateEstimate:
    return StateEstimate(
        plant.position.copy(), plant.velocity.copy(), plant.attitude.copy(), plant.angular_velocity.copy()
    )


def _tilt_deg(plant: Multirotors) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(plant.attitude[:, 2, 2], -1, 1)))


def test_fresh_commands_pass_and_a_silent_agents_vehicle_holds_then_lands_physically():
    plant, ap, af = _setup()
    stuck = np.full((2, af.n_rotors), af.hover_speed())
    stuck[:, 0] *= 1.08  # an unbalanced command: open loop it would roll the vehicle over
    answered = np.array([0.0, 0.0])
    tilt, z = [], []
    for k in range(int(8 * RATE)):
        t = k / RATE
        if k < 100:
            answered[:] = t  # both agents answer every sample for 1 s…
        else:
            answered[0] = t  # …then agent 1 falls silent
        cmd = stuck if k >= 100 else np.full((2, af.n_rotors), af.hover_speed())
        speeds, _ = ap(t, _est(plant), cmd, answered, plant.on_ground)
        if k >= 100:
            assert np.array_equal(speeds[0], cmd[0])  # agent 0's fresh commands pass unchanged
        assert np.isfinite(speeds).all()
        plant.step(speeds, int(1000 / RATE))
        if k >= 100:
            tilt.append(_tilt_deg(plant)[1])
            z.append(plant.position[1, 2])
    assert ap.flight[1] == Flight.LANDED and plant.on_ground[1]
    assert max(tilt) < 10.0  # held level: never the flip of an open-loop hold
    assert plant.touchdowns[1] >= 1 and plant.impact_speed[1] < 0.5  # a landing, not a fall
    assert np.allclose(plant.rotor_speed[1], 0.0, atol=1.0)  # motors off on the ground
    hold = np.array(z[:40])  # the 0.4 s hold after the silence began
    assert np.abs(hold - 1.5).max() < 0.05


def test_a_fresh_command_takes_a_landed_vehicle_back():
    plant, ap, af = _setup(1)
    ap.flight[:] = Flight.LANDED
    speeds, changes = ap(1.0, _est(plant), np.full((1, af.n_rotors), 500.0), np.array([1.0]), plant.on_ground)
    assert changes == [(0, Flight.LANDED, Flight.AGENT)] and np.allclose(speeds, 500.0)


def test_a_vehicle_never_commanded_holds_where_it_is():
    plant, ap, af = _setup(1)
    for k in range(600):
        speeds, _ = ap(k / RATE, _est(plant), np.zeros((1, af.n_rotors)), np.array([-np.inf]), plant.on_ground)
        plant.step(speeds, 10)
    assert ap.flight[0] == Flight.LANDED  # no agent at all: it lands after land_after_s
    assert plant.impact_speed[0] < 0.5 and plant.on_ground[0]


@pytest.mark.parametrize(
    "kw, field",
    [({"hold_after_s": 0.0}, "autopilot.hold_after_s"), ({"land_after_s": 0.001}, "autopilot.land_after_s")],
)
def test_bad_settings_name_the_field(kw, field):
    with pytest.raises(ConfigError) as e:
        AutopilotSettings(**kw)
    assert e.value.field == field
