"""Obstacle-avoiding nonlinear MPC (thesis 4.6, (4.26)–(4.30)) and a global guide (beyond the thesis).

The NLP, for the net accelerations a[0..N−1] (ū − g e3, as in :mod:`rotorswarm.control.mpc`) and one
slack ε, over the condensed linear model:

    min  Σ‖a[k]‖²_P + ‖ξ[N] − ξ_ref‖²_L + λ ε + μ ε² + λ_b ε_b + μ ε_b²                 (4.26a)
    s.t. (r_i + r_r)² − (x[k] − x_i)² − (y[k] − y_i)² ≤ ε     (fly around, (4.30))          (4.26b)
         h_i + δh_safe − z[k] ≤ ε                               (fly over, linear in z)
         ξ_min − ε_b ≤ ξ[k] ≤ ξ_max + ε_b,  ε, ε_b ≥ 0,  input box                         (4.26c)

for i = 1…i_N slots and k = 1…N, and (ours) once more at the *stopping point* ``p[N] + T_s v[N]`` with
``T_s = v_max/(2 a_max)``: a horizon of N = 12 steps at 50 Hz looks only 0.24 s ahead, and a plan whose
last state is still heading into a keep-out disc cannot be continued safely; the linear extrapolation
over-estimates the braking distance |v|²/(2 a_max) for |v| ≤ v_max, so it is conservative. The state box
gets its own slack ε_b (ours): a vehicle that has
overshot its speed limit must still get a plan, and that must not loosen the keep-out constraints.
(The small μ ε² terms keep the QP sub-problems strictly convex; both solvers solve exactly this
problem.) Two solvers:

* ``"ipopt"``: IPOPT through CasADi, the thesis's solver and the reference, warm-started from the
  shifted previous solution (primal and dual).
* ``"sqp"``: sequential convex programming on the same NLP. The keep-out function is concave in the
  position, so its linearisation at the current iterate p̄, ``R² − ‖p̄ − o‖² − 2(p̄ − o)ᵀ(p − p̄) ≤ ε``,
  is an *inner* (conservative) convex approximation; each iterate is feasible for the NLP, the cost
  decreases monotonically and the iterates converge to a KKT point of the NLP. Each convex
  sub-problem is a QP in 3N + 1 variables solved by DAQP.

A failed solve keeps the last feasible plan (shifted) and is counted; a plan never contains NaN.
"""

from __future__ import annotations

import heapq
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import daqp
import numpy as np

from rotorswarm.control.mpc import MPCLimits, MPCPosition, condensed
from rotorswarm.control.obstacles import FAR, AvoidanceSettings, ObstacleMap, Selection, select_valid
from rotorswarm.control.registry import register_controller
from rotorswarm.errors import ConfigError


@dataclass
class SolveResult:
    accel: np.ndarray  # (N, 3) net accelerations
    eps: float
    cost: float
    ok: bool
    seconds: float
    iterations: int


