"""The obstacle-avoiding robust MPC as a controller (thesis 4.6, (4.24)–(4.30)).

The robust MPC of :mod:`rotorswarm.control.mpc` (nominal MPC with the wrench observer) whose QP is replaced
by the obstacle NLP of :mod:`rotorswarm.mpc.obstacle_nlp`, solved at 50 Hz with N = 12 steps by IPOPT (the
reference) or SQP/DAQP (the fast path), with the obstacles read at every MPC step.

Beyond the thesis, and the default:

* the N = 12 steps grow along the horizon (:func:`~rotorswarm.mpc.horizon.long_steps`): four at 20 ms,
  then longer, ``horizon_s`` = 1.2 s in all (the thesis's 0.24 s with ``horizon_s = 0``);
* ``guide``: a global route (:mod:`rotorswarm.mpc.guide`), planned at the first step through the NMPC's own
  free space, smoothed and timed (:mod:`rotorswarm.mpc.route`), tracked with the per-step weight
  ``stage_weight`` and re-planned when the field changes and blocks it (:mod:`rotorswarm.mpc.follow`);
  the NMPC's keep-out constraints avoid what the route does not know. ``guide = false`` is the thesis's
  NMPC, which steers for the goal itself and can stall in a local minimum (4.7.2).

A failed solve keeps the last feasible plan and is counted (as in every MPC here); a command never
contains NaN.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rotorswarm.control.base import Command, Reference, StateEstimate
from rotorswarm.control.mpc import MPCPosition
from rotorswarm.control.registry import register_controller
from rotorswarm.errors import ConfigError
from rotorswarm.mpc.follow import RouteFollower
from rotorswarm.mpc.guide import GlobalGuide
from rotorswarm.mpc.horizon import long_steps
from rotorswarm.mpc.limits import LONG_HORIZON_S, ROUTE_STAGE_WEIGHT
from rotorswarm.mpc.obstacle_nlp import SOLVERS, ObstacleNMPC
from rotorswarm.mpc.obstacles import AvoidanceSettings, ObstacleMap, ObstacleSource
from rotorswarm.mpc.result import SolveResult, solve_stats


@register_controller("obstacle-mpc", "robust MPC with obstacle avoidance (IPOPT or SQP/DAQP), thesis 4.6")
@dataclass
class ObstacleMPC(MPCPosition):
    """Robust MPC (observer) with obstacle avoidance, (4.24)–(4.30), at 50 Hz with N = 12, for one vehicle.

    ``obstacles(t)`` is read at every MPC step, so obstacles may move or appear in flight.
    ``solver`` is ``"ipopt"`` (reference) or ``"sqp"`` (fast path). ``guide`` (default) flies along a global
    route, ``horizon_s`` is the span of the growing steps (0: N equal steps of 1/``mpc_rate_hz``, the
    thesis's), ``stage_weight`` the route-tracking weight and ``replan_check_s`` the least time between
    checks of the route against a changed field (module docstring).
    """

    mode: str = "robust"
    solver: str = "ipopt"
    guide: bool = True
    horizon_s: float = LONG_HORIZON_S
    stage_weight: tuple[float, float] = ROUTE_STAGE_WEIGHT
    replan_check_s: float = 0.25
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
        if not (np.isfinite(self.horizon_s) and self.horizon_s >= 0):
            raise ConfigError("obstacle-mpc.horizon_s", f"must be >= 0 (0: equal steps), got {self.horizon_s}")
        super().__post_init__()
        steps = long_steps(self.dt, self.horizon, self.horizon_s) if self.horizon_s > 0 else None
        self.nmpc = ObstacleNMPC(
            self.dt,
            self.horizon,
            self.limits,
            self.input_weight,
            tuple(self.terminal_weight),
            settings=self.settings,
            gravity=self.model.gravity,
            steps=steps,
            stage=tuple(self.stage_weight) if self.guide else (0.0, 0.0),
        )
        self.guide_planner = GlobalGuide(self.settings, self.limits) if self.guide else None
        self.reset()

    def reset(self) -> None:
        super().reset()
        self.decisions: list[str] = []
        self._t = 0.0
        planner = getattr(self, "guide_planner", None)  # None while the base class sets up
        self.follower = RouteFollower(planner, self.nmpc.steps, self.replan_check_s) if planner is not None else None

    def update(self, t: float, est: StateEstimate, ref: Reference) -> Command:
        self._t = t
        return super().update(t, est, ref)

    def _solve(self, xi0: np.ndarray, target: np.ndarray) -> list[SolveResult]:
        """The obstacle NLP's receding step for the one vehicle, along the route or towards the goal."""
        obstacles = self.obstacles(self._t) if self.obstacles is not None else ObstacleMap()
        target = target[0]
        if self.follower is not None:
            refs = self.follower.references(self._t, xi0[0, :, 0], target[:, 0], obstacles)
            if refs is not None:
                target = refs
        previous = self._plan[0] if self._has_plan[0] else None
        ahead = self.follower.lookahead() if self.follower is not None else None
        res, sel = self.nmpc.receding_solve(self.solver, xi0[0], target, obstacles, previous, ahead)
        self.decisions.append(sel.decision)
        self.solve_times.append(res.seconds)
        return [res]

    def stats(self) -> dict[str, float | int]:
        out: dict = dict(solve_stats(self.solves, self.failures, self.solve_times))
        out["restarts"] = self.nmpc.restarts
        if self.follower is not None:
            out.update(self.follower.stats())
        return out
