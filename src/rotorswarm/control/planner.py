"""Online MPC trajectory planner with jerk input (thesis 3.5, (3.59)–(3.61)).

Per axis the state is (position, velocity, acceleration) and the input the jerk u (3.59):

    ξ[k+1] = A_b ξ[k] + B_b u[k],   A_b = [[1, Δt, Δt²/2], [0, 1, Δt], [0, 0, 1]],   B_b = [Δt³/6, Δt²/2, Δt]ᵀ

The cost (3.60) is Σ uᵀPu + Σ (ξ−ξ_ref)ᵀL_s(ξ−ξ_ref) + terminal (ξ[N]−ξ_ref)ᵀL_t(ξ[N]−ξ_ref), subject to
box constraints on jerk and on every predicted state (3.61). A is block-diagonal, the boxes and the
weights are per axis, so the 3D problem separates into three 1D problems (the thesis found both
equivalent); each is condensed (states eliminated) into a QP in the N jerks and solved by DAQP.

Adaptive weights: for a waypoint (a step target) the terminal cost is dominant and the stage state
costs are zero; for a path the terminal cost is zero and the stage costs track the path's samples.

Outputs: the plan is piecewise-constant jerk, so the reference at any time t is its exact state; the
jerk is u[k] and the snap (needed for R̈_ref, erratum 5) is taken from the predicted input sequence,
(u[k+1] − u[k])/Δt. The planner is seeded from its own previous plan (so it is a reference generator,
not a second feedback loop) and re-seeded from the estimate at start and whenever the vehicle is more
than ``reseed_m`` away from the plan. A failed or infeasible solve keeps the last feasible plan (which
is just evaluated further in time) and is counted; so is a target outside the position box, which is
refused.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from rotorswarm.control.base import Reference, StateEstimate
from rotorswarm.errors import ConfigError
from rotorswarm.mpc.condensed import condense
from rotorswarm.mpc.result import SolveResult, solve_qp, solve_stats


def _vec3(name: str, v, positive: bool = False) -> np.ndarray:
    a = np.broadcast_to(np.asarray(v, float), (3,)).copy()
    if not np.isfinite(a).all():
        raise ConfigError(name, f"must be finite, got {a.tolist()}")
    if positive and (a <= 0).any():
        raise ConfigError(name, f"must be > 0, got {a.tolist()}")
    return a


@dataclass(frozen=True)
class PlannerLimits:
    """Box constraints (3.61): jerk, acceleration and speed magnitudes per axis, and the position box."""

    jerk: np.ndarray = field(default_factory=lambda: np.array([120.0, 120.0, 60.0]))
    acceleration: np.ndarray = field(default_factory=lambda: np.array([14.0, 14.0, 6.0]))
    velocity: np.ndarray = field(default_factory=lambda: np.array([3.0, 3.0, 1.5]))
    position_min: np.ndarray = field(default_factory=lambda: np.array([-4.0, -4.0, 0.2]))
    position_max: np.ndarray = field(default_factory=lambda: np.array([4.0, 4.0, 3.5]))

    def __post_init__(self) -> None:
        for name in ("jerk", "acceleration", "velocity"):
            object.__setattr__(self, name, _vec3(f"planner.limits.{name}", getattr(self, name), positive=True))
        lo = _vec3("planner.limits.position_min", self.position_min)
        hi = _vec3("planner.limits.position_max", self.position_max)
        if (lo >= hi).any():
            raise ConfigError(
                "planner.limits.position_min", f"must be below position_max: {lo.tolist()} vs {hi.tolist()}"
            )
        object.__setattr__(self, "position_min", lo)
        object.__setattr__(self, "position_max", hi)


@dataclass(frozen=True)
class PlannerWeights:
    """Weights of (3.60): input P; stage L_s and terminal L_t on (position, velocity, acceleration)."""

    jerk: float = 1e-4
    waypoint_terminal: tuple[float, float, float] = (400.0, 40.0, 4.0)
    path_stage: tuple[float, float, float] = (200.0, 2.0, 0.02)

    def __post_init__(self) -> None:
        if not self.jerk > 0:
            raise ConfigError("planner.weights.jerk", f"must be > 0, got {self.jerk}")
        for name in ("waypoint_terminal", "path_stage"):
            w = np.asarray(getattr(self, name), float)
            if w.shape != (3,) or (w < 0).any() or not np.isfinite(w).all():
                raise ConfigError(f"planner.weights.{name}", "must be three weights >= 0")


def axis_model(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``A_b`` and ``B_b`` of (3.59e), (3.59g)."""
    A = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    B = np.array([dt**3 / 6.0, 0.5 * dt * dt, dt])
    return A, B


