"""Controllers. Every controller implements :class:`~rotorswarm.control.base.Controller`."""

from __future__ import annotations

import dataclasses
from typing import Any

from rotorswarm.control.base import Command, Controller, Reference, StateEstimate, VehicleModel
from rotorswarm.control.geotrack import GeoTrack
from rotorswarm.control.mpc import NominalMPC, RobustMPC, TubeMPC
from rotorswarm.control.obstacle_mpc import ObstacleMPC
from rotorswarm.control.pid import CascadedPID
from rotorswarm.control.robor import OutputRegulation, RobOR, RobORPlus
from rotorswarm.errors import ConfigError

CONTROLLERS: dict[str, type[Controller]] = {
    "geotrack": GeoTrack,
    "pid": CascadedPID,
    "backstepping": OutputRegulation,
    "robor": RobOR,
    "robor+": RobORPlus,
    "mpc": NominalMPC,
    "tube-mpc": TubeMPC,
    "robust-mpc": RobustMPC,
    "obstacle-mpc": ObstacleMPC,
}

CONTROLLER_DESCRIPTIONS = {
    "geotrack": "geometric tracking on SE(3), thesis 2.2.3 (Lee et al. 2010)",
    "pid": "cascaded small-angle PID, thesis 2.2.2 (Michael et al. 2010)",
    "backstepping": "backstepping position + SO(3) output-regulation attitude, thesis 3.2, no estimate",
    "robor": "RobOR: 3.2 plus the integral force-disturbance estimate, thesis 3.3",
    "robor+": "RobOR+: 3.2 plus the 6D momentum-residual wrench observer in both loops, thesis 3.4",
    "mpc": "MPC position control at 50 Hz, N = 12, SO(3) attitude control, thesis 4.2-4.3",
    "tube-mpc": "tube MPC: LQR feedback, mRPI-tightened constraints, thesis 4.4",
    "robust-mpc": "MPC with the 6D wrench observer in both loops, thesis 4.5",
    "obstacle-mpc": "robust MPC with obstacle avoidance (IPOPT or SQP/DAQP), thesis 4.6",
}


def make_controller(
    name: str, model: VehicleModel, n: int = 1, params: dict[str, Any] | None = None, rate_hz: float = 100.0
) -> Controller:
    """Instantiate a registered controller by name; unknown names and parameters are refused."""
    if name not in CONTROLLERS:
        raise ConfigError("controller", f"unknown controller {name!r}; available: {', '.join(sorted(CONTROLLERS))}")
    cls = CONTROLLERS[name]
    params = dict(params or {})
    allowed = {f.name for f in dataclasses.fields(cls) if f.init} - {"model", "n", "rate_hz"}
    for key in params:
        if key not in allowed:
            raise ConfigError(
                f"controller_params.{key}",
                f"not a parameter of {name} (allowed: {', '.join(sorted(allowed))})",
            )
    return cls(model=model, n=n, rate_hz=rate_hz, **params)


__all__ = [
    "CONTROLLERS",
    "CascadedPID",
    "Command",
    "Controller",
    "GeoTrack",
    "OutputRegulation",
    "Reference",
    "RobOR",
    "RobORPlus",
    "StateEstimate",
    "VehicleModel",
    "make_controller",
]
