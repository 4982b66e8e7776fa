"""The obstacle-avoiding robust MPC as a controller (thesis 4.6, (4.24)–(4.30)).

The robust MPC of :mod:`rotorswarm.control.mpc` (nominal MPC with the wrench observer) whose QP is replaced
by the obstacle NLP of :mod:`rotorswarm.mpc.obstacle_nlp`, solved at 50 Hz with N = 12 by IPOPT (the
reference) or SQP/DAQP (the fast path), with the obstacles read at every MPC step. With ``guide`` the
global guide of :mod:`rotorswarm.mpc.guide` (beyond the thesis) takes over the target while the vehicle
stalls in a local minimum (4.7.2). A failed solve keeps the last feasible plan and is counted (as in every
MPC here); a command never contains NaN.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rotorswarm.control.base import Command, Reference, StateEstimate
from rotorswarm.control.mpc import MPCPosition
from rotorswarm.control.obstacles import AvoidanceSettings, ObstacleMap, ObstacleSource
from rotorswarm.control.registry import register_controller
from rotorswarm.errors import ConfigError
from rotorswarm.mpc.guide import GlobalGuide
from rotorswarm.mpc.obstacle_nlp import SOLVERS, ObstacleNMPC
from rotorswarm.mpc.result import SolveResult, solve_stats


@register_controller("obstacle-mpc", "robust MPC with obstacle avoidance (IPOPT or SQP/DAQP), thesis 4.6")
@dataclass
class ObstacleMPC(MPCPosition):
    """Robust MPC (observer) with obstacle avoidance, (4.24)–(4.30), at 50 Hz with N = 12, for one vehicle.

    ``obstacles(t)`` is read at every MPC step, so obstacles may move or appear in flight.
    ``solver`` is ``"ipopt"`` (reference) or ``"sqp"`` (fast path). ``guide=True`` adds the global guide,
    asked for a route when the distance to the goal has not shrunk by 5 cm within ``stall_s``.
    """

    mode: str = "robust"
    solver: str = "ipopt"
    guide: bool = False
    stall_s: float = 2.0
    settings: AvoidanceSettings = field(default_factory=AvoidanceSettings)
    obstacles: ObstacleSource | None = None

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise ConfigError("obstacle-mpc.solver", f"must be ipopt or sqp, got {self.solver!r}")
        if self.n != 1:
            raise ConfigError(
                "n",
                f"obstacle-mpc flies one vehicle, got {self.n}: the obstacles are fixed or moved by the scenario, "
                "not the other vehicles, so several vehicles would not avoid each other",
            )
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

    def update(self, t: float, est: StateEstimate, ref: Reference) -> Command:
        self._t = t
        return super().update(t, est, ref)

    def _current_target(self, pos: np.ndarray, goal: np.ndarray, obstacles: ObstacleMap) -> np.ndarray:
        """The goal, or the guide's next waypoint once the vehicle has stalled."""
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

    def _solve(self, xi0: np.ndarray, target: np.ndarray) -> list[SolveResult]:
        """The obstacle NLP's receding step for the one vehicle, towards the goal or the guide's waypoint."""
        obstacles = self.obstacles(self._t) if self.obstacles is not None else ObstacleMap()
        target = target[0].copy()
        target[:, 0] = self._current_target(xi0[0, :, 0], target[:, 0].copy(), obstacles)
        previous = self._plan[0] if self._has_plan[0] else None
        res, sel = self.nmpc.receding_solve(self.solver, xi0[0], target, obstacles, previous)
        self.decisions.append(sel.decision)
        self.solve_times.append(res.seconds)
        return [res]

    def stats(self) -> dict[str, float | int]:
        return {**solve_stats(self.solves, self.failures, self.solve_times), "guide_used": self.guide_used}
