"""GeoTrack: geometric tracking control on SE(3), thesis 2.2.3, (2.15)–(2.25) (Lee et al. 2010).

Written for the z-up world frame of this package, where gravity is ``−g e3``:

    e_x = x − x_d,  e_v = v − ẋ_d                                   (2.15)
    f   = −k_x e_x − k_v e_v + m g e3 + m ẍ_d                       (2.16), (2.18)
    T   = f · R e3                                                  (2.16)
    R_d = [b1d, b3d × b1d, b3d],  b3d = f/‖f‖, heading from ψ_d      (2.17)–(2.19)
    e_R = ½ vee(R_dᵀR − RᵀR_d),  e_Ω = Ω − RᵀR_d Ω_d                (2.22), (2.23)
    M   = −k_R e_R − k_Ω e_Ω + Ω × JΩ − J(hat(Ω) RᵀR_d Ω_d − RᵀR_d Ω̇_d)   (2.25)

(The printed (2.16)/(2.18) carry ``−m ẍ_d``, the z-down convention of Lee et al.; in z up the
feedforward enters with ``+``.) Ω_d and Ω̇_d are analytic: ḟ uses the estimated acceleration and
the reference jerk, f̈ the reference snap with the tracking error's second derivative neglected.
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
    check_feedforward,
    feedforward_estimate,
    positive_gain,
)
from rotorswarm.control.laws import MIN_THRUST_FRACTION, geotrack_gains, geotrack_torque, keep_thrust_up
from rotorswarm.control.registry import register_controller
from rotorswarm.geometry import E3, attitude_from_thrust_and_yaw


@register_controller("geotrack", "geometric tracking on SE(3), thesis 2.2.3 (Lee et al. 2010)")
@dataclass
class GeoTrack(Controller):
    """Geometric tracking controller. Gains are per axis; defaults scale with the model's mass, inertia and
    motor lag (:func:`~rotorswarm.control.base.actuator_time_scale`). ``acceleration_feedforward``:
    ``"measured"`` (the estimated acceleration in ḟ, f̈) or ``"reference"``
    (:func:`~rotorswarm.control.base.feedforward_estimate`)."""

    kx: np.ndarray | float | None = None
    kv: np.ndarray | float | None = None
    kR: np.ndarray | float | None = None
    kW: np.ndarray | float | None = None
    min_thrust_fraction: float = MIN_THRUST_FRACTION
    acceleration_feedforward: str = "measured"
    _Kx: np.ndarray = field(init=False, repr=False)

    per_vehicle_model: ClassVar[bool] = True

    def __post_init__(self) -> None:
        # A per-vehicle model gives per-vehicle default gains, (N, 3); one model gives (3,) as always.
        # Defaults: one design scaled by mass, inertia and the actuators' lag (actuator_time_scale).
        d = geotrack_gains(self.model)
        shape = (self.n, 3) if self.model.per_vehicle else 3
        self._Kx = positive_gain("geotrack.kx", d["kx"] if self.kx is None else self.kx, shape)
        self._Kv = positive_gain("geotrack.kv", d["kv"] if self.kv is None else self.kv, shape)
        self._KR = positive_gain("geotrack.kR", d["kR"] if self.kR is None else self.kR, shape)
        self._KW = positive_gain("geotrack.kW", d["kW"] if self.kW is None else self.kW, shape)
        check_feedforward("geotrack", self.acceleration_feedforward)

    @property
    def gains(self) -> dict[str, np.ndarray]:
        """The gains flown: ``kx``, ``kv`` (position) and ``kR``, ``kW`` (attitude), each (3,) or (N, 3)."""
        return {"kx": self._Kx, "kv": self._Kv, "kR": self._KR, "kW": self._KW}

    def desired_force(self, est: StateEstimate, ref: Reference) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``f`` of (2.16)/(2.18) and its first two time derivatives."""
        m, g = self.model.mass_column, self.model.gravity
        ex = est.position - ref.position
        ev = est.velocity - ref.velocity
        measured = feedforward_estimate("geotrack", self.acceleration_feedforward, est).acceleration
        acc = ref.acceleration if measured is None else measured
        ea = acc - ref.acceleration
        f = -self._Kx * ex - self._Kv * ev + m * g * E3 + m * ref.acceleration
        df = -self._Kx * ev - self._Kv * ea + m * ref.jerk
        ddf = -self._Kx * ea + m * ref.snap
        return f, df, ddf

    def attitude_reference(
        self, est: StateEstimate, ref: Reference
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``R_d``, ``Ω_d``, ``Ω̇_d`` of (2.17)–(2.19) and the thrust ``T = f · R e3`` (2.16), with ``f`` of
        :meth:`desired_force` kept up (:func:`~rotorswarm.control.laws.keep_thrust_up`, by
        ``min_thrust_fraction``). What a bridge hands a flight controller's attitude or rate input."""
        f, df, ddf = self.desired_force(est, ref)
        keep_thrust_up(f, self.model.mass, self.model.gravity, self.min_thrust_fraction)
        Rd, Wd, dWd = attitude_from_thrust_and_yaw(f, df, ddf, ref.yaw, ref.yaw_rate, ref.yaw_acceleration)
        thrust = np.maximum(np.vecdot(f, est.attitude[:, :, 2]), 0.0)
        return Rd, Wd, dWd, thrust

    def update(self, t: float, est: StateEstimate, ref: Reference) -> Command:
        Rd, Wd, dWd, thrust = self.attitude_reference(est, ref)
        torque, eR, eW = geotrack_torque(
            self.model, est.attitude, est.angular_velocity, Rd, Wd, dWd, self._KR, self._KW
        )
        self.telemetry = {"attitude_ref": Rd, "e_R": eR, "e_W": eW}
        return Command(thrust, torque)
