"""Run every benchmark (``make bench``); each prints its figures and writes benchmarks/results/*.json."""

from __future__ import annotations

import importlib
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

BENCHES = [
    "bench_sim",
    "bench_robor",
    "bench_mpc",
    "bench_obstacle_fields",
    "bench_formation",
    "bench_swarm",
    "bench_web",
    "bench_envs",
    "bench_sweep",
    "bench_bridges",
    "bench_fleet",
    "bench_swarm_tls",
    "bench_import",
]

if __name__ == "__main__":
    print(f"# rotorswarm benchmarks, {time.strftime('%Y-%m-%d')}")
    for name in sys.argv[1:] or BENCHES:
        importlib.import_module(name).main()
