"""What the environments share, batched over N vehicles: action levels, observations, reward, termination.

Everything here takes arrays with a leading vehicle axis, so the single environments (N = 1) and the
vectorised one (N vehicles of one batched plant) compute the same numbers the same way.

Action levels (every action is a ``Box(-1, 1)`` vector, clipped to it; ``a = 0`` is hover):

``"rotor_speeds"`` (M values)
    ``Ω_i = Ω_h + a_i (Ω_max − Ω_h)`` for ``a_i ≥ 0`` and ``Ω_h + a_i (Ω_h − Ω_min)`` below, with the
    hover speed ``Ω_h`` of the nominal mass; sent to the motors as they are.
``"thrust_torque"`` (4 values)
    Collective thrust ``T = T_h (1 + a_0)`` (``T_h`` the nominal hover thrust, so ``[0, 2 T_h]``) and body
    torque ``τ_j = a_j τ_max,j``, where ``τ_max`` is half the torque the rotors can add about each axis
    around hover;
    through the nominal allocator (yaw yields first at saturation).
``"thrust_rates"`` (4 values)
    Thrust as above and body rates ``ω_des = a_{1:3} · rate_max`` (``rate_max`` default (4, 4, 2) rad/s),
    held by a proportional body-rate loop on the nominal inertia at the control rate, like a flight
    controller's rate (acro) mode: ``τ = J K_ω (ω_des − ω̂) + ω̂ × J ω̂``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rotorswarm.control.base import VehicleModel
from rotorswarm.errors import ConfigError
from rotorswarm.vehicle.airframe import Airframe
from rotorswarm.vehicle.allocation import Allocator

ACTION_LEVELS = ("rotor_speeds", "thrust_torque", "thrust_rates")

# Observation scaling: each entry is divided by its scale and clipped to [-1, 1].
VELOCITY_SCALE_M_S = 5.0
BODY_RATE_SCALE_RAD_S = 10.0
# Reward weights (see reward_and_termination).
W_VELOCITY, W_RATE, W_ACTION = 0.1, 0.05, 0.01
CRASH_REWARD = -10.0
GROUND_Z_M = 0.0


def clean_action(action: np.ndarray) -> np.ndarray:
    """Actions as float64, NaN → 0, clipped to [-1, 1]."""
    a = np.array(action, dtype=float)
    a[np.isnan(a)] = 0.0
    return np.clip(a, -1.0, 1.0, out=a)


def check_action_level(action: str) -> str:
    if action not in ACTION_LEVELS:
        raise ConfigError("action", f"must be one of {', '.join(ACTION_LEVELS)}, got {action!r}")
    return action


def check_positive(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(name, f"must be a number > 0, got {value!r}") from None
    if not (np.isfinite(v) and v > 0):
        raise ConfigError(name, f"must be a finite number > 0, got {value!r}")
    return v


@dataclass
class ActionMap:
    """Maps normalised actions ``(N, A)`` at one level to rotor-speed commands ``(N, M)``."""

    level: str
    airframe: Airframe
    model: VehicleModel
    allocator: Allocator
    rate_max: np.ndarray  # (3,) rad/s
    rate_gain: np.ndarray  # (3,) 1/s

    def __post_init__(self) -> None:
        check_action_level(self.level)
        self.rate_max = np.broadcast_to(np.asarray(self.rate_max, float), (3,)).copy()
        self.rate_gain = np.broadcast_to(np.asarray(self.rate_gain, float), (3,)).copy()
        for name, arr in (("rate_max", self.rate_max), ("rate_gain", self.rate_gain)):
            if not (np.isfinite(arr).all() and (arr > 0).all()):
                raise ConfigError(name, f"must be finite and > 0, got {arr.tolist()}")
        mot = self.airframe.motor
        self.m = self.airframe.n_rotors
        self.hover_thrust = self.model.mass * self.model.gravity
        self.hover_speed = float(np.sqrt(self.hover_thrust / np.sum(self.airframe.c_T)))
        if not mot.omega_min < self.hover_speed < mot.omega_max:
            raise ConfigError("airframe", "the nominal hover speed lies outside the motor's speed range")
        self.up = mot.omega_max - self.hover_speed
        self.down = self.hover_speed - mot.omega_min
        # Half the torque the rotors can add about each axis around hover (every ω² moved by the smaller margin).
        margin = min(mot.omega_max**2 - self.hover_speed**2, self.hover_speed**2 - mot.omega_min**2)
        self.torque_max = np.abs(self.allocator.B[1:]).sum(axis=1) * margin / 2.0
        self.inertia = np.asarray(self.model.inertia, float)

    @property
    def size(self) -> int:
        return self.m if self.level == "rotor_speeds" else 4

    def rotor_speeds(self, action: np.ndarray, angular_velocity: np.ndarray) -> np.ndarray:
        """Rotor-speed commands for clipped actions ``(N, A)``; ``angular_velocity`` (N, 3) is the estimate."""
        a = np.clip(action, -1.0, 1.0)
        if self.level == "rotor_speeds":
            return self.hover_speed + np.where(a >= 0, a * self.up, a * self.down)
        thrust = self.hover_thrust * (1.0 + a[:, 0])
        if self.level == "thrust_torque":
            torque = a[:, 1:4] * self.torque_max
        else:
            w = angular_velocity
            jw = w @ self.inertia.T
            err = a[:, 1:4] * self.rate_max - w
            torque = (err * self.rate_gain) @ self.inertia.T + np.cross(w, jw)
        return self.allocator(thrust, torque)


def observation_size(action_size: int, previous_action: bool) -> int:
    return 18 + (action_size if previous_action else 0)


def observe(
    position: np.ndarray,
    velocity: np.ndarray,
    attitude: np.ndarray,
    angular_velocity: np.ndarray,
    ref_position: np.ndarray,
    ref_velocity: np.ndarray,
    previous_action: np.ndarray | None,
    far_m: float,
) -> np.ndarray:
    """``(N, D)`` float32 observation in [-1, 1]: position error / far_m, velocity error / 5 m/s, R (row-major),
    body rates / 10 rad/s, then the previous action if given."""
    n = position.shape[0]
    parts = [
        (position - ref_position) / far_m,
        (velocity - ref_velocity) / VELOCITY_SCALE_M_S,
        attitude.reshape(n, 9),
        angular_velocity / BODY_RATE_SCALE_RAD_S,
    ]
    if previous_action is not None:
        parts.append(previous_action)
    obs = np.concatenate(parts, axis=1)  # finite: the runner stops on a non-finite state
    return np.clip(obs, -1.0, 1.0, out=obs).astype(np.float32)


def reward_and_termination(
    position: np.ndarray,
    velocity: np.ndarray,
    attitude: np.ndarray,
    angular_velocity: np.ndarray,
    ref_position: np.ndarray,
    ref_velocity: np.ndarray,
    action: np.ndarray,
    far_m: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(reward (N,), terminated (N,), position error (N,))`` from the true state.

    ``r = 1 − ‖e_p‖/far_m − 0.1 ‖e_v‖ − 0.05 ‖ω‖ − 0.01 ‖a‖²/A``; a crash (on the ground z ≤ 0, tilt
    beyond 90°, farther than ``far_m`` from the reference, or a non-finite state) ends the episode with
    ``r = −10``.
    """
    ep = _norm(position - ref_position)
    ev = _norm(velocity - ref_velocity)
    wn = _norm(angular_velocity)
    a = np.clip(action, -1.0, 1.0)
    an = np.einsum("ij,ij->i", a, a) / a.shape[1]
    reward = 1.0 - ep / far_m - W_VELOCITY * ev - W_RATE * wn - W_ACTION * an
    # A non-finite state compares False everywhere: the last test catches it.
    crashed = (position[:, 2] <= GROUND_Z_M) | (attitude[:, 2, 2] < 0.0) | ~(ep <= far_m)
    reward = np.where(crashed, CRASH_REWARD, reward)
    return reward, crashed, ep


def _norm(x: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("ij,ij->i", x, x))
