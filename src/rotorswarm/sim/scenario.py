"""Scenarios: a vehicle, a controller, disturbances, sensing, a reference and a duration, in TOML.

A scenario file is validated completely before anything flies; every error names its field. The
built-in scenarios live in ``rotorswarm/scenarios/*.toml``; copy one to start your own.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.config import Table, load_toml, toml_file
from rotorswarm.control.obstacles import Box, Cylinder, ObstacleMap, StaticObstacles
from rotorswarm.control.planner import PlannerLimits, PlannerWeights, TrajectoryPlanner
from rotorswarm.disturbance.battery import Battery
from rotorswarm.disturbance.mismatch import ModelMismatch
from rotorswarm.disturbance.wind import ConstantWind, DrydenTurbulence, Gust, WindField
from rotorswarm.disturbance.wrench import ScheduledWrench, WrenchStep
from rotorswarm.errors import ConfigError
from rotorswarm.formation.case import FormationCase, grid_start
from rotorswarm.formation.metrics import is_planar
from rotorswarm.formation.stack import FormationController
from rotorswarm.geometry import euler_to_rotation
from rotorswarm.sensing.imu import IMU
from rotorswarm.sensing.imu import NOISE_FIELDS as IMU_NOISE_FIELDS
from rotorswarm.sim.assembly import FlightSpec, SensingSpec, assemble
from rotorswarm.sim.formation import formation_flight
from rotorswarm.sim.runner import Disturbances, Simulation
from rotorswarm.trajectory import Circle, Hover, Lemniscate, Waypoints
from rotorswarm.vehicle.airframe import Airframe, load_airframe

TOP_FIELDS = {
    "name",
    "description",
    "airframe",
    "controller",
    "controller_params",
    "duration_s",
    "seed",
    "initial",
    "rates",
    "reference",
    "sensing",
    "disturbances",
    "metrics",
    "planner",
    "obstacles",
    "formation",
}
FORMATION_CONTROLLER = "formation"  # the per-UAV stack of 5.3 (not in the controller registry: it needs a shape)
FORMATION_FIELDS = {"shape", "agents", "start_m", "altitude_m", "nominal_mass_scale"}


@dataclass
class Scenario:
    """A parsed, validated scenario. ``table`` keeps the raw data for writing it back out."""

    name: str
    description: str
    airframe: Airframe
    controller: str
    controller_params: dict[str, Any]
    duration: float
    seed: int
    table: dict[str, Any]
    source: str | None = None
    metrics: dict[str, float] = field(default_factory=dict)
    formation: FormationCase | None = None  # a ``[formation]`` scenario: N vehicles flying to a shape
    # The simulation built when the scenario was checked, handed out by the first build_simulation() that
    # asks for the same controller and seed (so a checked scenario is not built a second time to fly it).
    _checked: tuple[tuple[str, int], Simulation] | None = field(default=None, repr=False, compare=False)

    def with_controller(self, name: str) -> Scenario:
        from dataclasses import replace

        if self.formation is not None and name != FORMATION_CONTROLLER:
            raise ConfigError(
                "controller", f"a [formation] scenario is flown by {FORMATION_CONTROLLER!r}, not {name!r}"
            )
        params = self.controller_params if name == self.controller else {}
        return replace(self, controller=name, controller_params=params, _checked=None)

    def checked(self) -> Scenario:
        """This scenario after building it once (every field checked); the next flight takes that build."""
        if self._checked is None or self._checked[0] != (self.controller, self.seed):
            self._checked = ((self.controller, self.seed), _assemble(self, None))
        return self


def builtin_scenario_dir() -> Path:
    return Path(str(resources.files("rotorswarm") / "scenarios"))


def list_scenarios() -> list[str]:
    return sorted(p.stem for p in builtin_scenario_dir().glob("*.toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a built-in scenario by name or a scenario file by path, and validate all of it."""
    p = toml_file(name_or_path, builtin_scenario_dir(), "scenario")
    return scenario_from_table(load_toml(p), source=p.name)


