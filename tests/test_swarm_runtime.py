"""Integration tests of the swarm runtime: real processes (a world and one per agent) over Zenoh on
loopback. Each test is bounded in time and ends every process it starts."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from rotorswarm.formation.case import grid_start
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.launch import SwarmProcesses, free_base_port, number_along_shape
from rotorswarm.swarm.messages import SCHEMA_VERSION, Kind, encode
from rotorswarm.swarm.node import case_of
from rotorswarm.swarm.operator import Operator, next_command_seq, shape_command
from rotorswarm.swarm.transport import key
from rotorswarm.swarm.world import swarm_metrics

CIRCLE = {"type": "circle", "center": [0, 0], "radius": 1.2}
# The fault tests in real time run the agents at 50 Hz (the law's own rate): seven processes at 100 Hz need
# more than a slow 2-core machine has (measured: 30-40 % missed deadlines, at the session start's code too),
# and these tests are about faults, not the rate; the lock-step test keeps 100 Hz.
RT_HZ = 50.0


def _config(n: int = 6, **kw) -> SwarmConfig:
    start = number_along_shape(CIRCLE, grid_start(n, 1.0))
    args = dict(n=n, shape=CIRCLE, altitude=1.0, start=start.tolist(), base_port=free_base_port(n))
    args.update(kw)
    return SwarmConfig(**args)


@pytest.fixture
def swarm_factory(tmp_path):
    started: list[SwarmProcesses] = []

    def make(cfg: SwarmConfig, name: str = "run") -> SwarmProcesses:
        sw = SwarmProcesses(cfg, tmp_path / name)
        started.append(sw)
        return sw

    yield make
    for sw in started:  # whatever happened, no process outlives the test
        sw.stop(grace=3.0)
        assert not sw.alive()


def _wait_started(sw: SwarmProcesses, timeout: float = 60.0) -> None:
    log = sw.run / "logs" / "world.log"
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if log.exists() and "started:" in log.read_text():
            return
        assert sw.procs["world"].poll() is None, (sw.run / "logs" / "world.out").read_text()
        time.sleep(0.05)
    raise TimeoutError("the world did not start")


def _wait_logged(sw: SwarmProcesses, name: str, text: str, timeout: float = 60.0) -> None:
    log = sw.run / "logs" / f"{name}.log"
    end = time.monotonic() + timeout
    while not (log.exists() and text in log.read_text()):
        assert time.monotonic() < end and sw.procs[name].poll() is None, (sw.run / "logs" / f"{name}.out").read_text()
        time.sleep(0.05)


# A world whose record has not advanced for this long is stuck (longer than the roll call, ROLL_CALL_S = 60 s).
STALL_S = 90.0


def _finish(sw: SwarmProcesses, timeout: float) -> tuple[dict, dict]:
    """Wait for the world to end the run, stop every process, and read what they wrote. ``timeout`` is the
    budget of an idle machine: a world that is still advancing is waited for past it (``wait_world``'s
    ``stall_s``), so the budget follows the measured pace of the run, not a guess of the machine's load."""
    assert sw.wait_world(timeout, stall_s=STALL_S) == 0
    sw.stop()
    res = sw.results()
    return res, res["world"]


def _world_log(sw: SwarmProcesses) -> dict[str, np.ndarray]:
    data = pq.read_table(sw.run / "world.parquet")
    n = sw.cfg.n
    pos = np.stack([np.column_stack([data[f"position_{a}_{i}"].to_numpy() for a in "xyz"]) for i in range(n)], axis=1)
    return {"t": data["t"].to_numpy(), "position": pos}


def test_a_secure_swarm_flies_over_mutual_tls_with_access_control(swarm_factory, tmp_path):
    """Security on (swarm/security.py): the world, 3 agents and the operator talk only over mutual-TLS links
    with Zenoh's access control; the formation forms in lock-step as without it, and the operator's
    command (put on its own key with its own certificate) reaches every agent."""
    from rotorswarm.swarm.security import make_swarm_keys

    keys = tmp_path / "keys"
    cfg = _config(3, lockstep=True, duration=8.0, security=True, keys=str(keys))
    make_swarm_keys(cfg, keys)
    assert cfg.endpoint("world").startswith("tls/")
    sw = swarm_factory(cfg)
    for i in range(cfg.n):
        sw.start_agent(i)
    for i in range(cfg.n):
        _wait_logged(sw, f"agent-{i}", f"agent {i} up")
    sw._spawn("world", ["world"])
    _wait_started(sw)
    op = Operator(cfg)
    try:
        accepted = lambda o: sum(e.get("event") == "accepted" for e in o.events) >= cfg.n  # noqa: E731
        for _ in range(10):  # the operator's links may come up a little after it starts: resend
            op.send(shape_command(next_command_seq(), CIRCLE, 1.0))
            if op.wait_for(accepted, 3.0):
                break
        assert accepted(op), op.events
    finally:
        op.close()
    res, world = _finish(sw, 180)
    assert world["shape_error_m"] < 0.05 and world["balance_error"] < 0.03, world
    assert all(res[f"agent-{i}"]["reason"] == "the world ended the run" for i in range(cfg.n))
    # A finished record: one log file, the full summary and the marker; no parts left over.
    assert world["complete"] is True and (sw.run / "COMPLETE").exists()
    assert (sw.run / "world.parquet").exists() and not (sw.run / "world.parts").exists()


