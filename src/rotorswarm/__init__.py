"""rotorswarm: robust nonlinear control, simulation and swarm runtime for multirotor UAVs.

The package follows the thesis "Onboard Robust Nonlinear Control for Multiple Multirotor UAVs";
modules cite the equations they implement by the thesis's numbers, e.g. (3.7).

Conventions: SI units, world frame with z up and gravity ``-g e3``, body frame x forward and z up,
rotation matrices ``R`` map body to world. Arrays carry a leading vehicle axis where a swarm needs it.

The public API (``docs/api.md``) is exported here; everything but :class:`ConfigError` is imported on
first use, so that ``import rotorswarm`` stays cheap (no numba, casadi or scipy until a name needs them)::

    import rotorswarm as rs

    sc = rs.load_scenario("hover")
    result = rs.build_simulation(sc).run(sc.duration)
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from rotorswarm._version import __version__
from rotorswarm.errors import ConfigError

# Public name → the module that defines it (imported lazily by ``__getattr__``).
_LAZY: dict[str, str] = {
    # vehicles
    "Airframe": "rotorswarm.vehicle.airframe",
    "Motor": "rotorswarm.vehicle.airframe",
    "load_airframe": "rotorswarm.vehicle.airframe",
    "list_airframes": "rotorswarm.vehicle.airframe",
    "Allocator": "rotorswarm.vehicle.allocation",
    "Multirotors": "rotorswarm.vehicle.dynamics",
    # scenarios and flights
    "Scenario": "rotorswarm.sim.scenario",
    "load_scenario": "rotorswarm.sim.scenario",
    "scenario_from_table": "rotorswarm.sim.scenario",
    "list_scenarios": "rotorswarm.sim.scenario",
    "build_simulation": "rotorswarm.sim.scenario",
    "fly_scenario": "rotorswarm.sim.fly",
    "Flown": "rotorswarm.sim.fly",
    "FlightSpec": "rotorswarm.sim.assembly",
    "SensingSpec": "rotorswarm.sim.assembly",
    "assemble": "rotorswarm.sim.assembly",
    # the simulation
    "Simulation": "rotorswarm.sim.runner",
    "SimResult": "rotorswarm.sim.runner",
    "Disturbances": "rotorswarm.sim.runner",
    "SimulatedClock": "rotorswarm.sim.clock",
    "WallClock": "rotorswarm.sim.clock",
    # controllers
    "Controller": "rotorswarm.control.base",
    "Command": "rotorswarm.control.base",
    "Reference": "rotorswarm.control.base",
    "StateEstimate": "rotorswarm.control.base",
    "VehicleModel": "rotorswarm.control.base",
    "make_controller": "rotorswarm.control.registry",
    "register_controller": "rotorswarm.control.registry",
    "CONTROLLERS": "rotorswarm.control.registry",
    # references
    "Hover": "rotorswarm.trajectory",
    "Circle": "rotorswarm.trajectory",
    "Waypoints": "rotorswarm.trajectory",
    "Lemniscate": "rotorswarm.trajectory",
    "Trajectory": "rotorswarm.trajectory",
    "Planner": "rotorswarm.trajectory",
    # shapes and formations
    "Shape": "rotorswarm.formation.shapes",
    "ClosedCurve": "rotorswarm.formation.shapes",
    "Sphere": "rotorswarm.formation.shapes",
    "MovingShape": "rotorswarm.formation.shapes",
    "polygon": "rotorswarm.formation.shapes",
    "ShapeType": "rotorswarm.formation.specs",
    "register_shape": "rotorswarm.formation.specs",
    "shape_from_spec": "rotorswarm.formation.specs",
    "FormationCase": "rotorswarm.formation.case",
    "build_formation": "rotorswarm.sim.formation",
    "formation_metrics": "rotorswarm.formation.metrics",
    "formation_errors": "rotorswarm.formation.metrics",
    # experiments and plugins
    "reproduce": "rotorswarm.experiments.registry",
    "register_experiment": "rotorswarm.experiments.registry",
    "Experiment": "rotorswarm.experiments.registry",
    "load_plugin": "rotorswarm.plugins",
}

__all__ = [  # the lazy names are those of _LAZY (tests/test_api.py checks that the two agree)
    "CONTROLLERS",
    "Airframe",
    "Allocator",
    "Circle",
    "ClosedCurve",
    "Command",
    "ConfigError",
    "Controller",
    "Disturbances",
    "Experiment",
    "FlightSpec",
    "Flown",
    "FormationCase",
    "Hover",
    "Lemniscate",
    "Motor",
    "MovingShape",
    "Multirotors",
    "Planner",
    "Reference",
    "Scenario",
    "SensingSpec",
    "Shape",
    "ShapeType",
    "SimResult",
    "SimulatedClock",
    "Simulation",
    "Sphere",
    "StateEstimate",
    "Trajectory",
    "VehicleModel",
    "WallClock",
    "Waypoints",
    "__version__",
    "assemble",
    "build_formation",
    "build_simulation",
    "fly_scenario",
    "formation_errors",
    "formation_metrics",
    "list_airframes",
    "list_scenarios",
    "load_airframe",
    "load_plugin",
    "load_scenario",
    "make_controller",
    "polygon",
    "register_controller",
    "register_experiment",
    "register_shape",
    "reproduce",
    "scenario_from_table",
    "shape_from_spec",
]


def __getattr__(name: str) -> Any:
    """Import a public name's module on first use (PEP 562) and cache the name in this module."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'rotorswarm' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})


if TYPE_CHECKING:  # for type checkers and IDEs: the same names, imported eagerly
    from rotorswarm.control.base import Command, Controller, Reference, StateEstimate, VehicleModel
    from rotorswarm.control.registry import CONTROLLERS, make_controller, register_controller
    from rotorswarm.experiments.registry import Experiment, register_experiment, reproduce
    from rotorswarm.formation.case import FormationCase
    from rotorswarm.formation.metrics import formation_errors, formation_metrics
    from rotorswarm.formation.shapes import ClosedCurve, MovingShape, Shape, Sphere, polygon
    from rotorswarm.formation.specs import ShapeType, register_shape, shape_from_spec
    from rotorswarm.plugins import load_plugin
    from rotorswarm.sim.assembly import FlightSpec, SensingSpec, assemble
    from rotorswarm.sim.clock import SimulatedClock, WallClock
    from rotorswarm.sim.fly import Flown, fly_scenario
    from rotorswarm.sim.formation import build_formation
    from rotorswarm.sim.runner import Disturbances, SimResult, Simulation
    from rotorswarm.sim.scenario import Scenario, build_simulation, list_scenarios, load_scenario, scenario_from_table
    from rotorswarm.trajectory import Circle, Hover, Lemniscate, Planner, Trajectory, Waypoints
    from rotorswarm.vehicle.airframe import Airframe, list_airframes, load_airframe
    from rotorswarm.vehicle.allocation import Allocator
    from rotorswarm.vehicle.dynamics import Multirotors
