"""The MPC's boxes (4.2c)–(4.2d) and the obstacle-flight limits and weights (thesis 4.6–4.7).

The input box is given on the thrust acceleration ū (world frame); every problem here is posed in the
net acceleration a = ū − g e3 (erratum 10), so its bounds are the box shifted by the hover offset,
:meth:`MPCLimits.net_accel_bounds`, the one place that offset is written.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from rotorswarm.errors import ConfigError

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class MPCLimits:
    """(4.2c)–(4.2d): thrust-acceleration box and position/velocity box, per axis (world frame)."""

    accel_min: Vec3 = (-10.0, -10.0, 2.0)
    accel_max: Vec3 = (10.0, 10.0, 18.0)
    velocity: Vec3 = (3.0, 3.0, 2.0)
    position_min: Vec3 = (-4.0, -4.0, 0.2)
    position_max: Vec3 = (4.0, 4.0, 3.5)

    def __post_init__(self) -> None:
        lo, hi = np.array(self.accel_min, float), np.array(self.accel_max, float)
        if (lo >= hi).any():
            raise ConfigError("mpc.limits.accel_min", f"must be below accel_max: {lo.tolist()} vs {hi.tolist()}")
        if (np.array(self.velocity) <= 0).any():
            raise ConfigError("mpc.limits.velocity", "must be > 0")
        if (np.array(self.position_min) >= np.array(self.position_max)).any():
            raise ConfigError("mpc.limits.position_min", "must be below position_max")

    @staticmethod
    def from_table(table: Mapping[str, object], where: str = "limits") -> MPCLimits:
        """Limits from a scenario file's table (unset keys keep their defaults); ``where`` names the table."""
        allowed = {f.name for f in dataclasses.fields(MPCLimits)}
        for key in table:
            if key not in allowed:
                raise ConfigError(f"{where}.{key}", f"unknown (allowed: {', '.join(sorted(allowed))})")
        return MPCLimits(**{k: tuple(float(x) for x in v) for k, v in table.items()})

    def net_accel_bounds(self, gravity: float) -> tuple[np.ndarray, np.ndarray]:
        """The input box on the net acceleration ``a = ū − g e3``: ``(accel_min − g e3, accel_max − g e3)``."""
        g = np.array([0.0, 0.0, gravity])
        return np.array(self.accel_min) - g, np.array(self.accel_max) - g

    def bounds(self, gravity: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(a_lo, a_hi, p_lo, p_hi, v_max)`` as arrays: the net-acceleration box, the position box and the
        speed bound, in the order :class:`~rotorswarm.mpc.linear.BlockMPC` takes them."""
        a_lo, a_hi = self.net_accel_bounds(gravity)
        p_lo, p_hi = np.array(self.position_min, float), np.array(self.position_max, float)
        return a_lo, a_hi, p_lo, p_hi, np.array(self.velocity, float)


# Slower than the free-space square: with N = 12 at 50 Hz the horizon looks 0.24 s ahead, and the
# vehicle must be able to stop within what it sees (1.5 m/s at 6 m/s² needs 0.19 m).
OBSTACLE_LIMITS = MPCLimits(
    accel_min=(-6.0, -6.0, 4.0),
    accel_max=(6.0, 6.0, 15.8),
    velocity=(1.5, 1.5, 1.0),
    position_min=(-4.0, -4.0, 0.2),
    position_max=(4.0, 4.0, 2.5),
)
# Gentler than the free-space square (input 0.05, terminal (60, 12)): with bang-bang plans the vehicle's
# attitude lag carries it 0.2–0.4 m off the plan, into the keep-out discs.
OBSTACLE_WEIGHTS = {"input_weight": 0.5, "terminal_weight": (30.0, 12.0)}
# Tracking a global route's references at every step (per second of horizon, Q = (q_p, q_v) of
# :mod:`rotorswarm.mpc.obstacle_nlp`), and the span of the growing horizon (:mod:`rotorswarm.mpc.horizon`).
ROUTE_STAGE_WEIGHT = (40.0, 10.0)
LONG_HORIZON_S = 1.2
