"""Motion capture (Vicon/OptiTrack, thesis 2.2.1): pose at a fixed rate with noise and latency,
and velocity by filtered differentiation of the position messages."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from rotorswarm.errors import ConfigError
from rotorswarm.geometry import expm_so3


@dataclass
class MotionCapture:
    """Pose measurements of ``n`` bodies every ``1/rate_hz`` s, delivered ``latency_s`` later.

    Position noise is Gaussian (std ``position_noise_m`` per axis); attitude noise is a random rotation
    ``exp(hat(δ))`` with δ Gaussian (std ``attitude_noise_rad`` per axis).
    """

    n: int = 1
    rate_hz: float = 120.0
    latency_s: float = 0.008
    position_noise_m: float = 0.0005
    attitude_noise_rad: float = 0.002
    rng: np.random.Generator = field(default_factory=np.random.default_rng)
    _queue: deque = field(default_factory=deque, init=False, repr=False)
    _latest: tuple[float, np.ndarray, np.ndarray] | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ConfigError("sensing.mocap.rate_hz", f"must be > 0, got {self.rate_hz}")
        if self.latency_s < 0:
            raise ConfigError("sensing.mocap.latency_s", "must be >= 0")

    def sample(self, t: float, position: np.ndarray, attitude: np.ndarray) -> None:
        """Take a measurement of the true pose at time ``t``."""
        p = position + self.position_noise_m * self.rng.standard_normal((self.n, 3))
        R = attitude @ expm_so3(self.attitude_noise_rad * self.rng.standard_normal((self.n, 3)))
        self._queue.append((t, p, R))

    def latest(self, t: float) -> tuple[float, np.ndarray, np.ndarray] | None:
        """Newest measurement ``(t_sample, position, attitude)`` that has arrived by time ``t``."""
        while self._queue and self._queue[0][0] + self.latency_s <= t + 1e-12:
            self._latest = self._queue.popleft()
        return self._latest


@dataclass
class VelocityFilter:
    """Velocity from successive positions: backward difference then a first-order low-pass.

    ``cutoff_hz`` sets the low-pass; the filter restarts when the time step is not positive.
    """

    n: int = 1
    cutoff_hz: float = 12.0
    _last: tuple[float, np.ndarray] | None = field(default=None, init=False, repr=False)
    velocity: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        if not self.cutoff_hz > 0:
            raise ConfigError("sensing.velocity_cutoff_hz", f"must be > 0, got {self.cutoff_hz}")
        self.velocity = np.zeros((self.n, 3))

    def update(self, t: float, position: np.ndarray) -> np.ndarray:
        if self._last is not None and t > self._last[0]:
            dt = t - self._last[0]
            raw = (position - self._last[1]) / dt
            alpha = 1.0 - np.exp(-2.0 * np.pi * self.cutoff_hz * dt)
            self.velocity = self.velocity + alpha * (raw - self.velocity)
        self._last = (t, position.copy())
        return self.velocity
