"""The firmware rig's speed against real time ([fleet]): Betaflight 4.6 SITLs in lock-step with the swarm's physics.

``rotorswarm swarm up --firmware betaflight`` (swarm/rig.py) flies each vehicle with its own rig SITL in
lock-step; each 10 ms control instant is the world's physics and 10 SITL exchanges at 1 kHz, a NatNet
frame, the ``rotorswarm mocap`` process publishing it and every agent answering it. Measured here, on this
machine, in one run:

* **1 vehicle** (a swarm needs two agents): the lock-step loop of one SITL and the physics of one vehicle,
  in one process without the rig's world, NatNet, mocap or agents: the rig's plant, IMU and wind of a
  one-vehicle case (:func:`~rotorswarm.sim.formation.formation_parts`) in the simulator's runner, the SITL
  exchange as a 1 kHz fast loop exactly as :class:`~rotorswarm.swarm.rig.RigWorld` does it, the radio
  arming it and holding the hover throttle (Betaflight's rate mode, sticks centred). Beside it in the same
  run, the same loop with the SITL replaced by constant hover rotor speeds (the physics alone), and the
  raw lock-step SITL without physics (``python -m rotorswarm.bridges.sitl_lockstep bench``) for 1, 2, 4
  and 8 SITLs stepped together.
* **2, 4 and 8 vehicles**: full rig runs (``swarm up --firmware betaflight``'s configuration, one world,
  one mocap and N agent processes), on the ground at the start, a circle of radius 1.0 m (2), 1.2 m (4) and
  2.0 m (8), ``--duration`` s of simulated flight; and the same flight (same starts, shape, airframe, seed)
  on the plain simulated world in lock-step attitude mode (``swarm up --lockstep --command-mode attitude``).
  Two agents take off and hold where they are (an agent flies the law only with a neighbour on each side,
  swarm/ring.py ``arc_neighbours``): the 2-vehicle rows time the pipeline, not a formation.

For each: the real-time factor (simulated s / wall s of the flight, boot excluded: world.json's
``realtime_factor``), the wall time of a control instant p50/p99 (world.json's ``instant_wall_ms``) and the
part of it the world waited for the mocap process and the agents (``lockstep_wait_ms``), the boot (from
the processes' start to the flight's t = 0: SITLs up and calibrated, then mocap and agents connected),
whether the formation converged (5 cm, 3 % balance), and the CPU the processes used during the flight by
role (``/proc``: the world's Python process, its SITLs, the mocap process, the agents; and the rest of the
machine, since this machine is shared). Each flight ``--repeat`` times (default 2), interleaved; medians
quoted. A run that fails (e.g. the mocap process giving up before the SITLs stream, swarm/mocap.py
``FIRST_FRAME_S``) is reported with each process's error line and its logs are kept in
``$TMPDIR/bench_fleet_failed``.

Run: ``python benchmarks/bench_fleet.py [--repeat 2] [--duration 10]`` (or ``make bench``; needs ``make
sitl``, skipped with a message without the rig SITL; about 10 minutes on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from common import pct, save

HERE = Path(__file__).resolve()
ROOT = HERE.parents[1]
RADIUS = {2: 1.0, 4: 1.2, 8: 2.0}  # circle radius (m) per swarm size: min separation holds on the ground start
FAILED = Path(tempfile.gettempdir()) / "bench_fleet_failed"  # logs of a failed run are kept here
CHILD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}


def rig_missing() -> str | None:
    """Why the rig cannot run here (no rig SITL, no network namespaces), or None."""
    from rotorswarm.bridges.firmware import SitlError, find_sitl
    from rotorswarm.bridges.sitl_lockstep import NetNamespace

    try:
        find_sitl(variant="rig")
        NetNamespace().close()
    except SitlError as e:
        return str(e)
    return None


def swarm_config(n: int, duration: float, firmware: bool, seed: int = 0):
    """The rig's configuration of ``n`` vehicles on the ground (``firmware``), or the plain world's of the same
    flight in lock-step attitude mode (same starts, shape, airframe, seed)."""
    from rotorswarm.formation.case import grid_start
    from rotorswarm.swarm.config import SwarmConfig
    from rotorswarm.swarm.launch import free_base_port, number_along_shape
    from rotorswarm.swarm.rig import rig_fields

    spec = {"type": "circle", "center": [0.0, 0.0], "radius": RADIUS.get(n, max(1.0, 0.25 * n))}
    start = number_along_shape(spec, grid_start(n, 0.0, spacing=1.0, seed=seed))
    base = free_base_port(2 * n + 4)
    fields = rig_fields(n, base) if firmware else {"lockstep": True, "command_mode": "attitude", "airframe": "quadroxl"}
    return SwarmConfig(
        n=n,
        shape=spec,
        altitude=1.0,
        start=start.tolist(),
        base_port=base,
        duration=duration,
        seed=seed,
        reach=min(2, n - 1),
        **fields,
    )


def _log_clock(line: str) -> float | None:
    """Seconds of the day of a process log line (``HH:MM:SS.mmm name LEVEL …``)."""
    m = re.match(r"(\d\d):(\d\d):(\d\d)\.(\d{3}) ", line)
    return None if m is None else int(m[1]) * 3600 + int(m[2]) * 60 + int(m[3]) + int(m[4]) / 1e3


def _since(t0_day: float, line: str) -> float | None:
    t = _log_clock(line)
    return None if t is None else (t - t0_day) % 86400.0


def _tail(path: Path, chars: int = 1500) -> str:
    return path.read_text(errors="replace")[-chars:] if path.exists() else ""


TICK = os.sysconf("SC_CLK_TCK")
ROLES = ("world", "sitls", "mocap", "agents")


def _processes() -> dict[int, tuple[int, str, float]]:
    """pid → (parent pid, command name, CPU seconds so far) of every process (``/proc/PID/stat``)."""
    out = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                s = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            f = s[s.rindex(")") + 2 :].split()
            out[int(d)] = (int(f[1]), s[s.index("(") + 1 : s.rindex(")")], (int(f[11]) + int(f[12])) / TICK)
    return out


def _busy_s() -> float:
    """CPU seconds the whole machine has been busy (``/proc/stat``: all but idle and iowait)."""
    f = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:8]]
    return (sum(f) - f[3] - f[4]) / TICK


class CpuSampler(threading.Thread):
    """CPU seconds of a swarm's processes by role (the world's Python process, its SITLs, the mocap process
    and its worker, the agents), sampled every ``period`` s: totals when the world logs its start and when it
    exits, so that the flight's share (with the world's final write) is their difference."""

    def __init__(self, procs, log_path: Path, period: float = 0.5) -> None:
        super().__init__(daemon=True)
        self.procs, self.log_path, self.period = procs, log_path, period
        self.seen: dict[int, tuple[str, float]] = {}  # pid → (role, CPU seconds at its last sample)
        self.at_start: dict[str, float] | None = None
        self.start_wall: float | None = None
        self.at_end: dict[str, float] | None = None
        self.end_wall: float | None = None
        self.done = threading.Event()

    def _sample(self) -> None:
        table = _processes()
        roots = {
            p.pid: ("world" if name == "world" else "mocap" if name == "mocap" else "agents")
            for name, p in list(self.procs.procs.items())
        }
        for pid, (ppid, comm, cpu) in table.items():
            role, up, hops = roots.get(pid), ppid, 0
            while role is None and up in table and hops < 4:  # a child of a swarm process
                role = roots.get(up)
                up, hops = table[up][0], hops + 1
            if role is not None:
                if role == "world" and comm.startswith("betaflight"):
                    role = "sitls"
                self.seen[pid] = (role, cpu)

    def totals(self) -> dict[str, float]:
        return {r: sum(c for role, c in self.seen.values() if role == r) for r in ROLES} | {"machine": _busy_s()}

    def run(self) -> None:
        world = None
        while not self.done.is_set():
            self._sample()
            world = world or self.procs.procs.get("world")
            if (
                self.at_start is None
                and self.log_path.exists()
                and " started" in self.log_path.read_text(errors="replace")
            ):
                self.at_start, self.start_wall = self.totals(), time.monotonic()
            if self.at_start is not None and self.at_end is None and world is not None and world.poll() is not None:
                self.at_end, self.end_wall = self.totals(), time.monotonic()
            self.done.wait(self.period)

    def flight(self) -> dict[str, float] | None:
        """Cores used during the flight by role (CPU seconds over the window's wall seconds)."""
        if self.at_start is None or self.at_end is None or self.end_wall <= self.start_wall:
            return None
        wall = self.end_wall - self.start_wall
        out = {r: (self.at_end[r] - self.at_start[r]) / wall for r in ROLES}
        machine = (self.at_end["machine"] - self.at_start["machine"]) / wall
        return out | {"others": machine - sum(out.values()), "machine": machine, "window_s": wall}


def fly(n: int, duration: float, firmware: bool) -> dict:
    """One swarm flight (the rig, or the plain lock-step world) to its end."""
    from rotorswarm.swarm.launch import SwarmProcesses

    cfg = swarm_config(n, duration, firmware)
    # Boot (SITLs, pre-roll, mocap and agents) and the flight at 1/50 of real time at worst.
    timeout = 300.0 + 50.0 * duration
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench_fleet_") as tmp:
        run = Path(tmp)
        procs = SwarmProcesses(cfg, run)
        lt = time.localtime()
        t0_day = lt.tm_hour * 3600 + lt.tm_min * 60 + lt.tm_sec + (time.time() % 1.0)
        t0 = time.monotonic()
        cpu = CpuSampler(procs, run / "logs" / "world.log")
        try:
            procs.start()
            cpu.start()
            code, early, end = None, None, time.monotonic() + timeout
            while code is None and early is None and time.monotonic() < end:
                code = procs.wait_world(1.0)
                ground = procs.procs.get("mocap")  # the rig's mocap process gone before the start: no flight
                if code is None and ground is not None and ground.poll() is not None and cpu.at_start is None:
                    early = f"the mocap process exited ({ground.returncode}) before the start"
            time.sleep(2 * cpu.period)  # the sampler sees the world gone
            if code == 0:
                procs.wait_agents_landed(20.0)
        finally:
            cpu.done.set()
            codes = procs.stop()
        wall = time.monotonic() - t0
        res = procs.results()
        world_log = _tail(run / "logs" / "world.log", 10**6).splitlines()
        world = res.get("world", {})
        out: dict = {
            "vehicles": n,
            "world": "rig" if firmware else "plain",
            "duration_s": duration,
            "radius_m": cfg.shape["radius"],
            "load_average_1min": load,
            "wall_s": wall,
            "world_exit": code,
            "exit_codes": codes,
        }
        ok = code == 0 and world.get("complete") and world.get("realtime_factor") is not None
        if not ok:
            keep = FAILED / f"{'rig' if firmware else 'plain'}-{n}-{time.strftime('%H%M%S')}"
            shutil.copytree(run / "logs", keep, dirs_exist_ok=True)
            out["failed"] = early or ("timeout" if code is None else f"world exit {code}")
            out["world_log_tail"] = _tail(run / "logs" / "world.log") + _tail(run / "logs" / "world.out")
            out["mocap_log_tail"] = _tail(run / "logs" / "mocap.out", 800)
            out["logs_kept_in"] = str(keep)
            out["errors"] = {  # each process's own error line (the CLI's "error: …")
                f.stem: line
                for f in sorted((run / "logs").glob("*.out"))
                for line in f.read_text(errors="replace").splitlines()
                if line.startswith("error")
            }
            return out
    started = next((_since(t0_day, s) for s in world_log if " started" in s), None)
    sitls = next((s for s in world_log if "SITLs up and calibrated in" in s), None)
    out.update(
        realtime_factor=float(world["realtime_factor"]),
        flight_wall_s=duration / float(world["realtime_factor"]),
        boot_s=started,
        instant_wall_ms=world.get("instant_wall_ms"),
        lockstep_wait_ms=world.get("lockstep_wait_ms"),
        converged=bool(world.get("converged")),
        converged_at_s=world.get("converged_at_s"),
        shape_error_m=world.get("shape_error_m"),
        balance_error=world.get("balance_error"),
        min_separation_m=world.get("min_separation_m"),
        lost=world.get("lost"),
        events=world.get("events"),
        cpu_cores_in_flight=cpu.flight(),
        cpu_s_boot={k: v for k, v in (cpu.at_start or {}).items() if k in ROLES},
    )
    if sitls is not None:
        out["sitls_up_s"] = float(re.search(r"calibrated in ([\d.]+) s", sitls)[1])
        out["sitls_up_at_s"] = _since(t0_day, sitls)
    if firmware:
        out["late_answers"] = world.get("late_answers")
    return out


# -- one vehicle: one SITL and one vehicle's physics, without the rig's world -----------------------------------------
def one_vehicle_loop(duration: float) -> dict:
    """The lock-step loop of one SITL with the physics of one vehicle (see the module's description), and the
    same loop's physics alone. Needs CAP_SYS_ADMIN (run by :func:`one_vehicle`)."""
    from rotorswarm.bridges.betaflight import fdm_bytes, motor_to_rotor_order
    from rotorswarm.bridges.frames import ThrustScale
    from rotorswarm.bridges.sitl_lockstep import LockstepConfig, LockstepRig, sticks
    from rotorswarm.sim.clock import SimulatedClock
    from rotorswarm.sim.formation import formation_parts
    from rotorswarm.sim.runner import Simulation
    from rotorswarm.swarm.node import case_of
    from rotorswarm.swarm.rig import LOOP_HZ, PRE_ROLL_S, flight_controller_imu
    from rotorswarm.trajectory import Hover
    from rotorswarm.vehicle.airframe import load_airframe

    cfg = swarm_config(2, duration, firmware=True)
    case = replace(case_of(cfg), start=np.asarray(cfg.start, float)[:1])  # the rig's vehicle 0, alone

    class Loop(Simulation):
        def __init__(self, with_sitl: bool) -> None:
            plant, ctrl, alloc, est, dist = formation_parts(case)
            super().__init__(
                plant, ctrl, alloc, Hover(np.zeros(3)), est, dist, clock=SimulatedClock(), command_source=self._instant
            )
            af = load_airframe(cfg.airframe)
            self.order, self.scale = motor_to_rotor_order(af), ThrustScale.of(af)
            self.imu, self.gyro_zero = flight_controller_imu(est.imu, cfg.seed)
            plant.state[:, 2] = 0.0  # on the ground, rotors stopped (as the rig)
            plant.state[:, 18:] = 0.0
            weight = float(plant.params.mass[0] * plant.params.gravity)
            # Lift off at 1.1 g for the first second (after 0.5 s armed at zero throttle), then hover.
            self.motor = {g: float(self.scale.motor_command(g * weight)) for g in (1.0, 1.1)}
            self.throttle = {  # the SITL's throttle stick → motor map: m ≈ 0.005 + 0.992 stick (swarm/rig.py)
                g: round(1000 + 1000 * min(max((m - 0.005) / 0.992, 0.0), 1.0)) for g, m in self.motor.items()
            }
            self.rotor_cmd = np.zeros((1, 4))
            self.with_sitl = with_sitl
            self.instant_s: list[float] = []
            self._at: float | None = None
            self.k = 0
            self.rig = None
            if with_sitl:
                self.rig = LockstepRig(1, LockstepConfig())
                self.fast_loops.append(("firmware", LOOP_HZ, self._exchange))

        def boot(self) -> float:
            t0 = time.monotonic()
            self.rig.start()
            still = fdm_bytes(
                0.0, np.zeros(3), np.array([0.0, 0.0, 9.81]), np.eye(3), self.plant.position[0], np.zeros(3)
            )
            for _ in range(round(PRE_ROLL_S * LOOP_HZ)):  # the rig's pre-roll, arm switch low
                self.k += 1
                if self.k % 10 == 0:
                    self.rig.send_rc(self.k / LOOP_HZ, [sticks()])
                self.rig.step(self.k / LOOP_HZ, [still])
            return time.monotonic() - t0

        def _exchange(self, t: float) -> None:  # RigWorld._exchange for one vehicle, the radio flying it
            p = self.plant
            gyro, accel = self.imu.measure(p.angular_velocity, p.acceleration, p.attitude)
            gyro = gyro - self.gyro_zero
            self.k += 1
            st = self.k / LOOP_HZ
            if self.k % 10 == 0:
                self.rig.send_rc(st, [sticks(throttle=self._throttle(t), arm=True)])
            motors = self.rig.step(st, [fdm_bytes(st, gyro[0], accel[0], p.attitude[0], p.position[0], p.velocity[0])])
            rotor = np.empty((1, 4))
            rotor[:, self.order] = self.scale.rotor_speed(motors)
            self.rotor_cmd = rotor

        def _lift(self, t: float) -> float:
            return 1.1 if 0.5 <= t < 1.5 else 1.0

        def _throttle(self, t: float) -> int:
            return 1000 if t < 0.5 else self.throttle[self._lift(t)]

        def _instant(self, t, est, ref) -> np.ndarray:
            now = time.monotonic()
            if self._at is not None:
                self.instant_s.append(now - self._at)
            self._at = now
            if not self.with_sitl:  # the physics alone: the same lift-off and hover as equal rotor speeds
                m = 0.0 if t < 0.5 else self.motor[self._lift(t)]
                self.rotor_cmd = self.scale.rotor_speed(np.full((1, 4), m))
            return self.rotor_cmd

    out: dict = {"duration_s": duration}
    for name, with_sitl in (("physics_only", False), ("sitl_and_physics", True)):
        loop = Loop(with_sitl)
        try:
            boot = loop.boot() if with_sitl else None
            res = loop.run(duration)
        finally:
            if loop.rig is not None:
                loop.rig.stop()
        inst = np.array(loop.instant_s) * 1e3
        p = loop.plant
        out[name] = {
            "realtime_factor": float(res.info["realtime_factor"]),
            "boot_s": boot,
            "instant_wall_ms": {"p50": pct(inst, 50), "p99": pct(inst, 99), "max": float(inst.max())},
            "final_altitude_m": float(p.position[0, 2]),
            "max_altitude_m": float(np.max(res.log["position"][:, 0, 2])),
            "final_tilt_deg": float(np.degrees(np.arccos(np.clip(p.attitude[0, 2, 2], -1.0, 1.0)))),
            "hover_throttle_us": loop.throttle[1.0] if with_sitl else None,
        }
    return out


def one_vehicle(duration: float) -> dict:
    """:func:`one_vehicle_loop` in a fresh process (under ``unshare -rn`` when not root)."""
    cmd = [sys.executable, str(HERE), "--one-vehicle-loop", "--duration", str(duration)]
    if os.geteuid() != 0:
        cmd = ["unshare", "-rn", *cmd]
    r = subprocess.run(
        cmd, capture_output=True, text=True, timeout=600, env={**os.environ, **CHILD_ENV}, cwd=HERE.parent
    )
    if r.returncode != 0:
        return {"failed": f"exit {r.returncode}", "stderr_tail": r.stderr[-1500:]}
    return json.loads(r.stdout.strip().splitlines()[-1])


def raw_sitl(sitls: str = "1,2,4,8", steps: int = 5000) -> list[dict]:
    """``python -m rotorswarm.bridges.sitl_lockstep bench``: lock-step steps/s of N SITLs, still packets, no physics."""
    cmd = [sys.executable, "-m", "rotorswarm.bridges.sitl_lockstep", "bench", "--sitls", sitls, "--steps", str(steps)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env={**os.environ, **CHILD_ENV})
    rows = []
    pattern = r"(\d+) SITL\(s\): (\d+) lockstep steps/s \((\d+) SITL steps/s, ([\d.]+)x real time"
    for line in r.stdout.splitlines():
        if m := re.match(pattern, line):
            rows.append(
                {
                    "sitls": int(m[1]),
                    "steps_per_s": int(m[2]),
                    "sitl_steps_per_s": int(m[3]),
                    "realtime_factor": float(m[4]),
                    "line": line,
                }
            )
    if not rows:
        rows.append({"failed": f"exit {r.returncode}", "stderr_tail": r.stderr[-1500:]})
    return rows


# -- the whole benchmark -------------------------------------------------------------------------------------------------
def _med(values) -> float | None:
    v = [x for x in values if x is not None]
    return float(statistics.median(v)) if v else None


def _fmt(x, spec: str = ".2f", none: str = "—") -> str:
    return none if x is None else format(x, spec)


def summarise(runs: list[dict]) -> dict:
    ok = [r for r in runs if "failed" not in r]
    return {
        "runs": len(runs),
        "failed": [f"{r['failed']}: {' '.join(r.get('errors', {}).values())}" for r in runs if "failed" in r],
        "realtime_factor": _med(r["realtime_factor"] for r in ok),
        "realtime_factors": [r["realtime_factor"] for r in ok],
        "instant_ms_p50": _med((r.get("instant_wall_ms") or {}).get("p50") for r in ok),
        "instant_ms_p99": _med((r.get("instant_wall_ms") or {}).get("p99") for r in ok),
        "wait_ms_p50": _med((r.get("lockstep_wait_ms") or {}).get("p50") for r in ok),
        "boot_s": _med(r.get("boot_s") for r in ok),
        "sitls_up_s": _med(r.get("sitls_up_s") for r in ok),
        "converged": [r.get("converged") for r in ok],
        "converged_at_s": [r.get("converged_at_s") for r in ok],
        "shape_error_m": _med(r.get("shape_error_m") for r in ok),
        "balance_error": _med(r.get("balance_error") for r in ok),
        "cpu_cores_in_flight": {
            role: _med((r.get("cpu_cores_in_flight") or {}).get(role) for r in ok) for role in (*ROLES, "others")
        },
    }


def main(repeat: int = 2, duration: float = 10.0, sizes: tuple[int, ...] = (2, 4, 8)) -> dict | None:
    print("## firmware rig: Betaflight SITL in lock-step (bench_fleet.py)")
    why = rig_missing()
    if why is not None:
        print(f"- skipped: the rig cannot run here ({why}); build it with `make sitl`")
        return None
    load0 = os.getloadavg()
    t_start = time.time()
    one: list[dict] = []
    swarm: dict[str, list[dict]] = {f"{w}_{n}": [] for n in sizes for w in ("rig", "plain")}
    for k in range(repeat):
        one.append(one_vehicle(duration))
        o = one[-1]
        brief = (
            {part: o[part]["realtime_factor"] for part in ("sitl_and_physics", "physics_only")}
            if "failed" not in o
            else o
        )
        print(f"- repeat {k + 1}, 1 vehicle: real-time factor {brief}", flush=True)
        for n in sizes:
            for firmware in (True, False):
                r = fly(n, duration, firmware)
                swarm[f"{'rig' if firmware else 'plain'}_{n}"].append(r)
                brief = {key: r.get(key) for key in ("realtime_factor", "boot_s", "instant_wall_ms", "converged")}
                print(f"- repeat {k + 1}, {r['world']} {n}: {brief} {r.get('failed', '')}", flush=True)
    raw = raw_sitl()
    med = {key: summarise(runs) for key, runs in swarm.items()}
    one_ok = [o for o in one if "failed" not in o]
    one_med = {
        part: {
            "realtime_factor": _med(o[part]["realtime_factor"] for o in one_ok),
            "instant_ms_p50": _med(o[part]["instant_wall_ms"]["p50"] for o in one_ok),
            "instant_ms_p99": _med(o[part]["instant_wall_ms"]["p99"] for o in one_ok),
            "boot_s": _med(o[part]["boot_s"] for o in one_ok),
        }
        for part in ("sitl_and_physics", "physics_only")
    }
    print(
        f"load average before {load0[0]:.1f} / {load0[1]:.1f}, after {os.getloadavg()[0]:.1f}, {os.cpu_count()} cores; "
        f"{repeat} repeats of {duration:g} s flights; medians (wall {time.time() - t_start:.0f} s)"
    )
    print(
        "| vehicles | rig: real-time factor | instant p50 / p99 (ms) | of which waiting for mocap + agents, p50 (ms) "
        "| boot (s) | converged | plain world, lock-step attitude: real-time factor | plain / rig "
        "| CPU in flight, cores: world / SITLs / mocap / agents (rig; plain: world / agents); other processes |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    s, p = one_med["sitl_and_physics"], one_med["physics_only"]
    ratio = p["realtime_factor"] / s["realtime_factor"] if s["realtime_factor"] and p["realtime_factor"] else None
    print(
        f"| 1 (one SITL + one vehicle's physics, no swarm) | {_fmt(s['realtime_factor'])}× | "
        f"{_fmt(s['instant_ms_p50'])} / {_fmt(s['instant_ms_p99'])} | — | {_fmt(s['boot_s'], '.1f')} | — | "
        f"physics alone {_fmt(p['realtime_factor'], '.1f')}× | {_fmt(ratio, '.1f')} | — |"
    )
    for n in sizes:
        r, q = med[f"rig_{n}"], med[f"plain_{n}"]
        ratio = q["realtime_factor"] / r["realtime_factor"] if r["realtime_factor"] and q["realtime_factor"] else None
        rtfs = ", ".join(f"{x:.2f}" for x in r["realtime_factors"])
        qtfs = ", ".join(f"{x:.2f}" for x in q["realtime_factors"])
        conv = "/".join("yes" if c else "no" for c in r["converged"]) or "—"
        qconv = "/".join("yes" if c else "no" for c in q["converged"]) or "—"
        fail = f" **failed: {'; '.join(r['failed'])}**" if r["failed"] else ""
        print(
            f"| {n} (r = {RADIUS.get(n)} m) | {_fmt(r['realtime_factor'])}× ({rtfs}){fail} | "
            f"{_fmt(r['instant_ms_p50'])} / {_fmt(r['instant_ms_p99'])} | {_fmt(r['wait_ms_p50'])} | "
            f"{_fmt(r['boot_s'], '.1f')} (SITLs {_fmt(r['sitls_up_s'], '.1f')}) | {conv} | "
            f"{_fmt(q['realtime_factor'])}× ({qtfs}; converged {qconv}) | {_fmt(ratio, '.1f')} | "
            f"{' / '.join(_fmt(r['cpu_cores_in_flight'][role]) for role in ROLES)}; "
            f"{_fmt(q['cpu_cores_in_flight']['world'])} / {_fmt(q['cpu_cores_in_flight']['agents'])}; "
            f"others {_fmt(r['cpu_cores_in_flight']['others'])} (rig), {_fmt(q['cpu_cores_in_flight']['others'])} (plain) |"
        )
    for row in raw:
        print(f"- raw lock-step SITL, no physics: {row.get('line') or row}")
    out = {"one_vehicle": {"runs": one, "median": one_med}, "swarms": swarm, "median": med, "raw_sitl": raw}
    out["load_average"] = {"before": load0, "after": os.getloadavg()}
    save("bench_fleet", out)
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=2, help="runs of each flight (default 2)")
    ap.add_argument("--duration", type=float, default=10.0, help="simulated seconds of each flight (default 10)")
    ap.add_argument("--sizes", default="2,4,8", help="swarm sizes (default 2,4,8)")
    ap.add_argument("--one-vehicle-loop", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one_vehicle_loop:
        print(json.dumps(one_vehicle_loop(args.duration), default=float))
    else:
        main(args.repeat, args.duration, tuple(int(x) for x in args.sizes.split(",")))
