"""Obstacles for the obstacle-avoiding MPC (thesis 4.6): boxes and cylinders, their nominal "obstacles",
and the valid-obstacle selection (4.27) with the fly-over / fly-around decision (erratum 9).

Every obstacle stands on the floor. A *nominal obstacle* is a vertical cylinder of radius ``r_i`` (0.3 m)
and height ``h_i``; a box becomes one nominal obstacle at each top corner plus points along its long
edges, spaced so that the keep-out discs of radius ``r_i + r_r`` leave at least ``r_r − 5 cm`` between
the vehicle's centre and the box's faces (spacing ≤ 2√((r_i + r_r)² − (r_r − 0.05)²)).

Valid obstacles (4.27), with o the horizontal and h the vertical components, r the vehicle, t the target:

    a_i = (o_t − o_r)·(o_i − o_r)/‖o_t − o_r‖,   b_i = (o_t − o_r) × (o_i − o_r)/‖o_t − o_r‖,
    δ_i = a_i/‖o_t − o_r‖ (h_t − h_r) + h_r − h_i,

and the rule we implement for the lost passage (erratum 9): obstacle i is *valid* (blocks the straight
flight line) when ``0 < a_i < ‖o_t − o_r‖ + r_i + r_r``, ``|b_i| < r_i + r_r`` and ``δ_i < δh_safe``. If every
valid obstacle can be flown over, i.e. ``h_i + δh_safe ≤ z_max − 0.05``, the vehicle flies over them all
(linear constraints ``z[k] ≥ h_i + δh_safe``); otherwise it flies around the valid obstacles (4.30).

One addition of ours, for safety: the line test alone ignores obstacles *beside* the vehicle, which a
curved path (flying around something) can run into. So every nominal obstacle within reach of the
horizon (closer than ``r_i + r_r + reach_m``) that the vehicle is not above (``z < h_i + δh_safe``) and is
not flying over also gets a keep-out slot. The ``i_N`` = 5 slots go to the obstacles closest to the
vehicle; unused slots hold dummies far away, so the problem's structure never changes.

Along a global route (ours, :func:`select_along`) the decision is the route's, not the straight line's:
the route (:mod:`rotorswarm.mpc.route`) was planned around the same keep-out discs and over the same
floors, so an obstacle under the route's reference points is flown over, with its floor
``z ≥ h_i + δh_safe`` at the steps whose reference is within ``r_i + r_r + 0.2`` m of it, and every other
obstacle near the vehicle or the reference path gets a keep-out slot. Obstacles the route did not know
(moved or added in flight) are thereby avoided by the NMPC until the route is re-planned.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from rotorswarm.errors import ConfigError

FAR = 1.0e3  # where unused slots put their dummy obstacles (m)


@dataclass(frozen=True)
class Box:
    """An axis-aligned box on the floor: centre (x, y), size (lx, ly), height h (m)."""

    center: tuple[float, float]
    size: tuple[float, float]
    height: float

    def __post_init__(self) -> None:
        vals = (*self.center, *self.size, self.height)
        if not all(math.isfinite(v) for v in vals):
            raise ConfigError("obstacles.box", f"coordinates must be finite, got {vals}")
        if min(self.size) <= 0 or self.height <= 0:
            raise ConfigError(
                "obstacles.box.size", f"a box needs positive size and height, got {self.size}, {self.height}"
            )

    @property
    def lo(self) -> np.ndarray:
        return np.array([self.center[0] - self.size[0] / 2, self.center[1] - self.size[1] / 2, 0.0])

    @property
    def hi(self) -> np.ndarray:
        return np.array([self.center[0] + self.size[0] / 2, self.center[1] + self.size[1] / 2, self.height])

    def distance(self, p: np.ndarray) -> np.ndarray:
        """Distance from points ``(…, 3)`` to the box (0 inside)."""
        d = np.maximum(np.maximum(self.lo - p, 0.0), p - self.hi)
        return np.linalg.norm(d, axis=-1)

    def nominal(self, r_i: float, spacing: float) -> np.ndarray:
        """Nominal obstacles ``(M, 4)`` of (x, y, r_i, h): the top corners and points along long edges."""
        x0, y0, _ = self.lo
        x1, y1, _ = self.hi
        pts = []
        corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
        for (ax, ay), (bx, by) in zip(corners, corners[1:] + corners[:1], strict=True):
            n = max(1, math.ceil(math.hypot(bx - ax, by - ay) / spacing))
            for k in range(n):
                pts.append((ax + (bx - ax) * k / n, ay + (by - ay) * k / n))
        return np.array([[x, y, r_i, self.height] for x, y in pts])


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder on the floor: centre (x, y), radius and height (m)."""

    center: tuple[float, float]
    radius: float
    height: float

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (*self.center, self.radius, self.height)):
            raise ConfigError("obstacles.cylinder", "coordinates must be finite")
        if self.radius <= 0 or self.height <= 0:
            raise ConfigError("obstacles.cylinder.radius", "a cylinder needs positive radius and height")

    def distance(self, p: np.ndarray) -> np.ndarray:
        dh = np.maximum(np.hypot(p[..., 0] - self.center[0], p[..., 1] - self.center[1]) - self.radius, 0.0)
        dv = np.maximum(p[..., 2] - self.height, 0.0)
        return np.hypot(dh, dv)

    def nominal(self, r_i: float, spacing: float) -> np.ndarray:
        return np.array([[self.center[0], self.center[1], max(r_i, self.radius), self.height]])


