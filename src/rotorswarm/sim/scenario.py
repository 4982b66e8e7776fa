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
from rotorswarm.control.planner import PlannerLimits, PlannerWeights, TrajectoryPlanner
from rotorswarm.disturbance.battery import Battery
from rotorswarm.disturbance.mismatch import ModelMismatch
from rotorswarm.disturbance.wind import ConstantWind, DrydenTurbulence, Gust, WindField
from rotorswarm.disturbance.wrench import ScheduledWrench, WrenchStep
from rotorswarm.errors import ConfigError
from rotorswarm.formation.case import FormationCase, grid_start
from rotorswarm.formation.metrics import holds_altitude
from rotorswarm.formation.stack import FormationController
from rotorswarm.geometry import euler_to_rotation
from rotorswarm.mpc.obstacles import Box, Cylinder, ObstacleMap, StaticObstacles
from rotorswarm.schema import LIMITS, SCENARIO, check_tree, short
from rotorswarm.sensing.imu import NOISE_FIELDS as IMU_NOISE_FIELDS
from rotorswarm.sim.assembly import FlightSpec, SensingSpec, assemble
from rotorswarm.sim.formation import formation_flight
from rotorswarm.sim.runner import Disturbances, Simulation
from rotorswarm.trajectory import Circle, Hover, Lemniscate, Waypoints
from rotorswarm.vehicle.airframe import Airframe, airframe_from_table, load_airframe

TOP_FIELDS = SCENARIO.children("")
FORMATION_CONTROLLER = "formation"  # the per-UAV stack of 5.3 (not in the controller registry: it needs a shape)
FORMATION_FIELDS = SCENARIO.children("formation")


@dataclass
class Scenario:
    """A parsed, validated scenario. ``table`` keeps the raw data for writing it back out.

    Made by :func:`load_scenario` or :func:`scenario_from_table`; flown by :func:`build_simulation` (or
    :func:`~rotorswarm.sim.fly.fly_scenario`).

    Parameters
    ----------
    name : str
        The scenario's name.
    description : str
        One line for ``rotorswarm list``.
    airframe : Airframe
        The vehicle.
    controller : str
        A registered controller's name (``"formation"`` for a ``[formation]`` scenario).
    controller_params : dict
        The controller's parameters.
    duration : float
        How long it is flown (s).
    seed : int
        Seeds the flight's random draws (turbulence, sensor noise).
    table : dict
        The scenario's TOML data as parsed.
    source : str, optional
        The file it was read from.
    metrics : dict of str to float
        The ``[metrics]`` options (e.g. ``settle_s``).
    formation : FormationCase, optional
        A ``[formation]`` scenario's case: N vehicles flying to a shape.
    """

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
    _capacity_checked: float | None = field(default=None, repr=False, compare=False)  # for this duration

    def with_controller(self, name: str) -> Scenario:
        """A copy flown by controller ``name`` (keeping ``controller_params`` only for the same controller)."""
        from dataclasses import replace

        if self.formation is not None and name != FORMATION_CONTROLLER:
            raise ConfigError(
                "controller", f"a [formation] scenario is flown by {FORMATION_CONTROLLER!r}, not {name!r}"
            )
        params = self.controller_params if name == self.controller else {}
        return replace(self, controller=name, controller_params=params, _checked=None, _capacity_checked=None)

    @property
    def obstacles(self) -> ObstacleMap | None:
        """The scenario's ``[obstacles]`` (a single-vehicle scenario's), or a formation's; None if it has none."""
        if self.formation is not None:
            return self.formation.extra.get("obstacles")
        t = Table(self.table, "", self.source, SCENARIO)
        return _obstacles(t.table("obstacles")) if t.has("obstacles") else None

    def checked(self) -> Scenario:
        """This scenario after building it once (every field checked); the next flight takes that build."""
        check_duration(self.duration, "duration_s", self)  # cheap, and a caller may have set it since
        if self._checked is None or self._checked[0] != (self.controller, self.seed):
            check_controller_params(self.controller, self.controller_params, self.source)
            try:
                sim = _assemble(self, None)
            except ConfigError:
                raise
            except BUILD_ERRORS as exc:
                # A controller (or another part) that refuses a value of the wrong type or shape without
                # naming it: the scenario's controller parameters are the input it comes from.
                msg = (str(exc).splitlines() or [""])[0][:200]
                raise ConfigError(_culprit(self), f"{type(exc).__name__}: {msg}", self.source) from None
            self._checked = ((self.controller, self.seed), sim)
            self._capacity_checked = None
        if self.formation is None and self._capacity_checked != self.duration:
            # Thrust and yaw authority of the true vehicle against the reference (sim/demand.py samples
            # it, vehicle/capacity.py checks it).
            from rotorswarm.sim.demand import scenario_demand
            from rotorswarm.vehicle.capacity import check_capacity

            sim = self._checked[1]
            true = self.airframe.with_mass(float(sim.plant.params.mass[0]))
            check_capacity(true, scenario_demand(sim, self.duration), self.source)
            self._capacity_checked = self.duration
        return self

    def with_duration(self, duration: Any) -> Scenario:
        """This scenario flown for ``duration`` seconds (``--duration``), checked against the schema's bounds."""
        self.duration = check_duration(duration, "--duration", self)
        return self  # the duration is not part of the build: a checked build stays valid

    def with_seed(self, seed: Any) -> Scenario:
        """This scenario flown with ``seed`` (``--seed``): a whole number in the schema's range."""
        self.seed = int(SCENARIO["seed"].check("--seed", seed, self.source))
        return self  # a build checked with another seed is not handed out (build_simulation compares seeds)


