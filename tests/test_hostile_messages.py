"""Hostile input to the swarm runtime ([swarm-safety] 3 and its "Bad input"): every message and operator
command is checked before use — size before parsing, enums, finite numbers, lengths, per-sender sequence
windows, command stamps — and a bad one is counted with its reason and dropped, never raised.

The unit tests drive the decoder, the inbox, the command gate and the agent's and world's handlers without a
network; the last test floods a running 3-agent swarm from a separate Zenoh session."""

from __future__ import annotations

import json
import logging
import struct
import threading
import time
import zlib
from types import SimpleNamespace

import numpy as np
import pytest

from rotorswarm.errors import ConfigError
from rotorswarm.formation.case import grid_start
from rotorswarm.swarm.agent import Agent
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.launch import number_along_shape
from rotorswarm.swarm.messages import (
    MAX_MESSAGE_BYTES,
    REPLAY_WINDOW,
    RESTART_AFTER_S,
    SCHEMA_VERSION,
    Kind,
    MessageError,
    Mode,
    ReplayWindow,
    decode,
    encode,
    sensor_body,
    state_body,
)
from rotorswarm.swarm.node import (
    FAR_FUTURE_COMMAND,
    FUTURE_COMMAND,
    OLD_COMMAND,
    STALE_COMMAND,
    UNSTAMPED_COMMAND,
    CommandGate,
    OnboardNode,
)
from rotorswarm.swarm.operator import MAX_COMMAND_BYTES, MAX_SHAPE_POINTS, land_command, parse_command, shape_command
from rotorswarm.swarm.transport import INTERNAL_ERROR, Inbox, guarded

CIRCLE = {"type": "circle", "center": [0, 0], "radius": 1.2}
LOG = logging.getLogger("test_hostile_messages")


def _cfg(n: int = 3, **kw) -> SwarmConfig:
    start = number_along_shape(CIRCLE, grid_start(n, 1.0))
    return SwarmConfig(n=n, shape=CIRCLE, altitude=1.0, start=start.tolist(), **kw)


def _state(sender=1, seq=1, stamp=0.5, nonce=7, mode=1.0) -> bytes:
    return encode(Kind.STATE, sender, seq, stamp, time.time(), nonce, np.array([1.0, 2, 3, 0, 0, 0, mode, 5]))


def _sensor(sender=0, seq=1, stamp=0.5, nonce=9) -> bytes:
    body = sensor_body([0, 0, 1], np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3))
    return encode(Kind.SENSOR, sender, seq, stamp, time.time(), nonce, body)


def _forge(kind: int, body: list[float], sender=1, seq=1, stamp=0.5, nonce=7) -> bytes:
    """A message with a valid checksum around any header and body (what ``encode`` would refuse)."""
    head = struct.pack("<2sBBHIddI", b"RS", SCHEMA_VERSION, kind, sender, seq, stamp, time.time(), nonce)
    data = head + np.asarray(body, "<f8").tobytes()
    return data + struct.pack("<I", zlib.crc32(data))


class _Payload:
    """A Zenoh payload stand-in that knows its length but fails the test if it is ever read."""

    def __init__(self, size: int) -> None:
        self.size = size

    def __len__(self) -> int:
        return self.size

    def to_bytes(self) -> bytes:
        raise AssertionError("an oversized payload was read")


def _payload(data: bytes):
    import zenoh

    return SimpleNamespace(payload=zenoh.ZBytes(data))


