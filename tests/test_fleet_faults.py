"""Fault drills on the firmware rig (swarm/rig.py): Betaflight SITLs in lock-step, poses from the rig's NatNet
stream through ``rotorswarm mocap``, each agent on ``--vehicle betaflight:tcp:…``.

Betaflight is set up as in the lab: ``msp_override_failsafe = ON`` with the pilot's radio silent from t = 3 s,
so an agent's MSP frames are the vehicle's only RC link, and ``failsafe_procedure = AUTO-LAND`` (level, a
throttle 0.3 m/s² short of hover, disarm after 10 s). Each drill flies a circle of radius 1 m at 1 m and breaks
one thing at t ≈ 5 s:

1. a rigid body left out of the stream for 1 s: its agent holds on its IMU and rejoins, the ring re-forms;
2. one vehicle's MSP link cut: Betaflight's failsafe lands it, its agent says its link is lost and leaves the
   formation, the other three re-form;
3. one agent killed (SIGKILL): its flight controller's failsafe lands its vehicle, the others re-form;
4. the mocap process killed: every agent holds on its IMU, then falls silent, and Betaflight's failsafe lands
   every vehicle;
5. an agent in bench mode: its vehicle never arms, and every frame it would have sent is in its bench log.

No vehicle may flip or crash (a touchdown faster than 1 m/s) in any of them. The agents' failsafe runs on the
wall clock (``sensor_timeout`` 0.5 s, ``hold_time`` 1 s), the rig at about 0.3 of it with 4 vehicles.
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest

from helpers import RigProcesses, fly_rig, needs_rig, rig_config, wait_rig_time
from rotorswarm.bridges.link import Telemetry, VehicleAddress, VehicleLink
from rotorswarm.swarm.messages import sensor_body, setpoint_body
from rotorswarm.swarm.pilot import LINK_CHECK_SAMPLES, LINK_LOST_SAMPLES, Pilot

pytestmark = [pytest.mark.serial]

FAULT_AT = 5.0  # s of simulated time: the formation is up (converged at ≈ 2.5 s), the radio silent (3 s)
CRASH_SPEED_M_S = 1.0  # the world's "crashed" (swarm/world.py)
ON_GROUND_M = 0.05


def _stamp(line: str) -> float:
    """The wall time (s of the day) of a process's log line ``HH:MM:SS.mmm …``."""
    t = datetime.strptime(line[:12], "%H:%M:%S.%f")
    return t.hour * 3600 + t.minute * 60 + t.second + t.microsecond * 1e-6


def log_lines(run: Path, name: str, pattern: str) -> list[tuple[float, str]]:
    """The lines of ``<run>/logs/<name>.log`` matching ``pattern``, with their wall times."""
    text = (run / "logs" / f"{name}.log").read_text()
    return [(_stamp(ln), ln[13:]) for ln in text.splitlines() if re.search(pattern, ln)]


def first(run: Path, name: str, pattern: str, after: float = 0.0) -> float:
    """The wall time of the first line of ``name``'s log matching ``pattern`` from wall time ``after`` on (a
    stall of the lock-step on a busy machine may make an agent hold before the drill, for a sample)."""
    got = [t for t, _ in log_lines(run, name, pattern) if t >= after]
    assert got, f"no {pattern!r} in {name}.log after {after}"
    return got[0]


def no_flip_no_crash(world: dict) -> None:
    """No vehicle flipped, crashed or left (the world's events), none touched down at 1 m/s or faster."""
    bad = [e for e in world["events"] if e["event"] in ("flipped", "crashed", "left the flight area")]
    assert not bad and world["lost"] == [], bad
    assert max(world["impact_speed_m_s"]) < CRASH_SPEED_M_S, world["impact_speed_m_s"]


def fly_killing(cfg, run: Path, name: str):
    """Fly the rig and SIGKILL process ``name`` once the world has logged ``FAULT_AT`` − 0.3 s (the parts trail the
    flight by ~0.3 s): (results, log, wall seconds, the time logged at the kill)."""
    killed_at: list[float] = []

    def kill(procs: RigProcesses) -> None:
        killed_at.append(wait_rig_time(run, FAULT_AT - 0.3))
        procs.kill(name)

    res, log, wall = fly_rig(cfg, run, during=kill)
    return res, log, wall, killed_at[0]


