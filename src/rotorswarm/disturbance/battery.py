"""Draining battery with open-loop motor controllers (thesis 2.3, 3.6.1).

The brushless controllers run open loop: as the LiPo voltage sags, each rotor spins below its
command. We model the ratio of actual to commanded speed, the motor efficiency η, as falling
linearly across repeated trials (and optionally within a run):

    η(trial, t) = η_full − (η_full − η_empty) · trial/(n_trials − 1) − drain_per_s · t
"""

from __future__ import annotations

from dataclasses import dataclass

from rotorswarm.errors import ConfigError


@dataclass(frozen=True)
class Battery:
    efficiency_full: float = 1.0
    efficiency_empty: float = 1.0
    n_trials: int = 1
    trial: int = 0
    drain_per_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("efficiency_full", "efficiency_empty"):
            v = getattr(self, name)
            if not 0.3 <= v <= 1.2:
                raise ConfigError(f"disturbances.battery.{name}", f"must lie in [0.3, 1.2], got {v}")
        if self.n_trials < 1 or not 0 <= self.trial < self.n_trials:
            raise ConfigError("disturbances.battery.trial", f"must lie in [0, {self.n_trials - 1}]")

    def efficiency(self, t: float = 0.0) -> float:
        frac = self.trial / (self.n_trials - 1) if self.n_trials > 1 else 0.0
        eta = self.efficiency_full - (self.efficiency_full - self.efficiency_empty) * frac
        return max(0.3, eta - self.drain_per_s * t)
