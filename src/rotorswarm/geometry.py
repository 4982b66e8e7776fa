"""Geometry on SO(3): hat/vee, rotations, Euler angles, and attitude references.

Every function accepts arrays with arbitrary leading (batch) dimensions: a vector is ``(..., 3)`` and a
rotation matrix ``(..., 3, 3)``. Rotation matrices map body to world; Euler angles are Z-Y-X
(yaw, pitch, roll) as in (2.6) and appear only at the edges (configuration, plots).
"""

from __future__ import annotations

import numba as nb
import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

E3 = np.array([0.0, 0.0, 1.0])


# Small fixed-size kernels as compiled generalized ufuncs: they broadcast over any leading (batch)
# dimensions as numpy does, at about 1-2 µs a call for a handful of vehicles (numpy's indexing took ~7).
@nb.guvectorize(["void(f8[:], f8[:], f8[:])"], "(n),(n)->(n)", cache=True)
def _cross(a, b, out):  # pragma: no cover - compiled
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@nb.guvectorize(["void(f8[:], f8[:, :])"], "(n)->(n,n)", cache=True)
def _hat(v, out):  # pragma: no cover - compiled
    out[0, 0], out[0, 1], out[0, 2] = 0.0, -v[2], v[1]
    out[1, 0], out[1, 1], out[1, 2] = v[2], 0.0, -v[0]
    out[2, 0], out[2, 1], out[2, 2] = -v[1], v[0], 0.0


@nb.guvectorize(["void(f8[:, :], f8[:])"], "(n,n)->(n)", cache=True)
def _vee(m, out):  # pragma: no cover - compiled
    out[0] = 0.5 * (m[2, 1] - m[1, 2])
    out[1] = 0.5 * (m[0, 2] - m[2, 0])
    out[2] = 0.5 * (m[1, 0] - m[0, 1])


def _three(x: ArrayLike, what: str, matrix: bool = False) -> Array:
    x = np.asarray(x, dtype=float)
    if x.shape[-1:] != (3,) or (matrix and x.shape[-2:] != (3, 3)):
        raise ValueError(f"{what}: expected shape (..., 3{', 3' if matrix else ''}), got {x.shape}")
    return x


def cross(a: ArrayLike, b: ArrayLike) -> Array:
    """Cross product over the last axis (a lean replacement for :func:`numpy.cross` on small batches)."""
    return _cross(_three(a, "cross"), _three(b, "cross"))


def saturate(v: ArrayLike, bound: ArrayLike) -> Array:
    """``v`` scaled down, along the last axis, to a norm of at most ``bound`` (a scalar, or one bound per
    vector broadcast over the leading dimensions); vectors within the bound are returned as they are."""
    v = np.asarray(v, dtype=float)
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return v * np.minimum(1.0, np.asarray(bound, dtype=float)[..., None] / np.maximum(norm, 1e-12))


def hat(v: ArrayLike) -> Array:
    """Skew-symmetric matrix ``Q(v)`` of (3.2), so that ``hat(a) @ b == cross(a, b)``.

    Erratum 1: the matrix printed at (2.24) has a wrong last row; this is (3.2).
    """
    return _hat(_three(v, "hat"))


def vee(m: ArrayLike) -> Array:
    """Inverse of :func:`hat` (``Q⁻¹``); takes the skew part of ``m`` if it is not exactly skew."""
    return _vee(_three(m, "vee", matrix=True))


