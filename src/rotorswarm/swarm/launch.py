"""``rotorswarm swarm up`` / ``swarm down``: start a world and N agents as separate processes, stop them all.

Each process gets its own log (``<run>/logs/<name>.log``, and ``<name>.out`` for anything it prints);
their pids are in ``<run>/pids.json`` so that ``swarm down --run <run>`` can stop them from another shell.
With the config's ``security`` on, every process's certificate and key (:mod:`.security`) are checked before
any process starts (``swarm up --security`` makes them in ``<run>/keys``).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.errors import ConfigError
from rotorswarm.formation.balancing import cycle_order
from rotorswarm.formation.metrics import uses_cycle
from rotorswarm.formation.specs import shape_from_spec
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.fleet import flies_real_vehicles
from rotorswarm.swarm.outcome import (
    EXIT_INTERRUPTED,
    EXIT_LANDED,
    EXIT_LOST,
    EXIT_NOT_REACHED,
    EXIT_OK,
    EXIT_PROCESS,
)


def ephemeral_ports() -> tuple[int, int]:
    """The kernel's range of ephemeral ports (those it gives outgoing connections), or Linux's default."""
    try:
        lo, hi = (int(x) for x in Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
        return lo, hi
    except (OSError, ValueError):
        return 32768, 60999


def free_base_port(n: int, host: str = "127.0.0.1", start: int = 17400) -> int:
    """A base port with ``n + 1`` free consecutive ports after it, below the ephemeral range: a port of that range,
    free when checked, can be taken by any outgoing connection before its process binds it (the firmware rig's
    MSP forwarders, bound a few seconds after the agents start dialling, lost one that way)."""
    rng = np.random.default_rng()
    top = ephemeral_ports()[0] - (n + 1)
    span = max(1, min(20000, top - start))
    for _ in range(200):
        base = int(start + rng.integers(0, span))
        ok = True
        for port in range(base, base + n + 1):
            with socket.socket() as s:
                try:
                    s.bind((host, port))
                except OSError:
                    ok = False
                    break
        if ok:
            return base
    raise ConfigError("base_port", "no free range of ports found")


def number_along_shape(spec: dict, start: np.ndarray) -> np.ndarray:
    """Start positions reordered so that agent ids follow the shape (the cycle graph is then the ring of ids)."""
    shape, _ = shape_from_spec(spec)
    if not uses_cycle(shape):
        return start
    return start[cycle_order(shape, start)]


class SwarmProcesses:
    """The world and agent processes of one run (used by ``swarm up`` and by the integration tests)."""

    def __init__(self, cfg: SwarmConfig, run_dir: str | Path, wrap: Callable[[str], list[str]] | None = None) -> None:
        """``wrap(name)``: a command prefix for process ``name`` ("world", "agent-3"), e.g. ``["ip", "netns",
        "exec", "ns3"]`` to start it in a network namespace of its own (the multi-host test)."""
        self.cfg = cfg
        self.wrap = wrap
        self.run = Path(run_dir)
        if cfg.security:  # every process's certificate and key must be there before anything starts
            from rotorswarm.swarm.security import roles, session_security

            for role in roles(cfg.n):
                session_security(cfg, role)
        (self.run / "logs").mkdir(parents=True, exist_ok=True)
        self.config_path = self.run / "config.json"
        cfg.save(self.config_path)
        self.procs: dict[str, subprocess.Popen] = {}

    def _spawn(self, name: str, args: list[str]) -> subprocess.Popen:
        out = open(self.run / "logs" / f"{name}.out", "ab")
        cmd = [sys.executable, "-m", "rotorswarm.cli", *args, "--config", str(self.config_path), "--run", str(self.run)]
        if self.wrap is not None:
            cmd = [*self.wrap(name), *cmd]
        # One thread of numerical library per process: with many processes on few cores, idle BLAS or
        # numba worker threads spinning for work cost more than the tiny matrices they would split.
        env = dict(os.environ, PYTHONUNBUFFERED="1", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
        env.update(MKL_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
        p = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        out.close()
        self.procs[name] = p
        self._write_pids()
        return p

    def _write_pids(self) -> None:
        pids = {k: p.pid for k, p in self.procs.items() if p.poll() is None}
        (self.run / "pids.json").write_text(json.dumps(pids, indent=2))

    @property
    def ground(self) -> str:
        """The process that senses for the vehicles and runs the clock: ``world`` (simulated vehicles) or
        ``mocap`` (real ones: the motion-capture ground, :mod:`.mocap`)."""
        return "mocap" if flies_real_vehicles(self.cfg.vehicles, self.cfg.n) else "world"

    def start(self, agents: list[int] | None = None) -> None:
        if self.cfg.firmware:  # the rig's world (physics, SITLs, NatNet) beside the mocap ground
            self._spawn("world", ["world"])
        self._spawn(self.ground, [self.ground])
        for i in range(self.cfg.n) if agents is None else agents:
            self.start_agent(i)

    def start_agent(self, i: int) -> subprocess.Popen:
        return self._spawn(f"agent-{i}", ["agent", "--id", str(i)])

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        p = self.procs.get(name)
        if p is not None and p.poll() is None:
            p.send_signal(sig)
            p.wait(10)
        self._write_pids()

    def wait_world(self, timeout: float | None = None, stall_s: float | None = None) -> int | None:
        """Wait for the ground process (:attr:`ground`) to end; its exit code, or None on ``timeout``.

        ``stall_s``: the budget follows the world's own pace instead. The wait ends with None only once the
        world's record (``world.json``'s ``logged_until_s``, written every second of wall time) has not
        advanced for ``stall_s`` seconds, or after ``10 × timeout`` in all. So a machine loaded to a third of
        real time still finishes a run whose budget was set for an idle one, and a stuck world is still
        caught (issue #32: a fixed wall budget failed the 16-agent test at ~8× load)."""
        proc = self.procs["world" if self.cfg.firmware else self.ground]  # the rig: its world ends last
        if stall_s is None:
            try:
                return proc.wait(timeout)
            except subprocess.TimeoutExpired:
                return None
        start = last_change = time.monotonic()
        seen: float | None = None
        record = self.run / "world.json"
        while True:
            try:
                return proc.wait(1.0)
            except subprocess.TimeoutExpired:
                pass
            now = time.monotonic()
            try:
                logged = json.loads(record.read_text()).get("logged_until_s")
            except (OSError, ValueError, AttributeError):
                logged = None
            if logged is not None and logged != seen:
                seen, last_change = logged, now
            if now - last_change > stall_s:
                return None
            if timeout is not None and now - start > 10.0 * timeout:
                return None

    def alive(self) -> list[str]:
        return [k for k, p in self.procs.items() if p.poll() is None]

    def wait_agents_landed(self, timeout: float | None = None) -> bool:
        """After the world has ended, give the agents time to end on their own, and say whether they did.

        A world that ended normally has sent them its stop, and they exit at once. A world that died
        (killed, crashed) leaves them without sensor data: each holds for ``sensor_timeout``, lands over
        ``hold_time``, stops its motors and exits (the agent's failsafe), which is what a vehicle without
        its link should do, rather than being stopped mid-air by a signal. ``timeout`` defaults to
        ``sensor_timeout + hold_time + rejoin_timeout + AGENT_LAND_GRACE_S`` (an agent waits ``rejoin_timeout``
        on the ground for its link to return before it ends).
        """
        if timeout is None:
            timeout = self.cfg.sensor_timeout + self.cfg.hold_time + self.cfg.rejoin_timeout + AGENT_LAND_GRACE_S
        end = time.monotonic() + timeout
        while any(k not in ("world", "mocap") for k in self.alive()):
            if time.monotonic() > end:
                return False
            time.sleep(0.1)
        return True

    def stop(self, grace: float = 5.0) -> dict[str, int | None]:
        """SIGTERM every process, wait ``grace`` seconds, SIGKILL whatever is left; returns exit codes."""
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        end = time.monotonic() + grace
        for p in self.procs.values():
            try:
                p.wait(max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        self._write_pids()
        return {k: p.returncode for k, p in self.procs.items()}

    def results(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in sorted(self.run.glob("*.json")):
            if f.name not in ("config.json", "pids.json"):
                try:
                    out[f.stem] = json.loads(f.read_text())
                except json.JSONDecodeError:
                    pass
        return out


def swarm_down(run_dir: str | Path, grace: float = 5.0) -> list[int]:
    """Stop the processes listed in ``<run>/pids.json`` (SIGTERM, then SIGKILL after ``grace``)."""
    path = Path(run_dir) / "pids.json"
    if not path.exists():
        raise ConfigError("run", f"no pids.json in {run_dir}: is a swarm running there?")
    pids = [int(p) for p in json.loads(path.read_text()).values()]
    for pid in pids:
        try:
            os.kill(pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
    end = time.monotonic() + grace
    left = list(pids)
    while left and time.monotonic() < end:
        left = [p for p in left if _alive(p)]
        time.sleep(0.05)
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    path.write_text("{}")
    return pids


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (our own child not yet reaped) counts as gone
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except OSError:
        return False


AGENT_LAND_GRACE_S = 5.0  # beyond sensor_timeout + hold_time: motors off 2 s after landing, then exit
SEPARATION_MARGIN_M = 0.05  # how far below min_separation two vehicles may come before a run fails


def run_problems(cfg: SwarmConfig, world: dict[str, Any]) -> list[str]:
    """What went wrong in a swarm run, one line each, from the world's summary (empty: nothing did)."""
    return [line for _, line in run_outcome(cfg, world)]


def run_outcome(
    cfg: SwarmConfig, world: dict[str, Any], codes: dict[str, int | None] | None = None
) -> list[tuple[int, str]]:
    """What went wrong in a swarm run, one ``(exit code, line)`` each (empty: nothing did), from the world's
    summary and the processes' exit codes ``codes`` (name → code; None or a signal's negative code for a process
    that ``swarm up`` stopped itself).

    A process that exited non-zero by itself, a world that wrote no summary or an unfinished one
    (:data:`EXIT_PROCESS`); a vehicle that flipped, crashed or left the flight area (:data:`EXIT_LOST`); a
    vehicle landed by the world's failsafe or two vehicles closer than ``min_separation`` − 5 cm
    (:data:`EXIT_LANDED`); agents missing at the start (:data:`EXIT_PROCESS`); and — unless the run was stopped
    before its end — a formation that was not reached (:data:`EXIT_NOT_REACHED`). ``swarm up`` exits with the
    smallest non-zero code of them (:func:`exit_code`)."""
    if not world:
        return [(EXIT_PROCESS, "the world wrote no summary (it was killed, or failed to start: see logs/world.out)")]
    out: list[tuple[int, str]] = []
    for name, code in sorted((codes or {}).items()):
        if code is not None and code > 0 and code != EXIT_INTERRUPTED:
            out.append((EXIT_PROCESS, f"{name} exited with code {code} (see logs/{name}.out)"))
    if world.get("complete") is False:  # only the partial summary of a world that was killed
        out.append(
            (
                EXIT_PROCESS,
                f"the world did not finish its record (killed after t = {world.get('logged_until_s', 0.0):.1f} s); "
                "the log up to then is in world.parts/ (rotorswarm.sim.chunks.read_log)",
            )
        )
    for e in world.get("events", []):
        if e.get("event") in ("flipped", "crashed", "left the flight area"):
            out.append(
                (
                    EXIT_LOST,
                    f"vehicle {e.get('vehicle')} {e.get('event')} at t = {e.get('t', float('nan')):.2f} s: "
                    f"{e.get('reason')}",
                )
            )
        if e.get("event") == "landed":
            out.append(
                (
                    EXIT_LANDED,
                    f"vehicle {e.get('vehicle')} was landed at t = {e.get('t', float('nan')):.2f} s: {e.get('reason')}",
                )
            )
    sep = world.get("min_separation_m")
    if isinstance(sep, (int, float)) and sep < cfg.min_separation - SEPARATION_MARGIN_M:
        out.append((EXIT_LANDED, f"two vehicles came {sep:.3f} m apart (min_separation {cfg.min_separation:g} m)"))
    if world.get("missing_at_start"):
        out.append((EXIT_PROCESS, f"agents {world['missing_at_start']} were missing at the start"))
    if not world.get("interrupted") and world.get("converged_at_s") is None:
        err, bal = world.get("shape_error_m"), world.get("balance_error")
        detail = (
            f" (shape error {err:.3f} m, balance {bal:.1%})"
            if isinstance(err, float) and isinstance(bal, float)
            else ""
        )
        out.append((EXIT_NOT_REACHED, f"the formation was not reached{detail}"))
    return out


def exit_code(outcome: list[tuple[int, str]], interrupted: bool = False) -> int:
    """``swarm up``'s exit status: the most serious of ``outcome`` (the smallest non-zero code), else
    :data:`EXIT_INTERRUPTED` for a run stopped before its end, else :data:`EXIT_OK`."""
    codes = [c for c, _ in outcome if c]
    if codes:
        return min(codes)
    return EXIT_INTERRUPTED if interrupted else EXIT_OK
