"""MPC position control (thesis 4.2–4.5): nominal, tube and robust (observer) MPC.

Per axis the state is (position, velocity) and the input the thrust acceleration ū (4.3), with gravity
entering the model as −g e3 (erratum 10):

    ξ[k+1] = A ξ[k] + B (ū[k] − g e3),   A = [[1, Δt], [0, 1]],   B = [Δt²/2, Δt]ᵀ          (4.2b), (4.3)

The OCP (4.4) is min Σ‖ū[k] − g e3‖²_P + ‖ξ[N] − ξ_ref‖²_L subject to the input box (4.2c) and the
state box (4.2d). (We penalise the acceleration beyond hover, ū − g e3, rather than ū itself, which
would pull the hover thrust towards zero.) Like the planner, the problem separates by axis and each
axis is a condensed QP in N accelerations, solved by DAQP. The position law is ``F' = m ū[0]`` (4.5),
``T = ‖F'‖``, ``R_ref`` by Gram–Schmidt (4.6)–(4.7); the attitude law is that of chapter 3 with
``ω_ref = (0, 0, ψ_ref − ψ)`` (4.8).

* **Tube MPC** (4.9)–(4.17), erratum 11: K from the discrete LQR (Riccati), so ``A + BK`` is Schur; the
  nominal system runs on its own predictions and the actual input is ``u = ū[0] + K(ξ − ξ̄)`` (4.16);
  the state and input boxes are tightened by the support function of an outer approximation of the
  minimal robust positively invariant set Z of ``e⁺ = (A + BK)e + w``:
  ``h_Z(c) ≤ (1 − α)⁻¹ Σ_{i<s} h_W((A + BK)ⁱᵀ c)`` (Raković et al. 2005), with ``(A + BK)ˢ W ⊆ α W``.
  W is the disturbance box (±3, ±3, ±4) N divided by the nominal mass, entering through B; for the
  inclusion test we use its bounding box in the state space (conservative, and full-dimensional).
* **Robust MPC** (4.18)–(4.25): the nominal MPC with the wrench observer, ``F' = m ū[0] − b̂_F`` and
  ``τ = … − b̂_τ``.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass, field

import daqp
import numpy as np
from scipy.linalg import solve_discrete_are

from rotorswarm.control.base import Command, Controller, Reference, StateEstimate, positive_gain
from rotorswarm.control.observer import WrenchObserver
from rotorswarm.control.pid import wrap_angle
from rotorswarm.control.registry import register_controller
from rotorswarm.control.robor import attitude_torque
from rotorswarm.errors import ConfigError
from rotorswarm.geometry import gram_schmidt_reference, yaw_of

DAQP_OK = (1, 2)


def acceleration_to_command(
    model,
    accel: np.ndarray,
    est: StateEstimate,
    yaw_ref: np.ndarray,
    k_rot: float,
    k_w: np.ndarray,
    b_force: np.ndarray,
    b_torque: np.ndarray,
) -> tuple[Command, np.ndarray]:
    """The MPC's net acceleration to thrust and torque, shared by chapters 4 and 5.

    ``F' = m (ū[0]) − b̂_F`` with ū[0] = a + g e3 (4.5)/(4.24)/(5.19), ``T = ‖F'‖``, R_ref by Gram–Schmidt
    (4.6)–(4.7), and the SO(3) attitude law with ``ω_ref = (0, 0, ψ_ref − ψ)`` (4.8)/(4.25)/(5.21).
    Returns the command and R_ref.
    """
    m, g = model.mass, model.gravity
    F = m * (accel + np.array([0.0, 0.0, g])) - b_force
    F[:, 2] = np.maximum(F[:, 2], 0.05 * m * g)
    T = np.linalg.norm(F, axis=1)
    R_ref = gram_schmidt_reference(F / T[:, None], est.attitude)
    n = len(T)
    w_ref = np.zeros((n, 3))
    w_ref[:, 2] = wrap_angle(yaw_ref - yaw_of(est.attitude))
    torque, _ = attitude_torque(
        model.inertia, est.attitude, est.angular_velocity, R_ref, w_ref, np.zeros((n, 3)), k_rot, k_w, b_torque
    )
    return Command(T, torque), R_ref


def double_integrator(dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``A`` and ``B`` of (4.3) for one axis."""
    return np.array([[1.0, dt], [0.0, 1.0]]), np.array([0.5 * dt * dt, dt])