@dataclass(frozen=True)
class ObstacleMap:
    boxes: tuple[Box, ...] = ()
    cylinders: tuple[Cylinder, ...] = ()

    @property
    def shapes(self) -> tuple[Box | Cylinder, ...]:
        return (*self.boxes, *self.cylinders)

    def clearance(self, p: np.ndarray) -> np.ndarray:
        """Distance from points ``(…, 3)`` to the nearest obstacle surface (inf without obstacles)."""
        p = np.asarray(p, float)
        if not self.shapes:
            return np.full(p.shape[:-1], np.inf)
        return np.min([s.distance(p) for s in self.shapes], axis=0)

    def nominal(self, r_i: float = 0.3, r_r: float = 0.5) -> np.ndarray:
        spacing = 2.0 * math.sqrt(max((r_i + r_r) ** 2 - (r_r - 0.05) ** 2, 1e-6))
        parts = [s.nominal(r_i, spacing) for s in self.shapes]
        return np.vstack(parts) if parts else np.zeros((0, 4))

    def check_route(self, start: np.ndarray, goal: np.ndarray, r_r: float = 0.5, keep_out: bool = True) -> None:
        """Refuse a flight whose start or goal lies inside (or within r_r of) an obstacle, and (``keep_out``)
        a goal inside the NMPC's keep-out (:meth:`check_goal_reachable`)."""
        for name, p in (("start", start), ("goal", goal)):
            p = np.asarray(p, float)
            if not np.isfinite(p).all():
                raise ConfigError(name, f"must be finite, got {p.tolist()}")
            c = float(self.clearance(p))
            if c < r_r:
                raise ConfigError(
                    name, f"{p.tolist()} is {c:.2f} m from an obstacle, closer than the vehicle's safety radius {r_r} m"
                )
        if keep_out:
            self.check_goal_reachable(np.asarray(goal, float), AvoidanceSettings(r_r=r_r))

    def check_goal_reachable(self, goal: np.ndarray, s: AvoidanceSettings | None = None) -> None:
        """Refuse a goal inside the NMPC's keep-out: within ``r_i + r_r`` (horizontally) of a nominal obstacle
        whose fly-over floor ``h_i + δh_safe`` is above the goal. The NLP's soft keep-out would hold the
        vehicle off such a goal for ever."""
        s = s or AvoidanceSettings()
        for i, shape in enumerate(self.shapes):
            nom = shape.nominal(s.r_i, 2.0 * math.sqrt(max((s.r_i + s.r_r) ** 2 - (s.r_r - 0.05) ** 2, 1e-6)))
            d = np.hypot(nom[:, 0] - goal[0], nom[:, 1] - goal[1]) - (nom[:, 2] + s.r_r)
            inside = (d < 0) & (goal[2] < nom[:, 3] + s.dh_safe)
            if inside.any():
                raise ConfigError(
                    "goal",
                    f"{goal.tolist()} is inside the keep-out of obstacle {i} at {tuple(round(c, 2) for c in shape.center)}"
                    f" ({-float(d[inside].min()):.2f} m within r_i + r_r = {s.r_i + s.r_r:.2f} m of its nominal "
                    f"obstacles, below its fly-over height {float(nom[0, 3]) + s.dh_safe:.2f} m): the vehicle could "
                    "not reach it",
                )


