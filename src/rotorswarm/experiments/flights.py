"""Trials of the thesis's experiments: the lab conditions of 3.6.1, one :class:`Flight` per trial, and the
engine that flies trials in parallel worker processes.

Chapter 3 (3.6) under the conditions of 3.6.1, as rotorswarm models them (docs/model.md): QuadroXL
(1.605 kg) flown by controllers that believe 1.45 kg and a CAD inertia off by 10 %, a centre of mass
6 mm / 4 mm off the geometric centre, rotor axes leaning (1°, −3°) so that the vehicle hovers at about
−1° roll and 3° pitch, the ceiling vents (about 1 m/s), motion capture at 120 Hz with noise and latency,
a noisy drifting IMU at 120 Hz, and open-loop motors whose actual speed falls from 100 % to
``efficiency_empty`` of the command across the 13 trials of a battery.

Every trial is built by :func:`flight_spec` into a :class:`~rotorswarm.sim.assembly.FlightSpec` and
assembled like any ``rotorswarm fly`` scenario (:func:`rotorswarm.sim.assembly.assemble`), and flown
by :func:`run_flights` on the sweep engine's worker processes (:mod:`rotorswarm.sweep.pool`); inside
:func:`kept_trials` the finished trials are kept, so an interrupted ``rotorswarm reproduce`` resumes.
"""

from __future__ import annotations

import hashlib
import os
import pickle
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.atomic import write_bytes_atomically
from rotorswarm.control.planner import PlannerLimits, PlannerWeights, TrajectoryPlanner
from rotorswarm.disturbance.battery import Battery
from rotorswarm.disturbance.mismatch import ModelMismatch
from rotorswarm.disturbance.wind import ConstantWind, DrydenTurbulence, Gust, WindField
from rotorswarm.disturbance.wrench import ScheduledWrench, WrenchStep
from rotorswarm.mpc.limits import OBSTACLE_LIMITS, OBSTACLE_WEIGHTS
from rotorswarm.mpc.obstacles import ObstacleMap, StaticObstacles
from rotorswarm.sim.assembly import FlightSpec, SensingSpec, assemble
from rotorswarm.sim.metrics import rmse, waypoint_windows
from rotorswarm.sim.runner import Disturbances, SimResult, Simulation
from rotorswarm.trajectory import Hover, Lemniscate, Trajectory, Waypoints
from rotorswarm.vehicle.airframe import load_airframe

CONTROLLERS_CH3 = ("robor+", "robor", "geotrack")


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

    def battery(self, trial: int) -> Battery:
        """The battery of trial ``trial`` (0-based) of ``n_trials``."""
        return Battery(self.efficiency_full, self.efficiency_empty, self.n_trials, trial)


# Chapter 4 (4.7): a nominal mass of 1.4 kg for the 1.605 kg vehicle, steeper rotor lean, a full battery.
CONDITIONS_CH4 = Conditions(nominal_mass=1.4, thrust_tilt_deg=(1.5, -3.0), efficiency_empty=1.0)


@dataclass
class Flight:
    """One trial to fly: everything a worker process needs, picklable.

    ``kind`` names the reference (:data:`REFERENCES`): ``hover`` (hold ``start``), ``waypoint`` (Exp. 2's
    waypoints through the jerk planner), ``eight`` (the tilted eight at ``speed`` through the planner),
    ``square`` (Table 4.1's square), ``goal`` (hold ``goal``; with ``obstacles`` the obstacle-mpc controller
    plans the way) or ``goal-planned`` (the obstacle NMPC as a planner in front of the controller).
    """

    controller: str
    kind: str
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

    def obstacle_source(self) -> Callable[[float], ObstacleMap]:
        """The obstacles as a function of time (a fixed map is wrapped)."""
        return self.obstacles if callable(self.obstacles) else StaticObstacles(self.obstacles)


