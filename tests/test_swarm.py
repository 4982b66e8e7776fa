"""The swarm runtime's parts that need no network: wire format, inbox, ring healing, commands, config."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from rotorswarm.errors import ConfigError
from rotorswarm.formation.specs import shape_from_spec
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.messages import (
    SCHEMA_VERSION,
    Kind,
    MessageError,
    decode,
    encode,
    sensor_body,
    sensor_flown,
    split_sensor,
)
from rotorswarm.swarm.operator import parse_command, shape_command
from rotorswarm.swarm.ring import ring_neighbours
from rotorswarm.swarm.transport import Inbox


def _state(sender=1, seq=1, stamp=0.5, nonce=7, body=(1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0, 0.0), sent=0.0) -> bytes:
    return encode(Kind.STATE, sender, seq, stamp, sent, nonce, np.array(body))


def test_messages_round_trip():
    R = np.eye(3)[[1, 2, 0]]
    body = sensor_body([1, 2, 3], [4, 5, 6], R, [7, 8, 9], [0.1, 0.2, 0.3], flown=1.23)
    msg = decode(encode(Kind.SENSOR, 3, 42, 1.25, 1e9, 0xDEADBEEF, body))
    assert (
        sensor_flown(msg.body) == 1.23 and sensor_flown(sensor_body(*[np.zeros(3)] * 2, R, *[np.zeros(3)] * 2)) is None
    )
    assert (msg.kind, msg.sender, msg.seq, msg.stamp, msg.nonce) == (Kind.SENSOR, 3, 42, 1.25, 0xDEADBEEF)
    p, v, R2, w, a = split_sensor(msg.body)
    assert np.array_equal(v, [4, 5, 6]) and np.array_equal(w, [7, 8, 9])
    assert np.array_equal(R2, R) and np.array_equal(p, [1, 2, 3]) and np.array_equal(a, [0.1, 0.2, 0.3])
    assert len(encode(Kind.SENSOR, 3, 42, 1.25, 1e9, 1, body)) == 30 + 22 * 8 + 4  # compact: no JSON


@pytest.mark.parametrize(
    "mangle, reason",
    [
        (lambda b: b[:20], "truncated"),
        (lambda b: b[:-9] + b[-4:], "not a whole number"),
        (lambda b: b[:40] + bytes([b[40] ^ 0xFF]) + b[41:], "checksum"),
        (lambda b: b"XX" + b[2:], "not a rotorswarm message"),
        (lambda b: b[:2] + bytes([SCHEMA_VERSION + 1]) + b[3:], "schema version"),
        (lambda b: b[:3] + bytes([99]) + b[4:], "unknown message kind"),
        (lambda b: b[:-12] + b[-4:], "expected 8"),
    ],
)
def test_bad_messages_are_rejected_with_the_reason(mangle, reason):
    with pytest.raises(MessageError, match=reason):
        decode(mangle(_state()))


def test_non_finite_numbers_are_rejected():
    with pytest.raises(MessageError, match="non-finite"):
        decode(_state(body=(np.nan, 0, 0, 0, 0, 0, 1, 0)))


def test_inbox_keeps_the_newest_and_counts_rejections():
    seen = []
    box = Inbox(lambda m: None if m.sender < 6 else f"unknown agent id {m.sender}", on_reject=seen.append)
    box.push(_state(seq=2, stamp=0.2))
    box.push(_state(seq=1, stamp=0.1))  # overtaken: the newer one stays
    box.push(_state(sender=9))
    box.push(b"garbage")
    assert box.get(1)[0].stamp == 0.2
    assert box.rejected == {"unknown agent id 9": 1, "truncated: 7 bytes, a header and checksum need 34": 1}
    assert len(seen) == 2


def test_inbox_injects_loss_and_delay():
    now = [0.0]
    box = Inbox(loss=0.2, delay=(0.05, 0.15), seed=1, clock=lambda: now[0])
    for k in range(5000):
        box.push(_state(seq=k + 1, stamp=k * 0.02))
    assert 0.18 < box.dropped / box.received < 0.22
    assert box.get(1) is None  # nothing is visible before its delay has passed
    now[0] = 0.049
    assert box.get(1) is None
    now[0] = 0.151
    assert box.get(1) is not None and box.get(1)[0].seq > 4000


def test_ring_heals_around_a_lost_agent_within_reach():
    live = {0, 2, 3, 4, 5}
    assert ring_neighbours(1, 6, 2, live | {1}) == (0, 2)
    assert ring_neighbours(2, 6, 2, {0, 1, 3, 4, 5}) == (1, 3)
    assert ring_neighbours(1, 6, 2, {0, 3, 4, 5}) == (0, 3)  # 2 lost: 1 talks to 3 (second neighbour)
    assert ring_neighbours(3, 6, 2, {0, 1, 4, 5}) == (1, 4)
    assert ring_neighbours(1, 6, 2, {0, 4, 5}) is None  # 2 and 3 lost: nobody in reach ahead → hold
    assert ring_neighbours(1, 6, 1, {0, 3, 4, 5}) is None  # reach 1 cannot heal


def _cfg(**kw) -> SwarmConfig:
    args = dict(n=6, shape={"type": "circle", "center": [0, 0], "radius": 1.2}, start=np.zeros((6, 3)).tolist())
    args.update(kw)
    return SwarmConfig(**args)


def test_links_follow_the_communication_graph():
    cfg = _cfg()
    assert sorted(cfg.links(0)) == [1, 2, 3, 4, 5]  # a small swarm links every pair (order repair)
    big = _cfg(n=40, start=np.zeros((40, 3)).tolist())
    assert sorted(big.links(0)) == [1, 2, 38, 39]  # the ring with second neighbours, not the full mesh
    assert sorted(_cfg(n=40, start=np.zeros((40, 3)).tolist(), reach=1).links(3)) == [2, 4]
    assert big.linked(0, 38) and not big.linked(0, 3) and cfg.linked(0, 3)
    sphere = _cfg(shape={"type": "sphere", "center": [0, 0, 2], "radius": 1.0})
    assert sorted(sphere.links(0)) == [1, 2, 3, 4, 5]  # complete graph
    assert cfg.endpoint("world") == "tcp/127.0.0.1:7500" and cfg.endpoint(3) == "tcp/127.0.0.1:7504"


@pytest.mark.parametrize(
    "kw, field",
    [
        ({"n": 1}, "n"),
        ({"reach": 6}, "reach"),
        ({"loss": 1.5}, "loss"),
        ({"lockstep": True, "loss": 0.2}, "lockstep"),
        ({"start": [[0, 0, 1]]}, "start"),
        ({"shape": {"type": "circle", "center": [0, 0], "radius": 9}}, "shape"),
        ({"shape": {"type": "blob"}}, "shape.type"),
        ({"delay": (0.2, 0.1)}, "delay"),
        ({"duration": -1}, "duration"),
    ],
)
def test_bad_swarm_configs_name_the_field(kw, field):
    with pytest.raises(ConfigError) as e:
        _cfg(**kw)
    assert e.value.field == field


@pytest.mark.parametrize(
    "command, field",
    [
        (b"{not json", "command"),
        (b"\xff\xfe", "command"),
        ('{"v": 2, "seq": 1, "type": "shape"}', "command.v"),
        ('{"v": 1, "seq": -1, "type": "shape"}', "command.seq"),
        ('{"v": 1, "seq": 1, "type": "explode"}', "command.type"),
        ('{"v": 1, "seq": 1, "type": "shape"}', "command.shape"),
        ('{"v": 1, "seq": 1, "type": "shape", "shape": {"type": "circle", "center": [0, 0]}}', "command.shape.radius"),
        ('{"v": 1, "seq": 1, "type": "shape", "shape": {"type": "circle", "center": [NaN, 0], "radius": 1}}', None),
        (shape_command(1, {"type": "circle", "center": [4.5, 0], "radius": 1.0}), "command.shape"),  # geofence
        (shape_command(1, {"type": "circle", "center": [0, 0], "radius": 0.4}), "command.shape"),  # capacity
        (shape_command(1, {"type": "polygon", "vertices": [[0, 0], [1, 1], [2, 2]]}), "shape.vertices"),
        (shape_command(1, {"type": "circle", "center": [0, 0], "radius": 1.0}, altitude=9.0), "command.shape"),
    ],
)
def test_malformed_operator_commands_are_refused_with_the_reason(command, field):
    import json

    data = json.dumps(command) if isinstance(command, dict) else command
    with pytest.raises(ConfigError) as e:
        parse_command(data, _cfg())
    if field is not None:
        assert e.value.field == field


def test_a_good_command_gives_the_shape_at_its_altitude():
    cmd = parse_command(shape_command(3, {"type": "circle", "center": [1, 0], "radius": 1.5}, 1.4), _cfg())
    assert cmd.seq == 3 and np.allclose(cmd.shape.center, [1, 0, 1.4]) and cmd.altitude == 1.4
    moving, _ = shape_from_spec(
        {"type": "circle", "center": [0, 0], "radius": 1.0, "motion": {"velocity": [0.5, 0, 0], "scale_rate": 0.1}},
        altitude=1.0,
    )
    assert np.allclose(moving.center(2.0), [1.0, 0.0, 1.0]) and moving.scale(2.0) == pytest.approx(1.2)


def test_a_moving_shape_is_fenced_over_its_whole_motion():
    """The geofence holds a moving shape over the whole flight (to ``duration``), not only at its t0."""
    from rotorswarm.formation.specs import swept_box

    box = np.array([[-1.0, -1.0, np.nan], [1.0, 1.0, np.nan]])
    swept = swept_box(box, np.array([0.0, 0.0, 1.0]), np.array([0.1, 0.0, 0.0]), 0.0, 20.0)
    assert np.allclose(swept[:, :2], [[-1.0, -1.0], [3.0, 1.0]]) and np.isnan(swept[:, 2]).all()
    # The scale grows to its clip (4) at t = 30 s with rate 0.1 and stays there: the box is the clip's.
    grown = swept_box(box, np.zeros(3), np.zeros(3), 0.1, 100.0)
    assert np.allclose(grown[:, :2], [[-4.0, -4.0], [4.0, 4.0]])
    shrink = swept_box(box, np.zeros(3), np.array([0.0, 0.2, 0.0]), -0.5, 10.0)  # clips at 0.25 after 1.5 s
    assert np.allclose(shrink[:, :2], [[-1.0, -1.0], [1.0, 2.0 + 0.25]])
    # A command whose circle drifts out of the ±5 m fence at 0.2 m/s within the 30 s flight is refused...
    drift = {"type": "circle", "center": [0, 0], "radius": 1.2, "motion": {"velocity": [0.2, 0, 0]}}
    with pytest.raises(ConfigError, match="leaves the flight area along x") as e:
        parse_command(shape_command(1, drift, 1.0), _cfg())
    assert e.value.field == "command.shape"
    # ...one that stays inside until the end is taken, and so is the same drift in a shorter flight.
    slow = {**drift, "motion": {"velocity": [0.1, 0, 0]}}
    assert parse_command(shape_command(1, slow, 1.0), _cfg()).shape.center(30.0)[0] == pytest.approx(3.0)
    assert parse_command(shape_command(1, drift, 1.0), _cfg(duration=15.0)).type == "shape"
    with pytest.raises(ConfigError, match="leaves the flight area"):  # the launch shape is fenced the same way
        _cfg(shape=drift)


def test_header_layout_is_what_the_docs_say():
    data = _state(sender=5, seq=9, stamp=2.5, nonce=11, sent=3.0)
    magic, version, kind, sender, seq, stamp, sent, nonce = struct.unpack_from("<2sBBHIddI", data)
    assert (magic, version, kind, sender, seq, stamp, sent, nonce) == (b"RS", 3, 2, 5, 9, 2.5, 3.0, 11)


def test_a_run_reports_what_went_wrong():
    from rotorswarm.swarm.launch import run_problems

    cfg = _cfg()
    good = {"events": [], "min_separation_m": 0.8, "converged_at_s": 9.0, "interrupted": False, "missing_at_start": []}
    assert run_problems(cfg, good) == []
    bad = dict(good, converged_at_s=None, shape_error_m=0.31, balance_error=0.11, min_separation_m=0.002)
    bad["events"] = [{"t": 3.5, "event": "landed", "vehicle": 2, "reason": "no command for 0.50 s (failsafe)"}]
    lines = run_problems(cfg, bad)
    assert any("vehicle 2 was landed at t = 3.50 s" in x for x in lines)
    assert any("0.002 m apart" in x for x in lines)
    assert any("not reached (shape error 0.310 m, balance 11.0%)" in x for x in lines)
    assert run_problems(cfg, dict(good, converged_at_s=None, interrupted=True)) == []  # stopped early: not judged
    assert "no summary" in run_problems(cfg, {})[0]


def test_swarm_config_writes_a_multi_host_config(tmp_path):
    """``rotorswarm swarm config --hosts …``: each process's endpoint on its host (world on the base port,
    agent i on base + 1 + i), loadable by every process; a missing or unknown host is refused by name."""
    import subprocess
    import sys

    out = tmp_path / "swarm.json"
    cmd = [sys.executable, "-m", "rotorswarm.cli", "swarm", "config", "--agents", "3", "--out", str(out)]
    hosts = ["--hosts", "world=10.0.0.1", "0=10.0.0.2", "1=10.0.0.3", "2=10.0.0.3", "--command-mode", "attitude"]
    done = subprocess.run(cmd + hosts, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    cfg = SwarmConfig.load(out)
    assert cfg.endpoint("world") == "tcp/10.0.0.1:7500" and cfg.endpoint(2) == "tcp/10.0.0.3:7503"
    assert cfg.command_mode == "attitude" and "rotorswarm agent --id 1" in done.stdout
    bad = subprocess.run(cmd + ["--hosts", "world=10.0.0.1", "0=10.0.0.2"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "hosts" in bad.stderr + bad.stdout and "1, 2" in bad.stderr + bad.stdout


def test_swarm_up_exits_with_the_most_serious_outcome_of_its_run():
    """[beyond-2] 6: a script tells a failed process from a landed vehicle from a formation not reached."""
    from rotorswarm.swarm.launch import exit_code, run_outcome
    from rotorswarm.swarm.outcome import (
        EXIT_CODES,
        EXIT_INTERRUPTED,
        EXIT_LANDED,
        EXIT_LOST,
        EXIT_NOT_REACHED,
        EXIT_OK,
        EXIT_PROCESS,
    )

    cfg = _cfg()
    good = {"complete": True, "events": [], "converged_at_s": 4.0, "min_separation_m": 0.9}
    ended = {"world": 0, "agent-0": 0, "agent-1": 0, "agent-2": 0}

    def code(world, codes=ended, interrupted=False):
        return exit_code(run_outcome(cfg, world, codes), interrupted)

    assert code(good) == EXIT_OK
    assert code({**good, "converged_at_s": None, "shape_error_m": 0.2, "balance_error": 0.1}) == EXIT_NOT_REACHED
    landed = {"t": 9.0, "event": "landed", "vehicle": 1, "reason": "no command for 0.50 s (failsafe)"}
    assert code({**good, "events": [landed]}) == EXIT_LANDED
    assert code({**good, "min_separation_m": 0.3}) == EXIT_LANDED
    flipped = {"t": 3.0, "event": "flipped", "vehicle": 2, "reason": "tilt 95°"}
    assert code({**good, "events": [landed, flipped], "converged_at_s": None}) == EXIT_LOST  # the most serious
    assert code({**good, "events": [flipped]}, {**ended, "agent-2": 2}) == EXIT_PROCESS  # refused, exit 2
    assert code({"complete": False, "logged_until_s": 4.2}) == EXIT_PROCESS  # the world was killed
    assert code({}) == EXIT_PROCESS  # no summary at all
    # Processes that swarm up stopped itself (a signal: a negative code, or the interrupt's 130) are no failure,
    # and a run stopped before its end is judged without its formation.
    assert code({**good, "interrupted": True, "converged_at_s": None}, {**ended, "world": -15}, True) == 130
    assert EXIT_INTERRUPTED == 130 and set(EXIT_CODES) == {0, 1, 2, 3, 4, 5, 130}
    lines = [line for _, line in run_outcome(cfg, {**good, "events": [landed]}, {**ended, "agent-1": 1})]
    assert lines == [
        "agent-1 exited with code 1 (see logs/agent-1.out)",
        "vehicle 1 was landed at t = 9.00 s: no command for 0.50 s (failsafe)",
    ]


def test_waiting_for_the_world_follows_its_pace_and_catches_a_stall(tmp_path):
    """``SwarmProcesses.wait_world(timeout, stall_s=)``: a world whose record (world.json's logged_until_s)
    keeps advancing is waited for past ``timeout`` (a loaded machine's slow but healthy run), and one whose
    record stops is given up ``stall_s`` after its last advance (issue #32, the integration tests' budgets)."""
    import json as _json
    import subprocess as _subprocess
    import sys as _sys
    import threading
    import time as _time

    from rotorswarm.swarm.launch import SwarmProcesses

    def world(seconds: float, advancing_for: float) -> tuple[SwarmProcesses, threading.Thread]:
        sw = SwarmProcesses(_cfg(), tmp_path / f"run-{seconds}")
        sw.procs["world"] = _subprocess.Popen([_sys.executable, "-c", f"import time; time.sleep({seconds})"])

        def record() -> None:
            t0 = _time.monotonic()
            while _time.monotonic() - t0 < advancing_for:
                (sw.run / "world.json").write_text(_json.dumps({"logged_until_s": _time.monotonic() - t0}))
                _time.sleep(0.3)

        thread = threading.Thread(target=record, daemon=True)
        thread.start()
        return sw, thread

    sw, thread = world(4.0, 4.5)  # slow but advancing: past its 1 s budget
    t0 = _time.monotonic()
    assert sw.wait_world(1.0, stall_s=1.5) == 0
    assert 3.5 < _time.monotonic() - t0 < 7.0
    thread.join()
    sw, thread = world(30.0, 1.0)  # stuck after 1 s
    t0 = _time.monotonic()
    assert sw.wait_world(60.0, stall_s=1.5) is None
    assert 2.0 < _time.monotonic() - t0 < 6.0
    sw.procs["world"].kill()
    sw.procs["world"].wait()
    thread.join()