@dataclass(frozen=True)
class AvoidanceSettings:
    """Numbers of 4.7.1: r_i, r_r, δh_safe and i_N; ``z_max`` is the flight box's ceiling."""

    r_i: float = 0.3
    r_r: float = 0.5
    dh_safe: float = 0.5
    i_n: int = 5
    z_max: float = 2.5
    reach_m: float = 1.0

    @property
    def face_clearance(self) -> float:
        """The clearance (m) the keep-out discs leave at least between the vehicle's centre and a box's
        faces, ``r_r − 5 cm`` (module docstring)."""
        return self.r_r - 0.05


@dataclass
class Selection:
    """The NLP's obstacle slots: keep-out discs (x, y, R) and fly-over floors (z_min) per slot."""

    around: np.ndarray  # (i_N, 3): x, y, R = r_i + r_r; dummies at FAR
    over: np.ndarray  # (i_N,) minimum altitude, or (i_N, N) per step; dummies (inactive) at −FAR
    decision: str  # "none" | "over" | "around"
    valid: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))


def select_valid(nominal: np.ndarray, position: np.ndarray, target: np.ndarray, s: AvoidanceSettings) -> Selection:
    """Valid-obstacle selection (4.27) and the fly-over / fly-around decision (module docstring)."""
    around = np.tile([FAR, FAR, s.r_i + s.r_r], (s.i_n, 1))
    over = np.full(s.i_n, -FAR)
    if len(nominal) == 0:
        return Selection(around, over, "none")
    o_r, h_r = position[:2], position[2]
    o_t, h_t = target[:2], target[2]
    line = o_t - o_r
    L = max(float(np.linalg.norm(line)), 1e-6)
    rel = nominal[:, :2] - o_r
    a = rel @ line / L
    b = (line[0] * rel[:, 1] - line[1] * rel[:, 0]) / L
    delta = a / L * (h_t - h_r) + h_r - nominal[:, 3]
    R = nominal[:, 2] + s.r_r
    valid = (a > 0) & (a < L + R) & (np.abs(b) < R) & (delta < s.dh_safe)
    dist = np.linalg.norm(rel, axis=1)
    near = (dist < R + s.reach_m) & (h_r < nominal[:, 3] + s.dh_safe)
    decision = "none"
    fly_over = np.zeros(len(nominal), bool)
    if valid.any():
        if (nominal[valid, 3] + s.dh_safe <= s.z_max - 0.05).all():
            decision = "over"
            fly_over = valid.copy()
        else:
            decision = "around"
    keep_out = (valid & ~fly_over) | (near & ~fly_over)
    # Fly-over floors: the valid obstacles by distance along the line.
    idx_over = np.flatnonzero(fly_over)
    idx_over = idx_over[np.argsort(a[idx_over])][: s.i_n]
    over[: len(idx_over)] = nominal[idx_over, 3] + s.dh_safe
    idx_around = np.flatnonzero(keep_out)
    idx_around = idx_around[np.argsort(dist[idx_around])][: s.i_n]
    around[: len(idx_around), :2] = nominal[idx_around, :2]
    around[: len(idx_around), 2] = nominal[idx_around, 2] + s.r_r
    return Selection(around, over, decision, nominal[valid])