def test_six_agent_processes_fly_the_single_process_formation(swarm_factory):
    """7 processes in lock-step end within 5 cm of the single-process run; along the way they refuse
    malformed operator commands and control-path messages, and a second agent with a taken id, and none
    of it changes the flight."""
    from rotorswarm.sim.formation import build_formation

    cfg = _config(lockstep=True, duration=10.0)
    sw = swarm_factory(cfg)
    for i in range(cfg.n):
        sw.start_agent(i)
    # A second process with id 3, refused before the world starts: however fast the lock-step run goes,
    # agent 3 is still there to be collided with.
    _wait_logged(sw, "agent-3", "agent 3 up")
    dup = sw._spawn("agent-3-second", ["agent", "--id", "3"])
    assert dup.wait(60) == 2
    sw._spawn("world", ["world"])
    _wait_started(sw)
    op = Operator(cfg)
    try:
        time.sleep(1.0)
        bad_commands = [
            b"{not json",
            json.dumps({"v": 99, "seq": 1, "type": "shape"}),
            json.dumps(shape_command(2, {"type": "circle", "center": [4.6, 0], "radius": 1.0})),  # geofence
            json.dumps(shape_command(3, {"type": "circle", "center": [0, 0], "radius": 0.3})),  # capacity
        ]
        for c in bad_commands:
            op.send(c, check=False)
        good = np.array([0.0, 0, 0, 0, 0, 0, 1, 0])
        bad_version = bytearray(encode(Kind.STATE, 1, 10**6, 99.0, time.time(), 1, good))
        bad_version[2] = SCHEMA_VERSION + 1
        corrupted = bytearray(encode(Kind.STATE, 1, 10**6, 99.0, time.time(), 1, good))
        corrupted[40] ^= 0x55
        for data in (
            bytes(bad_version),
            bytes(corrupted),
            encode(Kind.STATE, 1, 10**6, 99.0, time.time(), 1, good)[:25],  # truncated
            encode(Kind.STATE, 40, 1, 99.0, time.time(), 1, good),  # unknown agent id
        ):
            op.session.put(key(cfg.name, "state", 1), data)
        op.session.put(key(cfg.name, "motor", 7), encode(Kind.MOTOR, 7, 1, 0.0, time.time(), 1, np.ones(6)))
        assert op.wait_for(lambda o: sum(e.get("event") == "refused" for e in o.events) >= 4 * cfg.n, 20)
    finally:
        op.close()
    res, world = _finish(sw, 180)

    case = case_of(cfg)
    single = build_formation(case).run(cfg.duration)
    P = np.array(world["final_position"])
    Q = single.log["position"][-1]
    gap = np.linalg.norm(P - Q, axis=1)
    assert gap.max() < 0.05, gap
    assert world["shape_error_m"] < 0.05 and world["balance_error"] < 0.03
    # Every rejection was logged with its reason, and every agent flew to the end.
    why = " | ".join(k for i in (0, 2) for k in res[f"agent-{i}"]["rejected"])
    for reason in ("schema version", "checksum", "truncated", "unknown agent id 40"):
        assert reason in why, why
    assert "unknown agent id 7" in " ".join(world["rejected"])
    assert all(res[f"agent-{i}"]["reason"] == "the world ended the run" for i in range(cfg.n))
    assert "already running" in (sw.run / "logs" / "agent-3-second.out").read_text()


