"""The world's record of a vehicle lost (swarm/world.py ``World._watch``): a flip and a crash are events,
the vehicle leaves ``flying``, and ``swarm up`` reports the run as a problem (``run_problems``)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from rotorswarm.geometry import euler_to_rotation
from rotorswarm.swarm.config import Geofence, SwarmConfig
from rotorswarm.swarm.launch import run_problems
from rotorswarm.swarm.world import CRASH_SPEED_M_S, VehicleWatch, World
from rotorswarm.vehicle.airframe import load_airframe
from rotorswarm.vehicle.dynamics import IR, Multirotors, PlantParameters, make_state


def _watched(n: int = 3):
    af = load_airframe("hexarotor_physical")
    start = np.array([[0.0, 0.0, 1.0], [2.0, 0.0, 1.0], [4.0, 0.0, 3.0]])[:n]
    plant = Multirotors(PlantParameters.from_airframes(af, n), make_state(n, af.n_rotors, position=start))
    events: list[tuple[str, int, str]] = []
    watch = VehicleWatch(plant)
    w = SimpleNamespace(
        plant=plant,
        watch=watch,
        _event=lambda what, i, why: events.append((what, i, why)),
        cfg=SimpleNamespace(geofence=Geofence()),  # ±5 m, z up to 4 m
        autopilot=SimpleNamespace(fenced=np.zeros(n, bool)),
    )
    return w, plant, events


def test_a_vehicle_upside_down_is_reported_flipped_once():
    w, plant, events = _watched()
    plant.state[1, IR : IR + 9] = np.asarray(euler_to_rotation(np.deg2rad(120.0), 0.0, 0.0)).reshape(9)
    World._watch(w)
    World._watch(w)  # still over: not a second event
    assert [e[:2] for e in events] == [("flipped", 1)] and "120°" in events[0][2]
    assert w.watch.flipped.tolist() == [False, True, False]
    plant.state[1, IR : IR + 9] = np.eye(3).ravel()  # righted
    World._watch(w)
    assert not w.watch.flipped[1]


def test_a_vehicle_falling_with_its_motors_off_is_reported_crashed():
    w, plant, events = _watched()
    off = np.zeros((3, plant.params.n_rotors))
    for _ in range(1200):  # 1.2 s: vehicle 2 falls 3 m (7.7 m/s at the ground), 0 and 1 fall 1 m (4.4 m/s)
        plant.step(off, 1)
        World._watch(w)
    crashed = {e[1]: e[2] for e in events if e[0] == "crashed"}
    assert set(crashed) == {0, 1, 2}, events
    assert all(float(why.split(" at ")[1].split()[0]) > CRASH_SPEED_M_S for why in crashed.values())
    assert w.watch.crashed.all()


def test_a_soft_touchdown_is_not_a_crash():
    w, plant, events = _watched(1)
    plant.state[0, 2] = 0.02  # 2 cm up
    plant.state[0, 5] = -0.3  # sinking at 0.3 m/s, motors off
    for _ in range(200):
        plant.step(np.zeros((1, plant.params.n_rotors)), 1)
        World._watch(w)
    assert plant.touchdowns[0] >= 1 and not events


def test_swarm_up_reports_a_flip_and_a_crash_as_problems():
    from rotorswarm.formation.case import grid_start

    cfg = SwarmConfig(n=3, shape={"type": "circle", "center": [0, 0], "radius": 1.2}, start=grid_start(3, 1.0).tolist())
    world = {
        "events": [
            {"t": 3.5, "event": "flipped", "vehicle": 1, "reason": "tilted 120° (past 90°)"},
            {"t": 4.1, "event": "crashed", "vehicle": 1, "reason": "hit the ground at 5.40 m/s"},
        ],
        "converged_at_s": 2.0,
        "min_separation_m": 1.0,
        "interrupted": False,
    }
    problems = run_problems(cfg, world)
    assert any("vehicle 1 flipped at t = 3.50 s" in p for p in problems), problems
    assert any("vehicle 1 crashed at t = 4.10 s: hit the ground at 5.40 m/s" in p for p in problems), problems


def test_a_vehicle_out_of_the_flight_area_is_landed_and_reported_once():
    """More than FENCE_MARGIN_M beyond the geofence (true position): an event, the autopilot's ``fenced``
    (it then descends whatever its agent sends: tests/test_autopilot.py), and a problem of the run."""
    w, plant, events = _watched()
    plant.state[2, 0:3] = [4.0, 0.0, 5.5]  # 1.5 m above the 4 m ceiling
    World._watch(w)
    World._watch(w)
    assert [e[:2] for e in events] == [("left the flight area", 2)]
    assert w.autopilot.fenced.tolist() == [False, False, True]
    cfg = SwarmConfig(n=3, shape={"type": "circle", "center": [0, 0], "radius": 1.0}, start=[[0, 0, 1]] * 3)
    summary = {"events": [{"t": 3.0, "event": events[0][0], "vehicle": 2, "reason": events[0][2]}], "converged_at_s": 1}
    assert any("left the flight area" in line for line in run_problems(cfg, summary))


def test_a_vehicle_being_handed_back_does_not_tell_its_agent_that_it_flies_its_command():
    """A SENSOR's ``flown`` names the agent's command only while the vehicle flies it alone: during a
    hand-back's blend (and a hold) it is −1, so the agent's observer does not take its command as applied
    (through a stalling link a vehicle handed back again and again flew mostly the hold's thrust, and its
    agent's observer, told otherwise, wound up −15 N and climbed it out of the flight area)."""
    from rotorswarm.control.base import StateEstimate
    from rotorswarm.swarm.autopilot import AutopilotSettings, Flight
    from rotorswarm.swarm.messages import decode, sensor_flown

    n, sent = 3, []

    class Pub:
        def __init__(self, i: int) -> None:
            self.i = i

        def put(self, data: bytes) -> None:
            sent.append((self.i, data))

    settings = AutopilotSettings()
    w = SimpleNamespace(
        cfg=SimpleNamespace(n=n),
        _sent_at={},
        seq=0,
        nonce=5,
        autopilot=SimpleNamespace(
            flight=np.array([Flight.AGENT, Flight.AGENT, Flight.HOLD]),
            handback_from=np.array([-np.inf, 10.0 - 0.5 * settings.handback_s, -np.inf]),
            s=settings,
        ),
        flown_stamp=np.array([9.96, 9.96, 9.5]),
        sensor_pubs=[Pub(i) for i in range(n)],
    )
    zeros = np.zeros((n, 3))
    est = StateEstimate(zeros, zeros, np.tile(np.eye(3), (n, 1, 1)), zeros, zeros)
    World._publish(w, 10.0, est)
    assert {i: sensor_flown(decode(d).body) for i, d in sent} == {0: 9.96, 1: None, 2: None}
