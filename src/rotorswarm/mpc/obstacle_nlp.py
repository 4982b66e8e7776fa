"""The obstacle-avoiding NLP of the nonlinear MPC (thesis 4.6, (4.26)–(4.30)) and its two solvers.

The NLP, for the net accelerations a[0..N−1] (ū − g e3, :meth:`~rotorswarm.mpc.limits.MPCLimits.net_accel_bounds`)
and the slacks ε, ε_b, over the condensed linear model:

    min  Σ‖a[k]‖²_P + ‖ξ[N] − ξ_ref‖²_L + λ ε + μ ε² + λ_b ε_b + μ ε_b²                 (4.26a)
    s.t. (r_i + r_r)² − (x[k] − x_i)² − (y[k] − y_i)² ≤ ε     (fly around, (4.30))          (4.26b)
         h_i + δh_safe − z[k] ≤ ε                               (fly over, linear in z)
         ξ_min − ε_b ≤ ξ[k] ≤ ξ_max + ε_b,  ε, ε_b ≥ 0,  input box                         (4.26c)

for i = 1…i_N slots and k = 1…N, and (ours) once more at the *stopping point* ``p[N] + T_s v[N]`` with
``T_s = v_max/(2 a_max)``: a horizon of N = 12 steps at 50 Hz looks only 0.24 s ahead, and a plan whose
last state is still heading into a keep-out disc cannot be continued safely; the linear extrapolation
over-estimates the braking distance |v|²/(2 a_max) for |v| ≤ v_max, so it is conservative. The state box
gets its own slack ε_b (ours): a vehicle that has overshot its speed limit must still get a plan, and that
must not loosen the keep-out constraints.
(The small μ ε² terms keep the QP sub-problems strictly convex; both solvers solve exactly this
problem.) Two solvers:

* ``"ipopt"``: IPOPT through CasADi, the thesis's solver and the reference, warm-started from the
  shifted previous solution (primal and dual).
* ``"sqp"``: sequential convex programming on the same NLP. The keep-out function is concave in the
  position, so its linearisation at the current iterate p̄, ``R² − ‖p̄ − o‖² − 2(p̄ − o)ᵀ(p − p̄) ≤ ε``,
  is an *inner* (conservative) convex approximation; each iterate is feasible for the NLP, the cost
  decreases monotonically and the iterates converge to a KKT point of the NLP. Each convex
  sub-problem is a QP in 3N + 2 variables (the accelerations, ε, ε_b) solved by DAQP.

Both return a :class:`~rotorswarm.mpc.result.SolveResult` (plan: the accelerations, slack: ε);
:meth:`ObstacleNMPC.receding_solve` is the one receding-horizon step of the controller
(:class:`~rotorswarm.control.obstacle_mpc.ObstacleMPC`) and the planner
(:class:`~rotorswarm.mpc.obstacle_planner.ObstaclePlanner`): select the obstacles, warm-start from the
shifted previous plan, solve. A failed solve is reported, never NaN; its caller keeps its last feasible plan.
"""

from __future__ import annotations

import time

import numpy as np

from rotorswarm.control.obstacles import FAR, AvoidanceSettings, ObstacleMap, Selection, select_valid
from rotorswarm.mpc.condensed import condensed
from rotorswarm.mpc.limits import MPCLimits
from rotorswarm.mpc.result import SolveResult, solve_qp

SOLVERS = ("ipopt", "sqp")


