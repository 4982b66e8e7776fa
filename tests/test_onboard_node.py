"""The UAV's onboard software without a network: the node's control step, ring management, the failsafe
machine and the command-sequence rule (thesis 5.4, erratum 14)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest

from rotorswarm.formation.case import grid_start
from rotorswarm.swarm.agent import Agent
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.failsafe import LANDING_TIME_S, Action, Failsafe
from rotorswarm.swarm.launch import number_along_shape
from rotorswarm.swarm.messages import Kind, Message, Mode, sensor_body, state_body
from rotorswarm.swarm.node import OLD_COMMAND, STALE_COMMAND, UNSTAMPED_COMMAND, OnboardNode
from rotorswarm.swarm.operator import OperatorCommand, parse_command, shape_command
from rotorswarm.swarm.ring import RingRecord, live_states, ring_neighbours, state_mode, wanted

CIRCLE = {"type": "circle", "center": [0, 0], "radius": 1.2}


def _cfg(n: int = 6) -> SwarmConfig:
    start = number_along_shape(CIRCLE, grid_start(n, 1.0))
    return SwarmConfig(n=n, shape=CIRCLE, altitude=1.0, start=start.tolist())


def _state(j: int, t: float, position, mode: float = Mode.FLYING) -> Message:
    body = state_body(position, np.zeros(3), Mode.FLYING)
    body[6] = float(mode)
    return Message(Kind.STATE, j, 1, t, 0.0, 1, body)


def _sensor(position) -> np.ndarray:
    return sensor_body(position, np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3))


@pytest.fixture(scope="module")
def cfg() -> SwarmConfig:
    return _cfg()


@pytest.fixture
def node(cfg) -> OnboardNode:
    return OnboardNode(cfg, 1)


def _neighbours(cfg: SwarmConfig, t: float, ids) -> dict[int, Message]:
    return {j: _state(j, t, cfg.start[j]) for j in ids}


def test_the_node_flies_with_both_ring_sides_and_holds_without_one(cfg, node):
    assert node.law_tick
    speeds, mode = node.step(0.0, _sensor(cfg.start[1]), _neighbours(cfg, 0.0, [0, 2, 3, 5]))
    assert mode == Mode.FLYING and speeds.shape == (node.n_rotors,) and np.isfinite(speeds).all()
    assert node.ring_now == (0, 2) and node.wanted == {0, 2, 3, 4, 5}  # nearest along the curve, all heard
    assert not node.law_tick  # the law runs at 50 Hz, the step at 100 Hz
    speeds, mode = node.step(0.01, _sensor(cfg.start[1]), {})
    assert mode == Mode.FLYING and np.isfinite(speeds).all()
    assert node.law_tick
    speeds, mode = node.step(0.02, _sensor(cfg.start[1]), _neighbours(cfg, 0.02, [0]))  # 2 and 3 silent
    assert mode == Mode.HOLDING and np.isfinite(speeds).all()
    assert node.reason == "no live neighbour on one side of the ring" and node.ring_now is None
    assert node.wanted == {0, 2, 3, 4, 5}  # listening to everyone for a replacement


def test_a_stale_neighbour_is_not_live(cfg, node):
    old = _neighbours(cfg, 0.0, [0, 2])
    _, mode = node.step(cfg.neighbour_timeout + 0.05, _sensor(cfg.start[1]), old)
    assert mode == Mode.HOLDING


def test_an_operator_land_command_lands_and_a_shape_command_is_flown(cfg, node):
    assert node.offer(OperatorCommand(5, "shape", shape=cfg.target(), altitude=1.0)) is None
    _, mode = node.step(0.0, _sensor(cfg.start[1]), _neighbours(cfg, 0.0, [0, 2]))
    assert mode == Mode.FLYING
    node.step(0.01, _sensor(cfg.start[1]), {})
    assert node.offer(OperatorCommand(6, "land")) is None
    assert not node.law_tick  # the land step runs no law: no state is published for it
    speeds, mode = node.step(0.02, _sensor(cfg.start[1]), {})
    assert speeds is None and mode == Mode.LANDING and node.reason == "the operator asked to land"


def test_a_stale_command_sequence_is_counted_with_the_reason(node):
    assert node.offer(OperatorCommand(7, "land")) is None
    assert node.offer(OperatorCommand(7, "land")) == "command seq 7 is not above the last accepted 7"
    assert node.offer(OperatorCommand(3, "land")) == "command seq 3 is not above the last accepted 7"
    assert node.commands.rejected == {STALE_COMMAND: 2} and node.commands.last_seq == 7


def test_the_agent_reports_a_refused_stale_command(cfg):
    import zenoh

    events = []
    agent = Agent.__new__(Agent)  # its command handler only, without a network
    agent.cfg, agent.node = cfg, OnboardNode(cfg, 0)
    agent.status = SimpleNamespace(event=lambda event, reason, **kw: events.append((event, reason)))
    agent._refusal_window = [0.0, 0]

    def send(cmd: dict) -> None:
        agent._on_command(SimpleNamespace(payload=zenoh.ZBytes(json.dumps(cmd).encode())))

    now = time.time()
    send(shape_command(10, CIRCLE, 1.0, stamp=now))
    send(shape_command(9, CIRCLE, 1.0, stamp=now))
    send(shape_command(11, CIRCLE, 1.0))  # no time stamp
    send(shape_command(12, CIRCLE, 1.0, stamp=now - 60.0))  # recorded a minute ago, replayed
    assert events == [
        ("accepted", "command 10 (shape)"),
        ("refused", "command seq 9 is not above the last accepted 10"),
        ("refused", "command seq 11 carries no time stamp"),
        ("refused", "command seq 12 was sent 60.0 s ago (at most 10 s)"),
    ]
    assert agent.node.commands.rejected == {STALE_COMMAND: 1, UNSTAMPED_COMMAND: 1, OLD_COMMAND: 1}


def test_ring_healing_skips_a_dead_agent_within_reach():
    assert ring_neighbours(1, 6, 2, {0, 3, 4, 5}) == (0, 3)
    assert ring_neighbours(1, 6, 2, {0, 4, 5}) is None
    assert wanted(1, 6, 2, {0, 2}) == {0, 2}
    assert wanted(1, 6, 2, {0, 3}) == {0, 2, 3}
    record = RingRecord()
    assert record.update(1.0, (0, 2), {}) == []  # the first ring is no change
    lost = record.update(2.0, (0, 3), {2: 1.8})
    assert lost[0] == {"t": 2.0, "lost": 2, "last_heard": 1.8, "detected_after_s": pytest.approx(0.2), "ring": (0, 3)}
    assert lost[1] == {"t": 2.0, "joined": 3, "ring": (0, 3)}
    assert record.update(2.5, None, {}) == [] and record.current == (0, 3)  # holding keeps the ring
    assert len(record.changes) == 2


@pytest.mark.parametrize("value", [7.0, -1.0, 1.5, 1e300])
def test_an_unknown_mode_value_makes_a_neighbour_not_live(value):
    msg = _state(2, 1.0, [0, 0, 1], mode=value)
    assert state_mode(msg) is None
    good = _state(0, 1.0, [0, 0, 1])
    assert list(live_states({2: msg, 0: good}, 1.0, 0.3)) == [0]


def test_live_agents_fly_and_are_fresh():
    states = {j: _state(j, 1.0, [0, 0, 1], mode=m) for j, m in enumerate(Mode)}
    states[5] = _state(5, 0.5, [0, 0, 1])
    assert list(live_states(states, 1.0, 0.3, order=[2, 5, 1, 0])) == [2, 1]


def test_failsafe_holds_then_lands_without_sensor_data():
    events = []
    fs = Failsafe(sensor_timeout=0.2, hold_time=1.0, on_event=lambda e, r: events.append(e))
    assert fs.update(0.0, sample=False) == Action.ANNOUNCE and fs.mode == Mode.STARTING
    assert fs.update(1.0, sample=True) == Action.STEP and fs.mode == Mode.FLYING
    assert fs.wait_timeout(1.05, 0.01) == pytest.approx(0.15)
    assert fs.update(1.1, sample=False) == Action.WAIT and fs.mode == Mode.FLYING
    assert fs.update(1.21, sample=False) == Action.HOVER and fs.mode == Mode.HOLDING
    assert fs.reason == "no sensor data for 0.20 s"
    assert fs.update(2.2, sample=False) == Action.HOVER
    assert fs.update(2.22, sample=False) == Action.DESCEND and fs.mode == Mode.LANDING
    assert fs.reason == "no sensor data for 1.20 s"
    assert fs.update(2.22 + LANDING_TIME_S + 0.01, sample=False) == Action.STOP and fs.mode == Mode.LANDED
    assert events == ["holding", "landing", "landed"]
    assert Action.HOVER.thrust == 1.0 and Action.STOP.thrust == 0.0 and Action.STEP.thrust is None


@pytest.mark.parametrize("back_at", [2.5, 2.22 + LANDING_TIME_S + 3.0])
def test_an_agent_that_lost_its_link_rejoins_when_it_returns(back_at):
    """Sensor data back while landing for their loss, or landed within rejoin_s: the agent flies on (no
    restart); past rejoin_s on the ground the process ends."""
    events = []
    fs = Failsafe(sensor_timeout=0.2, hold_time=1.0, rejoin_s=5.0, on_event=lambda e, r: events.append(e))
    fs.update(1.0, sample=True)
    t = 1.0
    while t < back_at - 1e-9:
        t = round(t + 0.01, 2)
        action = fs.update(t, sample=False)
        assert action in (Action.WAIT, Action.HOVER, Action.DESCEND, Action.GROUNDED), action
    assert fs.update(back_at + 0.01, sample=True) == Action.STEP and fs.mode == Mode.FLYING
    assert events[-1] == "rejoined" and "landing" in events
    assert fs.update(back_at + 0.1, sample=False) == Action.WAIT  # flying again, timers reset
    late = Failsafe(sensor_timeout=0.2, hold_time=1.0, rejoin_s=5.0)
    late.update(1.0, sample=True)
    for k in range(1, 1000):
        action = late.update(1.0 + 0.01 * k, sample=False)
    assert action == Action.STOP  # 10 s without the link: 3.2 s to land, then 5 s of waiting, over


def test_an_operator_land_is_final_even_when_data_return():
    fs = Failsafe(sensor_timeout=0.2, hold_time=1.0, rejoin_s=5.0)
    fs.update(0.0, sample=True)
    assert fs.follow(0.1, Mode.LANDING, "the operator asked to land")
    assert fs.update(0.5, sample=True) == Action.DESCEND
    assert fs.update(0.2 + LANDING_TIME_S, sample=True) == Action.STOP and fs.mode == Mode.LANDED


def test_failsafe_resumes_when_sensor_data_return_and_follows_the_node():
    fs = Failsafe(sensor_timeout=0.2, hold_time=1.0)
    fs.update(0.0, sample=True)
    assert fs.update(0.5, sample=False) == Action.HOVER and fs.mode == Mode.HOLDING
    assert fs.update(0.6, sample=True) == Action.STEP and fs.mode == Mode.FLYING
    assert fs.follow(0.6, Mode.HOLDING, "no live neighbour on one side of the ring")
    assert fs.update(0.61, sample=False) == Action.WAIT  # a ring hold is not a sensor hold
    assert fs.follow(0.62, Mode.LANDING, "the operator asked to land") and fs.mode == Mode.LANDING
    assert fs.update(0.63, sample=True) == Action.DESCEND


def test_the_onboard_software_imports_nothing_from_the_simulation():
    code = "import sys, rotorswarm.swarm.agent; print([m for m in sys.modules if m.startswith('rotorswarm.sim')])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_a_node_takes_its_neighbours_along_the_curve_whatever_their_ids():
    """The order repair on board: agent 1 between agents 4 and 0 along the circle takes them as its ring
    neighbours (not 0 and 2, its ring of ids), keeps them while they stay nearest, and switches when
    another agent comes between."""
    cfg = _cfg()
    node = OnboardNode(cfg, 1)
    ang = np.deg2rad([0.0, 60.0, 200.0, 250.0, 40.0, 300.0])  # agents 0 … 5
    pos = np.column_stack([1.2 * np.cos(ang), 1.2 * np.sin(ang), np.ones(6)])
    states = {j: _state(j, 0.0, pos[j]) for j in (0, 2, 3, 4, 5)}
    node.step(0.0, _sensor(pos[1]), states)
    assert node.ring_now == (4, 2)  # 40° behind, 200° ahead
    pos[3] = [1.2 * np.cos(np.deg2rad(100)), 1.2 * np.sin(np.deg2rad(100)), 1.0]  # 3 moves in between
    states[3] = _state(3, 0.02, pos[3])
    node.step(0.01, _sensor(pos[1]), states)
    node.step(0.02, _sensor(pos[1]), states)
    assert node.ring_now == (4, 3)
    assert [c.get("joined") for c in node.ring.changes if "joined" in c] == [3]
    # Listening: everyone while things change, then the two nearest on each side along the curve.
    assert node.wanted == {0, 2, 3, 4, 5}
    for k in range(3, 260):
        node.step(0.01 * k, _sensor(pos[1]), {j: _state(j, 0.01 * k, pos[j]) for j in (0, 2, 3, 4, 5)})
    assert node.ring_now == (4, 3) and node.wanted == {4, 0, 3, 2}  # 40° and 0° behind, 100° and 200° ahead
    # A switch to a sphere (3D: every agent is a neighbour of the spacing law): it hears all of them again,
    # and keeps hearing them (a narrowed listen had two agents that never heard each other meet at one spot).
    sphere = parse_command(shape_command(9, {"type": "sphere", "center": [0, 0, 2.0], "radius": 1.2}), cfg)
    assert node.offer(sphere) is None
    for k in range(260, 300):
        node.step(0.01 * k, _sensor(pos[1]), {j: _state(j, 0.01 * k, pos[j]) for j in (0, 2, 3, 4, 5)})
    assert node.wanted == {0, 2, 3, 4, 5} and len(node.stack.nearby) == 5


def test_a_large_swarm_keeps_the_ring_of_ids():
    n = 40
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    start = np.column_stack([2.5 * np.cos(ang), 2.5 * np.sin(ang), np.ones(n)])
    cfg = SwarmConfig(
        n=n, shape={"type": "circle", "center": [0, 0], "radius": 2.5}, altitude=1.0, start=start.tolist()
    )
    node = OnboardNode(cfg, 1)
    assert not node.repairs and sorted(node.links) == [0, 2, 3, 39]


def test_the_node_measures_its_loop_delay_on_the_world_s_clock(cfg):
    """A SENSOR says which command its vehicle flies (the stamp of the sample it answered): the node's
    loop delay is the sample's stamp minus that one; none is counted while the autopilot flies (−1)."""
    node = OnboardNode(cfg, 0)
    period = 0.02
    for k, flown in enumerate([-1.0, -1.0, 0.0, 0.0, 0.04, 0.06]):
        body = sensor_body(cfg.start[0], np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), flown)
        node.step(k * period, body, {})
    assert node.loop_delays == pytest.approx([0.04, 0.06, 0.04, 0.04])


