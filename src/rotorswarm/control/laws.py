"""The attitude-level laws every controller, the swarm's autopilot and every bridge share, each written once.

Position controllers differ (GeoTrack, RobOR, the MPCs); what they hand an attitude loop, and the attitude
loops themselves, are few. They live here, so that a bridge to a flight controller flies exactly the law
the simulation flies (PX4 keeps its shared maths in ``ControlMath`` the same way):

* :func:`keep_thrust_up`: a thrust vector never points down — its vertical component is kept at
  :data:`MIN_THRUST_FRACTION` of the weight at least (a thrust can only push along +z_B);
* :func:`wrap_angle`: angles to (−π, π];
* :class:`AttitudeSetpoint` and :func:`attitude_setpoint`: a net acceleration (or a thrust vector) as the
  thrust, reference attitude and rates an attitude loop takes, (4.5)–(4.8), (4.24), (5.19)–(5.20):
  ``F' = m(a + g e3) − b̂_F``, ``T = ‖F'‖``, R_ref by Gram–Schmidt on the current attitude (4.6)–(4.7),
  erratum 2, and ``ω_ref = (0, 0, ψ_ref − ψ)`` (4.8);
* :func:`so3_torque`: the SO(3) output-regulation attitude law (3.12)–(3.21), (3.42), (4.8), (4.25), (5.21)
  in the form erratum 5 derives (with its Lyapunov function :func:`v_att`);
* :func:`geotrack_torque`: GeoTrack's attitude law (2.22)–(2.25), with :func:`geotrack_gains`, the default
  gains scaled by mass, inertia and the actuators' lag (:func:`~rotorswarm.control.base.actuator_time_scale`);
* :func:`rate_command`: the attitude-to-rate law ``ω_c = RᵀR_d Ω_d − k_R e_R`` (the attitude part of
  (2.22)–(2.25) closed on rates), what a rate-input flight controller (Betaflight's acro mode) is sent.

Conventions: world z up, body FLU, ``R`` body → world, arrays with a leading vehicle axis ``(N, …)``.
"""

from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np

from rotorswarm.control.base import StateEstimate, VehicleModel, actuator_time_scale
from rotorswarm.geometry import cross, gram_schmidt_reference, vee, yaw_of

MIN_THRUST_FRACTION = 0.05
"""The smallest upward component of a thrust vector, as a fraction of the weight ``m g``."""

# GeoTrack's default design (2.22)–(2.25), per unit mass and inertia; slowed by the actuators' lag.
GEOTRACK_DESIGN = {"kx": 8.0, "kv": 5.0, "kR": 120.0, "kW": 18.0}


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap angles to (−π, π]."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def keep_thrust_up(
    F: np.ndarray, mass: np.ndarray | float, gravity: float, fraction: float = MIN_THRUST_FRACTION
) -> np.ndarray:
    """``F`` (N, 3) with its z component raised to at least ``fraction · m g`` (in place, and returned).

    ``mass`` is one mass or one per vehicle ``(N,)``.
    """
    F[:, 2] = np.maximum(F[:, 2], fraction * np.asarray(mass, float) * gravity)
    return F


class AttitudeSetpoint(NamedTuple):
    """What a position loop hands an attitude loop (a flight controller's attitude-setpoint input).

    thrust : ndarray, shape (N,)
        Collective thrust ``T = ‖F'‖`` (N).
    attitude : ndarray, shape (N, 3, 3)
        The reference attitude ``R_ref`` (body to world).
    rate : ndarray, shape (N, 3)
        The reference body rates ``ω_ref`` (rad/s).
    """

    thrust: np.ndarray
    attitude: np.ndarray
    rate: np.ndarray


def attitude_setpoint(
    model: VehicleModel, accel: np.ndarray, est: StateEstimate, yaw_ref: np.ndarray, b_force: np.ndarray
) -> AttitudeSetpoint:
    """A net acceleration as an attitude setpoint: ``F' = m (ū[0]) − b̂_F`` with ū[0] = a + g e3
    (4.5)/(4.24)/(5.19), kept up (:func:`keep_thrust_up`), ``T = ‖F'‖``, R_ref by Gram–Schmidt (4.6)–(4.7),
    ``ω_ref = (0, 0, ψ_ref − ψ)`` (4.8)."""
    m, g = model.mass, model.gravity
    F = keep_thrust_up(m * (accel + np.array([0.0, 0.0, g])) - b_force, m, g)
    T = np.linalg.norm(F, axis=1)
    R_ref = gram_schmidt_reference(F / T[:, None], est.attitude)
    w_ref = np.zeros((len(T), 3))
    w_ref[:, 2] = wrap_angle(yaw_ref - yaw_of(est.attitude))
    return AttitudeSetpoint(T, R_ref, w_ref)


