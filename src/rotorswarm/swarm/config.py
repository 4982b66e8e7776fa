"""A swarm's configuration: one JSON file shared by the world, the agents and the operator.

Its ``shape`` is a shape specification (:mod:`rotorswarm.formation.specs`: any registered shape type,
optionally moving), as in the operator's commands.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rotorswarm.errors import ConfigError
from rotorswarm.formation.metrics import holds_altitude, uses_cycle
from rotorswarm.formation.shapes import Shape
from rotorswarm.formation.specs import shape_from_spec
from rotorswarm.formation.spread import DEFAULT_SPACING, DEFAULT_SPACING_S, check_spacing
from rotorswarm.swarm.ring import FULL_LINKS_MAX
from rotorswarm.vehicle.airframe import DEFAULT_SWARM_AIRFRAME

if TYPE_CHECKING:
    from rotorswarm.swarm.fleet import MocapConfig

COMMAND_MODES = ("rotor_speeds", "attitude")  # SwarmConfig.command_mode
FIRMWARES = ("", "betaflight")  # SwarmConfig.firmware
RIG_PORTS = 3  # the firmware rig's own ports before its vehicles' MSP ports (SwarmConfig.rig_port)
TRANSPORTS = ("tcp", "tcp+udp")  # SwarmConfig.transport


@dataclass
class Geofence:
    """The flight area: an axis-aligned box (m)."""

    low: tuple[float, float, float] = (-5.0, -5.0, 0.2)
    high: tuple[float, float, float] = (5.0, 5.0, 4.0)

    def check(self, box: np.ndarray, altitude: float | None, where: str = "shape") -> None:
        lo, hi = np.array(self.low), np.array(self.high)
        b = box.copy()
        if altitude is not None:
            b[:, 2] = np.where(np.isnan(b[:, 2]), altitude, b[:, 2])
        if np.isnan(b).any():
            raise ConfigError("altitude", "a 2D shape needs an altitude")
        out = (b[0] < lo - 1e-9) | (b[1] > hi + 1e-9)
        if out.any():
            axes = ", ".join("xyz"[i] for i in np.flatnonzero(out))
            raise ConfigError(
                where,
                f"leaves the flight area along {axes}: it spans {b[0].round(2).tolist()} to "
                f"{b[1].round(2).tolist()}, the geofence is {list(self.low)} to {list(self.high)}",
            )


def check_shape(
    spec: Any,
    altitude: Any,
    geofence: Geofence,
    min_separation: float,
    n: int,
    where: str = "command",
    until: float | None = None,
) -> tuple[Shape, float | None]:
    """A shape for ``n`` agents: well formed, inside the geofence, holding them at ``min_separation``.
    Returns the shape and the altitude a 2D shape flies at (None for 3D); raises ConfigError naming the
    field. A moving shape must stay inside the geofence over its whole motion up to ``until`` (the end of
    the flight, world time); with ``until`` None a moving shape is refused (its motion has no end). Every
    agent checks operator commands with it (:func:`rotorswarm.swarm.operator.parse_command`), the schedule of a
    swarm's configuration is checked with it (:meth:`SwarmConfig.scheduled_shapes`), and so is the web page's
    shape (:mod:`rotorswarm.web.live`)."""
    if altitude is not None and (
        not isinstance(altitude, (int, float)) or isinstance(altitude, bool) or not math.isfinite(altitude)
    ):
        raise ConfigError(f"{where}.altitude", f"must be a number, got {altitude!r}")
    if until is None and isinstance(spec, dict) and spec.get("motion") is not None:
        raise ConfigError(f"{where}.shape.motion", "a moving shape needs a flight of known length to be fenced")
    shape, box = shape_from_spec(spec, f"{where}.shape", altitude, until)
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


@dataclass
class SwarmConfig:
    """Everything the processes of one swarm agree on. ``swarm up`` writes it; each process reads it."""

    n: int
    shape: dict
    altitude: float | None = 1.0
    start: list = field(default_factory=list)  # (n, 3); ids are numbered along the shape (cycle order)
    name: str = "swarm"
    airframe: str = DEFAULT_SWARM_AIRFRAME
    host: str = "127.0.0.1"
    base_port: int = 7500  # world listens on base_port, agent i on base_port + 1 + i
    endpoints: dict = field(default_factory=dict)  # optional overrides: {"world": "tcp/...", "3": "tcp/..."}
    # Where a process binds, when that differs from where the others reach it (NAT, a relay, 0.0.0.0):
    # {"world": "tcp/0.0.0.0:7500", ...}; by default it listens on its endpoint.
    listen: dict = field(default_factory=dict)
    # "tcp": everything on the reliable links (tcp/, or tls/ with security). "tcp+udp": each pair of
    # processes also has a udp/ link (same hosts and ports) in the same Zenoh session, which carries the
    # control streams (sensor, state, motor: best effort, latest value), so that a lost packet is skipped
    # instead of stalling the stream as TCP's resend does; declarations, commands, control and status stay
    # on the tcp/ link, where nothing is lost.
    transport: str = "tcp"
    reach: int = 2  # cycle graph: agent i links to i ± 1 … i ± reach (what healing a gap needs)
    lockstep: bool = False
    duration: float = 30.0
    control_hz: float = 100.0
    state_hz: float = 50.0
    neighbour_timeout: float = 0.3  # s without a neighbour's state: it is taken as gone
    sensor_timeout: float = 0.2  # s without own sensor data: hold; after hold_time more: land
    hold_time: float = 1.0
    rejoin_timeout: float = 5.0  # s on the ground after a landing for lost sensor data, waiting for the link
    deadline: float = 1.0  # real time: an agent's command must reach the world within this part of a period
    command_timeout: float = 0.5  # world: a vehicle whose agent is silent this long is landed (failsafe)
    # What an agent sends its vehicle (swarm/autopilot.py): "rotor_speeds" (the thesis's mode: the agent
    # closes every loop, over the network) or "attitude" (thrust, attitude and rate setpoints; the
    # vehicle's autopilot closes the attitude loop at inner_hz next to the vehicle, as PX4's offboard mode).
    command_mode: str = "rotor_speeds"
    inner_hz: float = 500.0  # the autopilot's attitude loop (Hz, simulation time)
    # Attitude mode: the setpoint answering sample s is flown from s + playout_delay (s), a jitter buffer
    # (swarm/playout.py) that makes a link's varying delay a fixed one; "auto": per vehicle, the 95th
    # percentile of its recent arrival delays (at most 0.12 s); 0: each setpoint on arrival.
    playout_delay: float | str = "auto"
    loss: float = 0.0  # injected loss on agent-to-agent messages, probability
    delay: tuple = (0.0, 0.0)  # injected delay range (s) on agent-to-agent messages
    seed: int = 0
    realistic: bool = True
    geofence: Geofence = field(default_factory=Geofence)
    min_separation: float = 0.6
    spacing: str = DEFAULT_SPACING  # a sphere's spacing term: "best" ("riesz" on spheres), "thesis" (5.4), "riesz"
    spacing_s: float = DEFAULT_SPACING_S  # the Riesz exponent of spacing="riesz"
    # Authenticated links (swarm/security.py): mutual-TLS ``tls/`` endpoints and Zenoh access control by
    # certificate name. ``keys``: the folder of ca.pem and <role>.pem/.key (``rotorswarm swarm keys``);
    # a relative path in a config file is relative to that file's folder.
    security: bool = False
    keys: str = ""
    # A mission: shape changes at given world times, taken by every agent at the same control instant
    # (the operator's command, scripted): [{"t": 10.0, "shape": {...}, "altitude": 1.2}, ...].
    schedule: list = field(default_factory=list)
    # Real vehicles (swarm/fleet.py): each agent's flight controller ("KIND:ADDRESS", by agent id or
    # "default"; "sim" is the world's vehicle) and, when any is not simulated, the motion capture that gives
    # the poses ({"system", "host", "bodies": {name: id}, ...}: swarm/fleet.py MocapConfig).
    vehicles: dict = field(default_factory=dict)
    mocap: dict | None = None
    # The firmware rig (swarm/rig.py): "" (none) or "betaflight": the world simulates the physics, each
    # vehicle flown by its own flight-controller SITL in lock-step, and streams the poses as a motion-capture
    # system would; the agents fly through their vehicle links and the mocap process, as in the lab.
    firmware: str = ""
    faults: list = field(default_factory=list)  # the rig's drills: [{"t", "lose_body", "for_s"} | {"t", "cut_msp"}]

    def __post_init__(self) -> None:
        self.spacing, self.spacing_s = check_spacing(self.spacing, self.spacing_s)
        if isinstance(self.geofence, dict):
            self.geofence = Geofence(**{k: tuple(v) for k, v in self.geofence.items()})
        if not isinstance(self.n, int) or self.n < 2:
            raise ConfigError("n", f"a swarm needs at least 2 agents, got {self.n!r}")
        if self.n > 400:
            raise ConfigError("n", f"at most 400 agents per swarm (one port each), got {self.n}")
        until = self.duration if isinstance(self.duration, (int, float)) else None  # checked below
        shape, box = shape_from_spec(self.shape, until=until)  # a moving shape: fenced until the end
        self.geofence.check(box, self.altitude if holds_altitude(shape) else None)
        if holds_altitude(shape) and self.altitude is None:
            raise ConfigError("altitude", "a 2D shape needs the altitude to fly it at")
        start = np.asarray(self.start, float)
        if start.shape != (self.n, 3) or not np.isfinite(start).all():
            raise ConfigError("start", f"must be {self.n} finite (x, y, z) positions, got shape {start.shape}")
        if not (isinstance(self.reach, int) and 1 <= self.reach < self.n):
            raise ConfigError("reach", f"must be 1..{self.n - 1}, got {self.reach!r}")
        if not 0.0 <= self.loss < 1.0:
            raise ConfigError("loss", f"must be in [0, 1), got {self.loss}")
        self.delay = tuple(float(d) for d in self.delay)
        if len(self.delay) != 2 or not 0.0 <= self.delay[0] <= self.delay[1] <= 1.0:
            raise ConfigError("delay", f"must be [min, max] seconds with 0 ≤ min ≤ max ≤ 1, got {self.delay}")
        if self.lockstep and (self.loss > 0 or self.delay[1] > 0):
            raise ConfigError("lockstep", "loss and delay injection need real-time mode")
        if not 0.05 <= self.deadline <= 1.0:
            raise ConfigError("deadline", f"must be 0.05..1 of a control period, got {self.deadline}")
        ok = isinstance(self.rejoin_timeout, (int, float)) and not isinstance(self.rejoin_timeout, bool)
        if not (ok and math.isfinite(self.rejoin_timeout) and 0 <= self.rejoin_timeout <= 600):
            raise ConfigError("rejoin_timeout", f"must be 0..600 s, got {self.rejoin_timeout!r}")
        for key in ("duration", "control_hz", "state_hz", "neighbour_timeout", "sensor_timeout", "command_timeout"):
            val = getattr(self, key)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise ConfigError(key, f"must be > 0, got {val!r}")
        if self.command_mode not in COMMAND_MODES:
            raise ConfigError("command_mode", f"must be one of {', '.join(COMMAND_MODES)}, got {self.command_mode!r}")
        ok = isinstance(self.inner_hz, (int, float)) and not isinstance(self.inner_hz, bool)
        if not (ok and math.isfinite(self.inner_hz) and self.control_hz <= self.inner_hz <= 2000.0):
            raise ConfigError(
                "inner_hz", f"must lie between control_hz ({self.control_hz:g}) and 2000 Hz, got {self.inner_hz!r}"
            )
        pd = self.playout_delay
        if pd != "auto" and not (
            isinstance(pd, (int, float)) and not isinstance(pd, bool) and math.isfinite(pd) and 0 <= pd <= 1.0
        ):
            raise ConfigError("playout_delay", f"must be 'auto' or 0..1 s, got {pd!r}")
        if not 1024 <= self.base_port <= 65535 - self.ports_used():
            raise ConfigError("base_port", f"must leave room for {self.ports_used()} ports, got {self.base_port}")
        self._check_security()
        self._check_fleet()

    def ports_used(self) -> int:
        """Ports from ``base_port`` on: the world and the agents, and the firmware rig's (:meth:`rig_port`)."""
        return self.n + 1 + (RIG_PORTS + self.n if self.firmware else 0)

    def rig_port(self, what: str, i: int = 0) -> int:
        """The firmware rig's ports after the agents': ``rig`` (the rig world's Zenoh endpoint), ``natnet``
        (its NatNet command port), ``natnet-data``, and ``msp`` of vehicle ``i`` (its SITL's MSP, forwarded)."""
        first = self.base_port + self.n + 1
        offsets = {"rig": 0, "natnet": 1, "natnet-data": 2}
        return first + (offsets[what] if what in offsets else RIG_PORTS + i)

    def _check_fleet(self) -> None:
        from rotorswarm.swarm.fleet import MocapConfig, check_faults, check_vehicles, flies_real_vehicles

        self.faults = check_faults(self.faults, self.n)
        if self.faults and not self.firmware:
            raise ConfigError("faults", "fault drills are the firmware rig's (firmware = 'betaflight')")

        if self.firmware not in FIRMWARES:
            raise ConfigError("firmware", f"must be one of {', '.join(map(repr, FIRMWARES))}, got {self.firmware!r}")
        if self.firmware:
            if not self.lockstep:
                raise ConfigError(
                    "lockstep", "the firmware rig runs in lock-step (each SITL advances per state packet)"
                )
            if self.security or self.transport != "tcp":
                raise ConfigError("security", "the firmware rig runs on one machine: security off, transport tcp")

        self.vehicles = check_vehicles(self.vehicles, self.n)
        if self.mocap is not None:
            MocapConfig.from_dict(self.mocap, self.n)
        if flies_real_vehicles(self.vehicles, self.n):
            if self.mocap is None:
                raise ConfigError("mocap", "agents fly real vehicles: say where their poses come from (mocap)")
            if self.command_mode != "attitude":
                raise ConfigError(
                    "command_mode", "a real vehicle's flight controller closes the attitude loop: use 'attitude'"
                )
            missing = [i for i in range(self.n) if MocapConfig.from_dict(self.mocap, self.n).body_of(i) is None]
            if missing:
                raise ConfigError("mocap.bodies", f"agents {missing} have no rigid body")

    def mocap_config(self) -> MocapConfig | None:
        """The :class:`~rotorswarm.swarm.fleet.MocapConfig` of :attr:`mocap`, or None."""
        from rotorswarm.swarm.fleet import MocapConfig

        return None if self.mocap is None else MocapConfig.from_dict(self.mocap, self.n)

    def _check_security(self) -> None:
        if not isinstance(self.security, bool):
            raise ConfigError("security", f"must be true or false, got {self.security!r}")
        if not isinstance(self.keys, str):
            raise ConfigError("keys", f"must be the path of a key folder, got {self.keys!r}")
        if not isinstance(self.endpoints, dict):
            raise ConfigError("endpoints", f"must map a process to its endpoint, got {self.endpoints!r}")
        if self.transport not in TRANSPORTS:
            raise ConfigError("transport", f"must be one of {', '.join(TRANSPORTS)}, got {self.transport!r}")
        if self.transport == "tcp+udp" and self.security:
            raise ConfigError("transport", "tcp+udp needs security off: Zenoh's udp/ links carry no TLS")
        if not isinstance(self.listen, dict):
            raise ConfigError("listen", f"must map a process to the endpoint it binds, got {self.listen!r}")
        scheme = "tls/" if self.security else "tcp/"
        for who, end in [*self.endpoints.items(), *self.listen.items()]:
            if not isinstance(end, str) or "/" not in end:
                raise ConfigError(f"endpoints.{who}", f"must be an endpoint like {scheme}HOST:PORT, got {end!r}")
            if self.security and not end.startswith("tls/"):
                raise ConfigError(
                    f"endpoints.{who}", f"with security on every endpoint must be tls/HOST:PORT, got {end!r}"
                )
        if self.security and not self.keys:
            raise ConfigError("keys", "security is on: give the folder of the swarm's keys (`rotorswarm swarm keys`)")
        self.scheduled_shapes()  # every entry checked by the agents' rules, before anything flies

    def scheduled_shapes(self) -> list[tuple[float, Shape | None, float | None, dict]]:
        """The :attr:`schedule` as ``(t, shape, altitude, spec)``, each shape checked as an operator's command
        is (:func:`check_shape`: fenced over its motion, room for every agent); an entry ``{"t", "land": true}``
        (the mission's landing, as the operator's land command) is ``(t, None, None, {"land": True})``;
        ConfigError naming ``schedule[k]...`` otherwise."""
        if not isinstance(self.schedule, list):
            raise ConfigError(
                "schedule", f"must be a list of {{t, shape, altitude}}, got {type(self.schedule).__name__}"
            )
        out, last = [], 0.0
        for k, entry in enumerate(self.schedule):
            where = f"schedule[{k}]"
            if isinstance(entry, dict) and set(entry) == {"t", "land"} and entry["land"] is True:
                shape_entry = False
            elif not isinstance(entry, dict) or set(entry) - {"t", "shape", "altitude"}:
                raise ConfigError(
                    where, f"must be an object with t, shape and altitude (or t and land), got {str(entry)[:60]!r}"
                )
            else:
                shape_entry = True
            t = entry.get("t")
            ok = isinstance(t, (int, float)) and not isinstance(t, bool) and math.isfinite(t)
            if not (ok and last < t < self.duration):
                raise ConfigError(
                    f"{where}.t", f"must increase and lie in ({last:g}, duration {self.duration:g}), got {t!r}"
                )
            if not shape_entry:
                out.append((float(t), None, None, {"land": True}))
                last = t
                continue
            shape, alt = check_shape(
                entry.get("shape"),
                entry.get("altitude", self.altitude),
                self.geofence,
                self.min_separation,
                self.n,
                where,
                until=self.duration,
            )
            out.append((float(t), shape, alt, entry["shape"]))
            last = t
        return out

    # -- derived ---------------------------------------------------------------------------------
    def target(self) -> Shape:
        return shape_from_spec(self.shape, altitude=self.altitude)[0]

    def endpoint(self, who: str | int) -> str:
        key = str(who)
        if key in self.endpoints:
            return self.endpoints[key]
        if key == "rig":
            port = self.rig_port("rig")
        else:
            port = self.base_port if key == "world" else self.base_port + 1 + int(key)
        return f"{'tls' if self.security else 'tcp'}/{self.host}:{port}"

    def listen_endpoint(self, who: str | int) -> str:
        """The endpoint ``who`` binds: its ``listen`` entry, or its :meth:`endpoint`."""
        return self.listen.get(str(who), self.endpoint(who))

    def endpoints_of(self, who: str | int) -> list[str]:
        """Where the others reach ``who``: its :meth:`endpoint`, and with ``transport = "tcp+udp"`` its
        ``udp/`` twin (same host and port) as well."""
        return self._with_udp(self.endpoint(who))

    def listen_endpoints(self, who: str | int) -> list[str]:
        """What ``who`` binds: :meth:`listen_endpoint`, and with ``transport = "tcp+udp"`` its ``udp/`` twin."""
        return self._with_udp(self.listen_endpoint(who))

    def _with_udp(self, end: str) -> list[str]:
        return [end] if self.transport != "tcp+udp" else [end, "udp/" + end.split("/", 1)[1]]

    def links(self, i: int) -> list[int]:
        """The agents agent ``i`` talks to: every other agent for 3D shapes, and for closed curves in a swarm
        of up to :data:`~rotorswarm.swarm.ring.FULL_LINKS_MAX` (so that the order repair can make any two
        agents neighbours); else the cycle of ids within ``reach``."""
        if not uses_cycle(self.target()) or self.n <= FULL_LINKS_MAX:
            return [j for j in range(self.n) if j != i]
        out: list[int] = []
        for k in range(1, self.reach + 1):
            for j in ((i - k) % self.n, (i + k) % self.n):
                if j != i and j not in out:
                    out.append(j)
        return out

    def linked(self, a: int, b: int) -> bool:
        """Whether agents ``a`` and ``b`` are linked (:meth:`links`)."""
        if a == b:
            return False
        if self.n <= FULL_LINKS_MAX or not uses_cycle(self.target()):
            return True
        return min((a - b) % self.n, (b - a) % self.n) <= self.reach

    # -- files -----------------------------------------------------------------------------------
    def to_json(self) -> str:
        d = asdict(self)
        return json.dumps(d, indent=2)

    def save(self, path: Path) -> None:
        Path(path).write_text(self.to_json())

    @staticmethod
    def load(path: str | Path) -> SwarmConfig:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError("config", f"no such file: {path}") from None
        except json.JSONDecodeError as e:
            raise ConfigError("config", f"{path} is not valid JSON: {e}") from None
        known = set(SwarmConfig.__dataclass_fields__)
        extra = set(data) - known
        if extra:
            raise ConfigError(sorted(extra)[0], f"unknown field in {path}")
        if isinstance(data.get("keys"), str) and data["keys"] and not Path(data["keys"]).is_absolute():
            data["keys"] = str((path.parent / data["keys"]).resolve())
        try:
            return SwarmConfig(**data)
        except TypeError as e:
            raise ConfigError("config", str(e)) from None
