"""The global route planner for the obstacle NMPC (beyond the thesis): shortest paths on a 3D grid.

The local NLP of 4.6 can stall in a local minimum (4.7.2, the "cup" of scenario 3), and left to itself
it flies far from the shortest way. :class:`GlobalGuide` plans a route through the NMPC's *own* free
space, so that tracking it is a local job: a grid cell (10 cm horizontally, 15 cm vertically, over the
flight box) is blocked where the NLP would not let the vehicle be, inside a keep-out disc of radius
``r_i + r_r`` (+ ``margin``) of a nominal obstacle (:mod:`rotorswarm.mpc.obstacles`) and below its
fly-over floor ``h_i + δh_safe`` (+ ``margin``). So tall boxes are flown around and short ones over or
around, whichever is shorter. The shortest path on the grid (26 neighbours, Euclidean edge lengths,
Dijkstra from :mod:`scipy.sparse.csgraph`) is pulled taut by line-of-sight shortcuts.

The cells inside an obstacle grown by ``r_r − 0.05`` m (where the vehicle may never be) are removed; the
rest of the keep-out ring is passable at a cost 1,000 times its length, so that a start inside a keep-out
disc (the vehicle may start closer to a corner than r_i + r_r) leaves it by the shortest way. A route
that still crosses the ring farther than ``r_i + r_r + margin`` from the start and the goal means that
*no corridor* is wide enough: :meth:`GlobalGuide.plan` then raises a :class:`~rotorswarm.errors.ConfigError`
saying where it is blocked, and by which obstacles.

:func:`shortest_clear_path` uses the same grid for the metric of :mod:`rotorswarm.sim.metrics`: the
shortest path that keeps a given clearance from every obstacle surface.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from rotorswarm.errors import ConfigError
from rotorswarm.mpc.limits import MPCLimits
from rotorswarm.mpc.obstacles import AvoidanceSettings, ObstacleMap
from rotorswarm.mpc.route import Route

PENALTY = 1.0e3  # cost factor of the keep-out ring (module docstring)
_OFFSETS = [
    (dx, dy, dz)
    for dx in (-1, 0, 1)
    for dy in (-1, 0, 1)
    for dz in (-1, 0, 1)
    if (dx, dy, dz) > (0, 0, 0)  # each undirected edge once
]


class Grid:
    """A regular 3D grid over ``lo``…``hi`` with steps ``res`` (x, y, z) (m)."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, res: tuple[float, float, float]) -> None:
        self.lo, self.res = np.asarray(lo, float), np.asarray(res, float)
        self.shape = tuple(int(v) for v in np.floor((np.asarray(hi, float) - self.lo) / self.res + 1e-9) + 1)
        axes = [self.lo[i] + self.res[i] * np.arange(self.shape[i]) for i in range(3)]
        self.axes = axes
        self.centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    def index(self, p: np.ndarray) -> tuple[int, int, int]:
        """The cell nearest to ``p`` (clipped to the grid)."""
        ijk = np.clip(np.round((np.asarray(p, float) - self.lo) / self.res), 0, np.array(self.shape) - 1)
        return tuple(int(v) for v in ijk)

    def lookup(self, mask: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """``mask`` at the cells nearest to ``pts (M, 3)``."""
        ijk = np.clip(np.round((pts - self.lo) / self.res).astype(int), 0, np.array(self.shape) - 1)
        return mask[ijk[:, 0], ijk[:, 1], ijk[:, 2]]

    def shortest(self, passable: np.ndarray, weight: np.ndarray, start: np.ndarray, goal: np.ndarray):
        """Dijkstra from the cell of ``start`` to that of ``goal`` over ``passable`` cells, each edge costing
        its length times the mean ``weight`` of its cells; the cell path ``(K, 3)`` and the cost, or
        (None, reached) where ``reached`` is the cell mask reachable from the start."""
        shape = self.shape
        idx = np.arange(passable.size).reshape(shape)
        rows, cols, vals = [], [], []
        for dx, dy, dz in _OFFSETS:
            sa = tuple(slice(max(0, -d), s - max(0, d)) for d, s in zip((dx, dy, dz), shape, strict=True))
            sb = tuple(slice(max(0, d), s - max(0, -d)) for d, s in zip((dx, dy, dz), shape, strict=True))
            ok = passable[sa] & passable[sb]
            length = float(np.linalg.norm(np.array([dx, dy, dz]) * self.res))
            rows.append(idx[sa][ok])
            cols.append(idx[sb][ok])
            vals.append(length * 0.5 * (weight[sa][ok] + weight[sb][ok]))
        n = passable.size
        g = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
        s_i, g_i = np.ravel_multi_index(self.index(start), shape), np.ravel_multi_index(self.index(goal), shape)
        dist, pred = dijkstra(g, directed=False, indices=s_i, return_predecessors=True)
        if not np.isfinite(dist[g_i]):
            return None, np.isfinite(dist).reshape(shape)
        path = [g_i]
        while path[-1] != s_i:
            path.append(pred[path[-1]])
        cells = np.array(np.unravel_index(np.array(path[::-1]), shape)).T
        return cells, float(dist[g_i])

    def taut(self, pts: np.ndarray, free: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """Line-of-sight shortcuts of the polyline ``pts``: from each kept vertex, the farthest one in sight."""
        out, i = [pts[0]], 0
        step = float(self.res.min()) / 2
        while i < len(pts) - 1:
            j = len(pts) - 1
            while j > i + 1:
                a, b = pts[i], pts[j]
                k = max(2, int(np.linalg.norm(b - a) / step) + 1)
                u = np.linspace(0.0, 1.0, k)[:, None]
                if np.all(free(a + u * (b - a))):
                    break
                j -= 1
            out.append(pts[j])
            i = j
        return np.array(out)


class GlobalGuide:
    """Routes through the NMPC's free space (module docstring).

    Parameters
    ----------
    settings : AvoidanceSettings
        r_i, r_r, δh_safe of the NLP whose free space the route keeps to.
    limits : MPCLimits
        The flight box (the grid covers it, less 5 cm).
    resolution : float
        Horizontal cell size (m); the vertical one is 1.5 times it.
    margin : float
        Added to the keep-out radius and the fly-over floor (m).
    v_cruise, accel : float
        The route's speed profile (:class:`~rotorswarm.mpc.route.Route`).
    """

    def __init__(
        self,
        settings: AvoidanceSettings,
        limits: MPCLimits,
        resolution: float = 0.1,
        margin: float = 0.08,
        v_cruise: float = 1.2,
        accel: float = 1.0,
    ) -> None:
        self.s, self.limits, self.res, self.margin = settings, limits, resolution, margin
        self.v_cruise, self.accel = v_cruise, accel
        self._lo = np.array(limits.position_min, float) + 0.05
        self._hi = np.array(limits.position_max, float) - 0.05
        self._hi[2] = min(self._hi[2], settings.z_max - 0.05)
        self.grid = self.grid_for(float(0.5 * (self._lo[2] + self._hi[2])))

    def grid_for(self, altitude: float) -> Grid:
        """The grid over the flight box with a level at ``altitude`` (the goal's: a level route stays level)."""
        dz = 1.5 * self.res
        lo = self._lo.copy()
        lo[2] = altitude - dz * np.floor((altitude - self._lo[2]) / dz + 1e-9)
        return Grid(lo, self._hi, (self.res, self.res, dz))

    def blocked_mask(self, obstacles: ObstacleMap, points: np.ndarray) -> np.ndarray:
        """Whether ``points (…, 3)`` lie in the NMPC's keep-out (+ margin): within ``r_i + r_r + margin`` of a
        nominal obstacle horizontally and below its floor ``h_i + δh_safe + margin``."""
        s = self.s
        pts = np.asarray(points, float)
        out = np.zeros(pts.shape[:-1], bool)
        for x, y, r, h in obstacles.nominal(s.r_i, s.r_r):
            out |= (np.hypot(pts[..., 0] - x, pts[..., 1] - y) < r + s.r_r + self.margin) & (
                pts[..., 2] < h + s.dh_safe + self.margin
            )
        return out

    def plan(self, obstacles: ObstacleMap, start: np.ndarray, goal: np.ndarray) -> Route:
        """The smoothed, timed route from ``start`` to ``goal``.

        Raises
        ------
        ConfigError
            ``obstacles``: no corridor wide enough, saying where the route is blocked.
        """
        start, goal = np.asarray(start, float), np.asarray(goal, float)
        self.grid = self.grid_for(float(goal[2]))
        c = self.grid.centres
        ring = self.blocked_mask(obstacles, c)
        interior = obstacles.clearance(c) < self.s.r_r - 0.05
        passable = ~interior
        for p in (start, goal):
            passable[self.grid.index(p)] = True
        weight = np.where(ring, PENALTY, 1.0)
        cells, _ = self.grid.shortest(passable, weight, start, goal)
        if cells is None:
            raise ConfigError("obstacles", f"no route from {start.tolist()} to {goal.tolist()}: {self._where(None)}")
        pts = c[cells[:, 0], cells[:, 1], cells[:, 2]]
        pts[0], pts[-1] = start, goal
        in_ring = ring[cells[:, 0], cells[:, 1], cells[:, 2]]
        R = self.s.r_i + self.s.r_r + self.margin + self.res
        far = (np.linalg.norm(pts - start, axis=1) > R) & (np.linalg.norm(pts - goal, axis=1) > R)
        if (in_ring & far).any():
            p = pts[np.flatnonzero(in_ring & far)[0]]
            raise ConfigError("obstacles", self._where(p, obstacles))

        def free(q: np.ndarray) -> np.ndarray:
            ok = ~self.blocked_mask(obstacles, q)
            near = (np.linalg.norm(q - start, axis=1) < R) | (np.linalg.norm(q - goal, axis=1) < R)
            return ok | (near & ~(obstacles.clearance(q) < self.s.r_r - 0.05))

        taut = self.grid.taut(pts, free)
        return Route(taut, self.v_cruise, self.accel, free=free)

    def _where(self, p: np.ndarray | None, obstacles: ObstacleMap | None = None) -> str:
        s = self.s
        need = 2 * (s.r_i + s.r_r)
        if p is None:
            return "the start or the goal is enclosed"
        near = []
        if obstacles is not None:
            for i, shape in enumerate(obstacles.shapes):
                d = float(shape.distance(np.array([p[0], p[1], min(p[2], shape.height)])))
                if d < need:
                    near.append((d, i, shape))
        near.sort(key=lambda x: x[0])
        names = ", ".join(f"obstacle {i} at ({sh.center[0]:.2f}, {sh.center[1]:.2f})" for _, i, sh in near[:3])
        return (
            f"no corridor wide enough: blocked near ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m"
            + (f" by {names}" if names else "")
            + f"; the vehicle needs {need:.2f} m between tall obstacles (keep-out r_i + r_r = {need / 2:.2f} m each side)"
        )

    def route(self, obstacles: ObstacleMap, start: np.ndarray, goal: np.ndarray) -> list[np.ndarray] | None:
        """The route's vertices after ``start`` (the goal last), or None without a route."""
        try:
            r = self.plan(obstacles, start, goal)
        except ConfigError:
            return None
        return list(r.vertices[1:])


def shortest_clear_path(
    obstacles: ObstacleMap,
    start: np.ndarray,
    goal: np.ndarray,
    clearance: float,
    limits: MPCLimits,
    resolution: float = 0.1,
) -> np.ndarray | None:
    """The shortest path ``(K, 3)`` from ``start`` to ``goal`` that keeps ``clearance`` from every obstacle
    surface, within the flight box: the grid's shortest path (module docstring) pulled taut, an upper
    bound of the exact one within the grid's resolution. None if there is none."""
    lo = np.array(limits.position_min, float)
    hi = np.array(limits.position_max, float)
    grid = Grid(lo, hi, (resolution, resolution, resolution))
    c = grid.centres
    passable = obstacles.clearance(c) >= clearance
    for p in (start, goal):
        passable[grid.index(p)] = True
    cells, _ = grid.shortest(passable, np.ones(passable.shape), start, goal)
    if cells is None:
        return None
    pts = c[cells[:, 0], cells[:, 1], cells[:, 2]]
    pts[0], pts[-1] = start, goal

    def free(q: np.ndarray) -> np.ndarray:
        return obstacles.clearance(q) >= clearance - 1e-9

    return grid.taut(pts, free)
