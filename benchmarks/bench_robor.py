"""Chapter 3 speed (issue [robor]).

1. The planner of 3.5 (three condensed 1D QPs of 20 jerks, DAQP): solve time per 3D plan over the 960
   closed-loop solves of two waypoint flights, p50 and p99; baseline in the same run: one bare DAQP call
   on one axis's QP.
2. The full loop, RobOR+ with the planner, the observer and sensors at 1 kHz physics: real-time factor,
   against GeoTrack on the same flight without a planner.
3. ``rotorswarm reproduce waypoint``: wall time of the 39 trials.

Run: ``python benchmarks/bench_robor.py`` (or ``make bench``).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import daqp
import numpy as np

import rotorswarm.experiments.flights as ex
from common import pct, save
from rotorswarm.experiments import waypoint


def planner_and_loop() -> dict:
    flights = [
        ex.Flight("robor+", "waypoint", k, seed=1000 + k, duration=24.0, start=(-0.65, -1.0, 1.0)) for k in (0, 12)
    ]
    ex.fly(flights[0])  # warm up (compiles)
    solve, update, rtf = [], [], []
    for f in flights:
        sim = ex.build(f)
        planner = sim.trajectory
        orig = planner.update

        def timed(t, est, orig=orig):
            t0 = time.perf_counter()
            ok = orig(t, est)
            update.append(time.perf_counter() - t0)
            return ok

        planner.update = timed
        res = sim.run(f.duration)
        solve.extend(planner.solve_times)
        rtf.append(res.info["realtime_factor"])
    geo = [ex.fly(ex.Flight("geotrack", "hover", 0, seed=5, duration=24.0)).info["realtime_factor"] for _ in range(2)]
    # Baseline: one bare DAQP call on one axis's QP of the same planner.
    pl = ex.planner_for(ex.waypoint_target(), "waypoint")
    H, Phi = pl._H["waypoint"], np.ascontiguousarray(pl.Phi)
    rng = np.random.default_rng(0)
    bu = np.concatenate([np.full(pl.N, 120.0), np.tile([4.0, 3.0, 14.0], pl.N)])
    raw = []
    for _ in range(500):
        f = rng.normal(0, 50, pl.N)
        t0 = time.perf_counter()
        daqp.solve(H, f, Phi, bu, -bu)
        raw.append(time.perf_counter() - t0)
    return {
        "solves": len(solve),
        "solve_us_p50": 1e6 * pct(solve, 50),
        "solve_us_p99": 1e6 * pct(solve, 99),
        "update_us_p50": 1e6 * pct(update, 50),
        "update_us_p99": 1e6 * pct(update, 99),
        "daqp_one_axis_us_p50": 1e6 * pct(raw, 50),
        "solve_over_one_axis": pct(solve, 50) / pct(raw, 50),
        "robor_plus_planner_rtf_p50": pct(rtf, 50),
        "geotrack_hover_rtf_p50": pct(geo, 50),
    }


def reproduce_waypoint() -> dict:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        waypoint.run(Path(d))
        return {"reproduce_waypoint_s": time.perf_counter() - t0}


def main() -> dict:
    out = planner_and_loop() | reproduce_waypoint()
    print("## chapter 3 (bench_robor.py)")
    print(
        f"- planner, one 3D plan (3 DAQP QPs of 20 jerks): p50 {out['solve_us_p50']:.0f} us, p99 "
        f"{out['solve_us_p99']:.0f} us over {out['solves']} closed-loop solves; whole update p50 "
        f"{out['update_us_p50']:.0f} us, p99 {out['update_us_p99']:.0f} us; one bare DAQP call "
        f"{out['daqp_one_axis_us_p50']:.0f} us ({out['solve_over_one_axis']:.1f}x)"
    )
    print(
        f"- full loop RobOR+ + planner + observer + sensors: {out['robor_plus_planner_rtf_p50']:.1f}x real time "
        f"(GeoTrack hover, same sensing: {out['geotrack_hover_rtf_p50']:.1f}x)"
    )
    print(f"- rotorswarm reproduce waypoint (39 trials): {out['reproduce_waypoint_s']:.1f} s")
    save("bench_robor", out)
    return out


if __name__ == "__main__":
    main()