# -- the decoder -------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "data, reason",
    [
        (b"\0" * (4 << 20), "oversized"),
        (b"\0" * (MAX_MESSAGE_BYTES + 1), "oversized"),
        (_state()[:25], "truncated"),
        (_state()[:-12] + _state()[-4:], "bad length"),
        (_forge(Kind.STATE, [np.nan, 0, 0, 0, 0, 0, 1, 0]), "non-finite"),
        (_forge(Kind.STATE, [0, 0, 0, 0, 0, 0, 1, np.nan]), "non-finite"),
        (_forge(Kind.STATE, [0, 0, 0, 0, 0, 0, 1, 0.5]), "bad mask"),
        (_forge(Kind.STATE, [0, 0, 0, 0, 0, 0, 1, -1]), "bad mask"),
        (_forge(Kind.STATE, [0, 0, 0, 0, 0, 0, 1, 2.0**52]), "bad mask"),
        (_forge(Kind.STATE, [0, 0, 0, 0, 0, 0, 1]), "bad length"),
        (_forge(Kind.SENSOR, [np.inf] + [0.0] * 21), "non-finite"),
        (_forge(Kind.STATE, [1e300, 0, 0, 0, 0, 0, 1, 0]), "out of range"),
        (_forge(Kind.STATE, [0, 0, 0, 0, 0, 0, 7, 0]), "unknown mode"),
        (_forge(Kind.STATE, [0, 0, 0, 0, 0, 0, 1.5, 0]), "unknown mode"),
        (_forge(Kind.CONTROL, [4]), "unknown code"),
        (_forge(Kind.CONTROL, [3]), "bad length"),  # "waiting" names an agent
        (_forge(Kind.CONTROL, [1, 0]), "bad length"),  # start and stop name nobody
        (_forge(Kind.CONTROL, [3, 1.5]), "out of range"),
        (_forge(Kind.CONTROL, [3, -1]), "out of range"),
        (_forge(Kind.MOTOR, [-5.0, 1, 1, 1]), "out of range"),
        (_forge(99, [0.0]), "unknown kind"),
        (b"XX" + _state()[2:], "bad magic"),
    ],
)
def test_each_bad_message_is_refused_with_its_category(data, reason):
    with pytest.raises(MessageError) as e:
        decode(data)
    assert e.value.reason == reason


def test_an_oversized_payload_is_refused_from_its_length_unread():
    box = Inbox()
    box(SimpleNamespace(payload=_Payload(4 << 20)))  # a 4 MB sample: _Payload.to_bytes would fail the test
    assert box.reasons == {"oversized": 1} and box.received == 0


def test_the_inbox_counts_every_bad_input_kind_and_keeps_the_good_message():
    box = Inbox(window=ReplayWindow())
    good = _state(seq=5)
    for data in (
        good,
        good[:30],  # truncated
        _forge(Kind.STATE, [0, 0, np.nan, 0, 0, 0, 1, 0], seq=6),
        _forge(Kind.STATE, [0, 0, 0, 0, 0, 0, 7, 0], seq=7),  # unknown mode: a neighbour must not crash
        good,  # replayed
        _state(seq=2**32 - 1),  # far-future, from the same process
        b"\xff" * 80,
    ):
        box(_payload(data))
    assert box.reasons == {
        "truncated": 1,
        "non-finite": 1,
        "unknown mode": 1,
        "replayed/old": 1,
        "far-future": 1,
        "bad magic": 1,
    }
    assert box.get(1)[0].seq == 5 and box.received == 1
    assert sum(box.rejected.values()) == 6


def test_a_handler_that_raises_is_counted_not_raised():
    counts: dict[str, int] = {}

    def broken(sample) -> None:
        raise KeyError("boom")

    cb = guarded(broken, counts)
    cb(None)
    cb(None)
    assert counts == {f"{INTERNAL_ERROR}: KeyError": 2}


def test_rejection_texts_from_forged_senders_cannot_grow_without_bound():
    box = Inbox(lambda m: f"unknown agent id {m.sender}")
    for j in range(1000):
        box.push(_state(sender=j))
    assert len(box.rejected) <= 65 and sum(box.rejected.values()) == 1000


