"""Operator commands: JSON on ``rs/<swarm>/operator/command``, checked by every agent before it flies them.

A command::

    {"v": 1, "op": "operator", "seq": 1765972800123, "stamp": 1765972800.123, "type": "shape",
     "shape": {<shape specification>}, "altitude": 1.2}
    {"v": 1, "op": "operator", "seq": 1765972800456, "stamp": 1765972800.456, "type": "land"}

``op`` names the operator (1–64 characters of ``A-Z a-z 0-9 _ . : @ / -``), ``seq`` is its own sequence
number (:func:`next_command_seq`: milliseconds since the epoch, above its last) and ``stamp`` its wall
clock when it sent the command (s since the epoch). :meth:`Operator.send` fills in ``op`` and ``stamp``
when they are missing. Receivers (:class:`~rotorswarm.swarm.node.CommandGate`) keep a window per operator:
a number not above that operator's last accepted one, one far ahead of it or of the receiver's clock,
a command without a stamp or with one too old or in the future, is refused.

(shape specifications: :mod:`rotorswarm.swarm.config`). A command of more than
:data:`MAX_COMMAND_BYTES` (refused from its length, before it is read), one that is not JSON (or uses
NaN or Infinity), of another schema version, of an unknown type, with a malformed shape, more than
:data:`MAX_SHAPE_POINTS` points in any list, a shape leaving the geofence, or a shape that cannot hold the
swarm at the minimum separation is refused: each agent publishes the reason on its status channel and
keeps flying its current formation.
"""

from __future__ import annotations

import json
import math
import re
import time
from dataclasses import dataclass
from typing import Any

from rotorswarm.errors import ConfigError
from rotorswarm.formation.shapes import Shape
from rotorswarm.swarm.config import SwarmConfig, check_shape

COMMAND_VERSION = 1
MAX_COMMAND_BYTES = 64 * 1024  # a command is a few hundred bytes; a drawn curve of 1000 points ~30 kB
MAX_SHAPE_POINTS = 1000  # the most items in any list of a command (a curve's points)
MAX_DEPTH = 8  # the deepest nesting of lists and objects in a command
DEFAULT_OPERATOR = "operator"
_OPERATOR_ID = re.compile(r"[A-Za-z0-9_.:@/-]{1,64}")
_MAX_SEQ = 2**63 - 1


@dataclass(frozen=True)
class OperatorCommand:
    """A checked command: ``op``'s ``seq``-th, sent at wall time ``stamp`` (s since the epoch; None if the
    sender gave none, which the command gate refuses)."""

    seq: int
    type: str  # "shape", "land" or "kill"
    shape: Shape | None = None
    altitude: float | None = None
    spec: dict | None = None
    op: str = DEFAULT_OPERATOR
    stamp: float | None = None


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number")


def _check_sizes(obj: Any, where: str, depth: int = 0) -> None:
    """Bounded nesting and list lengths (a curve of a million points is refused before it is built)."""
    if depth > MAX_DEPTH:
        raise ConfigError(where, f"nested deeper than {MAX_DEPTH} levels")
    if isinstance(obj, list):
        if len(obj) > MAX_SHAPE_POINTS:
            raise ConfigError(where, f"has {len(obj)} items, at most {MAX_SHAPE_POINTS}")
        for item in obj:
            if isinstance(item, (list, dict)):
                _check_sizes(item, where, depth + 1)
    elif isinstance(obj, dict):
        if len(obj) > MAX_SHAPE_POINTS:
            raise ConfigError(where, f"has {len(obj)} fields, at most {MAX_SHAPE_POINTS}")
        for k, item in obj.items():
            if isinstance(item, (list, dict)):
                _check_sizes(item, f"{where}.{k}", depth + 1)


