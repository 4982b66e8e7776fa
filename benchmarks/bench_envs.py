"""Gymnasium environment speed (issue [api]).

1. One :class:`HoverEnv` (``hover`` scenario: 1 kHz physics, 100 Hz policy, so one env step is 10 physics
   steps), at each action level: env steps per second and the step time's p50 and p99, random actions.
2. :class:`VectorHoverEnv`, N = 1,000 vehicles on one batched plant, ``thrust_torque``: the same figures per
   vector step, vehicle-steps per second, and the ratio of its per-vehicle-step rate to the single env's.
   Baseline in the same run, for both: a copy of the bare plant advanced by one control period (10 physics
   steps in one call) right after each env step, so that both see the same machine load; it shows what the
   environment around the plant costs.

Run: ``python benchmarks/bench_envs.py`` (or ``python benchmarks/run_all.py bench_envs``).
"""

from __future__ import annotations

import time

import numpy as np

from common import pct, save
from rotorswarm.envs import ACTION_LEVELS, HoverEnv, VectorHoverEnv
from rotorswarm.vehicle.dynamics import Multirotors


def _bare_plant(env):
    """A copy of the env's plant and its hover command, and the physics steps of one control period."""
    plant = env.sim.plant
    twin = Multirotors(plant.params, plant.state.copy(), plant.dt)
    return twin, np.ascontiguousarray(env.sim.rotor_cmd.copy()), round(env.sim.control_period / plant.dt)


def _time_steps(env, actions: np.ndarray, steps: int) -> tuple[list[float], list[float]]:
    """Step times of the env, and of the bare plant by one control period measured right after each (same load)."""
    twin, cmd, per = _bare_plant(env)
    out, base = [], []
    for i in range(steps):
        t0 = time.perf_counter()
        _, _, term, trunc, _ = env.step(actions[i])
        t1 = time.perf_counter()
        twin.step(cmd, per)
        base.append(time.perf_counter() - t1)
        out.append(t1 - t0)
        if np.ndim(term) == 0 and (term or trunc):  # the single env: a new episode (not timed)
            env.reset()
            twin, cmd, per = _bare_plant(env)
    return out, base


def _figures(t: list[float], base: list[float], n: int) -> dict:
    p50 = pct(t, 50)
    return {
        "step_us_p50": 1e6 * p50,
        "step_us_p99": 1e6 * pct(t, 99),
        "steps_per_s": 1 / p50,
        "vehicle_steps_per_s": n / p50,
        "plant_only_step_us_p50": 1e6 * pct(base, 50),
        "share_of_time_in_plant": pct(base, 50) / p50,
    }


def single(action: str, steps: int = 3000) -> dict:
    env = HoverEnv(action=action, episode_s=30.0)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = (0.1 * rng.uniform(-1, 1, (steps + 100, *env.action_space.shape))).astype(np.float32)
    _time_steps(env, acts, 100)  # warm up
    t, base = _time_steps(env, acts[100:], steps)
    return {"action": action, "steps": steps, **_figures(t, base, 1)}


def vector(n: int = 1000, steps: int = 300) -> dict:
    env = VectorHoverEnv(num_envs=n, action="thrust_torque", episode_s=30.0)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = (0.1 * rng.uniform(-1, 1, (steps + 20, n, 4))).astype(np.float32)
    _time_steps(env, acts, 20)
    t, base = _time_steps(env, acts[20:], steps)
    return {"n": n, "action": "thrust_torque", "steps": steps, **_figures(t, base, n)}


def main() -> dict:
    out = {"single": [single(a) for a in ACTION_LEVELS], "vector": vector()}
    tt = next(s for s in out["single"] if s["action"] == "thrust_torque")
    v = out["vector"]
    v["ratio_vs_single_per_vehicle_step"] = v["vehicle_steps_per_s"] / tt["vehicle_steps_per_s"]
    print("## environments (bench_envs.py)")
    for s in out["single"]:
        print(
            f"- HoverEnv {s['action']}: {s['steps_per_s']:,.0f} env steps/s "
            f"(step p50 {s['step_us_p50']:.0f} us, p99 {s['step_us_p99']:.0f} us; 10 physics steps each); "
            f"plant alone {s['plant_only_step_us_p50']:.0f} us"
        )
    print(
        f"- VectorHoverEnv N = {v['n']:,}: {v['steps_per_s']:,.0f} vector steps/s = "
        f"{v['vehicle_steps_per_s'] / 1e3:,.0f}k vehicle-steps/s (step p50 {v['step_us_p50'] / 1e3:.2f} ms, "
        f"p99 {v['step_us_p99'] / 1e3:.2f} ms); {v['ratio_vs_single_per_vehicle_step']:.0f}x the single env per "
        f"vehicle-step; plant alone {v['plant_only_step_us_p50'] / 1e3:.2f} ms ({100 * v['share_of_time_in_plant']:.0f}%)"
    )
    save("bench_envs", out)
    return out


if __name__ == "__main__":
    main()
