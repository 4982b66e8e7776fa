"""MPC position control (thesis 4.2–4.5): nominal, tube and robust (observer) MPC.

Per axis the state is (position, velocity) and the input the thrust acceleration ū (4.3), with gravity
entering the model as −g e3 (erratum 10):

    ξ[k+1] = A ξ[k] + B (ū[k] − g e3),   A = [[1, Δt], [0, 1]],   B = [Δt²/2, Δt]ᵀ          (4.2b), (4.3)

The OCP (4.4) is min Σ‖ū[k] − g e3‖²_P + ‖ξ[N] − ξ_ref‖²_L subject to the input box (4.2c) and the
state box (4.2d). (We penalise the acceleration beyond hover, ū − g e3, rather than ū itself, which
would pull the hover thrust towards zero.) Like the planner, the problem separates by axis and each
axis is a condensed QP in N accelerations, solved by DAQP (:mod:`rotorswarm.mpc.linear`). The position
law is ``F' = m ū[0]`` (4.5), ``T = ‖F'‖``, ``R_ref`` by Gram–Schmidt (4.6)–(4.7); the attitude law is that
of chapter 3 with ``ω_ref = (0, 0, ψ_ref − ψ)`` (4.8).

Every vehicle of the batch gets its own QP, its own last feasible plan and, for the tube, its own nominal
state. A failed solve continues the vehicle's last feasible plan (or, with none left, brakes it to a stop)
and is counted.

* **Tube MPC** (4.9)–(4.17), erratum 11: K from the discrete LQR (Riccati), so ``A + BK`` is Schur; the
  nominal system runs on its own predictions and the actual input is ``u = ū[0] + K(ξ − ξ̄)`` (4.16);
  the state and input boxes are tightened by the support function of an outer approximation of the
  minimal robust positively invariant set Z of ``e⁺ = (A + BK)e + w``:
  ``h_Z(c) ≤ (1 − α)⁻¹ Σ_{i<s} h_W((A + BK)ⁱᵀ c)`` (Raković et al. 2005), with ``(A + BK)ˢ W ⊆ α W``.
  W is the disturbance box (±3, ±3, ±4) N divided by the nominal mass, entering through B; for the
  inclusion test we use its bounding box in the state space (conservative, and full-dimensional).
* **Robust MPC** (4.18)–(4.25): the nominal MPC with the wrench observer, ``F' = m ū[0] − b̂_F`` and
  ``τ = … − b̂_τ``. Like RobOR+, it must be told the applied wrench after every step
  (:meth:`~rotorswarm.control.base.Controller.applied`); a step without it raises.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_discrete_are

from rotorswarm.control.base import Command, Controller, Reference, StateEstimate, positive_gain
from rotorswarm.control.laws import AttitudeSetpoint, attitude_setpoint, so3_torque
from rotorswarm.control.observer import WrenchObserver
from rotorswarm.control.registry import register_controller
from rotorswarm.errors import ConfigError
from rotorswarm.mpc.condensed import double_integrator
from rotorswarm.mpc.limits import MPCLimits
from rotorswarm.mpc.linear import AxisMPC, BlockMPC
from rotorswarm.mpc.result import SolveResult


def acceleration_to_command(
    model,
    accel: np.ndarray,
    est: StateEstimate,
    yaw_ref: np.ndarray,
    k_rot: float,
    k_w: np.ndarray,
    b_force: np.ndarray,
    b_torque: np.ndarray,
) -> tuple[Command, AttitudeSetpoint]:
    """The MPC's net acceleration to thrust and torque, shared by chapters 4 and 5: the
    :func:`attitude_setpoint`, then the SO(3) attitude law (4.8)/(4.25)/(5.21) with the torque estimate.
    Returns the command and the setpoint."""
    sp = attitude_setpoint(model, accel, est, yaw_ref, b_force)
    torque, _ = so3_torque(
        model.inertia,
        est.attitude,
        est.angular_velocity,
        sp.attitude,
        sp.rate,
        np.zeros_like(sp.rate),
        k_rot,
        k_w,
        b_torque,
    )
    return Command(sp.thrust, torque), sp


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


DISTURBANCE_BOX_ACC = np.array([3.0, 3.0, 4.0]) / 1.4  # m/s²: the thesis's tube bound (N) on its nominal mass


@dataclass
class MPCPosition(Controller):
    """Position MPC at ``mpc_rate_hz`` with the SO(3) attitude controller at ``rate_hz``, for ``n`` vehicles.

    ``mode``: ``"nominal"`` (4.2–4.5), ``"tube"`` (4.9–4.17) or ``"robust"`` (4.18–4.25). ``solves`` and
    ``failures`` count the vehicles' QPs; ``solve_times`` holds one entry per vehicle and MPC step.
    ``disturbance_box_N``: the tube's force bound per axis (N); unset, the model's mass times
    :data:`DISTURBANCE_BOX_ACC` (the thesis's (3, 3, 4) N on its 1.4 kg nominal model), so that a 30 g
    vehicle is not given a bound of 100 m/s².
    """

    mode: str = "nominal"
    mpc_rate_hz: float = 50.0
    horizon: int = 12
    input_weight: float = 0.05
    terminal_weight: tuple[float, float] = (60.0, 12.0)
    limits: MPCLimits = field(default_factory=MPCLimits)
    k_rot: float = 12.0
    k_omega: np.ndarray | float = (14.0, 14.0, 8.0)
    disturbance_box_N: tuple[float, float, float] | None = None
    lqr_q: tuple[float, float] = (60.0, 8.0)
    lqr_r: float = 1.0
    k_force: float = 5.0
    k_torque: float = 10.0

    def __post_init__(self) -> None:
        if isinstance(self.limits, dict):  # from a scenario file
            self.limits = MPCLimits.from_table(self.limits, "controller_params.limits")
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
        self._a_lo, self._a_hi, self._p_lo, self._p_hi, self._v = self.limits.bounds(self.model.gravity)
        self.tube: list[TubeSet] = []
        if self.mode == "tube":
            self.K = lqr_gain(self.dt, self.lqr_q, self.lqr_r)
            box = self.disturbance_box_N
            d = DISTURBANCE_BOX_ACC if box is None else np.array(box, float) / self.model.mass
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
            # The thesis's observer (the command taken as the wrench): see observer.py on the motor model.
            WrenchObserver(self.model, self.n, self.rate_hz, self.k_force, self.k_torque, motor_model=False)
            if self.mode == "robust"
            else None
        )
        self.reset()

    def reset(self) -> None:
        super().reset()
        self._tick = 0
        self._acc = np.zeros((self.n, 3))  # net acceleration commands held between MPC solves
        self._nominal: np.ndarray | None = None  # tube: nominal (p, v) per vehicle and axis, (n, 3, 2)
        self._plan = np.zeros((self.n, self.horizon, 3))  # each vehicle's last feasible plan of net accelerations
        self._has_plan = np.zeros(self.n, bool)
        self._plan_age = np.zeros(self.n, int)  # MPC steps since the vehicle's plan was solved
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

    def _solve(self, xi0: np.ndarray, target: np.ndarray) -> list[SolveResult]:
        """The vehicles' QPs from the start states ``xi0`` towards ``target``, both ``(n, 3, 2)``."""
        results = self.block.solve_batch(xi0, target, screen=False)  # exactly DAQP's optimum, vehicle by vehicle
        self.solve_times.extend(r.seconds for r in results)
        return results

    def _mpc_step(self, est: StateEstimate, ref: Reference) -> None:
        meas = np.stack([est.position, est.velocity], axis=2)  # (n, 3, [p, v])
        target = np.stack([ref.position, ref.velocity], axis=2)
        if self.mode == "tube":
            if self._nominal is None:
                self._nominal = meas.copy()
            xi0 = self._nominal
        else:
            xi0 = meas
        for i, res in enumerate(self._solve(xi0, target)):
            if res.ok:
                self.solves += 1
                self._plan[i], self._has_plan[i], self._plan_age[i] = res.plan, True, 0
                a_bar = res.plan[0]
            else:
                self.failures += 1
                if self._has_plan[i] and self._plan_age[i] + 1 < self.horizon:
                    self._plan_age[i] += 1
                    a_bar = self._plan[i, self._plan_age[i]]
                else:  # no plan left: brake to a stop where the vehicle is (never coast on)
                    a_bar = np.clip(-3.0 * meas[i, :, 1], self._a_lo, self._a_hi)
            self._acc[i] = self._tube_step(i, meas[i], a_bar) if self.mode == "tube" else a_bar

    def _tube_step(self, i: int, meas: np.ndarray, a_bar: np.ndarray) -> np.ndarray:
        """(4.16): the input ū[0] + K(ξ − ξ̄) of vehicle ``i``, whose nominal state then moves on, ξ̄ ← ξ̄[1]."""
        A, B = double_integrator(self.dt)
        nominal = self._nominal[i]
        u = a_bar + (meas - nominal) @ self.K
        self._nominal[i] = nominal @ A.T + np.outer(a_bar, B)
        return u

    def update(self, t: float, est: StateEstimate, ref: Reference, applied: np.ndarray | None = None) -> Command:
        """The command at ``t``; ``applied``, in robust mode, is the wrench applied since the previous step."""
        if self.observes_wrench:
            self.expect_applied(t, applied)
        self._est = est
        bF = np.zeros((self.n, 3))
        bT = np.zeros((self.n, 3))
        if self.observer is not None:
            bF, bT = self.observer.update(t, est)
        if self._tick % self._every == 0:
            self._mpc_step(est, ref)
        self._tick += 1
        cmd, sp = acceleration_to_command(self.model, self._acc, est, ref.yaw, self._krot, self._kw, bF, bT)
        self.telemetry = {
            "attitude_ref": sp.attitude,
            "force_estimate": bF.copy(),
            "torque_estimate": bT.copy(),
            "mpc_accel": self._acc.copy(),
        }
        return cmd

    @property
    def observes_wrench(self) -> bool:
        """True in robust mode: the observer needs :meth:`applied` after every step."""
        return getattr(self, "observer", None) is not None

    def _record_applied(self, t: float, wrench: np.ndarray, measured: np.ndarray | None) -> None:
        if self.observer is not None and self._est is not None:
            self.observer.applied(t, self._est, wrench, measured)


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