def one_landed_the_others_re_formed(world: dict, log: dict[str, np.ndarray], since: float) -> tuple[float, float]:
    """Vehicle 1 landed softly by its flight controller within 5 s of ``since``, the others never came down and
    re-formed the circle (5 cm, 6 % with 4–5 s left) within 6 s: (its touchdown time, the re-formed time)."""
    down = landed_at(log, 1, since)
    impact = world["impact_speed_m_s"]
    assert 0.0 < impact[1] < CRASH_SPEED_M_S and down < since + 5.0, (impact, down)
    assert [impact[i] for i in (0, 2, 3)] == [0.0] * 3
    assert (log["position"][-1, [0, 2, 3], 2] > 0.9).all()
    assert world["flying"] == [0, 2, 3] and world["shape_error_m"] < 0.05 and world["balance_error"] < 0.06, world
    again = re_formed_at(log, [0, 2, 3], since)
    assert again < since + 6.0, again
    return down, again


def landed_at(log: dict[str, np.ndarray], i: int, after: float) -> float:
    """When vehicle ``i`` came down below ON_GROUND_M after ``after`` (s); it must stay down to the end."""
    z, t = log["position"][:, i, 2], log["t"]
    down = np.flatnonzero((t > after) & (z < ON_GROUND_M))
    assert len(down) and (z[down[0] :] < ON_GROUND_M).all(), f"vehicle {i} not on the ground at the end"
    return float(t[down[0]])


def ring_balance(log: dict[str, np.ndarray], ids: list[int]) -> np.ndarray:
    """At each logged instant: how far the largest gap between vehicles ``ids`` along the circle (their angles
    about its centre, the origin) is off the even one, relative to it."""
    p = log["position"][:, ids, :2]
    a = np.sort(np.arctan2(p[..., 1], p[..., 0]) % (2 * np.pi), axis=1)
    gaps = np.diff(np.concatenate([a, a[:, :1] + 2 * np.pi], axis=1), axis=1)
    even = 2 * np.pi / len(ids)
    return np.abs(gaps - even).max(axis=1) / even


def re_formed_at(log: dict[str, np.ndarray], ids: list[int], after: float, tol: float = 0.1) -> float:
    """The time from which, after ``after``, the ring of ``ids`` stays within ``tol`` of even gaps (NaN: never)."""
    t, err = log["t"], ring_balance(log, ids)
    bad = np.flatnonzero((t >= after) & (err >= tol))
    k = bad[-1] + 1 if len(bad) else int(np.searchsorted(t, after))
    return float(t[k]) if k < len(t) else float("nan")


def _report(name: str, **numbers) -> None:
    """Print a drill's numbers (``pytest -s``), rounded."""
    print(f"{name}: " + json.dumps(numbers, default=lambda x: round(float(x), 3)))