def test_shape_changes_keep_every_vehicle_apart(swarm_factory):
    """A mission in lock-step (every agent takes each shape at the same instant): the circle moved 2.3 m,
    then a triangle, a free curve and a sphere. Each switch reorders the agents along the new shape, and
    the collision filter sees every vehicle, not only the ring neighbours: no two vehicles come closer than
    min_separation − 5 cm at any sample, and each shape is formed (#20 item 4)."""
    from rotorswarm.formation.metrics import min_separation

    a = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    schedule = [
        {"t": 6.0, "shape": {**CIRCLE, "center": [2.3, 0]}},
        {"t": 14.0, "shape": {"type": "polygon", "vertices": [[0, 1.6], [-1.386, -0.8], [1.386, -0.8]]}},
        {
            "t": 22.0,
            "shape": {"type": "curve", "points": np.column_stack([1.8 * np.cos(a), 1.1 * np.sin(a)]).round(4).tolist()},
        },
        {"t": 30.0, "shape": {"type": "sphere", "center": [0, 0, 2.0], "radius": 1.2}},
    ]
    cfg = _config(lockstep=True, duration=40.0, schedule=schedule, control_hz=RT_HZ)
    sw = swarm_factory(cfg)
    sw.start()
    res, world = _finish(sw, 300)
    log = _world_log(sw)
    assert [s["t"] for s in world["shapes"]] == pytest.approx([0.0] + [e["t"] for e in schedule], abs=0.02)
    assert all(res[f"agent-{i}"]["reason"] == "the world ended the run" for i in range(cfg.n)), res
    sep = min_separation(log["position"][log["t"] > 1.0])  # after take-off from the 1 m start grid
    assert sep >= cfg.min_separation - 0.05, sep
    ends = [e["t"] for e in schedule] + [cfg.duration]
    for k, entry in enumerate([{"shape": CIRCLE}, *schedule]):  # each shape formed before the next
        alt = None if entry["shape"]["type"] == "sphere" else cfg.altitude
        m = swarm_metrics(cfg, log, np.ones(cfg.n, bool), entry["shape"], alt, until=ends[k])
        assert m["shape_error_m"] < 0.1, (k, m)


def test_a_killed_agent_is_skipped_and_a_restarted_one_rejoins(swarm_factory):
    cfg = _config(duration=58.0, control_hz=RT_HZ)
    sw = swarm_factory(cfg)
    sw.start()
    _wait_started(sw)
    time.sleep(7.0)
    sw.kill("agent-2")
    time.sleep(10.0)  # its vehicle lands (autopilot: hold, then a descent) and the five rebalance
    sw.start_agent(2)  # a busy machine takes many seconds to start a process beside a running swarm
    res, world = _finish(sw, 60)
    events = {e["event"]: e for e in world["events"] if e["vehicle"] == 2}
    assert "took off" in events, world["events"]
    assert events["landed"]["t"] < events["took off"]["t"], world["events"]
    t_landed, t_back = events["landed"]["t"], events["took off"]["t"]
    log = _world_log(sw)
    # The other five rebalance into an equidistant pentagon before agent 2 comes back...
    five = np.array([True, True, False, True, True, True])
    pent = swarm_metrics(cfg, log, five, since=t_landed, until=t_back - 0.2)
    assert pent["shape_error_m"] < 0.05 and pent["balance_error"] < 0.03, pent
    # ...its neighbours noticed within 0.5 s of its last message...
    for j in (1, 3):
        lost = [c for c in res[f"agent-{j}"]["ring_changes"] if c.get("lost") == 2]
        assert lost and lost[0]["detected_after_s"] < 0.5, res[f"agent-{j}"]["ring_changes"]
    # ...and after the restart all six are back in an equidistant hexagon.
    assert world["flying"] == list(range(6))
    assert world["shape_error_m"] < 0.05 and world["balance_error"] < 0.03, world
    assert res["agent-1"]["ring_changes"][-1]["ring"] == [0, 2]


