"""Non-uniform prediction horizons for the obstacle NMPC (beyond the thesis's N = 12 × 20 ms).

The thesis's obstacle NMPC looks N Δt = 0.24 s ahead, less than the vehicle's stopping time at the
obstacle-flight limits. With the same number of steps (so the same size of NLP and QP sub-problems,
the same solve budget), the steps can grow along the horizon: the first ones at the MPC's period Δt
(the input applied now, and the receding shift), the later ones longer, so the horizon sees ≥ 1 s.

The model is the double integrator of (4.3) with a step h_k per stage,

    ξ[k+1] = A(h_k) ξ[k] + B(h_k) a[k],   A(h) = [[1, h], [0, 1]],   B(h) = [h²/2, h]ᵀ,

condensed as in :mod:`rotorswarm.mpc.condensed` (ξ[1..N] = Ψ ξ[0] + Φ a).
"""

from __future__ import annotations

import numpy as np

from rotorswarm.errors import ConfigError
from rotorswarm.mpc.condensed import double_integrator


def long_steps(dt: float, n: int, span_s: float = 1.2, fine: int | None = None) -> tuple[float, ...]:
    """``n`` step lengths whose sum is ``span_s``: the first ``fine`` (default n // 3) at ``dt``, then
    growing geometrically (ratio found by bisection) so that the horizon spans ``span_s`` seconds.

    Raises
    ------
    ConfigError
        If ``span_s`` is shorter than ``n`` steps of ``dt`` (the schedule would shrink).
    """
    fine = max(1, n // 3) if fine is None else fine
    if not (dt > 0 and n >= 2 and 1 <= fine < n):
        raise ConfigError("horizon", f"need dt > 0, n >= 2 and 1 <= fine < n; got dt={dt}, n={n}, fine={fine}")
    if span_s < n * dt - 1e-12:
        raise ConfigError("horizon_s", f"{span_s} s is shorter than {n} steps of {dt} s")
    m = n - fine
    rest = span_s - fine * dt

    def total(r: float) -> float:
        return dt * float(np.sum(r ** np.arange(1, m + 1)))

    lo, hi = 1.0, 2.0
    while total(hi) < rest:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if total(mid) < rest else (lo, mid)
    r = 0.5 * (lo + hi)
    tail = dt * r ** np.arange(1, m + 1)
    tail *= rest / tail.sum()
    return tuple([float(dt)] * fine + [float(h) for h in tail])


def condensed_steps(steps: tuple[float, ...] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``Ψ (2N×2)`` and ``Φ (2N×N)`` of ξ[1..N] = Ψ ξ[0] + Φ a for the steps ``h_0 … h_{N−1}`` (module docstring);
    for equal steps the same matrices as :func:`~rotorswarm.mpc.condensed.condensed`."""
    n = len(steps)
    Psi = np.zeros((2 * n, 2))
    Phi = np.zeros((2 * n, n))
    Ak = np.eye(2)
    prev = np.zeros((2, n))
    for k, h in enumerate(steps):
        A, B = double_integrator(float(h))
        Ak = A @ Ak
        cur = A @ prev
        cur[:, k] = B
        Psi[2 * k : 2 * k + 2] = Ak
        Phi[2 * k : 2 * k + 2] = cur
        prev = cur
    return Psi, Phi


def shift_plan(plan: np.ndarray, steps: tuple[float, ...] | np.ndarray, by: float) -> np.ndarray:
    """The piecewise-constant plan ``(N, …)`` on ``steps`` seen ``by`` seconds later, sampled at the middle of
    each step (the receding warm start; for equal steps of ``by`` it is the plan shifted by one step, the
    last input repeated)."""
    edges = np.concatenate([[0.0], np.cumsum(steps)])
    mids = 0.5 * (edges[:-1] + edges[1:]) + by
    idx = np.clip(np.searchsorted(edges, mids, side="right") - 1, 0, len(steps) - 1)
    return plan[idx].copy()
