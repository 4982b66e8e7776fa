"""Chapter 4 speed (issue [mpc]).

1. Linear MPC (4.4): solve time of the block QP (3 axes × 12 accelerations, DAQP) over the closed-loop
   solves of the Table 4.1 square, for nominal, tube and robust MPC; p50 and p99.
2. Obstacle NMPC (4.26)–(4.30) with i_N = 5 slots: every problem met in closed loop in scenarios 1 and 3
   (flown with the fast path) is solved again by IPOPT, timed as it runs in closed loop (primal warm start
   from the shifted previous plan and the previous solve's multipliers). The optimum is compared with
   IPOPT given exactly what the SQP gets, the same primal start without multipliers: the NLP is
   non-convex (inside a keep-out disc with the slack active there are several local optima), and the
   multipliers alone can steer IPOPT to another one, so the comparison is between the solvers from the
   same start. The gap to the closed-loop IPOPT is reported as well. Reported: p50/p99 of both, the
   speed-up, failed solves, the relative differences of the optimal costs.
   Two configurations, measured in the same run (and their SQP problems re-solved alternately, so that
   both see the same load on a shared machine): ``route`` (the defaults since [obstacle-flight]: the
   global route tracked at every step, N = 12 growing steps spanning 1.2 s) and ``thesis`` (N = 12 steps
   of 20 ms, 0.24 s, steering for the goal itself: the baseline the solve budget is compared with).

Run: ``python benchmarks/bench_mpc.py`` (or ``make bench``).
"""

from __future__ import annotations

import numpy as np

from common import pct, save
from rotorswarm.experiments.flights import CONDITIONS_CH4, Flight, build, fly
from rotorswarm.experiments.mpc_square import MPC_CONTROLLERS
from rotorswarm.experiments.obstacles import OBSTACLE_GOAL, OBSTACLE_START, obstacle_scenarios
from rotorswarm.mpc.limits import OBSTACLE_WEIGHTS


def linear_mpc() -> dict:
    out = {}
    for c in MPC_CONTROLLERS:
        f = Flight(c, "square", 0, seed=5000, duration=25.0, conditions=CONDITIONS_CH4, start=(-1.0, -1.0, 1.0))
        fly(f)  # warm up
        sim = build(f)
        sim.run(f.duration)
        st = np.array(sim.controller.solve_times)
        out[c] = {
            "solves": int(st.size),
            "us_p50": 1e6 * pct(st, 50),
            "us_p99": 1e6 * pct(st, 99),
            "failed": sim.controller.failures,
        }
    return out


def cost_at(nmpc, r, xi0: np.ndarray, tgt: np.ndarray) -> float:
    """The NLP's cost at a solution, its slack ε taken at the bound ε ≥ 0 where a solver returns it a hair
    below: IPOPT relaxes bounds by 1e-8 (``bound_relax_factor``), which with the slack's weight of 1e5
    would credit it up to 1e-3 of cost it did not earn."""
    return nmpc.cost(r.plan, max(r.slack, 0.0), xi0, tgt)


CONFIGS = {"route": {}, "thesis": {"guide": False, "horizon_s": 0.0}}


def obstacle_nmpc(config: dict, keep: list | None = None) -> dict:
    """The closed-loop problems of scenarios 1 and 3 flown with ``config``, solved again by IPOPT; with
    ``keep`` the problems and a fresh NLP are appended to it (for :func:`interleaved`)."""
    maps = obstacle_scenarios()
    problems = []
    sqp_times = []
    for name in ("1", "3"):
        f = Flight(
            "obstacle-mpc",
            "goal",
            0,
            seed=6000,
            duration=20.0,
            conditions=CONDITIONS_CH4,
            start=OBSTACLE_START,
            goal=OBSTACLE_GOAL,
            obstacles=maps[name],
            controller_params={"solver": "sqp", **OBSTACLE_WEIGHTS, **config},
        )
        sim = build(f)
        ctrl = sim.controller
        orig = ctrl.nmpc.solve_sqp

        def record(xi0, tgt, sel, warm=None, orig=orig):
            r = orig(xi0, tgt, sel, warm)
            problems.append((xi0.copy(), tgt.copy(), sel, None if warm is None else warm.copy(), r))
            sqp_times.append(r.seconds)
            return r

        ctrl.nmpc.solve_sqp = record
        sim.run(f.duration)

    def fresh_nmpc():
        flight = Flight(
            "obstacle-mpc",
            "goal",
            0,
            seed=1,
            duration=1.0,
            conditions=CONDITIONS_CH4,
            start=OBSTACLE_START,
            goal=OBSTACLE_GOAL,
            obstacles=maps["1"],
            controller_params={**OBSTACLE_WEIGHTS, **config},
        )
        return build(flight).controller.nmpc

    nmpc, ref = fresh_nmpc(), fresh_nmpc()  # closed-loop IPOPT (carries multipliers) and the reference
    if keep is not None:
        keep.append((problems, fresh_nmpc()))
    ipopt_times, rel, rel_seq, fails_i, fails_s = [], [], [], 0, 0
    for xi0, tgt, sel, warm, rs in problems:
        # Timed: IPOPT as it runs in closed loop, warm-started with the previous solve's multipliers too.
        ri = nmpc.solve_ipopt(xi0, tgt, sel, warm)
        ipopt_times.append(ri.seconds)
        # The reference for the optimum: IPOPT given what the SQP gets, the same primal warm start only.
        rr = ref.solve_ipopt(xi0, tgt, sel, warm, use_duals=False)
        fails_i += not (ri.ok and rr.ok)
        fails_s += not rs.ok
        if ri.ok and rr.ok and rs.ok:
            cs, cr, ci = (cost_at(nmpc, r, xi0, tgt) for r in (rs, rr, ri))
            rel.append((cs - cr) / max(1.0, abs(cr)))
            rel_seq.append((cs - ci) / max(1.0, abs(ci)))
    rel, rel_seq = np.array(rel), np.array(rel_seq)
    return {
        "solves": len(problems),
        "ipopt_ms_p50": 1e3 * pct(ipopt_times, 50),
        "ipopt_ms_p99": 1e3 * pct(ipopt_times, 99),
        "sqp_ms_p50": 1e3 * pct(sqp_times, 50),
        "sqp_ms_p99": 1e3 * pct(sqp_times, 99),
        "speedup_p50": pct(ipopt_times, 50) / pct(sqp_times, 50),
        "failed_ipopt": int(fails_i),
        "failed_sqp": int(fails_s),
        "max_rel_cost_gap_sqp_minus_ipopt": float(rel.max()),
        "min_rel_cost_gap": float(rel.min()),
        "share_within_1e-3": float(np.mean(np.abs(rel) <= 1e-3)),
        # Against IPOPT warm-started with multipliers as well: a different local optimum at times.
        "closed_loop_ipopt": {
            "max_rel_cost_gap": float(rel_seq.max()),
            "min_rel_cost_gap": float(rel_seq.min()),
            "share_within_1e-3": float(np.mean(np.abs(rel_seq) <= 1e-3)),
            "outside_1e-3": int(np.sum(np.abs(rel_seq) > 1e-3)),
        },
    }