# -- the SO(3) output-regulation law (3.12)–(3.21), erratum 5 --------------------------------------------
def v_att(R: np.ndarray, R_ref: np.ndarray, e_w: np.ndarray) -> np.ndarray:
    """Lyapunov function (3.20): ``½‖e_ω‖² + 3 − tr(R R_refᵀ)``."""
    E = R @ np.swapaxes(R_ref, -1, -2)
    return 0.5 * np.sum(e_w * e_w, axis=-1) + 3.0 - np.trace(E, axis1=-2, axis2=-1)


@nb.njit(cache=True, inline="always")
def _vee_skew(A, out):  # pragma: no cover - compiled
    """``vee(A − Aᵀ)`` by :func:`~rotorswarm.geometry.vee`'s rule ``½(M₃₂ − M₂₃, …)``."""
    out[0] = 0.5 * ((A[2, 1] - A[1, 2]) - (A[1, 2] - A[2, 1]))
    out[1] = 0.5 * ((A[0, 2] - A[2, 0]) - (A[2, 0] - A[0, 2]))
    out[2] = 0.5 * ((A[1, 0] - A[0, 1]) - (A[0, 1] - A[1, 0]))


@nb.guvectorize(
    ["void(f8[:, :], f8[:, :], f8[:], f8[:, :], f8[:], f8[:], f8, f8[:], f8[:], f8[:], f8[:])"],
    "(n,n),(n,n),(n),(n,n),(n),(n),(),(n),(n)->(n),(n)",
    cache=True,
)
def _so3_torque(J, R, w, Rr, wr, dwr, k_rot, k_w, b_tau, tau, e_w):  # pragma: no cover - compiled
    """One vehicle's (3.21)/(3.42) in erratum 5's form (see :func:`so3_torque`), with 3×3 loops.

    ``S = R_refᵀR − RᵀR_ref = A − Aᵀ`` with ``A = R_refᵀR``; ``Ṡ = B − Bᵀ`` with ``B = Ṙ_refᵀR + R_refᵀṘ``,
    ``Ṙ = R Q(ω)`` and ``Ṙ_ref = R_ref Q(ω_ref)``."""
    dR = np.empty((3, 3))
    dRr = np.empty((3, 3))
    for i in range(3):  # Ṙ = R Q(ω) and Ṙ_ref = R_ref Q(ω_ref), row by row
        dR[i, 0] = R[i, 1] * w[2] - R[i, 2] * w[1]
        dR[i, 1] = R[i, 2] * w[0] - R[i, 0] * w[2]
        dR[i, 2] = R[i, 0] * w[1] - R[i, 1] * w[0]
        dRr[i, 0] = Rr[i, 1] * wr[2] - Rr[i, 2] * wr[1]
        dRr[i, 1] = Rr[i, 2] * wr[0] - Rr[i, 0] * wr[2]
        dRr[i, 2] = Rr[i, 0] * wr[1] - Rr[i, 1] * wr[0]
    A = np.empty((3, 3))
    B = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            a = 0.0
            b = 0.0
            for k in range(3):
                a += Rr[k, i] * R[k, j]
                b += dRr[k, i] * R[k, j] + Rr[k, i] * dR[k, j]
            A[i, j] = a
            B[i, j] = b
    s = np.empty(3)
    ds = np.empty(3)
    _vee_skew(A, s)
    _vee_skew(B, ds)
    alpha = np.empty(3)
    for i in range(3):
        e_w[i] = w[i] - (-0.5 * k_rot * s[i] + wr[i])
        alpha[i] = (-0.5 * k_rot * ds[i] + dwr[i]) - k_w[i] * e_w[i] - s[i]
    Jw = np.empty(3)
    for i in range(3):
        Jw[i] = J[i, 0] * w[0] + J[i, 1] * w[1] + J[i, 2] * w[2]
    for i in range(3):
        tau[i] = J[i, 0] * alpha[0] + J[i, 1] * alpha[1] + J[i, 2] * alpha[2]
    tau[0] += w[1] * Jw[2] - w[2] * Jw[1] - b_tau[0]
    tau[1] += w[2] * Jw[0] - w[0] * Jw[2] - b_tau[1]
    tau[2] += w[0] * Jw[1] - w[1] * Jw[0] - b_tau[2]


