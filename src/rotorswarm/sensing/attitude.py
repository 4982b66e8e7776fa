"""Attitude estimation: a complementary filter on SO(3) (Mahony, Hamel & Pflimlin 2008).

The gyroscope propagates the estimate, the motion-capture attitude corrects it and the gyro bias:

    R̂⁺ = R̂ exp(hat((ω_gyro − b̂ + k_P σ) Δt)),    b̂⁺ = b̂ − k_I σ Δt,
    σ = vee(P_a(R̂ᵀ R_meas)),   P_a(M) = (M − Mᵀ)/2.

For small errors σ is the rotation vector from R̂ to the measurement, so the correction is a
first-order pull with time constant 1/k_P; k_I integrates the gyro bias away.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba as nb
import numpy as np

from rotorswarm.errors import ConfigError
from rotorswarm.geometry import rodrigues


@nb.njit(cache=True)
def _times_exp(R, wx, wy, wz, E, out):
    """``out = R exp(hat(w))`` for one ``(3, 3)`` R (``E`` is scratch)."""
    rodrigues(wx, wy, wz, E)
    for r in range(3):
        for c in range(3):
            out[r, c] = R[r, 0] * E[0, c] + R[r, 1] * E[1, c] + R[r, 2] * E[2, c]


@nb.njit(cache=True)
def _propagate(R, gyro, bias, dt):
    """In place: ``R ← R exp(hat((ω_gyro − b̂) Δt))`` for every vehicle."""
    E = np.empty((3, 3))
    out = np.empty((3, 3))
    for i in range(R.shape[0]):
        w = (gyro[i, 0] - bias[i, 0]) * dt, (gyro[i, 1] - bias[i, 1]) * dt, (gyro[i, 2] - bias[i, 2]) * dt
        _times_exp(R[i], w[0], w[1], w[2], E, out)
        R[i] = out


@nb.njit(cache=True)
def _correct(R, measured, bias, kp_dt, ki_dt):
    """In place: ``σ = vee(P_a(R̂ᵀ R_meas))``, ``R̂ ← R̂ exp(hat(k_P Δt σ))`` kept orthonormal by one
    Newton step ``R (3I − RᵀR)/2``, and ``b̂ ← b̂ − k_I Δt σ``."""
    E = np.empty((3, 3))
    out = np.empty((3, 3))
    M = np.empty((3, 3))
    for i in range(R.shape[0]):
        Ri, Rm = R[i], measured[i]
        for r in range(3):
            for c in range(3):
                M[r, c] = Ri[0, r] * Rm[0, c] + Ri[1, r] * Rm[1, c] + Ri[2, r] * Rm[2, c]  # R̂ᵀ R_meas
        s0 = 0.5 * (M[2, 1] - M[1, 2])
        s1 = 0.5 * (M[0, 2] - M[2, 0])
        s2 = 0.5 * (M[1, 0] - M[0, 1])
        _times_exp(Ri, kp_dt * s0, kp_dt * s1, kp_dt * s2, E, out)
        for r in range(3):  # M = outᵀ out
            for c in range(3):
                M[r, c] = out[0, r] * out[0, c] + out[1, r] * out[1, c] + out[2, r] * out[2, c]
        for r in range(3):  # R̂ = 1.5 out − 0.5 out (outᵀ out)
            for c in range(3):
                Ri[r, c] = 1.5 * out[r, c] - 0.5 * (out[r, 0] * M[0, c] + out[r, 1] * M[1, c] + out[r, 2] * M[2, c])
        bias[i, 0] -= ki_dt * s0
        bias[i, 1] -= ki_dt * s1
        bias[i, 2] -= ki_dt * s2


@dataclass
class ComplementaryFilter:
    """The filter above for ``n`` vehicles, updated in place (compiled kernels).

    Parameters
    ----------
    n : int
        Number of vehicles.
    k_p : float
        Proportional gain (1/s): the pull towards the measured attitude.
    k_i : float
        Integral gain (1/s²) of the gyro-bias estimate.

    Attributes
    ----------
    attitude : ndarray, shape (n, 3, 3)
        The estimate R̂ (body to world).
    gyro_bias : ndarray, shape (n, 3)
        The gyro-bias estimate b̂ (rad/s).
    initialised : bool
        Whether a first measurement has set R̂.
    """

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
        _propagate(self.attitude, np.ascontiguousarray(gyro, dtype=float), self.gyro_bias, float(dt))

    def correct(self, measured: np.ndarray, dt: float) -> None:
        measured = np.ascontiguousarray(measured, dtype=float)
        if not self.initialised:
            self.attitude = measured.copy()
            self.initialised = True
            return
        _correct(self.attitude, measured, self.gyro_bias, float(self.k_p * dt), float(self.k_i * dt))
