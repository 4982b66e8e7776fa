"""A warning when the rotors lag their commands and the controller's model says they do not.

The motor time constant τ_m sets the default gains (:func:`~rotorswarm.control.base.actuator_time_scale`)
and the wrench observer's motor model (:mod:`rotorswarm.control.observer`); a model without it flies a
vehicle with slow motors into the ground (a 30 g quadrotor with 75 ms motors: 1.4 cm on a 1 m circle with
τ_m given, diverged without, docs/api.md). Nothing can tell that the motors are slow from the commands
alone, but a vehicle that reports its rotor speeds (``Controller.applied(..., measured=)``) shows it: with the
command u held over each control interval Δt, a first-order lag gives

    y_{k+1} − y_k = α (u_k − y_k),        α = 1 − e^(−Δt/τ_m),

on the thrust y of the measured speeds (to first order in the speed; the thrust is ∝ ω²). The least-squares
α̂ over the vehicles and the steps seen gives τ̂ = −Δt / ln(1 − α̂); past :data:`WARN_TIME_CONSTANT_S` the
controller warns once, naming the field to set.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

WARN_TIME_CONSTANT_S = 0.015  # s: a lag beyond this, unmodelled, is worth a warning (thesis vehicles: 25-30 ms)
MIN_STEPS = 50  # steps seen before judging
MAX_STEPS = 2000  # the check ends (it has judged, or the excitation never came)


class SlowMotorsWarning(UserWarning):
    """The measured rotor speeds lag the commands, and the controller's model has no motor time constant."""


class MotorLagCheck:
    """Estimates the motors' first-order lag from the wrenches sent and those of the speeds measured.

    Feed it every step with :meth:`add`; it warns (:class:`SlowMotorsWarning`) once if the lag is longer
    than :data:`WARN_TIME_CONSTANT_S`. :attr:`time_constant` is the estimate (s), None until judged.
    """

    def __init__(self, controller_name: str) -> None:
        self.name = controller_name
        self.time_constant: float | None = None
        self._prev: tuple[float, np.ndarray, np.ndarray] | None = None
        self._num = self._den = self._scale = 0.0
        self._steps = 0
        self.done = False

    def add(self, t: float, sent: np.ndarray, measured: np.ndarray) -> None:
        """The ``(N, 4)`` wrench sent at ``t`` and that of the rotor speeds measured at ``t``."""
        if self.done:
            return
        u, y = np.asarray(sent, float)[:, 0], np.asarray(measured, float)[:, 0]
        if self._prev is not None:
            t0, u0, y0 = self._prev
            dt = t - t0
            if dt > 0:
                e = u0 - y0
                self._num += float(np.dot(y - y0, e))
                self._den += float(np.dot(e, e))
                self._scale += float(np.dot(y0, y0))
                self._steps += 1
                self._judge(dt)
        self._prev = (t, u.copy(), y.copy())
        self.done = self.done or self._steps >= MAX_STEPS

    def _judge(self, dt: float) -> None:
        # Enough steps, and commands that moved away from the speeds by more than 0.1 % of the thrust (rms):
        # a steady hover says nothing about the lag.
        if self._steps < MIN_STEPS or self._den <= 1e-6 * self._scale:
            return
        alpha = self._num / self._den
        self.time_constant = 0.0 if alpha >= 1.0 else (math.inf if alpha <= 0.0 else -dt / math.log(1.0 - alpha))
        self.done = True
        if self.time_constant > WARN_TIME_CONSTANT_S:
            lag = "far more than a second" if math.isinf(self.time_constant) else f"{1e3 * self.time_constant:.0f} ms"
            warnings.warn(
                f"{self.name}: the rotor speeds measured lag the commands by about {lag} (first-order), but the "
                "controller's model has no motor time constant: give VehicleModel(motor_time_constant=...) or the "
                "airframe's Motor(time_constant=...); the default gains and the wrench observer's motor model "
                "depend on it (docs/api.md, 'Bringing your own plant')",
                SlowMotorsWarning,
                stacklevel=4,
            )