def scenario_from_table(data: dict[str, Any], source: str | None = None) -> Scenario:
    t = Table(data, "", source)
    t.check_unknown(TOP_FIELDS)
    try:
        airframe = load_airframe(t.string("airframe"))
    except ConfigError as exc:
        raise ConfigError("airframe", str(exc), source) from None
    formation = t.has("formation")
    controller = t.string("controller", FORMATION_CONTROLLER if formation else None)
    if formation and controller != FORMATION_CONTROLLER:
        raise t.error("controller", f"a [formation] scenario is flown by {FORMATION_CONTROLLER!r}, got {controller!r}")
    sc = Scenario(
        name=t.string("name"),
        description=t.string("description", ""),
        airframe=airframe,
        controller=controller,
        controller_params=dict(t.raw("controller_params", {})),
        duration=t.number("duration_s", positive=True),
        seed=int(t.number("seed", 0, nonnegative=True)),
        table=data,
        source=source,
        metrics={k: float(v) for k, v in t.raw("metrics", {}).items()},
    )
    if formation:
        sc.formation = _formation(t, sc)
    return sc.checked()  # built once now, so every field is checked before anything flies


def _reference(t: Table):
    kind = t.string("type", choices=("hover", "circle", "waypoints", "lemniscate"))
    if kind == "lemniscate":
        t.check_unknown({"type", "speed_m_s", "start_s", "duration_s"})
        return Lemniscate(
            t.number("speed_m_s", 1.25, positive=True),
            t.number("duration_s", 60.0, positive=True),
            t.number("start_s", 0.0, nonnegative=True),
        )
    if kind == "hover":
        t.check_unknown({"type", "position_m", "yaw_deg"})
        return Hover(t.vector("position_m"), np.deg2rad(t.number("yaw_deg", 0.0)))
    if kind == "circle":
        t.check_unknown({"type", "center_m", "radius_m", "speed_m_s", "ramp_s", "yaw_deg"})
        return Circle(
            t.vector("center_m"),
            t.number("radius_m", positive=True),
            t.number("speed_m_s", positive=True),
            np.deg2rad(t.number("yaw_deg", 0.0)),
            t.number("ramp_s", 0.0, nonnegative=True),
        )
    t.check_unknown({"type", "points_m", "hold_s", "transition_s", "yaw_deg", "start_s"})
    pts = t.raw("points_m")
    if not isinstance(pts, list) or not pts:
        raise t.error("points_m", "must be a non-empty list of [x, y, z]")
    arr = np.array([Table({"p": q}, t._name(f"points_m[{i}]"), t.source).vector("p") for i, q in enumerate(pts)])
    return Waypoints(
        arr,
        t.number("hold_s", positive=True),
        t.number("transition_s", 0.0, nonnegative=True),
        np.deg2rad(t.number("yaw_deg", 0.0)),
        t.number("start_s", 0.0, nonnegative=True),
    )


def _mismatch(t: Table, af: Airframe) -> ModelMismatch:
    t.check_unknown({"nominal_mass_kg", "nominal_inertia_kg_m2", "inertia_scale", "com_offset_m", "thrust_tilt_deg"})
    J = None
    if t.has("nominal_inertia_kg_m2"):
        J = np.diag(t.vector("nominal_inertia_kg_m2", positive=True))
    elif t.has("inertia_scale"):
        J = np.diag(np.diag(af.inertia) * t.vector("inertia_scale", positive=True))
    return ModelMismatch(
        nominal_mass=t.number("nominal_mass_kg", positive=True) if t.has("nominal_mass_kg") else None,
        nominal_inertia=J,
        com_offset_m=t.vector("com_offset_m", default=[0.0, 0.0, 0.0]),
        thrust_tilt_deg=t.vector("thrust_tilt_deg", 2, default=[0.0, 0.0]),
    )


