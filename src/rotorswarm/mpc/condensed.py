"""Condensed linear predictions: the states eliminated, ξ[1..n] = Ψ ξ[0] + Φ u, as in every MPC here.

Per axis the linear MPC's model is the double integrator of (4.2b)/(4.3) in the net acceleration
a = ū − g e3 (erratum 10),

    ξ[k+1] = A ξ[k] + B a[k],   A = [[1, Δt], [0, 1]],   B = [Δt²/2, Δt]ᵀ,

and the planner's the triple integrator in the jerk of (3.59) (:mod:`rotorswarm.control.planner`).
"""

from __future__ import annotations

import numpy as np


def double_integrator(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``A`` and ``B`` of (4.3) for one axis."""
    return np.array([[1.0, dt], [0.0, 1.0]]), np.array([0.5 * dt * dt, dt])


def condense(A: np.ndarray, B: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``Ψ (dn×d)`` and ``Φ (dn×n)`` with the stacked states ξ[1..n] = Ψ ξ[0] + Φ u of ξ⁺ = Aξ + Bu
    (single input)."""
    d = A.shape[0]
    Psi = np.zeros((d * n, d))
    Phi = np.zeros((d * n, n))
    Ak = np.eye(d)
    for k in range(n):
        Ak = A @ Ak
        Psi[d * k : d * k + d] = Ak
        AjB = B.copy()
        for j in range(k, -1, -1):
            Phi[d * k : d * k + d, j] = AjB
            AjB = A @ AjB
    return Psi, Phi


def condensed(dt: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``Ψ (2n×2)``, ``Φ (2n×n)``: stacked ξ[1..n] = Ψ ξ[0] + Φ a for the net accelerations a (4.3)."""
    return condense(*double_integrator(dt), n)