def planner_for(target: Trajectory, kind: str) -> TrajectoryPlanner:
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


def square_target() -> Waypoints:
    """Table 4.1: (−1,−1,1) → (1,−1,1) → (1,1,1) → (−1,1,1) → start, a new waypoint every 5 s."""
    pts = np.array([[-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1], [-1, -1, 1.0]])
    return Waypoints(pts, hold_s=5.0, transition_s=0.0, start_s=-1.0)


def _goal_planned(f: Flight) -> Trajectory:
    from rotorswarm.mpc.obstacle_nlp import ObstacleNMPC
    from rotorswarm.mpc.obstacle_planner import ObstaclePlanner

    nmpc = ObstacleNMPC(
        limits=OBSTACLE_LIMITS,
        input_weight=OBSTACLE_WEIGHTS["input_weight"],
        terminal=OBSTACLE_WEIGHTS["terminal_weight"],
    )
    return ObstaclePlanner(Hover(np.array(f.goal, float)), f.obstacle_source(), nmpc)


REFERENCES: dict[str, Callable[[Flight], Trajectory]] = {
    "hover": lambda f: Hover(np.array(f.start)),
    "waypoint": lambda f: planner_for(waypoint_target(), "waypoint"),
    "eight": lambda f: planner_for(Lemniscate(f.speed, f.duration, start_s=2.0), "path"),
    "square": lambda f: square_target(),
    "goal": lambda f: Hover(np.array(f.goal, float)),
    "goal-planned": _goal_planned,
}


def flight_spec(f: Flight) -> FlightSpec:
    """The trial ``f`` as a flight of the one assembly path."""
    c = f.conditions
    af = load_airframe("quadroxl")
    params = dict(f.controller_params)
    if f.obstacles is not None and f.kind != "goal-planned":
        params["obstacles"] = f.obstacle_source()
        params.setdefault("limits", OBSTACLE_LIMITS)

    def disturbances(rng: np.random.Generator) -> Disturbances:
        turb = None
        if f.turbulence is not None:
            turb = DrydenTurbulence(
                np.array(f.turbulence), np.array([2.0, 2.0, 1.0]), 2.0, 0.01, np.array([1.0, -1.0, 0.0]), rng=rng
            )
        wind = WindField(ConstantWind(np.array(c.vents_m_s)), f.gusts, turb)
        return Disturbances(wind, ScheduledWrench(f.wrench), c.battery(f.trial))

    return FlightSpec(
        airframe=af,
        controller=f.controller,
        controller_params=params,
        reference=REFERENCES[f.kind](f),
        start=np.array(f.start, float),
        mismatch=ModelMismatch(
            nominal_mass=c.nominal_mass,
            nominal_inertia=af.inertia * np.diag(c.inertia_scale),
            com_offset_m=np.array(c.com_offset_m),
            thrust_tilt_deg=np.array(c.thrust_tilt_deg),
        ),
        disturbances=disturbances,
        sensing=SensingSpec(realistic=c.realistic_sensing),
        seed=f.seed,
    )


def build(f: Flight) -> Simulation:
    return assemble(flight_spec(f))


def fly(f: Flight) -> SimResult:
    return build(f).run(f.duration)


