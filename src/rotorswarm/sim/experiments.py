"""Reproductions of the thesis's experiments (``rotorswarm reproduce NAME``).

Chapter 3 (3.6) under the conditions of 3.6.1, as rotorswarm models them (docs/model.md):
QuadroXL (1.605 kg) flown by controllers that believe 1.45 kg and a CAD inertia off by 10 %, a centre
of mass 6 mm / 4 mm off the geometric centre, rotor axes leaning (1°, −3°) so that the vehicle hovers
at about −1° roll and 3° pitch, the ceiling vents (about 1 m/s), motion capture at 120 Hz with noise
and latency, a noisy drifting IMU at 120 Hz, and open-loop motors whose actual speed falls from 100 %
to ``efficiency_empty`` of the command across the 13 trials of a battery.

Each experiment writes ``metrics.json`` (the fields of the issue) and figures like those of the thesis.
"""

from __future__ import annotations

import itertools
import json
import os
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.control import make_controller
from rotorswarm.control.base import VehicleModel
from rotorswarm.control.mpc import MPCLimits
from rotorswarm.control.obstacles import Box, ObstacleMap, StaticObstacles
from rotorswarm.control.planner import PlannerLimits, PlannerWeights, TrajectoryPlanner
from rotorswarm.disturbance.battery import Battery
from rotorswarm.disturbance.wind import ConstantWind, DrydenTurbulence, Gust, WindField
from rotorswarm.disturbance.wrench import ScheduledWrench, WrenchStep
from rotorswarm.sensing.attitude import ComplementaryFilter
from rotorswarm.sensing.estimator import Estimator
from rotorswarm.sensing.imu import IMU
from rotorswarm.sensing.mocap import MotionCapture, VelocityFilter
from rotorswarm.sim.metrics import rmse, waypoint_windows
from rotorswarm.sim.results import write_json
from rotorswarm.sim.runner import Disturbances, SimResult, Simulation
from rotorswarm.trajectory import Hover, Lemniscate, Waypoints
from rotorswarm.vehicle.airframe import load_airframe
from rotorswarm.vehicle.allocation import Allocator
from rotorswarm.vehicle.dynamics import Multirotors, PlantParameters, make_state

CONTROLLERS_CH3 = ("robor+", "robor", "geotrack")

THESIS_CH3 = {
    "waypoint_rmse_cm": {"robor+": 5.127, "robor": 13.935, "geotrack": 22.162},
    "waypoint_rmse_range_cm": {"robor+": [4.730, 5.838], "robor": [8.327, 19.078], "geotrack": [17.453, 28.359]},
    "eight_rmse_cm": {"robor+": 11.905, "robor": 13.559, "geotrack": 22.873},
    "eight_max_tilt_deg": 40.3,
    "gust_rmse_cm": 2.09,
    "gust_rmse_range_cm": [1.541, 3.039],
    "planner_max_acc_xy": 25.23,
    "planner_max_speed": 3.0,
}


@dataclass(frozen=True)
class Conditions:
    """The mismatches and disturbances of 3.6.1 (see the module docstring)."""

    nominal_mass: float = 1.45
    inertia_scale: tuple[float, float, float] = (0.9, 0.9, 1.1)
    com_offset_m: tuple[float, float, float] = (0.006, -0.004, 0.0)
    thrust_tilt_deg: tuple[float, float] = (1.0, -3.0)
    vents_m_s: tuple[float, float, float] = (0.6, 0.0, -0.8)
    efficiency_full: float = 1.0
    efficiency_empty: float = 0.92
    n_trials: int = 13
    realistic_sensing: bool = True

    def balanced(self) -> Conditions:
        """The same vehicle with its mass centred and its rotors straight."""
        return replace(self, com_offset_m=(0.0, 0.0, 0.0), thrust_tilt_deg=(0.0, 0.0))


@dataclass
class Flight:
    """One trial to fly: everything a worker process needs, picklable."""

    controller: str
    kind: str  # "waypoint" | "eight" | "hover"
    trial: int
    seed: int
    duration: float
    conditions: Conditions = field(default_factory=Conditions)
    start: tuple[float, float, float] = (0.0, 0.0, 1.0)
    wrench: tuple[WrenchStep, ...] = ()
    gusts: tuple[Gust, ...] = ()
    turbulence: tuple[float, float, float] | None = None
    speed: float = 1.25
    obstacles: Any = None  # ObstacleMap, or a picklable callable t -> ObstacleMap
    goal: tuple[float, float, float] | None = None
    controller_params: dict[str, Any] = field(default_factory=dict)


def planner_for(target, kind: str) -> TrajectoryPlanner:
    """The planner of 3.5 as configured for the experiments: Δt 0.05 s, N = 20 (1 s), 20 Hz."""
    return TrajectoryPlanner(
        target,
        dt=0.05,
        horizon=20,
        rate_hz=20.0,
        limits=PlannerLimits(),
        weights=PlannerWeights(),
        mode="waypoint" if kind == "waypoint" else "path",
    )