def condensed_prediction(dt: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``Ψ (3n×3)`` and ``Φ (3n×n)`` with the stacked states ξ[1..n] = Ψ ξ[0] + Φ u (3.59)."""
    return condense(*axis_model(dt), n)


Target = Callable[[float], Reference]


class TrajectoryPlanner:
    """The planner of 3.5 in front of a controller: ``update(t, est)`` at ``rate_hz``, ``plan(t)`` anytime.

    ``target`` is a waypoint sequence (a step reference; ``mode="waypoint"``) or a path given as a
    function of time (``mode="path"``); ``mode="auto"`` picks waypoint for targets with zero velocity.
    """

    def __init__(
        self,
        target: Target,
        dt: float = 0.05,
        horizon: int = 20,
        rate_hz: float = 20.0,
        limits: PlannerLimits | None = None,
        weights: PlannerWeights | None = None,
        mode: str = "auto",
        reseed_m: float = 0.75,
    ) -> None:
        if not dt > 0:
            raise ConfigError("planner.dt_s", f"must be > 0, got {dt}")
        if not (isinstance(horizon, int) and horizon >= 2):
            raise ConfigError("planner.horizon", f"must be an integer >= 2, got {horizon!r}")
        if not rate_hz > 0:
            raise ConfigError("planner.rate_hz", f"must be > 0, got {rate_hz}")
        if mode not in ("auto", "waypoint", "path"):
            raise ConfigError("planner.mode", f"must be auto, waypoint or path; got {mode!r}")
        self.target_fn = target
        self.dt, self.N, self.rate_hz = float(dt), horizon, float(rate_hz)
        self.limits = limits or PlannerLimits()
        self.weights = weights or PlannerWeights()
        self.mode = mode
        self.reseed_m = reseed_m
        self.Psi, self.Phi = condensed_prediction(self.dt, self.N)
        self._H = {m: self._hessian(m) for m in ("waypoint", "path")}
        # The plan: start time, the 3×3 start state (axis × [p, v, a]) and the N×3 jerks.
        self._t0: float | None = None
        self._xi0 = np.zeros((3, 3))
        self._u = np.zeros((self.N, 3))
        self._yaw = 0.0
        self.solves = 0
        self.failures = 0
        self.rejected_targets = 0
        self.reseeds = 0
        self.solve_times: list[float] = []
        self.max_planned_acc_xy = 0.0
        self.max_planned_speed = 0.0

    # -- QP ----------------------------------------------------------------------------------
    def _state_weights(self, mode: str) -> np.ndarray:
        w = np.zeros((self.N, 3))
        if mode == "waypoint":
            w[-1] = self.weights.waypoint_terminal
        else:
            w[:] = self.weights.path_stage
        return w.ravel()

    def _hessian(self, mode: str) -> np.ndarray:
        W = self._state_weights(mode)
        H = 2.0 * (self.weights.jerk * np.eye(self.N) + self.Phi.T @ (W[:, None] * self.Phi))
        return np.ascontiguousarray(0.5 * (H + H.T))

    def _solve_axis(
        self, axis: int, xi0: np.ndarray, ref: np.ndarray, mode: str, lo: np.ndarray, hi: np.ndarray
    ) -> SolveResult:
        """The condensed QP of one axis: the N jerks from ``xi0`` = (p, v, a) along the stacked ``ref``."""
        W = self._state_weights(mode)
        free = self.Psi @ xi0
        f = 2.0 * self.Phi.T @ (W * (free - ref))
        L = self.limits
        jmax = L.jerk[axis]
        s_hi = np.tile([hi[axis], L.velocity[axis], L.acceleration[axis]], self.N) - free
        s_lo = np.tile([lo[axis], -L.velocity[axis], -L.acceleration[axis]], self.N) - free
        bupper = np.concatenate([np.full(self.N, jmax), s_hi])
        blower = np.concatenate([np.full(self.N, -jmax), s_lo])
        return solve_qp(self._H[mode], f, self.Phi, bupper, blower, (self.N,))

    # -- the plan ----------------------------------------------------------------------------
    def _plan_state(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """State (3 axes × [p, v, a]), jerk (3,) and snap (3,) of the current plan at time ``t``."""
        assert self._t0 is not None
        tau = max(t - self._t0, 0.0)
        k = min(int(tau / self.dt), self.N)
        xi = self._xi0.copy()
        A, B = axis_model(self.dt)
        for j in range(k):
            xi = xi @ A.T + np.outer(self._u[j], B)
        if k >= self.N:
            # Past the horizon: coast to a stop at the last predicted position.
            xi[:, 1:] = 0.0
            return xi, np.zeros(3), np.zeros(3)
        d = tau - k * self.dt
        u = self._u[k]
        p, v, a = xi[:, 0], xi[:, 1], xi[:, 2]
        out = np.stack([p + v * d + a * d * d / 2 + u * d**3 / 6, v + a * d + u * d * d / 2, a + u * d], axis=1)
        snap = (self._u[k + 1] - u) / self.dt if k + 1 < self.N else -u / self.dt
        return out, u.copy(), snap

    def _mode_for(self, ref: Reference) -> str:
        if self.mode != "auto":
            return self.mode
        return "waypoint" if not np.any(ref.velocity) else "path"

    def update(self, t: float, est: StateEstimate) -> bool:
        """Solve the OCP at time ``t`` from the plan (or the estimate); returns False on a fallback."""
        pos = est.position[0]
        if self._t0 is None:
            xi0 = np.stack([pos, est.velocity[0], np.zeros(3)], axis=1)
            self.reseeds += 1
        else:
            xi0, _, _ = self._plan_state(t)
            if np.linalg.norm(xi0[:, 0] - pos) > self.reseed_m:
                xi0 = np.stack([pos, est.velocity[0], np.zeros(3)], axis=1)
                self.reseeds += 1
        tgt_now = self.target_fn(t)
        mode = self._mode_for(tgt_now)
        lo, hi = self.limits.position_min, self.limits.position_max
        refs = [self.target_fn(t + (k + 1) * self.dt) for k in range(self.N)] if mode == "path" else [tgt_now]
        tp = np.array([r.position[0] for r in refs])
        if (tp < lo - 1e-9).any() or (tp > hi + 1e-9).any():
            self.rejected_targets += 1
            return self._fallback(t, est)
        u = np.zeros((self.N, 3))
        t_start = time.perf_counter()
        for axis in range(3):
            if mode == "waypoint":
                ref = np.tile([tp[0, axis], 0.0, 0.0], self.N)
            else:
                ref = np.stack(
                    [tp[:, axis], [r.velocity[0, axis] for r in refs], [r.acceleration[0, axis] for r in refs]], axis=1
                ).ravel()
            res = self._solve_axis(axis, xi0[axis], ref, mode, lo, hi)
            if not res.ok:
                self.solve_times.append(time.perf_counter() - t_start)
                self.failures += 1
                return self._fallback(t, est)
            u[:, axis] = res.plan
        self.solve_times.append(time.perf_counter() - t_start)
        self.solves += 1
        self._t0, self._xi0, self._u = t, xi0, u
        self._yaw = float(tgt_now.yaw[0])
        # Predicted states, (N, axis, [p, v, a]), for the statistics the thesis reports.
        pred = np.stack([(self.Psi @ xi0[a] + self.Phi @ u[:, a]).reshape(self.N, 3) for a in range(3)], axis=1)
        self.max_planned_acc_xy = max(self.max_planned_acc_xy, float(np.max(np.hypot(pred[:, 0, 2], pred[:, 1, 2]))))
        self.max_planned_speed = max(self.max_planned_speed, float(np.max(np.linalg.norm(pred[:, :, 1], axis=1))))
        return True

    def _fallback(self, t: float, est: StateEstimate) -> bool:
        if self._t0 is None:  # nothing feasible yet: hold where the vehicle is
            self._t0 = t
            self._xi0 = np.stack([est.position[0], np.zeros(3), np.zeros(3)], axis=1)
            self._u = np.zeros((self.N, 3))
        return False

    def __call__(self, t: float) -> Reference:
        if self._t0 is None:
            tgt = self.target_fn(t)
            return tgt
        xi, jerk, snap = self._plan_state(t)
        z = np.zeros((1, 1))
        return Reference(
            xi[:, 0][None],
            xi[:, 1][None],
            xi[:, 2][None],
            jerk[None],
            snap[None],
            np.array([self._yaw]),
            z[0],
            z[0].copy(),
        )

    def target(self, t: float) -> Reference:
        return self.target_fn(t)

    def switch_times(self) -> list[float]:
        return list(getattr(self.target_fn, "switch_times", lambda: [0.0])())

    def stats(self) -> dict[str, float | int]:
        return {
            **solve_stats(self.solves, self.failures, self.solve_times, "us"),
            "rejected_targets": self.rejected_targets,
            "reseeds": self.reseeds,
            "max_planned_acc_xy": self.max_planned_acc_xy,
            "max_planned_speed": self.max_planned_speed,
        }

    def set_position_box(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """Change the position box in flight (not validated: contradictory boxes make solves fail,
        and the planner then keeps its last feasible plan)."""
        self.limits = _unchecked_limits(self.limits, np.asarray(lo, float), np.asarray(hi, float))


def _unchecked_limits(base: PlannerLimits, lo: np.ndarray, hi: np.ndarray) -> PlannerLimits:
    new = object.__new__(PlannerLimits)
    for name in ("jerk", "acceleration", "velocity"):
        object.__setattr__(new, name, getattr(base, name))
    object.__setattr__(new, "position_min", lo)
    object.__setattr__(new, "position_max", hi)
    return new
