"""Inertial measurement unit: gyroscope and accelerometer with white noise, bias and bias drift.

    gyro  = ω + b_g + n_g,        ḃ_g = w_g  (random walk)
    accel = Rᵀ(a + g e3) + b_a + n_a,   ḃ_a = w_a

where ``a`` is the world-frame acceleration, so a vehicle at rest reads ``+g`` along body z.
Noise densities are per √Hz; the discrete standard deviations follow from the sample period.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rotorswarm.errors import ConfigError

NOISE_FIELDS = (
    "gyro_noise_density",
    "gyro_bias_init",
    "gyro_bias_walk",
    "accel_noise_density",
    "accel_bias_init",
    "accel_bias_walk",
)  # the IMU's noise and bias parameters, as scenario files name them


@dataclass
class IMU:
    n: int = 1
    rate_hz: float = 120.0
    gyro_noise_density: float = 0.003  # rad/s/√Hz
    gyro_bias_init: float = 0.01  # rad/s, std of the initial bias
    gyro_bias_walk: float = 0.0005  # rad/s²/√Hz
    accel_noise_density: float = 0.03  # m/s²/√Hz
    accel_bias_init: float = 0.05  # m/s²
    accel_bias_walk: float = 0.002  # m/s³/√Hz
    gravity: float = 9.81
    rng: np.random.Generator = field(default_factory=np.random.default_rng)
    gyro_bias: np.ndarray = field(init=False)
    accel_bias: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ConfigError("sensing.imu.rate_hz", f"must be > 0, got {self.rate_hz}")
        for name in NOISE_FIELDS:
            # A float, or one value per vehicle (an (n, 1) column) for the trials of a batched sweep.
            if np.any(np.asarray(getattr(self, name)) < 0):
                raise ConfigError(f"sensing.imu.{name}", "must be >= 0")
        self.gyro_bias = self.gyro_bias_init * self.rng.standard_normal((self.n, 3))
        self.accel_bias = self.accel_bias_init * self.rng.standard_normal((self.n, 3))

    def measure(
        self, angular_velocity: np.ndarray, acceleration: np.ndarray, attitude: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """One sample: ``(gyro (n, 3) rad/s, specific force (n, 3) m/s²)`` in the body frame."""
        dt = 1.0 / self.rate_hz
        sq = np.sqrt(dt)
        self.gyro_bias += self.gyro_bias_walk * sq * self.rng.standard_normal((self.n, 3))
        self.accel_bias += self.accel_bias_walk * sq * self.rng.standard_normal((self.n, 3))
        gyro = angular_velocity + self.gyro_bias + self.gyro_noise_density / sq * self.rng.standard_normal((self.n, 3))
        f_world = acceleration.copy()
        f_world[:, 2] += self.gravity
        f_body = np.vecmat(f_world, attitude)  # Rᵀ f
        accel = f_body + self.accel_bias + self.accel_noise_density / sq * self.rng.standard_normal((self.n, 3))
        return gyro, accel
