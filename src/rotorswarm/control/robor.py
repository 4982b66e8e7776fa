"""Robust output regulation: backstepping position control and output-regulation attitude control on
SO(3), thesis 3.2–3.4, with the force-disturbance integral (RobOR) or the 6D wrench observer (RobOR+).

Position loop (3.3)–(3.11), with ``e_p = x − x_ref``, ``P₁ = e_pᵀK₀e_p`` and ``∇P₁ = 2K₀e_p``:

    e_v = v − v_ref + 2K₀e_p                                                    (3.5a)
    F'  = m g e3 − b − 2mK₀(v − v_ref) + m a_ref − mK e_v − 2mK₀e_p             (3.7)
    T = ‖F'‖,  r3_ref = F'/‖F'‖,  R_ref by Gram–Schmidt on the current attitude (3.8)–(3.9)
    V_pos = ½‖e_v‖² + P₁,   V̇_pos = −‖∇P₁‖² − e_vᵀK e_v  when R = R_ref           (3.6), (3.11)

Erratum 3: (3.22) drops the derivative of the −m∇P₁ term. Differentiating (3.7) in full,

    Ḟ' = −ḃ − m(2K₀ + K)(a − a_ref) − 2m(KK₀ + K₀)(v − v_ref) + m j_ref,

with ``a`` the vehicle's acceleration (estimate from the IMU) and ``j_ref`` the reference jerk (the
planner's u[0]). For F̈' the vehicle's jerk is taken equal to the reference jerk and the snap comes
from the reference (the planner supplies (u[1] − u[0])/Δt, its predicted input sequence).

Reference rates (3.23)–(3.24), erratum 4: ``ṙ3_ref = (I − r3r3ᵀ)Ḟ'/T = R_ref Q(ω_ref) e3``, so with
``g = R_refᵀḞ'/T``: ``q_ref = g₁``, ``p_ref = −g₂``, and the yaw rate ``r_ref = ψ̇_ref + ½(ψ_ref − ψ)``.
Then ``Ṙ_ref = R_ref Q(ω_ref)`` and ``ω̇_ref`` follows from differentiating ``g``.

Attitude loop (3.12)–(3.29), erratum 5, with ``E = R R_refᵀ`` and ``S = R_refᵀR − RᵀR_ref``:

    ω_d = −(K_rot/2) vee(S) + ω_ref          (3.16: −Ṙ_refᵀR_ref = Q(ω_ref))
    e_ω = ω − ω_d                            (3.12)
    ω̇_cmd = ω̇_d − K_ω e_ω − vee(S)          (backstepping cross term)
    τ = J ω̇_cmd + ω × Jω − b_τ               (3.21), (3.42)
    V_att = ½‖e_ω‖² + 3 − tr(E),   V̇_att = −K_ω‖e_ω‖² − (K_rot/2)‖vee(S)‖² ≤ 0     (3.20)

RobOR (3.30)–(3.34), erratum 6: ``ḃ_est = m K_b e_v``, and b_est replaces b_F in (3.7).
RobOR+ (3.41)–(3.42): b̂_F and b̂_τ from :class:`~rotorswarm.control.observer.WrenchObserver`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from rotorswarm.control.base import (
    Command,
    Controller,
    Reference,
    StateEstimate,
    actuator_time_scale,
    check_feedforward,
    feedforward_estimate,
    positive_gain,
)
from rotorswarm.control.laws import keep_thrust_up, so3_torque, v_att, wrap_angle
from rotorswarm.control.observer import WrenchObserver
from rotorswarm.control.registry import register_controller
from rotorswarm.geometry import E3, cross, gram_schmidt_reference, yaw_of


def position_errors(K0: np.ndarray, est: StateEstimate, ref: Reference) -> tuple[np.ndarray, np.ndarray]:
    """``e_p = x − x_ref`` and ``e_v`` of (3.5a)."""
    ep = est.position - ref.position
    ev = est.velocity - ref.velocity + 2.0 * K0 * ep
    return ep, ev


def v_pos(K0: np.ndarray, ep: np.ndarray, ev: np.ndarray) -> np.ndarray:
    """Lyapunov function (3.6): ``½‖e_v‖² + e_pᵀK₀e_p``."""
    return 0.5 * np.sum(ev * ev, axis=-1) + np.sum(K0 * ep * ep, axis=-1)


def thrust_vector(
    m: float, g: float, K0: np.ndarray, K: np.ndarray, est: StateEstimate, ref: Reference, b: np.ndarray
) -> np.ndarray:
    """``F'`` of (3.7) with the disturbance estimate ``b`` (world frame)."""
    ep, ev = position_errors(K0, est, ref)
    return (
        m * g * E3
        - b
        - 2.0 * m * K0 * (est.velocity - ref.velocity)
        + m * ref.acceleration
        - m * K * ev
        - 2.0 * m * K0 * ep
    )


