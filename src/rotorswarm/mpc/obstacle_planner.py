"""The obstacle NMPC of 4.6 as an online trajectory planner in front of a tracking controller (thesis 1.2, 4.8).

It solves the NLP of :mod:`rotorswarm.mpc.obstacle_nlp` at ``rate_hz`` from its own previous plan
(re-seeded from the estimate at start or when the vehicle is more than ``reseed_m`` away) towards
``target(t)``, with the obstacles read at every solve, and hands the controller the plan's exact state at
any time: position, velocity and acceleration of the piecewise-constant acceleration plan
(ξ[k+1] = A ξ[k] + B a[k] of (4.3)), jerk from its steps. A failed solve keeps the last feasible plan
and is counted.

Beyond the thesis, and the default (``guide``): the planner flies along a global route with the growing
horizon of ``horizon_s`` (:mod:`rotorswarm.mpc.follow`, as the ``obstacle-mpc`` controller does), the
route re-planned when the field changes and blocks it; ``guide = False`` is the thesis's planner, which
steers for the target itself.
"""

from __future__ import annotations

import numpy as np

from rotorswarm.control.base import Reference, StateEstimate
from rotorswarm.errors import ConfigError
from rotorswarm.mpc.follow import RouteFollower
from rotorswarm.mpc.guide import GlobalGuide
from rotorswarm.mpc.horizon import long_steps
from rotorswarm.mpc.limits import LONG_HORIZON_S, ROUTE_STAGE_WEIGHT
from rotorswarm.mpc.obstacle_nlp import SOLVERS, ObstacleNMPC
from rotorswarm.mpc.obstacles import ObstacleSource
from rotorswarm.mpc.result import solve_stats
from rotorswarm.trajectory import Trajectory


class ObstaclePlanner:
    """The obstacle NMPC as a :class:`~rotorswarm.trajectory.Planner`: plug it in wherever a trajectory goes
    (e.g. in front of RobOR+).

    Parameters
    ----------
    target : Trajectory
        Where to go; its position and velocity at the solve time are the NLP's terminal reference.
    obstacles : ObstacleSource
        ``t -> ObstacleMap``, read at every solve.
    nmpc : ObstacleNMPC, optional
        The NLP (default: its defaults).
    rate_hz : float
        Re-planning rate.
    solver : str
        ``"sqp"`` (fast path) or ``"ipopt"`` (reference).
    reseed_m : float
        Distance between the vehicle and the plan beyond which the plan restarts from the estimate.
    guide : bool
        Fly along a global route (module docstring).
    horizon_s : float
        Span of the growing horizon that replaces ``nmpc``'s steps (s); 0 keeps ``nmpc``'s.
    """

    def __init__(
        self,
        target: Trajectory,
        obstacles: ObstacleSource,
        nmpc: ObstacleNMPC | None = None,
        rate_hz: float = 50.0,
        solver: str = "sqp",
        reseed_m: float = 0.75,
        guide: bool = True,
        horizon_s: float = LONG_HORIZON_S,
    ) -> None:
        if solver not in SOLVERS:
            raise ConfigError("planner.solver", f"must be ipopt or sqp, got {solver!r}")
        if not (np.isfinite(horizon_s) and horizon_s >= 0):
            raise ConfigError("planner.horizon_s", f"must be >= 0 (0: the NMPC's steps), got {horizon_s}")
        self.target_fn, self.obstacles = target, obstacles
        nmpc = nmpc or ObstacleNMPC()
        if horizon_s > 0 or guide:
            steps = long_steps(nmpc.dt, nmpc.n, horizon_s) if horizon_s > 0 else nmpc.steps
            nmpc = nmpc.with_horizon(steps, ROUTE_STAGE_WEIGHT if guide else (0.0, 0.0))
        self.nmpc = nmpc
        self.follower = RouteFollower(GlobalGuide(nmpc.settings, nmpc.limits), nmpc.steps) if guide else None
        self.rate_hz, self.solver, self.reseed_m = float(rate_hz), solver, reseed_m
        self._edges = np.concatenate([[0.0], np.cumsum(self.nmpc.steps)])
        self._t0: float | None = None
        self._xi0 = np.zeros((3, 2))
        self._a = np.zeros((self.nmpc.n, 3))
        self.solves = self.failures = 0
        self.solve_times: list[float] = []
        self.decisions: list[str] = []

    def _state(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity and acceleration of the current plan at time ``t`` (at rest past its horizon)."""
        k, d = self._step_at(t)
        p, v = self._xi0[:, 0].copy(), self._xi0[:, 1].copy()
        for j in range(k):
            a, h = self._a[j], self.nmpc.steps[j]
            p, v = p + v * h + 0.5 * a * h * h, v + a * h
        if k >= self.nmpc.n:
            return p, np.zeros(3), np.zeros(3)
        a = self._a[k]
        return p + v * d + 0.5 * a * d * d, v + a * d, a

    def _step_at(self, t: float) -> tuple[int, float]:
        """The plan's step at time ``t`` and the time into it (N past the horizon)."""
        tau = max(t - (self._t0 or 0.0), 0.0)
        edges = self._edges
        k = int(np.searchsorted(edges, tau, side="right") - 1)
        if k >= self.nmpc.n:
            return self.nmpc.n, 0.0
        return k, tau - float(edges[k])

    def update(self, t: float, est: StateEstimate) -> bool:
        """Re-plan at time ``t`` from the plan (or the estimate); returns False on a fallback."""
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
        if self.follower is not None:
            refs = self.follower.references(t, xi0[:, 0], target[:, 0], obstacles)
            if refs is not None:
                target = refs
        previous = None if self._t0 is None else self._a
        ahead = self.follower.lookahead() if self.follower is not None else None
        res, sel = self.nmpc.receding_solve(self.solver, xi0, target, obstacles, previous, ahead)
        self.decisions.append(sel.decision)
        self.solve_times.append(res.seconds)
        if not res.ok:
            self.failures += 1
            if self._t0 is None:
                self._t0, self._xi0, self._a = t, np.stack([pos, np.zeros(3)], axis=1), np.zeros((self.nmpc.n, 3))
            return False
        self.solves += 1
        self._t0, self._xi0, self._a = t, xi0, res.plan
        return True

    def __call__(self, t: float) -> Reference:
        if self._t0 is None:
            return self.target_fn(t)
        p, v, a = self._state(t)
        k = min(self._step_at(t)[0], self.nmpc.n - 1)
        nxt = self._a[k + 1] if k + 1 < self.nmpc.n else np.zeros(3)
        jerk = (nxt - self._a[k]) / self.nmpc.steps[k]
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

    def target(self, t: float) -> Reference:
        return self.target_fn(t)

    def switch_times(self) -> list[float]:
        return list(getattr(self.target_fn, "switch_times", lambda: [0.0])())

    def stats(self) -> dict[str, float | int]:
        out: dict = dict(solve_stats(self.solves, self.failures, self.solve_times, "ms", (50, 99)))
        out["restarts"] = self.nmpc.restarts
        if self.follower is not None:
            out.update(self.follower.stats())
        return out