def waypoint_target(first_move_s: float = 4.0) -> Waypoints:
    """(−0.65, −1, 1) ↔ (−0.65, 1.5, 1) every 5 s, four moves, the first at ``first_move_s``."""
    a, b = [-0.65, -1.0, 1.0], [-0.65, 1.5, 1.0]
    return Waypoints(np.array([a, b, a, b, a]), hold_s=5.0, transition_s=0.0, start_s=first_move_s - 5.0)


@dataclass(frozen=True)
class PushedBox:
    """A box slid into the flight path: from ``start`` to ``end`` (centre, m) between t0 and t1 (s)."""

    start: tuple[float, float]
    end: tuple[float, float]
    t0: float
    t1: float
    size: tuple[float, float] = (0.6, 0.6)
    height: float = 2.3

    def __call__(self, t: float) -> ObstacleMap:
        u = min(max((t - self.t0) / (self.t1 - self.t0), 0.0), 1.0)
        c = (self.start[0] + u * (self.end[0] - self.start[0]), self.start[1] + u * (self.end[1] - self.start[1]))
        return ObstacleMap(boxes=(Box(c, self.size, self.height),))


# Slower than the free-space square: with N = 12 at 50 Hz the horizon looks 0.24 s ahead, and the
# vehicle must be able to stop within what it sees (1.5 m/s at 6 m/s² needs 0.19 m).
OBSTACLE_LIMITS = MPCLimits(
    accel_min=(-6.0, -6.0, 4.0),
    accel_max=(6.0, 6.0, 15.8),
    velocity=(1.5, 1.5, 1.0),
    position_min=(-4.0, -4.0, 0.2),
    position_max=(4.0, 4.0, 2.5),
)
# Gentler than the free-space square (input 0.05, terminal (60, 12)): with bang-bang plans the vehicle's
# attitude lag carries it 0.2–0.4 m off the plan, into the keep-out discs.
OBSTACLE_WEIGHTS = {"input_weight": 0.5, "terminal_weight": (30.0, 12.0)}
OBSTACLE_START = (-2.5, 0.0, 1.0)
OBSTACLE_GOAL = (2.5, 0.0, 1.0)


def obstacle_scenarios() -> dict[str, ObstacleMap]:
    """The three layouts of Fig. 4.5 as we rebuilt them (the thesis gives no coordinates): tall boxes are
    2.3 m high (higher than the 2.5 m ceiling less δh_safe, so they cannot be flown over), short ones 0.6 m."""
    tall, short = 2.3, 0.6
    return {
        # Two tall boxes across the line, slightly to its left: around them to the right, then over a short one.
        "1": ObstacleMap(
            boxes=(
                Box((-0.9, 0.15), (0.6, 0.6), tall),
                Box((-0.9, 0.75), (0.6, 0.6), tall),
                Box((1.1, -0.2), (0.8, 0.8), short),
            )
        ),
        # The tall boxes moved off the line: only the short box blocks it, and is flown over.
        "2": ObstacleMap(
            boxes=(
                Box((-0.9, 1.9), (0.6, 0.6), tall),
                Box((-0.9, 2.6), (0.6, 0.6), tall),
                Box((0.4, 0.0), (0.8, 0.8), short),
            )
        ),
        # Three tall boxes in a cup facing the vehicle: the local minimum of 4.7.2.
        "3": ObstacleMap(
            boxes=(
                Box((0.0, 0.0), (0.6, 2.0), tall),
                Box((-0.9, 1.3), (1.8, 0.6), tall),
                Box((-0.9, -1.3), (1.8, 0.6), tall),
            )
        ),
    }


def square_target() -> Waypoints:
    """Table 4.1: (−1,−1,1) → (1,−1,1) → (1,1,1) → (−1,1,1) → start, a new waypoint every 5 s."""
    pts = np.array([[-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1], [-1, -1, 1.0]])
    return Waypoints(pts, hold_s=5.0, transition_s=0.0, start_s=-1.0)


CONDITIONS_CH4 = Conditions(nominal_mass=1.4, thrust_tilt_deg=(1.5, -3.0), efficiency_empty=1.0)
MPC_CONTROLLERS = ("robust-mpc", "tube-mpc", "mpc")
SQUARE_KEYS = {"mpc": "nominal", "tube-mpc": "tube", "robust-mpc": "robust"}
THESIS_CH4 = {"square_rmse_cm": {"nominal": 32.52, "tube": 13.86, "robust": 6.46}}


