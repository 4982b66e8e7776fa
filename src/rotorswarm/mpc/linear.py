"""The condensed QPs of the linear MPC (4.4), solved by DAQP, for one vehicle or many.

Per axis the OCP min Σ‖a[k]‖²_P + ‖ξ[N] − ξ_ref‖²_L over the net accelerations a = ū − g e3, subject to the
input box (4.2c) and the state box (4.2d), is a QP in N accelerations with a constant Hessian
(:class:`AxisMPC`); the three axes are stacked into one block-diagonal QP (:class:`BlockMPC`). The
formation MPC of (5.16)–(5.19) is the same QP with other weights.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.linalg import block_diag

from rotorswarm.mpc.condensed import condensed
from rotorswarm.mpc.result import SolveResult, solve_qp


class AxisMPC:
    """The condensed per-axis QP of (4.4) for ``n`` steps, with constant Hessian; DAQP solves it."""

    def __init__(self, dt: float, n: int, input_weight: float, terminal: tuple[float, float]) -> None:
        self.dt, self.n = dt, n
        self.Psi, self.Phi = condensed(dt, n)
        W = np.zeros(2 * n)
        W[-2:] = terminal
        self.W = W
        H = 2.0 * (input_weight * np.eye(n) + self.Phi.T @ (W[:, None] * self.Phi))
        self.H = np.ascontiguousarray(0.5 * (H + H.T))
        self.A = np.ascontiguousarray(self.Phi)

    def solve(
        self, xi0: np.ndarray, target: np.ndarray, a_lo: float, a_hi: float, p_lo: float, p_hi: float, v_max: float
    ) -> SolveResult:
        """Net accelerations ``a[0..n−1]`` (ū − g for z) from the state ``xi0`` = (p, v) towards ``target``."""
        free = self.Psi @ xi0
        ref = np.tile(target, self.n)
        f = 2.0 * self.Phi.T @ (self.W * (free - ref))
        s_hi = np.tile([p_hi, v_max], self.n) - free
        s_lo = np.tile([p_lo, -v_max], self.n) - free
        bu = np.concatenate([np.full(self.n, a_hi), s_hi])
        bl = np.concatenate([np.full(self.n, a_lo), s_lo])
        if (bl > bu).any():
            return SolveResult.failed((self.n,), "empty-box")
        return solve_qp(self.H, f, self.A, bu, bl, (self.n,))


class BlockMPC:
    """The three per-axis QPs of (4.4) stacked into one block-diagonal QP (one DAQP call).

    Variables are the N net accelerations of x, then y, then z. Everything that does not depend on the
    state (Hessian, constraint matrix, the boxes) is built once; a solve forms the linear term and
    shifts the state bounds by the free response.
    """

    def __init__(
        self,
        axis: AxisMPC | tuple[AxisMPC, AxisMPC, AxisMPC],
        a_lo: np.ndarray,
        a_hi: np.ndarray,
        p_lo: np.ndarray,
        p_hi: np.ndarray,
        v_max: np.ndarray,
    ) -> None:
        axes = (axis, axis, axis) if isinstance(axis, AxisMPC) else tuple(axis)  # one per axis if weights differ
        self.axis = axes[0]
        n = self.axis.n
        self.n = n
        self.H = np.ascontiguousarray(block_diag(*(a.H for a in axes)))
        self.A = np.ascontiguousarray(block_diag(*(a.A for a in axes)))
        self._Hinv = np.linalg.inv(self.H)
        # Per axis the map from (free response − reference) to the linear term, (3, 2n, n).
        self._PhiTW_T = np.stack([np.ascontiguousarray((2.0 * a.Phi.T * a.W[None, :]).T) for a in axes])
        self._PsiT = np.ascontiguousarray(self.axis.Psi.T)
        self._hi = np.tile(np.stack([p_hi, v_max], axis=1), (1, n))  # (3, 2n)
        self._lo = np.tile(np.stack([p_lo, -v_max], axis=1), (1, n))
        self._u_hi = np.repeat(a_hi, n)
        self._u_lo = np.repeat(a_lo, n)
        self.feasible_box = bool((a_lo <= a_hi).all() and (p_lo <= p_hi).all() and (v_max > 0).all())

    def solve(self, xi0: np.ndarray, target: np.ndarray) -> SolveResult:
        """Net accelerations ``(N, 3)`` for the start states and targets ``(3, 2)`` = per axis (p, v)."""
        if not self.feasible_box:
            return SolveResult.failed((self.n, 3), "empty-box")
        free = xi0 @ self._PsiT  # (3, 2n)
        f = np.einsum("am,amn->an", free - np.tile(target, (1, self.n)), self._PhiTW_T)  # (3, n)
        bu = np.concatenate([self._u_hi, (self._hi - free).ravel()])
        bl = np.concatenate([self._u_lo, (self._lo - free).ravel()])
        res = solve_qp(self.H, f.ravel(), self.A, bu, bl, (3, self.n))
        return SolveResult(res.plan.T, res.ok, res.status, res.seconds, res.iterations, res.cost)

    def solve_batch(self, xi0: np.ndarray, target: np.ndarray, screen: bool = True) -> list[SolveResult]:
        """Solve the QPs of many vehicles: ``xi0`` and ``target`` are ``(V, 3, 2)``; one result per vehicle.

        With ``screen``, the unconstrained minimisers −H⁻¹f of all vehicles are formed at once: for a convex
        QP that *is* the optimum whenever it satisfies the constraints (status ``"unconstrained"``, the
        screening time shared out), and only the other vehicles go to DAQP. It agrees with :meth:`solve`
        to rounding; without ``screen`` every vehicle is solved by :meth:`solve`, bit for bit.
        """
        if not screen or not self.feasible_box:
            return [self.solve(x, r) for x, r in zip(xi0, target, strict=True)]
        t0 = time.perf_counter()
        V, n = len(xi0), self.n
        free = np.einsum("vam,mk->vak", xi0, self._PsiT)  # (V, 3, 2n)
        ref = np.tile(target, (1, 1, n))
        f = np.einsum("vam,amn->van", free - ref, self._PhiTW_T).reshape(V, 3 * n)
        x = -f @ self._Hinv.T  # (V, 3n)
        Ax = x @ self.A.T  # (V, 6n) state rows
        s_hi = (self._hi[None] - free).reshape(V, -1)
        s_lo = (self._lo[None] - free).reshape(V, -1)
        tol = 1e-9
        inside = ((x <= self._u_hi + tol) & (x >= self._u_lo - tol)).all(axis=1) & (
            (Ax <= s_hi + tol) & (Ax >= s_lo - tol)
        ).all(axis=1)
        plans = x.reshape(V, 3, n).transpose(0, 2, 1)
        share = (time.perf_counter() - t0) / V
        return [
            SolveResult(plans[v].copy(), True, "unconstrained", share) if inside[v] else self.solve(xi0[v], target[v])
            for v in range(V)
        ]