def test_the_formation_converges_with_20_percent_loss_and_50_to_150_ms_delay(swarm_factory):
    """...and the operator switches it to a triangle in flight."""
    cfg = _config(duration=38.0, loss=0.2, delay=(0.05, 0.15), control_hz=RT_HZ)  # ~26 s for the triangle
    sw = swarm_factory(cfg)
    sw.start()
    _wait_started(sw)
    time.sleep(12.0)
    op = Operator(cfg)
    tri = {"type": "polygon", "vertices": [[0, 1.6], [-1.386, -0.8], [1.386, -0.8]]}
    try:
        time.sleep(0.5)
        op.send(shape_command(1, tri, 1.2))
        assert op.wait_for(lambda o: sum(e.get("event") == "accepted" for e in o.events) == cfg.n, 10)
    finally:
        op.close()
    res, world = _finish(sw, 60)
    log = _world_log(sw)
    t_switch = world["shapes"][-1]["t"]
    circle = swarm_metrics(cfg, log, np.ones(6, bool), until=t_switch)
    assert circle["converged_at_s"] is not None and circle["shape_error_m"] < 0.05, circle
    # On failure, say how long the triangle took and how the agents kept time (a slow CI run once converged
    # only in the last 2 s, 17 s after the switch; here it takes about 7 s, idle or beside 2 CPU hogs).
    timing = {k: world.get(k) for k in ("converged_at_s", "shape_error_m", "balance_error", "late_ticks")}
    timing.update(t_switch=t_switch, late_commands=world.get("late_commands"))
    timing.update(ring_changes={i: len(res[f"agent-{i}"]["ring_changes"]) for i in range(6)})
    assert world["shapes"][-1]["shape"] == tri and world["converged_at_s"] is not None, timing
    assert world["shape_error_m"] < 0.05 and world["balance_error"] < 0.03, timing
    dropped = sum(res[f"agent-{i}"]["dropped_by_injection"] for i in range(6))
    got = sum(res[f"agent-{i}"]["neighbour_messages"] for i in range(6))
    assert 0.17 < dropped / got < 0.23
    assert min(res[f"agent-{i}"]["neighbour_age_ms"]["p50"] for i in range(6)) > 50.0


def test_agents_in_any_id_order_reach_equal_spacing_on_an_ellipse(swarm_factory):
    """Ids that do not follow the shape (a start written by hand, not numbered by ``swarm up``): the ring of
    ids winds round the ellipse, and the order repair (each agent's neighbours taken along the curve) still
    spaces all six evenly."""
    from rotorswarm.formation.balancing import arc_positions, cycle_order, ring_in_order

    a = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    ellipse = {"type": "curve", "points": np.column_stack([1.8 * np.cos(a), 1.1 * np.sin(a)]).round(4).tolist()}
    start = number_along_shape(ellipse, grid_start(6, 1.0))[[0, 3, 1, 4, 2, 5]]  # ids 0, 2, 4, 1, 3, 5 along it
    cfg = SwarmConfig(
        n=6,
        shape=ellipse,
        altitude=1.0,
        start=start.tolist(),
        base_port=free_base_port(6),
        duration=24.0,  # converges at about 4.4 s, idle or beside 2 CPU hogs
        control_hz=RT_HZ,
    )
    shape = cfg.target()
    s, length = arc_positions(shape, start)
    assert not ring_in_order(length, s, np.arange(6))  # the ring of ids is out of order along the shape
    sw = swarm_factory(cfg)
    sw.start()
    _, world = _finish(sw, 180)
    summary = {k: world.get(k) for k in ("converged_at_s", "shape_error_m", "balance_error")}
    assert world["shape_error_m"] < 0.05 and world["balance_error"] < 0.03, summary
    P = np.array(world["final_position"])
    s, length = arc_positions(shape, P)
    gaps = np.diff(np.sort(s), append=np.sort(s)[0] + length)
    assert gaps.min() > 0.5 * gaps.mean(), gaps
    assert list(cycle_order(shape, P)) != list(range(6))  # the agents did not have to re-sort themselves


def test_agents_hold_then_land_when_the_world_goes_silent(swarm_factory):
    cfg = _config(n=3, duration=60.0)
    sw = swarm_factory(cfg)
    sw.start()
    _wait_started(sw)
    time.sleep(2.0)
    sw.kill("world")  # SIGKILL: no goodbye on the control key
    t0 = time.monotonic()
    for i in range(3):
        assert sw.procs[f"agent-{i}"].wait(15) == 0
    took = time.monotonic() - t0
    res = sw.results()
    for i in range(3):
        assert res[f"agent-{i}"]["mode"] == "landed"
        assert "no sensor data" in res[f"agent-{i}"]["reason"]
        text = Path(sw.run / "logs" / f"agent-{i}.log").read_text()
        assert text.index("holding") < text.index("landing")
    assert cfg.sensor_timeout + cfg.hold_time < took < 10.0
    # The world's record survives its kill -9: the parts of its log up to a second before, and a partial
    # summary that says the record is incomplete (swarm up reports it as a problem).
    from rotorswarm.sim.chunks import read_log
    from rotorswarm.swarm.launch import run_problems

    t = read_log(sw.run, "world")["t"].to_numpy()
    assert len(t) and t[0] == 0.0 and t[-1] > 0.5 and np.all(np.diff(t) > 0)
    world = res["world"]
    assert world["complete"] is False and world["logged_until_s"] >= t[-1] - 1e-9
    assert any("did not finish its record" in p for p in run_problems(cfg, world))
    assert not (sw.run / "COMPLETE").exists()


