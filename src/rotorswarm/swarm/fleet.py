"""What a swarm of real vehicles adds to its configuration: each agent's vehicle link and the motion capture.

Two optional fields of :class:`~rotorswarm.swarm.config.SwarmConfig`, checked here before anything flies:

``vehicles``
    ``{"default": "sim", "0": "betaflight:tcp:10.0.0.10:5761", …}``: each agent's flight controller,
    ``KIND:ADDRESS`` (:func:`~rotorswarm.bridges.link.parse_vehicle`); an agent not named takes
    ``default`` (``sim``: the world process is its vehicle). ``rotorswarm agent --vehicle`` overrides it.
``mocap``
    Where the vehicles' poses come from when they are not simulated (:class:`MocapConfig`): the system
    type and host that the ``motioncapture`` library connects to, the rigid-body name of each agent, the
    rate, and the rules a pose must pass (a dropout timeout, the largest plausible jump).

A swarm whose agents fly real (or firmware-in-the-loop) vehicles has a ground process, ``rotorswarm mocap``
(:mod:`.mocap`), in the place of the world: it listens on the world's endpoint, calls the roll, starts and
stops the run, and publishes each agent's pose as its sensor sample, with the world's validation, security
and replay rules.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rotorswarm.bridges.link import VehicleAddress, parse_vehicle
from rotorswarm.errors import ConfigError

MOCAP_SYSTEMS = ("optitrack", "vicon", "qualisys", "vrpn", "mock")  # the motioncapture library's types


@dataclass(frozen=True)
class MocapConfig:
    """The motion-capture system of a swarm.

    Parameters
    ----------
    system : str
        The ``motioncapture`` library's type: one of :data:`MOCAP_SYSTEMS`.
    host : str
        The system's address (Motive's, Vicon's, …); "" for ``mock``.
    bodies : dict of str to int
        Rigid-body name → agent id; every agent of a swarm that flies real vehicles needs one.
    options : dict of str to str
        Extra options passed to ``motioncapture.connect`` as they are.
    rate_hz : float
        The rate at which poses are published (at most the system's frame rate; Hz).
    dropout_s : float
        A body not seen for this long is lost: no pose is published for it (its agent's failsafe acts).
    max_speed_m_s : float
        A pose that moves faster than this since the last accepted one is a jump: refused and counted.
    """

    system: str = "optitrack"
    host: str = "127.0.0.1"
    bodies: dict[str, int] = field(default_factory=dict)
    options: dict[str, str] = field(default_factory=dict)
    rate_hz: float = 100.0
    dropout_s: float = 0.1
    max_speed_m_s: float = 10.0

    @staticmethod
    def from_dict(d: Any, n: int) -> MocapConfig:
        """A :class:`MocapConfig` from the configuration's ``mocap`` object, for a swarm of ``n``; ConfigError
        naming the field (``mocap.system``, ``mocap.bodies.NAME``, …) if it is not one."""
        if not isinstance(d, dict):
            raise ConfigError("mocap", f"must be an object with system, host and bodies, got {d!r}")
        extra = set(d) - set(MocapConfig.__dataclass_fields__)
        if extra:
            raise ConfigError(f"mocap.{sorted(extra)[0]}", "unknown field")
        system = d.get("system", "optitrack")
        if system not in MOCAP_SYSTEMS:
            raise ConfigError("mocap.system", f"must be one of {', '.join(MOCAP_SYSTEMS)}, got {system!r}")
        host = d.get("host", "127.0.0.1")
        if not isinstance(host, str) or (system != "mock" and not host):
            raise ConfigError("mocap.host", f"must be the system's address, got {host!r}")
        bodies = d.get("bodies", {})
        if not isinstance(bodies, dict) or not bodies:
            raise ConfigError("mocap.bodies", f"must map each rigid-body name to an agent id, got {bodies!r}")
        seen: dict[int, str] = {}
        for name, i in bodies.items():
            if not isinstance(name, str) or not name or len(name) > 64:
                raise ConfigError("mocap.bodies", f"rigid-body names must be 1..64 characters, got {name!r}")
            if not (isinstance(i, int) and not isinstance(i, bool) and 0 <= i < n):
                raise ConfigError(f"mocap.bodies.{name}", f"must be an agent id 0..{n - 1}, got {i!r}")
            if i in seen:
                raise ConfigError(f"mocap.bodies.{name}", f"agent {i} is already rigid body {seen[i]!r}")
            seen[i] = name
        options = d.get("options", {})
        if not isinstance(options, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in options.items()
        ):
            raise ConfigError("mocap.options", f"must map option names to strings, got {options!r}")
        numbers = {}
        for key, low, high in (("rate_hz", 1.0, 1000.0), ("dropout_s", 0.005, 5.0), ("max_speed_m_s", 0.1, 100.0)):
            v = d.get(key, MocapConfig.__dataclass_fields__[key].default)
            if not (isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and low <= v <= high):
                raise ConfigError(f"mocap.{key}", f"must be a number in [{low:g}, {high:g}], got {v!r}")
            numbers[key] = float(v)
        return MocapConfig(system, host, dict(bodies), dict(options), **numbers)

    def body_of(self, agent: int) -> str | None:
        """The rigid-body name of ``agent``, or None."""
        return next((name for name, i in self.bodies.items() if i == agent), None)


def check_vehicles(vehicles: Any, n: int) -> dict[str, str]:
    """The configuration's ``vehicles`` checked: ``default`` and agent ids ``"0"``… → ``KIND:ADDRESS``."""
    if not isinstance(vehicles, dict):
        raise ConfigError("vehicles", f"must map agent ids (and 'default') to KIND:ADDRESS, got {vehicles!r}")
    for who, spec in vehicles.items():
        if who != "default" and not (isinstance(who, str) and who.isdigit() and int(who) < n):
            raise ConfigError(f"vehicles.{who}", f"must be 'default' or an agent id 0..{n - 1}")
        parse_vehicle(spec, f"vehicles.{who}")
    return dict(vehicles)


def vehicle_of(vehicles: dict[str, str], agent: int, override: str | None = None) -> VehicleAddress:
    """Agent ``agent``'s vehicle: ``override`` (``--vehicle``), its entry, the ``default`` one, or ``sim``."""
    spec = override or vehicles.get(str(agent)) or vehicles.get("default") or "sim"
    return parse_vehicle(spec, "vehicle" if override else f"vehicles.{agent}")


def flies_real_vehicles(vehicles: dict[str, str], n: int) -> bool:
    """Whether any agent of the swarm flies a vehicle that is not the world's (its poses come from mocap)."""
    return any(vehicle_of(vehicles, i).kind != "sim" for i in range(n))


CLOCK_BODY = "rotorswarm-clock"
"""The firmware rig's frame clock (:mod:`.rig`): a reserved rigid body whose x position (m) is the index of the
control instant the frame belongs to, divided by :data:`CLOCK_SCALE` (−1 before the start); the mocap
process takes it as its clock. Scaled, because a reader refuses positions beyond 1 km, and a float32 keeps
the index exact to 1/100 of an instant up to 10⁶ instants (2.8 h at 100 Hz)."""
CLOCK_SCALE = 1000.0


def clock_position(index: int) -> np.ndarray:
    """The clock body's position for control instant ``index`` (−1: before the start)."""
    return np.array([index / CLOCK_SCALE, 0.0, 0.0])


def clock_index(position: np.ndarray) -> int:
    """The control instant of a clock body at ``position`` (:func:`clock_position`, rounded: float32)."""
    return round(float(position[0]) * CLOCK_SCALE)


def check_faults(faults: Any, n: int) -> list[dict[str, Any]]:
    """The configuration's ``faults`` (the firmware rig's drills, :mod:`.rig`) checked: ``{"t", "lose_body",
    "for_s"}`` or ``{"t", "cut_msp"}``; ConfigError naming ``faults[k]...`` otherwise."""
    if not isinstance(faults, list):
        raise ConfigError("faults", f"must be a list of {{t, lose_body, for_s}} or {{t, cut_msp}}, got {faults!r}")
    out = []
    for k, f in enumerate(faults):
        where = f"faults[{k}]"
        if not isinstance(f, dict) or not ({"lose_body", "cut_msp"} & set(f)):
            raise ConfigError(where, f"must be {{t, lose_body, for_s}} or {{t, cut_msp}}, got {str(f)[:60]!r}")
        extra = set(f) - {"t", "lose_body", "for_s", "cut_msp"}
        if extra:
            raise ConfigError(f"{where}.{sorted(extra)[0]}", "unknown field")
        t = f.get("t")
        if not (isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t) and t >= 0):
            raise ConfigError(f"{where}.t", f"must be a time >= 0 (s), got {t!r}")
        which = f.get("lose_body", f.get("cut_msp"))
        if not (isinstance(which, int) and not isinstance(which, bool) and 0 <= which < n):
            raise ConfigError(where, f"must name a vehicle 0..{n - 1}, got {which!r}")
        span = f.get("for_s", 0.0)
        if not (
            isinstance(span, int | float) and not isinstance(span, bool) and math.isfinite(span) and 0 <= span <= 600
        ):
            raise ConfigError(f"{where}.for_s", f"must be 0..600 s, got {span!r}")
        out.append(dict(f))
    return out
