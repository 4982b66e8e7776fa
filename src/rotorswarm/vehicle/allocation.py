"""Rotor allocation: wrench ↔ rotor speeds, built from rotor geometry (2.7)–(2.10).

For rotor ``i`` at body position ``(x_i, y_i)`` with thrust ``F_i = c_T ω_i²`` along body z and
reaction torque ``spin_i c_Q ω_i²`` about body z, the collective thrust and body torque are

    T   = Σ F_i,   τ_x = Σ y_i F_i,   τ_y = −Σ x_i F_i,   τ_z = Σ spin_i (c_Q/c_T) F_i,

which is (2.7) for the quadrotor and (2.9) for the hexarotor. In rotor speeds squared this is the
matrix of (2.8)/(2.10).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numba as nb
import numpy as np

if TYPE_CHECKING:  # for the annotations only: airframe.py checks a rotor layout with allocation_matrix
    from rotorswarm.vehicle.airframe import Airframe


@nb.njit(cache=True)
def _allocate(thrust, torque, B_pinv, lo, hi, omega, flags):
    """Yaw-last allocation per vehicle: ``ω² = B⁺(T, τx, τy, 0) + s B⁺(0, 0, 0, τz)`` with the largest
    ``s ∈ [0, 1]`` keeping every rotor in ``[lo, hi]``, then clipped; ``flags = (yaw limited,
    saturated)``. Non-finite inputs command ``lo`` (idle) and count as saturated."""
    m = B_pinv.shape[0]
    base = np.empty(m)
    yaw = np.empty(m)
    for i in range(thrust.shape[0]):
        T, tx, ty, tz = thrust[i], torque[i, 0], torque[i, 1], torque[i, 2]
        ok = np.isfinite(T) and np.isfinite(tx) and np.isfinite(ty) and np.isfinite(tz)
        if not ok:
            T = tx = ty = tz = 0.0
        s = 1.0
        for j in range(m):
            base[j] = B_pinv[j, 0] * T + B_pinv[j, 1] * tx + B_pinv[j, 2] * ty
            yaw[j] = tz * B_pinv[j, 3]
            if yaw[j] > 0:
                s = min(s, (hi - base[j]) / yaw[j])
            elif yaw[j] < 0:
                s = min(s, (lo - base[j]) / yaw[j])
        s = max(s, 0.0)
        clipped = False
        for j in range(m):
            w2 = base[j] + s * yaw[j]
            if w2 < lo - 1e-9 or w2 > hi + 1e-9:
                clipped = True
            omega[i, j] = np.sqrt(min(max(w2, lo), hi))
        flags[i, 0] = s < 1.0
        flags[i, 1] = clipped or s < 1.0 or not ok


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
        thrust = np.ascontiguousarray(thrust, dtype=float).reshape(-1)
        torque = np.ascontiguousarray(torque, dtype=float).reshape(-1, 3)
        omega = np.empty((len(thrust), self.B_pinv.shape[0]))
        flags = np.empty((len(thrust), 2), dtype=np.bool_)
        _allocate(thrust, torque, self.B_pinv, self._lo, self._hi, omega, flags)
        self.command_count += len(thrust)
        self.yaw_limited_count += int(np.count_nonzero(flags[:, 0]))
        self.saturated_count += int(np.count_nonzero(flags[:, 1]))
        return omega

    def speeds_to_wrench(self, omega: np.ndarray) -> np.ndarray:
        """``(N, 4)`` thrust and torque produced by rotor speeds ``(N, M)`` on the nominal geometry."""
        return (np.asarray(omega, float) ** 2) @ self.B.T