def _disturbances(t: Table, n: int, rng: np.random.Generator, dt_dist: float) -> Disturbances:
    t.check_unknown({"mismatch", "wind", "gusts", "dryden", "wrench", "battery", "rate_hz"})
    wind_t = t.table("wind", {})
    wind_t.check_unknown({"velocity_m_s"})
    gusts = []
    for g in t.tables("gusts"):
        g.check_unknown({"t_on_s", "t_off_s", "velocity_m_s", "ramp_s"})
        gusts.append(
            Gust(
                g.number("t_on_s", nonnegative=True),
                g.number("t_off_s", positive=True),
                g.vector("velocity_m_s"),
                g.number("ramp_s", 0.5, nonnegative=True),
            )
        )
    turb = None
    if t.has("dryden"):
        d = t.table("dryden")
        d.check_unknown({"sigma_m_s", "length_m", "mean_speed_m_s", "direction"})
        turb = DrydenTurbulence(
            d.vector("sigma_m_s"),
            d.vector("length_m", positive=True),
            d.number("mean_speed_m_s", positive=True),
            dt_dist,
            d.vector("direction", default=[1.0, 0.0, 0.0]),
            n=n,
            rng=rng,
        )
    steps = []
    for w in t.tables("wrench"):
        w.check_unknown({"t_on_s", "t_off_s", "force_N", "torque_Nm"})
        t_off = w.number("t_off_s", positive=True) if w.has("t_off_s") else float("inf")
        steps.append(
            WrenchStep(
                w.number("t_on_s", nonnegative=True),
                t_off,
                w.vector("force_N", default=[0.0, 0.0, 0.0]),
                w.vector("torque_Nm", default=[0.0, 0.0, 0.0]),
            )
        )
    b = t.table("battery", {})
    b.check_unknown({"efficiency_full", "efficiency_empty", "n_trials", "trial", "drain_per_s"})
    battery = Battery(
        b.number("efficiency_full", 1.0),
        b.number("efficiency_empty", 1.0),
        int(b.number("n_trials", 1, positive=True)),
        int(b.number("trial", 0, nonnegative=True)),
        b.number("drain_per_s", 0.0, nonnegative=True),
    )
    return Disturbances(
        wind=WindField(ConstantWind(wind_t.vector("velocity_m_s", default=[0.0, 0.0, 0.0])), tuple(gusts), turb, n),
        wrench=ScheduledWrench(tuple(steps)),
        battery=battery,
        rate_hz=t.number("rate_hz", 100.0, positive=True),
    )


def _sensing(t: Table) -> SensingSpec:
    t.check_unknown({"mode", "mocap", "imu", "attitude_filter", "velocity_cutoff_hz", "accel_cutoff_hz"})
    mode = t.string("mode", "perfect", choices=("perfect", "realistic"))
    d = SensingSpec()
    mc = t.table("mocap", {})
    mc.check_unknown({"rate_hz", "latency_s", "position_noise_m", "attitude_noise_deg"})
    it = t.table("imu", {})
    it.check_unknown({"rate_hz", *IMU_NOISE_FIELDS})
    af = t.table("attitude_filter", {})
    af.check_unknown({"k_p", "k_i"})
    defaults = IMU.__dataclass_fields__
    return SensingSpec(
        realistic=mode == "realistic",
        mocap_hz=mc.number("rate_hz", d.mocap_hz, positive=True),
        latency_s=mc.number("latency_s", d.latency_s, nonnegative=True),
        position_noise_m=mc.number("position_noise_m", d.position_noise_m, nonnegative=True),
        attitude_noise_deg=mc.number("attitude_noise_deg", d.attitude_noise_deg, nonnegative=True),
        imu_hz=it.number("rate_hz", d.imu_hz, positive=True),
        imu_noise={k: it.number(k, defaults[k].default, nonnegative=True) for k in IMU_NOISE_FIELDS},
        velocity_cutoff_hz=t.number("velocity_cutoff_hz", d.velocity_cutoff_hz, positive=True),
        attitude_k_p=af.number("k_p", d.attitude_k_p, nonnegative=True),
        attitude_k_i=af.number("k_i", d.attitude_k_i, nonnegative=True),
        accel_cutoff_hz=t.number("accel_cutoff_hz", d.accel_cutoff_hz, positive=True),
    )