# What a worker sends back of a trial's log (the rest stays in the worker).
KEPT_SIGNALS = (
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


def decision_summary(decisions: list[str]) -> str:
    """An obstacle controller's decisions, repeats merged: ``"around then over"`` (or ``"none"``)."""
    seq = [d for d in decisions if d != "none"]
    summary = [seq[0]] if seq else []
    for d in seq[1:]:
        if d != summary[-1]:
            summary.append(d)
    return " then ".join(summary) if summary else "none"


def fly_summary(f: Flight) -> tuple[Flight, dict[str, Any], dict[str, np.ndarray]]:
    """Fly ``f``: the trial, its run statistics and its kept signals."""
    sim = build(f)
    res = sim.run(f.duration)
    info = dict(res.info) | {"switch_times": res.switch_times}
    ctrl = sim.controller
    if hasattr(ctrl, "decisions"):
        info.update({f"obstacle_{k}": v for k, v in ctrl.stats().items()})
        info["decision_summary"] = decision_summary(ctrl.decisions)
    return f, info, {k: res.log[k] for k in KEPT_SIGNALS if k in res.log}


_KEPT_TRIALS: ContextVar[Path | None] = ContextVar("kept_trials", default=None)


@contextmanager
def kept_trials(folder: str | Path) -> Iterator[Path]:
    """Within the block, :func:`run_flights` keeps every finished trial in ``folder`` and reuses it.

    ``rotorswarm reproduce`` flies its experiments inside ``kept_trials(out / "trials")``: an interrupted
    run keeps the trials it finished, and the rerun into the same folder flies only the others. A trial
    is recognised by a hash of its :class:`Flight` (everything it flies).

    Parameters
    ----------
    folder : str or Path
        Where the finished trials are kept (one pickle per trial, written atomically).

    Yields
    ------
    Path
        The folder.
    """
    token = _KEPT_TRIALS.set(Path(folder))
    try:
        yield Path(folder)
    finally:
        _KEPT_TRIALS.reset(token)


def _trial_key(f: Flight) -> str:
    return hashlib.sha1(pickle.dumps(f, protocol=5)).hexdigest()[:20]


def _fly_kept(f: Flight) -> tuple[Flight, dict, dict]:
    result = fly_summary(f)
    if result[1].get("interrupted"):  # Ctrl-C inside a flight of this process: not a finished trial
        raise KeyboardInterrupt
    return result


def run_flights(
    flights: list[Flight], jobs: int | None = None, progress: Callable[[int, int], None] | None = None
) -> list[tuple[Flight, dict, dict]]:
    """Fly trials in parallel worker processes (one per core by default); the results in the trials' order.

    The workers are the sweep engine's (:func:`rotorswarm.sweep.pool.run_unordered`): Ctrl-C or SIGTERM
    stops them and raises ``KeyboardInterrupt`` here. Inside :func:`kept_trials` every finished trial is
    written as it finishes and a trial found there is not flown again.
    """
    from rotorswarm.sweep.pool import run_unordered

    jobs = jobs or min(len(flights), os.cpu_count() or 1)
    store = _KEPT_TRIALS.get()
    out: list[tuple[Flight, dict, dict] | None] = [None] * len(flights)
    keys = [_trial_key(f) for f in flights] if store is not None else []
    if store is not None:
        store.mkdir(parents=True, exist_ok=True)
        for i, key in enumerate(keys):
            path = store / f"{key}.pkl"
            if path.is_file():
                out[i] = pickle.loads(path.read_bytes())
    todo = [i for i, r in enumerate(out) if r is None]
    done = len(flights) - len(todo)
    if progress and done:
        progress(done, len(flights))
    for j, result in run_unordered(_fly_kept, [flights[i] for i in todo], jobs):
        i = todo[j]
        out[i] = result
        if store is not None:
            write_bytes_atomically(store / f"{keys[i]}.pkl", pickle.dumps(result, protocol=5))
        done += 1
        if progress:
            progress(done, len(flights))
    return [r for r in out if r is not None]


def waypoint_rmse_of(info: dict, log: dict, against: str = "target_position", of: str = "position") -> float:
    """Thesis RMSE: from 1 s after each new waypoint until the next, pooled over the four moves.

    ``of="ref_position"`` gives the planner's own RMSE in the same windows (the floor every controller
    shares); ``against="ref_position"`` the tracking error against the plan.
    """
    t = log["t"]
    err = log[of][:, 0] - log[against][:, 0]
    masks = waypoint_windows(t, info["switch_times"][1:], delay=1.0)
    return rmse(err[np.any(masks, axis=0)])
