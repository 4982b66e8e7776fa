"""Formation law speed (issue [formation], partial).

1. The balancing law (5.4) with the cycle graph for 10,000 agents on a closed curve given as 200 points
   (exact closest-point search over blocks of segments): time per step of the whole swarm, for agents
   scattered in a 50 m cube ("far", the start of a formation) and near the curve ("near").
2. The complete graph on a sphere for 1,000 agents (all pairs, numpy): time per step.
3. The whole-swarm simulation (1 kHz physics, capture and IMU, per-UAV velocity-mode MPC at 50 Hz,
   attitude control and observer at 100 Hz, the law with the collision-avoidance filter) of 100 and 1,000
   hexarotors on a circle: real-time factor.
Baseline in the same run: 100 agents, to show the scaling.

Run: ``python benchmarks/bench_formation.py`` (or ``make bench``).
"""

from __future__ import annotations

import time

import numpy as np

from common import pct, save
from rotorswarm.formation.balancing import cycle_neighbours, cycle_order, swarm_velocity
from rotorswarm.formation.shapes import ClosedCurve, Sphere


def timed(fn, repeats: int) -> list[float]:
    fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def main() -> dict:
    rng = np.random.default_rng(0)
    t = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    r = 20 + 4 * np.sin(3 * t)
    curve = ClosedCurve(np.column_stack([r * np.cos(t), r * np.sin(t), 2 + np.sin(2 * t)]))
    out = {}
    for n in (100, 10_000):
        far = rng.uniform(-25, 25, (n, 3))  # a formation starting from anywhere
        near = curve.point_at(rng.uniform(0, curve.length, n)) + rng.normal(0, 0.3, (n, 3))  # in formation
        for label, x in (("far", far), ("near", near)):
            nb = cycle_neighbours(cycle_order(curve, x))
            ts = timed(lambda x=x, nb=nb: swarm_velocity(curve, x, nb), 15)
            out[f"curve_cycle_{n}_{label}"] = {"ms_p50": 1e3 * pct(ts, 50), "ms_p99": 1e3 * pct(ts, 99)}
    sph = Sphere(np.zeros(3), 10.0)
    for n in (100, 1000):
        x = rng.normal(size=(n, 3)) * 5
        ts = timed(lambda x=x: swarm_velocity(sph, x), 7)
        out[f"sphere_complete_{n}"] = {"ms_p50": 1e3 * pct(ts, 50), "ms_p99": 1e3 * pct(ts, 99)}
    from rotorswarm.formation.case import FormationCase
    from rotorswarm.formation.shapes import Circle
    from rotorswarm.mpc.limits import MPCLimits
    from rotorswarm.sim.formation import build_formation

    lim = MPCLimits(velocity=(1.5, 1.5, 1.0), position_min=(-500, -500, 0.2), position_max=(500, 500, 10))
    for n, R, dur in ((100, 15.0, 5.0), (1000, 120.0, 1.0)):
        ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
        start = np.column_stack([(R + 1) * np.cos(ang), (R + 1) * np.sin(ang), np.ones(n)])
        case = FormationCase(f"circle-{n}", Circle((0, 0, 1.0), R), start, duration=dur, extra={"limits": lim})
        build_formation(case).run(0.1)  # compile
        res = build_formation(case).run(dur)
        out[f"swarm_sim_{n}"] = {"realtime_factor": res.info["realtime_factor"], "sim_s": dur}
    print("## formation law (bench_formation.py)")
    for k, v in out.items():
        if "realtime_factor" in v:
            print(f"- {k}: {v['realtime_factor']:.2f}x real time")
        else:
            print(f"- {k}: p50 {v['ms_p50']:.2f} ms, p99 {v['ms_p99']:.2f} ms per step")
    save("bench_formation", out)
    return out


if __name__ == "__main__":
    main()
