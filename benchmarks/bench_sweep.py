"""Sweep speed (issue [sweep]).

1. A 1,000-trial sweep of short flights (2 s hover, perfect state; geotrack and robor+ × 10 mass errors ×
   5 winds × 10 seeds): trials/s batched with 1 and 2 local workers and through a local Ray cluster (a head
   and a worker node, 1 CPU each, started and stopped here), and unbatched (``batch_size = 1``) with 2
   workers on 100 of them; baseline in the same run: the direct loop (each trial built and flown alone,
   no engine), its per-trial cost p50/p99 over 100 trials.
2. Batched trials: 1,000 trials of a 20 s RobOR+ circle with motion capture and IMU (random mass error,
   wind and sensor noise), batched with 1 and 2 local workers; baseline in the same run: the same trials
   flown one by one (p50 over 5). Target: under two minutes, and ≥ 50× the one-by-one trials/s.

Run: ``python benchmarks/bench_sweep.py`` (or ``make bench``).
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import pct, save
from rotorswarm.sweep import run_sweep, sweep_from_table
from rotorswarm.sweep.batch import fly

SHORT = {
    "name": "bench-short",
    "controllers": ["geotrack", "robor+"],
    "scenarios": ["hover"],
    "seeds": 10,
    "duration_s": 2.0,
    "settle_s": 1.0,
    "parameters": {
        "mass_error": {"min": -0.3, "max": 0.3, "steps": 10},
        "wind_m_s": {"min": 0.0, "max": 2.0, "steps": 5},
    },
}

LONG = {
    "name": "bench-long",
    "mode": "random",
    "draws": 1000,
    "controllers": ["robor+"],
    "scenarios": ["circle"],
    "duration_s": 20.0,
    "settle_s": 5.0,
    "batch_size": 1000,
    "parameters": {
        "mass_error": {"min": -0.3, "max": 0.3},
        "wind_m_s": {"min": 0.0, "max": 2.0},
        "sensor_noise_scale": {"min": 0.5, "max": 2.0},
    },
}


def _timed_sweep(spec, **kw) -> float:
    out = Path(tempfile.mkdtemp(prefix="bench-sweep-"))
    try:
        t0 = time.perf_counter()
        run = run_sweep(spec, out, **kw)
        wall = time.perf_counter() - t0
        assert run.status == "complete" and run.failed == 0, run
        return wall
    finally:
        shutil.rmtree(out, ignore_errors=True)


class RayCluster:
    """A head and a worker node (1 CPU each) on 127.0.0.1 in a temporary folder; :meth:`stop` kills them."""

    def __init__(self) -> None:
        self.tmp = tempfile.mkdtemp(prefix="rsray-", dir="/tmp")
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.groups: set[int] = set()
        ray = str(Path(sys.executable).with_name("ray"))
        env = dict(os.environ, RAY_TMPDIR=self.tmp, RAY_USAGE_STATS_ENABLED="0")
        common = ["--node-ip-address", "127.0.0.1", "--num-cpus", "1", "--disable-usage-stats"]
        for args in (
            ["--head", "--port", str(self.port), "--include-dashboard=false", "--temp-dir", self.tmp],
            ["--address", self.address],
        ):
            p = subprocess.Popen([ray, "start", *args, *common], env=env, start_new_session=True,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
            self.groups.add(p.pid)
            if p.wait(timeout=120) != 0:
                self.stop()
                raise RuntimeError("ray start failed")

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def _ours(self) -> list[int]:
        pids = []
        for e in os.listdir("/proc"):
            if not e.isdigit() or int(e) == os.getpid():
                continue
            try:
                cmd = Path(f"/proc/{e}/cmdline").read_bytes().decode(errors="replace")
                pgid = os.getpgid(int(e))
            except (OSError, ProcessLookupError):
                continue
            if pgid in self.groups or self.tmp in cmd:
                pids.append(int(e))
        return pids

    def stop(self) -> None:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for pid in self._ours():
                try:
                    os.kill(pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + 5
            while self._ours() and time.monotonic() < deadline:
                time.sleep(0.2)
        shutil.rmtree(self.tmp, ignore_errors=True)


def short_flights() -> dict:
    spec = sweep_from_table(SHORT)
    trials = spec.trials()
    assert len(trials) == 1000
    fly(trials[:2])  # warm up (numba's cache, imports)
    direct = []
    for t in trials[::10]:  # 100 trials across every controller and parameter
        t0 = time.perf_counter()
        fly([t])
        direct.append(time.perf_counter() - t0)
    res = {"trials": 1000, "direct_p50_s": pct(direct, 50), "direct_p99_s": pct(direct, 99)}
    res["direct_trials_per_s"] = 1.0 / res["direct_p50_s"]
    for jobs in (1, 2):
        wall = _timed_sweep(spec, jobs=jobs)
        res[f"batched_{jobs}_workers_wall_s"] = wall
        res[f"batched_{jobs}_workers_trials_per_s"] = 1000 / wall
    cluster = RayCluster()
    try:
        wall = _timed_sweep(spec, ray=cluster.address)
    finally:
        cluster.stop()
    res["ray_wall_s"], res["ray_trials_per_s"] = wall, 1000 / wall
    sub = sweep_from_table({**SHORT, "seeds": 1, "batch_size": 1})  # 100 trials, each alone, through the engine
    wall = _timed_sweep(sub, jobs=1)
    res["unbatched_1_worker_per_trial_s"] = wall / 100  # against direct_p50_s: the engine's overhead
    wall = _timed_sweep(sub, jobs=2)
    res["unbatched_2_workers_trials_per_s"] = 100 / wall
    return res


def batched_long() -> dict:
    spec = sweep_from_table(LONG)
    trials = spec.trials()
    alone = []
    fly(trials[:1])  # warm up
    for t in trials[:5]:
        t0 = time.perf_counter()
        fly([t])
        alone.append(time.perf_counter() - t0)
    res = {"trials": 1000, "flight_s": 20.0, "alone_p50_s": pct(alone, 50), "alone_p99_s": pct(alone, 99)}
    for jobs in (1, 2):
        wall = _timed_sweep(spec, jobs=jobs)
        res[f"batched_{jobs}_workers_wall_s"] = wall
        res[f"batched_{jobs}_workers_speedup"] = (1000 / wall) * res["alone_p50_s"]
    return res


def main() -> None:
    print("## sweep")
    load = os.getloadavg()[0]
    a = short_flights()
    print(
        f"1,000 short trials (2 s hover): direct loop {a['direct_p50_s'] * 1e3:.0f} ms/trial p50 "
        f"({a['direct_p99_s'] * 1e3:.0f} ms p99) = {a['direct_trials_per_s']:.1f} trials/s; batched sweep "
        f"{a['batched_1_workers_trials_per_s']:.0f} trials/s (1 worker), {a['batched_2_workers_trials_per_s']:.0f} "
        f"(2 workers), {a['ray_trials_per_s']:.0f} (Ray, 2 nodes); unbatched through the engine "
        f"{a['unbatched_1_worker_per_trial_s'] * 1e3:.0f} ms/trial (1 worker), "
        f"{a['unbatched_2_workers_trials_per_s']:.1f} trials/s (2 workers)"
    )
    b = batched_long()
    print(
        f"1,000 trials of a 20 s RobOR+ circle with sensing: one by one {b['alone_p50_s']:.2f} s/trial p50; "
        f"batched {b['batched_1_workers_wall_s']:.1f} s (1 worker, {b['batched_1_workers_speedup']:.0f}x), "
        f"{b['batched_2_workers_wall_s']:.1f} s (2 workers, {b['batched_2_workers_speedup']:.0f}x)"
    )
    path = save("sweep", {"load_average_1min": load, "short": a, "long": b})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