def _obstacle_planner(t: Table, target, obstacle_map: ObstacleMap | None):
    """The obstacle NMPC of 4.6 as an online planner in front of the controller (thesis 1.2, 4.8)."""
    from rotorswarm.mpc.limits import OBSTACLE_LIMITS, OBSTACLE_WEIGHTS, MPCLimits
    from rotorswarm.mpc.obstacle_nlp import ObstacleNMPC
    from rotorswarm.mpc.obstacle_planner import ObstaclePlanner

    t.check_unknown({"type", "solver", "rate_hz", "input_weight", "terminal_weight", "limits"})
    lim = t.raw("limits", {})
    if not isinstance(lim, dict):
        raise t.error("limits", "must be a table")
    nmpc = ObstacleNMPC(
        limits=MPCLimits.from_table(lim, t._name("limits")) if lim else OBSTACLE_LIMITS,
        input_weight=t.number("input_weight", OBSTACLE_WEIGHTS["input_weight"], positive=True),
        terminal=tuple(
            t.vector("terminal_weight", 2, default=list(OBSTACLE_WEIGHTS["terminal_weight"]), positive=True)
        ),
    )
    return ObstaclePlanner(
        target,
        StaticObstacles(obstacle_map or ObstacleMap()),
        nmpc,
        rate_hz=t.number("rate_hz", 50.0, positive=True),
        solver=t.string("solver", "sqp", choices=("sqp", "ipopt")),
    )


def _planner(t: Table, target) -> TrajectoryPlanner:
    """The MPC planner of 3.5 in front of the controller; the scenario's reference becomes its target."""
    t.check_unknown({"type", "mode", "dt_s", "horizon", "rate_hz", "limits", "weights"})
    if t.string("type", "jerk", choices=("jerk", "obstacle")) != "jerk":
        raise t.error("type", "internal: obstacle planners are built elsewhere")
    lim = t.table("limits", {})
    lim.check_unknown({"jerk_m_s3", "acceleration_m_s2", "velocity_m_s", "position_min_m", "position_max_m"})
    d = PlannerLimits()
    limits = PlannerLimits(
        jerk=lim.vector("jerk_m_s3", default=d.jerk.tolist(), positive=True),
        acceleration=lim.vector("acceleration_m_s2", default=d.acceleration.tolist(), positive=True),
        velocity=lim.vector("velocity_m_s", default=d.velocity.tolist(), positive=True),
        position_min=lim.vector("position_min_m", default=d.position_min.tolist()),
        position_max=lim.vector("position_max_m", default=d.position_max.tolist()),
    )
    w = t.table("weights", {})
    w.check_unknown({"jerk", "waypoint_terminal", "path_stage"})
    dw = PlannerWeights()
    weights = PlannerWeights(
        jerk=w.number("jerk", dw.jerk, positive=True),
        waypoint_terminal=tuple(w.vector("waypoint_terminal", default=list(dw.waypoint_terminal))),
        path_stage=tuple(w.vector("path_stage", default=list(dw.path_stage))),
    )
    horizon = t.number("horizon", 20, positive=True)
    if horizon != int(horizon):
        raise t.error("horizon", f"must be a whole number, got {horizon}")
    return TrajectoryPlanner(
        target,
        t.number("dt_s", 0.05, positive=True),
        int(horizon),
        t.number("rate_hz", 20.0, positive=True),
        limits,
        weights,
        t.string("mode", "auto", choices=("auto", "waypoint", "path")),
    )


