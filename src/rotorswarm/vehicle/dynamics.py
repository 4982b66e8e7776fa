"""Batched rigid-body dynamics of N multirotors, (2.1) in the Newton–Euler form (3.1).

For each vehicle (about its centre of mass, world frame z up, body frame z up):

    ẋ = v                                                     (3.1a)
    m v̇ = −m g e3 + R Σ_i F_i d_i + f_drag + b_F               (3.1b)
    Ṙ = R Q(ω)                                                 (3.1c)
    J ω̇ = −ω × Jω + Σ_i (p_i × F_i d_i + s_i c_Q,i Ω_i² d_i) + b_τ   (3.1d)
    Ω̇_i = (clip(η_i Ω_cmd,i, 0, Ω_max) − Ω_i) / τ_m            (first-order motor lag)

with rotor thrust ``F_i = c_T Ω_i²`` along the unit axis ``d_i`` (body z unless the airframe is
built crooked), rotor arm ``p_i`` measured from the centre of mass, motor efficiency ``η_i ≤ 1``
(the open-loop motors of a draining battery spin below their command), drag from the air-relative
velocity, external force ``b_F`` in the world frame and torque ``b_τ`` in the body frame.

The state of all vehicles is one ``(N, 18 + M)`` array: position, velocity, R (row-major), ω, Ω.
Integration is classical RK4 at a fixed step (default 1 ms) with R re-orthonormalised after each
step; inputs and disturbances are held constant across a call (zero-order hold).

The ground (beyond the thesis, whose vehicles never touch it in flight) is the plane z = ``ground_z``
under the centre of mass (landing gear not modelled): a step that ends below it puts the vehicle on it,
at rest (vertical velocity, horizontal velocity and body rates set to zero: an inelastic contact with
static friction; the attitude is kept), and a vehicle whose thrust lifts it leaves it. The downward speed
at each touchdown is recorded (:attr:`Multirotors.touchdown_speed`, :attr:`Multirotors.impact_speed`), so
that a crash is told from a landing; while a vehicle rests, its sensed acceleration is zero.
"""

from __future__ import annotations

import types
from dataclasses import dataclass

import numba as nb
import numpy as np

from rotorswarm.errors import ConfigError
from rotorswarm.vehicle.airframe import Airframe

GRAVITY = 9.81
IX, IV, IR, IW, IM = 0, 3, 6, 15, 18


