"""Simulator speed (issue [core]).

1. One vehicle, 1 kHz physics, GeoTrack at 100 Hz, motion capture and IMU at 120 Hz with the
   estimator, logging at 100 Hz (the built-in ``circle`` scenario): real-time factor over repeated
   10 s runs. Baseline in the same run: the bare plant integrated over the same 10 s in the same
   event-sized chunks, which shows what the rest of the loop costs.
2. Batched dynamics: vehicle-steps per second of :class:`Multirotors` (RK4, 1 ms) for N = 1,000 and
   10,000, against the same RK4 written with numpy on the reference right-hand side.

Run: ``python benchmarks/bench_sim.py`` (or ``make bench``).
"""

from __future__ import annotations

import time

import numpy as np

from common import pct, save
from rotorswarm.sim.scenario import build_simulation, load_scenario
from rotorswarm.vehicle.airframe import load_airframe
from rotorswarm.vehicle.dynamics import Multirotors, PlantParameters, derivative_reference, make_state


def single_vehicle(repeats: int = 7, duration: float = 10.0) -> dict:
    sc = load_scenario("circle")
    build_simulation(sc).run(1.0)  # compile and warm up
    rtf = []
    for _ in range(repeats):
        sim = build_simulation(sc)
        res = sim.run(duration)
        rtf.append(res.info["realtime_factor"])
    # Baseline: the plant alone, stepped in chunks of the same mean size as in the closed loop.
    af = load_airframe("quadroxl")
    plant_rtf = []
    for _ in range(repeats):
        plant = Multirotors(PlantParameters.from_airframes(af), make_state(1, 4, rotor_speed=af.hover_speed()))
        cmd = np.full((1, 4), af.hover_speed())
        t0 = time.perf_counter()
        for _ in range(int(duration * 250)):
            plant.step(cmd, 4)
        plant_rtf.append(duration / (time.perf_counter() - t0))
    return {
        "closed_loop_rtf_p50": pct(rtf, 50),
        "closed_loop_rtf_worst": float(min(rtf)),
        "plant_only_rtf_p50": pct(plant_rtf, 50),
        "share_of_time_in_plant": pct(rtf, 50) / pct(plant_rtf, 50),
    }


def batched(n: int, steps: int = 200, repeats: int = 9) -> dict:
    af = load_airframe("quadroxl")
    rng = np.random.default_rng(0)
    params = PlantParameters.from_airframes(af, n)
    state = make_state(n, 4, position=rng.normal(size=(n, 3)), rotor_speed=af.hover_speed())
    plant = Multirotors(params, state)
    cmd = np.full((n, 4), af.hover_speed()) * rng.uniform(0.98, 1.02, (n, 4))
    plant.step(cmd, 1)
    per_step = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        plant.step(cmd, steps)
        per_step.append((time.perf_counter() - t0) / steps)
    # Baseline: numpy RK4 on the reference right-hand side (fewer steps: it is slow).
    s = plant.state.copy()
    z = np.zeros((n, 3))
    f = lambda x: derivative_reference(x, params, cmd, z, z, z)  # noqa: E731
    base = []
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(5):
            k1 = f(s)
            k2 = f(s + 5e-4 * k1)
            k3 = f(s + 5e-4 * k2)
            k4 = f(s + 1e-3 * k3)
            s = s + 1e-3 / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        base.append((time.perf_counter() - t0) / 5)
    p50 = pct(per_step, 50)
    return {
        "n": n,
        "step_us_p50": 1e6 * p50,
        "step_us_p99": 1e6 * pct(per_step, 99),
        "vehicle_steps_per_s_p50": n / p50,
        "numpy_rk4_vehicle_steps_per_s": n / pct(base, 50),
        "speedup_vs_numpy": pct(base, 50) / p50,
    }


def main() -> dict:
    out = {"single_vehicle": single_vehicle(), "batched": [batched(1000), batched(10_000)]}
    sv = out["single_vehicle"]
    print("## simulator (bench_sim.py)")
    print(
        f"- one vehicle, 1 kHz physics, GeoTrack 100 Hz, sensors on: {sv['closed_loop_rtf_p50']:.1f}x real time "
        f"(p50 of 7 runs; worst {sv['closed_loop_rtf_worst']:.1f}x); plant alone {sv['plant_only_rtf_p50']:.0f}x"
    )
    for b in out["batched"]:
        print(
            f"- batched dynamics N = {b['n']}: {b['vehicle_steps_per_s_p50'] / 1e6:.2f}e6 vehicle-steps/s "
            f"(step p50 {b['step_us_p50']:.0f} us, p99 {b['step_us_p99']:.0f} us); numpy RK4 "
            f"{b['numpy_rk4_vehicle_steps_per_s'] / 1e6:.2f}e6 -> {b['speedup_vs_numpy']:.0f}x"
        )
    save("bench_sim", out)
    return out


if __name__ == "__main__":
    main()