def _obstacles(t: Table) -> ObstacleMap:
    """``[[obstacles.boxes]]`` (center_m [x, y], size_m [lx, ly], height_m) and ``[[obstacles.cylinders]]``
    (center_m, radius_m, height_m)."""
    t.check_unknown({"boxes", "cylinders"})
    boxes = []
    for b in t.tables("boxes"):
        b.check_unknown({"center_m", "size_m", "height_m"})
        c, sz = b.vector("center_m", 2), b.vector("size_m", 2, positive=True)
        boxes.append(Box((float(c[0]), float(c[1])), (float(sz[0]), float(sz[1])), b.number("height_m", positive=True)))
    cyls = []
    for c in t.tables("cylinders"):
        c.check_unknown({"center_m", "radius_m", "height_m"})
        xy = c.vector("center_m", 2)
        cyls.append(
            Cylinder(
                (float(xy[0]), float(xy[1])), c.number("radius_m", positive=True), c.number("height_m", positive=True)
            )
        )
    return ObstacleMap(tuple(boxes), tuple(cyls))


def _formation(t: Table, sc: Scenario) -> FormationCase:
    """``[formation]``: ``shape`` (a shape specification, any registered type: see
    :mod:`rotorswarm.formation.specs`), ``agents`` or ``start_m`` (their start positions; default a grid
    below the shape's centre), ``altitude_m`` (of a 2D shape, default 1 m), ``nominal_mass_scale`` (what the
    vehicles' software believes of their mass, default 0.9). ``controller_params`` are the formation stack's
    (:class:`~rotorswarm.formation.stack.FormationController`); ``[sensing] mode`` realistic or perfect;
    ``[rates] control_hz`` the attitude loop's rate."""
    from rotorswarm.formation.specs import shape_from_spec, spec_center

    f = t.table("formation")
    f.check_unknown(FORMATION_FIELDS)
    for key in ("disturbances", "reference", "planner", "obstacles", "initial"):
        if t.has(key):
            raise t.error(key, "not used by a [formation] scenario (its vehicles and wind are the formation case's)")
    altitude = f.number("altitude_m", 1.0, positive=True)
    spec = f.raw("shape")
    shape, _ = shape_from_spec(spec, f._name("shape"), altitude)
    planar = is_planar(shape)
    if f.has("start_m"):
        pts = f.raw("start_m")
        if not isinstance(pts, list) or len(pts) < 2:
            raise f.error("start_m", "must be a list of at least 2 [x, y, z] positions")
        start = np.array([Table({"p": q}, f._name(f"start_m[{i}]"), t.source).vector("p") for i, q in enumerate(pts)])
        if f.has("agents") and f.number("agents") != len(start):
            raise f.error("agents", f"is {f.number('agents'):g} but start_m has {len(start)} positions")
    else:
        n = f.number("agents", positive=True)
        if n != int(n) or not 2 <= n <= 1000:
            raise f.error("agents", f"must be a whole number of UAVs from 2 to 1000, got {n:g}")
        c = spec_center(spec, altitude)
        start = grid_start(int(n), float(c[2]) if not planar else altitude, seed=sc.seed)
        start[:, :2] += c[:2]
    params = dict(sc.controller_params)
    allowed = {fl.name for fl in fields(FormationController) if fl.init} - {"model", "n", "rate_hz", "shape"}
    for key in params:
        if key not in allowed:
            raise ConfigError(
                f"controller_params.{key}", f"not a parameter of the formation stack ({', '.join(sorted(allowed))})"
            )
    sensing = t.table("sensing", {})
    rates = t.table("rates", {})
    return FormationCase(
        sc.name,
        shape,
        start,
        duration=sc.duration,
        altitude=altitude if planar else None,
        airframe=t.string("airframe"),
        realistic=sensing.string("mode", "perfect", choices=("perfect", "realistic")) == "realistic",
        nominal_mass_scale=f.number("nominal_mass_scale", 0.9, positive=True),
        seed=sc.seed,
        rate_hz=rates.number("control_hz", 100.0, positive=True),
        extra=params,
    )


