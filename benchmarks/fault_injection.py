"""Fault injection on the swarm runtime (issue #20, "Must show"): one real-time 6-agent swarm per fault.

Each fault is injected into a swarm of 6 agent processes and a world over Zenoh on loopback, in real
time at 50 Hz (the rate of the runtime's fault tests, ``tests/test_swarm_runtime.py``), once the circle
has formed (at world time ``--fault-at``, 10 s by default):

* ``agent-kill``: SIGKILL of agent 2, restarted ``--restart-after`` s later (5 s by default);
* ``agent-stop-0.3`` / ``agent-stop-1.0``: SIGSTOP of agent 2 for 0.3 s / 1.0 s, then SIGCONT;
* ``world-stop-0.6``: SIGSTOP of the world for 0.6 s, then SIGCONT;
* ``world-kill``: SIGKILL of the world (the agents then hold, land and exit by their own failsafe).

Everything is measured from the world's record — ``world.parquet``, or after a world kill the parts it
left in ``world.parts/`` (:func:`rotorswarm.sim.chunks.read_log`) — and from its events (``world.json``):

* every vehicle's largest tilt (the logged ``tilt_<i>``: the angle between body and world z axes), any
  flip (tilt > 90°) and any hard touchdown (downward speed above 0.5 m/s when it reached the ground);
* the stalled vehicle's behaviour and the world's autopilot events (``descending``, ``resumed``,
  ``landed`` with the touchdown speed, ``took off``): after a stop, its largest tilt and height lost while
  its agent was stopped (flown by the autopilot from 50 ms after its last command) and its largest tilt in
  the 2 s after (flown by its agent again); after a kill, its tilt and drift down to its touchdown and its
  tilt in the 3 s after it took off again;
* the other vehicles' shape error, at its worst from the fault to 3 s after its end and over the run's
  last 2 s (:func:`rotorswarm.formation.metrics.formation_metrics`), and the closest approach of any two
  vehicles after take-off (t > 1 s);
* the record kept: after a world kill, the last logged time against the world time of the kill (the
  newest sensor sample a listener on the swarm's network had from the world when the signal was sent);
  otherwise whether the record was completed (``COMPLETE``) and its last time.

Run: ``python benchmarks/fault_injection.py`` (all faults, 5-6 min), or e.g.
``python benchmarks/fault_injection.py --faults agent-stop-1.0 world-stop-0.6 --repeat 3``. Prints one
table and writes ``benchmarks/results/fault_injection.json``. ``--keep DIR`` keeps each run's folder
(logs, record, ``fault.json``); ``--reanalyse DIR`` measures such kept runs again without flying.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import signal
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common import RESULTS, machine
from rotorswarm.formation.case import grid_start
from rotorswarm.formation.metrics import formation_metrics, min_separation
from rotorswarm.formation.specs import shape_from_spec
from rotorswarm.sim.chunks import read_log
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.launch import SwarmProcesses, free_base_port, number_along_shape
from rotorswarm.swarm.messages import MAX_MESSAGE_BYTES, MessageError, decode
from rotorswarm.swarm.operator import Operator
from rotorswarm.swarm.transport import key, payload_bytes

N = 6
CONTROL_HZ = 50.0  # as the runtime's real-time fault tests
CIRCLE = {"type": "circle", "center": [0, 0], "radius": 1.2}
VICTIM = 2  # the agent that is stalled or killed (as in test_a_killed_agent_is_skipped_and_a_restarted_one_rejoins)
TILT_BOUND_DEG = 35.0
HARD_TOUCHDOWN_M_S = 0.5


@dataclass(frozen=True)
class Fault:
    target: str  # "agent" or "world"
    sig: str  # "kill" or "stop"
    stall_s: float = 0.0  # SIGSTOP: how long before SIGCONT
    duration: float = 30.0  # world time of the run (s)


FAULTS = {
    "agent-kill": Fault("agent", "kill", duration=40.0),
    "agent-stop-0.3": Fault("agent", "stop", 0.3),
    "agent-stop-1.0": Fault("agent", "stop", 1.0),
    "world-stop-0.6": Fault("world", "stop", 0.6),
    "world-kill": Fault("world", "kill", duration=60.0),
}


class WorldClockTap:
    """The world's time as seen on the swarm's network: the stamp of the newest sensor sample of vehicle 0
    (a listener on the operator's links; it puts nothing)."""

    def __init__(self, cfg: SwarmConfig) -> None:
        self.op = Operator(cfg)  # links to the world and every agent, as a ground station does
        self.t = -1.0
        self.wall = 0.0
        self._lock = threading.Lock()
        self.sub = self.op.session.declare_subscriber(key(cfg.name, "sensor", 0), self._on_sample)

    def _on_sample(self, sample) -> None:
        try:
            msg = decode(payload_bytes(sample, MAX_MESSAGE_BYTES))
        except MessageError:
            return
        with self._lock:
            if msg.stamp > self.t:
                self.t, self.wall = msg.stamp, time.monotonic()

    def now(self) -> float:
        with self._lock:
            return self.t

    def wait_until(self, t: float, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while self.now() < t:
            if time.monotonic() > end:
                return False
            time.sleep(0.01)
        return True

    def close(self) -> None:
        try:
            self.op.close()
        except Exception:
            pass


def _config(duration: float) -> SwarmConfig:
    start = number_along_shape(CIRCLE, grid_start(N, 1.0))
    return SwarmConfig(
        n=N,
        shape=CIRCLE,
        altitude=1.0,
        start=start.tolist(),
        base_port=free_base_port(N),
        duration=duration,
        control_hz=CONTROL_HZ,
    )


def _wait_started(sw: SwarmProcesses, timeout: float = 90.0) -> None:
    log = sw.run / "logs" / "world.log"
    end = time.monotonic() + timeout
    while not (log.exists() and "started:" in log.read_text()):
        if time.monotonic() > end or sw.procs["world"].poll() is not None:
            raise RuntimeError(f"the world did not start: {(sw.run / 'logs' / 'world.out').read_text()[-2000:]}")
        time.sleep(0.05)


def source_digest() -> str:
    """SHA-256 over the package's Python sources (path and contents), to tell which code a table measured."""
    root = Path(__file__).resolve().parents[1] / "src" / "rotorswarm"
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def inject(name: str, fault: Fault, run: Path, fault_at: float, restart_after: float) -> dict[str, Any]:
    """Fly one swarm, inject ``fault`` at world time ``fault_at``, and return what happened (raw)."""
    cfg = _config(fault.duration)
    sw = SwarmProcesses(cfg, run)
    tap = None
    out: dict[str, Any] = {"fault": name, "run": str(run), "duration_s": cfg.duration, "load_before": _load()}
    try:
        sw.start()
        _wait_started(sw)
        tap = WorldClockTap(cfg)
        if not tap.wait_until(fault_at, fault_at + 60.0):
            raise RuntimeError(f"the world's clock did not reach {fault_at} s (at {tap.now():.2f} s)")
        proc = sw.procs["world" if fault.target == "world" else f"agent-{VICTIM}"]
        t_fault = tap.now()
        out["t_fault"] = t_fault
        if fault.sig == "stop":
            os.kill(proc.pid, signal.SIGSTOP)
            time.sleep(fault.stall_s)
            os.kill(proc.pid, signal.SIGCONT)
            time.sleep(0.3)  # the world's clock moves on after its resumption
            out["t_after"] = tap.now()
        else:
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            out["t_after"] = tap.now()  # sensor samples seen by the kill (the world's last)
        if fault.target == "world" and fault.sig == "kill":
            out["t_kill"] = tap.now()
            out["agents_landed_by_themselves"] = sw.wait_agents_landed()
        else:
            if fault.sig == "kill":
                time.sleep(restart_after)
                out["t_restart_sent"] = tap.now()
                sw.start_agent(VICTIM)
            out["world_exit"] = sw.wait_world(cfg.duration + 120.0)
        out["load_after"] = _load()
    finally:
        if tap is not None:
            tap.close()
        out["exit_codes"] = sw.stop(grace=3.0)
        out["left_running"] = sw.alive()
    (run / "fault.json").write_text(json.dumps(out, indent=2, default=float))  # for --reanalyse
    return _with_results(out)


def _with_results(raw: dict[str, Any]) -> dict[str, Any]:
    """``raw`` with what the processes of its run wrote (their summaries, the completion marker)."""
    run = Path(raw["run"])
    raw["results"] = SwarmProcesses(SwarmConfig.load(run / "config.json"), run).results()
    raw["complete_marker"] = (run / "COMPLETE").exists()
    return raw


def _series(table, n: int) -> dict[str, np.ndarray]:
    col = lambda name: table[name].to_numpy()  # noqa: E731
    pos = np.stack([np.column_stack([col(f"position_{a}_{i}") for a in "xyz"]) for i in range(n)], axis=1)
    vel = np.stack([np.column_stack([col(f"velocity_{a}_{i}") for a in "xyz"]) for i in range(n)], axis=1)
    tilt = np.degrees(np.column_stack([col(f"tilt_{i}") for i in range(n)]))
    return {"t": col("t"), "position": pos, "velocity": vel, "tilt_deg": tilt}


def _touchdowns(log: dict[str, np.ndarray]) -> list[dict[str, float]]:
    """Every arrival on the ground (z = 0, the plant's ground) of a vehicle that was in the air, with its
    downward speed at the last logged sample before contact."""
    z, vz, t = log["position"][:, :, 2], log["velocity"][:, :, 2], log["t"]
    out = []
    for i in range(z.shape[1]):
        down = z[:, i] <= 1e-6
        for k in np.flatnonzero(down[1:] & ~down[:-1]) + 1:
            out.append({"vehicle": i, "t": float(t[k]), "speed_m_s": float(-vz[k - 1, i])})
    return out


def _shape_error(cfg: SwarmConfig, log, ids: list[int], since: float, until: float, final_s: float) -> float | None:
    shape = shape_from_spec(cfg.shape, altitude=cfg.altitude)[0]
    keep = (log["t"] >= since - 1e-9) & (log["t"] <= until + 1e-9)
    if keep.sum() < 2:
        return None
    m = formation_metrics(log["t"][keep], log["position"][keep][:, ids], shape, cfg.altitude, final_s=final_s)
    return m["shape_error_m"]


def analyse(raw: dict[str, Any], fault: Fault) -> dict[str, Any]:
    """The measures of one fault run from the world's record and events."""
    run = Path(raw["run"])
    cfg = SwarmConfig.load(run / "config.json")
    log = _series(read_log(run, "world"), N)
    world = raw["results"].get("world", {})
    events = world.get("events", [])
    t, P, tilt = log["t"], log["position"], log["tilt_deg"]
    t_f = raw["t_fault"]
    stall_end = t_f + fault.stall_s if fault.sig == "stop" else None
    out: dict[str, Any] = {"fault": raw["fault"], "t_fault_s": round(t_f, 3)}
    out["max_tilt_deg"] = float(tilt.max())
    k_max, v_max = np.unravel_index(tilt.argmax(), tilt.shape)
    out["max_tilt_vehicle"], out["max_tilt_at_s"] = int(v_max), float(t[k_max])
    out["max_tilt_per_vehicle_deg"] = tilt.max(axis=0).round(2).tolist()
    out["max_tilt_after_fault_deg"] = float(tilt[t >= t_f].max()) if (t >= t_f).any() else None
    out["flipped"] = [int(i) for i in np.flatnonzero((tilt > 90.0).any(axis=0))]
    downs = _touchdowns(log)
    out["touchdowns"] = downs
    out["hard_touchdowns"] = [d for d in downs if d["speed_m_s"] > HARD_TOUCHDOWN_M_S]
    out["tilt_bound_broken"] = out["max_tilt_deg"] > TILT_BOUND_DEG
    out["events"] = [e for e in events if e.get("t", 0) >= t_f - 0.05]
    out["all_events"] = events
    sep_keep = t > 1.0
    out["min_separation_m"] = min_separation(P[sep_keep]) if sep_keep.any() else None
    t_end = float(t[-1])
    if fault.target == "agent":
        others = [i for i in range(N) if i != VICTIM]
        # The victim from the fault to 0.5 s after its end (a stop) or to 4.5 s after (a kill: hold + descent).
        w_end = stall_end + 0.5 if stall_end is not None else t_f + 4.5 + 0.5
        w = (t >= t_f) & (t <= w_end)
        k0 = int(np.searchsorted(t, t_f))
        v = VICTIM
        out["victim"] = {
            "vehicle": v,
            "window_s": [round(t_f, 2), round(w_end, 2)],
            "max_tilt_deg": float(tilt[w, v].max()),
            "height_lost_m": float(P[k0, v, 2] - P[w, v, 2].min()),
            "max_drift_xy_m": float(np.linalg.norm(P[w, v, :2] - P[k0, v, :2], axis=1).max()),
            "events": [e for e in out["events"] if e["vehicle"] == v],
        }
        if stall_end is not None:  # a stop: while the agent was stopped (its autopilot's), and after
            # The agent is back at its first fresh command ("resumed", after a descent began), else at the
            # nominal end of the stop (the listener's clock can lag the world's on a loaded machine).
            back = [
                e["t"]
                for e in out["events"]
                if e["vehicle"] == v and e["event"] == "resumed" and e["t"] <= stall_end + 1.0
            ]
            resume = back[0] if back else stall_end + 0.05
            held = (t >= t_f) & (t <= resume)
            after = (t > resume) & (t <= resume + 2.0)
            out["victim"]["held_tilt_deg"] = float(tilt[held, v].max())
            out["victim"]["held_height_lost_m"] = float(P[k0, v, 2] - P[held, v, 2].min())
            out["victim"]["after_resume_tilt_deg"] = float(tilt[after, v].max()) if after.any() else None
        if stall_end is None:  # a kill: the whole descent
            landed = [e for e in out["events"] if e["vehicle"] == v and e["event"] == "landed"]
            if landed:
                m = re.search(r"touched down at ([0-9.]+) m/s", landed[0]["reason"])
                out["victim"]["touchdown_m_s"] = float(m.group(1)) if m else None
                out["victim"]["landed_at_s"] = landed[0]["t"]
                back = [e for e in out["events"] if e["vehicle"] == v and e["event"] == "took off"]
                out["victim"]["took_off_at_s"] = back[0]["t"] if back else None
                if back:
                    again = (t >= back[0]["t"]) & (t <= back[0]["t"] + 3.0)
                    out["victim"]["after_resume_tilt_deg"] = float(tilt[again, v].max())
                kk = (t >= t_f) & (t <= landed[0]["t"])
                out["victim"]["max_tilt_deg"] = float(tilt[kk, v].max())
        fault_end = stall_end if stall_end is not None else t_f
    else:
        others = list(range(N))
        fault_end = t_f
        out["victim"] = {"vehicle": "all", "events": out["events"]}
    out["others"] = others
    win_end = min(fault_end + 3.0, t_end)
    out["others_shape_error_during_m"] = _shape_error(cfg, log, others, t_f, win_end, final_s=win_end - t_f + 1.0)
    out["others_shape_error_last2s_m"] = _shape_error(cfg, log, others, 0.0, t_end, final_s=2.0)
    out["all_shape_error_last2s_m"] = _shape_error(cfg, log, list(range(N)), 0.0, t_end, final_s=2.0)
    out["world_summary"] = {
        k: world.get(k)
        for k in (
            "complete",
            "logged_until_s",
            "flying",
            "shape_error_m",
            "balance_error",
            "min_separation_m",
            "late_ticks",
            "late_commands",
            "autopilot_instants",
        )
    }
    # The record.
    out["logged_until_s"] = t_end
    if fault.target == "world" and fault.sig == "kill":
        out["t_kill_s"] = raw["t_kill"]
        out["record_lost_s"] = raw["t_kill"] - t_end
        out["record"] = f"kept to t = {t_end:.2f} s of {raw['t_kill']:.2f} s ({raw['t_kill'] - t_end:.2f} s lost)"
        agents = {k: v for k, v in raw["results"].items() if k.startswith("agent-")}
        out["agents_after_world_kill"] = {k: [v.get("mode"), v.get("reason")] for k, v in agents.items()}
        out["agents_landed_by_themselves"] = raw.get("agents_landed_by_themselves")
    else:
        out["record_lost_s"] = cfg.duration - t_end if raw["complete_marker"] else None
        out["record"] = (
            f"complete (t to {t_end:.2f} s of {cfg.duration:g})"
            if raw["complete_marker"]
            else f"INCOMPLETE (t to {t_end:.2f} s)"
        )
    out["victim_outcome"] = _outcome(out, fault)
    out["load_before"], out["load_after"] = raw["load_before"], raw.get("load_after")
    out["world_exit"], out["left_running"] = raw.get("world_exit"), raw["left_running"]
    return out


def _outcome(m: dict[str, Any], fault: Fault) -> str:
    v = m["victim"]
    # A stop's events up to 3 s after it (later ones, of a later stall, are in the JSON's "events").
    until = m["t_fault_s"] + fault.stall_s + 3.0 if fault.sig == "stop" else np.inf
    ev = " → ".join(
        f"{e['event']} {e['t']:.2f}" + (f" (v{e['vehicle']})" if fault.target == "world" else "")
        for e in v["events"]
        if e["t"] <= until
    )
    if fault.target == "world":
        if fault.sig == "kill":
            modes = {mode for mode, _ in m["agents_after_world_kill"].values()}
            return f"agents: {'/'.join(sorted(str(x) for x in modes))} by own failsafe" + (
                f"; world events: {ev}" if ev else ""
            )
        return "no autopilot event; all resumed" if not ev else ev
    if fault.sig == "kill":
        base = f"descent: tilt ≤ {v['max_tilt_deg']:.1f}°, drift {v['max_drift_xy_m']:.2f} m"
        td, back = v.get("touchdown_m_s"), v.get("took_off_at_s")
        if td is None:
            return f"{base}; {ev or 'no autopilot event'}"
        again = (
            f"took off at {back:.2f} s, then tilt ≤ {v['after_resume_tilt_deg']:.1f}° (3 s)"
            if back
            else "not back by the end"
        )
        return f"landed at {td:.2f} m/s ({base}); {again}"
    held = f"held: tilt ≤ {v['held_tilt_deg']:.1f}°, dz {-v['held_height_lost_m']:+.2f} m"
    after = v.get("after_resume_tilt_deg")
    return f"{held}; {ev or 'no autopilot event'}; after: tilt ≤ {_fmt(after, '.1f')}° (2 s)"


def _fmt(x, spec: str, none: str = "—") -> str:
    return none if x is None else format(x, spec)


def table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| fault | max tilt, all vehicles | flips / hard touchdowns | stalled vehicle | others' shape error "
        "(worst in fault + 3 s / last 2 s) | min separation | record kept |"
    )
    lines = [head, "|" + "---|" * 7]
    for m in rows:
        if "error" in m:
            lines.append(f"| {m['fault']} | run failed: {m['error']} | | | | | |")
            continue
        flips = f"{len(m['flipped'])} / {len(m['hard_touchdowns'])}"
        lines.append(
            f"| {m['fault']} | {m['max_tilt_deg']:.1f}° (vehicle {m['max_tilt_vehicle']}, t {m['max_tilt_at_s']:.1f} s) | {flips} | "
            f"{m['victim_outcome']} | {_fmt(m['others_shape_error_during_m'] and 100 * m['others_shape_error_during_m'], '.1f')} cm / "
            f"{_fmt(m['others_shape_error_last2s_m'] and 100 * m['others_shape_error_last2s_m'], '.1f')} cm | "
            f"{_fmt(m['min_separation_m'], '.2f')} m | {m['record']} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog="faults: " + ", ".join(FAULTS))
    ap.add_argument(
        "--faults", nargs="+", choices=list(FAULTS), default=list(FAULTS), help="which faults (default all)"
    )
    ap.add_argument("--fault-at", type=float, default=10.0, help="world time of the fault, s (default 10)")
    ap.add_argument("--restart-after", type=float, default=5.0, help="agent-kill: restart after, s (default 5)")
    ap.add_argument("--repeat", type=int, default=1, help="fly each fault this many times (default 1)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the run folders here (default: a temporary folder)")
    ap.add_argument("--output", type=Path, default=RESULTS / "fault_injection.json", help="the JSON written")
    ap.add_argument(
        "--reanalyse",
        type=Path,
        default=None,
        help="measure again the runs kept in this folder by --keep (their fault.json), flying nothing",
    )
    args = ap.parse_args(argv)
    rows: list[dict[str, Any]] = []
    digest = source_digest()
    if args.reanalyse is not None:
        for f in sorted(args.reanalyse.glob("*/fault.json")):
            raw = _with_results(json.loads(f.read_text()))
            m = analyse(raw, FAULTS[raw["fault"]])
            m["wall_s"] = raw.get("wall_s")
            rows.append(m)
        print(table(rows))
        result = {"machine": machine(), "reanalysed": str(args.reanalyse), "control_hz": CONTROL_HZ, "agents": N}
        result["uptime_now"] = os.popen("uptime").read().strip()  # not the runs' (see their load_before/after)
        result["faults"] = rows
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(result, indent=2, default=float) + "\n")
        print(f"\nwritten: {args.output}")
        return result
    with tempfile.TemporaryDirectory() as tmp:
        base = args.keep or Path(tmp)
        plan = [name for name in args.faults for _ in range(max(1, args.repeat))]
        for k, name in enumerate(plan):
            fault = FAULTS[name]
            t0 = time.monotonic()
            print(
                f"[{k + 1}/{len(plan)}] {name}: 6 agents at {CONTROL_HZ:g} Hz, {fault.duration:g} s ...",
                flush=True,
            )
            try:
                raw = inject(name, fault, base / f"{k + 1:02d}-{name}", args.fault_at, args.restart_after)
                m = analyse(raw, fault)
            except Exception as e:  # a failed run is reported, never hidden
                m = {"fault": name, "error": f"{type(e).__name__}: {e}"}
            m["wall_s"] = round(time.monotonic() - t0, 1)
            rows.append(m)
            if "error" in m:
                print(f"    failed: {m['error']}", flush=True)
            else:
                print(
                    f"    done in {m['wall_s']:.0f} s: max tilt {m['max_tilt_deg']:.1f}°, {m['victim_outcome']}; "
                    f"load {m['load_before']} → {m['load_after']}",
                    flush=True,
                )
    print()
    print(table(rows))
    result = {"machine": machine(), "uptime": os.popen("uptime").read().strip(), "control_hz": CONTROL_HZ, "agents": N}
    result["source_sha256"] = digest  # which code was measured (the tree may change between runs)
    if source_digest() != digest:
        result["source_changed_during_run"] = True
        print("WARNING: src/rotorswarm changed while the faults were measured; the table mixes two versions")
    result["faults"] = rows
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(result, indent=2, default=float) + "\n")
    print(f"\nwritten: {args.output}")
    return result


if __name__ == "__main__":
    main()
