"""A global guide for the obstacle MPC: a route through free space by A* on a grid (beyond the thesis).

The local NLP of 4.6 can stall in a local minimum (4.7.2, the "cup" of scenario 3); the guide then hands
the MPC line-of-sight waypoints around it.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from rotorswarm.control.obstacles import AvoidanceSettings, ObstacleMap
from rotorswarm.mpc.limits import MPCLimits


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
        """Waypoints (at the goal's altitude) from ``start`` to ``goal``, the goal last; None without a route."""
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

        def cell(p: np.ndarray) -> tuple[int, int]:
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

        def visible(a: np.ndarray, b: np.ndarray) -> bool:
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