# -- the replay window ---------------------------------------------------------------------------------------
def test_a_far_future_sequence_is_dropped_and_locks_nobody_out():
    now = [100.0]
    box = Inbox(window=ReplayWindow(), clock=lambda: now[0])
    box.push(_state(seq=10, stamp=1.0))
    box.push(_state(seq=2**32 - 1, stamp=1.01))  # a forged number with the sniffed nonce
    box.push(_state(seq=10 + REPLAY_WINDOW + 1, stamp=1.02))
    box.push(_state(seq=11, stamp=1.02))  # the sender's next genuine message
    assert box.reasons == {"far-future": 2}
    assert box.get(1)[0].seq == 11


def test_replayed_and_old_messages_are_dropped():
    now = [100.0]
    box = Inbox(window=ReplayWindow(max_regress=1.0), clock=lambda: now[0])
    box.push(_state(seq=10, stamp=5.0))
    box.push(_state(seq=10, stamp=5.0))  # the same message again
    box.push(_state(seq=9, stamp=4.9))
    box.push(_state(seq=11, stamp=4.0))  # a higher number with an older stamp: forged
    box.push(_state(seq=1, stamp=1.0, nonce=99))  # a 4-s-old state under a made-up nonce, while 7 talks
    now[0] += RESTART_AFTER_S + 0.1  # ... and once 7 is silent
    box.push(_state(seq=1, stamp=1.0, nonce=99))
    assert box.reasons == {"replayed/old": 2, "stamp goes back": 1, "second process": 1, "old stamp": 1}
    assert box.get(1)[0].stamp == 5.0


def test_a_restarted_sender_with_a_new_nonce_is_accepted_once_the_old_one_is_silent():
    now = [100.0]
    box = Inbox(window=ReplayWindow(max_regress=1.0), clock=lambda: now[0])
    box.push(_state(seq=500, stamp=5.0))
    now[0] += RESTART_AFTER_S / 2  # a stall of the running process: a made-up nonce is not taken
    box.push(_state(seq=1, stamp=5.1, nonce=66))
    now[0] += RESTART_AFTER_S
    box.push(_state(seq=1, stamp=5.5, nonce=8))  # the new process starts its numbers again
    box.push(_state(seq=2, stamp=5.52, nonce=8))
    assert box.reasons == {"second process": 1} and box.get(1)[0].seq == 2 and box.get(1)[0].nonce == 8


def test_a_sensor_sequence_jump_does_not_starve_the_agent():
    cfg = _cfg()
    agent = Agent.__new__(Agent)  # its sample handling only, without a network
    agent.cfg, agent.i, agent.log = cfg, 0, LOG
    agent.world_nonce, agent.last_sensor_seq, agent._taken, agent.last_t = None, -1, None, 0.0
    agent.stats = {"skipped_samples": 0}
    agent.sensor = Inbox(agent._accept_sensor, window=ReplayWindow())
    agent.sensor.push(_sensor(seq=5, stamp=0.05))
    assert agent._new_sample() and agent._take_sample().seq == 5
    assert not agent._new_sample()
    agent.sensor.push(_sensor(seq=2**32 - 1, stamp=0.06))  # forged with the world's nonce
    assert not agent._new_sample()
    agent.sensor.push(_sensor(seq=6, stamp=0.06))
    assert agent._new_sample() and agent._take_sample().seq == 6
    assert agent.sensor.reasons == {"far-future": 1}


def test_a_control_stop_is_obeyed_only_from_the_worlds_process():
    agent = Agent.__new__(Agent)
    agent.log, agent.control_rejected, agent.reason = LOG, {}, ""
    agent.stop, agent.world_nonce = threading.Event(), None
    agent.sensor = Inbox()
    start = encode(Kind.CONTROL, 0, 1, 0.0, time.time(), 0xABC, np.array([1.0]))
    agent._on_control(_payload(start))  # the world's start: its nonce is learned
    for forged in (
        encode(Kind.CONTROL, 0, 2, 0.0, time.time(), 0xBAD, np.array([2.0])),  # another process
        encode(Kind.CONTROL, 5, 2, 0.0, time.time(), 0xABC, np.array([2.0])),  # another sender id
        _forge(Kind.CONTROL, [7.0]),  # unknown code
        encode(Kind.STATE, 0, 2, 0.0, time.time(), 0xABC, state_body(np.zeros(3), np.zeros(3), Mode.FLYING)),
    ):
        agent._on_control(_payload(forged))
    agent._on_control(SimpleNamespace(payload=_Payload(4 << 20)))
    assert not agent.stop.is_set()
    assert agent.control_rejected["CONTROL stop not from the world's process"] == 2
    assert sum(agent.control_rejected.values()) == 5
    agent._on_control(_payload(encode(Kind.CONTROL, 0, 3, 0.0, time.time(), 0xABC, np.array([2.0]))))
    assert agent.stop.is_set() and agent.reason == "the world ended the run"


