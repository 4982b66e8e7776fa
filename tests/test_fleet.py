"""Real vehicles in the swarm's configuration, the mocap ground's pose checks and the agent's pilot (no network)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from rotorswarm.bridges.link import Telemetry, VehicleAddress, VehicleLink, finite_setpoint, parse_vehicle
from rotorswarm.errors import ConfigError
from rotorswarm.geometry import rot_x
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.fleet import MocapConfig, vehicle_of
from rotorswarm.swarm.messages import setpoint_body, split_sensor
from rotorswarm.swarm.mocap import PoseGate, check_pose
from rotorswarm.swarm.pilot import Pilot

START = [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]
MOCAP = {"system": "optitrack", "host": "127.0.0.1", "bodies": {"cf0": 0, "cf1": 1}}


def _cfg(**kw) -> SwarmConfig:
    base = {
        "n": 2,
        "shape": {"type": "circle", "center": [0, 0], "radius": 1.0},
        "start": START,
        "command_mode": "attitude",
        "reach": 1,
    }
    return SwarmConfig(**{**base, **kw})


@pytest.mark.parametrize(
    ("spec", "field_name", "text"),
    [
        ("", "vehicle", "KIND[:ADDRESS]"),
        ("px4:udp:1", "vehicle", "unknown vehicle kind 'px4'"),
        ("sim:somewhere", "vehicle", "takes no address"),
        ("betaflight", "vehicle", "needs an address"),
        ("betaflight:tcp:host", "vehicle", "tcp:HOST:PORT"),
        ("betaflight:ttyUSB0", "vehicle", "serial device"),
        ("betaflight:/dev/ttyUSB0:12", "vehicle", "baud"),
        ("mavlink", "vehicle", "needs an address"),
    ],
)
def test_a_bad_vehicle_address_is_refused_naming_it(spec, field_name, text):
    with pytest.raises(ConfigError) as e:
        parse_vehicle(spec)
    assert e.value.field == field_name and text in str(e.value)


def test_vehicle_addresses_parse_and_the_config_picks_each_agents():
    assert parse_vehicle("sim") == VehicleAddress("sim")
    assert parse_vehicle("betaflight:tcp:10.0.0.2:5761").address == "tcp:10.0.0.2:5761"
    assert parse_vehicle("betaflight:/dev/ttyACM0:115200").kind == "betaflight"
    assert str(parse_vehicle("mavlink:udpin:0.0.0.0:14540")) == "mavlink:udpin:0.0.0.0:14540"
    vehicles = {"default": "mavlink:udpin:127.0.0.1:14540", "1": "betaflight:tcp:127.0.0.1:5761"}
    assert vehicle_of(vehicles, 0).kind == "mavlink" and vehicle_of(vehicles, 1).kind == "betaflight"
    assert vehicle_of({}, 3) == VehicleAddress("sim")
    assert vehicle_of(vehicles, 1, "sim") == VehicleAddress("sim")


@pytest.mark.parametrize(
    ("kw", "field_name"),
    [
        ({"vehicles": {"default": "mavlink:udpin:127.0.0.1:14540"}}, "mocap"),  # real vehicles need a mocap
        ({"vehicles": {"7": "sim"}}, "vehicles.7"),
        ({"vehicles": {"0": "px4"}}, "vehicles.0"),
        (
            {"vehicles": {"0": "mavlink:udpin:127.0.0.1:1"}, "mocap": MOCAP, "command_mode": "rotor_speeds"},
            "command_mode",
        ),
        ({"mocap": {**MOCAP, "system": "kinect"}}, "mocap.system"),
        ({"mocap": {**MOCAP, "bodies": {"cf0": 0, "cf1": 0}}}, "mocap.bodies.cf1"),  # two names, one agent
        ({"mocap": {**MOCAP, "bodies": {"cf0": 0, "cf9": 9}}}, "mocap.bodies.cf9"),  # no such agent
        ({"mocap": {**MOCAP, "rate_hz": float("nan")}}, "mocap.rate_hz"),
        ({"mocap": {**MOCAP, "colour": "red"}}, "mocap.colour"),
        (
            {"vehicles": {"default": "mavlink:udpin:127.0.0.1:1"}, "mocap": {**MOCAP, "bodies": {"cf0": 0}}},
            "mocap.bodies",
        ),
    ],
)
def test_a_bad_fleet_configuration_is_refused_naming_the_field(kw, field_name):
    with pytest.raises(ConfigError) as e:
        _cfg(**kw)
    assert e.value.field == field_name, str(e.value)


def test_a_fleet_configuration_round_trips_through_its_file(tmp_path):
    cfg = _cfg(vehicles={"default": "mavlink:udpin:127.0.0.1:14540"}, mocap=MOCAP)
    cfg.save(tmp_path / "c.json")
    back = SwarmConfig.load(tmp_path / "c.json")
    assert back.vehicles == cfg.vehicles and back.mocap_config() == MocapConfig.from_dict(MOCAP, 2)
    assert back.mocap_config().body_of(1) == "cf1"


# -- the mocap ground's pose gate ----------------------------------------------------------------------------
def test_check_pose_refuses_what_is_not_a_pose():
    assert check_pose([0, 0, 1], np.eye(3)) is None
    assert check_pose([np.nan, 0, 1], np.eye(3)) == "non-finite position"
    assert check_pose([0, 0, 1], np.full((3, 3), np.inf)) == "non-finite attitude"
    assert check_pose([0, 0, 1], 2 * np.eye(3)) == "attitude not a rotation"
    assert check_pose([0, 0, 1], np.diag([1.0, 1.0, -1.0])) == "attitude not a rotation"  # a reflection


def test_the_pose_gate_estimates_velocity_and_rates_and_refuses_jumps():
    gate = PoseGate(1, MocapConfig.from_dict({**MOCAP, "bodies": {"a": 0}, "max_speed_m_s": 5.0}, 1))
    dt, v, w = 0.01, np.array([0.5, -0.2, 0.1]), 0.3
    body = None
    for k in range(100):
        t = k * dt
        body = gate.accept(0, t, v * t, rot_x(w * t))
        assert body is not None
    _, vel, _, rates, _ = split_sensor(body)
    assert np.allclose(vel, v, atol=1e-3) and np.allclose(rates, [w, 0, 0], atol=1e-3)
    assert gate.accept(0, 1.0, v + [1.0, 0, 0], np.eye(3)) is None  # 1 m in 10 ms: a jump
    assert gate.refused["jumping pose"] == 1
    assert gate.accept(0, 0.5, v * 0.5, np.eye(3)) is None  # a stamp that goes back
    assert gate.accept(0, 1.0, [np.nan, 0, 0], np.eye(3)) is None
    assert gate.refused == {"jumping pose": 1, "stamp not after the last": 1, "non-finite position": 1}
    # After a dropout, a body found again may have moved as far as its speed allows.
    assert gate.accept(0, 2.0, v * 0.99 + [2.0, 0, 0], np.eye(3)) is not None


def test_a_body_unseen_for_the_dropout_time_is_lost_once_and_found_once():
    gate = PoseGate(2, MocapConfig.from_dict({**MOCAP, "dropout_s": 0.1}, 2))
    for k in range(10):
        gate.accept(0, 0.01 * k, [0, 0, 1], np.eye(3))
        gate.accept(1, 0.01 * k, [1, 0, 1], np.eye(3))
    assert gate.dropouts(0.09) == ([], [])
    events = [gate.dropouts(0.09 + 0.01 * k) for k in range(1, 20)]  # body 1 stops, body 0 goes on
    for k in range(1, 20):
        gate.accept(0, 0.09 + 0.01 * k, [0, 0, 1], np.eye(3))
    lost = [e[0] for e in events if e[0]]
    assert lost == [[0, 1]]  # neither was seen in that window (body 0 was fed after): both lost, once
    assert gate.dropouts(0.3) == ([], [0])  # body 0 is back; body 1 is still lost, not reported again


# -- the pilot, on a link that records -------------------------------------------------------------------------
@dataclass
class RecordingLink(VehicleLink):
    kind = "fake"
    tm: Telemetry | None = None
    problems: list[str] = field(default_factory=list)
    sent: list[tuple] = field(default_factory=list)
    calls: list[str] = field(default_factory=list)

    def open(self) -> None:
        self.calls.append("open")

    def check(self) -> list[str]:
        return list(self.problems)

    def telemetry(self) -> Telemetry | None:
        return self.tm

    def send(self, t, thrust, attitude, rate, current) -> None:
        why = finite_setpoint(thrust, attitude, rate)
        if why is not None:
            self.count("refused setpoints")
            return
        self.sent.append((t, thrust, attitude.copy(), rate.copy()))

    def arm(self) -> None:
        self.calls.append("arm")

    def land(self) -> None:
        self.calls.append("land")

    def disarm(self) -> None:
        self.calls.append("disarm")

    def close(self) -> None:
        self.calls.append("close")


def _sample(p=(0.0, 0.0, 0.0)) -> np.ndarray:
    from rotorswarm.swarm.messages import sensor_body

    return sensor_body(np.array(p), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), -1.0)


def test_the_pilot_arms_only_after_the_preflight_check_passes():
    import logging

    link = RecordingLink(VehicleAddress("mavlink", "udpin:127.0.0.1:1"), problems=["no heartbeat for 2.0 s"])
    pilot = Pilot(link, _cfg(), 0, logging.getLogger("t"))
    for k in range(10):
        assert not pilot.ready(_sample(), 0.01 * k)
    assert "arm" not in link.calls and pilot.problems == ["no heartbeat for 2.0 s"]
    link.problems = []
    assert not Pilot(link, _cfg(), 0, logging.getLogger("t")).ready(_sample(), 0.0)  # one pose: not a live stream
    assert not pilot.ready(_sample((9.0, 0.0, 1.0)), 0.2)  # outside the geofence
    assert any("geofence" in p for p in pilot.problems)
    assert pilot.ready(_sample(), 0.21) and link.calls.count("arm") == 1
    assert pilot.ready(_sample(), 0.22) and link.calls.count("arm") == 1


def test_the_pilot_fuses_fresh_imu_telemetry_and_says_when_its_commands_are_flown():
    import logging

    R_fc = rot_x(0.2)
    link = RecordingLink(VehicleAddress("mavlink", "x"))
    pilot = Pilot(link, _cfg(), 0, logging.getLogger("t"))
    link.tm = Telemetry(received=1.0, attitude=R_fc, rates=np.array([0.1, 0, 0]), acceleration=np.array([0, 0, 9.81]))
    out = pilot.fuse(_sample(), now=1.05)
    _, _, R, w, a = split_sensor(out)
    assert np.allclose(R, R_fc) and np.allclose(w, [0.1, 0, 0])
    assert np.allclose(a, R_fc @ [0, 0, 9.81] - [0, 0, 9.81])
    assert out[21] == -1.0  # not armed: the commands are not flown
    pilot.fly(0.5, setpoint_body(3.0, np.eye(3), np.zeros(3)), np.eye(3))
    link.tm = Telemetry(received=1.0, attitude=R_fc, armed=True, mode="OFFBOARD")
    assert pilot.fuse(_sample(), now=1.05)[21] == 0.5
    stale = pilot.fuse(_sample(), now=1.5)  # telemetry 0.5 s old: the capture's attitude, nothing flown
    assert np.allclose(split_sensor(stale)[2], np.eye(3)) and stale[21] == -1.0
    link.tm = Telemetry(received=1.0, armed=True, mode="OFFBOARD", failsafe=True)
    assert pilot.fuse(_sample(), now=1.05)[21] == -1.0  # its own failsafe flies it


def test_the_pilot_lands_once_kills_at_once_and_sends_nothing_after():
    import logging

    link = RecordingLink(VehicleAddress("mavlink", "x"))
    pilot = Pilot(link, _cfg(), 0, logging.getLogger("t"))
    pilot.fly(0.0, setpoint_body(3.0, np.eye(3), np.zeros(3)), np.eye(3))
    pilot.land("operator")
    pilot.land("again")
    pilot.fly(0.01, setpoint_body(3.0, np.eye(3), np.zeros(3)), np.eye(3))
    pilot.kill()
    assert link.calls == ["land", "disarm"] and len(link.sent) == 1
    assert pilot.summary()["killed"] and pilot.summary()["landing_requested"]


def test_in_lockstep_the_pilot_takes_off_at_the_fixed_instant_once_armed_and_idles_until_then():
    """swarm/pilot.py LOCKSTEP_TAKEOFF_S: not before the instant, not before the flight controller reports armed
    (a bench link: from the instant on), then for good; idle is throttle low, level, and nothing it sends counts
    as a command flown (the observer learns nothing from the ground)."""
    import logging

    from rotorswarm.swarm.pilot import LOCKSTEP_TAKEOFF_S

    link = RecordingLink(VehicleAddress("mavlink", "x"))
    pilot = Pilot(link, _cfg(), 0, logging.getLogger("t"))
    link.tm = Telemetry(received=1.0, armed=True, mode="OFFBOARD")
    assert not pilot.may_take_off(LOCKSTEP_TAKEOFF_S - 0.01)
    link.tm = Telemetry(received=1.0, armed=False, mode="OFFBOARD")
    assert not pilot.may_take_off(LOCKSTEP_TAKEOFF_S)  # the instant, but not armed yet
    pilot.idle(LOCKSTEP_TAKEOFF_S, rot_x(0.05))
    assert link.sent[-1][1] == 0.0 and np.allclose(link.sent[-1][2], rot_x(0.05)) and not link.sent[-1][3].any()
    link.tm = Telemetry(received=1.0, armed=True, mode="OFFBOARD")
    assert pilot.fuse(_sample(), now=1.0)[21] == -1.0  # armed, idling: no command of the node's flown
    assert pilot.may_take_off(LOCKSTEP_TAKEOFF_S + 0.01)
    link.tm = Telemetry(received=1.0, armed=False, mode="OFFBOARD")
    assert pilot.may_take_off(LOCKSTEP_TAKEOFF_S + 0.02)  # once taken off, always
    bench = RecordingLink(VehicleAddress("betaflight", "tcp:127.0.0.1:1"), bench=True)
    assert Pilot(bench, _cfg(), 0, logging.getLogger("t")).may_take_off(LOCKSTEP_TAKEOFF_S)


# -- the operator's kill and the mission's landing ----------------------------------------------------------------
def test_the_operators_kill_is_parsed_and_makes_the_node_stop_commanding():
    import time as _time

    from rotorswarm.swarm.node import OnboardNode
    from rotorswarm.swarm.operator import parse_command

    cfg = _cfg()
    cmd = parse_command({"v": 1, "seq": int(_time.time() * 1000), "stamp": _time.time(), "type": "kill"}, cfg)
    assert cmd.type == "kill"
    node = OnboardNode(cfg, 0)
    assert node.offer(cmd, _time.time()) is None
    assert not node.law_tick  # a kill pending: no law tick, no state out
    body = _sample((1.0, 0.0, 1.0))
    out, mode = node.step(0.0, body, {})
    assert out is None and node.killed and mode.name == "LANDING"
    with pytest.raises(ConfigError, match="'shape', 'land' or 'kill'"):
        parse_command({"v": 1, "seq": 1, "type": "explode"}, cfg)


def test_a_mission_lands_at_its_scheduled_time_and_a_bad_entry_is_refused():
    from rotorswarm.swarm.node import OnboardNode

    cfg = _cfg(duration=10.0, schedule=[{"t": 2.0, "land": True}])
    assert cfg.scheduled_shapes() == [(2.0, None, None, {"land": True})]
    node = OnboardNode(cfg, 0)
    assert node.step(1.99, _sample((1.0, 0.0, 1.0)), {})[0] is not None
    out, mode = node.step(2.0, _sample((1.0, 0.0, 1.0)), {})
    assert out is None and mode.name == "LANDING" and node.reason == "the mission lands"
    for bad in ([{"t": 2.0, "land": False}], [{"t": 2.0, "land": True, "shape": {}}], [{"t": 20.0, "land": True}]):
        with pytest.raises(ConfigError, match=r"schedule\[0\]"):
            _cfg(duration=10.0, schedule=bad)


def test_rig_faults_are_checked_and_belong_to_the_rig():
    from rotorswarm.swarm.fleet import check_faults

    assert check_faults([{"t": 1.0, "lose_body": 1, "for_s": 0.5}, {"t": 2.0, "cut_msp": 0}], 2)
    for bad, where in (
        ([{"t": 1.0}], "faults[0]"),
        ([{"t": -1.0, "cut_msp": 0}], "faults[0].t"),
        ([{"t": 1.0, "cut_msp": 5}], "faults[0]"),
        ([{"t": 1.0, "lose_body": 0, "for_s": float("inf")}], "faults[0].for_s"),
        ([{"t": 1.0, "cut_msp": 0, "why": 1}], "faults[0].why"),
    ):
        with pytest.raises(ConfigError) as e:
            check_faults(bad, 2)
        assert e.value.field == where
    with pytest.raises(ConfigError) as e:
        _cfg(faults=[{"t": 1.0, "cut_msp": 0}])  # not a rig
    assert e.value.field == "faults"


def test_the_rig_clock_body_keeps_every_instant_exact_in_float32():
    from rotorswarm.swarm.fleet import clock_index, clock_position

    for k in (-1, 0, 1, 99, 2433, 10**5, 10**6 - 1):
        assert clock_index(clock_position(k).astype(np.float32)) == k