# -- 1. a rigid body lost for 1 s -----------------------------------------------------------------------------
@needs_rig
def test_a_rigid_body_lost_for_a_second_its_agent_holds_and_rejoins_and_the_ring_re_forms(tmp_path):
    cfg = rig_config(n=4, duration=12.0, seed=3, faults=[{"t": FAULT_AT, "lose_body": 2, "for_s": 1.0}])
    assert (cfg.sensor_timeout, cfg.hold_time) == (0.5, 1.0)  # the rig's failsafe (rig_fields), wall time
    res, log, wall = fly_rig(cfg, tmp_path)
    world, ground, agent = res["world"], res["mocap"], res["agent-2"]
    no_flip_no_crash(world)
    assert max(world["impact_speed_m_s"]) == 0.0  # no vehicle came down
    # The mocap process: uav2 lost after its dropout time, found again when the rig streams it again.
    events = [(e["event"], e["vehicle"]) for e in ground["events"]]
    assert events == [("lost rigid body", 2), ("found rigid body", 2)], ground["events"]
    lost_t, found_t = (e["t"] for e in ground["events"])
    assert FAULT_AT < lost_t <= FAULT_AT + 0.15 and FAULT_AT + 1.0 - 1e-6 <= found_t < FAULT_AT + 1.1
    # Its agent: held (no sample for sensor_timeout), held its vehicle level on its IMU, rejoined on the return.
    left = first(tmp_path, "world", "body left out")
    holding = first(tmp_path, "agent-2", "holding: no sensor data", after=left)
    rejoined = first(tmp_path, "agent-2", "rejoined", after=left)
    found = first(tmp_path, "mocap", "found rigid body")
    # The agent's failsafe counts on the wall clock from its last sample (the rig's known gap, docs/fleet.md), and
    # on a loaded machine that sample can come well before the fault's instant: in a CI run of 2026-12-25 the
    # last pose reached agent 2 0.22 s before the instant, so it held 0.29 s after it. So the hold is judged by
    # its cause (the sensor timeout, in its log line) and bounded above; it cannot come before the fault.
    assert log_lines(tmp_path, "agent-2", f"no sensor data for {cfg.sensor_timeout:.2f} s"), "held for another cause"
    assert 0.0 <= holding - left < cfg.sensor_timeout + 1.0
    assert found - 0.05 <= rejoined < found + 1.0  # (the mocap logs its event after it published the pose)
    assert agent["vehicle"]["fused"].get("held level", 0) > 0 and agent["mode"] == "flying"
    assert agent["reason"] == "the world ended the run"
    # The vehicle held its place meanwhile (Betaflight on its own attitude, the last hover thrust).
    k0 = np.searchsorted(log["t"], FAULT_AT)
    span = (log["t"] >= FAULT_AT) & (log["t"] <= found_t + 0.5)
    drift = np.linalg.norm(log["position"][span, 2] - log["position"][k0, 2], axis=1).max()
    assert drift < 0.15, drift
    # The ring re-formed: the circle within 5 cm and 3 % of balance over the last 2 s, all four flying.
    circle = world["phases"][0]
    assert circle["flying"] == [0, 1, 2, 3], circle
    assert circle["shape_error_m"] < 0.05 and circle["balance_error"] < 0.03 and circle["converged"], circle
    again = re_formed_at(log, [0, 1, 2, 3], found_t)
    assert again < found_t + 4.0, again
    _report(
        "body lost",
        wall_s=wall,
        lost_t=lost_t,
        found_t=found_t,
        holding_after_wall_s=holding - left,
        rejoined_after_found_wall_s=rejoined - found,
        held_level_frames=agent["vehicle"]["fused"]["held level"],
        drift_m=drift,
        gaps_even_within_10pct_from_s=again,
        converged_at_s=circle["converged_at_s"],
        shape_error_m=circle["shape_error_m"],
        balance_error=circle["balance_error"],
    )


# -- 2. an MSP link cut mid-flight ------------------------------------------------------------------------------
@needs_rig
def test_an_msp_link_cut_mid_flight_betaflight_lands_that_vehicle_and_the_others_re_form(tmp_path):
    cfg = rig_config(n=4, duration=12.0, seed=3, faults=[{"t": FAULT_AT, "cut_msp": 1}])
    res, log, wall = fly_rig(cfg, tmp_path)
    world, agent = res["world"], res["agent-1"]
    assert [(e["event"], e["vehicle"]) for e in world["events"]] == [("MSP link cut", 1)], world["events"]
    no_flip_no_crash(world)
    # Betaflight's own failsafe (RXLOSS → AUTO-LAND) brought vehicle 1 down, softly; the other three flew on and
    # re-formed on the circle.
    down, again = one_landed_the_others_re_formed(world, log, FAULT_AT)
    # Its agent knew: its link lost (the connection closed), it left the formation and ended.
    v = agent["vehicle"]
    assert "connection lost" in v["link_lost"], v
    assert any("connection lost" in line for line in v["check"]), v["check"]
    assert agent["reason"].startswith("vehicle link lost"), agent["reason"]
    lost_wall = first(tmp_path, "agent-1", "vehicle link lost") - first(tmp_path, "world", "MSP link cut")
    _report(
        "MSP cut",
        gaps_even_within_10pct_from_s=again,
        wall_s=wall,
        landed_at_s=down,
        touchdown_m_s=world["impact_speed_m_s"][1],
        link_lost_after_wall_s=lost_wall,
        shape_error_m=world["shape_error_m"],
        balance_error=world["balance_error"],
        converged_at_s=world["converged_at_s"],
    )