def parse_command(data: bytes | str | dict, cfg: SwarmConfig) -> OperatorCommand:
    """Check a command against the swarm's configuration; raise ConfigError naming the field if it is bad.
    Never raises anything else: sizes are bounded before parsing, and an unexpected failure in a shape's
    checks is refused as a malformed shape."""
    if isinstance(data, (bytes, bytearray, memoryview)):
        if len(data) > MAX_COMMAND_BYTES:
            raise ConfigError("command", f"{len(data)} bytes, at most {MAX_COMMAND_BYTES}")
        try:
            data = bytes(data).decode()
        except UnicodeDecodeError:
            raise ConfigError("command", "is not UTF-8 text") from None
    if isinstance(data, str):
        if len(data) > MAX_COMMAND_BYTES:
            raise ConfigError("command", f"{len(data)} characters, at most {MAX_COMMAND_BYTES}")
        try:
            data = json.loads(data, parse_constant=_no_constant)
        except json.JSONDecodeError as e:
            raise ConfigError("command", f"is not JSON: {e}") from None
        except (ValueError, RecursionError) as e:
            raise ConfigError("command", f"is not acceptable JSON: {type(e).__name__}: {e}"[:200]) from None
    if not isinstance(data, dict):
        raise ConfigError("command", f"must be a JSON object, got {type(data).__name__}")
    _check_sizes(data, "command")
    if data.get("v") != COMMAND_VERSION:
        raise ConfigError("command.v", f"schema version {str(data.get('v'))[:40]!r}, agents speak {COMMAND_VERSION}")
    seq = data.get("seq")
    if not isinstance(seq, int) or isinstance(seq, bool) or not 0 <= seq <= _MAX_SEQ:
        raise ConfigError("command.seq", f"must be an integer 0..2^63-1, got {str(seq)[:40]!r}")
    op = data.get("op", DEFAULT_OPERATOR)
    if not isinstance(op, str) or not _OPERATOR_ID.fullmatch(op):
        raise ConfigError("command.op", f"must be 1-64 characters of A-Z a-z 0-9 _ . : @ / -, got {str(op)[:40]!r}")
    stamp = data.get("stamp")
    if stamp is not None and (
        not isinstance(stamp, (int, float)) or isinstance(stamp, bool) or not math.isfinite(stamp) or stamp < 0
    ):
        raise ConfigError("command.stamp", f"must be a wall time in s since the epoch, got {str(stamp)[:40]!r}")
    stamp = None if stamp is None else float(stamp)
    kind = data.get("type")
    if kind in ("land", "kill"):  # kill: every vehicle disarms at once (its flight controller's motors off)
        return OperatorCommand(seq, kind, op=op, stamp=stamp)
    if kind != "shape":
        raise ConfigError("command.type", f"must be 'shape', 'land' or 'kill', got {str(kind)[:40]!r}")
    try:
        shape, altitude = check_shape(
            data.get("shape"),
            data.get("altitude", cfg.altitude),
            cfg.geofence,
            cfg.min_separation,
            cfg.n,
            until=cfg.duration,
        )
    except ConfigError:
        raise
    except Exception as e:  # a shape's own checks missed a case: refuse it, never raise in a callback
        raise ConfigError("command.shape", f"malformed ({type(e).__name__}: {e})"[:200]) from None
    return OperatorCommand(seq, "shape", shape, altitude, data["shape"], op=op, stamp=stamp)