def build(f: Flight) -> Simulation:
    c = f.conditions
    af = load_airframe("quadroxl")
    rng = np.random.default_rng(f.seed)
    battery = Battery(c.efficiency_full, c.efficiency_empty, c.n_trials, f.trial)
    params = PlantParameters.from_airframes(
        af,
        1,
        com_offset=np.array(c.com_offset_m),
        thrust_tilt=np.deg2rad(c.thrust_tilt_deg),
        efficiency=battery.efficiency(),
    )
    plant = Multirotors(params, make_state(1, 4, position=f.start, rotor_speed=af.hover_speed()))
    model = VehicleModel(c.nominal_mass, af.inertia * np.diag(c.inertia_scale))
    params = dict(f.controller_params)
    if f.obstacles is not None and f.kind != "goal-planned":
        params["obstacles"] = f.obstacles if callable(f.obstacles) else StaticObstacles(f.obstacles)
        params.setdefault("limits", OBSTACLE_LIMITS)
    controller = make_controller(f.controller, model, 1, params)
    allocator = Allocator(af.with_mass(model.mass).with_inertia(model.inertia))
    turb = None
    if f.turbulence is not None:
        turb = DrydenTurbulence(
            np.array(f.turbulence), np.array([2.0, 2.0, 1.0]), 2.0, 0.01, np.array([1.0, -1.0, 0.0]), rng=rng
        )
    dist = Disturbances(
        WindField(ConstantWind(np.array(c.vents_m_s)), f.gusts, turb), ScheduledWrench(f.wrench), battery
    )
    estimator = None
    if c.realistic_sensing:
        estimator = Estimator(
            MotionCapture(1, 120.0, 0.008, 0.0005, np.deg2rad(0.1), rng),
            IMU(1, 120.0, rng=rng),
            VelocityFilter(1, 12.0),
            ComplementaryFilter(1, 5.0, 0.5),
        )
    if f.kind == "waypoint":
        traj = planner_for(waypoint_target(), "waypoint")
    elif f.kind == "square":
        traj = square_target()
    elif f.kind == "eight":
        traj = planner_for(Lemniscate(f.speed, f.duration, start_s=2.0), "path")
    elif f.kind == "goal":
        traj = Hover(np.array(f.goal, float))
    elif f.kind == "goal-planned":  # the obstacle NMPC as a planner in front of the controller (e.g. RobOR+)
        from rotorswarm.control.obstacle_mpc import ObstacleNMPC, ObstaclePlanner

        nmpc = ObstacleNMPC(
            limits=OBSTACLE_LIMITS,
            input_weight=OBSTACLE_WEIGHTS["input_weight"],
            terminal=OBSTACLE_WEIGHTS["terminal_weight"],
        )
        src = f.obstacles if callable(f.obstacles) else StaticObstacles(f.obstacles)
        traj = ObstaclePlanner(Hover(np.array(f.goal, float)), src, nmpc)
    else:
        traj = Hover(np.array(f.start))
    return Simulation(plant, controller, allocator, traj, estimator, dist)


def fly(f: Flight) -> SimResult:
    return build(f).run(f.duration)


def _fly_summary(f: Flight) -> tuple[Flight, dict[str, Any], dict[str, np.ndarray]]:
    sim = build(f)
    res = sim.run(f.duration)
    log = res.log
    keep = (
        "t",
        "position",
        "target_position",
        "ref_position",
        "tilt",
        "ctrl_force_estimate",
        "ctrl_torque_estimate",
        "f_ext",
        "tau_ext",
        "acceleration",
        "angular_acceleration",
        "wrench_sent",
        "velocity",
        "angular_velocity",
        "euler",
    )
    info = dict(res.info) | {"switch_times": res.switch_times}
    ctrl = sim.controller
    if hasattr(ctrl, "decisions"):
        info.update({f"obstacle_{k}": v for k, v in ctrl.stats().items()})
        seq = [d for d in ctrl.decisions if d != "none"]
        summary = [seq[0]] if seq else []
        for d in seq[1:]:
            if d != summary[-1]:
                summary.append(d)
        info["decision_summary"] = " then ".join(summary) if summary else "none"
    return f, info, {k: log[k] for k in keep if k in log}


def run_flights(
    flights: list[Flight], jobs: int | None = None, progress: Callable[[int, int], None] | None = None
) -> list[tuple[Flight, dict, dict]]:
    """Fly trials in parallel worker processes (one per core by default), in order."""
    jobs = jobs or min(len(flights), os.cpu_count() or 1)
    out: list[tuple[Flight, dict, dict]] = []
    if jobs <= 1:
        for i, f in enumerate(flights):
            out.append(_fly_summary(f))
            if progress:
                progress(i + 1, len(flights))
        return out
    with ProcessPoolExecutor(max_workers=jobs) as ex:
        for i, r in enumerate(ex.map(_fly_summary, flights)):
            out.append(r)
            if progress:
                progress(i + 1, len(flights))
    return out


# -- Experiment 2: waypoints ------------------------------------------------------------------


def waypoint_rmse_of(info: dict, log: dict, against: str = "target_position", of: str = "position") -> float:
    """Thesis RMSE: from 1 s after each new waypoint until the next, pooled over the four moves.

    ``of="ref_position"`` gives the planner's own RMSE in the same windows (the floor every controller
    shares); ``against="ref_position"`` the tracking error against the plan.
    """
    t = log["t"]
    err = log[of][:, 0] - log[against][:, 0]
    masks = waypoint_windows(t, info["switch_times"][1:], delay=1.0)
    return rmse(err[np.any(masks, axis=0)])