# -- 3. one agent killed ---------------------------------------------------------------------------------------
@needs_rig
def test_a_killed_agent_s_vehicle_is_landed_by_its_flight_controller_and_the_others_re_form(tmp_path):
    cfg = rig_config(n=4, duration=12.0, seed=3)
    res, log, wall, killed_at = fly_killing(cfg, tmp_path, "agent-1")
    world = res["world"]
    assert "agent-1" not in res  # killed: no summary
    no_flip_no_crash(world)
    heard = [c for c in res["agent-0"]["ring_changes"] if c.get("lost") == 1]
    assert heard, res["agent-0"]["ring_changes"]
    silent_t = heard[0]["last_heard"]
    assert FAULT_AT - 1.0 < silent_t < FAULT_AT + 1.5, silent_t
    down, again = one_landed_the_others_re_formed(world, log, silent_t)
    _report(
        "agent killed",
        gaps_even_within_10pct_from_s=again,
        wall_s=wall,
        killed_at_logged_s=killed_at,
        last_heard_s=silent_t,
        landed_at_s=down,
        touchdown_m_s=world["impact_speed_m_s"][1],
        shape_error_m=world["shape_error_m"],
        balance_error=world["balance_error"],
    )


# -- 4. the mocap process killed --------------------------------------------------------------------------------
@needs_rig
def test_without_the_mocap_every_agent_holds_then_betaflight_lands_every_vehicle(tmp_path):
    cfg = rig_config(n=4, duration=12.0, seed=3)
    res, log, wall, killed_at = fly_killing(cfg, tmp_path, "mocap")
    world = res["world"]
    assert "mocap" not in res
    silent = [e for e in world["events"] if e["event"] == "mocap silent"]
    assert len(silent) == 1, world["events"]
    no_flip_no_crash(world)
    impact = world["impact_speed_m_s"]
    landed = [landed_at(log, i, FAULT_AT) for i in range(cfg.n)]
    assert all(0.0 < s < CRASH_SPEED_M_S for s in impact), impact
    for i in range(cfg.n):
        agent = res[f"agent-{i}"]
        v = agent["vehicle"]
        assert v["fused"].get("held level", 0) > 0, v["fused"]  # held level on its IMU …
        landing = first(tmp_path, f"agent-{i}", "landing: no sensor data")
        holding = max(t for t, _ in log_lines(tmp_path, f"agent-{i}", "holding: no sensor data") if t < landing)
        assert landing - holding >= cfg.hold_time - 0.05  # … for hold_time, then nothing more sent
        assert agent["reason"].startswith("no sensor data"), agent["reason"]
        assert v["telemetry"]["failsafe"] and v["telemetry"]["armed"], v["telemetry"]  # Betaflight's landing
    _report(
        "mocap killed",
        wall_s=wall,
        killed_at_logged_s=killed_at,
        world_paced_from_s=silent[0]["t"],
        landed_at_s=landed,
        touchdown_m_s=impact,
    )


# -- 5. bench mode on the rig -----------------------------------------------------------------------------------
@needs_rig
def test_an_agent_in_bench_mode_never_arms_its_vehicle_and_logs_every_frame(tmp_path):
    cfg = rig_config(n=3, duration=6.0, seed=3)
    res, log, wall = fly_rig(cfg, tmp_path, bench=[1])
    world, agent = res["world"], res["agent-1"]
    no_flip_no_crash(world)
    v = agent["vehicle"]
    assert v["bench"] and v["armed_requested"] and not v["telemetry"]["armed"], v  # Betaflight: not armed
    assert "sent MSP_SET_RAW_RC" not in v["counters"] and v["counters"]["bench arm"] == 1, v["counters"]
    assert log["position"][:, 1, 2].max() < 0.02 and world["impact_speed_m_s"][1] == 0.0
    lines = [json.loads(ln) for ln in (tmp_path / "agent-1.bench.jsonl").read_text().splitlines()]
    arms = [m for m in lines if m["what"] == "arm"]
    frames = [m for m in lines if m["what"] == "MSP_SET_RAW_RC"]
    assert len(arms) == 1 and arms[0]["channel"][1:] == [2000, 1000], arms  # ARM on AUX1 high, 2000 µs
    arm_channel, _, arm_off = arms[0]["channel"]
    assert all(m["channels"][arm_channel] == arm_off for m in frames)  # no logged frame would arm it either
    assert len(frames) == v["counters"]["bench MSP_SET_RAW_RC"] >= 0.9 * agent["steps"], (len(frames), agent["steps"])
    assert all(len(m["channels"]) == 16 and all(1000 <= c <= 2000 for c in m["channels"]) for m in frames)
    assert np.all(np.diff([m["t"] for m in frames]) >= -1e-9)  # in the order of the samples
    # The other two flew (their vehicles armed through MSP).
    assert (log["position"][-1, [0, 2], 2] > 0.9).all()
    _report("bench", wall_s=wall, frames=len(frames), steps=agent["steps"], max_z_m=log["position"][:, 1, 2].max())