@pytest.mark.parametrize(
    ("mode", "lag", "schedules_for"),
    [("attitude", 0.02, None), ("attitude", 0.1, 0.1), ("rotor_speeds", 0.1, None), ("rotor_speeds", 0.2, 0.1)],
)
def test_the_node_slows_its_observer_for_the_loop_delay_it_measures(cfg, mode, lag, schedules_for):
    """A long loop delay (sample → command flown, on the world's clock) would take the position loop's phase
    margin below 60° with the nominal observer gain (control/delay_margin.py): the node schedules the gain
    down to the one that keeps it, bumplessly; a short one leaves it nominal. In rotor-speed mode the part of
    the delay the prediction flies through (up to MAX_PREDICTION_S = 0.1 s) is not counted: 0.1 s leaves the
    gain nominal, 0.2 s schedules it for the 0.1 s left."""
    from rotorswarm.control.delay_margin import observer_gain_for_delay, phase_margin
    from rotorswarm.swarm.node import DELAY_MARGIN_DEG, GAIN_EVERY

    cfg = SwarmConfig(**{**{k: getattr(cfg, k) for k in ("n", "shape", "altitude", "start")}, "command_mode": mode})
    node = OnboardNode(cfg, 0)
    period = 1.0 / cfg.control_hz
    nominal = node.observer_gain
    for k in range(GAIN_EVERY + 25):
        t = k * period
        body = sensor_body(cfg.start[0], np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), t - lag)
        node.step(t, body, {})
    assert node.loop_delays[-1] == pytest.approx(lag)
    k_v = node.stack.velocity_gain
    if schedules_for is not None:
        assert node.observer_gain < nominal
        assert node.observer_gain == pytest.approx(observer_gain_for_delay(nominal, k_v, schedules_for))
        assert phase_margin(node.observer_gain, k_v, schedules_for) == pytest.approx(DELAY_MARGIN_DEG, abs=1e-6)
        assert node.stack.obs._kf == pytest.approx(node.observer_gain)
    else:
        left = lag if mode == "attitude" else period  # the prediction flies through all but one period
        assert node.uncompensated[-1] == pytest.approx(left)
        assert node.observer_gain == nominal and phase_margin(nominal, k_v, left) > DELAY_MARGIN_DEG


