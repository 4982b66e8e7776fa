"""The condensed QPs of the linear MPC (4.4), solved by DAQP, for one vehicle or many.

Per axis the OCP min Σ‖a[k]‖²_P + ‖ξ[N] − ξ_ref‖²_L over the net accelerations a = ū − g e3, subject to the
input box (4.2c) and the state box (4.2d), is a QP in N accelerations with a constant Hessian
(:class:`AxisMPC`); the three axes are stacked into one block-diagonal QP (:class:`BlockMPC`). The
formation MPC of (5.16)–(5.19) is the same QP with other weights.
"""

from __future__ import annotations

import time

import numba as nb
import numpy as np
from scipy.linalg import block_diag

from rotorswarm.mpc.condensed import condensed
from rotorswarm.mpc.result import SolveResult, solve_qp


@nb.njit(cache=True, error_model="numpy")
def _screen_kernel(xi0, target, G, C, u_lo, u_hi, lo, hi, tol, x, inside):  # pragma: no cover - compiled
    """Every vehicle's unconstrained minimiser ``x[v, :, a]`` = −H_a⁻¹ f_a, and ``inside[v]``: it lies in the
    input box and its predicted states ξ = Ψ ξ₀ + Φ x in the state box ``[lo, hi]``, within ``tol``.

    Both are linear in the four numbers (p₀, v₀, p_ref, v_ref) of each axis: ``G (3, 4, N)`` maps them to
    the minimiser and ``C (3, 4, 2N)`` to the predicted states (:meth:`BlockMPC.__init__`), so a vehicle
    costs 3·4·3N products instead of the (3·2N × N) + (3N)² + (6N × 3N) of forming f, −H⁻¹f and Φx."""
    n, m = G.shape[2], C.shape[2]
    for v in range(xi0.shape[0]):
        ok = True
        for a in range(3):
            p0, v0, pr, vr = xi0[v, a, 0], xi0[v, a, 1], target[v, a, 0], target[v, a, 1]
            for k in range(n):
                u = p0 * G[a, 0, k] + v0 * G[a, 1, k] + pr * G[a, 2, k] + vr * G[a, 3, k]
                x[v, k, a] = u
                if not (u <= u_hi[a] + tol and u >= u_lo[a] - tol):
                    ok = False
            if ok:
                for k in range(m):
                    s = p0 * C[a, 0, k] + v0 * C[a, 1, k] + pr * C[a, 2, k] + vr * C[a, 3, k]
                    if not (s <= hi[a, k] + tol and s >= lo[a, k] - tol):
                        ok = False
                        break
        inside[v] = ok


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

    def unconstrained_gain(self) -> np.ndarray:
        """The first input's feedback on the state error, ``a[0] = −G (ξ0 − target)``, when no bound is
        active: ``G (2,)`` (1/s², 1/s), from ``a = −H⁻¹ f`` with ``f = 2 Φᵀ W (Ψ ξ0 − ref)``. A state at the
        target (a steady state of the double integrator) is held with zero input, so ``G`` acts on the error."""
        ref_map = 2.0 * self.Phi.T @ (self.W[:, None] * self.Psi)  # f = ref_map ξ0 − 2 Φᵀ W ref
        return np.linalg.solve(self.H, ref_map)[0]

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
        # Per axis the map from (free response − reference) to the linear term, (3, 2n, n).
        self._PhiTW_T = np.stack([np.ascontiguousarray((2.0 * a.Phi.T * a.W[None, :]).T) for a in axes])
        self._PsiT = np.ascontiguousarray(self.axis.Psi.T)
        # The screen's linear maps (_screen_kernel), per axis: with f = 2ΦᵀW(Ψξ₀ − 1ξ_ref) and x = −H⁻¹f,
        # x = −(Ψξ₀ − 1ξ_ref)ᵀM with M = (2ΦᵀW)ᵀH⁻ᵀ, i.e. G = [−ΨᵀM; 1ᵀM]; the states are Ψξ₀ + Φx, C = G Φᵀ + [Ψᵀ; 0].
        G, C = np.empty((3, 4, n)), np.empty((3, 4, 2 * n))
        ones = np.tile(np.eye(2), (n, 1))  # (2n, 2): the reference repeated at every step
        for a, ax in enumerate(axes):
            M = self._PhiTW_T[a] @ np.linalg.inv(ax.H).T  # (2n, n)
            G[a, :2], G[a, 2:] = -ax.Psi.T @ M, ones.T @ M
            C[a, :2], C[a, 2:] = ax.Psi.T + G[a, :2] @ ax.Phi.T, G[a, 2:] @ ax.Phi.T
        self._G, self._C = G, C
        self._hi = np.tile(np.stack([p_hi, v_max], axis=1), (1, n))  # (3, 2n)
        self._lo = np.tile(np.stack([p_lo, -v_max], axis=1), (1, n))
        self._u_hi = np.repeat(a_hi, n)
        self._u_lo = np.repeat(a_lo, n)
        self._u_hi3, self._u_lo3 = np.asarray(a_hi, float), np.asarray(a_lo, float)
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

    def _screen(self, xi0: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The unconstrained minimisers −H⁻¹f of all vehicles, ``(V, N, 3)``, and whether each satisfies
        every constraint ``(V,)``: one compiled pass over the vehicles (:func:`_screen_kernel`)."""
        V = len(xi0)
        x = np.empty((V, self.n, 3))
        inside = np.empty(V, bool)
        xi0 = np.ascontiguousarray(xi0, float)
        target = np.ascontiguousarray(target, float)
        _screen_kernel(xi0, target, self._G, self._C, self._u_lo3, self._u_hi3, self._lo, self._hi, 1e-9, x, inside)
        return x, inside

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
        plans, inside = self._screen(xi0, target)
        share = (time.perf_counter() - t0) / len(xi0)
        return [
            SolveResult(plans[v].copy(), True, "unconstrained", share) if inside[v] else self.solve(xi0[v], target[v])
            for v in range(len(xi0))
        ]

    def first_inputs(self, xi0: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The first planned input of every vehicle, ``(V, 3)``, and whether its solve succeeded ``(V,)``:
        ``solve_batch(xi0, target)``'s ``plan[0]`` and ``ok``, the same numbers, without a result object
        per vehicle (a failed solve's row is zero). For swarms, where most QPs are unconstrained."""
        V = len(xi0)
        if not self.feasible_box:
            return np.zeros((V, 3)), np.zeros(V, bool)
        plans, inside = self._screen(xi0, target)
        first = plans[:, 0, :].copy()
        ok = np.ones(V, bool)
        for v in np.flatnonzero(~inside):
            r = self.solve(xi0[v], target[v])
            first[v] = r.plan[0]
            ok[v] = r.ok
        return first, ok
