"""Fig. 4.5 (4.6–4.7): the obstacle NMPC in the three obstacle scenarios, by the obstacle-mpc controller and
as a planner in front of RobOR+ (thesis 1.2, 4.8), along a global route (ours, the default) and, in the
local minimum of scenario 3, also without one (the thesis's NMPC).

Every flight reports the metrics of :func:`rotorswarm.sim.metrics.obstacle_metrics`: reached (staying within
10 cm of the goal), settled (overshoot ≤ 15 cm), time to goal, final distance, overshoot, path length and
its ratio to the shortest path keeping the same clearance (``r_r − 5 cm`` from every surface, the
keep-out's guarantee), minimum clearance of the centre and of the rotor tips."""

from __future__ import annotations

import dataclasses
import os
from concurrent.futures import ProcessPoolExecutor
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.experiments import figures
from rotorswarm.experiments.flights import (
    CONDITIONS_CH4,
    KEPT_SIGNALS,
    Conditions,
    Flight,
    decision_summary,
    flight_spec,
)
from rotorswarm.experiments.registry import Experiment, Row, register_experiment
from rotorswarm.experiments.thesis import THESIS
from rotorswarm.mpc.guide import shortest_clear_path
from rotorswarm.mpc.limits import OBSTACLE_LIMITS, OBSTACLE_WEIGHTS
from rotorswarm.mpc.obstacle_nlp import ObstacleNMPC
from rotorswarm.mpc.obstacle_planner import ObstaclePlanner
from rotorswarm.mpc.obstacles import AvoidanceSettings, Box, ObstacleMap
from rotorswarm.sim.assembly import assemble
from rotorswarm.sim.metrics import path_length
from rotorswarm.sim.results import write_json
from rotorswarm.trajectory import Hover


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


@dataclass(frozen=True)
class AddedBox:
    """A field ``base`` to which ``box`` is added at time ``t0`` (s) (an obstacle the route did not know)."""

    base: ObstacleMap
    box: Box
    t0: float

    def __call__(self, t: float) -> ObstacleMap:
        if t < self.t0:
            return self.base
        return ObstacleMap(boxes=(*self.base.boxes, self.box), cylinders=self.base.cylinders)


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


def obstacle_outcome(log: dict, obstacles, goal: np.ndarray, r_r: float = 0.5) -> dict[str, Any]:
    """The metrics of one run (:func:`rotorswarm.sim.metrics.obstacle_metrics`, reached = settled within
    10 cm), ``stuck`` (not reached and still more than 1 m from the goal at the end) and
    ``time_to_reach_s`` (= ``time_to_goal_s``)."""
    from rotorswarm.sim.metrics import obstacle_metrics

    o: dict[str, Any] = obstacle_metrics(log["t"], log["position"][:, 0], goal, obstacles, TIP_RADIUS_M)
    o["stuck"] = bool((not o["reached"]) and o["final_distance_m"] > 1.0)
    o["time_to_reach_s"] = o["time_to_goal_s"]
    return o


TIP_RADIUS_M = 0.417  # the QuadroXL's arm 0.29 m + a 10-inch propeller's radius (rotor_tip_radius, tested)
CLEARANCE_M = AvoidanceSettings().face_clearance  # the clearance of the shortest path the flights compare with


def shortest_length(obstacles: ObstacleMap, start=OBSTACLE_START, goal=OBSTACLE_GOAL) -> float:
    """Length (m) of the shortest path from ``start`` to ``goal`` keeping :data:`CLEARANCE_M` from every
    obstacle (:func:`~rotorswarm.mpc.guide.shortest_clear_path` on a 10 cm grid); NaN without one."""
    path = shortest_clear_path(obstacles, np.array(start), np.array(goal), CLEARANCE_M, OBSTACLE_LIMITS)
    return float("nan") if path is None else path_length(path)


@dataclass(frozen=True)
class ObstacleRun:
    """One flight of the experiment: the trial, and for a planner flight (the obstacle NMPC in front of the
    controller) whether its planner follows a route (None: the controller avoids the obstacles itself)."""

    flight: Flight
    planner_guide: bool | None = None
    keep_solve_times: bool = False


def fly_run(run: ObstacleRun) -> tuple[Flight, dict[str, Any], dict[str, np.ndarray]]:
    """Fly ``run`` (in a worker process): the trial, its statistics and its kept signals, as
    :func:`~rotorswarm.experiments.flights.fly_summary`, with the planner built here for planner flights;
    with ``keep_solve_times`` also every NLP solve time, ``info["solve_times_s"]``."""
    f = run.flight
    spec = flight_spec(f)
    planner = None
    if run.planner_guide is not None:
        nmpc = ObstacleNMPC(
            limits=OBSTACLE_LIMITS,
            input_weight=OBSTACLE_WEIGHTS["input_weight"],
            terminal=OBSTACLE_WEIGHTS["terminal_weight"],
        )
        planner = ObstaclePlanner(Hover(np.array(f.goal, float)), f.obstacle_source(), nmpc, guide=run.planner_guide)
        spec = dataclasses.replace(spec, reference=planner)
    sim = assemble(spec)
    res = sim.run(f.duration)
    info = dict(res.info) | {"switch_times": res.switch_times}
    solver_of = planner if planner is not None else sim.controller
    if planner is None and hasattr(sim.controller, "decisions"):
        info.update({f"obstacle_{k}": v for k, v in sim.controller.stats().items()})
    if hasattr(solver_of, "decisions"):
        info["decision_summary"] = decision_summary(solver_of.decisions)
        if run.keep_solve_times:
            info["solve_times_s"] = list(solver_of.solve_times)
    return f, info, {k: res.log[k] for k in KEPT_SIGNALS if k in res.log}


