"""A global route for the obstacle NMPC to track (beyond the thesis): a smoothed polyline with a speed
profile, and the per-step references the NLP tracks along it.

The route comes from :class:`~rotorswarm.mpc.guide.GlobalGuide` (a shortest path through the NMPC's own
free space). Here it is *smoothed*: each corner is replaced by a quadratic Bézier arc between points up
to ``corner_m`` before and after it where the arc stays in free space; and *timed*: a speed profile

    v(s) = min(v_cruise, √(v_0² + 2 a s), √(2 b (L − s)), √(v_c² + 2 a |s_c − s|) for each corner c)

(start from rest, brake to rest at the goal at the gentler b, slow to ``v_c`` through a sharp turn), integrated once into
the time of arc t(s). At each MPC step the vehicle's progress s_0 is its projection on the route (in a
window around the last one), and the reference of step k of the horizon is the route's point and
velocity at s(t(s_0) + τ_k), τ_k the end of step k. The references depend on where the vehicle is, not
on the clock: a vehicle held up by an obstacle the route did not know is not pulled along.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


class Route:
    """A route ``points (K, 3)`` from the start to the goal (the goal last), smoothed and timed.

    Parameters
    ----------
    points : numpy.ndarray
        The polyline's vertices (m), at least two.
    v_cruise, accel : float
        Cruise speed (m/s) and the acceleration of the speed profile (m/s²).
    brake : float
        The deceleration to rest at the goal (m/s²).
    free : callable, optional
        ``free(points (M, 3)) -> bool (M,)``: whether points are in free space; corners are rounded only
        where the arc stays free (without it, not at all).
    corner_m : float
        How far before and after a corner its arc starts (at most half the adjacent segments).
    v_corner : float
        Speed at a right-angle turn; sharper turns are slower, straight ones not slowed.
    """

    def __init__(
        self,
        points: np.ndarray,
        v_cruise: float = 1.2,
        accel: float = 1.0,
        free: Callable[[np.ndarray], np.ndarray] | None = None,
        corner_m: float = 0.35,
        v_corner: float = 0.6,
        brake: float = 0.5,
    ) -> None:
        pts = np.asarray(points, float)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9])
        pts = pts[keep]
        if len(pts) < 2:
            pts = np.vstack([pts, pts[-1:] + 1e-6])
        self.vertices = pts
        self.points = self._smooth(pts, free, corner_m) if free is not None else pts
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        self.length = float(self.s[-1])
        self.v_cruise, self.accel, self.brake = float(v_cruise), float(accel), float(brake)
        self._time_law(v_corner)
        self._s_prev = 0.0

    @staticmethod
    def _smooth(pts: np.ndarray, free: Callable[[np.ndarray], np.ndarray], corner_m: float) -> np.ndarray:
        out = [pts[0]]
        for i in range(1, len(pts) - 1):
            a, c, b = pts[i - 1], pts[i], pts[i + 1]
            la, lb = np.linalg.norm(c - a), np.linalg.norm(b - c)
            d = min(corner_m, 0.5 * la, 0.5 * lb)
            p0 = c + (a - c) * d / max(la, 1e-12)
            p2 = c + (b - c) * d / max(lb, 1e-12)
            u = np.linspace(0.0, 1.0, 7)[:, None]
            arc = (1 - u) ** 2 * p0 + 2 * u * (1 - u) * c + u * u * p2
            out.extend(arc if bool(np.all(free(arc))) else [c])
        out.append(pts[-1])
        return np.array(out)

    def _time_law(self, v_corner: float) -> None:
        """The speed profile on a fine arc grid and the time of arc t(s)."""
        L, a = self.length, self.accel
        s = np.linspace(0.0, L, max(int(L / 0.02), 2) + 1)
        v = np.minimum(self.v_cruise, np.sqrt(0.3**2 + 2 * a * s))
        v = np.minimum(v, np.sqrt(2 * self.brake * np.maximum(L - s, 0.0)))
        d = np.diff(self.points, axis=0)
        u = d / np.maximum(np.linalg.norm(d, axis=1), 1e-12)[:, None]
        for i in range(1, len(u)):
            cosang = float(np.clip(u[i - 1] @ u[i], -1.0, 1.0))
            turn = np.arccos(cosang)  # 0 straight, π/2 right angle
            if turn < 0.2:
                continue
            vc = max(0.25, self.v_cruise - (self.v_cruise - v_corner) * min(turn / (np.pi / 2), 1.5))
            sc = self.s[i]
            v = np.minimum(v, np.where(s <= sc, np.sqrt(vc**2 + 2 * a * np.maximum(sc - s, 0.0)), np.inf))
            v = np.minimum(v, np.where(s > sc, np.sqrt(vc**2 + 2 * a * np.maximum(s - sc, 0.0)), np.inf))
        self._sg, self._v = s, v
        vm = np.maximum(0.5 * (v[1:] + v[:-1]), 0.05)
        self._tg = np.concatenate([[0.0], np.cumsum(np.diff(s) / vm)])

    def point(self, s: np.ndarray | float) -> np.ndarray:
        """Points at arc lengths ``s`` (clipped to the route), ``(…, 3)``."""
        s = np.clip(np.asarray(s, float), 0.0, self.length)
        return np.stack([np.interp(s, self.s, self.points[:, i]) for i in range(3)], axis=-1)

    def velocity(self, s: np.ndarray | float) -> np.ndarray:
        """The profile's velocity (along the route's direction) at arc lengths ``s``, ``(…, 3)``."""
        s = np.clip(np.asarray(s, float), 0.0, self.length)
        seg = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.points) - 2)
        d = self.points[seg + 1] - self.points[seg]
        u = d / np.maximum(np.linalg.norm(d, axis=-1), 1e-12)[..., None]
        return u * np.interp(s, self._sg, self._v)[..., None]

    def project(self, p: np.ndarray, window: tuple[float, float] = (-0.5, 2.0)) -> float:
        """The arc length of the route's point closest to ``p`` within ``window`` around the last projection
        (which it then becomes)."""
        lo, hi = self._s_prev + window[0], self._s_prev + window[1]
        a, b = self.points[:-1], self.points[1:]
        ab = b - a
        L2 = np.maximum(np.sum(ab * ab, axis=1), 1e-12)
        u = np.clip(((p - a) * ab).sum(axis=1) / L2, 0.0, 1.0)
        s = np.clip(self.s[:-1] + u * np.sqrt(L2), lo, hi)
        s = np.clip(s, 0.0, self.length)
        d = np.linalg.norm(self.point(s) - p, axis=1)
        self._s_prev = float(s[int(np.argmin(d))])
        return self._s_prev

    def references(self, p: np.ndarray, steps: tuple[float, ...]) -> np.ndarray:
        """The per-step references ``(N, 3, 2)`` (per axis (p, v)) of a vehicle at ``p`` for a horizon of
        ``steps`` (module docstring); the last step's reference is also the thesis's terminal target."""
        s0 = self.project(np.asarray(p, float))
        t0 = float(np.interp(s0, self._sg, self._tg))
        tau = t0 + np.cumsum(steps)
        s = np.interp(tau, self._tg, self._sg)
        self._s_end = float(s[-1])
        return np.stack([self.point(s), self.velocity(s)], axis=2)

    def ahead(self, distances: np.ndarray) -> np.ndarray:
        """Route points ``distances`` (m) beyond the last references' end, ``(…, 3)`` (clipped to the goal)."""
        return self.point(getattr(self, "_s_end", 0.0) + np.asarray(distances, float))

    def progress(self) -> float:
        """The last projection's arc length (m)."""
        return self._s_prev

    def blocked_by(self, blocked: Callable[[np.ndarray], np.ndarray], from_s: float, step: float = 0.1) -> bool:
        """Whether any point of the route beyond ``from_s`` (sampled every ``step`` m) is blocked."""
        s = np.arange(from_s, self.length + step, step)
        return bool(np.any(blocked(self.point(s))))
