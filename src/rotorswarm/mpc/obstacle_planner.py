"""The obstacle NMPC of 4.6 as an online trajectory planner in front of a tracking controller (thesis 1.2, 4.8).

It solves the NLP of :mod:`rotorswarm.mpc.obstacle_nlp` at ``rate_hz`` from its own previous plan
(re-seeded from the estimate at start or when the vehicle is more than ``reseed_m`` away) towards
``target(t)``, with the obstacles read at every solve, and hands the controller the plan's exact state at
any time: position, velocity and acceleration of the piecewise-constant acceleration plan
(ξ[k+1] = A ξ[k] + B a[k] of (4.3)), jerk from its steps. A failed solve keeps the last feasible plan
and is counted.
"""

from __future__ import annotations

import numpy as np

from rotorswarm.control.base import Reference, StateEstimate
from rotorswarm.control.obstacles import ObstacleSource
from rotorswarm.errors import ConfigError
from rotorswarm.mpc.obstacle_nlp import SOLVERS, ObstacleNMPC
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
    """

    def __init__(
        self,
        target: Trajectory,
        obstacles: ObstacleSource,
        nmpc: ObstacleNMPC | None = None,
        rate_hz: float = 50.0,
        solver: str = "sqp",
        reseed_m: float = 0.75,
    ) -> None:
        if solver not in SOLVERS:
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
        """Position, velocity and acceleration of the current plan at time ``t`` (at rest past its horizon)."""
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
        previous = None if self._t0 is None else self._a
        res, sel = self.nmpc.receding_solve(self.solver, xi0, target, self.obstacles(t), previous)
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

    def target(self, t: float) -> Reference:
        return self.target_fn(t)

    def switch_times(self) -> list[float]:
        return list(getattr(self.target_fn, "switch_times", lambda: [0.0])())

    def stats(self) -> dict[str, float | int]:
        return solve_stats(self.solves, self.failures, self.solve_times, "ms", (50,))