class ObstacleNMPC:
    """The fixed-structure NLP above for horizon ``n`` at step ``dt``."""

    def __init__(
        self,
        dt: float = 0.02,
        n: int = 12,
        limits: MPCLimits | None = None,
        input_weight: float = 0.05,
        terminal: tuple[float, float] = (60.0, 12.0),
        lam: float = 1.0e5,
        mu: float = 100.0,
        lam_box: float = 1.0e5,
        settings: AvoidanceSettings | None = None,
        gravity: float = 9.81,
    ) -> None:
        self.dt, self.n = dt, n
        self.limits = limits or MPCLimits()
        self.settings = settings or AvoidanceSettings()
        self.P, self.L, self.lam, self.mu = input_weight, np.array(terminal, float), lam, mu
        self.lam_box = lam_box
        self.Psi, self.Phi = condensed(dt, n)
        L = self.limits
        self.a_lo = np.array(L.accel_min) - np.array([0.0, 0.0, gravity])
        self.a_hi = np.array(L.accel_max) - np.array([0.0, 0.0, gravity])
        self.p_lo, self.p_hi = np.array(L.position_min, float), np.array(L.position_max, float)
        self.v_max = np.array(L.velocity, float)
        amax = float(min(np.abs(self.a_lo[:2]).min(), self.a_hi[:2].min()))
        self.t_stop = float(self.v_max[:2].max() / (2.0 * amax))
        self._ipopt = None
        self._warm: dict[str, np.ndarray] | None = None
        self._build_qp_parts()

    # -- shared pieces --------------------------------------------------------------------
    def _positions(self, a: np.ndarray, xi0: np.ndarray) -> np.ndarray:
        """Predicted positions (N, 3) for accelerations (N, 3) from (3, 2) = per axis (p, v)."""
        pv = np.stack([self.Psi @ xi0[ax] + self.Phi @ a[:, ax] for ax in range(3)], axis=1)  # (2N, 3)
        return pv[0::2]

    def _keepout_points(self, a: np.ndarray, xi0: np.ndarray) -> np.ndarray:
        """The N predicted positions and the stopping point, (N + 1, 3)."""
        pv = np.stack([self.Psi @ xi0[ax] + self.Phi @ a[:, ax] for ax in range(3)], axis=1)
        stop = pv[-2] + self.t_stop * pv[-1]
        return np.vstack([pv[0::2], stop])

    def cost(self, a: np.ndarray, eps: float, xi0: np.ndarray, target: np.ndarray, eps_box: float = 0.0) -> float:
        c = self.P * float(np.sum(a * a)) + self.lam * eps + self.mu * eps * eps
        c += self.lam_box * eps_box + self.mu * eps_box * eps_box
        for ax in range(3):
            end = (self.Psi @ xi0[ax] + self.Phi @ a[:, ax])[-2:]
            c += float(np.sum(self.L * (end - target[ax]) ** 2))
        return c

    def violation(self, a: np.ndarray, eps: float, xi0: np.ndarray, sel: Selection) -> float:
        """Largest violation of the obstacle constraints at (a, ε) (≤ 0 means satisfied)."""
        q = self._keepout_points(a, xi0)
        d2 = (q[:, None, 0] - sel.around[None, :, 0]) ** 2 + (q[:, None, 1] - sel.around[None, :, 1]) ** 2
        g1 = sel.around[None, :, 2] ** 2 - d2 - eps
        p = q[:-1]
        g2 = sel.over[None, :] - p[:, None, 2] - eps
        return float(max(g1.max(), g2.max()))

    # -- IPOPT ----------------------------------------------------------------------------
    def _build_ipopt(self):
        import casadi as ca

        n, iN = self.n, self.settings.i_n
        a = ca.SX.sym("a", n, 3)
        eps = ca.SX.sym("eps")
        epb = ca.SX.sym("eps_box")
        par = ca.SX.sym("p", 6 + 6 + 3 * iN + iN)
        xi0 = ca.reshape(par[0:6], 2, 3)  # column ax = (p, v)
        tgt = ca.reshape(par[6:12], 2, 3)
        around = ca.reshape(par[12 : 12 + 3 * iN], iN, 3)
        over = par[12 + 3 * iN :]
        Psi, Phi = ca.DM(self.Psi), ca.DM(self.Phi)
        states = [Psi @ xi0[:, ax] + Phi @ a[:, ax] for ax in range(3)]  # each (2N,)
        pos = [states[ax][0::2] for ax in range(3)]
        vel = [states[ax][1::2] for ax in range(3)]
        J = self.P * ca.sumsqr(a) + self.lam * eps + self.mu * eps**2 + self.lam_box * epb + self.mu * epb**2
        for ax in range(3):
            J += self.L[0] * (states[ax][-2] - tgt[0, ax]) ** 2 + self.L[1] * (states[ax][-1] - tgt[1, ax]) ** 2
        g, lbg, ubg = [], [], []
        for ax in range(3):  # the state box, softened by the same ε so that a plan always exists
            g += [pos[ax] - epb, pos[ax] + epb, vel[ax] - epb, vel[ax] + epb]
            lbg += [np.full(n, -np.inf), np.full(n, self.p_lo[ax]), np.full(n, -np.inf), np.full(n, -self.v_max[ax])]
            ubg += [np.full(n, self.p_hi[ax]), np.full(n, np.inf), np.full(n, self.v_max[ax]), np.full(n, np.inf)]
        qx = ca.vertcat(pos[0], states[0][-2] + self.t_stop * states[0][-1])
        qy = ca.vertcat(pos[1], states[1][-2] + self.t_stop * states[1][-1])
        for i in range(iN):
            g.append(around[i, 2] ** 2 - (qx - around[i, 0]) ** 2 - (qy - around[i, 1]) ** 2 - eps)
            lbg.append(np.full(n + 1, -np.inf))
            ubg.append(np.zeros(n + 1))
            g.append(over[i] - pos[2] - eps)
            lbg.append(np.full(n, -np.inf))
            ubg.append(np.zeros(n))
        x = ca.vertcat(ca.reshape(a, -1, 1), eps, epb)
        nlp = {"x": x, "f": J, "g": ca.vertcat(*g), "p": par}
        opts = {
            "ipopt.print_level": 0,
            "print_time": 0,
            "ipopt.sb": "yes",
            "ipopt.tol": 1e-8,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.warm_start_bound_push": 1e-9,
            "ipopt.warm_start_mult_bound_push": 1e-9,
            "ipopt.mu_init": 1e-4,
            "ipopt.max_iter": 200,
            "ipopt.mu_strategy": "adaptive",
        }
        solver = ca.nlpsol("obstacle_nmpc", "ipopt", nlp, opts)
        lbx = np.concatenate([np.repeat(self.a_lo, n), [0.0, 0.0]])  # column-major reshape: x block, y, z
        ubx = np.concatenate([np.repeat(self.a_hi, n), [np.inf, np.inf]])
        self._ipopt = (solver, np.concatenate(lbg), np.concatenate(ubg), lbx, ubx)

    def solve_ipopt(
        self,
        xi0: np.ndarray,
        target: np.ndarray,
        sel: Selection,
        warm: np.ndarray | None = None,
        use_duals: bool = True,
    ) -> SolveResult:
        """IPOPT from the primal warm start ``warm`` and, if ``use_duals``, the previous solve's multipliers
        (fewer iterations in closed loop; on this nonconvex problem the multipliers can also steer IPOPT
        to a different local optimum than the same primal start alone)."""
        if self._ipopt is None:
            self._build_ipopt()
        solver, lbg, ubg, lbx, ubx = self._ipopt
        # xi0 and target are (3, 2) = per axis (p, v); CasADi's reshape(…, 2, 3) is column-major, so column ax
        # of its matrix is xi0[ax]; likewise the slots are passed column by column.
        par = np.concatenate([xi0.ravel(), target.ravel(), sel.around.ravel(order="F"), sel.over])
        x0 = np.concatenate([(np.zeros((self.n, 3)) if warm is None else warm).ravel(order="F"), [0.0, 0.0]])
        kw = {"x0": x0, "p": par, "lbg": lbg, "ubg": ubg, "lbx": lbx, "ubx": ubx}
        if use_duals and self._warm is not None and warm is not None:
            kw["lam_g0"] = self._warm["lam_g"]
            kw["lam_x0"] = self._warm["lam_x"]
        t0 = time.perf_counter()
        r = solver(**kw)
        dt = time.perf_counter() - t0
        stats = solver.stats()
        ok = bool(stats["success"])
        x = np.asarray(r["x"]).ravel()
        a = x[:-2].reshape(3, self.n).T
        eps = float(x[-2])
        if ok and np.isfinite(x).all():
            self._warm = {"lam_g": np.asarray(r["lam_g"]).ravel(), "lam_x": np.asarray(r["lam_x"]).ravel()}
        else:
            ok = False
        return SolveResult(a, eps, float(r["f"]), ok, dt, int(stats.get("iter_count", -1)))

    def solve(
        self, solver: str, xi0: np.ndarray, target: np.ndarray, sel: Selection, warm: np.ndarray | None = None
    ) -> SolveResult:
        """``solver`` is ``"ipopt"`` (the reference) or ``"sqp"`` (the fast path)."""
        if solver == "ipopt":
            return self.solve_ipopt(xi0, target, sel, warm)
        return self.solve_sqp(xi0, target, sel, warm)

    # -- SQP with DAQP --------------------------------------------------------------------------
    def _build_qp_parts(self) -> None:
        n = self.n
        nv = 3 * n + 2  # accelerations, ε (obstacles), ε_b (state box)
        H = np.zeros((nv, nv))
        f_lin = np.zeros(nv)
        for ax in range(3):
            sl = slice(ax * n, (ax + 1) * n)
            Pend = self.Phi[-2:]  # terminal (p, v) rows
            H[sl, sl] = 2.0 * (self.P * np.eye(n) + Pend.T @ np.diag(self.L) @ Pend)
        H[-2, -2] = H[-1, -1] = 2.0 * self.mu
        f_lin[-2], f_lin[-1] = self.lam, self.lam_box
        self._H = np.ascontiguousarray(H)
        self._f_lin = f_lin
        # State-box rows: positions and velocities of every axis, as functions of the variables.
        rows = []
        for ax in range(3):  # upper rows Φa − ε ≤ hi − free, then lower rows −Φa − ε ≤ free − lo
            up = np.zeros((2 * n, nv))
            up[:, ax * n : (ax + 1) * n] = self.Phi
            up[:, -1] = -1.0
            lo = np.zeros((2 * n, nv))
            lo[:, ax * n : (ax + 1) * n] = -self.Phi
            lo[:, -1] = -1.0
            rows += [up, lo]
        self._A_state = np.vstack(rows)

    def solve_sqp(
        self,
        xi0: np.ndarray,
        target: np.ndarray,
        sel: Selection,
        warm: np.ndarray | None = None,
        max_iter: int = 8,
        tol: float = 1e-7,
    ) -> SolveResult:
        n, iN = self.n, self.settings.i_n
        t0 = time.perf_counter()
        a = np.zeros((n, 3)) if warm is None else warm.copy()
        a = np.clip(a, self.a_lo, self.a_hi)
        # Linear cost terms from the terminal tracking.
        f0 = self._f_lin.copy()
        for ax in range(3):
            free_end = (self.Psi @ xi0[ax])[-2:]
            f0[ax * n : (ax + 1) * n] = 2.0 * self.Phi[-2:].T @ (self.L * (free_end - target[ax]))
        s_rows = []
        for ax in range(3):
            free = self.Psi @ xi0[ax]
            s_rows += [
                np.tile([self.p_hi[ax], self.v_max[ax]], n) - free,
                free - np.tile([self.p_lo[ax], -self.v_max[ax]], n),
            ]
        s_hi = np.concatenate(s_rows)
        bu_x = np.concatenate([np.repeat(self.a_hi, n), [1e6, 1e6]])
        bl_x = np.concatenate([np.repeat(self.a_lo, n), [0.0, 0.0]])
        Phi_p = self.Phi[0::2]  # position rows (N × N)
        pfree = [(self.Psi @ xi0[ax])[0::2] for ax in range(3)]
        # Keep-out rows also constrain the stopping point p[N] + T_s v[N].
        Phi_q = np.vstack([Phi_p, self.Phi[-2] + self.t_stop * self.Phi[-1]])
        qfree = [
            np.append(pfree[ax], (self.Psi @ xi0[ax])[-2] + self.t_stop * (self.Psi @ xi0[ax])[-1]) for ax in range(3)
        ]
        nq = n + 1
        # Only the occupied slots enter the QP (the dummies' rows are inactive by construction).
        ar_slots = [i for i in range(iN) if sel.around[i, 0] < FAR / 2]
        ov_slots = [i for i in range(iN) if sel.over[i] > -FAR / 2]
        # Fly-over rows are linear: −z[k] − ε ≤ −over_i.
        A_over = np.zeros((len(ov_slots) * n, 3 * n + 2))
        b_over = np.zeros(len(ov_slots) * n)
        for r, i in enumerate(ov_slots):
            A_over[r * n : (r + 1) * n, 2 * n : 3 * n] = -Phi_p
            A_over[r * n : (r + 1) * n, -2] = -1.0
            b_over[r * n : (r + 1) * n] = -sel.over[i] + pfree[2]
        x = np.concatenate([a.T.ravel(), [0.0, 0.0]])
        it = 0
        ok = False
        prev_cost = np.inf
        for it in range(1, max_iter + 1):  # noqa: B007 (the count is reported)
            p = self._keepout_points(x[:-2].reshape(3, n).T, xi0)
            # Linearised keep-out rows: −2(p̄ − o)ᵀ p − ε ≤ −R² + ‖p̄ − o‖² − 2(p̄ − o)ᵀ p̄.
            A_ar = np.zeros((len(ar_slots) * nq, 3 * n + 2))
            b_ar = np.zeros(len(ar_slots) * nq)
            for r, i in enumerate(ar_slots):
                ox, oy, R = sel.around[i]
                gx = -2.0 * (p[:, 0] - ox)
                gy = -2.0 * (p[:, 1] - oy)
                rows = slice(r * nq, (r + 1) * nq)
                A_ar[rows, 0:n] = gx[:, None] * Phi_q
                A_ar[rows, n : 2 * n] = gy[:, None] * Phi_q
                A_ar[rows, -2] = -1.0
                d2 = (p[:, 0] - ox) ** 2 + (p[:, 1] - oy) ** 2
                const = R * R - d2 - gx * p[:, 0] - gy * p[:, 1]  # value at p̄ minus gradient·p̄
                b_ar[rows] = -const - gx * qfree[0] - gy * qfree[1]
            A = np.ascontiguousarray(np.vstack([self._A_state, A_ar, A_over]))
            bu = np.concatenate([bu_x, s_hi, b_ar, b_over])
            bl = np.concatenate([bl_x, np.full(len(s_hi) + len(b_ar) + len(b_over), -1e30)])
            sol, _, flag, _ = daqp.solve(self._H, np.ascontiguousarray(f0), A, bu, bl)
            if flag not in (1, 2) or not np.isfinite(sol).all():
                ok = False
                break
            step = float(np.max(np.abs(sol - x)))
            x = np.asarray(sol)
            ok = True
            cost = self.cost(x[:-2].reshape(3, n).T, float(x[-2]), xi0, target, float(x[-1]))
            if step < tol or abs(prev_cost - cost) < tol * max(1.0, abs(cost)):
                break
            prev_cost = cost
        a = x[:-2].reshape(3, n).T
        return SolveResult(
            a, float(x[-2]), self.cost(a, float(x[-2]), xi0, target, float(x[-1])), ok, time.perf_counter() - t0, it
        )


