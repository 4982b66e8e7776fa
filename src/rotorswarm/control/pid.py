"""Cascaded PID of thesis 2.2.2, (2.11)–(2.14) (Michael et al. 2010): a small-angle baseline.

Position loop (2.13): ``r̈_des = k_p e + k_i ∫e + k_d ė`` with ``e = r_T − r`` and the reference
acceleration as feedforward. Desired roll and pitch from the small-angle inversion (2.14a,b):

    φ_des = (r̈₁ sin ψ_T − r̈₂ cos ψ_T) / g,   θ_des = (r̈₁ cos ψ_T + r̈₂ sin ψ_T) / g,

and collective thrust ``T = m (g + r̈₃)`` — (2.14c) written in force rather than rotor-speed units,
with no tilt compensation. Attitude loop (2.11): PD on Z-Y-X Euler angles and body rates, whose
outputs are angular accelerations scaled by the model inertia into torques (the ``Δω`` of (2.12)
mapped through the allocation). Small-angle by design: it degrades beyond about 20–30° of tilt.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rotorswarm.control.base import Command, Controller, Reference, StateEstimate, positive_gain
from rotorswarm.control.laws import wrap_angle
from rotorswarm.control.registry import register_controller
from rotorswarm.geometry import rotation_to_euler


@register_controller("pid", "cascaded small-angle PID, thesis 2.2.2 (Michael et al. 2010)")
@dataclass
class CascadedPID(Controller):
    """Near-hover cascaded PID. Position gains in 1/s², 1/s³, 1/s; attitude gains in 1/s², 1/s."""

    kp: np.ndarray | float = (4.0, 4.0, 6.0)
    ki: np.ndarray | float = (0.5, 0.5, 1.0)
    kd: np.ndarray | float = (3.5, 3.5, 4.5)
    k_att: np.ndarray | float = (110.0, 110.0, 30.0)
    k_rate: np.ndarray | float = (18.0, 18.0, 10.0)
    integral_limit: float = 2.0
    max_tilt_deg: float = 60.0

    def __post_init__(self) -> None:
        self._kp = positive_gain("pid.kp", self.kp)
        self._ki = positive_gain("pid.ki", self.ki)
        self._kd = positive_gain("pid.kd", self.kd)
        self._katt = positive_gain("pid.k_att", self.k_att)
        self._krate = positive_gain("pid.k_rate", self.k_rate)
        self._integral = np.zeros((self.n, 3))
        self._last_t: float | None = None

    def reset(self) -> None:
        super().reset()
        self._integral[:] = 0.0
        self._last_t = None

    def update(self, t: float, est: StateEstimate, ref: Reference) -> Command:
        m, g = self.model.mass, self.model.gravity
        dt = 0.0 if self._last_t is None else t - self._last_t
        self._last_t = t
        e = ref.position - est.position
        de = ref.velocity - est.velocity
        self._integral = np.clip(self._integral + e * dt, -self.integral_limit, self.integral_limit)
        acc = ref.acceleration + self._kp * e + self._ki * self._integral + self._kd * de
        psi = ref.yaw
        s, c = np.sin(psi), np.cos(psi)
        lim = np.deg2rad(self.max_tilt_deg)
        phi_des = np.clip((acc[:, 0] * s - acc[:, 1] * c) / g, -lim, lim)
        theta_des = np.clip((acc[:, 0] * c + acc[:, 1] * s) / g, -lim, lim)
        thrust = np.maximum(m * (g + acc[:, 2]), 0.0)
        eul = rotation_to_euler(est.attitude)
        err = np.stack([phi_des - eul[:, 0], theta_des - eul[:, 1], wrap_angle(psi - eul[:, 2])], axis=1)
        rate_des = np.zeros_like(est.angular_velocity)
        rate_des[:, 2] = ref.yaw_rate
        alpha = self._katt * err + self._krate * (rate_des - est.angular_velocity)
        torque = alpha @ self.model.inertia.T
        self.telemetry = {"roll_des": phi_des, "pitch_des": theta_des}
        return Command(thrust, torque)