def exp_waypoint(
    out: Path, quick: bool = False, jobs: int | None = None, progress=None, conditions: Conditions | None = None
) -> dict[str, Any]:
    cond = conditions or Conditions()
    trials = [0, 4, 8, 12] if quick else list(range(cond.n_trials))
    flights = [
        Flight(c, "waypoint", k, seed=1000 + k, duration=24.0, conditions=cond, start=(-0.65, -1.0, 1.0))
        for c in CONTROLLERS_CH3
        for k in trials
    ]
    results = run_flights(flights, jobs, progress)
    rm: dict[str, list[float]] = {c: [] for c in CONTROLLERS_CH3}
    track: dict[str, list[float]] = {c: [] for c in CONTROLLERS_CH3}
    floor: dict[str, list[float]] = {c: [] for c in CONTROLLERS_CH3}
    planner: dict[str, float] = {}
    for f, info, log in results:
        rm[f.controller].append(100 * waypoint_rmse_of(info, log))
        track[f.controller].append(100 * waypoint_rmse_of(info, log, against="ref_position"))
        floor[f.controller].append(100 * waypoint_rmse_of(info, log, of="ref_position"))
        planner = {
            k: max(planner.get(k, 0.0), float(info[f"planner_{k}"]))
            for k in ("max_planned_acc_xy", "max_planned_speed", "failed_solves", "solve_us_p50")
        }
    slopes = {c: float(np.polyfit(trials, rm[c], 1)[0]) for c in CONTROLLERS_CH3}
    metrics = {
        "rmse_cm": rm,
        "mean_rmse_cm": {c: float(np.mean(v)) for c, v in rm.items()},
        "rmse_slope_cm_per_trial": slopes,
        "tracking_rmse_cm": {c: float(np.mean(v)) for c, v in track.items()},
        "planner_floor_rmse_cm": {c: float(np.mean(v)) for c, v in floor.items()},
        "trials": [k + 1 for k in trials],
        "motor_efficiency": [
            Battery(cond.efficiency_full, cond.efficiency_empty, cond.n_trials, k).efficiency() for k in trials
        ],
        "planner": planner,
        "thesis": {
            "rmse_cm": THESIS_CH3["waypoint_rmse_cm"],
            "rmse_range_cm": THESIS_CH3["waypoint_rmse_range_cm"],
            "planner_max_acc_xy": THESIS_CH3["planner_max_acc_xy"],
            "planner_max_speed": THESIS_CH3["planner_max_speed"],
        },
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(metrics, out / "metrics.json")
    from rotorswarm.sim import figures

    figures.waypoint_figures(results, rm, metrics["trials"], out)
    return metrics


# -- Experiment 3: the eight ------------------------------------------------------------------


def eight_required_tilt_deg(speed: float) -> float:
    """Largest tilt the tilted eight needs at constant ``speed``, from its samples (thrust ∥ a + g e3)."""
    lem = Lemniscate(speed, 30.0)
    acc = np.array([lem(t).acceleration[0] for t in np.linspace(0.0, 10.0, 4001)])
    acc[:, 2] += 9.81
    return float(np.rad2deg(np.max(np.arccos(acc[:, 2] / np.linalg.norm(acc, axis=1)))))


def exp_eight(
    out: Path,
    quick: bool = False,
    jobs: int | None = None,
    progress=None,
    conditions: Conditions | None = None,
    speeds: tuple[float, ...] = (1.25, 1.5),
) -> dict[str, Any]:
    """Exp. 3 at the thesis's V = 1.25 m/s, and at 1.5 m/s, where the path itself needs more than 35° of tilt."""
    cond = conditions or Conditions()
    n = 2 if quick else 4
    duration = 14.0 if quick else 26.0
    trials = [round(k * (cond.n_trials - 1) / max(n - 1, 1)) for k in range(n)]
    start = tuple(Lemniscate(1.25, 1.0)(0.0).position[0])
    flights = [
        Flight(c, "eight", k, seed=2000 + k, duration=duration, conditions=cond, start=start, speed=v)
        for v in speeds
        for c in CONTROLLERS_CH3
        for k in trials
    ]
    results = run_flights(flights, jobs, progress)
    metrics: dict[str, Any] = {
        "trials": [k + 1 for k in trials],
        "thesis": {
            "rmse_cm": THESIS_CH3["eight_rmse_cm"],
            "max_tilt_deg": THESIS_CH3["eight_max_tilt_deg"],
            "speed_m_s": 1.25,
        },
    }
    for v in speeds:
        rm: dict[str, list[float]] = {c: [] for c in CONTROLLERS_CH3}
        tilt: dict[str, list[float]] = {c: [] for c in CONTROLLERS_CH3}
        sub = [r for r in results if r[0].speed == v]
        for f, _info, log in sub:
            sel = log["t"] >= 3.0  # the path starts at 2 s; 1 s for the planner to pick it up
            rm[f.controller].append(100 * rmse(log["position"][sel, 0] - log["target_position"][sel, 0]))
            tilt[f.controller].append(float(np.rad2deg(log["tilt"][sel, 0].max())))
        block = {
            "rmse_cm": rm,
            "mean_rmse_cm": {c: float(np.mean(x)) for c, x in rm.items()},
            "max_tilt_deg": tilt,
            "path_required_max_tilt_deg": eight_required_tilt_deg(v),
        }
        if v == speeds[0]:
            metrics.update(block)
        else:
            metrics[f"speed_{v:g}"] = block
        out.mkdir(parents=True, exist_ok=True)
        from rotorswarm.sim import figures

        figures.eight_figures(sub, rm, out, suffix="" if v == speeds[0] else f"_v{v:g}")
    write_json(metrics, out / "metrics.json")
    return metrics


# -- Experiment 4: gusts ----------------------------------------------------------------------


def exp_gusts(
    out: Path, quick: bool = False, jobs: int | None = None, progress=None, conditions: Conditions | None = None
) -> dict[str, Any]:
    cond = conditions or Conditions()
    n = 2 if quick else 6
    duration = 20.0 if quick else 30.0
    fans = (Gust(8.0, duration - 8.0, np.array([1.4, -1.4, 0.0]), ramp_s=0.3),)
    flights = [
        Flight(
            "robor+",
            "hover",
            k,
            seed=3000 + k,
            duration=duration,
            conditions=cond,
            gusts=fans,
            turbulence=(0.25, 0.25, 0.1),
        )
        for k in range(n)
    ]
    results = run_flights(flights, jobs, progress)
    rm = []
    for _f, _info, log in results:
        sel = log["t"] >= 3.0
        rm.append(100 * rmse(log["position"][sel, 0] - log["target_position"][sel, 0]))
    metrics = {
        "rmse_cm": {"robor+": rm},
        "mean_rmse_cm": {"robor+": float(np.mean(rm))},
        "fans": {"on_s": fans[0].t_on, "off_s": fans[0].t_off, "speed_m_s": float(np.linalg.norm(fans[0].velocity))},
        "thesis": {"rmse_cm": THESIS_CH3["gust_rmse_cm"], "rmse_range_cm": THESIS_CH3["gust_rmse_range_cm"]},
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(metrics, out / "metrics.json")
    from rotorswarm.sim import figures

    figures.gust_figures(results, rm, out)
    return metrics


# -- Experiment 1: the observer ---------------------------------------------------------------


def observer_schedule(scale: float = 1.0) -> tuple[tuple[WrenchStep, ...], list[float], float]:
    """The weights of Exp. 1 (forces), then the two torque tests, times scaled by ``scale``."""
    az = np.deg2rad(-60.0)
    u = np.array([np.cos(az), np.sin(az), 0.0])
    s = scale
    steps = (
        # 87 g, 221 g and 443 g in total hung along −z at 35, 46, 57 s (0.85, 2.17, 4.35 N) ...
        WrenchStep(35 * s, float("inf"), np.array([0.0, 0.0, -0.85])),
        WrenchStep(46 * s, float("inf"), np.array([0.0, 0.0, -1.32])),
        # ... and the 222 g weight taken off again at 69 s, leaving 2.17 N.
        WrenchStep(57 * s, 69 * s, np.array([0.0, 0.0, -2.18])),
        # 0.22, 1.19, 2.53 N in the xy plane at azimuth −60°, removed in the same order.
        WrenchStep(97 * s, 127 * s, 0.22 * u),
        WrenchStep(107 * s, 132 * s, 0.97 * u),
        WrenchStep(119 * s, 137 * s, 1.34 * u),
        # 27 g at 37.5 cm: 0.099 N m about x, then (rope and pulley) about z; taken as pure torques.
        WrenchStep(150 * s, 170 * s, torque=np.array([0.099, 0.0, 0.0])),
        WrenchStep(185 * s, 205 * s, torque=np.array([0.0, 0.0, 0.099])),
    )
    changes = sorted({st.t_on for st in steps} | {st.t_off for st in steps if np.isfinite(st.t_off)})
    return steps, changes, 215 * s


def true_disturbance(log: dict, model: VehicleModel) -> tuple[np.ndarray, np.ndarray]:
    """The wrench the residual estimates, from the plant's truth: what the nominal model cannot explain
    given the commanded wrench (3.36)–(3.38). ``b_F = m̂ a + m̂ g e3 − R T e3``; ``b_τ = Ĵω̇ + ω×Ĵω − τ``."""
    from rotorswarm.geometry import euler_to_rotation

    R = euler_to_rotation(*log["euler"][:, 0].T)
    T = log["wrench_sent"][:, 0, 0]
    bF = model.mass * log["acceleration"][:, 0] + np.array([0, 0, model.mass * model.gravity]) - R[:, :, 2] * T[:, None]
    w = log["angular_velocity"][:, 0]
    Jw = w @ model.inertia.T
    bT = log["angular_acceleration"][:, 0] @ model.inertia.T + np.cross(w, Jw) - log["wrench_sent"][:, 0, 1:]
    return bF, bT


def _settled_errors(t, est, truth, changes, settle: float) -> tuple[list[float], list[float]]:
    """Per interval between schedule changes, from ``settle`` s after the change: the norm of the mean
    estimation error, and the norm of the mean true value (what the 5 % tolerance refers to)."""
    edges = [*changes, t[-1] + 1e-9]
    errs, mags = [], []
    for a, b in itertools.pairwise(edges):
        m = (t >= a + settle) & (t < b)
        if m.sum() > 10:
            errs.append(float(np.linalg.norm(np.mean(est[m] - truth[m], axis=0))))
            mags.append(float(np.linalg.norm(np.mean(truth[m], axis=0))))
    return errs, mags


def exp_observer(
    out: Path, quick: bool = False, jobs: int | None = None, progress=None, conditions: Conditions | None = None
) -> dict[str, Any]:
    cond = conditions or Conditions()
    scale = 0.6 if quick else 1.0
    steps, changes, duration = observer_schedule(scale)
    # Run A: the weights against a balanced vehicle (mass and inertia mismatch, noise, vents): the estimate's
    # change from its pre-experiment baseline is compared with the applied weights.
    # Run B: the full chapter-3 vehicle: the estimate against the true unexplained wrench.
    fa = Flight("robor+", "hover", 0, seed=4000, duration=duration, conditions=cond.balanced(), wrench=steps)
    fb = Flight("robor+", "hover", 0, seed=4001, duration=duration, conditions=cond, wrench=steps)
    results = run_flights([fa, fb], jobs, progress)
    af = load_airframe("quadroxl")
    model = VehicleModel(cond.nominal_mass, af.inertia * np.diag(cond.inertia_scale))
    settle = 4.0
    out_m: dict[str, Any] = {}
    (_, _, la), (_, _, lb) = results
    t = la["t"]
    base = t < changes[0]
    bF0 = np.mean(la["ctrl_force_estimate"][base & (t > 5.0), 0], axis=0)
    bT0 = np.mean(la["ctrl_torque_estimate"][base & (t > 5.0), 0], axis=0)
    # Applied: the world-frame force; the torque schedule is in the body frame.
    fF, aF = _settled_errors(t, la["ctrl_force_estimate"][:, 0] - bF0, la["f_ext"][:, 0], changes, settle)
    fT, aT = _settled_errors(t, la["ctrl_torque_estimate"][:, 0] - bT0, la["tau_ext"][:, 0], changes, settle)
    trF, trT = true_disturbance(lb, model)
    gF, _ = _settled_errors(lb["t"], lb["ctrl_force_estimate"][:, 0], trF, changes, settle)
    gT, _ = _settled_errors(lb["t"], lb["ctrl_torque_estimate"][:, 0], trT, changes, settle)
    tolF = [max(0.05 * a, 0.05) for a in aF]
    tolT = [max(0.05 * a, 0.005) for a in aT]
    out_m = {
        "force_error_N": max(fF),
        "torque_error_Nm": max(fT),
        "per_step_force_error_N": fF,
        "per_step_torque_error_Nm": fT,
        "per_step_applied_force_N": aF,
        "per_step_applied_torque_Nm": aT,
        "within_tolerance": bool(all(e <= tol for e, tol in zip(fF + fT, tolF + tolT, strict=True))),
        "baseline_estimate": {"force_N": bF0.tolist(), "torque_Nm": bT0.tolist()},
        "full_mismatch": {"force_error_vs_true_N": max(gF), "torque_error_vs_true_Nm": max(gT)},
        "settle_s": settle,
        "schedule_changes_s": changes,
        "tolerance": "5 % of the applied force/torque or 0.05 N / 0.005 N m, whichever is larger",
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(out_m, out / "metrics.json")
    from rotorswarm.sim import figures

    figures.observer_figures(la, bF0, bT0, lb, trF, trT, out)
    return out_m


# -- Chapter 4: the square (Table 4.1) -------------------------------------------------------


def exp_mpc_square(
    out: Path, quick: bool = False, jobs: int | None = None, progress=None, conditions: Conditions | None = None
) -> dict[str, Any]:
    """Table 4.1: nominal, tube and robust MPC on the square, nominal mass 1.4 kg (plant 1.605 kg)."""
    cond = conditions or CONDITIONS_CH4
    n = 1 if quick else 3
    flights = [
        Flight(c, "square", k, seed=5000 + k, duration=25.0, conditions=cond, start=(-1.0, -1.0, 1.0))
        for c in MPC_CONTROLLERS
        for k in range(n)
    ]
    results = run_flights(flights, jobs, progress)
    rm: dict[str, list[float]] = {c: [] for c in MPC_CONTROLLERS}
    zoff: dict[str, list[float]] = {c: [] for c in MPC_CONTROLLERS}
    for f, info, log in results:
        rm[f.controller].append(100 * waypoint_rmse_of(info, log))
        masks = waypoint_windows(log["t"], info["switch_times"][1:], delay=1.0)
        sel = np.any(masks, axis=0)
        zoff[f.controller].append(100 * float(np.mean(log["position"][sel, 0, 2] - log["target_position"][sel, 0, 2])))
    tube = build(flights[[f.controller for f in flights].index("tube-mpc")]).controller.tightening()
    metrics = {
        "rmse_cm": {SQUARE_KEYS[c]: float(np.mean(v)) for c, v in rm.items()},
        "rmse_cm_per_trial": {SQUARE_KEYS[c]: v for c, v in rm.items()},
        "mean_vertical_offset_cm": {SQUARE_KEYS[c]: float(np.mean(v)) for c, v in zoff.items()},
        "controllers": SQUARE_KEYS,
        "tube_tightening": tube,
        "thesis": THESIS_CH4,
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(metrics, out / "metrics.json")
    from rotorswarm.sim import figures

    figures.square_figure(results, out)
    return metrics


def obstacle_outcome(log: dict, obstacles, goal: np.ndarray, r_r: float = 0.5) -> dict[str, Any]:
    """reached / stuck / minimum clearance (vehicle centre to obstacle surfaces) of one run."""
    t = log["t"]
    p = log["position"][:, 0]
    dist = np.linalg.norm(p - goal, axis=1)
    reached = bool(dist.min() < 0.15)
    if callable(obstacles):
        clear = np.array([float(obstacles(tk).clearance(pk)) for tk, pk in zip(t, p, strict=True)])
    else:
        clear = obstacles.clearance(p)
    # Stuck: the run ended without reaching the goal and still more than 1 m from it.
    stuck = (not reached) and float(dist[-1]) > 1.0
    return {
        "reached": reached,
        "stuck": bool(stuck),
        "min_clearance_m": float(clear.min()),
        "final_distance_m": float(dist[-1]),
        "time_to_reach_s": float(t[np.argmax(dist < 0.15)]) if reached else None,
    }


def exp_obstacles(
    out: Path,
    quick: bool = False,
    jobs: int | None = None,
    progress=None,
    conditions: Conditions | None = None,
    solver: str = "ipopt",
) -> dict[str, Any]:
    """Fig. 4.5: the three obstacle scenarios, thesis-faithful, and scenario 3 again with the global guide."""
    cond = conditions or CONDITIONS_CH4
    maps = obstacle_scenarios()
    duration = 20.0 if quick else 30.0
    runs = [("1", False), ("2", False), ("3", False), ("3-guided", True)]
    flights = [
        Flight(
            "obstacle-mpc",
            "goal",
            0,
            seed=6000 + i,
            duration=duration,
            conditions=cond,
            start=OBSTACLE_START,
            goal=OBSTACLE_GOAL,
            obstacles=maps[name[0]],
            controller_params={"guide": guided, "solver": solver, **OBSTACLE_WEIGHTS},
        )
        for i, (name, guided) in enumerate(runs)
    ]
    for f in flights:
        f.obstacles.check_route(np.array(f.start), np.array(f.goal))
    results = run_flights(flights, jobs, progress)
    scen: dict[str, Any] = {}
    for (name, _), (f, info, log) in zip(runs, results, strict=True):
        o = obstacle_outcome(log, f.obstacles, np.array(f.goal))
        o["decision"] = info.get("decision_summary", "")
        o.update(
            {
                k: info[k]
                for k in (
                    "obstacle_solve_ms_p50",
                    "obstacle_solve_ms_p99",
                    "obstacle_failed_solves",
                    "obstacle_guide_used",
                )
                if k in info
            }
        )
        scen[name] = o
    metrics = {
        "scenarios": scen,
        "solver": solver,
        "start": OBSTACLE_START,
        "goal": OBSTACLE_GOAL,
        "settings": {"r_i": 0.3, "r_r": 0.5, "dh_safe": 0.5, "i_N": 5, "z_max": 2.5},
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(metrics, out / "metrics.json")
    from rotorswarm.sim import figures

    figures.obstacle_figures(results, [r[0] for r in runs], out)
    return metrics


EXPERIMENTS: dict[str, Callable[..., dict[str, Any]]] = {
    "observer": exp_observer,
    "waypoint": exp_waypoint,
    "eight": exp_eight,
    "gusts": exp_gusts,
    "mpc-square": exp_mpc_square,
    "obstacles": exp_obstacles,
    "formations": lambda out, **kw: __import__("rotorswarm.sim.formation", fromlist=["x"]).exp_formations(out, **kw),
}
CHAPTER3 = ("observer", "waypoint", "eight", "gusts")


def chapter3_summary(results: dict[str, dict[str, Any]]) -> str:
    """A markdown table of rotorswarm's figures beside the thesis's."""
    lines = ["# Reproduction", "", "| experiment | quantity | rotorswarm | thesis |", "|---|---|---|---|"]
    if "observer" in results:
        o = results["observer"]
        lines.append(f"| 1 observer | worst settled force error | {o['force_error_N']:.3f} N | (figures only) |")
        lines.append(f"| 1 observer | worst settled torque error | {o['torque_error_Nm']:.4f} N m | (figures only) |")
    if "waypoint" in results:
        w = results["waypoint"]
        for c in CONTROLLERS_CH3:
            lo, hi = THESIS_CH3["waypoint_rmse_range_cm"][c]
            v = w["rmse_cm"][c]
            lines.append(
                f"| 2 waypoints | RMSE {c} (mean [min, max]) | {np.mean(v):.2f} [{min(v):.2f}, {max(v):.2f}] cm"
                f" | {THESIS_CH3['waypoint_rmse_cm'][c]:.2f} [{lo:.2f}, {hi:.2f}] cm |"
            )
        for c in CONTROLLERS_CH3:
            lines.append(
                f"| 2 waypoints | RMSE slope over trials, {c} | {w['rmse_slope_cm_per_trial'][c]:+.3f} cm/trial"
                " | RobOR grows, RobOR+ flat |"
            )
        floor = np.mean(list(w["planner_floor_rmse_cm"].values()))
        lines.append(f"| 2 waypoints | the plan's own RMSE in the same windows (shared floor) | {floor:.2f} cm | — |")
        for c in CONTROLLERS_CH3:
            lines.append(
                f"| 2 waypoints | tracking RMSE against the plan, {c} | {w['tracking_rmse_cm'][c]:.2f} cm | — |"
            )
        p = w["planner"]
        lines.append(
            f"| 2 waypoints | planned max horizontal acceleration / speed | {p['max_planned_acc_xy']:.1f} m/s²"
            f" / {p['max_planned_speed']:.2f} m/s | 25.23 m/s² / ≈3 m/s |"
        )
    if "eight" in results:
        e = results["eight"]
        for c in CONTROLLERS_CH3:
            lines.append(
                f"| 3 eight | RMSE {c} | {np.mean(e['rmse_cm'][c]):.2f} cm | {THESIS_CH3['eight_rmse_cm'][c]:.2f} cm |"
            )
        lines.append(
            f"| 3 eight | max tilt flown (RobOR+) / needed by the path | {max(e['max_tilt_deg']['robor+']):.1f}° / "
            f"{e['path_required_max_tilt_deg']:.1f}° | 40.3° |"
        )
        for key, blk in e.items():
            if key.startswith("speed_"):
                v = key.split("_", 1)[1]
                for c in CONTROLLERS_CH3:
                    lines.append(f"| 3 eight, V = {v} m/s | RMSE {c} | {np.mean(blk['rmse_cm'][c]):.2f} cm | — |")
                lines.append(
                    f"| 3 eight, V = {v} m/s | max tilt flown (RobOR+) / needed | "
                    f"{max(blk['max_tilt_deg']['robor+']):.1f}° / {blk['path_required_max_tilt_deg']:.1f}° | — |"
                )
    if "gusts" in results:
        g = results["gusts"]["rmse_cm"]["robor+"]
        lines.append(
            f"| 4 gusts | RMSE RobOR+ (mean [min, max]) | {np.mean(g):.2f} [{min(g):.2f}, {max(g):.2f}] cm "
            "| 2.09 [1.54, 3.04] cm |"
        )
    if "mpc-square" in results:
        q = results["mpc-square"]
        for c in ("nominal", "tube", "robust"):
            lines.append(
                f"| Table 4.1 square | RMSE {c} MPC | {q['rmse_cm'][c]:.2f} cm | {THESIS_CH4['square_rmse_cm'][c]:.2f} cm |"
            )
        for c in ("nominal", "robust"):
            lines.append(
                f"| Table 4.1 square | mean vertical offset, {c} MPC | {q['mean_vertical_offset_cm'][c]:.1f} cm"
                " | nominal: up to 30 cm |"
            )
    if "formations" in results:
        for k, v in results["formations"]["cases"].items():
            spread = "—" if v["arrival_spread_s"] is None else f"{v['arrival_spread_s']:.1f} s"
            lines.append(
                f"| 5.4 {k} | converged; time; shape error; balance; min separation; arrival spread | "
                f"{v['converged']}; {v['time_s']} s; {100 * v['shape_error_m']:.1f} cm; "
                f"{100 * v['balance_error']:.1f} %; {v['min_separation_m']:.2f} m; {spread} | converged |"
            )
    if "obstacles" in results:
        thesis = {"1": "around the tall boxes, over the short one", "2": "over", "3": "stuck", "3-guided": "— (ours)"}
        for k, v in results["obstacles"]["scenarios"].items():
            state = "reached" if v["reached"] else ("stuck" if v["stuck"] else "not reached")
            lines.append(
                f"| Fig. 4.5 scenario {k} | outcome; decision; min clearance | {state}; {v['decision']}; "
                f"{v['min_clearance_m']:.2f} m | {thesis[k]} |"
            )
    return "\n".join(lines) + "\n"


def reproduce(name: str, out: Path, quick: bool = False, jobs: int | None = None, progress=None) -> dict[str, Any]:
    if name == "chapter3":
        res = {}
        for key in CHAPTER3:
            res[key] = EXPERIMENTS[key](out / key, quick=quick, jobs=jobs, progress=progress)
        (out / "summary.md").write_text(chapter3_summary(res))
        write_json(res, out / "metrics.json")
        return res
    if name not in EXPERIMENTS:
        from rotorswarm.errors import ConfigError

        raise ConfigError(
            "experiment", f"unknown experiment {name!r}; available: {', '.join([*EXPERIMENTS, 'chapter3'])}"
        )
    return EXPERIMENTS[name](out, quick=quick, jobs=jobs, progress=progress)


def load_metrics(path: Path) -> dict[str, Any]:
    return json.loads(Path(path).read_text())