def _cli_swarm_up(run: Path):
    """``rotorswarm swarm up`` of 3 agents for 60 s in a subprocess, returned once its world has started."""
    import subprocess
    import sys

    cmd = [
        sys.executable,
        "-m",
        "rotorswarm.cli",
        "swarm",
        "up",
        "--agents",
        "3",
        "--duration",
        "60",
        "--run",
        str(run),
    ]
    up = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    end = time.monotonic() + 60
    log = run / "logs" / "world.log"
    while not (log.exists() and "started:" in log.read_text()):
        if time.monotonic() > end or up.poll() is not None:
            up.kill()
            raise AssertionError("swarm up did not start its world")
        time.sleep(0.1)
    return up


def test_swarm_up_and_swarm_down_from_the_command_line(tmp_path):
    import subprocess
    import sys

    run = tmp_path / "cli"
    up = _cli_swarm_up(run)
    try:
        time.sleep(1.0)
        pids = json.loads((run / "pids.json").read_text())
        assert sorted(pids) == ["agent-0", "agent-1", "agent-2", "world"]
        down = subprocess.run(
            [sys.executable, "-m", "rotorswarm.cli", "swarm", "down", "--run", str(run)], capture_output=True, text=True
        )
        assert down.returncode == 0 and "stopped 4 processes" in down.stdout
        out, _ = up.communicate(timeout=30)
    finally:
        if up.poll() is None:
            up.kill()
    assert up.returncode == 0, out
    assert "agent-2" in out and "missed deadlines" in out
    for pid in pids.values():
        assert not Path(f"/proc/{pid}").exists() or "Z" in Path(f"/proc/{pid}/stat").read_text().split()[2]
    for i in range(3):
        assert json.loads((run / f"agent-{i}.json").read_text())["steps"] > 0


def test_swarm_up_lets_its_agents_land_when_the_world_is_killed(tmp_path):
    """kill -9 of the world: `swarm up` does not stop the agents mid-air; they hold, land and exit by
    themselves, and it exits 1 saying the world's record is unfinished."""
    import os
    import signal

    run = tmp_path / "cli"
    up = _cli_swarm_up(run)
    try:
        time.sleep(2.5)
        os.kill(json.loads((run / "pids.json").read_text())["world"], signal.SIGKILL)
        out, _ = up.communicate(timeout=60)
    finally:
        if up.poll() is None:
            up.kill()
    assert up.returncode == 1, out
    assert "did not finish its record" in out, out
    for i in range(3):
        agent = json.loads((run / f"agent-{i}.json").read_text())
        assert agent["mode"] == "landed" and "no sensor data" in agent["reason"], agent


def test_the_web_page_backend_drives_a_running_swarm(swarm_factory):
    """The draw-and-fly server's swarm backend: it sees the world's vehicles, its shape switch is flown by
    the agents and converges, a shape outside the geofence is refused before it is sent, and stop lands."""
    from rotorswarm.errors import ConfigError
    from rotorswarm.web.live import SwarmFormation

    cfg = _config(4, duration=40.0)
    sw = swarm_factory(cfg)
    sw.start()
    _wait_started(sw)
    live = SwarmFormation(cfg)
    try:

        def wait(pred, timeout):
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                s = live.state(with_outline=False)
                if pred(s):
                    return s
                time.sleep(0.1)
            raise AssertionError(f"timed out: {live.state(with_outline=False)}")

        s = wait(lambda s: s["n"] == 4 and s["converged"], 30.0)
        assert s["backend"] == "swarm" and set(s["status"]) == {"flying"}
        square = {"type": "polygon", "vertices": [[1.5, 1.5], [-1.5, 1.5], [-1.5, -1.5], [1.5, -1.5]]}
        with pytest.raises(ConfigError, match="flight area"):
            live.set_shape({"type": "circle", "center": [4.5, 0.0], "radius": 1.0}, 1.0)
        live.set_shape(square, 1.4)
        s = wait(lambda s: s["measured_against"] == s["shape_version"] and s["converged"], 30.0)
        z = np.array(s["positions"])[:, 2]
        assert np.allclose(z, 1.4, atol=0.05) and s["min_separation_m"] > 0.6
        live.stop()  # the operator's land command
        wait(lambda s: set(s["status"]) <= {"landing", "landed", "silent"} or not s["running"], 15.0)
    finally:
        live.close()
