"""Operator commands: JSON on ``rs/<swarm>/operator/command``, checked by every agent before it flies them.

A command::

    {"v": 1, "seq": 7, "type": "shape", "shape": {<shape specification>}, "altitude": 1.2}
    {"v": 1, "seq": 8, "type": "land"}

(shape specifications: :mod:`rotorswarm.swarm.config`). A command that is not JSON, of another schema
version, of an unknown type, with a malformed shape, a shape leaving the geofence, or a shape that
cannot hold the swarm at the minimum separation is refused: each agent publishes the reason on its
status channel and keeps flying its current formation.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from typing import Any

from rotorswarm.errors import ConfigError
from rotorswarm.formation.metrics import holds_altitude
from rotorswarm.formation.shapes import Shape
from rotorswarm.formation.specs import shape_from_spec
from rotorswarm.swarm.config import Geofence, SwarmConfig

COMMAND_VERSION = 1


@dataclass(frozen=True)
class OperatorCommand:
    seq: int
    type: str  # "shape" or "land"
    shape: Shape | None = None
    altitude: float | None = None
    spec: dict | None = None


def parse_command(data: bytes | str | dict, cfg: SwarmConfig) -> OperatorCommand:
    """Check a command against the swarm's configuration; raise ConfigError naming the field if it is bad."""
    if isinstance(data, (bytes, bytearray)):
        try:
            data = data.decode()
        except UnicodeDecodeError:
            raise ConfigError("command", "is not UTF-8 text") from None
    if isinstance(data, str):
        try:
            data = json.loads(data)
        except json.JSONDecodeError as e:
            raise ConfigError("command", f"is not JSON: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError("command", f"must be a JSON object, got {type(data).__name__}")
    if data.get("v") != COMMAND_VERSION:
        raise ConfigError("command.v", f"schema version {data.get('v')!r}, agents speak {COMMAND_VERSION}")
    seq = data.get("seq")
    if not isinstance(seq, int) or isinstance(seq, bool) or seq < 0:
        raise ConfigError("command.seq", f"must be a non-negative integer, got {seq!r}")
    kind = data.get("type")
    if kind == "land":
        return OperatorCommand(seq, "land")
    if kind != "shape":
        raise ConfigError("command.type", f"must be 'shape' or 'land', got {kind!r}")
    shape, altitude = check_shape(
        data.get("shape"), data.get("altitude", cfg.altitude), cfg.geofence, cfg.min_separation, cfg.n
    )
    return OperatorCommand(seq, "shape", shape, altitude, data["shape"])


def check_shape(
    spec: Any, altitude: Any, geofence: Geofence, min_separation: float, n: int, where: str = "command"
) -> tuple[Shape, float | None]:
    """A shape for ``n`` agents: well formed, inside the geofence, holding them at ``min_separation``.
    Returns the shape and the altitude a 2D shape flies at (None for 3D); raises ConfigError naming the
    field. Every agent checks operator commands with it, and so does the web page's server."""
    if altitude is not None and (
        not isinstance(altitude, (int, float)) or isinstance(altitude, bool) or not math.isfinite(altitude)
    ):
        raise ConfigError(f"{where}.altitude", f"must be a number, got {altitude!r}")
    shape, box = shape_from_spec(spec, f"{where}.shape", altitude)
    planar = holds_altitude(shape)
    if planar and altitude is None:
        raise ConfigError(f"{where}.altitude", "a 2D shape needs an altitude")
    geofence.check(box, altitude if planar else None, f"{where}.shape")
    if min_separation > 0:
        cap = shape.capacity(min_separation)
        if cap < n:
            raise ConfigError(
                f"{where}.shape", f"holds {cap} agents at {min_separation} m separation, the swarm has {n}"
            )
    return shape, float(altitude) if planar else None


def next_command_seq(last: int = 0) -> int:
    """The sequence number of an operator's next command — the one rule every operator (the CLI, the web
    page, a script) follows: milliseconds since the epoch, and always above ``last``. Agents accept a
    command only if its number is above the last one they accepted, so the newest command of any operator
    wins, and one operator's commands never fall behind another's."""
    return max(int(last) + 1, time.time_ns() // 1_000_000)


def shape_command(seq: int, spec: dict, altitude: float | None = None) -> dict[str, Any]:
    cmd: dict[str, Any] = {"v": COMMAND_VERSION, "seq": seq, "type": "shape", "shape": spec}
    if altitude is not None:
        cmd["altitude"] = altitude
    return cmd


class Operator:
    """The ground station: sends commands to every agent and collects their status reports."""

    def __init__(self, cfg: SwarmConfig) -> None:
        from rotorswarm.swarm.transport import key, open_session

        self.cfg = cfg
        ends = [cfg.endpoint("world")] + [cfg.endpoint(i) for i in range(cfg.n)]
        self.session = open_session(None, ends)
        self.pub = self.session.declare_publisher(key(cfg.name, "operator", "command"))
        self.status: dict[str, dict] = {}
        self.events: list[dict] = []
        self.sub = self.session.declare_subscriber(key(cfg.name, "status", "**"), self._on_status)

    def _on_status(self, sample) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
        except (ValueError, UnicodeDecodeError):
            return
        if not isinstance(msg, dict):
            return
        if "event" in msg:
            self.events.append(msg)
        else:
            self.status[str(msg.get("who"))] = msg

    def send(self, command: dict | bytes | str, check: bool = True) -> None:
        """Send a command; with ``check`` it is refused here first if the agents would refuse it."""
        if check:
            parse_command(command if not isinstance(command, dict) else json.dumps(command), self.cfg)
        data = command if isinstance(command, (bytes, str)) else json.dumps(command)
        self.pub.put(data.encode() if isinstance(data, str) else data)

    def wait_for(self, predicate, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate(self):
                return True
            time.sleep(0.05)
        return predicate(self)

    def close(self) -> None:
        self.session.close()