def builtin_scenario_dir() -> Path:
    return Path(str(resources.files("rotorswarm") / "scenarios"))


def list_scenarios() -> list[str]:
    """Names of the built-in scenarios (file stems), for :func:`load_scenario`.

    Returns
    -------
    list of str
    """
    return sorted(p.stem for p in builtin_scenario_dir().glob("*.toml"))


BUILD_ERRORS = (TypeError, ValueError, ArithmeticError, AttributeError, KeyError, IndexError, MemoryError)


def _culprit(sc: Scenario) -> str:
    """The controller parameter that makes the controller fail to build on its own (else ``controller_params``,
    or ``scenario`` without parameters): names the field of an error the controller did not name itself."""
    if not sc.controller_params:
        return "scenario"
    if sc.formation is None:
        from rotorswarm.control.base import VehicleModel
        from rotorswarm.control.registry import make_controller

        model = VehicleModel.of(sc.airframe, None, None)
        for key, value in sc.controller_params.items():
            try:
                make_controller(sc.controller, model, 1, {key: value})
            except BUILD_ERRORS:
                return f"controller_params.{key}"
            except ConfigError:
                pass
    return "controller_params"


def check_duration(duration: Any, name: str = "duration_s", sc: Scenario | None = None) -> float:
    """``duration`` (s) if it is in the schema's range (0, 3600] and, for ``sc``, its steps and logged samples
    are bounded (``LIMITS['physics_steps']``, ``LIMITS['log_samples']``); else a ConfigError naming ``name``."""
    d = SCENARIO["duration_s"].check_scalar(name, duration, None if sc is None else sc.source)
    if sc is not None:
        rates = Table(sc.table, "", sc.source, SCENARIO).table("rates")
        n = 1 if sc.formation is None else len(sc.formation.start)
        _check_run_size(rates, d, rates.number("physics_hz"), rates.number("log_hz"), name, n)
    return d


