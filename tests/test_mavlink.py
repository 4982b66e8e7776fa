"""MAVLink: simulated vehicles seen, commanded and flown offboard through MAVLink, decoded by pymavlink.

Everything is loopback UDP; the MAVSDK test runs in a private network namespace (its gRPC server
listens on all interfaces).
"""

from __future__ import annotations

import socket
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from rotorswarm.bridges.betaflight import private_netns_command
from rotorswarm.bridges.frames import enu_to_ned, quaternion_ned_frd
from rotorswarm.bridges.mavlink import PX4_MODES, MavlinkConfig, MavlinkVehicles, OffboardLink, mav, mavutil
from rotorswarm.errors import ConfigError
from rotorswarm.trajectory import Hover
from rotorswarm.vehicle.airframe import load_airframe

AF = load_airframe("quadroxl")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def gcs(port: int):
    return mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, dialect="common")


def collect(conn, seconds: float, kinds: set[str] | None = None) -> list:
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        m = conn.recv_match(blocking=True, timeout=0.1)
        if m is not None and (kinds is None or m.get_type() in kinds):
            out.append(m)
    return out


def wait_for(pred, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def ack_of(conn, command: int, timeout_s: float = 3.0) -> int:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.1)
        if m is not None and m.command == command:
            return int(m.result)
    raise AssertionError(f"no COMMAND_ACK for {command}")


def test_config_is_checked_by_name():
    with pytest.raises(ConfigError, match=r"mavlink\.first_sysid"):
        MavlinkConfig(first_sysid=0)
    with pytest.raises(ConfigError, match=r"mavlink\.gcs"):
        MavlinkConfig(gcs=("nowhere",))
    with pytest.raises(ConfigError, match=r"offboard\.rate_hz"):
        OffboardLink(f"127.0.0.1:{free_port()}", 1, AF, Hover(np.zeros(3)), rate_hz=20.0)


def test_every_vehicle_of_a_swarm_is_a_system_with_its_telemetry():
    port = free_port()
    conn = gcs(port)
    starts = np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 0.0], [4.0, -1.0, 0.0]])
    with MavlinkVehicles(AF, starts, MavlinkConfig(gcs=(f"127.0.0.1:{port}",))):
        msgs = collect(conn, 2.5)
    by = {}
    for m in msgs:
        by.setdefault(m.get_srcSystem(), {}).setdefault(m.get_type(), m)
    assert set(by) == {1, 2, 3}
    need = {
        "HEARTBEAT",
        "ATTITUDE_QUATERNION",
        "LOCAL_POSITION_NED",
        "BATTERY_STATUS",
        "SYS_STATUS",
        "EXTENDED_SYS_STATE",
    }
    for sysid, kinds in by.items():
        assert need <= set(kinds), (sysid, sorted(kinds))
        hb = kinds["HEARTBEAT"]
        assert hb.autopilot == mav.MAV_AUTOPILOT_PX4 and hb.type == mav.MAV_TYPE_QUADROTOR
        assert hb.custom_mode == PX4_MODES["HOLD"] and not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
        lp = kinds["LOCAL_POSITION_NED"]
        np.testing.assert_allclose([lp.x, lp.y, lp.z], enu_to_ned(starts[sysid - 1]), atol=1e-3)
        aq = kinds["ATTITUDE_QUATERNION"]
        np.testing.assert_allclose([aq.q1, aq.q2, aq.q3, aq.q4], quaternion_ned_frd(np.eye(3)), atol=1e-6)
        assert kinds["BATTERY_STATUS"].battery_remaining == 100
        assert kinds["EXTENDED_SYS_STATE"].landed_state == mav.MAV_LANDED_STATE_ON_GROUND


