"""External forces and torques switched on and off on a schedule (the hanging weights of Exp. 1)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rotorswarm.errors import ConfigError


@dataclass(frozen=True)
class WrenchStep:
    """A force (world frame, N) and torque (body frame, N m) applied from ``t_on`` to ``t_off``."""

    t_on: float
    t_off: float = float("inf")
    force: np.ndarray = field(default_factory=lambda: np.zeros(3))
    torque: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        if not self.t_off > self.t_on:
            raise ConfigError("disturbances.wrench.t_off_s", f"must be after t_on_s ({self.t_on})")


@dataclass(frozen=True)
class ScheduledWrench:
    steps: tuple[WrenchStep, ...] = ()

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        f = np.zeros(3)
        tau = np.zeros(3)
        for s in self.steps:
            if s.t_on <= t < s.t_off:
                f = f + s.force
                tau = tau + s.torque
        return f, tau
