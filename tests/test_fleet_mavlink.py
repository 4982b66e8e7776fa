"""The agent binary on MAVLink vehicles: positions from a motion-capture stream, PX4's offboard behaviour.

Two PX4-like MAVLink vehicles (rotorswarm's :class:`~rotorswarm.bridges.mavlink.MavlinkVehicles`, real time,
every message parsed by pymavlink's own definitions) are watched by a NatNet server (what OptiTrack Motive
streams); ``rotorswarm mocap`` reads that stream through the ``motioncapture`` library and publishes each
agent's pose; two ``rotorswarm agent --vehicle mavlink:…`` processes fly their vehicles offboard in formation.
Then agent 1 is killed: its vehicle's autopilot holds (offboard lost) and lands by itself; at the end of the run
agent 0 lands its vehicle.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from rotorswarm.bridges.mavlink import MavlinkConfig, MavlinkVehicles
from rotorswarm.sensing.natnet import NatNetServer
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.launch import SwarmProcesses, free_base_port
from rotorswarm.vehicle.airframe import DEFAULT_SWARM_AIRFRAME, load_airframe

pytestmark = [pytest.mark.serial]

RADIUS, ALTITUDE = 0.8, 1.0
STARTS = np.array([[RADIUS, 0.0, 0.0], [-RADIUS, 0.0, 0.0]])
KILL_AFTER_S = 16.0  # wall seconds after the start: the formation is flown by then
DURATION_S = 24.0


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Capture(threading.Thread):
    """The lab's motion capture: every vehicle's true pose, streamed over NatNet at 100 Hz, and recorded."""

    def __init__(self, vehicles: list[MavlinkVehicles], server: NatNetServer) -> None:
        super().__init__(daemon=True)
        self.vehicles, self.server = vehicles, server
        self.stop = threading.Event()
        self.log: list[tuple[float, np.ndarray]] = []

    def run(self) -> None:
        k, t0 = 0, time.monotonic()
        while not self.stop.is_set():
            poses, pos = {}, []
            for i, v in enumerate(self.vehicles):
                p, R = v.poses
                poses[f"uav{i}"] = (p[0], R[0])
                pos.append(p[0])
            self.server.publish(k, time.monotonic() - t0, poses)
            self.log.append((time.monotonic() - t0, np.array(pos)))
            k += 1
            time.sleep(max(0.0, t0 + k * 0.01 - time.monotonic()))


def test_agents_fly_mavlink_vehicles_offboard_from_mocap_and_the_autopilot_lands_a_lost_one(tmp_path):
    airframe = load_airframe(DEFAULT_SWARM_AIRFRAME)
    ports = [_free_udp_port() for _ in range(2)]
    vehicles = [
        MavlinkVehicles(airframe, STARTS[i : i + 1], MavlinkConfig(gcs=(f"127.0.0.1:{ports[i]}",), first_sysid=i + 1))
        for i in range(2)
    ]
    data_port = _free_udp_port()
    group = f"239.255.{(data_port >> 8) & 0xFF}.{data_port & 0xFF}"
    server = NatNetServer({"uav0": 1, "uav1": 2}, command_port=0, data_port=data_port, multicast_group=group)
    cfg = SwarmConfig(
        n=2,
        shape={"type": "circle", "center": [0.0, 0.0], "radius": RADIUS},
        altitude=ALTITUDE,
        start=STARTS.tolist(),
        reach=1,
        duration=DURATION_S,
        command_mode="attitude",
        airframe=DEFAULT_SWARM_AIRFRAME,
        base_port=free_base_port(2),
        vehicles={str(i): f"mavlink:udpin:127.0.0.1:{ports[i]}" for i in range(2)},
        mocap={
            "system": "optitrack",
            "host": "127.0.0.1",
            "bodies": {"uav0": 0, "uav1": 1},
            "options": {"port_command": str(server.command_port)},
        },
    )
    capture = Capture(vehicles, server)
    procs = None
    try:
        for v in vehicles:
            v.start()
        capture.start()
        procs = SwarmProcesses(cfg, tmp_path)
        assert procs.ground == "mocap"
        procs.start()
        t_start = time.monotonic()
        time.sleep(KILL_AFTER_S)
        t_kill = capture.log[-1][0]
        procs.kill("agent-1")  # SIGKILL: no land command, no goodbye; its vehicle's offboard link goes silent
        assert procs.wait_world(DURATION_S + 40.0) == 0
        assert procs.wait_agents_landed(15.0)
        time.sleep(4.0)  # agent 0's land command: its vehicle comes down at PX4's landing speed
        results = procs.results()
        print({k: results[k].get("vehicle", results[k].get("frames")) for k in results})
    finally:
        capture.stop.set()
        if procs is not None:
            procs.stop()
        for v in vehicles:
            v.stop()
        server.close()
    assert time.monotonic() - t_start > 0
    ground, a0 = results["mocap"], results["agent-0"]
    assert ground["complete"] and ground["frames"] > 10 * DURATION_S and ground["missing_at_start"] == []
    assert min(ground["published"]) > 100 and ground["refused"] == {}
    # Agent 0 flew its vehicle offboard on the stream: setpoints out, the mocap pose forwarded as vision.
    link = a0["vehicle"]
    assert link["vehicle"] == f"mavlink:udpin:127.0.0.1:{ports[0]}" and link["armed_requested"]
    assert link["counters"].get("setpoints", 0) > 500, link["counters"]
    assert vehicles[0].counters["vision"] > 500 and vehicles[0].counters["setpoints"] > 500
    assert link["fused"]["attitude"] > 0.9 * a0["steps"]  # attitude from the autopilot's telemetry
    # The formation was flown: both vehicles on the circle, opposite, at the altitude, before the kill.
    window = np.array([p for t, p in capture.log if t_kill - 3.0 <= t <= t_kill])
    assert len(window) > 100
    radius = np.linalg.norm(window[:, :, :2], axis=2)
    assert np.abs(radius - RADIUS).max() < 0.15, radius.max(axis=0)
    assert np.abs(window[:, :, 2] - ALTITUDE).max() < 0.15
    gap = np.linalg.norm(window[:, 0, :2] - window[:, 1, :2], axis=1)
    assert gap.min() > 2 * RADIUS - 0.3
    # Offboard loss on vehicle 2 (agent 1 killed): PX4's HOLD after ~0.5 s, then LAND 2 s later, disarmed on touchdown.
    ev = [(t, text) for t, _, text in vehicles[1].events]
    hold = next(t for t, text in ev if "HOLD" in text)
    land = next(t for t, text in ev if "LAND" in text and t > hold)
    assert any("disarm" in text.lower() for t, text in ev if t > land), ev
    assert 1.2 < land - hold < 3.0, ev
    st = [v.state_of(0) for v in vehicles]
    assert not st[1]["armed"] and st[1]["position"][2] < 0.05
    # Agent 0's run ended: it landed its vehicle (NAV_LAND) rather than leaving it to the failsafe.
    assert a0["vehicle"]["landing_requested"] and st[0]["position"][2] < 0.3, st[0]