def _check_run_size(rates: Table, duration: float, physics_hz: float, log_hz: float, name: str, n: int = 1) -> None:
    """At most ``LIMITS['physics_steps']`` steps, and ``LIMITS['log_samples']`` samples × vehicles logged."""
    steps, samples = duration * physics_hz, duration * log_hz * n
    if steps > LIMITS["physics_steps"]:
        raise ConfigError(
            name,
            f"{duration:g} s at physics_hz {physics_hz:g} is {steps:.3g} steps, more than {LIMITS['physics_steps']:g}",
            rates.source,
        )
    if samples > LIMITS["log_samples"]:
        of = f" of {n} vehicles" if n > 1 else ""
        raise rates.error(
            "log_hz",
            f"{duration:g} s at {log_hz:g} Hz logs {samples:.3g} samples{of}, more than {LIMITS['log_samples']:g}",
        )


def _annotation_ok(annotation: Any, value: Any) -> bool | None:
    """Whether ``value`` fits a dataclass field's annotation; None when the annotation is not a simple one."""
    text = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", repr(annotation))
    kinds = set()
    for part in text.split("|"):
        base = part.split("[", 1)[0].strip()
        if base in ("float", "int"):
            kinds.add("number")
        elif base in ("np.ndarray", "ndarray", "tuple", "list", "Sequence"):
            kinds.add("array")
        elif base in ("bool", "str"):
            kinds.add(base)
        elif base != "None":
            return None
    if isinstance(value, bool):
        return "bool" in kinds
    if isinstance(value, int | float):
        return bool(kinds & {"number", "array"})
    if isinstance(value, str):
        return "str" in kinds
    if isinstance(value, list):
        stack = list(value)
        while stack:
            v = stack.pop()
            if isinstance(v, list):
                stack.extend(v)
            elif isinstance(v, bool) or not isinstance(v, int | float):
                return False
        return "array" in kinds
    return False


