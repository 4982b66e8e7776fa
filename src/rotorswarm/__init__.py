"""rotorswarm: robust nonlinear control, simulation and swarm runtime for multirotor UAVs.

The package follows the thesis "Onboard Robust Nonlinear Control for Multiple Multirotor UAVs";
modules cite the equations they implement by the thesis's numbers, e.g. (3.7).

Conventions: SI units, world frame with z up and gravity ``-g e3``, body frame x forward and z up,
rotation matrices ``R`` map body to world. Arrays carry a leading vehicle axis where a swarm needs it.
"""

from rotorswarm.errors import ConfigError

__all__ = ["ConfigError", "__version__"]
__version__ = "0.1.0"
