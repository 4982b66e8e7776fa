"""Stalls (SIGSTOP) of one agent for 0.3 s and 1.0 s and of the world for 0.6 s, in a real-time 6-agent swarm (issue
#20, "Must show"; the measured table is benchmarks/fault_injection.py's, in docs/reliability.md).

Each test flies 6 agent processes and a world at 50 Hz (as the runtime's real-time fault tests), stops one
process once the circle has formed, lets it go on, and judges the world's record. The bounds on the
formation have margins for a busy 2-core machine; the tilt bound is the issue's (35°). Every process
started is ended by the ``swarm_factory`` fixture, whatever happens."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pyarrow.parquet as pq
import pytest

from rotorswarm.formation.case import grid_start
from rotorswarm.formation.metrics import min_separation
from rotorswarm.swarm.launch import number_along_shape
from test_swarm_runtime import RT_HZ, _config, _finish, _wait_started, swarm_factory  # noqa: F401 (a fixture)

TILT_BOUND_DEG = 35.0  # issue #20: no vehicle tilts past 35°
HOLD_LEVEL_DEG = 10.0  # the autopilot's hold is level (tests/test_autopilot.py bounds it at 10° on the plant)
FAULT_WALL_S = 8.0  # wall s after the start before the fault: the circle is within a few cm by 4-6 s
# Margins for a busy machine: the runtime's own bounds are 5 cm and 3 % (formation/metrics.py).
SHAPE_BOUND_M = 0.08
BALANCE_BOUND = 0.05


def _record(sw) -> dict[str, np.ndarray]:
    data = pq.read_table(sw.run / "world.parquet")
    n = sw.cfg.n
    pos = np.stack([np.column_stack([data[f"position_{a}_{i}"].to_numpy() for a in "xyz"]) for i in range(n)], axis=1)
    tilt = np.degrees(np.column_stack([data[f"tilt_{i}"].to_numpy() for i in range(n)]))
    return {"t": data["t"].to_numpy(), "position": pos, "tilt": tilt}


def _stall(sw, name: str, seconds: float) -> None:
    pid = sw.procs[name].pid
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(pid, signal.SIGCONT)


def _flown_safely(cfg, world, log) -> None:
    """No vehicle past the tilt bound, flipped, on the ground or lost; no two closer than min_separation − 5 cm."""
    worst = log["tilt"].max(axis=0)
    assert worst.max() < TILT_BOUND_DEG, {
        "max tilt per vehicle (deg)": worst.round(1).tolist(),
        "events": world["events"],
    }
    assert log["position"][:, :, 2].min() > 0.2, "a vehicle came down to the ground"
    assert world["flying"] == list(range(cfg.n)), world["events"]
    assert not [e for e in world["events"] if e["event"] == "landed"], world["events"]
    sep = min_separation(log["position"][log["t"] > 1.0])
    assert sep >= cfg.min_separation - 0.05, sep


@pytest.mark.parametrize(
    "stall_s, mode",
    [(0.3, "rotor_speeds"), (1.0, "rotor_speeds"), (1.0, "attitude")],
    ids=["0.3s", "1.0s", "1.0s-attitude"],
)
def test_a_stopped_agent_s_vehicle_is_held_level_by_the_autopilot_then_resumes(swarm_factory, stall_s, mode):  # noqa: F811
    """SIGSTOP of agent 2 for 0.3 s or 1.0 s: its vehicle's autopilot (in the world, on simulation time) holds
    it level from 50 ms after its last command (250 ms of its last attitude setpoint in attitude mode); past
    command_timeout (0.5 s, the 1.0 s stall) it begins its descent, and when the agent goes on it takes its
    vehicle back in the air ("resumed", no landing) through the hand-back blend. No vehicle tilts past 35°,
    none is lost or lands, and the six form the circle again."""
    cfg = _config(duration=22.0, control_hz=RT_HZ, command_mode=mode)
    sw = swarm_factory(cfg)
    sw.start()
    _wait_started(sw)
    time.sleep(FAULT_WALL_S)
    _stall(sw, "agent-2", stall_s)
    res, world = _finish(sw, 90)
    log = _record(sw)
    assert world["autopilot_instants"][2] >= 0.2 * stall_s * cfg.control_hz, world["autopilot_instants"]
    mine = [e for e in world["events"] if e["vehicle"] == 2]
    if stall_s < cfg.command_timeout:
        assert mine == [], world["events"]  # a hold only: no descent
    else:
        assert [e["event"] for e in mine] == ["descending", "resumed"], world["events"]
        t_desc, t_back = mine[0]["t"], mine[1]["t"]
        assert 0.2 < t_back - t_desc < 1.0, mine  # the stall, less the 0.5 s of hold before the descent
        # Held level by the autopilot while its agent was stopped (from command_timeout before the descent on).
        stalled = (log["t"] >= t_desc - cfg.command_timeout) & (log["t"] <= t_back)
        assert log["tilt"][stalled, 2].max() < HOLD_LEVEL_DEG, log["tilt"][stalled, 2].max()
    _flown_safely(cfg, world, log)
    assert world["shape_error_m"] < SHAPE_BOUND_M and world["balance_error"] < BALANCE_BOUND, world
    assert all(res[f"agent-{i}"]["reason"] == "the world ended the run" for i in range(cfg.n)), res


def test_a_world_stopped_for_0_6_s_lands_nobody_and_the_swarm_flies_on(swarm_factory):  # noqa: F811
    """SIGSTOP of the world for 0.6 s: its failsafe runs on simulation time, which a stopped world does not
    advance, so it lands no vehicle; the agents, without sensor data for longer than sensor_timeout, hold
    (their own failsafe) and take up flying again when the samples return, before hold_time would land them.
    The world's clock slips rather than catching up, its record has no gap, and the formation holds."""
    cfg = _config(duration=20.0, control_hz=RT_HZ)
    sw = swarm_factory(cfg)
    sw.start()
    _wait_started(sw)
    time.sleep(FAULT_WALL_S)
    _stall(sw, "world", 0.6)
    res, world = _finish(sw, 90)
    log = _record(sw)
    assert not [e for e in world["events"] if e["event"] in ("descending", "landed")], world["events"]
    assert world["late_ticks"] >= 1  # the stop happened: the world's clock slipped
    assert np.diff(log["t"]).max() < 1.5 / 100.0  # no gap in the record (logged at 100 Hz)
    held = [i for i in range(cfg.n) if "holding: no sensor data" in (sw.run / "logs" / f"agent-{i}.log").read_text()]
    assert held == list(range(cfg.n)), held  # every agent noticed the silence
    _flown_safely(cfg, world, log)
    assert world["shape_error_m"] < SHAPE_BOUND_M and world["balance_error"] < BALANCE_BOUND, world
    assert all(res[f"agent-{i}"]["reason"] == "the world ended the run" for i in range(cfg.n)), res
    assert (sw.run / "COMPLETE").exists()


