"""A swarm's configuration (one JSON file shared by the world, the agents and the operator) and the
shape specification that the operator's commands use.

A shape specification is a small JSON object::

    {"type": "circle",  "center": [x, y], "radius": r}
    {"type": "polygon", "vertices": [[x, y], ...], "corner_radius": r}      (corner_radius optional)
    {"type": "curve",   "points": [[x, y(, z)], ...]}
    {"type": "sphere",  "center": [x, y, z], "radius": r}

optionally with ``"motion": {"velocity": [vx, vy, vz], "scale_rate": s, "t0": t}``: the shape's centre
moves at ``velocity`` and its size changes by the factor ``1 + s (t − t0)`` (held in [0.25, 4]) from
``t0`` on. 2D shapes fly at the command's ``altitude``.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.errors import ConfigError
from rotorswarm.formation.shapes import Circle, ClosedCurve, MovingShape, Shape, Sphere, polygon

SHAPE_TYPES = ("circle", "polygon", "curve", "sphere")


def _vec(spec: dict, key: str, dims: tuple[int, ...], where: str) -> np.ndarray:
    if key not in spec:
        raise ConfigError(f"{where}.{key}", "is missing")
    try:
        v = np.asarray(spec[key], float)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}.{key}", f"must be numbers, got {spec[key]!r}") from None
    if v.shape[-1:] not in [(d,) for d in dims] or not np.isfinite(v).all():
        raise ConfigError(f"{where}.{key}", f"must be finite {' or '.join(map(str, dims))}-vectors, got {spec[key]!r}")
    return v


def _positive(spec: dict, key: str, where: str) -> float:
    val = spec.get(key)
    if not isinstance(val, (int, float)) or isinstance(val, bool) or not math.isfinite(val) or val <= 0:
        raise ConfigError(f"{where}.{key}", f"must be a positive number, got {val!r}")
    return float(val)


def shape_from_spec(spec: Any, where: str = "shape", altitude: float | None = None) -> tuple[Shape, np.ndarray]:
    """Build a shape from its specification; also returns its bounding box ``(2, 3)`` (z unset for 2D).

    2D shapes given by (x, y) points are placed at ``altitude`` (0 if None).
    """
    z = 0.0 if altitude is None else float(altitude)
    if not isinstance(spec, dict):
        raise ConfigError(where, f"must be an object with a 'type', got {type(spec).__name__}")
    kind = spec.get("type")
    if kind not in SHAPE_TYPES:
        raise ConfigError(f"{where}.type", f"must be one of {', '.join(SHAPE_TYPES)}, got {kind!r}")
    if kind == "circle":
        c = _vec(spec, "center", (2, 3), where)
        r = _positive(spec, "radius", where)
        shape: Shape = Circle(np.array([c[0], c[1], z]), r)
        box = np.array([[c[0] - r, c[1] - r, np.nan], [c[0] + r, c[1] + r, np.nan]])
    elif kind == "sphere":
        c = _vec(spec, "center", (3,), where)
        r = _positive(spec, "radius", where)
        shape = Sphere(c, r)
        box = np.array([c - r, c + r])
    else:
        key = "vertices" if kind == "polygon" else "points"
        pts = _vec(spec, key, (2, 3), where)
        if pts.ndim != 2 or len(pts) < 3:
            raise ConfigError(f"{where}.{key}", "needs at least 3 points")
        flat = pts if pts.shape[1] == 3 else np.column_stack([pts, np.full(len(pts), z)])
        if kind == "polygon":
            cr = spec.get("corner_radius")
            shape = polygon(flat, None if cr is None else float(cr))
        else:
            shape = ClosedCurve(flat)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        box = np.array([[lo[0], lo[1], lo[2] if pts.shape[1] == 3 else np.nan], [hi[0], hi[1], np.nan]])
        if pts.shape[1] == 3:
            box[1, 2] = hi[2]
    motion = spec.get("motion")
    if motion is not None:
        if not isinstance(motion, dict):
            raise ConfigError(f"{where}.motion", "must be an object")
        vel = _vec(motion, "velocity", (3,), f"{where}.motion") if "velocity" in motion else np.zeros(3)
        rate = float(motion.get("scale_rate", 0.0))
        t0 = float(motion.get("t0", 0.0))
        if not (math.isfinite(rate) and math.isfinite(t0)):
            raise ConfigError(f"{where}.motion", "scale_rate and t0 must be finite")
        shape = _moving(shape, vel, rate, t0)
    return shape, box


def _moving(shape: Shape, vel: np.ndarray, rate: float, t0: float) -> MovingShape:
    c0 = shape.center.copy() if hasattr(shape, "center") else np.zeros(3)
    if isinstance(shape, ClosedCurve) and not isinstance(shape, Circle):
        c0 = shape.points.mean(axis=0)
        local: Shape = ClosedCurve(shape.points - c0)
    elif isinstance(shape, Circle):
        local = Circle(np.zeros(3), shape.radius)
    else:
        local = Sphere(np.zeros(3), shape.radius)
    return MovingShape(
        local,
        center=lambda t: c0 + vel * max(t - t0, 0.0),
        scale=lambda t: float(np.clip(1.0 + rate * max(t - t0, 0.0), 0.25, 4.0)),
    )


def is_planar(shape: Shape) -> bool:
    base = shape.shape if isinstance(shape, MovingShape) else shape
    return isinstance(base, ClosedCurve)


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


@dataclass
class SwarmConfig:
    """Everything the processes of one swarm agree on. ``swarm up`` writes it; each process reads it."""

    n: int
    shape: dict
    altitude: float | None = 1.0
    start: list = field(default_factory=list)  # (n, 3); ids are numbered along the shape (cycle order)
    name: str = "swarm"
    airframe: str = "hexarotor"
    host: str = "127.0.0.1"
    base_port: int = 7500  # world listens on base_port, agent i on base_port + 1 + i
    endpoints: dict = field(default_factory=dict)  # optional overrides: {"world": "tcp/...", "3": "tcp/..."}
    reach: int = 2  # cycle graph: agent i links to i ± 1 … i ± reach (what healing a gap needs)
    lockstep: bool = False
    duration: float = 30.0
    control_hz: float = 100.0
    state_hz: float = 50.0
    neighbour_timeout: float = 0.3  # s without a neighbour's state: it is taken as gone
    sensor_timeout: float = 0.2  # s without own sensor data: hold; after hold_time more: land
    hold_time: float = 1.0
    deadline: float = 1.0  # real time: an agent's command must reach the world within this part of a period
    command_timeout: float = 0.5  # world: a vehicle whose agent is silent this long is landed (failsafe)
    loss: float = 0.0  # injected loss on agent-to-agent messages, probability
    delay: tuple = (0.0, 0.0)  # injected delay range (s) on agent-to-agent messages
    seed: int = 0
    realistic: bool = True
    geofence: Geofence = field(default_factory=Geofence)
    min_separation: float = 0.6

    def __post_init__(self) -> None:
        if isinstance(self.geofence, dict):
            self.geofence = Geofence(**{k: tuple(v) for k, v in self.geofence.items()})
        if not isinstance(self.n, int) or self.n < 2:
            raise ConfigError("n", f"a swarm needs at least 2 agents, got {self.n!r}")
        if self.n > 400:
            raise ConfigError("n", f"at most 400 agents per swarm (one port each), got {self.n}")
        shape, box = shape_from_spec(self.shape)
        self.geofence.check(box, self.altitude if is_planar(shape) else None)
        if is_planar(shape) and self.altitude is None:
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
        for key in ("duration", "control_hz", "state_hz", "neighbour_timeout", "sensor_timeout", "command_timeout"):
            val = getattr(self, key)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise ConfigError(key, f"must be > 0, got {val!r}")
        if not 1024 <= self.base_port <= 65535 - self.n - 1:
            raise ConfigError("base_port", f"must leave room for {self.n + 1} ports, got {self.base_port}")

    # -- derived ---------------------------------------------------------------------------------
    def target(self) -> Shape:
        return shape_from_spec(self.shape, altitude=self.altitude)[0]

    def endpoint(self, who: str | int) -> str:
        key = str(who)
        if key in self.endpoints:
            return self.endpoints[key]
        port = self.base_port if key == "world" else self.base_port + 1 + int(key)
        return f"tcp/{self.host}:{port}"

    def links(self, i: int) -> list[int]:
        """The agents agent ``i`` talks to: the complete graph for 3D shapes, else the cycle within ``reach``."""
        if not is_planar(self.target()):
            return [j for j in range(self.n) if j != i]
        out: list[int] = []
        for k in range(1, self.reach + 1):
            for j in ((i - k) % self.n, (i + k) % self.n):
                if j != i and j not in out:
                    out.append(j)
        return out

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
        try:
            return SwarmConfig(**data)
        except TypeError as e:
            raise ConfigError("config", str(e)) from None
