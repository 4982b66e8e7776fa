"""Controllers. Every controller implements :class:`~rotorswarm.control.base.Controller` and registers itself
with :func:`~rotorswarm.control.registry.register_controller` where it is defined; the built-in ones are
registered by name with the package (:data:`~rotorswarm.control.registry.BUILTIN`).

Importing this package is cheap: the controller classes (``GeoTrack``, ``RobORPlus``, …) and their
modules — numba's kernels, the QP and NLP solvers — are imported on first use, when a name is looked
up here or a controller is built (:func:`make_controller`, ``CONTROLLERS[name]``).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from rotorswarm.control.base import Command, Controller, ControllerError, Reference, StateEstimate, VehicleModel
from rotorswarm.control.registry import (
    CONTROLLERS,
    controller_descriptions,
    controller_parameters,
    make_controller,
    register_controller,
)

if TYPE_CHECKING:
    from rotorswarm.control.geotrack import GeoTrack
    from rotorswarm.control.mpc import NominalMPC, RobustMPC, TubeMPC
    from rotorswarm.control.obstacle_mpc import ObstacleMPC
    from rotorswarm.control.pid import CascadedPID
    from rotorswarm.control.robor import OutputRegulation, RobOR, RobORPlus

# Controller class → the module that defines it (imported by ``__getattr__`` on first use).
_LAZY: dict[str, str] = {
    "GeoTrack": "rotorswarm.control.geotrack",
    "CascadedPID": "rotorswarm.control.pid",
    "OutputRegulation": "rotorswarm.control.robor",
    "RobOR": "rotorswarm.control.robor",
    "RobORPlus": "rotorswarm.control.robor",
    "NominalMPC": "rotorswarm.control.mpc",
    "TubeMPC": "rotorswarm.control.mpc",
    "RobustMPC": "rotorswarm.control.mpc",
    "ObstacleMPC": "rotorswarm.control.obstacle_mpc",
}


def __getattr__(name: str) -> Any:
    """Import a controller class on first use (PEP 562)."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "CONTROLLERS",
    "CascadedPID",
    "Command",
    "Controller",
    "ControllerError",
    "GeoTrack",
    "NominalMPC",
    "ObstacleMPC",
    "OutputRegulation",
    "Reference",
    "RobOR",
    "RobORPlus",
    "RobustMPC",
    "StateEstimate",
    "TubeMPC",
    "VehicleModel",
    "controller_descriptions",
    "controller_parameters",
    "make_controller",
    "register_controller",
]