@dataclass(frozen=True)
class PlantParameters:
    """Physical parameters of N vehicles as arrays (the truth, not the controller's model)."""

    mass: np.ndarray  # (N,)
    inertia: np.ndarray  # (N, 3, 3)
    inertia_inv: np.ndarray  # (N, 3, 3)
    arms: np.ndarray  # (N, M, 3) rotor hub positions relative to the centre of mass
    axes: np.ndarray  # (N, M, 3) unit thrust axes in the body frame
    c_T: np.ndarray  # (N, M)
    c_Q_signed: np.ndarray  # (N, M) spin * c_Q
    motor_tau: np.ndarray  # (N, M)
    omega_max: np.ndarray  # (N, M)
    efficiency: np.ndarray  # (N, M)
    drag_linear: np.ndarray  # (N, 3) body-frame linear drag
    drag_quadratic: np.ndarray  # (N,)
    gravity: float = GRAVITY

    @property
    def n(self) -> int:
        return len(self.mass)

    @property
    def n_rotors(self) -> int:
        return self.c_T.shape[1]

    @staticmethod
    def from_airframes(
        airframes: list[Airframe] | Airframe,
        n: int | None = None,
        com_offset: np.ndarray | None = None,
        thrust_tilt: np.ndarray | None = None,
        efficiency: np.ndarray | float = 1.0,
        gravity: float = GRAVITY,
    ) -> PlantParameters:
        """Stack airframes (all with the same rotor count) into plant parameters.

        ``com_offset`` (N, 3): centre of mass relative to the geometric centre, body frame (m).
        ``thrust_tilt`` (N, 2): roll and pitch (rad) by which every rotor axis leans in the body frame.
        ``efficiency``: scalar or (N,) or (N, M) ratio of actual to commanded rotor speed.
        """
        if isinstance(airframes, Airframe):
            airframes = [airframes] * (n or 1)
        n = len(airframes)
        m_rot = {af.n_rotors for af in airframes}
        if len(m_rot) != 1:
            raise ConfigError("airframes", f"a batch must share one rotor count, got {sorted(m_rot)}")
        M = m_rot.pop()
        com = np.zeros((n, 3)) if com_offset is None else np.broadcast_to(com_offset, (n, 3)).astype(float)
        tilt = np.zeros((n, 2)) if thrust_tilt is None else np.broadcast_to(thrust_tilt, (n, 2)).astype(float)
        arms = np.stack([af.rotor_positions for af in airframes]) - com[:, None, :]
        # Axis = Ry(pitch) Rx(roll) e3 in the body frame.
        r, p = tilt[:, 0], tilt[:, 1]
        axis = np.stack([np.sin(p) * np.cos(r), -np.sin(r), np.cos(p) * np.cos(r)], axis=1)
        axes = np.repeat(axis[:, None, :], M, axis=1)
        eff = np.broadcast_to(
            np.asarray(efficiency, float).reshape(-1, 1) if np.ndim(efficiency) == 1 else np.asarray(efficiency, float),
            (n, M),
        ).copy()
        if (eff <= 0).any() or (eff > 1.5).any():
            raise ConfigError("efficiency", "motor efficiency must lie in (0, 1.5]")
        J = np.stack([af.inertia for af in airframes])
        return PlantParameters(
            mass=np.array([af.mass for af in airframes]),
            inertia=J,
            inertia_inv=np.linalg.inv(J),
            arms=arms,
            axes=axes,
            c_T=np.stack([af.c_T for af in airframes]),
            c_Q_signed=np.stack([af.c_Q * af.spins for af in airframes]),
            motor_tau=np.stack([np.full(M, af.motor.time_constant) for af in airframes]),
            omega_max=np.stack([np.full(M, af.motor.omega_max) for af in airframes]),
            efficiency=eff,
            drag_linear=np.stack([af.drag_linear for af in airframes]),
            drag_quadratic=np.array([af.drag_quadratic for af in airframes]),
            gravity=gravity,
        )


def make_state(
    n: int,
    n_rotors: int,
    position: np.ndarray | None = None,
    velocity: np.ndarray | None = None,
    attitude: np.ndarray | None = None,
    angular_velocity: np.ndarray | None = None,
    rotor_speed: np.ndarray | float = 0.0,
) -> np.ndarray:
    """Stacked state array ``(N, 18 + M)``; rejects NaN and non-rotation attitudes by field name."""
    s = np.zeros((n, IM + n_rotors))
    R = np.broadcast_to(np.eye(3) if attitude is None else np.asarray(attitude, float), (n, 3, 3))
    for name, val, sl in (
        ("position", position, slice(IX, IX + 3)),
        ("velocity", velocity, slice(IV, IV + 3)),
        ("angular_velocity", angular_velocity, slice(IW, IW + 3)),
    ):
        if val is not None:
            arr = np.broadcast_to(np.asarray(val, float), (n, 3))
            _require_finite(name, arr)
            s[:, sl] = arr
    _require_finite("attitude", R)
    err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max()
    if err > 1e-6 or (np.linalg.det(R) < 0).any():
        raise ConfigError("attitude", f"must be a rotation matrix (orthogonality error {err:.2e})")
    s[:, IR : IR + 9] = R.reshape(n, 9)
    rs = np.broadcast_to(np.asarray(rotor_speed, float), (n, n_rotors))
    _require_finite("rotor_speed", rs)
    s[:, IM:] = rs
    return s


def _require_finite(name: str, arr: np.ndarray) -> None:
    if not np.isfinite(arr).all():
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise ConfigError(name, f"must be finite, got {arr[idx]} at index {idx}")