def test_after_its_autopilot_flew_the_vehicle_the_node_s_observer_reports_no_disturbance(cfg):
    """A sample whose vehicle its autopilot flies (``flown`` = −1: a hold, a descent) rebases the observer:
    the vehicle found 0.4 m lower and sinking at 0.5 m/s after a 1 s stop is not a 3.6 N "disturbance"
    (docs/reliability.md, "Still wrong"), and the thrust asked for stays near the hover's."""
    from rotorswarm.swarm.messages import split_setpoint

    attitude = SwarmConfig(
        **{**{k: getattr(cfg, k) for k in ("n", "shape", "altitude", "start")}, "command_mode": "attitude"}
    )
    out = {}
    for flown_after in (-1.0, None):
        node = OnboardNode(attitude, 0)
        p = np.array(attitude.start[0], float)
        p[2] = 1.0
        for k in range(100):
            t = 0.02 * k
            node.step(t, sensor_body(p, np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), t - 0.02), {})
        hover = node.stack.obs.force.copy()
        t = 0.02 * 100 + 1.0
        low = p - np.array([0.0, 0.0, 0.4])
        flown = t - 0.02 if flown_after is None else flown_after
        body, _ = node.step(
            t, sensor_body(low, np.array([0.0, 0.0, -0.5]), np.eye(3), np.zeros(3), np.zeros(3), flown), {}
        )
        out[flown_after] = (np.linalg.norm(node.stack.obs.force - hover), split_setpoint(body)[0])
    weight = node.model.mass * node.model.gravity
    assert out[-1.0][0] < 0.05  # rebased: the estimate is the one from before
    assert out[None][0] > 1.0  # told its own command was flown throughout, it sees a push
    assert out[-1.0][1] < 1.35 * weight  # what the MPC asks to stop the sink, not a jolt
