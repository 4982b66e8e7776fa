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

BATCH_ROWS = 64  # vehicles per matrix product in BlockMPC.solve_batch (keeps OpenBLAS single-threaded)


@nb.njit(cache=True, error_model="numpy")
def _inside(x, Ax, free, u_lo, u_hi, lo, hi, tol, out):  # pragma: no cover - compiled
    """``out[v]``: row v of ``x`` lies in the input box and ``Ax`` in the state box shifted by the free
    response (``lo − free ≤ Ax ≤ hi − free``), within ``tol``; the same comparisons of the same numbers as
    the numpy expression, without its (V, 6N) temporaries."""
    for v in range(x.shape[0]):
        ok = True
        for k in range(x.shape[1]):
            if not (x[v, k] <= u_hi[k] + tol and x[v, k] >= u_lo[k] - tol):
                ok = False
                break
        if ok:
            for k in range(Ax.shape[1]):
                if not (Ax[v, k] <= (hi[k] - free[v, k]) + tol and Ax[v, k] >= (lo[k] - free[v, k]) - tol):
                    ok = False
                    break
        out[v] = ok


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

    def _screen(self, xi0: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The unconstrained minimisers −H⁻¹f of all vehicles, ``(V, N, 3)``, and whether each satisfies
        every constraint ``(V,)``."""
        V, n = len(xi0), self.n
        free = np.einsum("vam,mk->vak", xi0, self._PsiT)  # (V, 3, 2n)
        err = free - np.tile(target, (1, 1, n))
        big = V > BATCH_ROWS
        # The linear terms: a swarm's by three BLAS products per block of rows (10,000 vehicles: 15 instead
        # of 38 ms for the whole screen); a few vehicles' (every thesis case) by the einsum, whose sums are
        # rounded otherwise, so that their flights stay those of the reference runs to the last digit.
        f = np.empty((V, 3, n)) if big else np.einsum("vam,amn->van", err, self._PhiTW_T)
        x = np.empty((V, 3 * n))
        Ax = np.empty((V, self.A.shape[0]))  # (V, 6n) state rows
        for lo in range(0, V, BATCH_ROWS):
            # Row blocks small enough that BLAS stays on one thread: a threaded GEMM of a few thousand rows
            # competes with the plant and the other processes for the cores, and took 10 times as long
            # (2-core machine, 1,000 vehicles).
            hi = min(lo + BATCH_ROWS, V)
            for a in range(3 if big else 0):
                np.matmul(err[lo:hi, a], self._PhiTW_T[a], out=f[lo:hi, a])
            np.matmul(-f[lo:hi].reshape(hi - lo, 3 * n), self._Hinv.T, out=x[lo:hi])
            np.matmul(x[lo:hi], self.A.T, out=Ax[lo:hi])
        inside = np.empty(V, bool)
        _inside(x, Ax, free.reshape(V, -1), self._u_lo, self._u_hi, self._lo.ravel(), self._hi.ravel(), 1e-9, inside)
        return x.reshape(V, 3, n).transpose(0, 2, 1), inside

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