def _distance_to_polyline(q: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Horizontal distance of points ``q (M, 2)`` to the polyline ``path (K, 2)``, ``(M,)``."""
    if len(path) == 1:
        return np.linalg.norm(q - path[0], axis=1)
    a, b = path[:-1], path[1:]
    ab = b - a
    L2 = np.maximum(np.sum(ab * ab, axis=1), 1e-12)
    u = np.clip(np.einsum("mkd,kd->mk", q[:, None, :] - a[None], ab) / L2, 0.0, 1.0)
    closest = a[None] + u[..., None] * ab[None]
    return np.min(np.linalg.norm(q[:, None, :] - closest, axis=2), axis=1)


def select_along(
    nominal: np.ndarray,
    position: np.ndarray,
    path: np.ndarray,
    s: AvoidanceSettings,
    lookahead: np.ndarray | None = None,
) -> Selection:
    """Slots for a flight along the reference points ``path`` (N, 3) of a global route (module docstring);
    ``lookahead`` (K, 3), the route beyond the horizon, also counts for the fly-over decision (an obstacle
    the references are only approaching is not a keep-out if the route flies over it).

    Returns floors per step, ``over`` of shape (i_N, N).
    """
    n = len(path)
    around = np.tile([FAR, FAR, s.r_i + s.r_r], (s.i_n, 1))
    over = np.full((s.i_n, n), -FAR)
    if len(nominal) == 0:
        return Selection(around, over, "none")
    R = nominal[:, 2] + s.r_r
    floor = nominal[:, 3] + s.dh_safe
    poly = np.vstack([position[None], path])
    d_path = _distance_to_polyline(nominal[:, :2], poly[:, :2])
    dist = np.linalg.norm(nominal[:, :2] - position[:2], axis=1)
    # Which reference points lie above an obstacle's disc, and whether all of them clear its floor.
    dxy = np.linalg.norm(path[None, :, :2] - nominal[:, None, :2], axis=2)  # (M, N)
    route = path if lookahead is None else np.vstack([path, lookahead])
    dxy_r = np.linalg.norm(route[None, :, :2] - nominal[:, None, :2], axis=2)
    inside = dxy_r < R[:, None]
    high = route[None, :, 2] >= floor[:, None] - 0.05
    fly_over = inside.any(axis=1) & np.all(high | ~inside, axis=1)
    near = ((dist < R + s.reach_m) | (d_path < R + 0.5)) & (position[2] < floor)
    keep_out = near & ~fly_over
    idx_over = np.flatnonzero(fly_over)
    idx_over = idx_over[np.argsort(dist[idx_over])][: s.i_n]
    active = dxy[idx_over] < (R[idx_over, None] + 0.2)
    over[: len(idx_over)] = np.where(active, floor[idx_over, None], -FAR)
    idx_around = np.flatnonzero(keep_out)
    idx_around = idx_around[np.argsort(dist[idx_around])][: s.i_n]
    around[: len(idx_around), :2] = nominal[idx_around, :2]
    around[: len(idx_around), 2] = R[idx_around]
    to_end = path[-1, :2] - position[:2]
    ahead = ((nominal[:, :2] - position[:2]) @ to_end > 0.0) & (np.linalg.norm(to_end) > 0.3)
    beside = keep_out & ahead & (_distance_to_polyline(nominal[:, :2], path[:, :2]) < R + 0.25)
    if len(idx_over):
        decision = "over"
    elif beside.any():
        decision = "around"
    else:
        decision = "none"
    return Selection(around, over, decision, nominal[fly_over | beside])


@dataclass(frozen=True)
class StaticObstacles:
    """An obstacle source (``t -> ObstacleMap``) that never changes; picklable."""

    obstacles: ObstacleMap

    def __call__(self, t: float) -> ObstacleMap:
        return self.obstacles


ObstacleSource = Callable[[float], ObstacleMap]  # the obstacles at time t, read at every MPC step