def run_obstacle_flights(runs: list[ObstacleRun], jobs: int | None = None, progress=None) -> list[tuple]:
    """Fly ``runs`` in parallel worker processes (one per core by default), in order."""
    jobs = jobs or min(len(runs), os.cpu_count() or 1)
    out: list[tuple] = []
    with ProcessPoolExecutor(max_workers=jobs) if jobs > 1 else nullcontext() as ex:
        for r in (ex.map if ex is not None else map)(fly_run, runs):
            out.append(r)
            if progress:
                progress(len(out), len(runs))
    return out


# name, map, route (guide) or not, planner in front of RobOR+ or the obstacle-mpc controller
RUNS = (
    ("1", "1", True, False),
    ("2", "2", True, False),
    ("3", "3", False, False),
    ("3-guided", "3", True, False),
    ("1-planner", "1", True, True),
    ("2-planner", "2", True, True),
    ("3-planner", "3", False, True),
    ("3-planner-guided", "3", True, True),
)


def run(
    out: Path,
    quick: bool = False,
    jobs: int | None = None,
    progress=None,
    conditions: Conditions | None = None,
    solver: str = "ipopt",
) -> dict[str, Any]:
    """Fig. 4.5: the three obstacle scenarios flown by the obstacle-mpc controller and by the obstacle NMPC
    as a planner in front of RobOR+, each along a global route, and scenario 3 also without one (the
    thesis's NMPC)."""
    cond = conditions or CONDITIONS_CH4
    maps = obstacle_scenarios()
    duration = 15.0 if quick else 20.0
    runs = []
    for i, (_name, key, guided, planner) in enumerate(RUNS):
        f = Flight(
            "robor+" if planner else "obstacle-mpc",
            "goal-planned" if planner else "goal",
            0,
            seed=6000 + i,
            duration=duration,
            conditions=cond,
            start=OBSTACLE_START,
            goal=OBSTACLE_GOAL,
            obstacles=maps[key],
            controller_params={} if planner else {"guide": guided, "solver": solver, **OBSTACLE_WEIGHTS},
        )
        f.obstacles.check_route(np.array(f.start), np.array(f.goal))
        runs.append(ObstacleRun(f, guided if planner else None))
    results = run_obstacle_flights(runs, jobs, progress)
    shortest = {k: shortest_length(m) for k, m in maps.items()}
    scen: dict[str, Any] = {}
    for (name, key, guided, planner), (f, info, log) in zip(RUNS, results, strict=True):
        o = obstacle_outcome(log, f.obstacles, np.array(f.goal))
        o["shortest_path_m"] = shortest[key]
        o["path_ratio"] = o["path_length_m"] / shortest[key]
        o["decision"] = info.get("decision_summary", "")
        o["route"] = guided
        o["planner"] = planner
        pre = "planner_" if planner else "obstacle_"
        for k in ("solve_ms_p50", "solve_ms_p99", "failed_solves", "route_replans", "route_length_m"):
            if pre + k in info:
                o["obstacle_" + k] = info[pre + k]
        scen[name] = o
    metrics = {
        "scenarios": scen,
        "solver": solver,
        "start": OBSTACLE_START,
        "goal": OBSTACLE_GOAL,
        "settings": {"r_i": 0.3, "r_r": 0.5, "dh_safe": 0.5, "i_N": 5, "z_max": 2.5},
        "tip_radius_m": TIP_RADIUS_M,
        "reference_clearance_m": CLEARANCE_M,
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(metrics, out / "metrics.json")
    figures.obstacle_figures(results, [r[0] for r in RUNS], out)
    return metrics


def rows(m: dict[str, Any]) -> list[Row]:
    th = THESIS["obstacles"]["outcome"]
    out: list[Row] = []
    for k, v in m["scenarios"].items():
        state = "reached" if v["reached"] else ("stuck" if v["stuck"] else "not reached")
        if v["reached"]:
            state += f" in {v['time_to_goal_s']:.1f} s" + ("" if v["settled"] else " (overshoot > 15 cm)")
        ratio = f" = {v['path_ratio']:.2f}" if v["reached"] else ""
        over = v["overshoot_m"]
        over_s = "—" if over is None or not np.isfinite(over) else f"{100 * over:.1f} cm"
        out.append(
            (
                f"Fig. 4.5 scenario {k}",
                "outcome; decision; path / shortest; final distance; overshoot; min clearance (rotor tips)",
                f"{state}; {v['decision']}; {v['path_length_m']:.2f} m / {v['shortest_path_m']:.2f} m{ratio}; "
                f"{100 * v['final_distance_m']:.1f} cm; {over_s}; {v['min_clearance_m']:.2f} m "
                f"({v['min_tip_clearance_m']:.2f} m)",
                th.get(k, "— (ours)"),
            )
        )
    return out


EXPERIMENT = register_experiment(
    Experiment("obstacles", "4.7.2", "Fig. 4.5: obstacle scenarios flown by the obstacle NMPC", run, rows)
)
