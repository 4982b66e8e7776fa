"""Controller-model mismatch (thesis 3.6.1, 4.7): wrong mass, CAD inertia, off-centre mass.

The controller is given ``nominal_mass`` and ``nominal_inertia``; the plant keeps the airframe's true
values. Two plant-only imperfections are modelled as well:

* ``com_offset_m``: the centre of mass sits off the geometric centre (body frame), so equal rotor
  thrusts produce a torque ``−c × T e3``.
* ``thrust_tilt_deg``: every rotor axis leans by (roll, pitch) in the body frame, as bent arms or a
  frame (markers, IMU) mounted askew relative to the rotor plane do.

Why both: at a hover equilibrium the net force vanishes, so the thrust must point straight up; an
off-centre mass alone therefore cannot tilt a hovering vehicle — it only forces a steady attitude
error in a controller without integral action. The thesis's steady hover tilt of ≈3° pitch and
−1° roll (3.6.1) is what a body frame leaning against the thrust axis shows, so the thrust-axis
tilt is where that tilt comes from in this model.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rotorswarm.errors import ConfigError


@dataclass(frozen=True)
class ModelMismatch:
    """What the controller believes and how the plant is imperfect (see the module docstring).

    Each field holds one value for every vehicle or, for the independent trials of a batched sweep, one
    per vehicle (a leading vehicle axis).

    Parameters
    ----------
    nominal_mass : float or ndarray, shape (N,), optional
        The controller's mass (kg); default the airframe's.
    nominal_inertia : ndarray, shape (3, 3) or (N, 3, 3), optional
        The controller's inertia (kg m²); default the airframe's.
    com_offset_m : ndarray, shape (3,) or (N, 3)
        Centre of mass relative to the geometric centre, body frame (m).
    thrust_tilt_deg : ndarray, shape (2,) or (N, 2)
        Roll and pitch by which every rotor axis leans (deg).
    """

    nominal_mass: float | np.ndarray | None = None
    nominal_inertia: np.ndarray | None = None
    com_offset_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    thrust_tilt_deg: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def __post_init__(self) -> None:
        if self.nominal_mass is not None and not np.all(np.asarray(self.nominal_mass, float) > 0):
            raise ConfigError("disturbances.mismatch.nominal_mass_kg", f"must be > 0, got {self.nominal_mass}")
        if self.nominal_inertia is not None:
            J = np.asarray(self.nominal_inertia, float)
            if J.shape[-2:] != (3, 3) or J.ndim not in (2, 3):
                raise ConfigError("disturbances.mismatch.nominal_inertia_kg_m2", "must be positive definite")
            Js = J.reshape(-1, 3, 3)
            if np.linalg.eigvalsh(0.5 * (Js + np.swapaxes(Js, 1, 2))).min() <= 0:
                raise ConfigError("disturbances.mismatch.nominal_inertia_kg_m2", "must be positive definite")

    @property
    def thrust_tilt_rad(self) -> np.ndarray:
        return np.deg2rad(np.asarray(self.thrust_tilt_deg, float))
