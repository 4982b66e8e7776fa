"""Controllers. Every controller implements :class:`~rotorswarm.control.base.Controller` and registers itself
with :func:`~rotorswarm.control.registry.register_controller` where it is defined; importing this package
registers the built-in ones."""

from __future__ import annotations

from rotorswarm.control.base import Command, Controller, Reference, StateEstimate, VehicleModel
from rotorswarm.control.geotrack import GeoTrack
from rotorswarm.control.mpc import NominalMPC, RobustMPC, TubeMPC
from rotorswarm.control.obstacle_mpc import ObstacleMPC
from rotorswarm.control.pid import CascadedPID
from rotorswarm.control.registry import (
    CONTROLLERS,
    controller_descriptions,
    controller_parameters,
    make_controller,
    register_controller,
)
from rotorswarm.control.robor import OutputRegulation, RobOR, RobORPlus

__all__ = [
    "CONTROLLERS",
    "CascadedPID",
    "Command",
    "Controller",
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