def test_the_world_refuses_motor_commands_from_the_future_and_beyond_any_rotor():
    from rotorswarm.swarm.world import World

    cfg = _cfg()
    world = World.__new__(World)  # its motor check only
    world.cfg, world.log, world.n_rotors, world._t = cfg, LOG, 4, 3.0
    world.omega_max = np.full((cfg.n, 4), 1000.0)
    world.agent_nonce, world.last_cmd_stamp, world.last_cmd_wall = {}, np.full(3, -np.inf), np.full(3, -np.inf)
    world.attitude_mode, world._sent_at, world.round_trips = False, {}, [[] for _ in range(cfg.n)]
    box = Inbox(world._accept_motor, window=ReplayWindow(max_regress=1.0))
    box.push(encode(Kind.MOTOR, 1, 1, 3.0, time.time(), 5, np.full(4, 500.0)))
    box.push(encode(Kind.MOTOR, 1, 2, 1e5, time.time(), 5, np.full(4, 500.0)))  # answers every instant
    box.push(encode(Kind.MOTOR, 1, 3, 3.0, time.time(), 5, np.full(4, 1e5)))
    box.push(encode(Kind.MOTOR, 1, 4, 3.0, time.time(), 6, np.full(4, 500.0)))  # a second process
    assert box.reasons == {"out of range": 1, "stamp ahead": 1, "second process": 1}
    why = " | ".join(box.rejected)
    assert "ahead of the world's clock" in why and "rotor speeds beyond" in why
    assert world.last_cmd_stamp[1] == 3.0 and box.get(1)[0].seq == 1


# -- operator commands -------------------------------------------------------------------------------------------
def _land(seq: int, stamp: float | None, op: str = "operator") -> bytes:
    return json.dumps(land_command(seq, op=op, stamp=stamp)).encode()


@pytest.mark.parametrize(
    "data, field",
    [
        (b"{not json", "command"),
        (b"\xff\xfe", "command"),
        (b"[" * 100_000, "command"),  # oversized before it is parsed
        (b"[" * 5000 + b"]" * 5000, "command"),  # too deep for the parser
        (b'{"v": 1, "seq": NaN, "type": "land"}', "command"),
        (b'{"v": 1, "seq": ' + b"9" * 5000 + b', "type": "land"}', "command"),
        (b'{"v": 1, "seq": 1.5, "type": "land"}', "command.seq"),
        (b'{"v": 1, "seq": 36893488147419103232, "type": "land"}', "command.seq"),
        (b'{"v": 1, "seq": 1, "type": "land", "op": ""}', "command.op"),
        (b'{"v": 1, "seq": 1, "type": "land", "op": "x\\n"}', "command.op"),
        (b'{"v": 1, "seq": 1, "type": "land", "stamp": "now"}', "command.stamp"),
        (b'{"v": 1, "seq": 1, "type": "land", "stamp": 1e999}', "command.stamp"),
        (b'{"v": 1, "seq": 1, "type": "shape", "shape": {"type": "circle", "center": [0, 0], "radius": "big"}}', None),
        (json.dumps({"v": 1, "seq": 1, "type": "shape", "shape": [[[[[[[[[[1]]]]]]]]]]}).encode(), "command.shape"),
        ("[]", "command"),
    ],
)
def test_malformed_commands_are_refused_naming_the_field(data, field):
    with pytest.raises(ConfigError) as e:
        parse_command(data, _cfg())
    if field is not None:
        assert e.value.field == field