def rot_x(angle: ArrayLike) -> Array:
    """Rotation by ``angle`` (rad) about x."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rot_y(angle: ArrayLike) -> Array:
    """Rotation by ``angle`` (rad) about y."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rot_z(angle: ArrayLike) -> Array:
    """Rotation by ``angle`` (rad) about z."""
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def euler_to_rotation(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> Array:
    """Z-Y-X Euler angles (rad) to a rotation matrix, (2.6): ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def rotation_to_euler(R: ArrayLike) -> Array:
    """Rotation matrix to Z-Y-X Euler angles ``(..., 3)`` = (roll, pitch, yaw) in rad, inverse of (2.6)."""
    R = np.asarray(R, dtype=float)
    pitch = -np.arcsin(np.clip(R[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def yaw_of(R: ArrayLike) -> Array:
    """Heading angle (rad) of the body x axis projected on the horizontal plane."""
    R = np.asarray(R, dtype=float)
    return np.arctan2(R[..., 1, 0], R[..., 0, 0])


def tilt_angle(R: ArrayLike) -> Array:
    """Angle (rad) between the body z axis and the world z axis."""
    R = np.asarray(R, dtype=float)
    return np.arccos(np.clip(R[..., 2, 2], -1.0, 1.0))


@nb.njit(cache=True)
def rodrigues(x: float, y: float, z: float, out: Array) -> None:  # pragma: no cover - compiled
    """Write ``exp(hat((x, y, z)))`` into the ``(3, 3)`` array ``out``: the compiled core of
    :func:`expm_so3`, callable from other compiled kernels (the attitude filter's)."""
    th2 = x * x + y * y + z * z
    if th2 < 1e-12:
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        th = np.sqrt(th2)
        a = np.sin(th) / th
        b = (1.0 - np.cos(th)) / th2
    # I + a K + b K², K = hat(phi), K² = phi phiᵀ − θ² I.
    out[0, 0] = 1.0 + b * (x * x - th2)
    out[0, 1] = -a * z + b * x * y
    out[0, 2] = a * y + b * x * z
    out[1, 0] = a * z + b * x * y
    out[1, 1] = 1.0 + b * (y * y - th2)
    out[1, 2] = -a * x + b * y * z
    out[2, 0] = -a * y + b * x * z
    out[2, 1] = a * x + b * y * z
    out[2, 2] = 1.0 + b * (z * z - th2)


@nb.guvectorize(["void(f8[:], f8[:, :])"], "(n)->(n,n)", cache=True)
def _expm(phi, out):  # pragma: no cover - compiled
    rodrigues(phi[0], phi[1], phi[2], out)


def expm_so3(phi: ArrayLike) -> Array:
    """Exponential map ``exp(hat(phi))`` by Rodrigues' formula (stable near zero).

    ``exp(K) = I + (sin θ/θ) K + ((1 − cos θ)/θ²) K²`` with ``K = hat(phi)``, ``θ = ‖phi‖`` and
    ``K² = phi phiᵀ − θ² I``; below θ² = 1e-12 the coefficients are their Taylor series. Compiled: the
    sensing chain calls it several times per sample.
    """
    return _expm(_three(phi, "expm_so3"))


def rotation_angle(R: ArrayLike) -> Array:
    """Angle (rad, in [0, π]) of a rotation matrix, e.g. of the attitude error ``R_refᵀ R``."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))


def project_to_so3(M: ArrayLike) -> Array:
    """Closest rotation matrix to ``M`` in the Frobenius norm (polar decomposition by SVD)."""
    M = np.asarray(M, dtype=float)
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def reorthonormalize(R: Array) -> Array:
    """One Newton step towards the nearest rotation, ``R (3I − RᵀR)/2``: cheap upkeep of a nearly
    orthonormal matrix (error squared at each step)."""
    return 1.5 * R - 0.5 * R @ (np.swapaxes(R, -1, -2) @ R)


# Small 3-vector helpers on tuples for the compiled kernels below.
@nb.njit(cache=True, inline="always")
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@nb.njit(cache=True, inline="always")
def _cr(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@nb.njit(cache=True, inline="always")
def _lin(ca, a, cb, b):
    return (ca * a[0] + cb * b[0], ca * a[1] + cb * b[1], ca * a[2] + cb * b[2])


@nb.njit(cache=True, inline="always")
def _unit_derivs(u, du, ddu):
    # b = u/n, ḃ = (u̇ − b(b·u̇))/n, b̈ = (ü − b(b·ü) − 2ḃ(b·u̇) − b(ḃ·u̇))/n
    n = np.sqrt(_dot(u, u))
    b = (u[0] / n, u[1] / n, u[2] / n)
    bdu = _dot(b, du)
    db = _lin(1.0 / n, du, -bdu / n, b)
    bddu = _dot(b, ddu)
    dbdu = _dot(db, du)
    t = _lin(1.0, ddu, -(bddu + dbdu), b)
    ddb = _lin(1.0 / n, t, -2.0 * bdu / n, db)
    return b, db, ddb


@nb.njit(cache=True)
def _attitude_kernel(f, df, ddf, yaw, dyaw, ddyaw, R, W, dW):
    for i in range(f.shape[0]):
        b3, db3, ddb3 = _unit_derivs(
            (f[i, 0], f[i, 1], f[i, 2]), (df[i, 0], df[i, 1], df[i, 2]), (ddf[i, 0], ddf[i, 1], ddf[i, 2])
        )
        cy, sy = np.cos(yaw[i]), np.sin(yaw[i])
        c = (cy, sy, 0.0)
        cp = (-sy, cy, 0.0)
        dc = _lin(dyaw[i], cp, 0.0, cp)
        ddc = _lin(ddyaw[i], cp, -dyaw[i] * dyaw[i], c)
        u = _cr(b3, c)
        du = _lin(1.0, _cr(db3, c), 1.0, _cr(b3, dc))
        ddu = _lin(1.0, _lin(1.0, _cr(ddb3, c), 2.0, _cr(db3, dc)), 1.0, _cr(b3, ddc))
        b2, db2, ddb2 = _unit_derivs(u, du, ddu)
        b1 = _cr(b2, b3)
        db1 = _lin(1.0, _cr(db2, b3), 1.0, _cr(b2, db3))
        ddb1 = _lin(1.0, _lin(1.0, _cr(ddb2, b3), 2.0, _cr(db2, db3)), 1.0, _cr(b2, ddb3))
        for r in range(3):
            R[i, r, 0], R[i, r, 1], R[i, r, 2] = b1[r], b2[r], b3[r]
        # Ω = vee(RᵀṘ): Ω₁ = b3·ḃ2, Ω₂ = b1·ḃ3, Ω₃ = b2·ḃ1.
        w1, w2, w3 = _dot(b3, db2), _dot(b1, db3), _dot(b2, db1)
        W[i, 0], W[i, 1], W[i, 2] = w1, w2, w3
        # Ω̇ = vee(RᵀR̈ − hat(Ω)²); hat(Ω)² is symmetric, so only the skew part of RᵀR̈ remains.
        dW[i, 0] = 0.5 * (_dot(b3, ddb2) - _dot(b2, ddb3))
        dW[i, 1] = 0.5 * (_dot(b1, ddb3) - _dot(b3, ddb1))
        dW[i, 2] = 0.5 * (_dot(b2, ddb1) - _dot(b1, ddb2))


def attitude_from_thrust_and_yaw(
    f: Array,
    df: Array,
    ddf: Array,
    yaw: Array,
    dyaw: Array | None = None,
    ddyaw: Array | None = None,
) -> tuple[Array, Array, Array]:
    """Reference attitude whose z axis is along ``f`` with heading ``yaw``, and its Ω and Ω̇.

    This is the construction of GeoTrack (2.17)–(2.19) written for z up: ``b3 = f/‖f‖``,
    ``b2 = b3 × c / ‖b3 × c‖`` with ``c = (cos ψ, sin ψ, 0)``, ``b1 = b2 × b3``, so ``det R = +1``.
    Derivatives are analytic, from those of ``f`` and ψ via the derivative of a normalised vector
    (``b = u/‖u‖``: ``ḃ = (I − bbᵀ)u̇/‖u‖``, and once more for b̈):
    ``Ω = vee(Rᵀ Ṙ)`` and ``Ω̇ = vee(Rᵀ R̈ − hat(Ω)²)``. Compiled (one vehicle costs a few µs).

    Returns ``(R, Omega, dOmega)`` with shapes ``(..., 3, 3)``, ``(..., 3)``, ``(..., 3)``.
    """
    f = np.asarray(f, dtype=float)
    lead = f.shape[:-1]
    n = int(np.prod(lead)) if lead else 1

    def vec(a: ArrayLike) -> Array:
        a = np.asarray(a, dtype=float)
        if a.shape != (*lead, 3):
            a = np.broadcast_to(a, (*lead, 3))
        return np.ascontiguousarray(a).reshape(n, 3)

    def scalar(a: ArrayLike) -> Array:
        a = np.asarray(a, dtype=float)
        if a.shape != lead:
            a = np.broadcast_to(a, lead)
        return np.ascontiguousarray(a).reshape(n)

    z = np.zeros(lead)
    R = np.empty((n, 3, 3))
    W = np.empty((n, 3))
    dW = np.empty((n, 3))
    _attitude_kernel(
        vec(f),
        vec(df),
        vec(ddf),
        scalar(yaw),
        scalar(z if dyaw is None else dyaw),
        scalar(z if ddyaw is None else ddyaw),
        R,
        W,
        dW,
    )
    return R.reshape(*lead, 3, 3), W.reshape(*lead, 3), dW.reshape(*lead, 3)


def gram_schmidt_reference(r3: Array, R: Array) -> Array:
    """Reference attitude by Gram–Schmidt (3.8)–(3.9) with erratum 2 applied.

    ``r3`` is the desired body z axis (unit, ``(..., 3)``); the second column comes from the current
    attitude's second column made orthogonal to ``r3``, and ``r1 = r2 × r3`` so that ``det R_ref = +1``.
    The current heading is kept; yaw is steered separately by a yaw-rate reference.
    """
    r2c = R[..., :, 1]
    r2p = r2c - np.sum(r2c * r3, axis=-1, keepdims=True) * r3
    n2 = np.linalg.norm(r2p, axis=-1, keepdims=True)
    # If r3 is (anti)parallel to the current r2, fall back to the current r1 to define the heading.
    r1c = R[..., :, 0]
    alt = cross(r3, r1c)
    r2p = np.where(n2 > 1e-6, r2p, alt)
    r2 = r2p / np.linalg.norm(r2p, axis=-1, keepdims=True)
    r1 = cross(r2, r3)
    return np.stack([r1, r2, r3], axis=-1)
