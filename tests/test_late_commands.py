"""Commands that reach their vehicles late (issue #32's loaded machine: 40–60 ms from sample to command flown at
50 Hz, against the one period the laws are tuned for). The onboard node learns from each sample which of its
commands the vehicle flew; its observer integrates that one (WrenchObserver.flown) and, in rotor-speed mode, its
stack computes each command for the state the commands still in flight will bring (control/prediction.py).

The flights here are the swarm's own pieces without the network: the world's plant, sensing and wind from a
swarm configuration, and one OnboardNode per vehicle whose commands are flown D periods later than on time, as
the world flies them (the newest arrived, held a period; each sample carrying the stamp of the one flown)."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from rotorswarm.control.base import StateEstimate, VehicleModel
from rotorswarm.control.observer import WrenchObserver
from rotorswarm.formation.case import grid_start
from rotorswarm.geometry import tilt_angle
from rotorswarm.sim.formation import formation_parts
from rotorswarm.sim.runner import Simulation
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.launch import number_along_shape
from rotorswarm.swarm.messages import sensor_body
from rotorswarm.swarm.node import OnboardNode, case_of
from rotorswarm.trajectory import Hover


def _fly_late(periods_late: int, seconds: float = 10.0, predict: bool = True, n: int = 4) -> dict[str, float]:
    """Hold a ring of ``n`` (each node holds altitude: no neighbour states are given) with every command flown
    ``periods_late`` periods later than on time; the largest altitude error and tilt after the first 3 s."""
    spec = {"type": "circle", "center": [0, 0], "radius": 1.2}
    start = number_along_shape(spec, grid_start(n, 1.0))
    cfg = SwarmConfig(n=n, shape=spec, altitude=1.0, start=start.tolist(), control_hz=50.0)
    plant, ctrl, alloc, est, dist = formation_parts(case_of(cfg))
    nodes = [OnboardNode(cfg, i) for i in range(n)]
    for node in nodes:
        node.warm_up()
        node.predicts = predict
    queue: deque = deque()
    flying = {"speeds": plant.rotor_speed.copy(), "stamp": -1.0}
    z, tilt = [], []

    def agents(t: float, e: StateEstimate, _ref) -> np.ndarray:
        acc = e.acceleration if e.acceleration is not None else np.zeros((n, 3))
        answers = []
        for i, node in enumerate(nodes):
            body = sensor_body(
                e.position[i], e.velocity[i], e.attitude[i], e.angular_velocity[i], acc[i], flying["stamp"]
            )
            answers.append(node.step(t, body, {})[0])
        queue.append((t, np.array(answers)))
        if len(queue) > periods_late:
            flying["stamp"], flying["speeds"] = queue.popleft()
        if t > 3.0:
            z.append(plant.position[:, 2].copy())
            tilt.append(np.degrees(tilt_angle(plant.attitude)))
        return flying["speeds"]

    Simulation(plant, ctrl, alloc, Hover(np.zeros(3)), est, dist, command_source=agents).run(seconds)
    return {"altitude_error": float(np.abs(np.array(z) - 1.0).max()), "tilt": float(np.max(tilt))}


@pytest.mark.parametrize("late", [1, 2, 4])
def test_a_swarm_node_holds_its_vehicle_with_commands_flown_late(late):
    """1, 2 and 4 periods late (40, 60 and 100 ms from sample to command flown): altitude within 10 cm, tilt
    under 10° (measured: 1.9, 3.3 and 7.5 cm)."""
    got = _fly_late(late)
    assert got["altitude_error"] < 0.10 and got["tilt"] < 10.0, got


def test_without_the_prediction_two_periods_late_is_lost():
    """The cause, shown: the same flight without the prediction. The attitude loop closed over 60 ms chatters
    between the rotors' bounds, the thrust cannot come down, and the vehicles climb away (measured: 160 m in 20 s;
    before the onboard model had its motors' time constant, one period late already climbed to 3.3 m)."""
    got = _fly_late(2, seconds=8.0, predict=False)
    assert got["altitude_error"] > 1.0, got


def test_the_observer_integrates_the_wrench_that_was_flown():
    """A level vehicle pushed by a constant force, its thrust command varying, each command flown two periods
    late: told which command flew (``flown``), the momentum residual recovers the push to rounding; integrating
    the commands as sent instead, it is wrong by a good fraction of the command's swing."""
    model = VehicleModel(1.5, np.diag([0.03, 0.03, 0.06]))
    dt, push, late = 0.02, np.array([0.4, -0.3, -2.0]), 2
    errors = {}
    for told in (True, False):
        obs = WrenchObserver(model, 1, 1.0 / dt, k_force=20.0, k_torque=20.0, motor_model=False)
        v = np.zeros(3)
        sent: list[np.ndarray] = []
        for k in range(200):
            t = k * dt
            est = StateEstimate(np.zeros((1, 3)), v[None].copy(), np.eye(3)[None], np.zeros((1, 3)))
            if told and len(sent) > late:
                obs.flown(sent[-1 - late])  # what acted over the interval that just ended
            obs.update(t, est)
            cmd = np.array([[model.mass * model.gravity + 3.0 * np.sin(2 * np.pi * 2.0 * t), 0.0, 0.0, 0.0]])
            sent.append(cmd)
            obs.applied(t, est, cmd)
            acting = sent[-1 - late] if len(sent) > late else sent[0]  # flown over [t, t + dt]
            v = v + dt * (np.array([0.0, 0.0, acting[0, 0]]) / model.mass - [0, 0, model.gravity] + push / model.mass)
        errors[told] = float(np.abs(obs.force[0] - push).max())
    assert errors[True] < 1e-9, errors
    assert errors[False] > 0.3, errors