# The kernel integrates the vehicles in blocks of BLOCK, each block as a structure of arrays (one row per
# state component, one column per vehicle), so that every line of the right-hand side is a loop over the
# block's vehicles that the compiler turns into SIMD instructions (AVX2: four vehicles per instruction).
# Every vehicle sees exactly the operations of a one-vehicle-at-a-time loop, in the same order (no
# fast-math), so the results are the same bits; 1,000 hexarotors took 0.12–0.24 µs of CPU per vehicle and
# step instead of 0.39–0.57 (same run, loaded machine; benchmarks/bench_formation.py).
#
# error_model="numpy": divisions follow IEEE (the divisors here, masses and motor time constants, are
# validated positive) instead of testing for zero to raise ZeroDivisionError; the same results, and
# faster (0.41 instead of 0.98 µs per vehicle and step with the one-vehicle loop).
# The block's arrays have BLOCK columns whatever the number of vehicles in it: with a width known when
# compiling, the loops vectorise (with the width a run-time number they did not: no speed-up at all).
BLOCK = 32  # vehicles per block: its arrays (about 60 rows of 32 float64) stay in the L1 cache


@nb.njit(cache=True, inline="always", error_model="numpy")
def _deriv(s, ds, n, M, P):
    # ds[:, :n] = f(s[:, :n]), (3.1) for the n vehicles of a block; P: the block's inputs and parameters.
    target, mtau, cT, cQs, axes, arms, wind, dlin, dquad, mass, f_ext, tau_ext, g, J, Jinv, fb = P
    for b in range(n):
        for r in range(6):
            fb[r, b] = 0.0
    # Rotor thrusts and torques, body frame (3.1b, 3.1d), and the motor lag.
    for k in range(M):
        for b in range(n):
            om = s[IM + k, b]
            om2 = om * om
            F = cT[k, b] * om2
            Q = cQs[k, b] * om2
            ax, ay, az = axes[k, 0, b], axes[k, 1, b], axes[k, 2, b]
            px, py, pz = arms[k, 0, b], arms[k, 1, b], arms[k, 2, b]
            fx, fy, fz = F * ax, F * ay, F * az
            fb[0, b] += fx
            fb[1, b] += fy
            fb[2, b] += fz
            fb[3, b] += py * fz - pz * fy + Q * ax
            fb[4, b] += pz * fx - px * fz + Q * ay
            fb[5, b] += px * fy - py * fx + Q * az
            ds[IM + k, b] = (target[k, b] - om) / mtau[k, b]
    for b in range(n):
        # Rotation matrix, row-major.
        r00, r01, r02 = s[6, b], s[7, b], s[8, b]
        r10, r11, r12 = s[9, b], s[10, b], s[11, b]
        r20, r21, r22 = s[12, b], s[13, b], s[14, b]
        wx, wy, wz = s[15, b], s[16, b], s[17, b]
        fbx, fby, fbz = fb[0, b], fb[1, b], fb[2, b]
        # Drag from the air-relative velocity, expressed in the body frame.
        vrx = s[3, b] - wind[0, b]
        vry = s[4, b] - wind[1, b]
        vrz = s[5, b] - wind[2, b]
        vbx = r00 * vrx + r10 * vry + r20 * vrz
        vby = r01 * vrx + r11 * vry + r21 * vrz
        vbz = r02 * vrx + r12 * vry + r22 * vrz
        sp = np.sqrt(vbx * vbx + vby * vby + vbz * vbz)
        fbx -= (dlin[0, b] + dquad[b] * sp) * vbx
        fby -= (dlin[1, b] + dquad[b] * sp) * vby
        fbz -= (dlin[2, b] + dquad[b] * sp) * vbz
        m = mass[b]
        ds[0, b] = s[3, b]
        ds[1, b] = s[4, b]
        ds[2, b] = s[5, b]
        ds[3, b] = (r00 * fbx + r01 * fby + r02 * fbz + f_ext[0, b]) / m
        ds[4, b] = (r10 * fbx + r11 * fby + r12 * fbz + f_ext[1, b]) / m
        ds[5, b] = (r20 * fbx + r21 * fby + r22 * fbz + f_ext[2, b]) / m - g
        # Rdot = R hat(w): column j of R hat(w) is R times column j of hat(w).
        ds[6, b] = r01 * wz - r02 * wy
        ds[7, b] = r02 * wx - r00 * wz
        ds[8, b] = r00 * wy - r01 * wx
        ds[9, b] = r11 * wz - r12 * wy
        ds[10, b] = r12 * wx - r10 * wz
        ds[11, b] = r10 * wy - r11 * wx
        ds[12, b] = r21 * wz - r22 * wy
        ds[13, b] = r22 * wx - r20 * wz
        ds[14, b] = r20 * wy - r21 * wx
        # J wdot = tau - w x Jw + tau_ext (J, J⁻¹ row-major in rows 0..8)
        Jwx = J[0, b] * wx + J[1, b] * wy + J[2, b] * wz
        Jwy = J[3, b] * wx + J[4, b] * wy + J[5, b] * wz
        Jwz = J[6, b] * wx + J[7, b] * wy + J[8, b] * wz
        nx = fb[3, b] + tau_ext[0, b] - (wy * Jwz - wz * Jwy)
        ny = fb[4, b] + tau_ext[1, b] - (wz * Jwx - wx * Jwz)
        nz = fb[5, b] + tau_ext[2, b] - (wx * Jwy - wy * Jwx)
        ds[15, b] = Jinv[0, b] * nx + Jinv[1, b] * ny + Jinv[2, b] * nz
        ds[16, b] = Jinv[3, b] * nx + Jinv[4, b] * ny + Jinv[5, b] * nz
        ds[17, b] = Jinv[6, b] * nx + Jinv[7, b] * ny + Jinv[8, b] * nz