# -- the pilot's lost link, without a rig ---------------------------------------------------------------------
@dataclass
class _QuietLink(VehicleLink):
    """A link that counts what it is sent, with the telemetry and the connection the test sets."""

    kind = "fake"
    tm: Telemetry | None = None
    dead: str = ""

    def open(self) -> None:
        pass

    def check(self) -> list[str]:
        return [f"{self.address}: connection lost ({self.dead})"] if self.dead else []

    def telemetry(self) -> Telemetry | None:
        return self.tm

    def send(self, t, thrust, attitude, rate, current) -> None:
        self.count("sent")

    def arm(self) -> None:
        pass

    def land(self) -> None:
        pass

    def disarm(self) -> None:
        pass

    def close(self) -> None:
        pass


def test_the_pilot_gives_up_a_link_that_closed_or_whose_telemetry_stopped_over_samples_not_a_paused_clock():
    link = _QuietLink(VehicleAddress("betaflight", "tcp:127.0.0.1:1"))
    pilot = Pilot(link, rig_config(n=3), 0, logging.getLogger("t"))
    body = sensor_body(np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), -1.0)
    for k in range(5):
        pilot.ready(body, 0.01 * k)
    assert pilot.armed_requested and pilot.lost(1.0) == ""
    link.tm = Telemetry(received=1.0, armed=True)
    assert pilot.lost(1.0) == ""
    assert pilot.lost(30.0) == ""  # a long pause (a rig waiting for the mocap): one sample is no lost link
    for k in range(LINK_LOST_SAMPLES - 2):
        assert pilot.lost(30.0 + 0.01 * k) == ""
    assert pilot.lost(31.0).endswith("no telemetry for 30.0 s")  # then telemetry silent over 50 samples
    pilot = Pilot(link, rig_config(n=3), 0, logging.getLogger("t"))
    for k in range(5):
        pilot.ready(body, 0.01 * k)
    link.dead = "OSError: the flight controller closed the connection"
    assert [pilot.lost(1.0 + 0.01 * k) for k in range(LINK_CHECK_SAMPLES)][-2:] == ["", ""]
    assert "connection lost" in pilot.lost(1.1)  # a closed connection: within a few samples
    pilot.fly(1.0, setpoint_body(5.0, np.eye(3), np.zeros(3)), np.eye(3))
    pilot.hover_thrust = 5.0
    pilot.hold_level(40.0)
    assert "sent" not in link.counters  # nothing goes out on a lost link
    assert "connection lost" in pilot.summary()["link_lost"]


def test_the_pilot_holds_level_at_the_mean_vertical_thrust_of_its_recent_setpoints():
    link = _QuietLink(VehicleAddress("betaflight", "tcp:127.0.0.1:1"))
    pilot = Pilot(link, rig_config(n=3), 0, logging.getLogger("t"))
    for k in range(300):  # a loop's setpoints: ±2 % about 15.6 N from one sample to the next
        pilot.fly(0.01 * k, setpoint_body(15.6 * (1.02 if k % 2 else 0.98), np.eye(3), np.zeros(3)), np.eye(3))
    assert pilot.hover_thrust == pytest.approx(15.6, rel=0.002)