class GlobalGuide:
    """A route through free space by A* on a grid (beyond the thesis, 4.7.2's local minimum).

    Obstacles the vehicle cannot fly over are inflated by ``r_r + margin``; short ones are free (the
    MPC flies over them). The route is pruned to line-of-sight waypoints.
    """

    def __init__(
        self, settings: AvoidanceSettings, limits: MPCLimits, resolution: float = 0.1, margin: float = 0.15
    ) -> None:
        self.s, self.limits, self.res, self.margin = settings, limits, resolution, margin

    def route(self, obstacles: ObstacleMap, start: np.ndarray, goal: np.ndarray) -> list[np.ndarray] | None:
        lo = np.array(self.limits.position_min[:2]) + self.s.r_r
        hi = np.array(self.limits.position_max[:2]) - self.s.r_r
        nx, ny = np.ceil((hi - lo) / self.res).astype(int) + 1
        xs = lo[0] + self.res * np.arange(nx)
        ys = lo[1] + self.res * np.arange(ny)
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        pts = np.stack([X, Y, np.full_like(X, 0.0)], axis=-1)
        blocked = np.zeros(X.shape, bool)
        for shape in obstacles.shapes:
            if shape.height + self.s.dh_safe <= self.s.z_max - 0.05:
                continue  # can be flown over
            blocked |= shape.distance(pts) < self.s.r_r + self.margin

        def cell(p):
            return (
                int(np.clip(round((p[0] - lo[0]) / self.res), 0, nx - 1)),
                int(np.clip(round((p[1] - lo[1]) / self.res), 0, ny - 1)),
            )

        s, g = cell(start), cell(goal)
        blocked[s] = blocked[g] = False
        openq = [(0.0, s)]
        came: dict[tuple[int, int], tuple[int, int]] = {}
        cost = {s: 0.0}
        steps = [(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1) if dx or dy]
        while openq:
            _, c = heapq.heappop(openq)
            if c == g:
                break
            for dx, dy in steps:
                nb = (c[0] + dx, c[1] + dy)
                if not (0 <= nb[0] < nx and 0 <= nb[1] < ny) or blocked[nb]:
                    continue
                nc = cost[c] + math.hypot(dx, dy)
                if nc < cost.get(nb, np.inf):
                    cost[nb] = nc
                    came[nb] = c
                    heapq.heappush(openq, (nc + math.hypot(g[0] - nb[0], g[1] - nb[1]), nb))
        if g not in cost:
            return None
        path = [g]
        while path[-1] != s:
            path.append(came[path[-1]])
        path.reverse()
        cells = np.array(path)
        xy = np.stack([xs[cells[:, 0]], ys[cells[:, 1]]], axis=1)

        def visible(a, b):
            k = max(2, int(np.linalg.norm(b - a) / (self.res / 2)))
            for u in np.linspace(0, 1, k):
                q = a + u * (b - a)
                i, j = cell(q)
                if blocked[i, j]:
                    return False
            return True

        out = [xy[0]]
        i = 0
        while i < len(xy) - 1:
            j = len(xy) - 1
            while j > i + 1 and not visible(xy[i], xy[j]):
                j -= 1
            out.append(xy[j])
            i = j
        z = float(goal[2])
        return [np.array([p[0], p[1], z]) for p in out[1:]]