def thrust_vector_derivatives(
    m: float, K0: np.ndarray, K: np.ndarray, est: StateEstimate, ref: Reference, db: np.ndarray, ddb: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``Ḟ'`` (erratum 3, in full) and ``F̈'`` (vehicle jerk taken as the reference jerk)."""
    acc = ref.acceleration if est.acceleration is None else est.acceleration
    ea = acc - ref.acceleration
    evel = est.velocity - ref.velocity
    dF = -db - m * (2.0 * K0 + K) * ea - 2.0 * m * (K * K0 + K0) * evel + m * ref.jerk
    ddF = -ddb - 2.0 * m * (K * K0 + K0) * ea + m * ref.snap
    return dF, ddF


def reference_attitude(
    F: np.ndarray, dF: np.ndarray, ddF: np.ndarray, R: np.ndarray, omega: np.ndarray, ref: Reference
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``R_ref`` (3.8)–(3.9), ``ω_ref`` (3.23)–(3.24) and ``ω̇_ref`` from ``F'`` and its derivatives."""
    T = np.linalg.norm(F, axis=-1, keepdims=True)
    r3 = F / T
    R_ref = gram_schmidt_reference(r3, R)
    Rt = np.swapaxes(R_ref, -1, -2)
    a = np.einsum("nij,nj->ni", Rt, dF)
    gvec = a / T
    dT = np.sum(r3 * dF, axis=-1, keepdims=True)
    psi = yaw_of(R)
    # Yaw rate of the body seen from the world (small-tilt approximation of ψ̇).
    dpsi = np.einsum("ni,ni->n", R[:, 2, :], omega)
    r_ref = ref.yaw_rate + 0.5 * wrap_angle(ref.yaw - psi)
    w_ref = np.stack([-gvec[:, 1], gvec[:, 0], r_ref], axis=-1)
    # ġ = (Ṙ_refᵀḞ' + R_refᵀF̈')/T − g Ṫ/T, with Ṙ_refᵀ = −Q(ω_ref) R_refᵀ.
    dg = (-cross(w_ref, a) + np.einsum("nij,nj->ni", Rt, ddF)) / T - gvec * dT / T
    dr_ref = ref.yaw_acceleration + 0.5 * (ref.yaw_rate - dpsi)
    dw_ref = np.stack([-dg[:, 1], dg[:, 0], dr_ref], axis=-1)
    return R_ref, w_ref, dw_ref


@register_controller(
    "backstepping", "backstepping position + SO(3) output-regulation attitude, thesis 3.2, no estimate"
)
@dataclass
class OutputRegulation(Controller):
    """Backstepping position + output-regulation attitude control, (3.3)–(3.29), no disturbance estimate.

    Gains: ``k0`` (K₀, 1/s), ``k`` (K, 1/s), ``k_rot`` (1/s), ``k_omega`` (1/s), per axis where vectors.
    Left unset, each is its :data:`DEFAULT_GAINS` value times the actuator time scale ``s``
    (:func:`~rotorswarm.control.base.actuator_time_scale`: 1 for the thesis's vehicles, < 1 for slow motors).
    ``thrust``: ``"norm"`` is the thesis's T = ‖F'‖; ``"projected"`` uses F'·R e3 (gentler far from R_ref).
    ``acceleration_feedforward``: ``"measured"`` (the estimated acceleration in Ḟ', F̈', as the thesis) or
    ``"reference"`` (:func:`~rotorswarm.control.base.feedforward_estimate`).
    """

    DEFAULT_GAINS: ClassVar[dict[str, tuple[float, ...]]] = {
        "k0": (1.2, 1.2, 1.5),
        "k": (2.5, 2.5, 3.0),
        "k_rot": (12.0,),
        "k_omega": (14.0, 14.0, 8.0),
    }

    k0: np.ndarray | float | None = None
    k: np.ndarray | float | None = None
    k_rot: float | None = None
    k_omega: np.ndarray | float | None = None
    thrust: str = "norm"
    acceleration_feedforward: str = "measured"
    _b: np.ndarray = field(init=False, repr=False)

    per_vehicle_model: ClassVar[bool] = True

    def _gain(self, name: str, size: int = 3) -> np.ndarray:
        """Gain ``name`` as given, else its default slowed by the actuator time scale (every gain is a rate)."""
        value = getattr(self, name)
        if value is None:
            value = np.asarray(self.DEFAULT_GAINS[name]) * actuator_time_scale(self.model)
        return positive_gain(f"{self.name}.{name}", value, size)

    def __post_init__(self) -> None:
        self._K0 = self._gain("k0")
        self._K = self._gain("k")
        self._krot = float(self._gain("k_rot", 1)[0])
        self._kw = self._gain("k_omega")
        check_feedforward(self.name, self.acceleration_feedforward)
        if self.thrust not in ("norm", "projected"):
            from rotorswarm.errors import ConfigError

            raise ConfigError(f"{self.name}.thrust", f"must be 'norm' or 'projected', got {self.thrust!r}")
        self._b = np.zeros((self.n, 3))
        self._btau = np.zeros((self.n, 3))
        self._db = np.zeros((self.n, 3))

    def reset(self) -> None:
        super().reset()
        self._b[:] = 0.0
        self._btau[:] = 0.0
        self._db[:] = 0.0

    def estimate_disturbance(self, t: float, est: StateEstimate, ref: Reference) -> None:
        """Hook for RobOR and RobOR+: update ``_b``, ``_db`` (force) and ``_btau`` (torque)."""

    def update(self, t: float, est: StateEstimate, ref: Reference, applied: np.ndarray | None = None) -> Command:
        """The command at ``t``; ``applied``, for RobOR+, is the wrench applied since the previous step."""
        m, g, J = self.model.mass_column, self.model.gravity, self.model.inertia
        if self.observes_wrench:
            self.expect_applied(t, applied)
        self.estimate_disturbance(t, est, ref)
        F = thrust_vector(m, g, self._K0, self._K, est, ref, self._b)
        keep_thrust_up(F, self.model.mass, g)  # F' points up: a thrust can only push along +z_B
        ff = feedforward_estimate(self.name, self.acceleration_feedforward, est)
        dF, ddF = thrust_vector_derivatives(m, self._K0, self._K, ff, ref, self._db, np.zeros_like(self._db))
        R_ref, w_ref, dw_ref = reference_attitude(F, dF, ddF, est.attitude, est.angular_velocity, ref)
        torque, e_w = so3_torque(
            J, est.attitude, est.angular_velocity, R_ref, w_ref, dw_ref, self._krot, self._kw, self._btau
        )
        if self.thrust == "norm":
            thrust = np.linalg.norm(F, axis=1)
        else:
            thrust = np.maximum(np.einsum("ni,ni->n", F, est.attitude[:, :, 2]), 0.0)
        ep, ev = position_errors(self._K0, est, ref)
        self.telemetry = {
            "attitude_ref": R_ref,
            "force_estimate": self._b.copy(),
            "torque_estimate": self._btau.copy(),
            "V_pos": v_pos(self._K0, ep, ev),
            "V_att": v_att(est.attitude, R_ref, e_w),
        }
        return Command(thrust, torque)


@register_controller("robor", "RobOR: 3.2 plus the integral force-disturbance estimate, thesis 3.3")
@dataclass
class RobOR(OutputRegulation):
    """RobOR: the integral force-disturbance estimate ``ḃ_est = m K_b e_v`` (3.31), erratum 6."""

    kb: np.ndarray | float = (0.6, 0.6, 0.8)

    def __post_init__(self) -> None:
        super().__post_init__()
        self._Kb = positive_gain("robor.kb", self.kb)
        self._last_t: float | None = None

    def reset(self) -> None:
        super().reset()
        self._last_t = None

    def estimate_disturbance(self, t: float, est: StateEstimate, ref: Reference) -> None:
        _, ev = position_errors(self._K0, est, ref)
        self._db = self.model.mass_column * self._Kb * ev
        if self._last_t is not None:
            self._b = self._b + (t - self._last_t) * self._db
        self._last_t = t


@register_controller("robor+", "RobOR+: 3.2 plus the 6D momentum-residual wrench observer in both loops, thesis 3.4")
@dataclass
class RobORPlus(OutputRegulation):
    """RobOR+: the 6D momentum-residual wrench observer compensating both loops, (3.41)–(3.42).

    The observer needs the wrench actually applied after every step (:meth:`applied`, or
    ``safe_update(..., applied=wrench)``); a step without the previous one's raises
    :class:`~rotorswarm.control.base.ControllerError`.
    """

    k_force: np.ndarray | float = 5.0  # 1/s: 0.2 s time constant; larger gains pass more sensor noise
    k_torque: np.ndarray | float = 10.0

    def __post_init__(self) -> None:
        super().__post_init__()
        self.observer = WrenchObserver(self.model, self.n, self.rate_hz, self.k_force, self.k_torque)
        self._est: StateEstimate | None = None

    def reset(self) -> None:
        super().reset()
        self.observer.reset()

    def estimate_disturbance(self, t: float, est: StateEstimate, ref: Reference) -> None:
        self._est = est
        f, tau = self.observer.update(t, est)
        self._b, self._btau = f, tau
        self._db = np.zeros_like(f)  # ḃ_F taken as zero: the disturbance is assumed slowly varying

    @property
    def observes_wrench(self) -> bool:
        return True

    def _record_applied(self, t: float, wrench: np.ndarray, measured: np.ndarray | None) -> None:
        if self._est is not None:
            self.observer.applied(t, self._est, wrench, measured)
