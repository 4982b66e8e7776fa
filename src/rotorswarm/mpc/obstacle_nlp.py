"""The obstacle-avoiding NLP of the nonlinear MPC (thesis 4.6, (4.26)–(4.30)) and its two solvers.

The NLP, for the net accelerations a[0..N−1] (ū − g e3, :meth:`~rotorswarm.mpc.limits.MPCLimits.net_accel_bounds`)
and the slacks ε, ε_b, over the condensed linear model:

    min  Σ‖a[k]‖²_P + ‖ξ[N] − ξ_ref‖²_L + λ ε + μ ε² + λ_b ε_b + μ ε_b²                 (4.26a)
         [+ Σ h_k ‖ξ[k] − ξ_ref[k]‖²_Q   (ours, with a route: a reference at every step)]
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
problem.)

The horizon (ours) may have unequal steps h_k (:mod:`rotorswarm.mpc.horizon`): the same N = 12 steps, the
first four at the MPC's period, the later ones growing, span 1.2 s, so the plan sees farther than the
vehicle's stopping distance at the same problem size. The input cost is then weighted by h_k / h_0 (the
same for equal steps), and a stage weight Q (default 0, the thesis's terminal-only cost) lets the NLP
track a reference at every step (the global route's, :mod:`rotorswarm.mpc.route`). The target is either
one (3, 2) state (per axis (p, v), the thesis's) or one per step, (N, 3, 2).

Two solvers:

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

**A second start (beyond the thesis).** The keep-out is nonconvex, and the warm start from the previous plan
can lie in the wrong basin: when an obstacle appears on the route (a box added in flight), the previous
plan runs through it, and both solvers settle on a local optimum that flies into it with a large ε (0.47 m²
here) rather than round it; the vehicle, which cannot follow, stays pinned in front of the obstacle. So
along a route, when the optimum leaves ε above :data:`RESTART_SLACK` with a keep-out slot occupied, the
step is solved again from the route's own track (the optimum without keep-outs, which follows the
collision-free route) and the cheaper of the two is kept (counted in ``restarts``).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from rotorswarm.errors import ConfigError
from rotorswarm.mpc.horizon import condensed_steps, shift_plan
from rotorswarm.mpc.limits import MPCLimits
from rotorswarm.mpc.obstacles import FAR, AvoidanceSettings, ObstacleMap, Selection, select_along, select_valid
from rotorswarm.mpc.result import SolveResult, solve_qp

SOLVERS = ("ipopt", "sqp")


RESTART_SLACK = 1e-3  # m²: a keep-out violation at the optimum that sends the receding step to a second start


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
    steps : tuple of float, optional
        The N step lengths h_k (s); default ``n`` steps of ``dt``. The first must be ``dt``.
    stage : tuple of float
        Q = (q_p, q_v) of the per-step tracking term (1/s², 1/s per second of horizon); (0, 0) is the
        thesis's terminal-only cost.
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
        steps: tuple[float, ...] | None = None,
        stage: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        steps = tuple(float(h) for h in steps) if steps is not None else (float(dt),) * n
        if len(steps) != n or abs(steps[0] - dt) > 1e-12 or min(steps) <= 0:
            raise ConfigError("steps", f"need {n} positive steps, the first = dt = {dt}; got {steps}")
        self.dt, self.n, self.steps = dt, n, steps
        self.horizon_s = float(sum(steps))
        self._args = {
            "dt": dt,
            "n": n,
            "limits": limits,
            "input_weight": input_weight,
            "terminal": terminal,
            "lam": lam,
            "mu": mu,
            "lam_box": lam_box,
            "settings": settings,
            "gravity": gravity,
        }
        self.limits = limits or MPCLimits()
        self.settings = settings or AvoidanceSettings()
        self.P, self.L, self.lam, self.mu = input_weight, np.array(terminal, float), lam, mu
        self.lam_box = lam_box
        self.restarts = 0  # receding steps solved from a second start (receding_solve)
        self.stage = (float(stage[0]), float(stage[1]))
        h = np.array(steps)
        self.w_in = self.P * h / h[0]  # input weights per step (P for equal steps)
        W = np.zeros(2 * n)  # weights of the stacked states ξ[1..N] against their references
        W[0::2], W[1::2] = self.stage[0] * h, self.stage[1] * h
        W[-2:] += self.L
        self.W = W
        self.Psi, self.Phi = condensed_steps(steps)
        self.a_lo, self.a_hi, self.p_lo, self.p_hi, self.v_max = self.limits.bounds(gravity)
        amax = float(min(np.abs(self.a_lo[:2]).min(), self.a_hi[:2].min()))
        self.t_stop = float(self.v_max[:2].max() / (2.0 * amax))
        self._ipopt = None
        self._warm: dict[str, np.ndarray] | None = None
        self._build_qp_parts()

    def with_horizon(self, steps: tuple[float, ...] | None, stage: tuple[float, float]) -> ObstacleNMPC:
        """The same NLP (limits, weights, settings) with other ``steps`` and stage weight."""
        return ObstacleNMPC(**self._args, steps=steps, stage=stage)

    # -- shared pieces --------------------------------------------------------------------
    def _keepout_points(self, a: np.ndarray, xi0: np.ndarray) -> np.ndarray:
        """The N predicted positions and the stopping point, (N + 1, 3)."""
        states = xi0 @ self.Psi.T + a.T @ self.Phi.T  # (3, 2N)
        out = np.empty((self.n + 1, 3))
        out[:-1] = states[:, 0::2].T
        out[-1] = states[:, -2] + self.t_stop * states[:, -1]
        return out

    def references(self, target: np.ndarray) -> np.ndarray:
        """The stacked references ``(3, 2N)`` (per axis p, v of steps 1…N) of a target ``(3, 2)`` or ``(N, 3, 2)``."""
        target = np.asarray(target, float)
        if target.shape == (3, 2):
            return np.tile(target, (1, self.n))
        return np.ascontiguousarray(target.transpose(1, 0, 2).reshape(3, 2 * self.n))

    def cost(self, a: np.ndarray, eps: float, xi0: np.ndarray, target: np.ndarray, eps_box: float = 0.0) -> float:
        """The cost (4.26a) of the accelerations ``a`` (N, 3) and slacks from ``xi0`` towards ``target``
        ((3, 2), or (N, 3, 2) per step)."""
        c = float(np.sum(self.w_in[:, None] * a * a)) + self.lam * eps + self.mu * eps * eps
        c += self.lam_box * eps_box + self.mu * eps_box * eps_box
        ref = self.references(target)
        for ax in range(3):
            states = self.Psi @ xi0[ax] + self.Phi @ a[:, ax]
            c += float(np.sum(self.W * (states - ref[ax]) ** 2))
        return c

    def violation(self, a: np.ndarray, eps: float, xi0: np.ndarray, sel: Selection) -> float:
        """Largest violation of the obstacle constraints at (a, ε) (≤ 0 means satisfied)."""
        q = self._keepout_points(a, xi0)
        d2 = (q[:, None, 0] - sel.around[None, :, 0]) ** 2 + (q[:, None, 1] - sel.around[None, :, 1]) ** 2
        g1 = sel.around[None, :, 2] ** 2 - d2 - eps
        p = q[:-1]
        g2 = self.floors(sel).T - p[:, None, 2] - eps  # (N, i_N)
        return float(max(g1.max(), g2.max()))

    def floors(self, sel: Selection) -> np.ndarray:
        """The fly-over floors per slot and step ``(i_N, N)`` (a per-slot floor holds at every step)."""
        over = np.asarray(sel.over, float)
        return np.repeat(over[:, None], self.n, axis=1) if over.ndim == 1 else over

    # -- IPOPT ----------------------------------------------------------------------------
    def _build_ipopt(self) -> None:
        import casadi as ca

        n, iN = self.n, self.settings.i_n
        a = ca.SX.sym("a", n, 3)
        eps = ca.SX.sym("eps")
        epb = ca.SX.sym("eps_box")
        nr = 6 * n  # the stacked references, axis by axis
        par = ca.SX.sym("p", 6 + nr + 3 * iN + iN * n)
        xi0 = ca.reshape(par[0:6], 2, 3)  # column ax = (p, v)
        refs = [par[6 + 2 * n * ax : 6 + 2 * n * (ax + 1)] for ax in range(3)]
        around = ca.reshape(par[6 + nr : 6 + nr + 3 * iN], iN, 3)
        over = ca.reshape(par[6 + nr + 3 * iN :], n, iN)  # floor of slot i at step k: over[k, i]
        Psi, Phi = ca.DM(self.Psi), ca.DM(self.Phi)
        states = [Psi @ xi0[:, ax] + Phi @ a[:, ax] for ax in range(3)]  # each (2N,)
        pos = [states[ax][0::2] for ax in range(3)]
        vel = [states[ax][1::2] for ax in range(3)]
        w_in, W = ca.DM(self.w_in), ca.DM(self.W)
        J = self.lam * eps + self.mu * eps**2 + self.lam_box * epb + self.mu * epb**2
        for ax in range(3):
            J += ca.dot(w_in, a[:, ax] ** 2) + ca.dot(W, (states[ax] - refs[ax]) ** 2)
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
            g.append(over[:, i] - pos[2] - eps)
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
        par = np.concatenate(
            [
                xi0.ravel(),
                self.references(target).ravel(),
                sel.around.ravel(order="F"),
                self.floors(sel).T.ravel(order="F"),
            ]
        )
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
        lookahead: np.ndarray | None = None,
    ) -> tuple[SolveResult, Selection]:
        """One receding-horizon step: the obstacle slots, the warm start from the ``previous`` plan shifted by
        one MPC period (:func:`~rotorswarm.mpc.horizon.shift_plan`), and the solve.

        With a single target ``(3, 2)`` (per axis (p, v)) the slots are the valid obstacles (4.27) between
        ``xi0`` and the target (:func:`~rotorswarm.mpc.obstacles.select_valid`); with one per step
        ``(N, 3, 2)`` (a route's) those along the reference (:func:`~rotorswarm.mpc.obstacles.select_along`,
        with the route's ``lookahead`` points beyond the horizon).
        Returns the result and the selection (whose ``decision`` the callers log).
        """
        s = self.settings
        nominal = obstacles.nominal(s.r_i, s.r_r)
        target = np.asarray(target, float)
        if target.shape == (3, 2):
            sel = select_valid(nominal, xi0[:, 0], target[:, 0], s)
        else:
            sel = select_along(nominal, xi0[:, 0], target[:, :, 0], s, lookahead)
        warm = None if previous is None else shift_plan(previous, self.steps, self.dt)
        res = self.solve(solver, xi0, target, sel, warm)
        if target.ndim == 3 and res.slack > RESTART_SLACK and (sel.around[:, 0] < FAR / 2).any():
            # A keep-out is violated at the optimum found from the previous plan: on this nonconvex problem that
            # can be a local optimum through the obstacle (the previous plan predates it). Solve again from
            # the route's own track (the optimum without keep-outs, which follows the collision-free route)
            # and keep the better of the two.
            free = dataclasses.replace(sel, around=np.tile([FAR, FAR, s.r_i + s.r_r], (len(sel.around), 1)))
            track = self.solve(solver, xi0, target, free, None)
            if track.ok:
                again = self.solve(solver, xi0, target, sel, track.plan)
                again = dataclasses.replace(again, seconds=res.seconds + track.seconds + again.seconds)
                self.restarts += 1
                if again.ok and again.cost < res.cost:
                    return again, sel
                res = dataclasses.replace(res, seconds=again.seconds)
        return res, sel

    # -- SQP with DAQP --------------------------------------------------------------------------
    def _build_qp_parts(self) -> None:
        n = self.n
        nv = 3 * n + 2  # accelerations, ε (obstacles), ε_b (state box)
        H = np.zeros((nv, nv))
        f_lin = np.zeros(nv)
        self._PhiTW = 2.0 * self.Phi.T * self.W[None, :]  # (N, 2N): the linear term per axis is this × (free − ref)
        for ax in range(3):
            sl = slice(ax * n, (ax + 1) * n)
            H[sl, sl] = 2.0 * (np.diag(self.w_in) + self.Phi.T @ (self.W[:, None] * self.Phi))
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
        self._s_hi = [np.tile([self.p_hi[ax], self.v_max[ax]], n) for ax in range(3)]
        self._s_lo = [np.tile([self.p_lo[ax], -self.v_max[ax]], n) for ax in range(3)]
        self._bu_x = np.concatenate([np.repeat(self.a_hi, n), [1e6, 1e6]])
        self._bl_x = np.concatenate([np.repeat(self.a_lo, n), [0.0, 0.0]])
        self._Phi_p = np.ascontiguousarray(self.Phi[0::2])  # position rows (N × N)
        self._Phi_q = np.vstack([self._Phi_p, self.Phi[-2] + self.t_stop * self.Phi[-1]])

    def _cost(self, x: np.ndarray, free: np.ndarray, ref: np.ndarray) -> float:
        """:meth:`cost` of the stacked variables ``x`` (accelerations axis by axis, ε, ε_b), given the free
        responses ``(3, 2N)`` and the stacked references ``(3, 2N)``."""
        n = self.n
        a = x[: 3 * n].reshape(3, n)
        eps, epb = float(x[-2]), float(x[-1])
        states = free + a @ self.Phi.T
        c = float(np.sum(self.w_in * a * a)) + self.lam * eps + self.mu * eps * eps
        c += self.lam_box * epb + self.mu * epb * epb
        return c + float(np.sum(self.W * (states - ref) ** 2))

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
        n = self.n
        t0 = time.perf_counter()
        a = np.zeros((n, 3)) if warm is None else warm.copy()
        a = np.clip(a, self.a_lo, self.a_hi)
        ref = self.references(target)
        free = xi0 @ self.Psi.T  # (3, 2N): the free responses
        # Linear cost terms from the tracking of the references.
        f0 = self._f_lin.copy()
        f0[: 3 * n] = ((free - ref) @ self._PhiTW.T).ravel()
        s_hi = np.concatenate([v for ax in range(3) for v in (self._s_hi[ax] - free[ax], free[ax] - self._s_lo[ax])])
        Phi_p, Phi_q = self._Phi_p, self._Phi_q
        pfree = free[:, 0::2]  # (3, N)
        # Keep-out rows also constrain the stopping point p[N] + T_s v[N].
        qfree = np.hstack([pfree, (free[:, -2] + self.t_stop * free[:, -1])[:, None]])  # (3, N + 1)
        nq = n + 1
        # Only the occupied slots enter the QP (the dummies' rows are inactive by construction).
        slots = sel.around[sel.around[:, 0] < FAR / 2]  # (k, 3)
        k_ar = len(slots)
        floors = self.floors(sel)
        oi, ok_steps = np.nonzero(floors > -FAR / 2)
        # Fly-over rows are linear: −z[k] − ε ≤ −floor_ik.
        A_over = np.zeros((len(oi), 3 * n + 2))
        A_over[:, 2 * n : 3 * n] = -Phi_p[ok_steps]
        A_over[:, -2] = -1.0
        b_over = -floors[oi, ok_steps] + pfree[2][ok_steps]
        A_ar = np.zeros((k_ar * nq, 3 * n + 2))
        A_ar[:, -2] = -1.0
        n_rows = len(s_hi) + k_ar * nq + len(b_over)
        bl = np.concatenate([self._bl_x, np.full(n_rows, -1e30)])
        x = np.concatenate([a.T.ravel(), [0.0, 0.0]])
        it, ok, status = 0, False, "not-started"
        prev_cost = cost = np.inf
        for it in range(1, max_iter + 1):  # noqa: B007 (the count is reported)
            p = self._keepout_points(x[:-2].reshape(3, n).T, xi0)
            # Linearised keep-out rows: −2(p̄ − o)ᵀ p − ε ≤ −R² + ‖p̄ − o‖² − 2(p̄ − o)ᵀ p̄.
            dx = p[None, :, 0] - slots[:, 0, None]  # (k, N + 1)
            dy = p[None, :, 1] - slots[:, 1, None]
            gx, gy = -2.0 * dx, -2.0 * dy
            A_ar[:, 0:n] = (gx[:, :, None] * Phi_q[None]).reshape(k_ar * nq, n)
            A_ar[:, n : 2 * n] = (gy[:, :, None] * Phi_q[None]).reshape(k_ar * nq, n)
            const = slots[:, 2, None] ** 2 - dx * dx - dy * dy - gx * p[None, :, 0] - gy * p[None, :, 1]
            b_ar = (-const - gx * qfree[0][None] - gy * qfree[1][None]).ravel()
            A = np.ascontiguousarray(np.vstack([self._A_state, A_ar, A_over]))
            bu = np.concatenate([self._bu_x, s_hi, b_ar, b_over])
            sub = solve_qp(self._H, f0, A, bu, bl, x.shape)
            ok, status = sub.ok, sub.status
            if not ok:
                break
            step = float(np.max(np.abs(sub.plan - x)))
            x = sub.plan
            cost = self._cost(x, free, ref)
            if step < tol or abs(prev_cost - cost) < tol * max(1.0, abs(cost)):
                break
            prev_cost = cost
        a = x[:-2].reshape(3, n).T
        if not np.isfinite(cost):
            cost = self._cost(x, free, ref)
        return SolveResult(a, ok, status, time.perf_counter() - t0, it, cost, float(x[-2]))
