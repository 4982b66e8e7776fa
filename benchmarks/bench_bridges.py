"""The bridges (issue [fc-bridge]): Betaflight SITL in the loop, and the MAVLink offboard link.

1. Betaflight 4.6 SITL in the loop on the built-in ``hover``, ``circle`` (1 m at 1 m/s) and ``waypoints``
   (the chapter 3 waypoint task) scenarios, flown to completion in real time; beside each, the same
   flight with rotorswarm's own attitude loop (GeoTrack, simulated time): RMSE, the exchange's round trip
   fdm → servo (p50/p99/max), missed exchanges. Writes ``docs/figures/bridges_betaflight.png``.
2. MAVLink offboard: a vehicle flown by :class:`~rotorswarm.bridges.mavlink.OffboardLink` at 60 Hz to a
   hover point; the interval between setpoints as sent (p50/p99) and as counted late by the vehicle, and
   the hover error; then the link is cut and the failsafe's hold → land timing is read from its events.

Run: ``python benchmarks/bench_bridges.py`` (needs ``make sitl``; about 3 minutes, mostly real-time flight).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common import pct, save
from rotorswarm.bridges.mavlink import MavlinkConfig, MavlinkVehicles, OffboardLink
from rotorswarm.trajectory import Hover
from rotorswarm.vehicle.airframe import load_airframe

FIGURE = Path(__file__).resolve().parents[1] / "docs" / "figures" / "bridges_betaflight.png"
SCENARIOS = ("hover", "circle", "waypoints")


def betaflight(out: Path) -> dict:
    r = subprocess.run(
        [sys.executable, "-m", "rotorswarm.bridges.sitl_flight", *SCENARIOS, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    if r.returncode != 0:
        raise SystemExit(r.stderr.strip().splitlines()[-1] if r.stderr.strip() else "sitl_flight failed")
    rows = {}
    for line in r.stdout.strip().splitlines():
        row = json.loads(line)
        rows[row["scenario"]] = {
            "betaflight_rmse_m": row["betaflight"]["rmse_m"],
            "own_rmse_m": row["own"]["rmse_m"],
            "betaflight_waypoint_rmse_m": row["betaflight"]["waypoint_rmse_m"],
            "own_waypoint_rmse_m": row["own"]["waypoint_rmse_m"],
            "betaflight_max_tilt_deg": row["betaflight"]["max_tilt_deg"],
            "own_max_tilt_deg": row["own"]["max_tilt_deg"],
            "betaflight_lost": row["betaflight"]["lost"],
            "latency_ms_p50": row["latency_ms_p50"],
            "latency_ms_p99": row["latency_ms_p99"],
            "latency_ms_max": row["latency_ms_max"],
            "missed": row["missed"],
            "exchanges": row["exchanges"],
            "armed_at_end": row["armed_at_end"],
            "clock_slips": row["clock_slips"],
            "start_attempts": row["start_attempts"],
        }
    return rows


def figure(out: Path, rows: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = {s: np.load(out / f"{s}.npz") for s in SCENARIOS}
    fig, ax = plt.subplots(2, 2, figsize=(11, 8))
    c = d["circle"]
    a = ax[0, 0]
    a.plot(c["own_ref_position"][:, 0, 0], c["own_ref_position"][:, 0, 1], "k:", lw=1, label="reference")
    a.plot(c["own_position"][:, 0, 0], c["own_position"][:, 0, 1], lw=1, label="rotorswarm attitude loop")
    a.plot(c["bf_position"][:, 0, 0], c["bf_position"][:, 0, 1], lw=1, label="Betaflight 4.6 SITL rate loop")
    a.set(title="1 m circle at 1 m/s (top view)", xlabel="x (m)", ylabel="y (m)", aspect="equal")
    a.legend(fontsize=8)
    w = d["waypoints"]
    a = ax[0, 1]
    a.plot(w["own_t"], w["own_target_position"][:, 0, 1], "k:", lw=1, label="waypoints")
    a.plot(w["own_t"], w["own_position"][:, 0, 1], lw=1, label="rotorswarm")
    a.plot(w["bf_t"], w["bf_position"][:, 0, 1], lw=1, label="Betaflight")
    a.set(title="chapter 3 waypoint task", xlabel="t (s)", ylabel="y (m)")
    a.legend(fontsize=8)
    a = ax[1, 0]
    for s in SCENARIOS:
        e = np.linalg.norm(d[s]["bf_position"][:, 0] - d[s]["bf_target_position"][:, 0], axis=1)
        eo = np.linalg.norm(d[s]["own_position"][:, 0] - d[s]["own_target_position"][:, 0], axis=1)
        (ln,) = a.semilogy(d[s]["bf_t"], np.maximum(e, 1e-4), lw=1, label=f"{s}, Betaflight")
        a.semilogy(d[s]["own_t"], np.maximum(eo, 1e-4), lw=1, ls="--", color=ln.get_color(), label=f"{s}, rotorswarm")
    a.set(title="position error (floored at 0.1 mm)", xlabel="t (s)", ylabel="|error| (m)")
    a.legend(fontsize=7, ncol=2)
    a = ax[1, 1]
    names = list(SCENARIOS)
    x = np.arange(len(names))
    a.bar(x - 0.2, [rows[s]["own_rmse_m"] * 100 for s in names], 0.4, label="rotorswarm attitude loop")
    a.bar(x + 0.2, [rows[s]["betaflight_rmse_m"] * 100 for s in names], 0.4, label="Betaflight SITL")
    a.set_xticks(x, names)
    a.set(title="RMSE (after each scenario's settle time)", ylabel="cm")
    lat = ", ".join(f"{s} {rows[s]['latency_ms_p50']:.2f}/{rows[s]['latency_ms_p99']:.1f}" for s in names)
    a.text(0.02, 0.95, f"fdm→servo round trip p50/p99 (ms):\n{lat}", transform=a.transAxes, fontsize=7, va="top")
    a.legend(fontsize=8, loc="center left")
    fig.tight_layout()
    FIGURE.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIGURE, dpi=110)


def offboard(seconds: float = 6.0) -> dict:
    af = load_airframe("quadroxl")
    cfg = MavlinkConfig(gcs=("127.0.0.1:14751",))
    with MavlinkVehicles(af, [[0.0, 0.0, 0.0]], cfg) as veh:
        link = OffboardLink("127.0.0.1:14751", 1, af, Hover(np.array([0.0, 0.0, 1.0])), rate_hz=60.0)
        link.engage()
        time.sleep(seconds)
        err = float(np.linalg.norm(veh.state_of(0)["position"] - [0.0, 0.0, 1.0]))
        gaps = np.diff(link.send_times) * 1e3
        link.close()
        t_cut = veh.t
        end = time.monotonic() + 15
        while veh.state_of(0)["armed"] and time.monotonic() < end:
            time.sleep(0.05)
        ev = {text: t for t, sysid, text in veh.events if sysid == 1}
    hold = next((t for k, t in ev.items() if k.startswith("offboard lost")), float("nan"))
    land = next((t for k, t in ev.items() if "LAND" in k and "still lost" in k), float("nan"))
    return {
        "setpoint_interval_ms_p50": pct(gaps, 50),
        "setpoint_interval_ms_p99": pct(gaps, 99),
        "setpoint_rate_hz": 1e3 / pct(gaps, 50),
        "late_setpoints": veh.counters["late_setpoints"],
        "setpoints": veh.counters["setpoints"],
        "hover_error_m": err,
        "hold_after_cut_s": hold - t_cut,
        "land_after_hold_s": land - hold,
        "disarmed": "disarmed" in ev,
    }


def main() -> None:
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        rows = betaflight(Path(tmp))
        figure(Path(tmp), rows)
    load_after = os.getloadavg()[0]
    off = offboard()
    print(
        f"load average (1 min) before {load_before:.1f}, after the SITL flights {load_after:.1f} on {os.cpu_count()} cores"
    )
    for s, r in rows.items():
        print(
            f"betaflight {s:9s} RMSE {r['betaflight_rmse_m'] * 100:6.2f} cm (own loop {r['own_rmse_m'] * 100:6.2f} cm)  "
            f"round trip p50 {r['latency_ms_p50']:.2f} ms p99 {r['latency_ms_p99']:.2f} ms  "
            f"missed {r['missed']}/{r['exchanges']}  lost {r['betaflight_lost']}"
        )
    print(
        f"offboard  setpoints p50 {off['setpoint_interval_ms_p50']:.1f} ms p99 {off['setpoint_interval_ms_p99']:.1f} ms "
        f"({off['setpoint_rate_hz']:.0f} Hz), late {off['late_setpoints']}/{off['setpoints']}, hover error "
        f"{off['hover_error_m'] * 100:.2f} cm; cut -> hold {off['hold_after_cut_s']:.2f} s -> land "
        f"{off['land_after_hold_s']:.2f} s, disarmed {off['disarmed']}"
    )
    load = {"before": load_before, "after_sitl_flights": load_after, "cpus": os.cpu_count()}
    save("bridges", {"betaflight": rows, "offboard": off, "load_average_1min": load, "figure": str(FIGURE)})


if __name__ == "__main__":
    main()
