"""Rotor allocation: wrench ↔ rotor speeds, built from rotor geometry (2.7)–(2.10).

For rotor ``i`` at body position ``(x_i, y_i)`` with thrust ``F_i = c_T ω_i²`` along body z and
reaction torque ``spin_i c_Q ω_i²`` about body z, the collective thrust and body torque are

    T   = Σ F_i,   τ_x = Σ y_i F_i,   τ_y = −Σ x_i F_i,   τ_z = Σ spin_i (c_Q/c_T) F_i,

which is (2.7) for the quadrotor and (2.9) for the hexarotor. In rotor speeds squared this is the
matrix of (2.8)/(2.10).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rotorswarm.vehicle.airframe import Airframe


def force_allocation_matrix(af: Airframe) -> np.ndarray:
    """``(4, M)`` matrix from rotor thrusts ``F_i`` (N) to ``(T, τ_x, τ_y, τ_z)``, (2.7)/(2.9)."""
    p = af.rotor_positions
    km = af.c_Q / af.c_T
    return np.vstack([np.ones(af.n_rotors), p[:, 1], -p[:, 0], af.spins * km])


def allocation_matrix(af: Airframe) -> np.ndarray:
    """``(4, M)`` matrix from squared rotor speeds ``ω_i²`` to ``(T, τ_x, τ_y, τ_z)``, (2.8)/(2.10)."""
    return force_allocation_matrix(af) * af.c_T[None, :]


@dataclass
class Allocator:
    """Maps a commanded collective thrust and body torque to rotor speed commands.

    Uses the (pseudo-)inverse of :func:`allocation_matrix` (exact inverse for a quadrotor, minimum-norm
    for more rotors). When a rotor would leave ``[ω_min, ω_max]`` the yaw torque is scaled down first
    (roll, pitch and thrust keep priority), then speeds are clipped. Every saturated command is counted.

    Parameters
    ----------
    airframe : Airframe
        The rotor geometry and motor limits (the controller's nominal airframe).

    Attributes
    ----------
    B : ndarray, shape (4, M)
        The allocation matrix (2.8)/(2.10), ``ω²`` → ``(T, τ)``.
    B_pinv : ndarray, shape (M, 4)
        Its pseudo-inverse.
    saturated_count : int
        Commands that were saturated (clipped, yaw-limited or non-finite).
    yaw_limited_count : int
        Commands whose yaw torque was scaled down.
    command_count : int
        Commands allocated (one per vehicle per call).
    """

    airframe: Airframe
    B: np.ndarray = field(init=False)
    B_pinv: np.ndarray = field(init=False)
    saturated_count: int = field(default=0, init=False)
    yaw_limited_count: int = field(default=0, init=False)
    command_count: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        self.B = allocation_matrix(self.airframe)
        self.B_pinv = np.linalg.pinv(self.B)
        self._lo = self.airframe.motor.omega_min**2
        self._hi = self.airframe.motor.omega_max**2

    def wrench_to_speed_squared(self, thrust: np.ndarray, torque: np.ndarray) -> np.ndarray:
        """Unconstrained ``ω²`` (may be negative or too large) for ``(N,)`` thrust and ``(N, 3)`` torque."""
        w = np.concatenate([np.asarray(thrust, float)[:, None], np.asarray(torque, float)], axis=1)
        return w @ self.B_pinv.T

    def __call__(self, thrust: np.ndarray, torque: np.ndarray) -> np.ndarray:
        """Rotor speed commands ``(N, M)`` in rad/s; never NaN (non-finite inputs command idle)."""
        thrust = np.asarray(thrust, float)
        torque = np.asarray(torque, float)
        ok = np.isfinite(thrust) & np.isfinite(torque).all(axis=1)
        thrust = np.where(ok, thrust, 0.0)
        torque = np.where(ok[:, None], torque, 0.0)
        base = self.wrench_to_speed_squared(thrust, np.column_stack([torque[:, :2], np.zeros(len(thrust))]))
        yaw = np.outer(torque[:, 2], self.B_pinv[:, 3])
        # Largest s in [0, 1] keeping base + s*yaw inside [lo, hi] for every rotor.
        with np.errstate(divide="ignore", invalid="ignore"):
            s_hi = np.where(yaw > 0, (self._hi - base) / yaw, np.where(yaw < 0, (self._lo - base) / yaw, np.inf))
        s = np.clip(np.min(s_hi, axis=1), 0.0, 1.0)
        w2 = base + s[:, None] * yaw
        clipped = (w2 < self._lo - 1e-9) | (w2 > self._hi + 1e-9)
        w2 = np.clip(w2, self._lo, self._hi)
        self.command_count += len(thrust)
        self.yaw_limited_count += int(np.count_nonzero(s < 1.0))
        self.saturated_count += int(np.count_nonzero(clipped.any(axis=1) | (s < 1.0) | ~ok))
        return np.sqrt(w2)

    def speeds_to_wrench(self, omega: np.ndarray) -> np.ndarray:
        """``(N, 4)`` thrust and torque produced by rotor speeds ``(N, M)`` on the nominal geometry."""
        return (np.asarray(omega, float) ** 2) @ self.B.T