def next_command_seq(last: int = 0) -> int:
    """The sequence number of an operator's next command — the one rule every operator (the CLI, the web
    page, a script) follows: milliseconds since the epoch, and always above ``last``. Agents accept a
    command only if its number is above the last one they accepted, so the newest command of any operator
    wins, and one operator's commands never fall behind another's."""
    return max(int(last) + 1, time.time_ns() // 1_000_000)


def shape_command(
    seq: int, spec: dict, altitude: float | None = None, op: str | None = None, stamp: float | None = None
) -> dict[str, Any]:
    """A shape command (``op`` and ``stamp`` are filled in by :meth:`Operator.send` if not given)."""
    cmd: dict[str, Any] = {"v": COMMAND_VERSION, "seq": seq, "type": "shape", "shape": spec}
    if altitude is not None:
        cmd["altitude"] = altitude
    if op is not None:
        cmd["op"] = op
    if stamp is not None:
        cmd["stamp"] = stamp
    return cmd


def land_command(seq: int, op: str | None = None, stamp: float | None = None) -> dict[str, Any]:
    """A land command (``op`` and ``stamp`` are filled in by :meth:`Operator.send` if not given)."""
    cmd: dict[str, Any] = {"v": COMMAND_VERSION, "seq": seq, "type": "land"}
    if op is not None:
        cmd["op"] = op
    if stamp is not None:
        cmd["stamp"] = stamp
    return cmd


MAX_STATUS_BYTES = 64 * 1024
MAX_EVENTS = 10_000


class Operator:
    """The ground station ``name`` (its commands' ``op``): sends commands to every agent and collects their
    status reports."""

    def __init__(self, cfg: SwarmConfig, name: str = DEFAULT_OPERATOR) -> None:
        from rotorswarm.swarm.security import session_security
        from rotorswarm.swarm.transport import guarded, key, open_session

        if not _OPERATOR_ID.fullmatch(name):
            raise ConfigError("operator", f"must be 1-64 characters of A-Z a-z 0-9 _ . : @ / -, got {name!r}")
        self.cfg, self.name = cfg, name
        ends = [cfg.endpoint(who) for who in ["world", *range(cfg.n)]]
        self.session = open_session(None, ends, session_security(cfg, "operator"))
        self.pub = self.session.declare_publisher(key(cfg.name, "operator", "command"))
        self.status: dict[str, dict] = {}
        self.events: list[dict] = []
        self.rejected: dict[str, int] = {}
        self.sub = self.session.declare_subscriber(
            key(cfg.name, "status", "**"), guarded(self._on_status, self.rejected)
        )

    def _on_status(self, sample) -> None:
        if len(sample.payload) > MAX_STATUS_BYTES:
            return
        try:
            msg = json.loads(sample.payload.to_bytes(), parse_constant=_no_constant)
        except (ValueError, UnicodeDecodeError, RecursionError):
            return
        if not isinstance(msg, dict):
            return
        if "event" in msg:
            if len(self.events) < MAX_EVENTS:
                self.events.append(msg)
        elif len(self.status) < 4 * self.cfg.n + 16 or str(msg.get("who")) in self.status:
            self.status[str(msg.get("who"))] = msg

    def stamped(self, command: dict | bytes | str) -> dict | bytes | str:
        """``command`` with this operator's ``op`` and the wall time as ``stamp`` where they are missing (a
        command that is not a JSON object is left as it is)."""
        cmd: Any = command
        if isinstance(command, (bytes, bytearray, str)):
            if len(command) > MAX_COMMAND_BYTES:
                return command
            try:
                cmd = json.loads(command)
            except (ValueError, UnicodeDecodeError, RecursionError):
                return command
        if not isinstance(cmd, dict):
            return command
        return {**cmd, "op": cmd.get("op", self.name), "stamp": cmd.get("stamp", time.time())}

    def send(self, command: dict | bytes | str, check: bool = True) -> None:
        """Send a command, stamped (:meth:`stamped`); with ``check`` it is refused here first if the agents
        would refuse it."""
        command = self.stamped(command)
        if check:
            parse_command(command if not isinstance(command, dict) else json.dumps(command), self.cfg)
        data = command if isinstance(command, (bytes, bytearray, str)) else json.dumps(command)
        self.pub.put(data.encode() if isinstance(data, str) else bytes(data))

    def wait_for(self, predicate, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate(self):
                return True
            time.sleep(0.05)
        return predicate(self)

    def close(self) -> None:
        self.session.close()