class ObstacleNMPC:
    """The fixed-structure NLP above for horizon ``n`` at step ``dt``.

    Parameters
    ----------
    dt, n : float, int
        Step (s) and horizon.
    limits : MPCLimits, optional
        The input and state boxes (4.26c).
    input_weight, terminal : float, tuple of float
        P and L of (4.26a).
    lam, mu, lam_box : float
        Linear and quadratic weights of the slacks ε (obstacles) and ε_b (state box).
    settings : AvoidanceSettings, optional
        r_i, r_r, δh_safe, i_N of 4.7.1.
    gravity : float
        g of the hover offset.
    """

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
        self.a_lo, self.a_hi, self.p_lo, self.p_hi, self.v_max = self.limits.bounds(gravity)
        amax = float(min(np.abs(self.a_lo[:2]).min(), self.a_hi[:2].min()))
        self.t_stop = float(self.v_max[:2].max() / (2.0 * amax))
        self._ipopt = None
        self._warm: dict[str, np.ndarray] | None = None
        self._build_qp_parts()

    # -- shared pieces --------------------------------------------------------------------
    def _keepout_points(self, a: np.ndarray, xi0: np.ndarray) -> np.ndarray:
        """The N predicted positions and the stopping point, (N + 1, 3)."""
        pv = np.stack([self.Psi @ xi0[ax] + self.Phi @ a[:, ax] for ax in range(3)], axis=1)
        stop = pv[-2] + self.t_stop * pv[-1]
        return np.vstack([pv[0::2], stop])

    def cost(self, a: np.ndarray, eps: float, xi0: np.ndarray, target: np.ndarray, eps_box: float = 0.0) -> float:
        """The cost (4.26a) of the accelerations ``a`` (N, 3) and slacks from ``xi0`` towards ``target`` (3, 2)."""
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
    def _build_ipopt(self) -> None:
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
        seconds = time.perf_counter() - t0
        stats = solver.stats()
        iterations = int(stats.get("iter_count", -1))
        x = np.asarray(r["x"]).ravel()
        if not np.isfinite(x).all():
            return SolveResult.failed((self.n, 3), "nonfinite", seconds, iterations)
        ok = bool(stats["success"])
        if ok:
            self._warm = {"lam_g": np.asarray(r["lam_g"]).ravel(), "lam_x": np.asarray(r["lam_x"]).ravel()}
        a = x[:-2].reshape(3, self.n).T
        status = "optimal" if ok else f"ipopt: {stats.get('return_status', 'failed')}"
        return SolveResult(a, ok, status, seconds, iterations, float(r["f"]), float(x[-2]))

    def solve(
        self, solver: str, xi0: np.ndarray, target: np.ndarray, sel: Selection, warm: np.ndarray | None = None
    ) -> SolveResult:
        """``solver`` is ``"ipopt"`` (the reference) or ``"sqp"`` (the fast path)."""
        if solver == "ipopt":
            return self.solve_ipopt(xi0, target, sel, warm)
        return self.solve_sqp(xi0, target, sel, warm)

    def receding_solve(
        self,
        solver: str,
        xi0: np.ndarray,
        target: np.ndarray,
        obstacles: ObstacleMap,
        previous: np.ndarray | None = None,
    ) -> tuple[SolveResult, Selection]:
        """One receding-horizon step: the valid obstacles (4.27) between ``xi0`` and ``target`` (both (3, 2),
        per axis (p, v)), the warm start from the ``previous`` plan shifted by one step, and the solve.

        Returns the result and the selection (whose ``decision`` the callers log).
        """
        s = self.settings
        sel = select_valid(obstacles.nominal(s.r_i, s.r_r), xi0[:, 0], target[:, 0], s)
        warm = None if previous is None else np.vstack([previous[1:], previous[-1:]])
        return self.solve(solver, xi0, target, sel, warm), sel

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
        """Sequential convex programming from ``warm``: at most ``max_iter`` QPs (DAQP), stopped when the step
        or the relative change of the cost falls below ``tol``."""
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
        it, ok, status = 0, False, "not-started"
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
            sub = solve_qp(self._H, f0, A, bu, bl, x.shape)
            ok, status = sub.ok, sub.status
            if not ok:
                break
            step = float(np.max(np.abs(sub.plan - x)))
            x = sub.plan
            cost = self.cost(x[:-2].reshape(3, n).T, float(x[-2]), xi0, target, float(x[-1]))
            if step < tol or abs(prev_cost - cost) < tol * max(1.0, abs(cost)):
                break
            prev_cost = cost
        a = x[:-2].reshape(3, n).T
        cost = self.cost(a, float(x[-2]), xi0, target, float(x[-1]))
        return SolveResult(a, ok, status, time.perf_counter() - t0, it, cost, float(x[-2]))
