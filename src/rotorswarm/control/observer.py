"""6D wrench observer by momentum residual (thesis 3.4, (3.35)–(3.40); De Luca et al. 2006).

With the generalised momenta ``p = m v`` (world frame) and ``h = J ω`` (body frame) of the *nominal*
model, and the *commanded* wrench Λ = (R T e3, τ) of the rotor commands actually sent (erratum 7):

    ṗ = R T e3 − m g e3 + b_F,        ḣ = τ − ω × Jω + b_τ,

the residual

    r(t) = K_I ( M ζ(t) − M ζ(0) − ∫₀ᵗ (Λ + Cᵀζ − G + r) ds )                 (3.37)

obeys ṙ = K_I (Λ_ext − r) (3.38): a first-order filter of the true external wrench, and of every
model error — mass mismatch and weak motors included — since both show up as unexplained momentum.

**The wrench produced, not the one commanded** (beyond the thesis, issue #13): rotors answer a command
with a lag, and a lag the observer does not know shows up as an external wrench (with 75 ms motors it
is compensated into a growing ~3 Hz oscillation). With the model's ``motor_time_constant`` τ > 0 the
commanded wrench u passes through the nominal motor model, a first-order lag ẏ = (u − y)/τ (the rotors'
ω̇ = (ω_c − ω)/τ moves ω² with the same τ to first order), integrated exactly over each interval with u
held: y⁺ = u + (y − u) e^(−Δt/τ), and the momentum integral takes its mean over the interval,
u + (y − u) τ/Δt (1 − e^(−Δt/τ)). A vehicle that reports its rotor speeds (ESC telemetry) passes
the wrench of the speeds measured at each step as ``applied(..., measured=)``: the model's state y is
then reset to the measurement before the interval, so only the response within one interval is
predicted (``sensing.rotor_telemetry`` in a scenario). ``motor_model=False`` takes the command as the wrench (the thesis's
observer): the MPC family keeps it for now, because with the motor model the obstacle NMPC stalled in
front of a box added on its route in flight (3 of 3 seeds, against 1 of 4 without; cause not yet found).

Discretised at the control rate with the wrench held over each interval, the update is
``r⁺ = (1 − K_I Δt) r + K_I Δt Λ_ext``, stable for ``0 < K_I Δt < 2`` and free of overshoot for
``K_I Δt ≤ 1``; gains outside ``(0, 2/Δt)`` are refused at construction.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rotorswarm.control.base import StateEstimate, VehicleModel
from rotorswarm.errors import ConfigError
from rotorswarm.geometry import E3, cross


@dataclass
class WrenchObserver:
    """Momentum-residual estimate of the external force (world) and torque (body) on N vehicles.

    ``motor_model``: pass the commanded wrench through the model's motor lag (module docstring).
    """

    model: VehicleModel
    n: int = 1
    rate_hz: float = 100.0
    k_force: np.ndarray | float = 20.0
    k_torque: np.ndarray | float = 20.0
    motor_model: bool = True
    force: np.ndarray = field(init=False)
    torque: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        dt = 1.0 / self.rate_hz
        self._kf = np.broadcast_to(np.asarray(self.k_force, float), (3,)).copy()
        self._kt = np.broadcast_to(np.asarray(self.k_torque, float), (3,)).copy()
        for name, k in (("observer.k_force", self._kf), ("observer.k_torque", self._kt)):
            if not np.isfinite(k).all() or (k <= 0).any():
                raise ConfigError(name, f"gains must be > 0, got {k.tolist()}")
            if (k * dt >= 2.0).any():
                raise ConfigError(
                    name,
                    f"K_I Δt = {(k * dt).max():.2f} ≥ 2: the discrete residual update "
                    f"is unstable at {self.rate_hz:g} Hz (need K_I < {2.0 / dt:g})",
                )
        self.reset()

    def reset(self) -> None:
        self.force = np.zeros((self.n, 3))
        self.torque = np.zeros((self.n, 3))
        self._int_p: np.ndarray | None = None
        self._int_h = np.zeros((self.n, 3))
        self._p0 = np.zeros((self.n, 3))
        self._h0 = np.zeros((self.n, 3))
        self._last: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None
        self.produced: np.ndarray | None = None  # (N, 4): the nominal motor model's output wrench

    def rebase(self) -> None:
        """Forget the interval since the last update and keep the estimate: the next update starts the
        residual again from the momentum it sees, with b̂ as it is. For an interval whose wrench is not
        the one recorded — a swarm vehicle flown by its autopilot meanwhile (a hold, a descent, the
        ground), which its agent learns from its samples — integrating the recorded wrench over it would
        show the difference as a disturbance (a 3.6 N "push" after a 1 s stop, docs/reliability.md)."""
        self._int_p = None
        self._last = None
        self.produced = None

    def flown(self, wrench: np.ndarray) -> None:
        """The ``(N, 4)`` wrench that acted since the last :meth:`applied` was ``wrench``, not the one recorded
        there: a command that reaches its vehicle late (a swarm agent learns from each sample which of its
        commands the vehicle flew, :class:`~rotorswarm.swarm.node.OnboardNode`) has the vehicle fly an older
        one meanwhile, and the momentum balance (3.37) must integrate the wrench that acted. No-op before the
        first :meth:`applied`."""
        if self._last is not None:
            t0, R0, _, w0 = self._last
            self._last = (t0, R0, np.asarray(wrench, float).copy(), w0)

    def set_force_gain(self, k: np.ndarray | float) -> None:
        """Change the force gain K_I in flight, bumplessly: the residual's integral is shifted so that the
        estimate b̂_F is the same just after as just before (r = K_I (p − p0 − ∫…) with the new K_I).
        Used by the swarm's agents to keep the position loop's phase margin under a measured loop delay
        (:mod:`rotorswarm.control.delay_margin`)."""
        k = np.broadcast_to(np.asarray(k, float), (3,)).copy()
        if not np.isfinite(k).all() or (k <= 0).any() or (k / self.rate_hz >= 2.0).any():
            raise ConfigError("observer.k_force", f"gains must lie in (0, {2.0 * self.rate_hz:g}), got {k.tolist()}")
        if self._int_p is not None:
            self._int_p += self.force / self._kf - self.force / k  # p − p0 − ∫ = b̂_F / K_I, before and after
        self._kf = k

    def update(self, t: float, est: StateEstimate) -> tuple[np.ndarray, np.ndarray]:
        """Advance to the state ``est`` at time ``t`` with the wrench recorded by :meth:`applied`."""
        m, g = self.model.mass_column, self.model.gravity
        p = m * est.velocity
        h = self.model.times_inertia(est.angular_velocity)
        if self._int_p is None:  # the residual starts here, from the estimate held (zero after a reset)
            self._int_p = -self.force / self._kf
            self._int_h = -self.torque / self._kt
            self._p0, self._h0 = p.copy(), h.copy()
            return self.force, self.torque
        if self._last is not None:
            t0, R0, wrench, w0 = self._last
            dt = t - t0
            if dt > 0:
                wrench = self._through_motors(wrench, dt)
                thrust_world = R0[:, :, 2] * wrench[:, :1]
                gravity = m * g * E3  # (3,), or (N, 3) for a per-vehicle model
                self._int_p += dt * (thrust_world - gravity + self.force)
                Jw0 = self.model.times_inertia(w0)
                self._int_h += dt * (wrench[:, 1:] - cross(w0, Jw0) + self.torque)
                self.force = self._kf * (p - self._p0 - self._int_p)
                self.torque = self._kt * (h - self._h0 - self._int_h)
        return self.force, self.torque

    def _through_motors(self, command: np.ndarray, dt: float) -> np.ndarray:
        """The mean wrench the nominal motors produce over ``dt`` with ``command`` held; advances
        :attr:`produced`. The command itself when the model has no motor lag."""
        tau = float(self.model.motor_time_constant) if self.motor_model else 0.0
        if tau <= 0.0:
            return command
        mean, self.produced = motor_response(command, self.produced, dt, tau)
        return mean

    def applied(self, t: float, est: StateEstimate, wrench: np.ndarray, measured: np.ndarray | None = None) -> None:
        """Record the ``(N, 4)`` thrust/torque sent at ``t``, held until the next update.

        ``measured``: the ``(N, 4)`` wrench of the rotor speeds measured at ``t`` (ESC telemetry), if the
        vehicles report them. With the motor model on, it replaces the model's prediction of what the
        rotors produce at ``t`` (:attr:`produced`), so the interval's response starts from the measured
        state and a wrong or drifting motor time constant cannot accumulate. Ignored when the model has
        no motor lag (τ = 0, or ``motor_model=False``): the command is then the wrench.
        """
        if self._int_p is None:
            self.update(t, est)
        if measured is not None and self.motor_model:
            self.produced = np.array(measured, dtype=float)
        self._last = (t, est.attitude.copy(), np.asarray(wrench, float).copy(), est.angular_velocity.copy())


def motor_response(
    command: np.ndarray, produced: np.ndarray | None, dt: float, tau: float
) -> tuple[np.ndarray, np.ndarray]:
    """The first-order motor model over ``dt`` with ``command`` held, from ``produced`` (None: the command):
    the mean output over the interval, ``u + (y − u)(τ/dt)(1 − e^(−dt/τ))``, and the output at its end,
    ``u + (y − u) e^(−dt/τ)`` (module docstring; also the state predictor's, :mod:`.prediction`)."""
    y = command if produced is None else produced
    decay = np.exp(-dt / tau)
    return command + (y - command) * (tau / dt) * (1.0 - decay), command + (y - command) * decay
