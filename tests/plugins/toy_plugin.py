"""A plugin from outside the package: a toy controller and a toy shape type, registered on import.

Loaded by ``tests/test_plugins.py`` through the public API (:func:`rotorswarm.plugins.load_plugin`) and
through the command line (``rotorswarm --plugin tests/plugins/toy_plugin.py …``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rotorswarm.control import Command, Controller, Reference, StateEstimate, register_controller
from rotorswarm.control.mpc import acceleration_to_command
from rotorswarm.errors import ConfigError
from rotorswarm.formation.shapes import ClosedCurve
from rotorswarm.formation.specs import ShapeType, positive, register_shape, vector


@register_controller("toy-pd", "a toy from a plugin: PD on position, the thesis's SO(3) attitude law below it")
@dataclass
class ToyPD(Controller):
    """Desired acceleration a_ref + k_p (p_ref − p) + k_d (v_ref − v), flown by ``acceleration_to_command``."""

    k_p: float = 4.0
    k_d: float = 3.0

    def update(self, t: float, est: StateEstimate, ref: Reference) -> Command:
        acc = ref.acceleration + self.k_p * (ref.position - est.position) + self.k_d * (ref.velocity - est.velocity)
        zero = np.zeros((self.n, 3))
        cmd, _ = acceleration_to_command(self.model, acc, est, ref.yaw, 12.0, np.array([14.0, 14.0, 8.0]), zero, zero)
        return cmd


def _ellipse(spec: dict, where: str, altitude: float | None) -> tuple[ClosedCurve, np.ndarray]:
    c = vector(spec, "center", (2,), where)
    a, b = positive(spec, "a", where), positive(spec, "b", where)
    if b > a:
        raise ConfigError(f"{where}.b", f"the minor semi-axis must not exceed the major one ({a}), got {b}")
    z = 0.0 if altitude is None else float(altitude)
    u = np.linspace(0.0, 2 * np.pi, 96, endpoint=False)
    pts = np.column_stack([c[0] + a * np.cos(u), c[1] + b * np.sin(u), np.full(len(u), z)])
    box = np.array([[c[0] - a, c[1] - b, np.nan], [c[0] + a, c[1] + b, np.nan]])
    return ClosedCurve(pts), box


TOY_ELLIPSE = register_shape(
    ShapeType(
        name="toy-ellipse",
        build=_ellipse,
        description="a toy from a plugin: an axis-aligned ellipse",
        fields={"center": "[x, y] (m)", "a": "major semi-axis along x (m)", "b": "minor semi-axis along y (m)"},
        points=("center",),
        lengths=("a", "b"),
    )
)
