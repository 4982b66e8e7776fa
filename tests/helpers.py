"""Shared helpers for the tests."""

from __future__ import annotations

import numpy as np

from rotorswarm.control.base import VehicleModel
from rotorswarm.vehicle.allocation import Allocator
from rotorswarm.vehicle.dynamics import Multirotors, PlantParameters, make_state


def make_loop(airframe, position=(0.0, 0.0, 1.0), attitude=None, drag=True, **plant_kw):
    """Plant, nominal model and allocator for one vehicle; ``drag=False`` makes the model perfect."""
    from dataclasses import replace

    af = airframe if drag else replace(airframe, drag_linear=np.zeros(3), drag_quadratic=0.0)
    params = PlantParameters.from_airframes(af, 1, **plant_kw)
    state = make_state(1, af.n_rotors, position=position, attitude=attitude, rotor_speed=af.hover_speed())
    return Multirotors(params, state), VehicleModel.of(af), Allocator(af)
