"""Multi-UAV formation flights in one simulation (thesis 5.4): N vehicles, the per-UAV stack of
:mod:`rotorswarm.formation.stack`, sensing and disturbances, built through the one assembly path
(:mod:`rotorswarm.sim.assembly`). The swarm's world process and the draw-and-fly page build their vehicles
here too, so that the same case and seed give the same vehicles everywhere.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rotorswarm.control.base import VehicleModel
from rotorswarm.disturbance.mismatch import ModelMismatch
from rotorswarm.disturbance.wind import ConstantWind, WindField
from rotorswarm.formation import metrics
from rotorswarm.formation.case import FormationCase, case_airframe, onboard_model
from rotorswarm.formation.metrics import BALANCE_TOLERANCE, SHAPE_TOLERANCE_M
from rotorswarm.formation.spread import DEFAULT_SPACING, DEFAULT_SPACING_S
from rotorswarm.formation.stack import FormationController
from rotorswarm.sensing.estimator import Estimator
from rotorswarm.sim.assembly import FlightSpec, PlantVariation, SensingSpec, assemble
from rotorswarm.sim.clock import Clock
from rotorswarm.sim.runner import Disturbances, SimResult, Simulation
from rotorswarm.trajectory import Hover
from rotorswarm.vehicle.allocation import Allocator
from rotorswarm.vehicle.dynamics import Multirotors

# The vehicles of a formation case: 3 mm of centre-of-mass offset and 1° of rotor lean (1 σ) per vehicle,
# motion capture at 100 Hz, and a light draught from the ceiling vents.
FORMATION_VARIATION = PlantVariation(com_offset_sd_m=0.003, thrust_tilt_sd_deg=1.0)
FORMATION_SENSING = SensingSpec(realistic=True, mocap_hz=100.0)
FORMATION_WIND_M_S = (0.3, 0.0, -0.3)


def formation_flight(case: FormationCase, clock: Clock | None = None, log_hz: float = 100.0) -> FlightSpec:
    """The flight of a formation case: its vehicles, the formation stack on each, sensing and wind."""
    af = case_airframe(case.airframe)
    n = len(case.start)
    model, _ = onboard_model(case, af)

    def stack(model: VehicleModel, n: int, rate_hz: float) -> FormationController:
        return FormationController(model, n, rate_hz, shape=case.shape, altitude=case.altitude, **case.extra)

    return FlightSpec(
        airframe=af,
        controller=stack,
        reference=Hover(np.zeros(3)),
        start=np.asarray(case.start, float),
        mismatch=ModelMismatch(nominal_mass=model.mass, nominal_inertia=model.inertia),
        variation=FORMATION_VARIATION,
        disturbances=Disturbances(wind=WindField(ConstantWind(np.array(FORMATION_WIND_M_S)), n=n)),
        sensing=FORMATION_SENSING if case.realistic else SensingSpec(),
        seed=case.seed,
        control_hz=case.rate_hz,
        log_hz=log_hz,
        clock=clock,
    )


def build_formation(case: FormationCase, clock: Clock | None = None, log_hz: float = 100.0) -> Simulation:
    """The simulation of a formation case: N vehicles, the formation stack on each, sensing and wind.

    Parameters
    ----------
    case : FormationCase
        What to fly.
    clock : Clock, optional
        The simulation's clock (default simulated time, as fast as it computes).
    log_hz : float
        The log rate (Hz).

    Returns
    -------
    Simulation
        Run it with ``sim.run(case.duration)``; :func:`formation_metrics` judges the result.
    """
    return assemble(formation_flight(case, clock, log_hz))


def formation_parts(
    case: FormationCase,
) -> tuple[Multirotors, FormationController, Allocator, Estimator | None, Disturbances]:
    """The plant (with its mismatch), the formation stack, the nominal allocator, sensing and wind of a
    case; the swarm runtime's world builds the same vehicles from the same seed."""
    sim = build_formation(case)
    assert isinstance(sim.controller, FormationController)
    return sim.plant, sim.controller, sim.allocator, sim.estimator, sim.disturbances


def formation_metrics(
    case: FormationCase, res: SimResult, shape_tol: float = SHAPE_TOLERANCE_M, balance_tol: float = BALANCE_TOLERANCE
) -> dict[str, Any]:
    """The formation metrics of a flown case (:func:`rotorswarm.formation.metrics.formation_metrics`)."""
    log = res.log
    return metrics.formation_metrics(
        log["t"],
        log["position"],
        case.shape,
        case.altitude,
        obstacles=case.extra.get("obstacles"),
        shape_tol=shape_tol,
        balance_tol=balance_tol,
        spacing=case.extra.get("spacing", DEFAULT_SPACING),
        spacing_s=case.extra.get("spacing_s", DEFAULT_SPACING_S),
    )
