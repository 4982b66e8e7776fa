"""Fig. 4.5 (4.6–4.7): the obstacle NMPC in the three obstacle scenarios, thesis-faithful, and scenario 3
again with the global guide."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.control.obstacles import Box, ObstacleMap
from rotorswarm.experiments import figures
from rotorswarm.experiments.flights import CONDITIONS_CH4, Conditions, Flight, run_flights
from rotorswarm.experiments.registry import Experiment, Row, register_experiment
from rotorswarm.experiments.thesis import THESIS
from rotorswarm.mpc.limits import OBSTACLE_WEIGHTS
from rotorswarm.sim.results import write_json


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


def run(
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
    figures.obstacle_figures(results, [r[0] for r in runs], out)
    return metrics


def rows(m: dict[str, Any]) -> list[Row]:
    th = THESIS["obstacles"]["outcome"]
    out: list[Row] = []
    for k, v in m["scenarios"].items():
        state = "reached" if v["reached"] else ("stuck" if v["stuck"] else "not reached")
        out.append(
            (
                f"Fig. 4.5 scenario {k}",
                "outcome; decision; min clearance",
                f"{state}; {v['decision']}; {v['min_clearance_m']:.2f} m",
                th[k],
            )
        )
    return out


EXPERIMENT = register_experiment(
    Experiment("obstacles", "4.7.2", "Fig. 4.5: obstacle scenarios flown by the obstacle NMPC", run, rows)
)