ObstacleSource = Callable[[float], ObstacleMap]


@register_controller("obstacle-mpc", "robust MPC with obstacle avoidance (IPOPT or SQP/DAQP), thesis 4.6")
@dataclass
class ObstacleMPC(MPCPosition):
    """Robust MPC (observer) with obstacle avoidance, (4.24)–(4.30), at 50 Hz with N = 12.

    ``obstacles(t)`` is read at every MPC step, so obstacles may move or appear in flight.
    ``solver`` is ``"ipopt"`` (reference) or ``"sqp"`` (fast path). ``guide=True`` adds the global guide.
    """

    mode: str = "robust"
    solver: str = "ipopt"
    guide: bool = False
    stall_s: float = 2.0
    settings: AvoidanceSettings = field(default_factory=AvoidanceSettings)
    obstacles: ObstacleSource | None = None

    def __post_init__(self) -> None:
        if self.solver not in ("ipopt", "sqp"):
            raise ConfigError("obstacle-mpc.solver", f"must be ipopt or sqp, got {self.solver!r}")
        super().__post_init__()
        self.nmpc = ObstacleNMPC(
            self.dt,
            self.horizon,
            self.limits,
            self.input_weight,
            tuple(self.terminal_weight),
            settings=self.settings,
            gravity=self.model.gravity,
        )
        self.guide_planner = GlobalGuide(self.settings, self.limits) if self.guide else None

    def reset(self) -> None:
        super().reset()
        self.decisions: list[str] = []
        self._route: list[np.ndarray] | None = None
        self._progress: list[tuple[float, float]] = []
        self._t = 0.0
        self.guide_used = 0

    def update(self, t, est, ref):
        self._t = t
        return super().update(t, est, ref)

    def _current_target(self, pos: np.ndarray, goal: np.ndarray, obstacles: ObstacleMap) -> np.ndarray:
        if self.guide_planner is None:
            return goal
        d = float(np.linalg.norm(pos - goal))
        self._progress.append((self._t, d))
        while self._progress and self._progress[0][0] < self._t - self.stall_s:
            self._progress.pop(0)
        stalled = (
            self._t > self.stall_s + 1.0 and len(self._progress) > 2 and self._progress[0][1] - d < 0.05 and d > 0.3
        )
        if stalled and self._route is None:
            self._route = self.guide_planner.route(obstacles, pos, goal)
            self.guide_used += 1
        if self._route:
            while len(self._route) > 1 and np.linalg.norm(self._route[0][:2] - pos[:2]) < 0.35:
                self._route.pop(0)
            return self._route[0]
        return goal

    def _solve(self, xi0: np.ndarray, target: np.ndarray) -> np.ndarray | None:
        obstacles = self.obstacles(self._t) if self.obstacles is not None else ObstacleMap()
        nominal = obstacles.nominal(self.settings.r_i, self.settings.r_r)
        pos = xi0[:, 0]
        goal = target[:, 0].copy()
        tgt = self._current_target(pos, goal, obstacles)
        target = target.copy()
        target[:, 0] = tgt
        sel = select_valid(nominal, pos, tgt, self.settings)
        self.decisions.append(sel.decision)
        warm = None
        if self._plan is not None:
            warm = np.vstack([self._plan[1:], self._plan[-1:]])
        res = self.nmpc.solve(self.solver, xi0, target, sel, warm)
        self.solve_times.append(res.seconds)
        if not res.ok:
            return None
        return res.accel

    def stats(self) -> dict[str, float | int]:
        st = np.array(self.solve_times) * 1e3
        return {
            "solves": self.solves,
            "failed_solves": self.failures,
            "solve_ms_p50": float(np.percentile(st, 50)) if st.size else float("nan"),
            "solve_ms_p99": float(np.percentile(st, 99)) if st.size else float("nan"),
            "guide_used": self.guide_used,
        }


