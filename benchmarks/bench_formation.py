"""Formation law speed (issue [formation], partial).

1. The balancing law (5.4) with the cycle graph for 10,000 agents on a closed curve given as 200 points
   (exact closest-point search over blocks of segments): time per step of the whole swarm, for agents
   scattered in a 50 m cube ("far", the start of a formation) and near the curve ("near").
2. The complete graph on a sphere for 1,000 agents (all pairs, numpy): time per step.
3. The whole-swarm simulation (1 kHz physics, capture and IMU, per-UAV velocity-mode MPC at 50 Hz,
   attitude control and observer at 100 Hz, the law with the collision-avoidance filter) of 100, 1,000
   and 10,000 hexarotors on a circle: real-time factor (median of 3 runs), and where the time goes (the
   share of each part in one more run under cProfile). The two big swarms are logged at 10 Hz (a 10,000
   vehicle log at 100 Hz holds 50 MB per second of flight).
4. The swarm's two batched kernels alone (the attitude law (3.21) and the formation MPC's screen) at 1,000
   and 10,000 vehicles: time per call.
Baseline in the same run: 100 agents, to show the scaling.

Run: ``python benchmarks/bench_formation.py`` (or ``make bench``); ``--swarm`` runs part 3 only and
``--kernels`` part 4 only (both also run against an older checkout with ``PYTHONPATH``, for before/after
figures).
"""

from __future__ import annotations

import cProfile
import functools
import pstats
import sys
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


# Where the whole-swarm simulation's time goes: (label, file suffix, function name), cumulative times.
PARTS = (
    ("plant (vehicle/dynamics.py)", "vehicle/dynamics.py", "step"),
    ("MPC QPs (mpc/linear.py)", "formation/stack.py", "_mpc"),
    ("safety filter (formation/avoidance.py)", "formation/avoidance.py", "safe_velocity"),
    ("balancing law (formation/balancing.py)", "formation/balancing.py", "swarm_velocity"),
    ("attitude control (control/mpc.py)", "control/mpc.py", "acceleration_to_command"),
    ("observer (control/observer.py)", "control/observer.py", "update"),
    ("sensing (sensing/*)", "sim/runner.py", "_sensing"),
    ("allocation (vehicle/allocation.py)", "vehicle/allocation.py", "__call__"),
    ("logger (sim/runner.py)", "sim/runner.py", "record"),
)
SWARMS = ((100, 15.0, 3.0, 100.0), (1000, 120.0, 2.0, 10.0), (10_000, 1200.0, 1.0, 10.0))  # n, R, s, log Hz


def _swarm_case(n: int, radius: float, duration: float):
    from rotorswarm.formation.case import FormationCase
    from rotorswarm.formation.shapes import Circle
    from rotorswarm.mpc.limits import MPCLimits

    lim = MPCLimits(velocity=(1.5, 1.5, 1.0), position_min=(-5000, -5000, 0.2), position_max=(5000, 5000, 10))
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    start = np.column_stack([(radius + 1) * np.cos(ang), (radius + 1) * np.sin(ang), np.ones(n)])
    return FormationCase(f"circle-{n}", Circle((0, 0, 1.0), radius), start, duration=duration, extra={"limits": lim})


def _shares(stats: pstats.Stats, total: float) -> dict[str, float]:
    cum: dict[str, float] = {}
    for (file, _, func), (_, _, _, ct, _) in stats.stats.items():  # type: ignore[attr-defined]
        file = file.replace("\\", "/")
        for label, suffix, name in PARTS:
            hit = func == name and file.endswith(suffix)
            if name == "_mpc":  # the QPs, however the stack calls them
                hit = file.endswith("mpc/linear.py") and func in ("solve_batch", "first_inputs")
            if name == "_sensing":
                hit = file.endswith(suffix) and func in ("_imu", "_mocap")
            if hit:
                cum[label] = cum.get(label, 0.0) + ct
    shares = {label: round(cum.get(label, 0.0) / total, 3) for label, _, _ in PARTS}
    shares["rest"] = round(1.0 - sum(shares.values()), 3)
    return shares


