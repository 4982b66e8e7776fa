"""The one controller interface that every rotorswarm controller implements.

A controller maps the estimated state and a reference to a collective thrust ``T`` (N, along body z)
and a body torque ``τ`` (N m); an :class:`~rotorswarm.vehicle.allocation.Allocator` turns those into
rotor speeds. Everything is batched over N vehicles: vectors are ``(N, 3)``, matrices ``(N, 3, 3)``.
Controllers hold their own *model* of the vehicle (nominal mass and inertia), which may differ from
the plant.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from rotorswarm.errors import ConfigError
from rotorswarm.vehicle.airframe import Airframe


@dataclass
class StateEstimate:
    """What a controller knows about N vehicles (world frame, body angular velocity).

    Parameters
    ----------
    position : ndarray, shape (N, 3)
        Position (m), world frame.
    velocity : ndarray, shape (N, 3)
        Velocity (m/s), world frame.
    attitude : ndarray, shape (N, 3, 3)
        Rotation matrices R, body to world.
    angular_velocity : ndarray, shape (N, 3)
        Angular velocity (rad/s), body frame.
    acceleration : ndarray, shape (N, 3), optional
        Acceleration (m/s²), world frame, gravity removed; None if not estimated.
    """

    position: np.ndarray  # (N, 3)
    velocity: np.ndarray  # (N, 3)
    attitude: np.ndarray  # (N, 3, 3)
    angular_velocity: np.ndarray  # (N, 3), body frame
    acceleration: np.ndarray | None = None  # (N, 3), world frame, gravity removed

    @property
    def n(self) -> int:
        """The number of vehicles N."""
        return self.position.shape[0]


@dataclass
class Reference:
    """A flat-output reference for N vehicles: position and its derivatives up to snap, and yaw.

    Parameters
    ----------
    position, velocity, acceleration, jerk, snap : ndarray, shape (N, 3)
        Position (m) and its first four time derivatives (m/s, m/s², m/s³, m/s⁴), world frame.
    yaw, yaw_rate, yaw_acceleration : ndarray, shape (N,)
        Heading (rad) and its first two time derivatives.
    """

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray
    snap: np.ndarray
    yaw: np.ndarray
    yaw_rate: np.ndarray
    yaw_acceleration: np.ndarray

    @staticmethod
    def hold(position: np.ndarray, yaw: np.ndarray | float = 0.0) -> Reference:
        """Hold ``position`` ``(3,)`` or ``(N, 3)`` at heading ``yaw``: every derivative zero."""
        p = np.atleast_2d(np.asarray(position, float))
        n = p.shape[0]
        z = np.zeros((n, 3))
        zy = np.zeros(n)
        return Reference(p, z, z.copy(), z.copy(), z.copy(), np.broadcast_to(yaw, (n,)).astype(float), zy, zy.copy())


@dataclass
class Command:
    """A controller's output for N vehicles: collective thrust and body torque.

    Parameters
    ----------
    thrust : ndarray, shape (N,)
        Collective thrust (N) along body z.
    torque : ndarray, shape (N, 3)
        Body torque (N m).
    """

    thrust: np.ndarray
    torque: np.ndarray


@dataclass(frozen=True)
class VehicleModel:
    """The controller's (nominal) model: mass and inertia, possibly wrong.

    One model for every vehicle (a float mass and a ``(3, 3)`` inertia), or one per vehicle (a ``(N,)``
    mass and/or a ``(N, 3, 3)`` inertia): the independent trials of a batched sweep
    (:mod:`rotorswarm.sweep`) each believe their own mass. Controllers that accept a per-vehicle model
    say so with ``Controller.per_vehicle_model``.

    Parameters
    ----------
    mass : float or ndarray, shape (N,)
        Mass (kg).
    inertia : ndarray, shape (3, 3) or (N, 3, 3)
        Inertia about the centre of mass (kg m²), body frame.
    gravity : float
        Gravitational acceleration (m/s²).
    """

    mass: float | np.ndarray
    inertia: np.ndarray
    gravity: float = 9.81

    @staticmethod
    def of(
        airframe: Airframe, mass: float | np.ndarray | None = None, inertia: np.ndarray | None = None
    ) -> VehicleModel:
        """The model of ``airframe``, with ``mass`` and ``inertia`` in place of its own where given."""
        m = airframe.mass if mass is None else mass
        return VehicleModel(
            mass=float(m) if np.ndim(m) == 0 else np.asarray(m, float),
            inertia=np.asarray(airframe.inertia if inertia is None else inertia, float),
        )

    @property
    def per_vehicle(self) -> bool:
        """True if the mass or the inertia differs from vehicle to vehicle (arrays with a vehicle axis)."""
        return np.ndim(self.mass) > 0 or np.ndim(self.inertia) == 3

    @property
    def mass_column(self) -> float | np.ndarray:
        """The mass ready to scale ``(N, 3)`` rows: the float itself, or the ``(N, 1)`` column of masses."""
        return self.mass if np.ndim(self.mass) == 0 else np.asarray(self.mass)[:, None]

    def inertia_diagonal(self) -> np.ndarray:
        """``diag(J)``: ``(3,)``, or ``(N, 3)`` for a per-vehicle inertia."""
        J = np.asarray(self.inertia)
        return np.diag(J) if J.ndim == 2 else np.diagonal(J, axis1=1, axis2=2).copy()

    def times_inertia(self, w: np.ndarray) -> np.ndarray:
        """``J w`` for the rows ``w`` ``(N, 3)``: :func:`inertia_times` with this model's inertia."""
        return inertia_times(self.inertia, w)