def test_commands_are_acknowledged_and_fly_and_bad_input_is_counted():
    port = free_port()
    conn = gcs(port)
    with MavlinkVehicles(AF, [[0.0, 0.0, 0.0]], MavlinkConfig(gcs=(f"127.0.0.1:{port}",))) as veh:
        collect(conn, 0.3)  # learn the vehicle's address
        # Garbage, a frame with a broken checksum, and a message id nobody knows: dropped and counted.
        good = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        frame = bytearray(good.pack(mav.MAVLink(None, srcSystem=255, srcComponent=0)))
        frame[-1] ^= 0xFF
        unknown = bytes([0xFD, 2, 0, 0, 0, 255, 0, 0x0F, 0x27, 0x00, 1, 2, 0x12, 0x34])  # msgid 9999
        for raw in (b"\x00garbage\xfe\x05xx", bytes(frame), unknown):
            conn.write(raw)
        wait_for(lambda: veh.counters["malformed"] >= 1 and veh.counters["unknown"] >= 1, 5, "bad frames counted")
        assert not veh.state_of(0)["armed"]  # the broken arm command did nothing
        # Attitude setpoints with a NaN or a zero quaternion, or a NaN thrust: dropped as malformed, never
        # taken as setpoints; a known message the vehicle does not handle is counted as ignored.
        before = veh.counters["malformed"]
        for q, thrust in (
            ([float("nan"), 0.0, 0.0, 0.0], 0.5),
            ([0.0, 0.0, 0.0, 0.0], 0.5),
            ([1.0, 0, 0, 0], float("nan")),
        ):
            conn.mav.set_attitude_target_send(0, 1, 1, 0, q, 0.0, 0.0, 0.0, thrust)
        conn.mav.system_time_send(0, 0)
        wait_for(lambda: veh.counters["malformed"] >= before + 3, 5, "bad setpoints counted")
        wait_for(lambda: veh.counters["ignored"] >= 1, 5, "an unhandled message counted")
        assert veh.counters["setpoints"] == 0

        conn.mav.command_long_send(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0)  # no such command
        assert ack_of(conn, 31999) == mav.MAV_RESULT_UNSUPPORTED
        conn.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert ack_of(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_ACCEPTED
        conn.mav.command_long_send(1, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0)
        assert ack_of(conn, mav.MAV_CMD_NAV_TAKEOFF) == mav.MAV_RESULT_ACCEPTED
        wait_for(lambda: veh.state_of(0)["position"][2] > 0.8, 10, "take-off to 1 m")
        conn.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
        assert ack_of(conn, mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_DENIED  # not in the air
        conn.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
        assert ack_of(conn, mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_TEMPORARILY_REJECTED  # no setpoints yet
        conn.mav.command_long_send(1, 1, mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
        assert ack_of(conn, mav.MAV_CMD_NAV_LAND) == mav.MAV_RESULT_ACCEPTED
        wait_for(lambda: not veh.state_of(0)["armed"], 15, "landing and disarming")
        assert veh.state_of(0)["position"][2] == pytest.approx(0.0, abs=0.03)
        texts = [e[2] for e in veh.events]
    assert any("landing" in s for s in texts) and "landed" in texts and "disarmed" in texts


def test_offboard_link_flies_a_vehicle_then_loss_gives_hold_then_land():
    g, o = free_port(), free_port()
    watch = gcs(g)
    cfg = MavlinkConfig(gcs=(f"127.0.0.1:{g}", f"127.0.0.1:{o}"))
    with MavlinkVehicles(AF, [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]], cfg) as veh:
        link = OffboardLink(f"127.0.0.1:{o}", 1, AF, Hover(np.array([0.5, 0.0, 1.2])), rate_hz=60.0)
        try:
            link.engage()
            wait_for(
                lambda: np.linalg.norm(veh.state_of(0)["position"] - [0.5, 0.0, 1.2]) < 0.05, 15, "offboard at target"
            )
            assert veh.state_of(0)["mode"] == "OFFBOARD"
            assert veh.state_of(1)["position"][2] == 0.0  # the other vehicle stayed on the ground
            # What the link sends decodes with pymavlink's own definitions, as a SET_ATTITUDE_TARGET.
            q, u = link.setpoint(0.0)
            msg = mav.MAVLink_set_attitude_target_message(0, 1, 1, 7, list(q), 0, 0, 0, u)
            dec = mav.MAVLink(None).decode(bytearray(msg.pack(mav.MAVLink(None, 250, 191))))
            assert dec.get_type() == "SET_ATTITUDE_TARGET" and 0.1 < dec.thrust < 0.9
            np.testing.assert_allclose(np.linalg.norm(dec.q), 1.0, atol=1e-6)
            assert veh.counters["setpoints"] > 50
        finally:
            link.close()  # the link is lost
        wait_for(lambda: not veh.state_of(0)["armed"], 20, "the failsafe to land and disarm")
        final = veh.state_of(0)["position"]
    texts = [m.text for m in collect(watch, 0.5, {"STATUSTEXT"})] + [e[2] for e in veh.events if e[1] == 1]
    lost = next(i for i, s in enumerate(texts) if s.startswith("offboard lost"))
    land = next(i for i, s in enumerate(texts) if "LAND" in s and i > lost)
    assert "HOLD" in texts[lost] and land > lost and "disarmed" in texts[land:]
    np.testing.assert_allclose(final[:2], [0.5, 0.0], atol=0.15)  # it landed where it held
    assert final[2] == pytest.approx(0.0, abs=0.03)


MAVSDK_CLIENT = textwrap.dedent(
    """
    import asyncio, json, sys
    import numpy as np
    from mavsdk_grpc import System
    from rotorswarm.bridges.mavlink import MavlinkConfig, MavlinkVehicles
    from rotorswarm.vehicle.airframe import load_airframe

    async def first(stream):
        async for x in stream:
            return x

    async def until(stream, pred, timeout):
        async def go():
            async for x in stream:
                if pred(x):
                    return x
        return await asyncio.wait_for(go(), timeout)

    async def main():
        veh = MavlinkVehicles(load_airframe("quadroxl"), [[1.0, 2.0, 0.0]], MavlinkConfig(gcs=("127.0.0.1:14540",)))
        veh.start()
        out = {}
        try:
            drone = System(port=50071)
            await drone.connect(system_address="udpin://127.0.0.1:14540")
            await until(drone.core.connection_state(), lambda s: s.is_connected, 30)
            pv = await first(drone.telemetry.position_velocity_ned())
            q = await first(drone.telemetry.attitude_quaternion())
            b = await first(drone.telemetry.battery())
            out["ned"] = [pv.position.north_m, pv.position.east_m, pv.position.down_m]
            out["q"] = [q.w, q.x, q.y, q.z]
            out["battery_percent"] = b.remaining_percent
            await drone.action.arm()
            out["armed"] = (await until(drone.telemetry.armed(), lambda a: a, 10))
            await drone.action.set_takeoff_altitude(1.5)
            await drone.action.takeoff()
            await until(drone.telemetry.position_velocity_ned(), lambda p: p.position.down_m < -1.3, 20)
            out["in_air"] = await first(drone.telemetry.in_air())
            await drone.action.land()
            await until(drone.telemetry.armed(), lambda a: not a, 30)
            out["disarmed_at"] = veh.state_of(0)["position"].tolist()
            out["events"] = [e[2] for e in veh.events]
        finally:
            veh.stop()
        print(json.dumps(out))

    asyncio.run(main())
    """
)


@pytest.mark.slow
def test_mavsdk_connects_reads_telemetry_arms_and_lands():
    r = subprocess.run(
        private_netns_command([sys.executable, "-c", MAVSDK_CLIENT]), capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr[-3000:]
    import json

    out = json.loads(r.stdout.strip().splitlines()[-1])
    np.testing.assert_allclose(out["ned"], [2.0, 1.0, 0.0], atol=1e-3)  # ENU (1, 2, 0) is 2 m north, 1 m east
    np.testing.assert_allclose(out["q"], quaternion_ned_frd(np.eye(3)), atol=1e-4)
    assert out["battery_percent"] == pytest.approx(100.0)
    assert out["armed"] is True and out["in_air"] is True
    assert out["disarmed_at"][2] == pytest.approx(0.0, abs=0.03)
    assert "landed" in out["events"] and "disarmed" in out["events"]


def test_any_simulation_of_a_swarm_shows_every_vehicle_through_the_world_hook(monkeypatch):
    """The hook the swarm's world uses (``$ROTORSWARM_MAVLINK``): every vehicle is a system, watch only."""
    from rotorswarm.bridges.mavlink import MavlinkTelemetry
    from rotorswarm.sim.assembly import FlightSpec, assemble

    port = free_port()
    conn = gcs(port)
    starts = np.array([[0.0, 0.0, 1.0], [1.5, 0.0, 1.0], [3.0, 0.0, 1.0], [4.5, 0.0, 1.0]])
    sim = assemble(FlightSpec(AF, "geotrack", Hover(np.array([0.0, 0.0, 1.0])), starts))
    assert MavlinkTelemetry.from_env(sim) is None  # unset: nothing
    monkeypatch.setenv("ROTORSWARM_MAVLINK", f"127.0.0.1:{port}")
    tel = MavlinkTelemetry.from_env(sim, landed=lambda: np.array([False, False, False, True]))
    try:
        sim.run(0.2)
        first = collect(conn, 0.2)  # (and learn an address to answer to)
        # to whoever hears it (system 0)
        conn.mav.command_long_send(0, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
        conn.write(b"\xfd\x01\x00\x00\x00\x01\x01\x0f\x27\x00\x00\xaa\xbb")  # an unknown message id
        time.sleep(0.2)
        sim.run(1.2)
        msgs = first + collect(conn, 1.0)
    finally:
        tel.close()
    hb = {m.get_srcSystem(): m for m in msgs if m.get_type() == "HEARTBEAT"}
    assert set(hb) == {1, 2, 3, 4}
    assert all(hb[i].base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED for i in (1, 2, 3))
    assert not hb[4].base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED  # landed: shown disarmed
    acks = [m for m in msgs if m.get_type() == "COMMAND_ACK"]
    assert acks and acks[0].result == mav.MAV_RESULT_DENIED  # the agents fly these vehicles
    assert tel.counters["unknown"] >= 1 and tel.counters["commands"] >= 1  # (pymavlink sends to every client)
    lp = next(m for m in msgs if m.get_type() == "LOCAL_POSITION_NED" and m.get_srcSystem() == 3)  # at t = 0
    np.testing.assert_allclose([lp.x, lp.y, lp.z], enu_to_ned(starts[2]), atol=1e-3)


def test_mavproxy_sees_every_vehicle_of_a_running_swarm(monkeypatch, tmp_path):
    """A ground station nobody here wrote (MAVProxy 1.8.75) on a running swarm: the world process, with
    ``$ROTORSWARM_MAVLINK`` set, shows each of its 4 vehicles as a system, and MAVProxy detects them all."""
    import re
    import threading
    from pathlib import Path

    from rotorswarm.formation.case import grid_start
    from rotorswarm.swarm.config import SwarmConfig
    from rotorswarm.swarm.launch import SwarmProcesses, free_base_port, number_along_shape

    mavproxy = Path(sys.executable).parent / "mavproxy.py"
    assert mavproxy.exists(), "MAVProxy is installed by the Makefile (make install)"
    port = free_port()
    mp = subprocess.Popen(
        [sys.executable, "-u", str(mavproxy), f"--master=udpin:127.0.0.1:{port}", "--non-interactive"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        text=True,
        cwd=tmp_path,  # it writes its logs where it runs
    )
    out: list[str] = []
    threading.Thread(target=lambda: out.extend(mp.stdout), daemon=True).start()
    circle = {"type": "circle", "center": [0, 0], "radius": 1.2}
    start = number_along_shape(circle, grid_start(4, 1.0))
    cfg = SwarmConfig(n=4, shape=circle, altitude=1.0, start=start.tolist(), base_port=free_base_port(4))
    cfg.duration = 30.0  # stopped as soon as MAVProxy has seen them all
    monkeypatch.setenv("ROTORSWARM_MAVLINK", f"127.0.0.1:{port}")
    sw = SwarmProcesses(cfg, tmp_path / "run")
    seen: set[int] = set()
    try:
        sw.start()
        end = time.monotonic() + 90.0
        while time.monotonic() < end and len(seen) < 4:
            seen = {int(m) for m in re.findall(r"Detected vehicle (\d+):1", "".join(out))}
            time.sleep(0.2)
        assert sw.procs["world"].poll() is None  # the swarm was flying all along
    finally:
        sw.stop(grace=3.0)
        mp.terminate()
        mp.wait(10)
    assert seen == {1, 2, 3, 4}, "".join(out)[-2000:]