def check_controller_params(controller: str, params: dict[str, Any], source: str | None = None) -> None:
    """Refuse controller parameters whose type does not fit the controller's field (``k_p = "x"``), and
    non-finite numbers anywhere in them."""
    import dataclasses
    import math

    stack = [(f"controller_params.{k}", v) for k, v in params.items()]
    while stack:
        name, v = stack.pop()
        if isinstance(v, dict):
            stack.extend((f"{name}.{k}", x) for k, x in v.items())
        elif isinstance(v, list):
            stack.extend((f"{name}[{i}]", x) for i, x in enumerate(v))
        elif isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(name, f"must be finite, got {v}", source)

    from rotorswarm.control.registry import CONTROLLERS

    if controller == FORMATION_CONTROLLER:
        cls = FormationController
    elif controller in CONTROLLERS:
        cls = CONTROLLERS[controller]
    else:
        return  # the registry names the unknown controller
    types = {f.name: f.type for f in dataclasses.fields(cls) if f.init}
    for key, value in params.items():
        if key in types and _annotation_ok(types[key], value) is False:
            raise ConfigError(
                f"controller_params.{key}",
                f"must be {types[key]} (a parameter of {controller}), got {short(value)}",
                source,
            )


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a built-in scenario by name or a scenario file by path, and validate all of it.

    Parameters
    ----------
    name_or_path : str or Path
        A built-in scenario's name (:func:`list_scenarios`) or the path of a TOML file.

    Returns
    -------
    Scenario
        Checked by building it once; a bad field raises :class:`~rotorswarm.errors.ConfigError` naming it.
    """
    p = toml_file(name_or_path, builtin_scenario_dir(), "scenario")
    return scenario_from_table(load_toml(p), source=p.name)


def scenario_from_table(data: dict[str, Any], source: str | None = None) -> Scenario:
    """A scenario from its parsed TOML data (the tables of a scenario file, as a dict), validated.

    Parameters
    ----------
    data : dict
        The scenario's fields, as in a scenario file (``name``, ``airframe``, ``controller``,
        ``duration_s``, ``[reference]``, …).
    source : str, optional
        Where the data came from, for errors.

    Returns
    -------
    Scenario
    """
    check_tree(data, source)  # size and nesting bounded before any element is read
    t = Table(data, "", source, SCENARIO)
    t.check_unknown()
    try:
        raw = data.get("airframe")
        # By name or path (a scenario file), or by value (a results folder's self-contained scenario.json).
        airframe = airframe_from_table(raw, source) if isinstance(raw, dict) else load_airframe(t.string("airframe"))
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
        controller_params=dict(t.table("controller_params").data),
        duration=t.number("duration_s"),
        seed=t.integer("seed"),
        table=data,
        source=source,
        metrics=_metrics(t.table("metrics")),
    )
    if formation:
        sc.formation = _formation(t, sc)
    return sc.checked()  # built once now, so every field is checked before anything flies


def _metrics(t: Table) -> dict[str, float]:
    t.check_unknown()
    return {k: t.number(k) for k in t.data}


def _reference_table(t: Table) -> Table:
    """``[reference]`` as a table of its type (the schema's entries of that type)."""
    return t.table("reference", variant=t.table("reference").string("type"))


def _reference(t: Table):
    kind = t.variant
    t.check_unknown()
    if kind == "lemniscate":
        return Lemniscate(
            t.number("speed_m_s"),
            t.number("duration_s"),
            t.number("start_s"),
            scale=t.number("scale"),
            ramp_s=t.number("ramp_s"),
        )
    if kind == "hover":
        return Hover(t.vector("position_m"), np.deg2rad(t.number("yaw_deg")))
    if kind == "circle":
        return Circle(
            t.vector("center_m"),
            t.number("radius_m"),
            t.number("speed_m_s"),
            np.deg2rad(t.number("yaw_deg")),
            t.number("ramp_s"),
        )
    return Waypoints(
        t.points("points_m"),
        t.number("hold_s"),
        t.number("transition_s"),
        np.deg2rad(t.number("yaw_deg")),
        t.number("start_s"),
    )


def _mismatch(t: Table, af: Airframe) -> ModelMismatch:
    t.check_unknown()
    J = None
    if t.has("nominal_inertia_kg_m2"):
        J = np.diag(t.vector("nominal_inertia_kg_m2"))
    elif t.has("inertia_scale"):
        J = np.diag(np.diag(af.inertia) * t.vector("inertia_scale"))
    return ModelMismatch(
        nominal_mass=t.number("nominal_mass_kg") if t.has("nominal_mass_kg") else None,
        nominal_inertia=J,
        com_offset_m=t.vector("com_offset_m"),
        thrust_tilt_deg=t.vector("thrust_tilt_deg"),
    )


def _disturbances(t: Table, n: int, rng: np.random.Generator, dt_dist: float) -> Disturbances:
    t.check_unknown()
    wind_t = t.table("wind")
    wind_t.check_unknown()
    gusts = []
    for g in t.tables("gusts"):
        g.check_unknown()
        gusts.append(Gust(g.number("t_on_s"), g.number("t_off_s"), g.vector("velocity_m_s"), g.number("ramp_s")))
    turb = None
    if t.has("dryden"):
        d = t.table("dryden")
        d.check_unknown()
        turb = DrydenTurbulence(
            d.vector("sigma_m_s"),
            d.vector("length_m"),
            d.number("mean_speed_m_s"),
            dt_dist,
            d.vector("direction"),
            n=n,
            rng=rng,
        )
    steps = []
    for w in t.tables("wrench"):
        w.check_unknown()
        t_off = w.number("t_off_s") if w.has("t_off_s") else float("inf")
        steps.append(WrenchStep(w.number("t_on_s"), t_off, w.vector("force_N"), w.vector("torque_Nm")))
    b = t.table("battery")
    b.check_unknown()
    battery = Battery(
        b.number("efficiency_full"),
        b.number("efficiency_empty"),
        b.integer("n_trials"),
        b.integer("trial"),
        b.number("drain_per_s"),
    )
    return Disturbances(
        wind=WindField(ConstantWind(wind_t.vector("velocity_m_s")), tuple(gusts), turb, n),
        wrench=ScheduledWrench(tuple(steps)),
        battery=battery,
        rate_hz=t.number("rate_hz"),
    )


def _sensing(t: Table) -> SensingSpec:
    t.check_unknown()
    mc = t.table("mocap")
    mc.check_unknown()
    it = t.table("imu")
    it.check_unknown()
    af = t.table("attitude_filter")
    af.check_unknown()
    return SensingSpec(
        realistic=t.string("mode") == "realistic",
        mocap_hz=mc.number("rate_hz"),
        latency_s=mc.number("latency_s"),
        position_noise_m=mc.number("position_noise_m"),
        attitude_noise_deg=mc.number("attitude_noise_deg"),
        imu_hz=it.number("rate_hz"),
        imu_noise={k: it.number(k) for k in IMU_NOISE_FIELDS},
        velocity_cutoff_hz=t.number("velocity_cutoff_hz"),
        attitude_k_p=af.number("k_p"),
        attitude_k_i=af.number("k_i"),
        accel_cutoff_hz=t.number("accel_cutoff_hz"),
        rotor_telemetry=t.boolean("rotor_telemetry", False),
    )


def _obstacle_planner(t: Table, target, obstacle_map: ObstacleMap | None):
    """The obstacle NMPC of 4.6 as an online planner in front of the controller (thesis 1.2, 4.8)."""
    from rotorswarm.mpc.limits import OBSTACLE_LIMITS, MPCLimits
    from rotorswarm.mpc.obstacle_nlp import ObstacleNMPC
    from rotorswarm.mpc.obstacle_planner import ObstaclePlanner

    t.check_unknown()
    lim = t.table("limits").data
    nmpc = ObstacleNMPC(
        limits=MPCLimits.from_table(lim, t._name("limits")) if lim else OBSTACLE_LIMITS,
        input_weight=t.number("input_weight"),
        terminal=tuple(t.vector("terminal_weight")),
    )
    return ObstaclePlanner(
        target,
        StaticObstacles(obstacle_map or ObstacleMap()),
        nmpc,
        rate_hz=t.number("rate_hz"),
        solver=t.string("solver"),
        guide=t.boolean("guide", True),
        horizon_s=t.number("horizon_s"),
    )


def _planner(t: Table, target) -> TrajectoryPlanner:
    """The MPC planner of 3.5 in front of the controller; the scenario's reference becomes its target."""
    t.check_unknown()
    if t.variant != "jerk":
        raise t.error("type", "internal: obstacle planners are built elsewhere")
    lim = t.table("limits")
    lim.check_unknown()
    limits = PlannerLimits(
        jerk=lim.vector("jerk_m_s3"),
        acceleration=lim.vector("acceleration_m_s2"),
        velocity=lim.vector("velocity_m_s"),
        position_min=lim.vector("position_min_m"),
        position_max=lim.vector("position_max_m"),
    )
    w = t.table("weights")
    w.check_unknown()
    weights = PlannerWeights(
        jerk=w.number("jerk"),
        waypoint_terminal=tuple(w.vector("waypoint_terminal")),
        path_stage=tuple(w.vector("path_stage")),
    )
    return TrajectoryPlanner(
        target, t.number("dt_s"), t.integer("horizon"), t.number("rate_hz"), limits, weights, t.string("mode")
    )


def _obstacles(t: Table) -> ObstacleMap:
    """``[[obstacles.boxes]]`` (center_m [x, y], size_m [lx, ly], height_m) and ``[[obstacles.cylinders]]``
    (center_m, radius_m, height_m)."""
    t.check_unknown()
    boxes = []
    for b in t.tables("boxes"):
        b.check_unknown()
        c, sz = b.vector("center_m"), b.vector("size_m")
        boxes.append(Box((float(c[0]), float(c[1])), (float(sz[0]), float(sz[1])), b.number("height_m")))
    cyls = []
    for c in t.tables("cylinders"):
        c.check_unknown()
        xy = c.vector("center_m")
        cyls.append(Cylinder((float(xy[0]), float(xy[1])), c.number("radius_m"), c.number("height_m")))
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
    f.check_unknown()
    for key in ("disturbances", "reference", "planner", "obstacles", "initial"):
        if t.has(key):
            raise t.error(key, "not used by a [formation] scenario (its vehicles and wind are the formation case's)")
    altitude = f.number("altitude_m")
    spec = f.raw("shape")
    shape, _ = shape_from_spec(spec, f._name("shape"), altitude)
    planar = holds_altitude(shape)
    if f.has("start_m"):
        start = f.points("start_m")
        if f.has("agents") and f.integer("agents") != len(start):
            raise f.error("agents", f"is {f.integer('agents')} but start_m has {len(start)} positions")
    else:
        n = f.integer("agents")
        c = spec_center(spec, altitude)
        start = grid_start(n, float(c[2]) if not planar else altitude, seed=sc.seed)
        start[:, :2] += c[:2]
    params = dict(sc.controller_params)
    allowed = {fl.name for fl in fields(FormationController) if fl.init} - {"model", "n", "rate_hz", "shape"}
    for key in params:
        if key not in allowed:
            raise ConfigError(
                f"controller_params.{key}", f"not a parameter of the formation stack ({', '.join(sorted(allowed))})"
            )
    sensing = t.table("sensing")
    sensing.check_unknown()
    rates = t.table("rates")
    rates.check_unknown()
    _check_rates(rates, sc.duration, len(start))
    return FormationCase(
        sc.name,
        shape,
        start,
        duration=sc.duration,
        altitude=altitude if planar else None,
        airframe=sc.airframe,
        realistic=sensing.string("mode") == "realistic",
        nominal_mass_scale=f.number("nominal_mass_scale"),
        seed=sc.seed,
        rate_hz=rates.number("control_hz"),
        extra=params,
    )


def flight_spec(sc: Scenario, seed: int | None = None) -> FlightSpec:
    """What a scenario flies, checked field by field: the input of :func:`rotorswarm.sim.assembly.assemble`."""
    t = Table(sc.table, "", sc.source, SCENARIO)
    af = sc.airframe
    rates = t.table("rates")
    rates.check_unknown()
    physics_hz, control_hz, log_hz = _check_rates(rates, sc.duration)
    dist_t = t.table("disturbances")
    mm = _mismatch(dist_t.table("mismatch"), af)
    dist_dt = 1.0 / dist_t.number("rate_hz")
    _disturbances(dist_t, 1, np.random.default_rng(0), dist_dt)  # checked now; built from the flight's generator
    init = t.table("initial")
    init.check_unknown()
    rpy = np.deg2rad(init.vector("attitude_rpy_deg"))
    start = init.vector("position_m")
    ctrl_params = dict(sc.controller_params)
    planner_t = t.table("planner", variant=t.table("planner").string("type")) if t.has("planner") else None
    obstacle_planner = planner_t is not None and planner_t.variant == "obstacle"
    ref_t = _reference_table(t)
    obstacle_map = None
    if t.has("obstacles"):
        if sc.controller != "obstacle-mpc" and not obstacle_planner:
            raise t.error(
                "obstacles",
                "obstacles are flown by the obstacle-mpc controller or an obstacle planner "
                '([planner] type = "obstacle")',
            )
        obstacle_map = _obstacles(t.table("obstacles"))
        goal = ref_t.vector("position_m") if ref_t.variant == "hover" else None
        if goal is not None:
            obstacle_map.check_route(start, goal)
            guided = planner_t.boolean("guide", True) if obstacle_planner else bool(ctrl_params.get("guide", True))
            if guided:  # refused before flight when no corridor is wide enough, saying where
                _check_corridor(obstacle_map, start, goal, ctrl_params.get("limits"))
        elif ref_t.variant == "waypoints":
            _check_waypoints_clear(obstacle_map, start, ref_t)
        if sc.controller == "obstacle-mpc":
            ctrl_params["obstacles"] = StaticObstacles(obstacle_map)
    sensing = _sensing(t.table("sensing"))
    reference = _reference(ref_t)
    if obstacle_planner:
        reference = _obstacle_planner(planner_t, reference, obstacle_map)
    elif planner_t is not None:
        reference = _planner(planner_t, reference)
    return FlightSpec(
        airframe=af,
        controller=sc.controller,
        controller_params=ctrl_params,
        reference=reference,
        start=start,
        velocity=init.vector("velocity_m_s"),
        attitude=euler_to_rotation(*rpy),
        angular_velocity=init.vector("angular_velocity_rad_s"),
        mismatch=mm,
        disturbances=lambda rng: _disturbances(dist_t, 1, rng, dist_dt),
        sensing=sensing,
        seed=sc.seed if seed is None else seed,
        physics_hz=physics_hz,
        control_hz=control_hz,
        log_hz=log_hz,
    )


def _check_rates(rates: Table, duration: float, n: int = 1) -> tuple[float, float, float]:
    """``physics_hz, control_hz, log_hz``: control and log rates at most the physics rate, and the run's steps
    and logged samples bounded."""
    physics_hz, control_hz, log_hz = rates.number("physics_hz"), rates.number("control_hz"), rates.number("log_hz")
    for key, value in (("control_hz", control_hz), ("log_hz", log_hz)):
        if value > physics_hz:
            raise rates.error(key, f"must not exceed physics_hz ({physics_hz:g})")
    _check_run_size(rates, duration, physics_hz, log_hz, "duration_s", n)
    return physics_hz, control_hz, log_hz


def _check_corridor(obstacle_map: ObstacleMap, start: np.ndarray, goal: np.ndarray, limits) -> None:
    """Refuse a field with no corridor from ``start`` to ``goal`` wide enough for the obstacle NMPC's route
    (:meth:`rotorswarm.mpc.guide.GlobalGuide.plan` raises, saying where it is blocked)."""
    from rotorswarm.mpc.guide import GlobalGuide
    from rotorswarm.mpc.limits import OBSTACLE_LIMITS, MPCLimits
    from rotorswarm.mpc.obstacles import AvoidanceSettings

    if isinstance(limits, dict):
        limits = MPCLimits.from_table(limits, "controller_params.limits")
    GlobalGuide(AvoidanceSettings(), limits or OBSTACLE_LIMITS).plan(obstacle_map, start, goal)


def _check_waypoints_clear(obstacle_map: ObstacleMap, start: np.ndarray, ref_t: Table, r_r: float = 0.5) -> None:
    """Refuse a waypoint inside (or within the safety radius ``r_r`` of) an obstacle, naming it."""
    obstacle_map.check_route(start, start, r_r, keep_out=False)
    for i, p in enumerate(ref_t.points("points_m")):
        c = float(obstacle_map.clearance(p))
        if c < r_r:
            raise ref_t.error(
                f"points_m[{i}]",
                f"{p.tolist()} is {c:.2f} m from an obstacle, closer than the vehicle's safety radius {r_r} m",
            )


def _assemble(sc: Scenario, seed: int | None) -> Simulation:
    if sc.formation is not None:
        case = sc.formation if seed is None else replace(sc.formation, seed=seed)
        log_hz = Table(sc.table, "", sc.source, SCENARIO).table("rates").number("log_hz")
        return assemble(formation_flight(case, log_hz=log_hz))
    return assemble(flight_spec(sc, seed))


def build_simulation(sc: Scenario, seed: int | None = None) -> Simulation:
    """Assemble plant, controller, allocator, sensing, disturbances and reference for a scenario.

    The simulation built when the scenario was loaded and checked is handed out the first time it fits.

    Parameters
    ----------
    sc : Scenario
        The scenario.
    seed : int, optional
        Another seed than the scenario's (for repeated trials).

    Returns
    -------
    Simulation
        Run it with ``sim.run(sc.duration)``, or drive it with ``reset`` and ``step``.
    """
    key = (sc.controller, sc.seed if seed is None else seed)
    if sc._checked is not None and sc._checked[0] == key:
        sim, sc._checked = sc._checked[1], None
        return sim
    return _assemble(sc, seed)
