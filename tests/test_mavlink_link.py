"""MavlinkLink, the agent's link to a PX4 / ArduPilot autopilot in offboard, against rotorswarm's PX4-like
MAVLink vehicles on loopback UDP (and a fake ArduPilot), every message pymavlink's own."""

from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np
import pytest

from rotorswarm.bridges.frames import ThrustScale, quaternion_ned_frd
from rotorswarm.bridges.link import LinkError
from rotorswarm.bridges.mavlink import PX4_MODES, MavlinkConfig, MavlinkVehicles, mav, mavutil
from rotorswarm.bridges.mavlink_link import (
    ARDUPILOT_COPTER_MODES,
    PX4_CUSTOM_MODES,
    SETPOINT_TYPE_MASK,
    MavlinkLink,
    mode_name,
    serial_device,
)
from rotorswarm.errors import ConfigError
from rotorswarm.geometry import euler_to_rotation
from rotorswarm.vehicle.airframe import load_airframe

pytestmark = pytest.mark.serial  # real-time flights on loopback

AF = load_airframe("quadroxl")
G = 9.81


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(pred, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def truth(veh: MavlinkVehicles, i: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vehicle ``i``'s true position, velocity (ENU) and attitude: the test's motion capture."""
    with veh._lock:
        s = veh._snapshot[i].copy()
    return s[0:3], s[3:6], s[6:15].reshape(3, 3)


def hover_setpoint(target: np.ndarray, p: np.ndarray, v: np.ndarray, R: np.ndarray) -> tuple[float, np.ndarray]:
    """A plain PD position law: thrust vector ``m (g e3 + 6 (p* − p) − 4 v)``, heading north-east-up x."""
    f = AF.mass * (np.array([0.0, 0.0, G]) + 6.0 * (target - p) - 4.0 * v)
    f[2] = max(f[2], 0.3 * AF.mass * G)
    b3 = f / np.linalg.norm(f)
    b2 = np.cross(b3, [1.0, 0.0, 0.0])
    b2 /= np.linalg.norm(b2)
    Rd = np.column_stack([np.cross(b2, b3), b2, b3])
    return float(f @ R[:, 2]), Rd


def test_mode_numbers_and_type_mask_are_pymavlinks():
    # PX4: the link's custom modes are the vehicles' and pymavlink's px4_map (main, sub) pairs.
    for name, custom in PX4_MODES.items():
        assert PX4_CUSTOM_MODES[name] == custom
    pairs = {"OFFBOARD": "OFFBOARD", "HOLD": "LOITER", "LAND": "LAND", "POSITION": "POSCTL", "TAKEOFF": "TAKEOFF"}
    for ours, theirs in pairs.items():
        _, main, sub = mavutil.px4_map[theirs]
        assert PX4_CUSTOM_MODES[ours] == main << 16 | sub << 24
        assert mode_name(mav.MAV_AUTOPILOT_PX4, mav.MAV_TYPE_QUADROTOR, 1, PX4_CUSTOM_MODES[ours]) == ours
    # ArduCopter: GUIDED 4, LOITER 5, LAND 9, as in pymavlink's mode_mapping_acm.
    assert (ARDUPILOT_COPTER_MODES["GUIDED"], ARDUPILOT_COPTER_MODES["LOITER"], ARDUPILOT_COPTER_MODES["LAND"]) == (
        4,
        5,
        9,
    )
    assert all(mavutil.mode_mapping_acm[n] == name for name, n in ARDUPILOT_COPTER_MODES.items())
    hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 4, 3, 3)
    assert mode_name(hb.autopilot, hb.type, hb.base_mode, hb.custom_mode) == mavutil.mode_string_v10(hb) == "GUIDED"
    # Attitude, body rates and thrust all used: no ignore bit set.
    ignore = (
        mav.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
        | mav.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
        | mav.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
        | mav.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
        | mav.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
    )
    assert SETPOINT_TYPE_MASK & ignore == 0
    with pytest.raises(ConfigError, match="airframe"):
        MavlinkLink("udpin:127.0.0.1:14540")


def test_open_finds_its_vehicle_and_a_silent_address_is_a_link_error_naming_it():
    p1, p2 = free_port(), free_port()
    cfg = MavlinkConfig(gcs=(f"127.0.0.1:{p1}", f"127.0.0.1:{p2}"), first_sysid=7)
    with MavlinkVehicles(AF, [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]], cfg) as veh:
        given = MavlinkLink(f"udpin:127.0.0.1:{p1}", airframe=AF, target_system=8)
        first = MavlinkLink(f"udpin:127.0.0.1:{p2}", scale=ThrustScale.of(AF))
        try:
            given.open()
            first.open()
            assert (given.target_system, given.autopilot, given.target_component) == (8, "px4", 1)
            assert first.target_system in (7, 8) and first.autopilot == "px4"
            wait_for(lambda: given.telemetry() is not None and given.telemetry().battery_v is not None, 3, "telemetry")
            tel = given.telemetry()
            assert tel.mode == "HOLD" and not tel.armed and not tel.failsafe
            np.testing.assert_allclose(tel.attitude, np.eye(3), atol=1e-6)
            assert tel.battery_v == pytest.approx(4 * 4.2)
            assert given.check() == []
            # A NaN setpoint is refused and counted, never sent; a gap of 0.1 s is a late setpoint.
            before = veh.counters["setpoints"]
            given.send(0.0, float("nan"), np.eye(3), np.zeros(3), np.eye(3))
            given.send(0.0, 10.0, np.full((3, 3), np.nan), np.zeros(3), np.eye(3))
            given.send(0.0, 10.0, np.eye(3), np.array([0.0, math.inf, 0.0]), np.eye(3))
            assert given.counters["refused setpoints"] == 3 and "setpoints" not in given.counters
            given.send(0.0, 10.0, np.eye(3), np.zeros(3), np.eye(3))
            time.sleep(0.1)
            given.send(0.1, 10.0, np.eye(3), np.zeros(3), np.eye(3))
            assert given.counters["late setpoints"] == 1 and given.counters["setpoints"] == 2
            wait_for(lambda: veh.counters["setpoints"] >= before + 2, 2, "the two good setpoints")
            time.sleep(0.1)
            assert veh.counters["setpoints"] == before + 2 and veh.counters["malformed"] == 0
        finally:
            given.close()
            first.close()
    # Nothing behind an address: LinkError naming it, within the timeout.
    for address in (f"udpin:127.0.0.1:{free_port()}", f"udpout:127.0.0.1:{free_port()}"):
        link = MavlinkLink(address, airframe=AF, heartbeat_timeout_s=0.8)
        t0 = time.monotonic()
        with pytest.raises(LinkError, match=f"mavlink:{address}: no HEARTBEAT"):
            link.open()
        assert time.monotonic() - t0 < 1.5
        assert link.check() == [f"mavlink:{address}: not connected"]
    for address in (f"tcp:127.0.0.1:{free_port()}", "/dev/rotorswarm-no-such-port:57600"):
        with pytest.raises(LinkError, match=f"mavlink:{address}: cannot open"):
            MavlinkLink(address, airframe=AF, heartbeat_timeout_s=0.8).open()
    assert serial_device("/dev/ttyACM0:921600") == ("/dev/ttyACM0", 921600)
    assert serial_device("udpin:0.0.0.0:14540") == ("udpin:0.0.0.0:14540", 115200)
    with pytest.raises(ConfigError, match="baud"):
        serial_device("/dev/ttyACM0:fast")


def test_the_link_flies_offboard_forwards_poses_and_the_vehicle_fails_safe_when_it_stops():
    port = free_port()
    start = np.array([0.5, -0.3, 0.0])
    cfg = MavlinkConfig(gcs=(f"127.0.0.1:{port}",), first_sysid=7)
    with MavlinkVehicles(AF, [start], cfg) as veh:
        link = MavlinkLink(f"udpin:127.0.0.1:{port}", airframe=AF)
        try:
            link.open()
            # A known pose: ENU (1, 2, 3) is NED (2, 1, −3); roll 10°, pitch 5° (nose down in FLU), yaw 30°
            # (ENU, from east) are FRD roll 10°, pitch −5°, heading 60° from north.
            link.forward_pose(0.0, np.array([1.0, 2.0, 3.0]), euler_to_rotation(*np.radians([10.0, 5.0, 30.0])))
            wait_for(lambda: veh.vehicles[0].vision is not None, 2, "the pose at the vehicle")
            vision = veh.vehicles[0].vision
            np.testing.assert_allclose(vision["ned"], [2.0, 1.0, -3.0], atol=1e-6)
            np.testing.assert_allclose(np.degrees(vision["rpy"]), [10.0, -5.0, 60.0], atol=1e-4)
            assert veh.counters["vision"] == 1

            # Hover 1 m above the start with a plain PD law on the true state, poses forwarded each step.
            target = start + [0.0, 0.0, 1.0]
            link.arm()
            t0 = time.monotonic()
            nxt, k, hold_from, worst = t0, 0, None, 0.0
            while True:
                p, v, R = truth(veh)
                thrust, Rd = hover_setpoint(target, p, v, R)
                link.send(k * 0.01, thrust, Rd, np.zeros(3), R)
                link.forward_pose(k * 0.01, p, R)
                now = time.monotonic()
                settled = np.linalg.norm(p - target) < 0.02 and np.linalg.norm(v) < 0.02
                if hold_from is None and link.arm_state == "engaged" and settled:
                    hold_from, held = now, p.copy()
                if hold_from is not None:
                    worst = max(worst, float(np.linalg.norm(p - held)))
                    if now - hold_from > 3.0:
                        break
                assert now - t0 < 12.0, f"no hover: {link.arm_state} {link.arm_error} at {p}"
                k += 1
                nxt += 0.01
                time.sleep(max(0.0, nxt - time.monotonic()))
            assert worst < 0.05, f"moved {worst:.3f} m in 3 s of hover"
            state = veh.state_of(0)
            assert state["armed"] and state["mode"] == "OFFBOARD"
            tel = link.telemetry()
            assert tel.armed and tel.mode == "OFFBOARD" and not tel.failsafe
            assert link.check() == []
            assert link.counters.get("late setpoints", 0) < 0.05 * link.counters["setpoints"]
            commands = [c for c, r, _ in link.acks if r == mav.MAV_RESULT_ACCEPTED]
            assert commands.index(mav.MAV_CMD_DO_SET_MODE) < commands.index(mav.MAV_CMD_COMPONENT_ARM_DISARM)
            wait_for(lambda: veh.counters["vision"] >= link.counters["vision"], 1, "every pose counted")
            p, _, R = truth(veh)
            link.forward_pose(0.0, p, R)
            wait_for(lambda: np.allclose(veh.vehicles[0].vision["ned"], [p[1], p[0], -p[2]], atol=1e-5), 1, "pose")

            # Stop sending: HOLD after 0.5 s, LAND 2 s later, disarmed on touchdown; the link reports each.
            seen, problems = [], set()
            while True:
                tel = link.telemetry()
                if not seen or seen[-1][:2] != (tel.mode, tel.armed):
                    seen.append((tel.mode, tel.armed, tel.failsafe))
                if tel.mode == "HOLD":
                    problems.update(link.check())
                if not tel.armed:
                    break
                assert time.monotonic() - t0 < 30.0, seen
                time.sleep(0.02)
            last = veh.vehicles[0].last_setpoint
            final = veh.state_of(0)["position"]
        finally:
            link.close()
    events = {text.split(" (")[0]: t for t, sysid, text in veh.events if sysid == 7}
    lost = next(t for s, t in events.items() if s.startswith("offboard lost"))
    assert 0.45 < lost - last < 0.7
    assert events["offboard still lost: failsafe: LAND"] - lost == pytest.approx(2.0, abs=0.1)
    assert events["disarmed"] > events["offboard still lost: failsafe: LAND"]
    modes = [m for m, _, _ in seen]
    assert modes[0] == "OFFBOARD" and modes.index("HOLD") < modes.index("LAND"), seen
    assert all(fs for m, armed, fs in seen if m in ("HOLD", "LAND") and armed), seen  # offboard lost: failsafe
    assert seen[-1][1] is False
    assert any(s.startswith("left OFFBOARD: now HOLD") for s in problems), problems
    np.testing.assert_allclose(final[:2], start[:2], atol=0.1)
    assert final[2] == pytest.approx(0.0, abs=0.03)


def test_bench_mode_arms_nothing_and_logs_every_command():
    port = free_port()
    with MavlinkVehicles(AF, [[0.0, 0.0, 0.0]], MavlinkConfig(gcs=(f"127.0.0.1:{port}",))) as veh:
        link = MavlinkLink(f"udpin:127.0.0.1:{port}", airframe=AF, bench=True)
        try:
            link.open()
            assert link.check() == []
            link.arm()
            sent = 0
            for k in range(60):
                link.send(k * 0.01, AF.mass * G, np.eye(3), np.zeros(3), np.eye(3))
                sent += 1
                time.sleep(0.01)
            assert link.arm_state == "engaged"
            link.land()
            link.disarm()
            time.sleep(0.3)
            state = veh.state_of(0)
            assert not state["armed"] and state["mode"] == "HOLD"
            assert veh.counters["setpoints"] == 0
            assert veh.counters["commands"] == link.counters["commands"]  # the telemetry requests only
            assert not link.telemetry().armed
        finally:
            link.close()
    log = link.bench_log
    whats = [e["what"] for e in log]
    assert whats.count("SET_ATTITUDE_TARGET") == sent
    commands = [e for e in log if e["what"].startswith("MAV_CMD")]
    assert [e["what"] for e in commands] == [
        "MAV_CMD_DO_SET_MODE",
        "MAV_CMD_COMPONENT_ARM_DISARM",
        "MAV_CMD_NAV_LAND",
        "MAV_CMD_COMPONENT_ARM_DISARM",
    ]
    set_mode, arm, _, kill = commands
    assert (set_mode["param1"], set_mode["param2"], set_mode["param3"]) == (1.0, 6.0, 0.0)  # PX4 OFFBOARD
    assert arm["param1"] == 1.0 and (kill["param1"], kill["param2"]) == (0.0, 21196.0)
    assert whats.index("MAV_CMD_DO_SET_MODE") >= 5  # after setpoints were streamed
    first = log[0]
    assert first["type_mask"] == SETPOINT_TYPE_MASK and first["target_system"] == 1
    np.testing.assert_allclose(first["q"], quaternion_ned_frd(np.eye(3)), atol=1e-6)
    assert first["thrust"] == pytest.approx(AF.mass * G / ThrustScale.of(AF).max_thrust, rel=1e-6)
    assert link.counters["bench SET_ATTITUDE_TARGET"] == sent


class FakeArduCopter:
    """A pymavlink connection that answers like ArduCopter: ArduPilot heartbeats, modes by number, acks."""

    def __init__(self, address: str, guid_options: float) -> None:
        self.conn = mavutil.mavlink_connection(address, source_system=3, source_component=1, dialect="common")
        self.mode, self.armed, self.guid_options = ARDUPILOT_COPTER_MODES["LOITER"], False, guid_options
        self.commands: list[tuple[int, float, float]] = []
        self.setpoints: list = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        m, next_hb = self.conn.mav, 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_hb:
                next_hb = time.monotonic() + 0.2
                base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
                m.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, 3)
            msg = self.conn.recv_match(blocking=True, timeout=0.01)
            if msg is None:
                continue
            kind = msg.get_type()
            if kind == "COMMAND_LONG":
                self.commands.append((int(msg.command), msg.param1, msg.param2))
                if msg.command == mav.MAV_CMD_DO_SET_MODE:
                    self.mode = int(msg.param2)
                elif msg.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                    self.armed = msg.param1 > 0.5
                m.command_ack_send(msg.command, 0, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
            elif kind == "PARAM_REQUEST_READ":
                m.param_value_send(b"GUID_OPTIONS", self.guid_options, mav.MAV_PARAM_TYPE_INT32, 1, 0)
            elif kind == "SET_ATTITUDE_TARGET":
                self.setpoints.append(msg)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.conn.close()


@pytest.mark.parametrize("transport", ["udp", "tcp"])
def test_an_ardupilot_heartbeat_makes_the_link_ask_for_guided(transport):
    port = free_port()
    if transport == "udp":
        link = MavlinkLink(f"udpin:127.0.0.1:{port}", airframe=AF, heartbeat_timeout_s=2.0)
        fake = FakeArduCopter(f"udpout:127.0.0.1:{port}", guid_options=0.0)
    else:  # the autopilot listens (ArduPilot SITL's TCP port), the link connects
        fake = FakeArduCopter(f"tcpin:127.0.0.1:{port}", guid_options=0.0)
        link = MavlinkLink(f"tcp:127.0.0.1:{port}", airframe=AF, heartbeat_timeout_s=2.0)
    try:
        link.open()
        assert (link.autopilot, link.target_system) == ("ardupilot", 3)
        assert link.telemetry().mode == "LOITER"
        wait_for(lambda: any("GUID_OPTIONS" in s for s in link.check()), 2, "GUID_OPTIONS read")
        link.arm()
        end = time.monotonic() + 3.0
        while link.arm_state != "engaged":
            assert time.monotonic() < end, (link.arm_state, link.arm_error, fake.commands)
            link.send(0.0, AF.mass * G, np.eye(3), np.zeros(3), np.eye(3))
            time.sleep(0.01)
        wait_for(lambda: link.telemetry().armed and link.telemetry().mode == "GUIDED", 2, "GUIDED and armed")
        modes = [(p1, p2) for c, p1, p2 in fake.commands if c == mav.MAV_CMD_DO_SET_MODE]
        assert modes == [(1.0, 4.0)]  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED
        arms = [p1 for c, p1, _ in fake.commands if c == mav.MAV_CMD_COMPONENT_ARM_DISARM]
        assert arms == [1.0]
        sp = fake.setpoints[-1]
        assert (sp.target_system, sp.target_component, sp.type_mask) == (3, 1, SETPOINT_TYPE_MASK)
        assert sp.thrust == pytest.approx(AF.mass * G / ThrustScale.of(AF).max_thrust, rel=1e-6)
        assert [s for s in link.check() if "GUID_OPTIONS" not in s] == []
        fake.close()
        if transport == "tcp":
            wait_for(lambda: any("closed the connection" in s for s in link.check()), 2, "the closed connection")
        wait_for(lambda: any("no HEARTBEAT" in s for s in link.check()), 3, "the heartbeat lost")
    finally:
        link.close()
        fake.close()