@nb.njit(cache=True, inline="always")
def _orthonormalize(s, n):
    # One Newton step of the polar decomposition, R <- R (3I - RᵀR)/2 (quadratically convergent).
    for b in range(n):
        a0, a1, a2 = s[6, b], s[7, b], s[8, b]
        b0, b1, b2 = s[9, b], s[10, b], s[11, b]
        c0, c1, c2 = s[12, b], s[13, b], s[14, b]
        # A = 1.5 I - 0.5 RᵀR (symmetric)
        m00 = 1.5 - 0.5 * (a0 * a0 + b0 * b0 + c0 * c0)
        m11 = 1.5 - 0.5 * (a1 * a1 + b1 * b1 + c1 * c1)
        m22 = 1.5 - 0.5 * (a2 * a2 + b2 * b2 + c2 * c2)
        m01 = -0.5 * (a0 * a1 + b0 * b1 + c0 * c1)
        m02 = -0.5 * (a0 * a2 + b0 * b2 + c0 * c2)
        m12 = -0.5 * (a1 * a2 + b1 * b2 + c1 * c2)
        s[6, b] = a0 * m00 + a1 * m01 + a2 * m02
        s[7, b] = a0 * m01 + a1 * m11 + a2 * m12
        s[8, b] = a0 * m02 + a1 * m12 + a2 * m22
        s[9, b] = b0 * m00 + b1 * m01 + b2 * m02
        s[10, b] = b0 * m01 + b1 * m11 + b2 * m12
        s[11, b] = b0 * m02 + b1 * m12 + b2 * m22
        s[12, b] = c0 * m00 + c1 * m01 + c2 * m02
        s[13, b] = c0 * m01 + c1 * m11 + c2 * m12
        s[14, b] = c0 * m02 + c1 * m12 + c2 * m22


@nb.njit(cache=True, inline="always")
def _axpy(out, s, h, k, D, n):
    # out = s + h k over the block (one RK4 stage's argument)
    for d in range(D):
        for b in range(n):
            out[d, b] = s[d, b] + h * k[d, b]