def so3_torque(
    J: np.ndarray,
    R: np.ndarray,
    omega: np.ndarray,
    R_ref: np.ndarray,
    w_ref: np.ndarray,
    dw_ref: np.ndarray,
    k_rot: float,
    k_w: np.ndarray,
    b_tau: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Torque of (3.21)/(3.42) in the form erratum 5 derives, and the rate error ``e_ω``.

    ``J`` is one inertia ``(3, 3)`` or one per vehicle ``(N, 3, 3)``; every argument broadcasts over the
    vehicles. With ``S = R_refᵀR − RᵀR_ref``: ``ω_d = −(K_rot/2) vee(S) + ω_ref``, ``e_ω = ω − ω_d``,
    ``ω̇_d = −(K_rot/2) vee(Ṡ) + ω̇_ref`` and ``τ = J(ω̇_d − K_ω e_ω − vee(S)) + ω × Jω − b_τ``, so that
    ``V̇_att = −K_ω‖e_ω‖² − (K_rot/2)‖vee(S)‖² ≤ 0`` (:func:`v_att`); one compiled kernel per vehicle
    (``tests/test_robor.py`` checks it against these matrix products).
    """
    f = np.asarray
    return _so3_torque(
        f(J, float),
        f(R, float),
        f(omega, float),
        f(R_ref, float),
        f(w_ref, float),
        f(dw_ref, float),
        f(k_rot, float),
        f(k_w, float),
        f(b_tau, float),
    )


# -- GeoTrack's attitude law (2.22)–(2.25) ---------------------------------------------------------------
def geotrack_gains(model: VehicleModel) -> dict[str, np.ndarray]:
    """GeoTrack's default gains ``kx, kv`` (per unit mass) and ``kR, kW`` (per unit inertia), each ``(3,)`` or
    ``(N, 3)`` for a per-vehicle model: :data:`GEOTRACK_DESIGN` slowed by the actuator time scale ``s``
    (stiffnesses × s², rates × s; :func:`~rotorswarm.control.base.actuator_time_scale`)."""
    m = model.mass_column
    Jd = model.inertia_diagonal()
    s = actuator_time_scale(model)
    d = GEOTRACK_DESIGN
    return {"kx": m * d["kx"] * s**2, "kv": m * d["kv"] * s, "kR": Jd * d["kR"] * s**2, "kW": Jd * d["kW"] * s}


def geotrack_torque(
    model: VehicleModel,
    R: np.ndarray,
    W: np.ndarray,
    Rd: np.ndarray,
    Wd: np.ndarray,
    dWd: np.ndarray,
    kR: np.ndarray,
    kW: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GeoTrack's torque (2.25) and its errors (2.22)–(2.23), for N vehicles:

    ``e_R = ½ vee(R_dᵀR − RᵀR_d)``, ``e_Ω = Ω − RᵀR_d Ω_d``,
    ``M = −k_R e_R − k_Ω e_Ω + Ω × JΩ − J(hat(Ω) RᵀR_d Ω_d − RᵀR_d Ω̇_d)``.

    ``dWd = 0`` drops the desired-rate derivative (an attitude setpoint input that carries no Ω̇_d).
    Returns ``(M, e_R, e_Ω)``.
    """
    RtRd = np.swapaxes(R, 1, 2) @ Rd
    eR = 0.5 * vee(np.swapaxes(RtRd, 1, 2) - RtRd)  # R_dᵀR = (RᵀR_d)ᵀ
    Wd_b = np.matvec(RtRd, Wd)
    eW = W - Wd_b
    JW = model.times_inertia(W)
    torque = (
        -kR * eR
        - kW * eW
        + cross(W, JW)
        - model.times_inertia(cross(W, Wd_b) - np.matvec(RtRd, dWd))  # hat(Ω) a = Ω × a
    )
    return torque, eR, eW


# -- the attitude-to-rate law -----------------------------------------------------------------------------
def rate_command(R: np.ndarray, R_ref: np.ndarray, w_ref: np.ndarray, k_R: np.ndarray) -> np.ndarray:
    """Body-rate command ``ω_c = RᵀR_ref ω_ref − k_R e_R`` with ``e_R = ½ vee(R_refᵀR − RᵀR_ref)`` (2.22).

    The attitude part of GeoTrack closed on rates, for a flight controller whose input is body rates
    (Betaflight's acro mode): with the rate loop fast, ``Ṙ = R hat(ω_c)``, and the attitude error function
    ``Ψ = ½ tr(I − R_refᵀR)`` decreases, ``Ψ̇ = −k ‖e_R‖²`` for a constant R_ref, ω_ref = 0 and k_R = k on
    every axis (``tests/test_laws.py``); with zero error the command is ω_ref carried into the body frame.

    Parameters
    ----------
    R, R_ref : ndarray (..., 3, 3)
        The current and the reference attitude (body FLU → world ENU).
    w_ref : ndarray (..., 3)
        The reference body rates (rad/s, FLU).
    k_R : ndarray (3,) or (..., 3)
        Gains (1/s), roll, pitch, yaw.

    Returns
    -------
    ndarray (..., 3)
        ``ω_c`` (rad/s, FLU); finite for finite inputs.
    """
    R, R_ref = np.asarray(R, float), np.asarray(R_ref, float)
    RtRr = np.swapaxes(R, -1, -2) @ R_ref
    eR = 0.5 * vee(np.swapaxes(R_ref, -1, -2) @ R - RtRr)
    return np.einsum("...ij,...j->...i", RtRr, np.asarray(w_ref, float)) - np.asarray(k_R, float) * eR