def swarm_rows(runs: int = 3) -> dict:
    """Real-time factor (median of ``runs``) and per-part time shares of the whole-swarm simulation."""
    from rotorswarm.sim.formation import build_formation

    out = {}
    for n, radius, dur, log_hz in SWARMS:
        case = _swarm_case(n, radius, dur)
        build_formation(case, log_hz=log_hz).run(0.05)  # compile
        rtf, cpu = [], []
        for _ in range(runs):
            sim = build_formation(case, log_hz=log_hz)
            c0 = time.process_time()
            rtf.append(sim.run(dur).info["realtime_factor"])
            cpu.append(time.process_time() - c0)
        sim = build_formation(case, log_hz=log_hz)
        prof = cProfile.Profile()
        t0 = time.perf_counter()
        prof.enable()
        sim.run(dur)
        prof.disable()
        total = time.perf_counter() - t0
        out[f"swarm_sim_{n}"] = {
            "realtime_factor": float(np.median(rtf)),
            "realtime_factor_runs": rtf,
            "cpu_realtime_factor": dur / float(np.median(cpu)),  # flight time over the process's CPU time
            "sim_s": dur,
            "log_hz": log_hz,
            "shares": _shares(pstats.Stats(prof), total),
        }
        print(f"- swarm_sim_{n}: {out[f'swarm_sim_{n}']}", flush=True)
    return out


def kernel_rows(repeats: int = 30) -> dict:
    """Per-call time (p50, p99) of the swarm's two batched kernels at 1,000 and 10,000 vehicles on random
    states: the attitude law (3.21) and the formation MPC's screen (the unconstrained minimisers and their
    check). Run it with ``PYTHONPATH`` on another copy of the code for a baseline."""
    from rotorswarm.control.laws import so3_torque as attitude_torque
    from rotorswarm.formation.stack import FORMATION_VELOCITY
    from rotorswarm.geometry import expm_so3
    from rotorswarm.mpc.limits import MPCLimits
    from rotorswarm.mpc.linear import AxisMPC, BlockMPC

    rng = np.random.default_rng(0)
    vel, alt = AxisMPC(0.02, 15, 0.05, (0.0, 20.0)), AxisMPC(0.02, 15, 0.05, (20.0, 20.0))
    lim = MPCLimits(velocity=FORMATION_VELOCITY, position_min=(-5000, -5000, 0.2), position_max=(5000, 5000, 10))
    block = BlockMPC((vel, vel, alt), *lim.bounds(9.81))
    out = {}
    for n in (1000, 10_000):
        R, R_ref = expm_so3(rng.normal(0, 0.3, (n, 3))), expm_so3(rng.normal(0, 0.3, (n, 3)))
        w, zero = rng.normal(0, 1, (n, 3)), np.zeros((n, 3))
        J, k_w = np.diag([0.02, 0.02, 0.04]), np.array([14.0, 14.0, 8.0])
        ts = timed(functools.partial(attitude_torque, J, R, w, R_ref, zero, zero, 12.0, k_w, zero), repeats)
        out[f"attitude_torque_{n}"] = {"ms_p50": 1e3 * pct(ts, 50), "ms_p99": 1e3 * pct(ts, 99)}
        xi0 = np.stack([rng.uniform(-100, 100, (n, 3)), rng.uniform(-1, 1, (n, 3))], axis=2)
        target = np.stack([np.zeros((n, 3)), rng.uniform(-1, 1, (n, 3))], axis=2)
        xi0[:, 2, 0] = target[:, 2, 0] = 1.0
        ts = timed(functools.partial(block._screen, xi0, target), repeats)
        out[f"mpc_screen_{n}"] = {"ms_p50": 1e3 * pct(ts, 50), "ms_p99": 1e3 * pct(ts, 99)}
    for k, v in out.items():
        print(f"- {k}: p50 {v['ms_p50']:.3f} ms, p99 {v['ms_p99']:.3f} ms per call", flush=True)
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
        ts = timed(lambda x=x: swarm_velocity(sph, x, spacing="thesis"), 7)  # (5.4): the figure in benchmarks.md
        out[f"sphere_complete_{n}"] = {"ms_p50": 1e3 * pct(ts, 50), "ms_p99": 1e3 * pct(ts, 99)}
    out.update(kernel_rows())
    out.update(swarm_rows())
    print("## formation law (bench_formation.py)")
    for k, v in out.items():
        if "realtime_factor" in v:
            print(f"- {k}: {v['realtime_factor']:.2f}x real time")
        else:
            print(f"- {k}: p50 {v['ms_p50']:.2f} ms, p99 {v['ms_p99']:.2f} ms per step")
    save("bench_formation", out)
    return out


if __name__ == "__main__":
    if "--kernels" in sys.argv:  # ``--kernels [RESULT_NAME]``
        rest = sys.argv[sys.argv.index("--kernels") + 1 :]
        save(rest[0] if rest else "bench_formation_kernels", kernel_rows())
    elif "--swarm" in sys.argv:  # ``--swarm [RESULT_NAME]``
        rest = sys.argv[sys.argv.index("--swarm") + 1 :]
        save(rest[0] if rest else "bench_formation_swarm", swarm_rows())
    else:
        main()