@nb.njit(cache=True, inline="always", error_model="numpy")
def _integrate_block(
    i0, n, state, omega_cmd, f_ext, tau_ext, wind, dt, n_steps, mass, J, Jinv, arms, axes, cT, cQs, mtau, wmax,
    eff, dlin, dquad, g, acc, ground_z, contact, impact,
):  # fmt: skip
    # Vehicles i0 … i0 + n − 1: gather them as columns, integrate n_steps, scatter back.
    D = state.shape[1]
    M = D - IM
    s, tmp = np.empty((D, BLOCK)), np.empty((D, BLOCK))
    K = np.empty((4, D, BLOCK))
    k1 = K[0]
    target, mt, cTb, cQb = np.empty((M, BLOCK)), np.empty((M, BLOCK)), np.empty((M, BLOCK)), np.empty((M, BLOCK))
    axb, arb = np.empty((M, 3, BLOCK)), np.empty((M, 3, BLOCK))
    wb, dl, fe, te = np.empty((3, BLOCK)), np.empty((3, BLOCK)), np.empty((3, BLOCK)), np.empty((3, BLOCK))
    Jb, Jib = np.empty((9, BLOCK)), np.empty((9, BLOCK))
    dq, mb, fb = np.empty(BLOCK), np.empty(BLOCK), np.empty((6, BLOCK))
    for b in range(n):
        i = i0 + b
        for d in range(D):
            s[d, b] = state[i, d]
        for k in range(M):
            t = eff[i, k] * omega_cmd[i, k]  # the motors' target speed, held over the call
            if t < 0.0:
                t = 0.0
            elif t > wmax[i, k]:
                t = wmax[i, k]
            target[k, b] = t
            mt[k, b] = mtau[i, k]
            cTb[k, b] = cT[i, k]
            cQb[k, b] = cQs[i, k]
            for j in range(3):
                axb[k, j, b] = axes[i, k, j]
                arb[k, j, b] = arms[i, k, j]
        for j in range(3):
            wb[j, b] = wind[i, j]
            dl[j, b] = dlin[i, j]
            fe[j, b] = f_ext[i, j]
            te[j, b] = tau_ext[i, j]
            for c in range(3):
                Jb[3 * j + c, b] = J[i, j, c]
                Jib[3 * j + c, b] = Jinv[i, j, c]
        dq[b] = dquad[i]
        mb[b] = mass[i]
    P = (target, mt, cTb, cQb, axb, arb, wb, dl, dq, mb, fe, te, g, Jb, Jib, fb)
    for _ in range(n_steps):
        for st in range(4):  # the four stages of RK4: k_st = f(s + c_st dt k_(st-1))
            _deriv(s if st == 0 else tmp, K[st], n, M, P)
            if st < 3:
                _axpy(tmp, s, (0.5 if st < 2 else 1.0) * dt, K[st], D, n)
        for d in range(D):
            for b in range(n):
                s[d, b] += dt / 6.0 * (K[0, d, b] + 2.0 * K[1, d, b] + 2.0 * K[2, d, b] + K[3, d, b])
        _orthonormalize(s, n)
        for b in range(n):
            i = i0 + b
            if s[2, b] < ground_z:  # on the ground: at rest on it (inelastic contact, static friction)
                if contact[i] == 0:
                    contact[i] = 1
                    if -s[5, b] > impact[i]:
                        impact[i] = -s[5, b]
                s[2, b] = ground_z
                for d in (3, 4, 5, 15, 16, 17):
                    s[d, b] = 0.0
            elif s[2, b] > ground_z:
                contact[i] = 0
    # Acceleration at the end state (what an accelerometer would see, plus gravity).
    _deriv(s, k1, n, M, P)
    for b in range(n):
        i = i0 + b
        resting = contact[i] == 1 and k1[5, b] <= 0.0  # the ground holds it: no acceleration
        for d in range(3):
            acc[i, d] = 0.0 if resting else k1[3 + d, b]  # linear acceleration, world frame
            acc[i, 3 + d] = 0.0 if resting else k1[15 + d, b]  # angular acceleration, body frame
        for d in range(D):
            state[i, d] = s[d, b]