def flight_spec(sc: Scenario, seed: int | None = None) -> FlightSpec:
    """What a scenario flies, checked field by field: the input of :func:`rotorswarm.sim.assembly.assemble`."""
    t = Table(sc.table, "", sc.source)
    af = sc.airframe
    rates = t.table("rates", {})
    rates.check_unknown({"physics_hz", "control_hz", "log_hz"})
    physics_hz = rates.number("physics_hz", 1000.0, positive=True)
    control_hz = rates.number("control_hz", 100.0, positive=True)
    if control_hz > physics_hz:
        raise rates.error("control_hz", f"must not exceed physics_hz ({physics_hz:g})")
    dist_t = t.table("disturbances", {})
    mm = _mismatch(dist_t.table("mismatch", {}), af)
    dist_dt = 1.0 / dist_t.number("rate_hz", 100.0, positive=True)
    _disturbances(dist_t, 1, np.random.default_rng(0), dist_dt)  # checked now; built from the flight's generator
    init = t.table("initial", {})
    init.check_unknown({"position_m", "velocity_m_s", "attitude_rpy_deg", "angular_velocity_rad_s"})
    rpy = np.deg2rad(init.vector("attitude_rpy_deg", default=[0.0, 0.0, 0.0]))
    start = init.vector("position_m", default=[0.0, 0.0, 1.0])
    ctrl_params = dict(sc.controller_params)
    obstacle_planner = t.has("planner") and t.table("planner").raw("type", "jerk") == "obstacle"
    obstacle_map = None
    if t.has("obstacles"):
        if sc.controller != "obstacle-mpc" and not obstacle_planner:
            raise t.error(
                "obstacles",
                "obstacles are flown by the obstacle-mpc controller or an obstacle planner "
                '([planner] type = "obstacle")',
            )
        obstacle_map = _obstacles(t.table("obstacles"))
        ref_t = t.table("reference")
        goal = ref_t.vector("position_m") if ref_t.has("position_m") else None
        if goal is not None:
            obstacle_map.check_route(start, goal)
        if sc.controller == "obstacle-mpc":
            ctrl_params["obstacles"] = StaticObstacles(obstacle_map)
    sensing = _sensing(t.table("sensing", {}))
    reference = _reference(t.table("reference"))
    if obstacle_planner:
        reference = _obstacle_planner(t.table("planner"), reference, obstacle_map)
    elif t.has("planner"):
        reference = _planner(t.table("planner"), reference)
    return FlightSpec(
        airframe=af,
        controller=sc.controller,
        controller_params=ctrl_params,
        reference=reference,
        start=start,
        velocity=init.vector("velocity_m_s", default=[0.0, 0.0, 0.0]),
        attitude=euler_to_rotation(*rpy),
        angular_velocity=init.vector("angular_velocity_rad_s", default=[0.0, 0.0, 0.0]),
        mismatch=mm,
        disturbances=lambda rng: _disturbances(dist_t, 1, rng, dist_dt),
        sensing=sensing,
        seed=sc.seed if seed is None else seed,
        physics_hz=physics_hz,
        control_hz=control_hz,
        log_hz=rates.number("log_hz", 100.0, positive=True),
    )


def _assemble(sc: Scenario, seed: int | None) -> Simulation:
    if sc.formation is not None:
        case = sc.formation if seed is None else replace(sc.formation, seed=seed)
        log_hz = Table(sc.table, "", sc.source).table("rates", {}).number("log_hz", 100.0, positive=True)
        return assemble(formation_flight(case, log_hz=log_hz))
    return assemble(flight_spec(sc, seed))


def build_simulation(sc: Scenario, seed: int | None = None) -> Simulation:
    """Assemble plant, controller, allocator, sensing, disturbances and reference for a scenario.

    The simulation built when the scenario was loaded and checked is handed out the first time it fits.
    """
    key = (sc.controller, sc.seed if seed is None else seed)
    if sc._checked is not None and sc._checked[0] == key:
        sim, sc._checked = sc._checked[1], None
        return sim
    return _assemble(sc, seed)