def _hog(seconds: float) -> None:  # a bounded busy loop: a CPU hog that cannot outlive its time
    end = time.monotonic() + seconds
    x = 0
    while time.monotonic() < end:
        x += 1


@pytest.mark.hog
def test_sixteen_agents_fly_a_minute_beside_a_cpu_hog(swarm_factory):  # noqa: F811
    """16 agent processes and a world at 50 Hz on this 2-core machine, with a busy-loop process beside them for
    the whole flight (issue #20): no vehicle is lost (flipped, crashed, landed or left the fence), the deadlines
    missed are reported (printed: the worst agent's fraction, late commands per agent), and the vehicles hold
    their altitude and the circle although most commands are flown one or two periods late (40–60 ms from sample
    to command flown). Before the agents predicted through their commands in flight (control/prediction.py)
    and knew their motors' lag, the altitude wandered by 0.4–1 m (shape error 1.15–1.17 m) and a vehicle climbed
    out of the fence in about 2 of 3 runs; with them, measured 2026-12-25: within 8 cm, shape error 5.7 cm."""
    import multiprocessing as mp

    n, flight_s = 16, 60.0
    spec = {"type": "circle", "center": [0, 0], "radius": 0.2 * n}
    start = number_along_shape(spec, grid_start(n, 1.0, spacing=1.0))
    cfg = _config(n, shape=spec, start=start.tolist(), duration=flight_s, control_hz=RT_HZ)
    hog = mp.get_context("spawn").Process(target=_hog, args=(flight_s + 30.0,), daemon=True)
    hog.start()
    try:
        sw = swarm_factory(cfg)
        sw.start()
        _wait_started(sw, 120)
        res, world = _finish(sw, flight_s + 150)
    finally:
        hog.terminate()
        hog.join(5)
    agents = [res[f"agent-{i}"] for i in range(n) if f"agent-{i}" in res]
    missed = [a["missed_fraction"] for a in agents]
    print(
        f"16 agents beside a CPU hog: worst agent missed {100 * max(missed):.2f} % of its deadlines "
        f"(median {100 * float(np.median(missed)):.2f} %); late commands per agent {world.get('late_commands')}; "
        f"world late ticks {world.get('late_ticks')}; shape {world.get('shape_error_m')} m; events {world['events']}"
    )
    assert len(agents) == n
    assert world["lost"] == [], world["events"]
    assert world["flying"] == list(range(n)), world["events"]
    assert not [e for e in world["events"] if e["event"] in ("flipped", "crashed", "landed")], world["events"]
    log = _record(sw)
    assert log["tilt"].max() < 90.0 and log["position"][:, :, 2].min() > 0.2
    flying = log["t"] > 5.0
    assert np.abs(log["position"][flying, :, 2] - cfg.altitude).max() < 0.3, "a vehicle lost its altitude"
    assert world["shape_error_m"] < 0.2, world["shape_error_m"]