def _integrate_py(
    state, omega_cmd, f_ext, tau_ext, wind, dt, n_steps, mass, J, Jinv, arms, axes, cT, cQs, mtau, wmax, eff,
    dlin, dquad, g, acc, ground_z, contact, impact,
):  # fmt: skip
    N = state.shape[0]
    for blk in nb.prange((N + BLOCK - 1) // BLOCK):  # a plain range when compiled without parallel=True
        i0 = blk * BLOCK
        _integrate_block(
            i0, min(BLOCK, N - i0), state, omega_cmd, f_ext, tau_ext, wind, dt, n_steps, mass, J, Jinv, arms,
            axes, cT, cQs, mtau, wmax, eff, dlin, dquad, g, acc, ground_z, contact, impact,
        )  # fmt: skip


def _compile(parallel: bool):
    # Two compiled variants of one kernel; distinct names keep numba's on-disk caches apart.
    fn = types.FunctionType(
        _integrate_py.__code__,
        _integrate_py.__globals__,
        "_integrate_parallel" if parallel else "_integrate_serial",
    )
    fn.__qualname__ = fn.__name__
    return nb.njit(cache=True, parallel=parallel, error_model="numpy")(fn)


_integrate_serial = _compile(False)
_integrate_parallel = _compile(True)
# The threaded kernel (one block of vehicles per iteration, split statically over the cores) is used only when a
# plant asks for it (``Multirotors.parallel``). On the shared 2-core machine the serial kernel was faster
# at every swarm size: a static split waits for the slowest core, and the idle OpenMP workers spin
# against the main thread's controllers (whole-swarm simulation of 1,000 UAVs, alternating runs: 0.49x and
# 0.52x real time threaded, 1.11x and 1.28x serial; benchmarks/bench_formation.py, docs/benchmarks.md).
PARALLEL_MIN_VEHICLES = 64


class Multirotors:
    """N multirotors integrated together: the plant of the simulator.

    ``step(omega_cmd, n_steps)`` advances every vehicle by ``n_steps × dt`` with the rotor speed
    commands and the disturbances (``f_ext``, ``tau_ext``, ``wind``) held constant.

    Parameters
    ----------
    params : PlantParameters
        The vehicles' physical parameters (:meth:`PlantParameters.from_airframes`).
    state : ndarray, shape (N, 18 + M)
        The initial state (:func:`make_state`): position, velocity, R (row-major), ω, rotor speeds.
    dt : float
        The integration step (s).

    Attributes
    ----------
    f_ext, tau_ext : ndarray, shape (N, 3)
        External force (N, world frame) and torque (N m, body frame), set by the disturbances.
    wind : ndarray, shape (N, 3)
        Wind velocity (m/s), world frame.
    efficiency : ndarray, shape (N, M)
        Motor efficiency η (1 with a full battery).
    time : float
        Simulation time (s).
    parallel : bool
        Integrate on all cores (numba threads) when there are at least ``PARALLEL_MIN_VEHICLES`` vehicles;
        off by default (see ``PARALLEL_MIN_VEHICLES``). The results are the same either way.
    ground_z : float
        Height of the ground plane (m); ``-inf`` for none. Default 0.
    on_ground : ndarray of bool, shape (N,)
        Whether each vehicle rests on the ground.
    touchdown_speed : ndarray, shape (N,)
        Downward speed (m/s) at each vehicle's last touchdown; NaN if it has not touched the ground.
    impact_speed : ndarray, shape (N,)
        The largest downward speed at a touchdown so far (m/s); 0 if none.
    touchdowns : ndarray of int, shape (N,)
        How many times each vehicle has touched down.
    """

    parallel: bool = False

    def __init__(self, params: PlantParameters, state: np.ndarray, dt: float = 1e-3) -> None:
        if not dt > 0:
            raise ConfigError("dt", f"must be > 0, got {dt}")
        if state.shape != (params.n, IM + params.n_rotors):
            raise ConfigError("state", f"shape {state.shape} does not match {params.n} vehicles")
        self.params = params
        self.state = np.ascontiguousarray(state, dtype=float)
        self.dt = float(dt)
        n = params.n
        self.f_ext = np.zeros((n, 3))
        self.tau_ext = np.zeros((n, 3))
        self.wind = np.zeros((n, 3))
        self._accelerations = np.zeros((n, 6))
        self._accelerations[:, 2] = -params.gravity
        self.efficiency = params.efficiency.copy()
        self.time = 0.0
        self.steps = 0
        self.ground_z = 0.0
        self._contact = (self.state[:, IX + 2] <= self.ground_z).astype(np.int8)  # starting on it
        self.touchdown_speed = np.full(n, np.nan)
        self.impact_speed = np.zeros(n)
        self.touchdowns = np.zeros(n, dtype=int)
        self._impact = np.zeros(n)

    @property
    def n(self) -> int:
        """The number of vehicles N."""
        return self.params.n

    @property
    def position(self) -> np.ndarray:
        """Positions ``(N, 3)`` (m), world frame (a view of the state)."""
        return self.state[:, IX : IX + 3]

    @property
    def velocity(self) -> np.ndarray:
        """Velocities ``(N, 3)`` (m/s), world frame."""
        return self.state[:, IV : IV + 3]

    @property
    def attitude(self) -> np.ndarray:
        """Rotation matrices ``(N, 3, 3)``, body to world."""
        return self.state[:, IR : IR + 9].reshape(-1, 3, 3)

    @property
    def angular_velocity(self) -> np.ndarray:
        """Body angular velocities ``(N, 3)`` (rad/s)."""
        return self.state[:, IW : IW + 3]

    @property
    def acceleration(self) -> np.ndarray:
        """World-frame linear acceleration at the current state and inputs (what an IMU senses + g)."""
        return self._accelerations[:, :3]

    @property
    def angular_acceleration(self) -> np.ndarray:
        """Body-frame angular acceleration at the current state and inputs."""
        return self._accelerations[:, 3:]

    @property
    def on_ground(self) -> np.ndarray:
        """Whether each vehicle rests on the ground ``(N,)``."""
        return self._contact.astype(bool)

    @property
    def rotor_speed(self) -> np.ndarray:
        """Rotor speeds ``(N, M)`` (rad/s)."""
        return self.state[:, IM:]

    def step(self, omega_cmd: np.ndarray, n_steps: int = 1) -> None:
        """Advance ``n_steps`` steps of ``dt`` with rotor speed commands ``omega_cmd`` ``(N, M)`` (rad/s) held."""
        p = self.params
        cmd = omega_cmd
        if not (
            isinstance(cmd, np.ndarray)
            and cmd.shape == (p.n, p.n_rotors)
            and cmd.flags.c_contiguous
            and cmd.dtype == np.float64
        ):
            cmd = np.ascontiguousarray(np.broadcast_to(omega_cmd, (p.n, p.n_rotors)), dtype=float)
        if not np.isfinite(cmd).all():
            raise ConfigError("omega_cmd", "rotor speed command contains NaN or inf")
        kernel = _integrate_parallel if self.parallel and p.n >= PARALLEL_MIN_VEHICLES else _integrate_serial
        self._impact[:] = -1.0
        kernel(
            self.state,
            cmd,
            self.f_ext,
            self.tau_ext,
            self.wind,
            self.dt,
            int(n_steps),
            p.mass,
            p.inertia,
            p.inertia_inv,
            p.arms,
            p.axes,
            p.c_T,
            p.c_Q_signed,
            p.motor_tau,
            p.omega_max,
            self.efficiency,
            p.drag_linear,
            p.drag_quadratic,
            p.gravity,
            self._accelerations,
            float(self.ground_z),
            self._contact,
            self._impact,
        )
        down = self._impact >= 0.0  # touched down during this call (possibly after lifting off in it)
        if down.any():
            self.touchdown_speed[down] = self._impact[down]
            self.impact_speed[down] = np.maximum(self.impact_speed[down], self._impact[down])
            self.touchdowns[down] += 1
        self.steps += int(n_steps)
        self.time = self.steps * self.dt


def derivative_reference(
    state: np.ndarray,
    params: PlantParameters,
    omega_cmd: np.ndarray,
    f_ext: np.ndarray,
    tau_ext: np.ndarray,
    wind: np.ndarray,
) -> np.ndarray:
    """The same right-hand side as the compiled kernel, written with numpy for cross-checking."""
    n = state.shape[0]
    v = state[:, 3:6]
    R = state[:, 6:15].reshape(n, 3, 3)
    w = state[:, 15:18]
    om = state[:, 18:]
    F = params.c_T * om**2
    Fvec = F[:, :, None] * params.axes
    Q = params.c_Q_signed * om**2
    fb = Fvec.sum(axis=1)
    tb = np.cross(params.arms, Fvec).sum(axis=1) + (Q[:, :, None] * params.axes).sum(axis=1)
    vb = np.einsum("nji,nj->ni", R, v - wind)
    sp = np.linalg.norm(vb, axis=1, keepdims=True)
    fb = fb - (params.drag_linear + params.drag_quadratic[:, None] * sp) * vb
    acc = (np.einsum("nij,nj->ni", R, fb) + f_ext) / params.mass[:, None]
    acc[:, 2] -= params.gravity
    from rotorswarm.geometry import hat

    dR = R @ hat(w)
    Jw = np.einsum("nij,nj->ni", params.inertia, w)
    dw = np.einsum("nij,nj->ni", params.inertia_inv, tb + tau_ext - np.cross(w, Jw))
    target = np.clip(params.efficiency * omega_cmd, 0.0, params.omega_max)
    dom = (target - om) / params.motor_tau
    return np.concatenate([v, acc, dR.reshape(n, 9), dw, dom], axis=1)
