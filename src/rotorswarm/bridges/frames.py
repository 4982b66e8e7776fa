"""Frames at the edges: rotorswarm's ENU world / FLU body ↔ the NED world / FRD body of autopilots.

rotorswarm is z up inside (world ENU-like: x, y horizontal, z up; body FLU: x forward, y left, z up)
and keeps attitudes as rotation matrices ``R`` (body → world). Flight controllers and MAVLink speak
NED world (x north, y east, z down) and FRD body (x forward, y right, z down), and quaternions in one of
two orders. Every bridge converts here, and only here.

Conventions (rotation matrices inside, quaternions only at the edge):

    v_NED = T v_ENU,   T = [[0, 1, 0], [1, 0, 0], [0, 0, −1]]          (x ↔ y, z negated; T = Tᵀ = T⁻¹)
    v_FRD = B v_FLU,   B = diag(1, −1, −1)                           (B = Bᵀ = B⁻¹)
    R_NED←FRD = T R_ENU←FLU B

so a rotation about world z by ψ (yaw, counter-clockwise seen from above, ENU) is a heading of
π/2 − ψ in NED (clockwise from north). Quaternions are Hamilton, unit, and map body to world
(``R(q) v`` rotates a body vector into the world); ``wxyz`` is scalar first (MAVLink, Betaflight's
``fdm_packet``), ``xyzw`` scalar last (ROS, SciPy).

Thrust: a collective thrust ``T`` (N) ↔ a normalised thrust ``u ∈ [0, 1]``, the fraction of the
vehicle's maximum (what MAVLink's SET_ATTITUDE_TARGET carries), and ↔ a motor command ``m ∈ [0, 1]``
(rotor speed ``Ω = Ω_max m``, thrust ``c_T Ω²`` per rotor, what Betaflight's mixer outputs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rotorswarm.errors import ConfigError

ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""``T``: world ENU → world NED (its own inverse)."""
FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])
"""``B``: body FLU → body FRD (its own inverse)."""


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """A world vector (…, 3) from ENU (rotorswarm) to NED: ``(y, x, −z)``."""
    v = np.asarray(v, float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def ned_to_enu(v: np.ndarray) -> np.ndarray:
    """A world vector (…, 3) from NED to ENU (the same swap: ``T`` is its own inverse)."""
    return enu_to_ned(v)


def flu_to_frd(v: np.ndarray) -> np.ndarray:
    """A body vector (…, 3) from FLU (rotorswarm) to FRD: ``(x, −y, −z)``; also angular velocities."""
    v = np.asarray(v, float)
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


def frd_to_flu(v: np.ndarray) -> np.ndarray:
    """A body vector (…, 3) from FRD to FLU (``B`` is its own inverse)."""
    return flu_to_frd(v)


def rotation_to_ned_frd(R: np.ndarray) -> np.ndarray:
    """``R_NED←FRD = T R B`` from rotorswarm's ``R_ENU←FLU`` (…, 3, 3)."""
    return ENU_TO_NED @ np.asarray(R, float) @ FLU_TO_FRD


def rotation_from_ned_frd(R: np.ndarray) -> np.ndarray:
    """``R_ENU←FLU = T R B`` from an autopilot's ``R_NED←FRD`` (…, 3, 3) (the map is an involution)."""
    return rotation_to_ned_frd(R)


def quaternion_from_rotation(R: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` (…, 4), ``w ≥ 0``, of rotation matrices (…, 3, 3).

    Shepperd's method: the largest of ``w², x², y², z²`` is taken from the trace or a diagonal entry,
    the rest from the off-diagonal sums and differences, so it is accurate at every angle.
    """
    R = np.asarray(R, float)
    shape = R.shape[:-2]
    m = R.reshape(-1, 3, 3)
    q = np.empty((m.shape[0], 4))
    tr = np.trace(m, axis1=1, axis2=2)
    diag = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    k = np.argmax(diag, axis=1)
    for i in range(m.shape[0]):
        a = m[i]
        if k[i] == 0:
            s = 2.0 * np.sqrt(max(1.0 + tr[i], 0.0))
            q[i] = [0.25 * s, (a[2, 1] - a[1, 2]) / s, (a[0, 2] - a[2, 0]) / s, (a[1, 0] - a[0, 1]) / s]
        elif k[i] == 1:
            s = 2.0 * np.sqrt(max(1.0 + a[0, 0] - a[1, 1] - a[2, 2], 0.0))
            q[i] = [(a[2, 1] - a[1, 2]) / s, 0.25 * s, (a[0, 1] + a[1, 0]) / s, (a[0, 2] + a[2, 0]) / s]
        elif k[i] == 2:
            s = 2.0 * np.sqrt(max(1.0 + a[1, 1] - a[0, 0] - a[2, 2], 0.0))
            q[i] = [(a[0, 2] - a[2, 0]) / s, (a[0, 1] + a[1, 0]) / s, 0.25 * s, (a[1, 2] + a[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(max(1.0 + a[2, 2] - a[0, 0] - a[1, 1], 0.0))
            q[i] = [(a[1, 0] - a[0, 1]) / s, (a[0, 2] + a[2, 0]) / s, (a[1, 2] + a[2, 1]) / s, 0.25 * s]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(*shape, 4)


def rotation_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (…, 3, 3) of quaternions ``(w, x, y, z)`` (…, 4); normalised first.

    Raises
    ------
    ConfigError
        ``quaternion`` if one is not finite or has (near) zero norm.
    """
    q = np.asarray(q, float)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.isfinite(q).all() or (n < 1e-9).any():
        raise ConfigError("quaternion", f"must be finite with a non-zero norm, got {q.tolist()}")
    w, x, y, z = np.moveaxis(q / n, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """Scalar-first ``(w, x, y, z)`` → scalar-last ``(x, y, z, w)`` (…, 4)."""
    return np.roll(np.asarray(q, float), -1, axis=-1)


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """Scalar-last ``(x, y, z, w)`` → scalar-first ``(w, x, y, z)`` (…, 4)."""
    return np.roll(np.asarray(q, float), 1, axis=-1)


def quaternion_ned_frd(R: np.ndarray) -> np.ndarray:
    """The ``(w, x, y, z)`` quaternion of rotorswarm's ``R_ENU←FLU`` expressed NED/FRD (MAVLink's)."""
    return quaternion_from_rotation(rotation_to_ned_frd(R))


@dataclass(frozen=True)
class ThrustScale:
    """Collective thrust ↔ normalised thrust ↔ motor command for an ``n_rotors`` vehicle.

    Each rotor gives ``c_T Ω²`` with ``Ω = Ω_max m`` for a motor command ``m ∈ [0, 1]`` (an ESC holding
    rotor speed proportional to its command). With equal motors the collective thrust is
    ``T = n c_T Ω_max² m²``; the normalised thrust is ``u = T / T_max`` with ``T_max = n c_T Ω_max²``.

    Parameters
    ----------
    n_rotors : int
        Number of rotors.
    c_T : float
        Thrust coefficient (N s²/rad²), per rotor.
    omega_max : float
        Rotor speed at full command (rad/s).
    """

    n_rotors: int
    c_T: float
    omega_max: float

    def __post_init__(self) -> None:
        for name in ("n_rotors", "c_T", "omega_max"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"thrust.{name}", f"must be a finite number > 0, got {v}")

    @staticmethod
    def of(airframe) -> ThrustScale:
        """The scale of an :class:`~rotorswarm.vehicle.airframe.Airframe` (mean ``c_T`` of its rotors)."""
        return ThrustScale(airframe.n_rotors, float(np.mean(airframe.c_T)), float(airframe.motor.omega_max))

    @property
    def max_thrust(self) -> float:
        """``T_max = n c_T Ω_max²`` (N)."""
        return self.n_rotors * self.c_T * self.omega_max**2

    def normalized(self, thrust: np.ndarray | float) -> np.ndarray:
        """``u = T / T_max``, clipped to [0, 1]; a non-finite thrust raises ``ConfigError('thrust', …)``."""
        t = np.asarray(thrust, float)
        if not np.isfinite(t).all():
            raise ConfigError("thrust", f"must be finite, got {t.tolist()}")
        return np.clip(t / self.max_thrust, 0.0, 1.0)

    def thrust(self, normalized: np.ndarray | float) -> np.ndarray:
        """``T = u T_max`` (N) of a normalised thrust ``u`` (clipped to [0, 1])."""
        return np.clip(np.asarray(normalized, float), 0.0, 1.0) * self.max_thrust

    def motor_command(self, thrust: np.ndarray | float) -> np.ndarray:
        """The equal motor command ``m = √(T / T_max)`` that gives collective thrust ``T``."""
        return np.sqrt(self.normalized(thrust))

    def rotor_speed(self, motor: np.ndarray) -> np.ndarray:
        """Rotor speeds ``Ω = Ω_max m`` (rad/s) of motor commands ``m`` (clipped to [0, 1])."""
        return self.omega_max * np.clip(np.nan_to_num(np.asarray(motor, float), nan=0.0), 0.0, 1.0)