def condense(A: np.ndarray, B: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``Ψ (dn×d)`` and ``Φ (dn×n)`` with the stacked states ξ[1..n] = Ψ ξ[0] + Φ u of ξ⁺ = Aξ + Bu
    (single input): the states eliminated, as in every condensed MPC here."""
    d = A.shape[0]
    Psi = np.zeros((d * n, d))
    Phi = np.zeros((d * n, n))
    Ak = np.eye(d)
    for k in range(n):
        Ak = A @ Ak
        Psi[d * k : d * k + d] = Ak
        AjB = B.copy()
        for j in range(k, -1, -1):
            Phi[d * k : d * k + d, j] = AjB
            AjB = A @ AjB
    return Psi, Phi


def condensed(dt: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``Ψ (2n×2)``, ``Φ (2n×n)``: stacked ξ[1..n] = Ψ ξ[0] + Φ a for the net accelerations a (4.3)."""
    return condense(*double_integrator(dt), n)


def lqr_gain(dt: float, q: tuple[float, float], r: float) -> np.ndarray:
    """Discrete LQR gain ``K`` (1×2) with the sign of (4.9): ``u = K ξ`` and ``A + BK`` Schur."""
    A, B = double_integrator(dt)
    Bc = B[:, None]
    P = solve_discrete_are(A, Bc, np.diag(q), np.array([[r]]))
    K = -np.linalg.solve(r + Bc.T @ P @ Bc, Bc.T @ P @ A)
    return K[0]


@dataclass(frozen=True)
class TubeSet:
    """The tightening of one axis: ``h_Z(±e_p)``, ``h_Z(±e_v)`` and ``h_{KZ}(±1)``, and how it was found."""

    position: float
    velocity: float
    input: float
    alpha: float
    s: int


@functools.lru_cache(maxsize=64)
def tube_tightening(
    dt: float, K: tuple[float, float], w_max: float, alpha_target: float = 0.05, s_max: int = 2000
) -> TubeSet:
    """Support-function bounds of an outer approximation of the mRPI set of ``e⁺ = (A + BK)e + B d``,
    |d| ≤ ``w_max`` (erratum 11). Computed once per (Δt, K, W) and cached."""
    A, B = double_integrator(dt)
    AK = A + np.outer(B, np.array(K))
    if np.max(np.abs(np.linalg.eigvals(AK))) >= 1.0:
        raise ConfigError("tube.K", "A + BK is not Schur stable")
    wbox = np.abs(B) * w_max  # bounding box of W = {B d}

    def h_box(c: np.ndarray) -> float:
        return float(np.abs(c) @ wbox)

    # Smallest s with (A+BK)^s W̄ ⊆ α W̄ for α ≤ alpha_target (box inclusion: compare supports on ±e_j).
    M = np.eye(2)
    s = 0
    alpha = 1.0
    while s < s_max:
        M = AK @ M
        s += 1
        alpha = max(h_box(M.T @ np.eye(2)[j]) / wbox[j] for j in range(2))
        if alpha <= alpha_target:
            break
    if alpha >= 1.0:
        raise ConfigError("tube", f"no s ≤ {s_max} with (A+BK)^s W ⊆ αW, α < 1")
    powers = [np.eye(2)]
    for _ in range(s - 1):
        powers.append(AK @ powers[-1])

    def h_Z(c: np.ndarray) -> float:
        return sum(h_box(P.T @ c) for P in powers) / (1.0 - alpha)

    Kv = np.array(K)
    return TubeSet(
        position=h_Z(np.array([1.0, 0.0])), velocity=h_Z(np.array([0.0, 1.0])), input=h_Z(Kv), alpha=alpha, s=s
    )


@dataclass(frozen=True)
class MPCLimits:
    """(4.2c)–(4.2d): thrust-acceleration box and position/velocity box, per axis (world frame)."""

    accel_min: tuple[float, float, float] = (-10.0, -10.0, 2.0)
    accel_max: tuple[float, float, float] = (10.0, 10.0, 18.0)
    velocity: tuple[float, float, float] = (3.0, 3.0, 2.0)
    position_min: tuple[float, float, float] = (-4.0, -4.0, 0.2)
    position_max: tuple[float, float, float] = (4.0, 4.0, 3.5)

    def __post_init__(self) -> None:
        lo, hi = np.array(self.accel_min, float), np.array(self.accel_max, float)
        if (lo >= hi).any():
            raise ConfigError("mpc.limits.accel_min", f"must be below accel_max: {lo.tolist()} vs {hi.tolist()}")
        if (np.array(self.velocity) <= 0).any():
            raise ConfigError("mpc.limits.velocity", "must be > 0")
        if (np.array(self.position_min) >= np.array(self.position_max)).any():
            raise ConfigError("mpc.limits.position_min", "must be below position_max")


class BlockMPC:
    """The three per-axis QPs of (4.4) stacked into one block-diagonal QP (one DAQP call).

    Variables are the N net accelerations of x, then y, then z. Everything that does not depend on the
    state (Hessian, constraint matrix, the boxes) is built once; a solve forms the linear term and
    shifts the state bounds by the free response.
    """

    def __init__(
        self,
        axis: AxisMPC | tuple[AxisMPC, AxisMPC, AxisMPC],
        a_lo: np.ndarray,
        a_hi: np.ndarray,
        p_lo: np.ndarray,
        p_hi: np.ndarray,
        v_max: np.ndarray,
    ) -> None:
        from scipy.linalg import block_diag

        axes = (axis, axis, axis) if isinstance(axis, AxisMPC) else tuple(axis)  # one per axis if weights differ
        self.axis = axes[0]
        n = self.axis.n
        self.n = n
        self.H = np.ascontiguousarray(block_diag(*(a.H for a in axes)))
        self.A = np.ascontiguousarray(block_diag(*(a.A for a in axes)))
        # Per axis the map from (free response − reference) to the linear term, (3, 2n, n).
        self._PhiTW_T = np.stack([np.ascontiguousarray((2.0 * a.Phi.T * a.W[None, :]).T) for a in axes])
        self._PsiT = np.ascontiguousarray(self.axis.Psi.T)
        self._hi = np.tile(np.stack([p_hi, v_max], axis=1), (1, n))  # (3, 2n)
        self._lo = np.tile(np.stack([p_lo, -v_max], axis=1), (1, n))
        self._u_hi = np.repeat(a_hi, n)
        self._u_lo = np.repeat(a_lo, n)
        self.feasible_box = bool((a_lo <= a_hi).all() and (p_lo <= p_hi).all() and (v_max > 0).all())

    def solve_batch(self, xi0: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Solve the QPs of many vehicles: ``xi0`` and ``target`` are ``(V, 3, 2)``.

        For a convex QP the unconstrained minimiser −H⁻¹f *is* the optimum whenever it satisfies the
        constraints; that is checked for all vehicles at once, and only the others go to DAQP.
        Returns ``(plans (V, N, 3), ok (V,))``.
        """
        if not hasattr(self, "_Hinv"):
            self._Hinv = np.linalg.inv(self.H)
        V, n = len(xi0), self.n
        free = np.einsum("vam,mk->vak", xi0, self._PsiT)  # (V, 3, 2n)
        ref = np.tile(target, (1, 1, n))
        f = np.einsum("vam,amn->van", free - ref, self._PhiTW_T).reshape(V, 3 * n)
        x = -f @ self._Hinv.T  # (V, 3n)
        Ax = x @ self.A.T  # (V, 6n) state rows
        s_hi = (self._hi[None] - free).reshape(V, -1)
        s_lo = (self._lo[None] - free).reshape(V, -1)
        tol = 1e-9
        ok = ((x <= self._u_hi + tol) & (x >= self._u_lo - tol)).all(axis=1) & (
            (Ax <= s_hi + tol) & (Ax >= s_lo - tol)
        ).all(axis=1)
        plans = x.reshape(V, 3, n).transpose(0, 2, 1).copy()
        good = ok.copy()
        for v in np.flatnonzero(~ok):
            p = self.solve(xi0[v], target[v])
            if p is None:
                good[v] = False
            else:
                plans[v] = p
                good[v] = True
        return plans, good

    def solve(self, xi0: np.ndarray, target: np.ndarray) -> np.ndarray | None:
        """Net accelerations ``(N, 3)`` for the start states and targets ``(3, 2)``, or None if infeasible."""
        if not self.feasible_box:
            return None
        free = xi0 @ self._PsiT  # (3, 2n)
        f = np.einsum("am,amn->an", free - np.tile(target, (1, self.n)), self._PhiTW_T)  # (3, n)
        bu = np.concatenate([self._u_hi, (self._hi - free).ravel()])
        bl = np.concatenate([self._u_lo, (self._lo - free).ravel()])
        x, _, flag, _ = daqp.solve(self.H, f.ravel(), self.A, bu, bl)
        if flag not in DAQP_OK:
            return None
        x = np.asarray(x).reshape(3, self.n).T
        return x if np.isfinite(x).all() else None


class AxisMPC:
    """The condensed per-axis QP of (4.4) for ``n`` steps, with constant Hessian; DAQP solves it."""

    def __init__(self, dt: float, n: int, input_weight: float, terminal: tuple[float, float]) -> None:
        self.dt, self.n = dt, n
        self.Psi, self.Phi = condensed(dt, n)
        W = np.zeros(2 * n)
        W[-2:] = terminal
        self.W = W
        H = 2.0 * (input_weight * np.eye(n) + self.Phi.T @ (W[:, None] * self.Phi))
        self.H = np.ascontiguousarray(0.5 * (H + H.T))
        self.A = np.ascontiguousarray(self.Phi)

    def solve(
        self, xi0: np.ndarray, target: np.ndarray, a_lo: float, a_hi: float, p_lo: float, p_hi: float, v_max: float
    ) -> np.ndarray | None:
        """Net accelerations ``a[0..n−1]`` (ū − g for z) or None when infeasible."""
        free = self.Psi @ xi0
        ref = np.tile(target, self.n)
        f = 2.0 * self.Phi.T @ (self.W * (free - ref))
        s_hi = np.tile([p_hi, v_max], self.n) - free
        s_lo = np.tile([p_lo, -v_max], self.n) - free
        bu = np.concatenate([np.full(self.n, a_hi), s_hi])
        bl = np.concatenate([np.full(self.n, a_lo), s_lo])
        if (bl > bu).any():
            return None
        x, _, flag, _ = daqp.solve(self.H, np.ascontiguousarray(f), self.A, bu, bl)
        if flag not in DAQP_OK or not np.all(np.isfinite(x)):
            return None
        return np.asarray(x)


@dataclass
class MPCPosition(Controller):
    """Position MPC at ``mpc_rate_hz`` with the SO(3) attitude controller at ``rate_hz``.

    ``mode``: ``"nominal"`` (4.2–4.5), ``"tube"`` (4.9–4.17) or ``"robust"`` (4.18–4.25).
    """

    mode: str = "nominal"
    mpc_rate_hz: float = 50.0
    horizon: int = 12
    input_weight: float = 0.05
    terminal_weight: tuple[float, float] = (60.0, 12.0)
    limits: MPCLimits = field(default_factory=MPCLimits)
    k_rot: float = 12.0
    k_omega: np.ndarray | float = (14.0, 14.0, 8.0)
    disturbance_box_N: tuple[float, float, float] = (3.0, 3.0, 4.0)
    lqr_q: tuple[float, float] = (60.0, 8.0)
    lqr_r: float = 1.0
    k_force: float = 5.0
    k_torque: float = 10.0

    def __post_init__(self) -> None:
        if isinstance(self.limits, dict):  # from a scenario file
            allowed = {f.name for f in dataclasses.fields(MPCLimits)}
            for key in self.limits:
                if key not in allowed:
                    raise ConfigError(
                        f"controller_params.limits.{key}", f"unknown (allowed: {', '.join(sorted(allowed))})"
                    )
            self.limits = MPCLimits(**{k: tuple(float(x) for x in v) for k, v in self.limits.items()})
        if self.mode not in ("nominal", "tube", "robust"):
            raise ConfigError(f"{self.name}.mode", f"must be nominal, tube or robust; got {self.mode!r}")
        if not self.mpc_rate_hz > 0 or self.mpc_rate_hz > self.rate_hz:
            raise ConfigError(f"{self.name}.mpc_rate_hz", f"must lie in (0, rate_hz = {self.rate_hz:g}]")
        if not (isinstance(self.horizon, int) and self.horizon >= 2):
            raise ConfigError(f"{self.name}.horizon", f"must be an integer >= 2, got {self.horizon!r}")
        positive_gain(f"{self.name}.input_weight", self.input_weight, 1)
        positive_gain(f"{self.name}.terminal_weight", self.terminal_weight, 2)
        self._kw = positive_gain(f"{self.name}.k_omega", self.k_omega)
        self._krot = float(positive_gain(f"{self.name}.k_rot", self.k_rot, 1)[0])
        self.dt = 1.0 / self.mpc_rate_hz
        self._every = max(1, round(self.rate_hz / self.mpc_rate_hz))
        self.axis = AxisMPC(self.dt, self.horizon, self.input_weight, tuple(self.terminal_weight))
        g = self.model.gravity
        L = self.limits
        self._a_lo = np.array(L.accel_min) - np.array([0.0, 0.0, g])
        self._a_hi = np.array(L.accel_max) - np.array([0.0, 0.0, g])
        self._p_lo, self._p_hi = np.array(L.position_min, float), np.array(L.position_max, float)
        self._v = np.array(L.velocity, float)
        self.tube: list[TubeSet] = []
        if self.mode == "tube":
            self.K = lqr_gain(self.dt, self.lqr_q, self.lqr_r)
            d = np.array(self.disturbance_box_N, float) / self.model.mass
            self.tube = [tube_tightening(self.dt, (float(self.K[0]), float(self.K[1])), float(d[i])) for i in range(3)]
            tp = np.array([z.position for z in self.tube])
            tv = np.array([z.velocity for z in self.tube])
            tu = np.array([z.input for z in self.tube])
            self._p_lo, self._p_hi = self._p_lo + tp, self._p_hi - tp
            self._v = self._v - tv
            self._a_lo, self._a_hi = self._a_lo + tu, self._a_hi - tu
            if (self._p_lo >= self._p_hi).any() or (self._v <= 0).any() or (self._a_lo >= self._a_hi).any():
                raise ConfigError(
                    f"{self.name}.disturbance_box_N", "the tube leaves no room: tightened constraints are empty"
                )
        self.block = BlockMPC(self.axis, self._a_lo, self._a_hi, self._p_lo, self._p_hi, self._v)
        self.observer = (
            WrenchObserver(self.model, self.n, self.rate_hz, self.k_force, self.k_torque)
            if self.mode == "robust"
            else None
        )
        self.reset()

    def reset(self) -> None:
        super().reset()
        self._tick = 0
        self._acc = np.zeros((self.n, 3))  # net acceleration command held between MPC solves
        self._nominal: np.ndarray | None = None  # tube: nominal (p, v) per axis, (3, 2)
        self._plan: np.ndarray | None = None  # last feasible plan of net accelerations (N, 3)
        self._plan_age = 0
        self.solves = 0
        self.failures = 0
        self.solve_times: list[float] = []
        self._est: StateEstimate | None = None
        if self.observer is not None:
            self.observer.reset()

    def tightening(self) -> dict[str, list[float]]:
        """The tube's constraint tightening per axis (x, y, z), for reports."""
        return {
            "position_m": [z.position for z in self.tube],
            "velocity_m_s": [z.velocity for z in self.tube],
            "accel_m_s2": [z.input for z in self.tube],
            "alpha": [z.alpha for z in self.tube],
            "s": [z.s for z in self.tube],
        }

    def _solve(self, xi0: np.ndarray, target: np.ndarray) -> np.ndarray | None:
        t0 = time.perf_counter()
        plan = self.block.solve(xi0, target)
        self.solve_times.append(time.perf_counter() - t0)
        return plan

    def _mpc_step(self, est: StateEstimate, ref: Reference) -> None:
        p, v = est.position[0], est.velocity[0]
        target = np.stack([ref.position[0], ref.velocity[0]], axis=1)
        meas = np.stack([p, v], axis=1)
        A, B = double_integrator(self.dt)
        if self.mode == "tube":
            if self._nominal is None:
                self._nominal = meas.copy()
            xi0 = self._nominal
        else:
            xi0 = meas
        plan = self._solve(xi0, target)
        if plan is None:
            self.failures += 1
            if self._plan is not None and self._plan_age + 1 < self.horizon:
                self._plan_age += 1
                a_bar = self._plan[self._plan_age]
            else:  # no plan left: brake to a stop where we are (never coast on)
                a_bar = np.clip(-3.0 * meas[:, 1], self._a_lo, self._a_hi)
        else:
            self.solves += 1
            self._plan, self._plan_age = plan, 0
            a_bar = plan[0]
        if self.mode == "tube":
            err = meas - xi0
            u = a_bar + err @ self.K  # (4.16): ū[0] + K(ξ − ξ̄)
            self._nominal = xi0 @ A.T + np.outer(a_bar, B)  # ξ̄ ← ξ̄[1]
        else:
            u = a_bar
        self._acc[0] = u

    def update(self, t: float, est: StateEstimate, ref: Reference) -> Command:
        self._est = est
        bF = np.zeros((self.n, 3))
        bT = np.zeros((self.n, 3))
        if self.observer is not None:
            bF, bT = self.observer.update(t, est)
        if self._tick % self._every == 0:
            self._mpc_step(est, ref)
        self._tick += 1
        cmd, R_ref = acceleration_to_command(self.model, self._acc, est, ref.yaw, self._krot, self._kw, bF, bT)
        self.telemetry = {
            "attitude_ref": R_ref,
            "force_estimate": bF.copy(),
            "torque_estimate": bT.copy(),
            "mpc_accel": self._acc.copy(),
        }
        return cmd

    def applied(self, t: float, wrench: np.ndarray) -> None:
        if self.observer is not None and self._est is not None:
            self.observer.applied(t, self._est, wrench)


@register_controller("mpc", "MPC position control at 50 Hz, N = 12, SO(3) attitude control, thesis 4.2-4.3")
@dataclass
class NominalMPC(MPCPosition):
    mode: str = "nominal"


@register_controller("tube-mpc", "tube MPC: LQR feedback, mRPI-tightened constraints, thesis 4.4")
@dataclass
class TubeMPC(MPCPosition):
    mode: str = "tube"


@register_controller("robust-mpc", "MPC with the 6D wrench observer in both loops, thesis 4.5")
@dataclass
class RobustMPC(MPCPosition):
    mode: str = "robust"
