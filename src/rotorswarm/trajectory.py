"""Reference trajectories: position, its derivatives up to snap, and yaw, at any time.

Each trajectory is a callable ``traj(t) -> Reference`` for one vehicle (batch of 1) and reports the
times at which a new waypoint was given (``switch_times``), which the RMSE windows of the thesis use.

A :class:`Planner` is a trajectory that re-plans online from the vehicle's estimate at its own rate (the
jerk MPC planner of 3.5, the obstacle NMPC used as a planner of 4.6); the runner calls its ``update``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from rotorswarm.control.base import Reference, StateEstimate
from rotorswarm.errors import ConfigError


@runtime_checkable
class Trajectory(Protocol):
    """A reference at any time, and the times at which a new waypoint was given.

    Any object with these two methods is a trajectory: ``traj(t)`` is the :class:`Reference` at time
    ``t`` (s) for one vehicle (a batch of 1, broadcast to every vehicle by the simulation).
    """

    def __call__(self, t: float) -> Reference: ...

    def switch_times(self) -> list[float]:
        """The times (s) at which a new waypoint was given (the thesis's RMSE windows start there)."""
        ...


@runtime_checkable
class Planner(Trajectory, Protocol):
    """A trajectory re-planned online from the estimate, at ``rate_hz``, towards ``target``.

    ``update`` returns whether the new plan was feasible (a failed solve keeps the last feasible plan);
    ``stats`` reports the planner's counters (solve times, failures) for the run's summary.
    """

    rate_hz: float

    def update(self, t: float, est: StateEstimate) -> bool:
        """Re-plan at time ``t`` from the estimate ``est``; whether the new plan is feasible."""
        ...

    def target(self, t: float) -> Reference:
        """The reference the planner is steering towards at ``t`` (the scenario's own reference)."""
        ...

    def stats(self) -> dict[str, float | int]:
        """The planner's counters (solve times, failures) for the run's summary."""
        ...


def _ref(p, v, a, j, s, yaw=0.0, dyaw=0.0, ddyaw=0.0) -> Reference:
    rows = [np.asarray(q, float).reshape(1, 3) for q in (p, v, a, j, s)]
    return Reference(*rows, np.array([yaw], float), np.array([dyaw], float), np.array([ddyaw], float))


@dataclass(frozen=True)
class Hover:
    """Hold a position and heading.

    Parameters
    ----------
    position : ndarray, shape (3,)
        The position held (m).
    yaw : float
        The heading held (rad).
    """

    position: np.ndarray
    yaw: float = 0.0

    def __call__(self, t: float) -> Reference:
        z = np.zeros(3)
        return _ref(self.position, z, z, z, z, self.yaw)

    def switch_times(self) -> list[float]:
        """``[0.0]``: the one waypoint is given at the start."""
        return [0.0]


@dataclass(frozen=True)
class Circle:
    """Horizontal circle of ``radius`` (m) about ``center`` at constant ``speed`` (m/s).

    ``ramp_s`` brings the angular rate up smoothly from zero (a C⁴ blend), so the reference starts at
    rest on the circle instead of with a step in velocity.

    Parameters
    ----------
    center : ndarray, shape (3,)
        The circle's centre (m); the circle is horizontal at its height.
    radius : float
        Radius (m), > 0.
    speed : float
        Speed along the circle (m/s), > 0, counter-clockwise seen from above.
    yaw : float
        The heading held (rad).
    ramp_s : float
        Time (s) over which the speed rises from zero; 0 starts at full speed.
    """

    center: np.ndarray
    radius: float
    speed: float
    yaw: float = 0.0
    ramp_s: float = 0.0

    def __post_init__(self) -> None:
        if not self.radius > 0:
            raise ConfigError("reference.radius_m", f"must be > 0, got {self.radius}")
        if not self.speed > 0:
            raise ConfigError("reference.speed_m_s", f"must be > 0, got {self.speed}")

    def _phase(self, t: float) -> tuple[float, float, float, float, float]:
        """Angle θ(t) and its first four derivatives."""
        w = self.speed / self.radius
        T = self.ramp_s
        if T <= 0 or t >= T:
            th0 = 0.0 if T <= 0 else w * T * _smooth_integral(1.0)
            return th0 + w * (t - max(T, 0.0)), w, 0.0, 0.0, 0.0
        u = t / T
        s0, s1, s2, s3 = _smoothstep_derivs(u)
        return w * T * _smooth_integral(u), w * s0, w * s1 / T, w * s2 / T**2, w * s3 / T**3

    def __call__(self, t: float) -> Reference:
        th, d1, d2, d3, d4 = self._phase(t)
        r = self.radius
        c, s = math.cos(th), math.sin(th)
        # Derivatives of (r cos θ, r sin θ) by Faà di Bruno, written out to fourth order.
        u = np.array([c, s, 0.0])
        up = np.array([-s, c, 0.0])
        p = self.center + r * u
        v = r * d1 * up
        a = r * (d2 * up - d1**2 * u)
        j = r * ((d3 - d1**3) * up - 3 * d1 * d2 * u)
        sn = r * ((d4 - 6 * d1**2 * d2) * up + (d1**4 - 4 * d1 * d3 - 3 * d2**2) * u)
        return _ref(p, v, a, j, sn, self.yaw)

    def switch_times(self) -> list[float]:
        """``[0.0]``: the circle is one segment."""
        return [0.0]


def _smoothstep_derivs(u: float) -> tuple[float, float, float, float]:
    """s(u) = 35u⁴ − 84u⁵ + 70u⁶ − 20u⁷ (flat to third order at both ends) and s', s'', s'''."""
    s0 = 35 * u**4 - 84 * u**5 + 70 * u**6 - 20 * u**7
    s1 = 140 * u**3 - 420 * u**4 + 420 * u**5 - 140 * u**6
    s2 = 420 * u**2 - 1680 * u**3 + 2100 * u**4 - 840 * u**5
    s3 = 840 * u - 5040 * u**2 + 8400 * u**3 - 4200 * u**4
    return s0, s1, s2, s3


def _smooth_integral(u: float) -> float:
    """∫₀ᵘ s(τ) dτ for the smoothstep above."""
    return 7 * u**5 - 14 * u**6 + 10 * u**7 - 2.5 * u**8


@dataclass(frozen=True)
class Waypoints:
    """Fly through waypoints held for ``hold_s`` each.

    With ``transition_s > 0`` each move is a smooth rest-to-rest segment (the smoothstep above, whose
    velocity, acceleration and jerk vanish at both ends); with ``transition_s = 0`` the reference steps.

    Parameters
    ----------
    points : ndarray, shape (K, 3)
        The waypoints (m), flown in order; the first is held until ``start_s``.
    hold_s : float
        How long each waypoint is the target (s), > 0.
    transition_s : float
        Duration (s) of the smooth move to each next waypoint, in ``[0, hold_s]``.
    yaw : float
        The heading held (rad).
    start_s : float
        When the first waypoint's hold begins (s).
    """

    points: np.ndarray
    hold_s: float
    transition_s: float = 0.0
    yaw: float = 0.0
    start_s: float = 0.0
    _points: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        pts = np.atleast_2d(np.asarray(self.points, float))
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 1:
            raise ConfigError("reference.points", "must be a list of [x, y, z] waypoints")
        if not np.isfinite(pts).all():
            raise ConfigError("reference.points", "waypoints must be finite")
        if not self.hold_s > 0:
            raise ConfigError("reference.hold_s", f"must be > 0, got {self.hold_s}")
        if not 0 <= self.transition_s <= self.hold_s:
            raise ConfigError("reference.transition_s", "must lie in [0, hold_s]")
        object.__setattr__(self, "_points", pts)

    def __call__(self, t: float) -> Reference:
        pts = self._points
        k = int(np.floor((t - self.start_s) / self.hold_s)) if t >= self.start_s else -1
        if k < 0:
            z = np.zeros(3)
            return _ref(pts[0], z, z, z, z, self.yaw)
        k = min(k, len(pts) - 1)
        target = pts[k]
        prev = pts[k - 1] if k > 0 else pts[0]
        tau = t - self.start_s - k * self.hold_s
        T = self.transition_s
        z = np.zeros(3)
        if T <= 0 or tau >= T or k == 0:
            return _ref(target, z, z, z, z, self.yaw)
        u = tau / T
        d = target - prev
        s0, s1, s2, s3 = _smoothstep_derivs(u)
        s4 = 840 - 10080 * u + 25200 * u**2 - 16800 * u**3
        return _ref(prev + d * s0, d * s1 / T, d * s2 / T**2, d * s3 / T**3, d * s4 / T**4, self.yaw)

    def switch_times(self) -> list[float]:
        """The times (s) at which each waypoint becomes the target."""
        return [self.start_s + k * self.hold_s for k in range(len(self._points))]


class Lemniscate:
    """The tilted eight of Exp. 3, (3.62)–(3.63), flown at constant speed ``speed``.

    ``P(σ) = Rx(π/6) Rz(π/12) (sinσ cosσ, cosσ, 0)/(sin²σ + 1) + (0, 0, 1.2)`` with
    ``σ̇ = V √(sin²σ + 1)`` (erratum 8: the printed ``sin² t`` is ``sin² σ``); since
    ``‖dP/dσ‖ = 1/√(sin²σ + 1)``, the speed is exactly V. σ(t) is integrated once (DOP853,
    tolerance 1e-12); velocity, acceleration, jerk and snap follow by the chain rule from σ's time
    derivatives (analytic) and dP/dσ … d⁴P/dσ⁴ (central differences in σ), so a tracking controller gets
    the flat outputs' feedforward (a planner tracks this as a path and uses the positions).

    Parameters
    ----------
    speed : float
        Speed V along the curve (m/s), > 0.
    duration : float
        How long (s) the curve is flown; σ(t) is integrated for 5 s more.
    start_s : float
        When the vehicle starts along the curve (s); before it, the reference rests at the start.
    center : ndarray, shape (3,), optional
        The curve's centre (m); default ``(0, 0, 1.2)`` as in (3.63).
    scale : float
        The curve's size relative to (3.62) (1: the thesis's eight, 0.7 m by 2 m); at a speed V its
        largest acceleration is V² times its largest curvature, which falls as 1/scale.
    ramp_s : float
        The speed rises from 0 to V over this long after ``start_s`` (the smoothstep of :class:`Circle`);
        0 (the default, as (3.62)–(3.63)): it starts at V, a step.
    """

    def __init__(
        self,
        speed: float = 1.25,
        duration: float = 30.0,
        start_s: float = 0.0,
        center: np.ndarray | None = None,
        scale: float = 1.0,
        ramp_s: float = 0.0,
    ) -> None:
        from scipy.integrate import solve_ivp

        if not speed > 0:
            raise ConfigError("reference.speed_m_s", f"must be > 0, got {speed}")
        if not (np.isfinite(scale) and scale > 0):
            raise ConfigError("reference.scale", f"must be a finite number > 0, got {scale}")
        self.scale = float(scale)
        if not (np.isfinite(ramp_s) and ramp_s >= 0):
            raise ConfigError("reference.ramp_s", f"must be a finite number >= 0, got {ramp_s}")
        self.ramp_s = float(ramp_s)
        self.speed = float(speed)
        rate = self.speed / self.scale  # along the unit curve: σ̇ = r(t) √(sin²σ + 1), r = (V / scale) · ramp
        self._rate = rate
        self.start_s = float(start_s)
        self.center = np.array([0.0, 0.0, 1.2]) if center is None else np.asarray(center, float)
        from rotorswarm.geometry import rot_x, rot_z

        self.rotation = rot_x(np.pi / 6) @ rot_z(np.pi / 12)
        sol = solve_ivp(
            lambda t, s: rate * self._ramp(t)[0] * np.sqrt(np.sin(s) ** 2 + 1.0),
            (0.0, duration + 5.0),
            [0.0],
            method="DOP853",
            rtol=1e-12,
            atol=1e-12,
            dense_output=True,
        )
        self._sigma = sol.sol
        self._t_end = duration + 5.0

    def _ramp(self, tau: float) -> tuple[float, float, float, float]:
        """The speed's fraction of V at ``tau`` s after the start, and its first three time derivatives."""
        T = self.ramp_s
        if T <= 0 or tau >= T:
            return 1.0, 0.0, 0.0, 0.0
        u = max(tau, 0.0) / T
        s0, s1, s2, s3 = _smoothstep_derivs(u)
        return s0, s1 / T, s2 / T**2, s3 / T**3

    def curve(self, sigma: np.ndarray | float) -> np.ndarray:
        """The point P(σ) ``(..., 3)`` of (3.62) at curve parameter ``sigma``."""
        s = np.asarray(sigma, float)
        d = np.sin(s) ** 2 + 1.0
        local = self.scale * np.stack([np.sin(s) * np.cos(s) / d, np.cos(s) / d, np.zeros_like(s)], axis=-1)
        return local @ self.rotation.T + self.center

    def __call__(self, t: float) -> Reference:
        tau = min(max(t - self.start_s, 0.0), self._t_end)
        s = float(self._sigma(tau)[0])
        # σ's time derivatives: σ̇ = r g(σ) with g = √(sin²σ + 1) (so g g' = sinσ cosσ), r = (V/scale)·ramp.
        if t >= self.start_s:
            r0, r1, r2, r3 = (self._rate * f for f in self._ramp(tau))
        else:
            r0 = r1 = r2 = r3 = 0.0
        g = np.sqrt(np.sin(s) ** 2 + 1.0)
        sc, c2, s2 = np.sin(s) * np.cos(s), np.cos(2 * s), np.sin(2 * s)
        d1s = r0 * g
        d2s = r1 * g + r0**2 * sc
        d3s = r2 * g + 3 * r0 * r1 * sc + r0**3 * g * c2
        d4s = r3 * g + (4 * r0 * r2 + 3 * r1**2) * sc + 6 * r0**2 * r1 * g * c2 + r0**4 * (sc * c2 - 2 * g**2 * s2)
        # The curve's σ-derivatives by central differences: a fine step for the first two, a coarser one
        # (5 points) for the third and fourth, whose round-off grows as 1/h³ and 1/h⁴.
        h = 1e-4
        p0, pp, pm = self.curve(s), self.curve(s + h), self.curve(s - h)
        P1 = (pp - pm) / (2 * h)
        P2 = (pp - 2 * p0 + pm) / h**2
        H = 3e-3
        Q = [self.curve(s + k * H) for k in (-2, -1, 1, 2)]
        P3 = (Q[3] - 2 * Q[2] + 2 * Q[1] - Q[0]) / (2 * H**3)
        P4 = (Q[3] - 4 * Q[2] + 6 * p0 - 4 * Q[1] + Q[0]) / H**4
        vel = P1 * d1s
        acc = P2 * d1s**2 + P1 * d2s
        jerk = P3 * d1s**3 + 3 * P2 * d1s * d2s + P1 * d3s
        snap = P4 * d1s**4 + 6 * P3 * d1s**2 * d2s + 3 * P2 * d2s**2 + 4 * P2 * d1s * d3s + P1 * d4s
        return _ref(p0, vel, acc, jerk, snap, 0.0)

    def switch_times(self) -> list[float]:
        """``[start_s]``: the eight is one segment."""
        return [self.start_s]
