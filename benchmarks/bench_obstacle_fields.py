"""Obstacle flights in generated fields (issue [obstacle-flight]).

50 seeded random box fields with a guaranteed 2 m corridor and mixed heights
(:mod:`rotorswarm.experiments.obstacle_fields`, seeds 0–49, the rule documented there), each flown once
from (−2.5, 0, 1) to (2.5, 0, 1) by the ``obstacle-mpc`` controller with its defaults (global route from
the start, growing 1.2 s horizon, SQP/DAQP) under the chapter-4 conditions (mass mismatch, rotor lean,
realistic sensing), 20 s each. Reported: the share of successes (reached — staying within 10 cm of the
goal —, settled — overshoot ≤ 15 cm —, and no rotor-tip contact, the tips on a sphere of arm + propeller
radius = 0.417 m), the flown path length's ratio to the shortest path keeping the same clearance (r_r − 5 cm
= 0.45 m from every surface, on a 10 cm grid, pulled taut), median and worst; time to goal, overshoot,
minimum tip clearance; NLP solve times pooled over all flights, p50/p99; and the fields refused before
flight (no corridor found by the route planner).

Run: ``python benchmarks/bench_obstacle_fields.py [--fields 50] [--jobs 2] [--solver sqp]``.
"""

from __future__ import annotations

import argparse

import numpy as np

from common import pct, save
from rotorswarm.errors import ConfigError
from rotorswarm.experiments.flights import CONDITIONS_CH4, Flight
from rotorswarm.experiments.obstacle_fields import GOAL, START, random_field
from rotorswarm.experiments.obstacles import ObstacleRun, obstacle_outcome, run_obstacle_flights, shortest_length
from rotorswarm.mpc.guide import GlobalGuide
from rotorswarm.mpc.limits import OBSTACLE_LIMITS, OBSTACLE_WEIGHTS
from rotorswarm.mpc.obstacles import AvoidanceSettings


def main(n_fields: int = 50, jobs: int = 2, solver: str = "sqp", duration: float = 20.0) -> dict:
    runs, refused, shortest = [], {}, {}
    for seed in range(n_fields):
        field, _ = random_field(seed)
        try:
            field.check_route(np.array(START), np.array(GOAL))
            GlobalGuide(AvoidanceSettings(), OBSTACLE_LIMITS).plan(field, np.array(START), np.array(GOAL))
        except ConfigError as exc:
            refused[seed] = str(exc)
            continue
        shortest[seed] = shortest_length(field, START, GOAL)
        f = Flight(
            "obstacle-mpc",
            "goal",
            0,
            seed=10_000 + seed,
            duration=duration,
            conditions=CONDITIONS_CH4,
            start=START,
            goal=GOAL,
            obstacles=field,
            controller_params={"solver": solver, **OBSTACLE_WEIGHTS},
        )
        runs.append((seed, ObstacleRun(f, keep_solve_times=True)))
    results = run_obstacle_flights([r for _, r in runs], jobs)
    per, times = {}, []
    for (seed, _), (f, info, log) in zip(runs, results, strict=True):
        o = obstacle_outcome(log, f.obstacles, np.array(GOAL))
        o["shortest_path_m"] = shortest[seed]
        o["path_ratio"] = o["path_length_m"] / shortest[seed]
        o["boxes"] = len(f.obstacles.boxes)
        o["tall_boxes"] = sum(b.height > 2.0 for b in f.obstacles.boxes)
        o["failed_solves"] = info.get("obstacle_failed_solves")
        o["route_replans"] = info.get("obstacle_route_replans")
        per[seed] = o
        times += info["solve_times_s"]
    ok = [o for o in per.values() if o["success"]]
    ratios = np.array([o["path_ratio"] for o in per.values() if o["reached"]])
    out = {
        "fields": n_fields,
        "flown": len(per),
        "refused": refused,
        "solver": solver,
        "success": len(ok),
        "success_rate": len(ok) / max(len(per), 1),
        "reached": sum(o["reached"] for o in per.values()),
        "settled": sum(o["settled"] for o in per.values()),
        "tip_contact": sum(o["tip_contact"] for o in per.values()),
        "path_ratio_median": float(np.median(ratios)) if len(ratios) else float("nan"),
        "path_ratio_max": float(ratios.max()) if len(ratios) else float("nan"),
        "path_ratio_p90": pct(ratios, 90) if len(ratios) else float("nan"),
        "time_to_goal_s_median": float(np.median([o["time_to_goal_s"] for o in per.values() if o["reached"]])),
        "overshoot_m_max": float(np.nanmax([o["overshoot_m"] for o in per.values()])),
        "final_distance_m_max": float(max(o["final_distance_m"] for o in per.values())),
        "min_tip_clearance_m": float(min(o["min_tip_clearance_m"] for o in per.values())),
        "solves": len(times),
        "failed_solves": int(sum(o["failed_solves"] or 0 for o in per.values())),
        "solve_ms_p50": 1e3 * pct(times, 50),
        "solve_ms_p99": 1e3 * pct(times, 99),
        "per_field": per,
    }
    print("## obstacle flights in generated fields (bench_obstacle_fields.py)")
    print(
        f"- {out['flown']} of {n_fields} fields flown ({len(refused)} refused before flight); success "
        f"{out['success']}/{out['flown']} = {100 * out['success_rate']:.0f} % (reached {out['reached']}, settled "
        f"{out['settled']}, rotor-tip contact {out['tip_contact']})"
    )
    print(
        f"- path / shortest with 0.45 m clearance: median {out['path_ratio_median']:.3f}, p90 "
        f"{out['path_ratio_p90']:.3f}, worst {out['path_ratio_max']:.3f} (reached flights)"
    )
    print(
        f"- time to goal median {out['time_to_goal_s_median']:.1f} s; largest overshoot "
        f"{100 * out['overshoot_m_max']:.1f} cm, final distance {100 * out['final_distance_m_max']:.1f} cm; least "
        f"rotor-tip clearance {out['min_tip_clearance_m']:.2f} m"
    )
    print(
        f"- NLP ({solver}) solve times over {out['solves']} solves: p50 {out['solve_ms_p50']:.2f} ms, p99 "
        f"{out['solve_ms_p99']:.2f} ms; {out['failed_solves']} failed"
    )
    for seed, o in per.items():
        if not o["success"]:
            print(
                f"  field {seed}: reached {o['reached']}, settled {o['settled']}, final "
                f"{100 * o['final_distance_m']:.1f} cm, overshoot {100 * o['overshoot_m']:.1f} cm, tip clearance "
                f"{o['min_tip_clearance_m']:.2f} m"
            )
    save("bench_obstacle_fields", out)
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fields", type=int, default=50)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--solver", default="sqp", choices=("sqp", "ipopt"))
    a = ap.parse_args()
    main(a.fields, a.jobs, a.solver)
