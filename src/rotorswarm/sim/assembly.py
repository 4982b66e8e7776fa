"""The one assembly path: a :class:`FlightSpec` (what to fly) becomes a :class:`~rotorswarm.sim.runner.Simulation`.

Data flow one way, as in the runner: scenario → plant and disturbances → sensing → controller stack →
allocation → plant. Every flight is built here: scenario files (``rotorswarm fly``,
:mod:`rotorswarm.sim.scenario`), the thesis's experiments (:mod:`rotorswarm.experiments`), the formation
simulations (:mod:`rotorswarm.sim.formation`), the swarm's world process and the draw-and-fly page.

The random draws of a flight come from one generator seeded by ``FlightSpec.seed``, in a fixed order:
the per-vehicle plant variation, then the disturbances (turbulence), then the sensors (noise, biases).
A batch of independent trials flown as the vehicles of one flight (:mod:`rotorswarm.sweep`) gives
``FlightSpec.seeds`` instead: one generator per vehicle
(:class:`~rotorswarm.sensing.generators.VehicleGenerators`), drawn in the same order, so that each
vehicle draws what its trial flown alone draws.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rotorswarm.control.base import Controller, VehicleModel
from rotorswarm.control.registry import make_controller
from rotorswarm.disturbance.mismatch import ModelMismatch
from rotorswarm.errors import ConfigError
from rotorswarm.sensing.attitude import ComplementaryFilter
from rotorswarm.sensing.estimator import Estimator
from rotorswarm.sensing.generators import VehicleGenerators
from rotorswarm.sensing.imu import IMU
from rotorswarm.sensing.mocap import MotionCapture, VelocityFilter
from rotorswarm.sim.clock import Clock
from rotorswarm.sim.runner import Disturbances, Simulation
from rotorswarm.trajectory import Trajectory
from rotorswarm.vehicle.airframe import Airframe
from rotorswarm.vehicle.allocation import Allocator
from rotorswarm.vehicle.dynamics import Multirotors, PlantParameters, make_state

ControllerFactory = Callable[[VehicleModel, int, float], Controller]


@dataclass(frozen=True)
class SensingSpec:
    """The sensing chain of 2.2.1: motion capture, IMU, velocity filter, complementary filter.

    ``realistic=False`` gives the controller the true state (the perfect-state switch). The defaults are
    the ones every built-in flight uses (the thesis's lab: capture at 120 Hz with 8 ms latency).

    Parameters
    ----------
    realistic : bool
        Estimate the state from the sensors (True) or give the controller the true state (False).
    mocap_hz : float
        Motion-capture rate (Hz).
    latency_s : float
        Motion-capture latency (s).
    position_noise_m : float
        Motion-capture position noise, standard deviation (m).
    attitude_noise_deg : float
        Motion-capture attitude noise, standard deviation (deg).
    imu_hz : float
        IMU rate (Hz).
    imu_noise : dict of str to float
        IMU noise and bias fields (:class:`~rotorswarm.sensing.imu.IMU`) → value; the IMU's defaults
        for the others.
    velocity_cutoff_hz : float
        Cut-off of the filtered-difference velocity (Hz).
    attitude_k_p, attitude_k_i : float
        Gains of the complementary filter on SO(3).
    accel_cutoff_hz : float
        Cut-off of the acceleration estimate's filter (Hz).
    rotor_telemetry : bool
        The vehicles report their rotor speeds (ESC telemetry) to the controller's observer
        (:class:`~rotorswarm.sim.runner.Simulation`); with either sensing mode.
    """

    realistic: bool = False
    mocap_hz: float = 120.0
    latency_s: float = 0.008
    position_noise_m: float = 0.0005
    attitude_noise_deg: float = 0.1
    imu_hz: float = 120.0
    imu_noise: dict[str, float] = field(default_factory=dict)  # IMU field → value (defaults: IMU's)
    velocity_cutoff_hz: float = 12.0
    attitude_k_p: float = 5.0
    attitude_k_i: float = 0.5
    accel_cutoff_hz: float = 15.0
    rotor_telemetry: bool = False

    def estimator(self, n: int, rng: np.random.Generator | VehicleGenerators, gravity: float) -> Estimator | None:
        """The estimator for ``n`` vehicles, drawing its noise from ``rng``; None for perfect state.

        The noise fields may hold one value per vehicle, an ``(n, 1)`` column (a batched sweep's trials).
        """
        if not self.realistic:
            return None
        return Estimator(
            MotionCapture(
                n, self.mocap_hz, self.latency_s, self.position_noise_m, np.deg2rad(self.attitude_noise_deg), rng
            ),
            IMU(n, self.imu_hz, **self.imu_noise, gravity=gravity, rng=rng),
            VelocityFilter(n, self.velocity_cutoff_hz),
            ComplementaryFilter(n, self.attitude_k_p, self.attitude_k_i),
            accel_cutoff_hz=self.accel_cutoff_hz,
            gravity=gravity,
        )


@dataclass(frozen=True)
class PlantVariation:
    """Vehicle-to-vehicle spread drawn per vehicle: centre-of-mass offset (x, y) and rotor-axis lean."""

    com_offset_sd_m: float = 0.0
    thrust_tilt_sd_deg: float = 0.0

    def draw(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``(com offset (N, 3) m, thrust tilt (N, 2) rad)``."""
        com = rng.normal(0, self.com_offset_sd_m, (n, 3)) * [1, 1, 0]
        tilt = np.deg2rad(rng.normal(0, self.thrust_tilt_sd_deg, (n, 2)))
        return com, tilt


@dataclass
class FlightSpec:
    """Everything that makes one flight of ``n`` vehicles, before anything is built.

    ``controller`` is a registered controller's name (with ``controller_params``) or a factory
    ``(model, n, rate_hz) -> Controller``. ``disturbances`` is a :class:`Disturbances` or a function of the
    flight's random generator that makes one (for turbulence). ``mismatch`` gives the controller's nominal
    model and the plant's fixed imperfections; ``variation`` adds a random spread per vehicle.

    Parameters
    ----------
    airframe : Airframe
        Every vehicle's airframe.
    controller : str or callable
        A registered controller's name, or ``factory(model, n, rate_hz) -> Controller``.
    reference : Trajectory
        The reference (a :class:`~rotorswarm.trajectory.Planner` is re-planned online).
    start : ndarray, shape (N, 3) or (3,)
        Start positions (m); their number is the number of vehicles.
    controller_params : dict
        The controller's parameters, for a controller given by name.
    velocity : ndarray, shape (N, 3) or (3,), optional
        Initial velocity (m/s); default at rest.
    attitude : ndarray, shape (3, 3) or (N, 3, 3), optional
        Initial attitude; default level.
    angular_velocity : ndarray, shape (N, 3) or (3,), optional
        Initial body angular velocity (rad/s); default zero.
    mismatch : ModelMismatch
        The controller's nominal mass and inertia, the plant's centre-of-mass offset and rotor lean.
    variation : PlantVariation, optional
        A random spread of the plant per vehicle (replaces the mismatch's offset and lean).
    disturbances : Disturbances or callable, optional
        Wind, wrench and battery, or ``make(rng) -> Disturbances``; default none.
    sensing : SensingSpec
        The sensing chain (default: the perfect state).
    seed : int
        Seeds the flight's one random generator.
    seeds : sequence of int, optional
        One seed per vehicle: each vehicle draws from its own generator (independent trials batched into
        one flight); replaces ``seed``.
    plant_airframes : sequence of Airframe, optional
        The true airframe of each vehicle (same rotor count), e.g. trials with different motor lags; default
        ``airframe`` for all. The controller's model is built on ``airframe`` and ``mismatch``.
    physics_hz : float
        The plant's integration rate (Hz).
    control_hz : float
        The controller's rate (Hz), at most ``physics_hz``.
    log_hz : float
        The log rate (Hz).
    clock : Clock, optional
        The simulation's clock (default simulated time).
    """

    airframe: Airframe
    controller: str | ControllerFactory
    reference: Trajectory
    start: np.ndarray  # (N, 3) positions (m)
    controller_params: dict[str, Any] = field(default_factory=dict)
    velocity: np.ndarray | None = None  # (N, 3) or (3,) m/s
    attitude: np.ndarray | None = None  # (3, 3) or (N, 3, 3)
    angular_velocity: np.ndarray | None = None  # (N, 3) or (3,) rad/s, body frame
    mismatch: ModelMismatch = field(default_factory=ModelMismatch)
    variation: PlantVariation | None = None
    disturbances: Disturbances | Callable[[np.random.Generator], Disturbances] | None = None
    sensing: SensingSpec = field(default_factory=SensingSpec)
    seed: int = 0
    seeds: tuple[int, ...] | None = None
    plant_airframes: tuple[Airframe, ...] | None = None
    physics_hz: float = 1000.0
    control_hz: float = 100.0
    log_hz: float = 100.0
    clock: Clock | None = None

    @property
    def n(self) -> int:
        """The number of vehicles."""
        return int(np.atleast_2d(self.start).shape[0])


def nominal_model(airframe: Airframe, mismatch: ModelMismatch) -> tuple[VehicleModel, Allocator]:
    """What the controller believes: the nominal mass and inertia, and the allocator built on them.

    With one nominal mass and inertia per vehicle the allocator is built on the airframe itself: the
    allocation (2.7)–(2.10) depends on the rotor geometry and limits only.
    """
    model = VehicleModel.of(airframe, mismatch.nominal_mass, mismatch.nominal_inertia)
    if model.per_vehicle:
        return model, Allocator(airframe)
    return model, Allocator(airframe.with_mass(model.mass).with_inertia(model.inertia))


def assemble(spec: FlightSpec) -> Simulation:
    """Build the plant, disturbances, sensing, controller and allocator of ``spec`` into a simulation.

    Parameters
    ----------
    spec : FlightSpec
        What to fly.

    Returns
    -------
    Simulation
    """
    if not spec.physics_hz > 0 or not spec.control_hz > 0:
        raise ConfigError("rates", "physics_hz and control_hz must be > 0")
    if spec.control_hz > spec.physics_hz:
        raise ConfigError("rates.control_hz", f"must not exceed physics_hz ({spec.physics_hz:g})")
    af, n, mm = spec.airframe, spec.n, spec.mismatch
    if spec.seeds is not None and len(spec.seeds) != n:
        raise ConfigError("seeds", f"needs one seed per vehicle ({n}), got {len(spec.seeds)}")
    if spec.plant_airframes is not None and len(spec.plant_airframes) != n:
        raise ConfigError("plant_airframes", f"needs one airframe per vehicle ({n}), got {len(spec.plant_airframes)}")
    rng = np.random.default_rng(spec.seed) if spec.seeds is None else VehicleGenerators(spec.seeds)
    com, tilt = mm.com_offset_m, mm.thrust_tilt_rad
    if spec.variation is not None:
        com, tilt = spec.variation.draw(n, rng)
    dist = spec.disturbances(rng) if callable(spec.disturbances) else spec.disturbances or Disturbances()
    params = PlantParameters.from_airframes(
        af if spec.plant_airframes is None else list(spec.plant_airframes),
        n,
        com_offset=com,
        thrust_tilt=tilt,
        efficiency=dist.battery.efficiency(0.0),
    )
    state = make_state(
        n,
        af.n_rotors,
        position=spec.start,
        velocity=spec.velocity,
        attitude=spec.attitude,
        angular_velocity=spec.angular_velocity,
        rotor_speed=af.hover_speed(),
    )
    plant = Multirotors(params, state, dt=1.0 / spec.physics_hz)
    model, allocator = nominal_model(af, mm)
    if callable(spec.controller):
        controller = spec.controller(model, n, spec.control_hz)
    else:
        controller = make_controller(spec.controller, model, n, spec.controller_params, spec.control_hz)
    if model.per_vehicle and not controller.per_vehicle_model:
        raise ConfigError(
            "mismatch", f"controller {controller.name!r} takes one nominal mass and inertia for all vehicles"
        )
    estimator = spec.sensing.estimator(n, rng, params.gravity)
    return Simulation(
        plant,
        controller,
        allocator,
        spec.reference,
        estimator,
        dist,
        log_rate_hz=spec.log_hz,
        clock=spec.clock,
        rotor_telemetry=spec.sensing.rotor_telemetry,
    )
