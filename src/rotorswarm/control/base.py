"""The one controller interface that every rotorswarm controller implements.

A controller maps the estimated state and a reference to a collective thrust ``T`` (N, along body z)
and a body torque ``τ`` (N m); an :class:`~rotorswarm.vehicle.allocation.Allocator` turns those into
rotor speeds. Everything is batched over N vehicles: vectors are ``(N, 3)``, matrices ``(N, 3, 3)``.
Controllers hold their own *model* of the vehicle (nominal mass and inertia), which may differ from
the plant.

Bringing a plant of one's own: :meth:`Reference.from_flat_outputs` builds a reference from a trajectory's
flat outputs, :meth:`StateEstimate.from_state` an estimate from (position, velocity, quaternion, body
rates), both validated; a controller with a wrench observer must be told the wrench actually applied at
every step (:meth:`Controller.applied`, or ``safe_update(..., applied=wrench)``) and refuses, with a
:class:`ControllerError`, to run a step without it.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from typing import ClassVar

import numpy as np

from rotorswarm.errors import ConfigError, ControllerError
from rotorswarm.vehicle.airframe import Airframe

QUATERNION_TOLERANCE = 1e-3
"""How far ``‖q‖`` may be from 1 in :meth:`StateEstimate.from_state` (within it, q is normalised)."""


def _rows(field_name: str, value: object, width: int, n: int | None = None) -> np.ndarray:
    """``value`` as finite ``(N, width)`` rows: one row ``(width,)`` or a batch ``(N, width)``, else a named error."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as e:
        raise ConfigError(field_name, f"must be numbers, got {value!r}") from e
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != width:
        raise ConfigError(field_name, f"must have shape ({width},) or (N, {width}), got {np.shape(value)}")
    if n is not None and arr.shape[0] != n:
        if arr.shape[0] != 1:
            raise ConfigError(field_name, f"has {arr.shape[0]} rows, but position has {n}")
        arr = np.repeat(arr, n, axis=0)
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ConfigError(field_name, f"must be finite, got {arr[tuple(bad)]} at {tuple(int(i) for i in bad)}")
    return arr