def interleaved(kept: list, repeats: int = 3) -> dict:
    """SQP solve times of the route's and the thesis's closed-loop problems, solved alternately (problem i
    of one, then problem i of the other, ``repeats`` times over): both measured under the same load."""
    (pr, nr), (pt, nt) = kept
    tr, tt = [], []
    for _ in range(repeats):
        for i in range(max(len(pr), len(pt))):
            if i < len(pr):
                xi0, tgt, sel, warm, _ = pr[i]
                tr.append(nr.solve_sqp(xi0, tgt, sel, warm).seconds)
            if i < len(pt):
                xi0, tgt, sel, warm, _ = pt[i]
                tt.append(nt.solve_sqp(xi0, tgt, sel, warm).seconds)
    return {
        "solves_each": len(tr),
        "route_ms_p50": 1e3 * pct(tr, 50),
        "route_ms_p99": 1e3 * pct(tr, 99),
        "thesis_ms_p50": 1e3 * pct(tt, 50),
        "thesis_ms_p99": 1e3 * pct(tt, 99),
        "ratio_p50": pct(tr, 50) / pct(tt, 50),
        "ratio_p99": pct(tr, 99) / pct(tt, 99),
    }


def main() -> dict:
    kept: list = []
    out = {"linear": linear_mpc(), "obstacle": {k: obstacle_nmpc(v, kept) for k, v in CONFIGS.items()}}
    out["sqp_interleaved"] = iv = interleaved(kept)
    print("## chapter 4 (bench_mpc.py)")
    for c, v in out["linear"].items():
        print(
            f"- {c}: block QP p50 {v['us_p50']:.0f} us, p99 {v['us_p99']:.0f} us over {v['solves']} solves "
            f"({v['failed']} failed)"
        )
    for name, o in out["obstacle"].items():
        _print_obstacle(name, o)
    print(
        f"- SQP re-solved alternately, {iv['solves_each']} each: route p50 {iv['route_ms_p50']:.2f} ms, p99 "
        f"{iv['route_ms_p99']:.2f} ms; thesis p50 {iv['thesis_ms_p50']:.2f} ms, p99 {iv['thesis_ms_p99']:.2f} ms; "
        f"route / thesis p50 {iv['ratio_p50']:.2f}x, p99 {iv['ratio_p99']:.2f}x"
    )
    save("bench_mpc", out)
    return out


def _print_obstacle(name: str, o: dict) -> None:
    print(
        f"- obstacle NMPC ({name}), 5 slots, {o['solves']} closed-loop problems: IPOPT p50 {o['ipopt_ms_p50']:.2f} ms, "
        f"p99 {o['ipopt_ms_p99']:.2f} ms; SQP+DAQP p50 {o['sqp_ms_p50']:.2f} ms, p99 {o['sqp_ms_p99']:.2f} ms "
        f"({o['speedup_p50']:.1f}x); failed: IPOPT {o['failed_ipopt']}, SQP {o['failed_sqp']}; cost gap "
        f"(SQP − IPOPT)/max(1, |IPOPT|) in [{o['min_rel_cost_gap']:.1e}, {o['max_rel_cost_gap_sqp_minus_ipopt']:.1e}],"
        f" {100 * o['share_within_1e-3']:.1f} % within 1e-3 of IPOPT from the same start"
    )
    c = o["closed_loop_ipopt"]
    print(
        f"  against IPOPT warm-started with the previous multipliers too: gap in [{c['min_rel_cost_gap']:.1e}, "
        f"{c['max_rel_cost_gap']:.1e}], {c['outside_1e-3']} problems outside 1e-3 (other local optima)"
    )


if __name__ == "__main__":
    main()
