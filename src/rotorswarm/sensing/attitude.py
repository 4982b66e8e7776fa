"""Attitude estimation: a complementary filter on SO(3) (Mahony, Hamel & Pflimlin 2008).

The gyroscope propagates the estimate, the motion-capture attitude corrects it and the gyro bias:

    R̂⁺ = R̂ exp(hat((ω_gyro − b̂ + k_P σ) Δt)),    b̂⁺ = b̂ − k_I σ Δt,
    σ = vee(P_a(R̂ᵀ R_meas)),   P_a(M) = (M − Mᵀ)/2.

For small errors σ is the rotation vector from R̂ to the measurement, so the correction is a
first-order pull with time constant 1/k_P; k_I integrates the gyro bias away.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rotorswarm.errors import ConfigError
from rotorswarm.geometry import expm_so3, reorthonormalize, vee


@dataclass
class ComplementaryFilter:
    n: int = 1
    k_p: float = 5.0
    k_i: float = 0.5
    attitude: np.ndarray = field(init=False)
    gyro_bias: np.ndarray = field(init=False)
    initialised: bool = field(default=False, init=False)

    def __post_init__(self) -> None:
        if self.k_p < 0 or self.k_i < 0:
            raise ConfigError("sensing.attitude_filter", "gains k_p and k_i must be >= 0")
        self.attitude = np.tile(np.eye(3), (self.n, 1, 1))
        self.gyro_bias = np.zeros((self.n, 3))

    def propagate(self, gyro: np.ndarray, dt: float) -> None:
        if not self.initialised:
            return
        self.attitude = self.attitude @ expm_so3((gyro - self.gyro_bias) * dt)

    def correct(self, measured: np.ndarray, dt: float) -> None:
        if not self.initialised:
            self.attitude = measured.copy()
            self.initialised = True
            return
        sigma = vee(np.swapaxes(self.attitude, 1, 2) @ measured)
        self.attitude = reorthonormalize(self.attitude @ expm_so3(self.k_p * dt * sigma))
        self.gyro_bias = self.gyro_bias - self.k_i * dt * sigma