def inertia_times(J: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``J w_n`` for every row of ``w`` ``(N, 3)``, with one inertia ``(3, 3)`` or one per row ``(N, 3, 3)``.

    One inertia is ``w @ Jᵀ``, the product every single flight has always computed.
    """
    if np.ndim(J) == 2:
        return w @ J.T
    return np.einsum("nij,nj->ni", J, w)


def positive_gain(name: str, value: np.ndarray | float, size: int | tuple[int, ...] = 3) -> np.ndarray:
    """Broadcast a gain to ``size`` values (or to the shape ``size``) and reject any that is not finite and positive."""
    shape = (size,) if isinstance(size, int) else tuple(size)
    arr = np.broadcast_to(np.asarray(value, dtype=float), shape).copy()
    if not np.isfinite(arr).all() or (arr <= 0).any():
        raise ConfigError(name, f"gains must be finite and > 0, got {arr.tolist()}")
    return arr


@dataclass
class Controller(ABC):
    """Base class: a controller for N vehicles that runs at ``rate_hz``.

    Subclasses are dataclasses that add their gains as fields, implement :meth:`update` and register
    themselves with :func:`~rotorswarm.control.registry.register_controller`.

    Parameters
    ----------
    model : VehicleModel
        What the controller believes of the vehicle (nominal mass and inertia).
    n : int
        The number of vehicles N, all controlled in one batch.
    rate_hz : float
        The control rate (Hz); the simulation calls :meth:`update` at this rate.

    Attributes
    ----------
    telemetry : dict of str to ndarray
        Internal signals (each with a leading vehicle axis) that the simulation logs as ``ctrl_<key>``.
    nonfinite_count : int
        How many non-finite commands :meth:`safe_update` replaced.
    name : str
        The name the controller is registered under (a class variable).
    per_vehicle_model : bool
        Whether the controller flies a per-vehicle :class:`VehicleModel` (a class variable; batched
        sweeps put trials with different nominal models in one simulation only for such controllers).
    """

    model: VehicleModel
    n: int = 1
    rate_hz: float = 100.0
    telemetry: dict[str, np.ndarray] = field(default_factory=dict, init=False)
    nonfinite_count: int = field(default=0, init=False)

    name: ClassVar[str] = "controller"
    per_vehicle_model: ClassVar[bool] = False
    """True if the controller accepts a :class:`VehicleModel` with one mass and inertia per vehicle."""

    def reset(self) -> None:
        """Forget internal state (integrators, filters)."""
        self.telemetry = {}

    @abstractmethod
    def update(self, t: float, est: StateEstimate, ref: Reference) -> Command:
        """Compute the command for the estimate ``est`` and reference ``ref`` at time ``t``."""

    def applied(self, t: float, wrench: np.ndarray) -> None:  # noqa: B027 (optional hook)
        """Told the ``(N, 4)`` thrust and torque of the rotor commands actually sent (after saturation).

        Controllers with an observer use it; the default does nothing.
        """

    def safe_update(self, t: float, est: StateEstimate, ref: Reference) -> Command:
        """:meth:`update`, but a non-finite output becomes a hover-thrust, zero-torque command.

        A controller never emits a NaN; the number of replaced commands is counted.
        """
        cmd = self.update(t, est, ref)
        bad = ~(np.isfinite(cmd.thrust) & np.isfinite(cmd.torque).all(axis=1))
        if bad.any():
            self.nonfinite_count += int(bad.sum())
            thrust = np.where(bad, self.model.mass * self.model.gravity, cmd.thrust)
            torque = np.where(bad[:, None], 0.0, cmd.torque)
            cmd = Command(thrust, torque)
        return cmd
