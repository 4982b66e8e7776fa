"""Following a global route with the obstacle NMPC, re-planned when the field changes (beyond the thesis).

:class:`RouteFollower` holds the route of :class:`~rotorswarm.mpc.guide.GlobalGuide` from the vehicle's
position to the goal, planned at the first MPC step (and again when the goal moves), and hands the NLP
its per-step references (:meth:`~rotorswarm.mpc.route.Route.references`). The obstacles are read at
every step; when they differ from those last checked, at most every ``check_s`` seconds, the rest of the
route is tested against the new field's keep-out, and re-planned from the vehicle's position if it is
blocked. In between (a box moved or added in flight) the NMPC's own keep-out constraints avoid what the
route does not know. If no route can be found (a gap closed in flight), the last route is kept and the
search repeated at the next check; without any route the NLP falls back on the thesis's single target.
"""

from __future__ import annotations

import numpy as np

from rotorswarm.errors import ConfigError
from rotorswarm.mpc.guide import GlobalGuide
from rotorswarm.mpc.obstacles import ObstacleMap
from rotorswarm.mpc.route import Route


class RouteFollower:
    """Per-step references along a global route, re-planned when the field changes (module docstring).

    Parameters
    ----------
    guide : GlobalGuide
        The route planner.
    steps : tuple of float
        The NLP's step lengths (s).
    check_s : float
        Least time between two checks of the route against a changed field (s).
    """

    def __init__(self, guide: GlobalGuide, steps: tuple[float, ...], check_s: float = 0.25) -> None:
        self.guide, self.steps, self.check_s = guide, tuple(steps), float(check_s)
        self.route: Route | None = None
        self.routes: list[tuple[float, np.ndarray]] = []  # (time, vertices) of every route planned
        self.replans = 0
        self.failed_plans = 0
        self._goal: np.ndarray | None = None
        self._checked: ObstacleMap | None = None
        self._t_check = -np.inf

    def _plan(self, t: float, obstacles: ObstacleMap, pos: np.ndarray, goal: np.ndarray) -> None:
        try:
            route = self.guide.plan(obstacles, pos, goal)
        except ConfigError:
            self.failed_plans += 1
            return
        if self.route is not None:
            self.replans += 1
        self.route = route
        self.routes.append((t, route.points.copy()))

    def references(self, t: float, pos: np.ndarray, goal: np.ndarray, obstacles: ObstacleMap) -> np.ndarray | None:
        """References ``(N, 3, 2)`` for the vehicle at ``pos`` flying to ``goal`` at time ``t``, or None without
        a route."""
        goal = np.asarray(goal, float)
        if self._goal is None or np.linalg.norm(goal - self._goal) > 1e-6:
            self._goal, self.route = goal.copy(), None
            self._plan(t, obstacles, pos, goal)
            self._checked, self._t_check = obstacles, t
        elif obstacles != self._checked and t - self._t_check >= self.check_s:
            self._checked, self._t_check = obstacles, t
            if self.route is None or self.route.blocked_by(
                lambda q: self.guide.blocked_mask(obstacles, q), self.route.progress()
            ):
                self._plan(t, obstacles, pos, goal)
        elif self.route is None and t - self._t_check >= self.check_s:
            self._t_check = t
            self._plan(t, obstacles, pos, goal)
        if self.route is None:
            return None
        return self.route.references(pos, self.steps)

    def stats(self) -> dict[str, object]:
        """Re-plans, failed plans, the first route's points (m) and the current route's length (m)."""
        return {
            "route_replans": self.replans,
            "route_failed_plans": self.failed_plans,
            "route_m": self.routes[0][1].tolist() if self.routes else [],
            "route_length_m": self.route.length if self.route is not None else float("nan"),
        }

    def lookahead(self) -> np.ndarray | None:
        """The route's next metre beyond the last references, every 25 cm ``(4, 3)`` (None without a route):
        what the obstacle selection needs to tell an obstacle to be flown over from one to fly around."""
        return None if self.route is None else self.route.ahead(np.array([0.25, 0.5, 0.75, 1.0]))