class ObstaclePlanner:
    """The obstacle NMPC as an online trajectory planner in front of a tracking controller (thesis 1.2, 4.8).

    It solves the NLP above at ``rate_hz`` from its own previous plan (re-seeded from the estimate at
    start or when the vehicle is more than ``reseed_m`` away) towards ``target(t)``, with the obstacles
    read at every solve, and hands the controller the plan's exact state at any time: position,
    velocity and acceleration of the piecewise-constant acceleration plan, jerk from its steps. Plug it
    in wherever a trajectory goes (e.g. in front of RobOR+).
    """

    def __init__(
        self,
        target,
        obstacles: ObstacleSource,
        nmpc: ObstacleNMPC | None = None,
        rate_hz: float = 50.0,
        solver: str = "sqp",
        reseed_m: float = 0.75,
    ) -> None:
        if solver not in ("ipopt", "sqp"):
            raise ConfigError("planner.solver", f"must be ipopt or sqp, got {solver!r}")
        self.target_fn, self.obstacles = target, obstacles
        self.nmpc = nmpc or ObstacleNMPC()
        self.rate_hz, self.solver, self.reseed_m = float(rate_hz), solver, reseed_m
        self._t0: float | None = None
        self._xi0 = np.zeros((3, 2))
        self._a = np.zeros((self.nmpc.n, 3))
        self.solves = self.failures = 0
        self.solve_times: list[float] = []
        self.decisions: list[str] = []

    def _state(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        dt, n = self.nmpc.dt, self.nmpc.n
        tau = max(t - (self._t0 or 0.0), 0.0)
        k = min(int(tau / dt), n)
        p, v = self._xi0[:, 0].copy(), self._xi0[:, 1].copy()
        for j in range(k):
            a = self._a[j]
            p, v = p + v * dt + 0.5 * a * dt * dt, v + a * dt
        if k >= n:
            return p, np.zeros(3), np.zeros(3)
        d = tau - k * dt
        a = self._a[k]
        return p + v * d + 0.5 * a * d * d, v + a * d, a

    def update(self, t: float, est) -> bool:
        from rotorswarm.control.obstacles import select_valid

        pos = est.position[0]
        if self._t0 is None:
            xi0 = np.stack([pos, est.velocity[0]], axis=1)
        else:
            p, v, _ = self._state(t)
            xi0 = (
                np.stack([p, v], axis=1)
                if np.linalg.norm(p - pos) <= self.reseed_m
                else np.stack([pos, est.velocity[0]], axis=1)
            )
        tgt_ref = self.target_fn(t)
        target = np.stack([tgt_ref.position[0], tgt_ref.velocity[0]], axis=1)
        obstacles = self.obstacles(t)
        s = self.nmpc.settings
        sel = select_valid(obstacles.nominal(s.r_i, s.r_r), xi0[:, 0], target[:, 0], s)
        self.decisions.append(sel.decision)
        warm = None if self._t0 is None else np.vstack([self._a[1:], self._a[-1:]])
        res = self.nmpc.solve(self.solver, xi0, target, sel, warm)
        self.solve_times.append(res.seconds)
        if not res.ok:
            self.failures += 1
            if self._t0 is None:
                self._t0, self._xi0, self._a = t, np.stack([pos, np.zeros(3)], axis=1), np.zeros((self.nmpc.n, 3))
            return False
        self.solves += 1
        self._t0, self._xi0, self._a = t, xi0, res.accel
        return True

    def __call__(self, t: float):
        from rotorswarm.control.base import Reference

        if self._t0 is None:
            return self.target_fn(t)
        p, v, a = self._state(t)
        k = min(int(max(t - self._t0, 0.0) / self.nmpc.dt), self.nmpc.n - 1)
        nxt = self._a[k + 1] if k + 1 < self.nmpc.n else np.zeros(3)
        jerk = (nxt - self._a[k]) / self.nmpc.dt
        z = np.zeros(1)
        return Reference(
            p[None],
            v[None],
            a[None],
            jerk[None],
            np.zeros((1, 3)),
            np.asarray(self.target_fn(t).yaw, float).reshape(1),
            z,
            z.copy(),
        )

    def target(self, t: float):
        return self.target_fn(t)

    def switch_times(self) -> list[float]:
        return list(getattr(self.target_fn, "switch_times", lambda: [0.0])())

    def stats(self) -> dict[str, float | int]:
        st = np.array(self.solve_times) * 1e3
        return {
            "solves": self.solves,
            "failed_solves": self.failures,
            "solve_ms_p50": float(np.percentile(st, 50)) if st.size else float("nan"),
        }