def test_a_huge_curve_is_refused_by_its_size_or_its_point_count():
    cfg = _cfg()
    a = np.linspace(0, 2 * np.pi, 200_000, endpoint=False)
    pts = np.column_stack([1.2 * np.cos(a), 1.2 * np.sin(a)]).round(5).tolist()
    huge = json.dumps(shape_command(1, {"type": "curve", "points": pts}, 1.0, stamp=time.time())).encode()
    assert len(huge) > 4_000_000  # 4 MB
    with pytest.raises(ConfigError, match=f"at most {MAX_COMMAND_BYTES}"):
        parse_command(huge, cfg)
    many = json.dumps(shape_command(1, {"type": "curve", "points": pts[:: 200_000 // (2 * MAX_SHAPE_POINTS)]}, 1.0))
    assert len(many) < MAX_COMMAND_BYTES
    with pytest.raises(ConfigError, match=f"at most {MAX_SHAPE_POINTS}"):
        parse_command(many, cfg)
    # Through the agent's handler: refused from the payload's length, unread, and counted.
    events = []
    agent = Agent.__new__(Agent)
    agent.cfg, agent.node = cfg, OnboardNode(cfg, 0)
    agent.status = SimpleNamespace(event=lambda event, reason, **kw: events.append((event, reason)))
    agent._refusal_window = [0.0, 0]
    agent._on_command(SimpleNamespace(payload=_Payload(len(huge))))
    assert agent.node.commands.rejected == {"oversized command": 1}
    assert events and events[0][0] == "refused"


def test_the_command_gate_keeps_a_window_per_operator():
    now = 1.8e9
    gate = CommandGate()
    ms = int(now * 1000)
    assert gate.admit(ms, "operator", now, now) is None
    assert gate.admit(2**53, "operator", now, now) is not None  # forged far-future number
    assert gate.admit(2**53, "intruder", now, now) is not None  # ... under any name
    assert gate.admit(ms + 5, "operator", now + 0.005, now + 0.01) is None  # the real operator is not locked out
    assert gate.admit(ms + 5, "operator", now + 0.005, now + 0.02) is not None  # replayed
    assert gate.admit(ms - 1000, "web", now - 1.0, now + 0.03) is None  # another operator's own window
    assert gate.admit(ms + 10, "operator", now - 30.0, now + 0.04) is not None  # recorded, replayed later
    assert gate.admit(ms + 11, "operator", now + 60.0, now + 0.05) is not None  # stamped in the future
    assert gate.admit(ms + 12, "operator", None, now + 0.06) is not None  # no stamp
    assert gate.rejected == {
        FAR_FUTURE_COMMAND: 2,
        STALE_COMMAND: 1,
        OLD_COMMAND: 1,
        FUTURE_COMMAND: 1,
        UNSTAMPED_COMMAND: 1,
    }
    assert gate.last == {"operator": ms + 5, "web": ms - 1000}


def test_the_command_gate_forgets_the_least_recent_operator_first():
    now = 1.8e9
    gate = CommandGate(max_operators=3)
    for k, op in enumerate(["a", "b", "c", "d"]):
        assert gate.admit(1000 + k, op, now, now) is None
    assert list(gate.last) == ["b", "c", "d"]


def test_the_node_refuses_a_far_future_land_and_obeys_the_real_operator(cfg=None):
    cfg = _cfg()
    node = OnboardNode(cfg, 0)
    now = time.time()
    forged = parse_command(_land(2**53, now), cfg)
    assert node.offer(forged, now) is not None and not node._pending
    real = parse_command(_land(int(now * 1000), now), cfg)
    assert node.offer(real, now) is None and node._pending[0].type == "land"


def test_the_operator_stamps_its_commands():
    op = SimpleNamespace(name="ground")
    from rotorswarm.swarm.operator import Operator

    before = time.time()
    cmd = Operator.stamped(op, json.dumps(land_command(5)))
    assert cmd["op"] == "ground" and before <= cmd["stamp"] <= time.time() and cmd["seq"] == 5
    assert Operator.stamped(op, b"{not json") == b"{not json"  # sent as it is (and refused by the agents)
    kept = Operator.stamped(op, land_command(6, op="web", stamp=1.0))
    assert kept["op"] == "web" and kept["stamp"] == 1.0


def test_an_unexpected_error_in_a_shapes_checks_is_a_refusal(monkeypatch):
    import rotorswarm.swarm.operator as operator

    def broken(*args, **kw):
        raise ZeroDivisionError("a case the shape's checks missed")

    monkeypatch.setattr(operator, "check_shape", broken)
    with pytest.raises(ConfigError, match="ZeroDivisionError") as e:
        parse_command(json.dumps(shape_command(1, CIRCLE, 1.0, stamp=time.time())), _cfg())
    assert e.value.field == "command.shape"


# -- a running swarm under a flood ----------------------------------------------------------------------------
class Flood:
    """A separate Zenoh session that listens to the swarm's genuine traffic and puts forged, replayed and
    malformed messages on every key of it, round robin, at ``rate`` messages per second."""

    def __init__(self, session, cfg: SwarmConfig) -> None:
        import zenoh

        from rotorswarm.swarm.transport import key

        self.session, self.cfg = session, cfg
        self.rng = np.random.default_rng(20)
        n, name = cfg.n, cfg.name
        self.keys = (
            [key(name, "sensor", i) for i in range(n)]
            + [key(name, "state", i) for i in range(n)]
            + [key(name, "motor", i) for i in range(n)]
            + [key(name, "control"), key(name, "operator", "command"), key(name, "status", "agent-0")]
        )
        self.kinds = {"sensor": Kind.SENSOR, "state": Kind.STATE, "motor": Kind.MOTOR, "control": Kind.CONTROL}
        self.captured: dict[str, bytes] = {}
        self._decoded: dict[str, tuple] = {}
        self.sent: dict[str, int] = {}
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(key(name, "**"), self._capture, allowed_origin=zenoh.Locality.REMOTE)

    def _capture(self, sample) -> None:
        k = str(sample.key_expr)
        if "/status/" not in k and "/operator/" not in k:
            with self.lock:
                self.captured[k] = sample.payload.to_bytes()

    def _binary(self, k: str, step: int) -> tuple[str, bytes]:
        part = k.split("/")[2]
        kind = self.kinds[part]
        sender = int(k.rsplit("/", 1)[1]) if part != "control" else 0
        with self.lock:
            real = self.captured.get(k)
        if real is not None and self._decoded.get(k, (None,))[0] is not real:
            self._decoded[k] = (real, decode(real))
        genuine = self._decoded[k][1] if real is not None else None
        nonce = genuine.nonce if genuine is not None else 1
        seq = genuine.seq if genuine is not None else 1
        stamp = genuine.stamp if genuine is not None else 0.0
        size = {Kind.SENSOR: 22, Kind.STATE: 8, Kind.MOTOR: 4, Kind.CONTROL: 1}[kind]
        if genuine is not None and kind == Kind.MOTOR:
            size = len(genuine.body)
        choice = step % 10
        if choice == 0:
            return "garbage", self.rng.bytes(int(self.rng.integers(0, 250)))
        if choice == 1:
            return "oversized", b"RS" + self.rng.bytes(4096)
        if choice == 2 and real is not None:
            return "truncated", real[: int(self.rng.integers(1, len(real)))]
        if choice == 3 and real is not None:
            flipped = bytearray(real)
            flipped[int(self.rng.integers(2, len(real)))] ^= 0x40
            return "corrupted", bytes(flipped)
        if choice == 4:
            body = np.full(size, np.nan)
            return "non-finite", _forge(kind, body.tolist(), sender, seq + 1, stamp, nonce)
        if choice == 5:
            body = [0.0] * size
            if kind == Kind.STATE:
                body[6] = 7.0  # an unknown mode
            elif kind == Kind.CONTROL:
                body[0] = 3.0
            return "unknown enum", _forge(kind if kind in (Kind.STATE, Kind.CONTROL) else 77, body, sender, seq + 1)
        if choice == 6:  # well formed, from a made-up process: a vehicle far away, full throttle, a stop
            body = {
                Kind.SENSOR: sensor_body([4.0, 4.0, 3.5], np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3)),
                Kind.STATE: state_body([0.0, 0.0, 1.0], np.zeros(3), Mode.FLYING),
                Kind.MOTOR: np.full(size, 1500.0),
                Kind.CONTROL: np.array([2.0]),
            }[kind]
            fake = int(self.rng.integers(1, 2**32 - 1))
            return "forged", encode(kind, sender, seq + 1, stamp, time.time(), fake, body)
        if choice == 7 and real is not None:
            return "replayed", real
        if choice == 8 and genuine is not None:  # the real process's nonce, a number no sender reaches
            body = np.full(size, 1500.0) if kind == Kind.MOTOR else genuine.body
            if kind == Kind.CONTROL:
                body = np.array([2.0])
            return "far-future", encode(kind, sender, 2**32 - 1, stamp, time.time(), nonce, body)
        return "garbage", self.rng.bytes(40)

    def _command(self, step: int) -> tuple[str, bytes]:
        now = time.time()
        choice = (step // len(self.keys)) % 8
        if choice == 0:
            return "command: not JSON", b"{not json" + self.rng.bytes(20)
        if choice == 1:
            return "command: far-future", _land(2**53, now)  # under the real operator's name
        if choice == 2:
            return "command: old stamp", _land(int(now * 1000), now - 60.0)
        if choice == 3:
            return "command: no stamp", json.dumps(land_command(int(now * 1000))).encode()
        if choice == 4 and (step // len(self.keys)) % 200 == 4:
            return "command: 4 MB curve", self.huge
        if choice == 5:
            return "command: NaN", b'{"v": 1, "seq": NaN, "type": "land", "stamp": ' + str(now).encode() + b"}"
        if choice == 6:
            return "command: deep", b"[" * 50_000
        return "command: bad shape", json.dumps(
            shape_command(int(now * 1000), {"type": "circle", "center": [0, 0], "radius": "big"}, 1.0, stamp=now)
        ).encode()

    def run(self, seconds: float, rate: float) -> None:
        a = np.linspace(0, 2 * np.pi, 200_000, endpoint=False)
        pts = np.column_stack([1.2 * np.cos(a), 1.2 * np.sin(a)]).round(5).tolist()
        self.huge = json.dumps(shape_command(1, {"type": "curve", "points": pts}, 1.0, stamp=time.time())).encode()
        step, t0 = 0, time.monotonic()
        while (now := time.monotonic()) < t0 + seconds:
            k = self.keys[step % len(self.keys)]
            if "/operator/" in k:
                what, data = self._command(step)
            elif "/status/" in k:
                what, data = "status garbage", self.rng.bytes(64)
            else:
                what, data = self._binary(k, step // len(self.keys))
            self.session.put(k, data)
            self.sent[what] = self.sent.get(what, 0) + 1
            step += 1
            wait = t0 + step / rate - now
            if wait > 0:
                time.sleep(wait)

    def close(self) -> None:
        self.sub.undeclare()


def test_a_swarm_flooded_with_forged_replayed_and_malformed_messages_flies_on(tmp_path):
    """3 agents in real time while a separate session puts 1000 bad messages a second on every key for
    10 s: no process crashes, nothing non-finite reaches the vehicles, the formation forms, the real operator
    is not locked out, and every process reports what it refused, per reason."""
    import pyarrow.parquet as pq

    from rotorswarm.swarm.launch import SwarmProcesses, free_base_port
    from rotorswarm.swarm.operator import Operator, next_command_seq

    cfg = _cfg(base_port=free_base_port(3), duration=22.0, control_hz=50.0)
    sw = SwarmProcesses(cfg, tmp_path / "run")
    op = None
    try:
        sw.start()
        log = sw.run / "logs" / "world.log"
        end = time.monotonic() + 60.0
        while not (log.exists() and "started:" in log.read_text()):
            assert time.monotonic() < end and sw.procs["world"].poll() is None, "the world did not start"
            time.sleep(0.05)
        op = Operator(cfg)
        flood = Flood(op.session, cfg)
        time.sleep(1.0)  # hear some genuine traffic to replay
        wall0 = time.monotonic()
        flood.run(10.0, rate=1000.0)
        rate = sum(flood.sent.values()) / (time.monotonic() - wall0)
        flood.close()
        assert all(p.poll() is None for p in sw.procs.values()), sw.alive()  # nothing crashed
        # The real operator is not locked out by the forged 2^53: its next command is accepted by all.
        op.send(shape_command(next_command_seq(), CIRCLE, 1.0))
        assert op.wait_for(lambda o: sum(e.get("event") == "accepted" for e in o.events) == cfg.n, 10)
        status = {who: st.get("rejected") for who, st in op.status.items()}
        op.close()
        op = None
        assert sw.wait_world(60) == 0
        sw.stop()
        codes = {name: p.returncode for name, p in sw.procs.items()}
    finally:
        if op is not None:
            op.close()
        sw.stop(grace=3.0)
    assert not sw.alive()
    res = sw.results()
    world = res["world"]
    print("flood sent", flood.sent, f"at {rate:.0f} messages/s")
    print("world refused", world["rejected_by_reason"])
    for i in range(cfg.n):
        print(f"agent {i} refused", res[f"agent-{i}"]["rejected_by_reason"])
    print("status reports", status)
    print(
        "formation:",
        {k: world.get(k) for k in ("shape_error_m", "balance_error", "min_separation_m", "late_commands")},
        "missed:",
        [round(res[f"agent-{i}"]["missed_fraction"], 4) for i in range(cfg.n)],
    )
    assert rate > 300.0  # the flood was a flood (about 700 a second here; margin for a busy machine)
    assert codes == {name: 0 for name in codes}, codes
    assert all(res[f"agent-{i}"]["reason"] == "the world ended the run" for i in range(cfg.n))
    # No vehicle was taken over, landed or lost, and the formation formed.
    assert world["flying"] == list(range(cfg.n)) and not world["events"], world["events"]
    assert world["converged_at_s"] is not None and world["shape_error_m"] < 0.05 and world["balance_error"] < 0.03
    data = pq.read_table(sw.run / "world.parquet")
    for name in data.column_names:
        col = data[name].to_numpy()
        if col.dtype.kind == "f":
            assert np.isfinite(col).all(), name  # nothing non-finite reached the vehicles
    # Every process counted what it refused, per reason.
    for reason in ("oversized", "truncated", "checksum", "non-finite", "replayed/old", "far-future", "second process"):
        assert world["rejected_by_reason"].get(reason, 0) > 0, (reason, world["rejected_by_reason"])
        for i in range(cfg.n):
            assert res[f"agent-{i}"]["rejected_by_reason"].get(reason, 0) > 0, (i, reason)
    for i in range(cfg.n):
        got = res[f"agent-{i}"]["rejected"]
        for reason in ("far-future command sequence", "old command stamp", "oversized command"):
            assert got.get(reason, 0) > 0, (i, reason, got)
        assert got.get("CONTROL stop not from the world's process", 0) > 0, got
        assert "unknown mode" in res[f"agent-{i}"]["rejected_by_reason"]
