"""State estimation from motion capture and IMU, and the perfect-state switch for unit tests.

* position: latest motion-capture position, extrapolated to now with the velocity estimate (this
  also compensates the capture latency);
* velocity: filtered differentiation of the capture positions (:class:`VelocityFilter`);
* attitude and gyro bias: :class:`ComplementaryFilter` (gyro + capture attitude);
* angular velocity: gyro minus estimated bias;
* acceleration: accelerometer rotated to the world frame, gravity removed, low-pass filtered.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rotorswarm.control.base import StateEstimate
from rotorswarm.sensing.attitude import ComplementaryFilter
from rotorswarm.sensing.imu import IMU
from rotorswarm.sensing.mocap import MotionCapture, VelocityFilter


@dataclass
class Estimator:
    mocap: MotionCapture
    imu: IMU
    velocity_filter: VelocityFilter
    attitude_filter: ComplementaryFilter
    accel_cutoff_hz: float = 15.0
    gravity: float = 9.81
    _t_meas: float | None = field(default=None, init=False)
    _pos: np.ndarray = field(init=False)
    _acc: np.ndarray = field(init=False)
    _rate: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        n = self.mocap.n
        self._pos = np.zeros((n, 3))
        self._acc = np.zeros((n, 3))
        self._rate = np.zeros((n, 3))

    @property
    def ready(self) -> bool:
        return self._t_meas is not None and self.attitude_filter.initialised

    def on_mocap(self, t: float) -> None:
        m = self.mocap.latest(t)
        if m is None or (self._t_meas is not None and m[0] <= self._t_meas):
            return
        dt = 0.0 if self._t_meas is None else m[0] - self._t_meas
        self._t_meas, self._pos = m[0], m[1]
        self.velocity_filter.update(m[0], m[1])
        self.attitude_filter.correct(m[2], dt)

    def on_imu(self, gyro: np.ndarray, accel: np.ndarray) -> None:
        dt = 1.0 / self.imu.rate_hz
        self.attitude_filter.propagate(gyro, dt)
        self._rate = gyro - self.attitude_filter.gyro_bias
        a_world = np.matvec(self.attitude_filter.attitude, accel)
        a_world[:, 2] -= self.gravity
        alpha = 1.0 - np.exp(-2.0 * np.pi * self.accel_cutoff_hz * dt)
        self._acc = self._acc + alpha * (a_world - self._acc)

    def estimate(self, t: float) -> StateEstimate:
        v = self.velocity_filter.velocity
        lead = 0.0 if self._t_meas is None else t - self._t_meas
        return StateEstimate(
            position=self._pos + v * lead,
            velocity=v.copy(),
            attitude=self.attitude_filter.attitude.copy(),
            angular_velocity=self._rate.copy(),
            acceleration=self._acc.copy(),
        )


def perfect_estimate(position, velocity, attitude, angular_velocity, acceleration) -> StateEstimate:
    """The true state, as a :class:`StateEstimate` (the perfect-state switch)."""
    return StateEstimate(
        position.copy(), velocity.copy(), attitude.copy(), angular_velocity.copy(), acceleration.copy()
    )