def _per_vehicle(field_name: str, value: object, n: int) -> np.ndarray:
    """A scalar or ``(N,)`` value (a yaw and its rates) as finite ``(N,)``, else a named error."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as e:
        raise ConfigError(field_name, f"must be numbers, got {value!r}") from e
    if arr.ndim == 0 or arr.shape == (1,):
        arr = np.full(n, float(arr.reshape(-1)[0]))
    if arr.shape != (n,):
        raise ConfigError(field_name, f"must be a number or have shape ({n},), got {np.shape(value)}")
    if not np.isfinite(arr).all():
        raise ConfigError(field_name, f"must be finite, got {arr.tolist()}")
    return arr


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

    @classmethod
    def from_state(
        cls,
        position: np.ndarray,
        velocity: np.ndarray,
        quaternion: np.ndarray,
        body_rates: np.ndarray,
        acceleration: np.ndarray | None = None,
        *,
        quaternion_order: str,
        tolerance: float = QUATERNION_TOLERANCE,
    ) -> StateEstimate:
        """An estimate from a plant's state, validated before any controller sees it.

        One vehicle (``(3,)`` vectors and a ``(4,)`` quaternion) or a batch of N (``(N, 3)`` and ``(N, 4)``).

        Parameters
        ----------
        position, velocity : array_like, shape (3,) or (N, 3)
            Position (m) and velocity (m/s), world frame (z up).
        quaternion : array_like, shape (4,) or (N, 4)
            The attitude, body to world, as a unit quaternion in ``quaternion_order``.
        body_rates : array_like, shape (3,) or (N, 3)
            Angular velocity (rad/s), body frame.
        acceleration : array_like, shape (3,) or (N, 3), optional
            Acceleration (m/s²), world frame, gravity removed; None if the plant does not give it
            (controllers then take the reference's).
        quaternion_order : {"wxyz", "xyzw"}
            Where the scalar part sits: first (``"wxyz"``, Hamilton, e.g. MuJoCo and Eigen's
            constructor) or last (``"xyzw"``, e.g. ROS and SciPy). Required: the two are easily confused.
        tolerance : float
            How far ``‖q‖`` may be from 1 (the quaternion is then normalised).

        Returns
        -------
        StateEstimate

        Raises
        ------
        ConfigError
            Naming the field: a wrong shape, a non-finite value, a quaternion that is not unit (beyond
            ``tolerance``) or an unknown ``quaternion_order``.
        """
        if quaternion_order not in ("wxyz", "xyzw"):
            raise ConfigError("quaternion_order", f"must be 'wxyz' or 'xyzw', got {quaternion_order!r}")
        p = _rows("position", position, 3)
        n = p.shape[0]
        v = _rows("velocity", velocity, 3, n)
        q = _rows("quaternion", quaternion, 4, n)
        w = _rows("body_rates", body_rates, 3, n)
        a = None if acceleration is None else _rows("acceleration", acceleration, 3, n)
        norm = np.linalg.norm(q, axis=1)
        off = np.abs(norm - 1.0)
        if (off > tolerance).any():
            i = int(np.argmax(off))
            raise ConfigError(
                "quaternion",
                f"must be a unit quaternion (|‖q‖ − 1| ≤ {tolerance:g}), got ‖q‖ = {norm[i]:.6g} for vehicle {i}",
            )
        from scipy.spatial.transform import Rotation  # loaded on first use: keeps the package import cheap

        xyzw = q if quaternion_order == "xyzw" else q[:, [1, 2, 3, 0]]
        R = Rotation.from_quat(xyzw / norm[:, None]).as_matrix().reshape(n, 3, 3)
        return cls(p, v, R, w, a)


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

    @classmethod
    def from_flat_outputs(
        cls,
        position: np.ndarray,
        velocity: np.ndarray | None = None,
        acceleration: np.ndarray | None = None,
        jerk: np.ndarray | None = None,
        snap: np.ndarray | None = None,
        yaw: np.ndarray | float = 0.0,
        yaw_rate: np.ndarray | float = 0.0,
        yaw_acceleration: np.ndarray | float = 0.0,
    ) -> Reference:
        """A reference from a trajectory's flat outputs: position and its derivatives, yaw and its rates.

        The flat outputs of a multirotor are its position and heading (Mellinger and Kumar 2011); a
        controller needs them and their derivatives up to snap (thesis 2.2.3, 3.3). Missing derivatives
        are zero. One vehicle (``(3,)`` vectors, scalar yaw) or a batch of N (``(N, 3)`` and ``(N,)``);
        a single row or scalar is broadcast to the batch.

        Parameters
        ----------
        position : array_like, shape (3,) or (N, 3)
            Position (m), world frame (z up).
        velocity, acceleration, jerk, snap : array_like, shape (3,) or (N, 3), optional
            Its first four time derivatives (m/s, m/s², m/s³, m/s⁴); zero where not given.
        yaw, yaw_rate, yaw_acceleration : float or array_like, shape (N,)
            Heading (rad) and its first two time derivatives.

        Returns
        -------
        Reference

        Raises
        ------
        ConfigError
            Naming the field with a wrong shape or a non-finite value.
        """
        p = _rows("position", position, 3)
        n = p.shape[0]
        zero = np.zeros((n, 3))
        derivs = [
            zero.copy() if value is None else _rows(name, value, 3, n)
            for name, value in (("velocity", velocity), ("acceleration", acceleration), ("jerk", jerk), ("snap", snap))
        ]
        yaws = [
            _per_vehicle(name, value, n)
            for name, value in (("yaw", yaw), ("yaw_rate", yaw_rate), ("yaw_acceleration", yaw_acceleration))
        ]
        return cls(p, *derivs, *yaws)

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
    motor_time_constant : float
        The nominal first-order lag (s) between a rotor-speed command and the speed (0: the command is the
        output). A wrench observer passes the commanded wrench through it to learn the wrench produced
        (:class:`~rotorswarm.control.observer.WrenchObserver`).
    """

    mass: float | np.ndarray
    inertia: np.ndarray
    gravity: float = 9.81
    motor_time_constant: float = 0.0

    @staticmethod
    def of(
        airframe: Airframe, mass: float | np.ndarray | None = None, inertia: np.ndarray | None = None
    ) -> VehicleModel:
        """The model of ``airframe`` (its motor lag too), with ``mass`` and ``inertia`` in place of its own where
        given."""
        m = airframe.mass if mass is None else mass
        return VehicleModel(
            mass=float(m) if np.ndim(m) == 0 else np.asarray(m, float),
            inertia=np.asarray(airframe.inertia if inertia is None else inertia, float),
            motor_time_constant=float(airframe.motor.time_constant),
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


def _wrench(name: str, wrench: np.ndarray, n: int) -> np.ndarray:
    """``wrench`` as a finite ``(n, 4)`` float array (thrust, torque), or ConfigError naming ``name``."""
    w = np.asarray(wrench, dtype=float)
    if w.shape != (n, 4):
        raise ConfigError(name, f"must have shape ({n}, 4) (thrust, torque), got {w.shape}")
    if not np.isfinite(w).all():
        raise ConfigError(name, "must be finite (the thrust and torque actually applied)")
    return w


def inertia_times(J: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``J w_n`` for every row of ``w`` ``(N, 3)``, with one inertia ``(3, 3)`` or one per row ``(N, 3, 3)``.

    One inertia is ``w @ Jᵀ``, the product every single flight has always computed.
    """
    if np.ndim(J) == 2:
        return w @ J.T
    return np.matvec(J, w)


ACCELERATION_FEEDFORWARD = ("measured", "reference")


def feedforward_estimate(name: str, mode: str, est: StateEstimate) -> StateEstimate:
    """``est`` as a controller's reference-rate feedforward (``ḟ``, ``f̈``) should see it.

    ``"measured"``: the estimated acceleration as given (the thesis). ``"reference"``: none, so the
    feedforward takes the reference's: with slow actuators the measured acceleration closes a second
    loop through the motor lag (about 2 Hz with 75 ms motors), which this opens. ConfigError for any
    other ``mode``.
    """
    return est if check_feedforward(name, mode) == "measured" else replace(est, acceleration=None)


def check_feedforward(name: str, mode: str) -> str:
    """``mode`` if it is one of :data:`ACCELERATION_FEEDFORWARD`, else ConfigError naming the field."""
    if mode not in ACCELERATION_FEEDFORWARD:
        raise ConfigError(
            f"{name}.acceleration_feedforward", f"must be one of {', '.join(ACCELERATION_FEEDFORWARD)}, got {mode!r}"
        )
    return mode


ACTUATOR_PHASE_BUDGET = 0.5  # ω_c τ at the attitude loop's crossover: a first-order lag costs atan(0.5) = 27°
DESIGN_ATTITUDE_BANDWIDTH = 11.0  # rad/s: the default gains' attitude loop (GeoTrack's √(k_R/J) = √120)


def actuator_time_scale(model: VehicleModel) -> float:
    """The factor ``s ∈ (0, 1]`` by which the default gains' loops are slowed for the model's actuators.

    The defaults are one design, scaled by mass and inertia, whose attitude loop closes at
    :data:`DESIGN_ATTITUDE_BANDWIDTH` ω₀. Rotors with a first-order lag τ leave it a phase margin only
    while ω₀ τ stays small; past :data:`ACTUATOR_PHASE_BUDGET` β the whole cascade is slowed uniformly,
    ``s = min(1, β / (τ ω₀))``: every rate gain (1/s) times ``s``, every stiffness (1/s²) times ``s²``,
    which keeps each loop's damping ratio and the separation between the loops. ``s = 1`` for every
    thesis vehicle (τ ≤ 30 ms → β/τ ≥ 16.7 rad/s); 0.61 for a 75 ms nano quadrotor. Gains given
    explicitly are used as given.
    """
    tau = float(model.motor_time_constant)
    if not tau > 0.0:
        return 1.0
    return min(1.0, ACTUATOR_PHASE_BUDGET / (tau * DESIGN_ATTITUDE_BANDWIDTH))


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

    Notes
    -----
    A controller with a wrench observer (RobOR+, the robust MPC) learns the external wrench from the
    momentum the *applied* wrench does not explain (3.37), so it must be told, after every step, the
    thrust and torque of the rotor commands actually sent (:meth:`applied`). Such a controller says so
    with :attr:`observes_wrench`, calls :meth:`expect_applied` at the start of its step, and refuses a
    step whose predecessor's wrench was never given with a :class:`ControllerError` naming ``applied``:
    flying on without it would be backstepping without an estimate, silently.
    """

    model: VehicleModel
    n: int = 1
    rate_hz: float = 100.0
    telemetry: dict[str, np.ndarray] = field(default_factory=dict, init=False)
    nonfinite_count: int = field(default=0, init=False)
    _pending_step: float | None = field(default=None, init=False, repr=False)

    name: ClassVar[str] = "controller"
    per_vehicle_model: ClassVar[bool] = False
    """True if the controller accepts a :class:`VehicleModel` with one mass and inertia per vehicle."""

    @property
    def observes_wrench(self) -> bool:
        """True if the controller needs :meth:`applied` after every step (it has a wrench observer)."""
        return False

    def reset(self) -> None:
        """Forget internal state (integrators, filters)."""
        self.telemetry = {}
        self._pending_step = None

    @abstractmethod
    def update(self, t: float, est: StateEstimate, ref: Reference) -> Command:
        """Compute the command for the estimate ``est`` and reference ``ref`` at time ``t``."""

    def applied(self, t: float, wrench: np.ndarray, measured: np.ndarray | None = None) -> None:
        """Told the ``(N, 4)`` thrust and torque of the rotor commands actually sent at ``t`` (after saturation).

        Controllers with an observer (:attr:`observes_wrench`) need it after every step; others ignore it.
        ``measured``, if the vehicles report their rotor speeds (ESC telemetry), is the ``(N, 4)`` wrench
        of the speeds measured at ``t``: an observer with a motor model then starts the interval's motor
        response from it instead of from its own prediction (``control/observer.py``). A subclass records
        the wrenches in :meth:`_record_applied`. With ``measured`` and a model without a motor time constant,
        the speeds' lag behind the commands is estimated, and a lag past 15 ms is warned of once
        (:class:`~rotorswarm.control.motor_lag.SlowMotorsWarning`): the default gains and the observer's
        motor model need it.
        """
        self._pending_step = None
        m = None if measured is None else _wrench("applied.measured", measured, self.n)
        if m is not None and not float(self.model.motor_time_constant) > 0.0:
            check = getattr(self, "_lag_check", None)
            if check is None:
                from rotorswarm.control.motor_lag import MotorLagCheck

                check = self._lag_check = MotorLagCheck(type(self).__name__)
            check.add(t, _wrench("applied.wrench", wrench, self.n), m)
        if self.observes_wrench:
            self._record_applied(t, _wrench("applied.wrench", wrench, self.n), m)

    def _record_applied(self, t: float, wrench: np.ndarray, measured: np.ndarray | None) -> None:  # noqa: B027
        """Hook (optional): keep the applied ``(N, 4)`` wrench of the step at ``t``, and the measured one if
        given (for the observer)."""

    def expect_applied(self, t: float, applied: np.ndarray | None = None) -> None:
        """Start a step at ``t`` of a controller with a wrench observer.

        ``applied``, if given, is the wrench applied since the previous step (as if :meth:`applied` had
        been called with it). Then, if the previous step's wrench is still missing, raise a
        :class:`ControllerError` naming ``applied``; otherwise mark this step as waiting for its own.
        """
        if applied is not None and self._pending_step is not None:
            self.applied(self._pending_step, applied)
        if self._pending_step is not None:
            raise ControllerError(
                "applied",
                f"{type(self).__name__} has a wrench observer, but the wrench applied after its step at "
                f"t = {self._pending_step:g} s was never given: call controller.applied(t, wrench) with the "
                "(N, 4) thrust and torque actually sent after every update, or pass "
                f"safe_update(..., applied=wrench) (this step is at t = {t:g} s)",
            )
        self._pending_step = t

    def safe_update(
        self,
        t: float,
        est: StateEstimate,
        ref: Reference,
        applied: np.ndarray | None = None,
        measured: np.ndarray | None = None,
    ) -> Command:
        """:meth:`update`, but a non-finite output becomes a hover-thrust, zero-torque command.

        A controller never emits a NaN; the number of replaced commands is counted. ``applied``, if
        given, is the ``(N, 4)`` wrench actually applied since the previous step, given to :meth:`applied`
        first (the one-call step for a plant of one's own); on the first step it is ignored. ``measured``
        is, for vehicles that report their rotor speeds, the wrench of the speeds measured at that previous
        step (:meth:`applied`).
        """
        if applied is not None and self._pending_step is not None:
            self.applied(self._pending_step, applied, measured)
        cmd = self.update(t, est, ref)
        bad = ~(np.isfinite(cmd.thrust) & np.isfinite(cmd.torque).all(axis=1))
        if bad.any():
            self.nonfinite_count += int(bad.sum())
            thrust = np.where(bad, self.model.mass * self.model.gravity, cmd.thrust)
            torque = np.where(bad[:, None], 0.0, cmd.torque)
            cmd = Command(thrust, torque)
        return cmd
