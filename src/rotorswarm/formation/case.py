"""A formation flight's description, and what each UAV's software believes about its vehicle.

This module sits below both the simulation and the swarm runtime: the single-process simulation
(:mod:`rotorswarm.sim.assembly`) builds its vehicles from a :class:`FormationCase`, and each swarm agent
builds its onboard model and allocator with :func:`onboard_model` — the UAV's software imports nothing
from :mod:`rotorswarm.sim`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rotorswarm.control.base import VehicleModel
from rotorswarm.formation.shapes import Shape
from rotorswarm.vehicle.airframe import Airframe, load_airframe
from rotorswarm.vehicle.allocation import Allocator


@dataclass
class FormationCase:
    """N vehicles flying to ``shape`` from ``start`` ``(N, 3)``.

    ``extra`` holds further :class:`~rotorswarm.formation.stack.FormationController` parameters
    (``min_separation``, ``limits``, ``obstacles``, ``schedule``, …).

    Parameters
    ----------
    name : str
        The case's name (for files and tables).
    shape : Shape
        The target shape (:func:`~rotorswarm.formation.specs.shape_from_spec` builds one from a spec).
    start : ndarray, shape (N, 3)
        The vehicles' start positions (m); N ≥ 2.
    duration : float
        How long the case is flown (s).
    altitude : float or None
        The height (m) a 2D shape is flown at; None for a 3D shape.
    airframe : str
        A built-in airframe's name (or a path to an airframe file) for every vehicle.
    realistic : bool
        Motion capture and IMU with noise and latency (True) or the perfect state (False).
    nominal_mass_scale : float
        What each vehicle's software believes of its mass, as a fraction of the true mass.
    seed : int
        Seeds the vehicles' spread and the sensors' noise.
    rate_hz : float
        The attitude loop's and observer's rate (Hz); the balancing law and its MPC run at 50 Hz.
    extra : dict
        Further formation-stack parameters (see above).
    """

    name: str
    shape: Shape
    start: np.ndarray  # (N, 3)
    duration: float = 20.0
    altitude: float | None = 1.0
    airframe: str | Airframe = "hexarotor"  # a built-in airframe's name, a file's path, or the airframe
    realistic: bool = True
    nominal_mass_scale: float = 0.9
    seed: int = 0
    rate_hz: float = 100.0  # attitude control and observer; the law and its MPC run at 50 Hz
    extra: dict[str, Any] = field(default_factory=dict)


def case_airframe(name: str | Airframe) -> Airframe:
    """The case's airframe (loaded if given by name or path); the thesis's hexarotor inertia warning is
    silenced (see docs/model.md)."""
    if isinstance(name, Airframe):
        return name
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_airframe(name)


NOMINAL_INERTIA_SCALE = 0.9  # the formation vehicles' software believes an inertia 10 % low


def onboard_model(case: FormationCase, af: Airframe | None = None) -> tuple[VehicleModel, Allocator]:
    """What each UAV's software believes about its vehicle: the nominal (wrong) mass and inertia, its motors'
    time constant (their data sheet's, as the single-process simulation's controllers have it through
    :func:`~rotorswarm.sim.assembly.nominal_model`), and the allocator built on them."""
    af = case_airframe(case.airframe) if af is None else af
    model = VehicleModel.of(af, af.mass * case.nominal_mass_scale, af.inertia * NOMINAL_INERTIA_SCALE)
    return model, Allocator(af.with_mass(model.mass).with_inertia(model.inertia))


def grid_start(n: int, altitude: float, spacing: float = 1.0, seed: int = 0) -> np.ndarray:
    """``n`` vehicles on a jittered grid about the origin, ``spacing`` apart, at ``altitude``: where they
    wait before a formation (the jitter, ±0.1 m, keeps them off any symmetry of the shape)."""
    cols = int(np.ceil(np.sqrt(n)))
    rng = np.random.default_rng(seed)
    pts = [((k % cols) - (cols - 1) / 2, (k // cols) - (np.ceil(n / cols) - 1) / 2) for k in range(n)]
    xy = np.array(pts) * spacing + rng.uniform(-0.1, 0.1, (n, 2))
    return np.column_stack([xy, np.full(n, altitude)])
