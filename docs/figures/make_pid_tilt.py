"""Figure: PID (small-angle, 2.2.2) against GeoTrack (2.2.3) as the tilt grows.

Circles of radius 1 m flown faster and faster (the tilt needed is atan(v²/(r g))), perfect model,
no drag, perfect state. Writes docs/figures/pid_vs_geotrack_tilt.png and prints the table.
Run: .venv/bin/python docs/figures/make_pid_tilt.py
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from rotorswarm.control.base import VehicleModel
from rotorswarm.control.geotrack import GeoTrack
from rotorswarm.control.pid import CascadedPID
from rotorswarm.sim.metrics import rmse
from rotorswarm.sim.runner import Simulation
from rotorswarm.trajectory import Circle
from rotorswarm.vehicle.airframe import load_airframe
from rotorswarm.vehicle.allocation import Allocator
from rotorswarm.vehicle.dynamics import Multirotors, PlantParameters, make_state


def fly(controller_cls, speed: float) -> tuple[float, float, bool]:
    af = replace(load_airframe("quadroxl"), drag_linear=np.zeros(3), drag_quadratic=0.0)
    plant = Multirotors(
        PlantParameters.from_airframes(af),
        make_state(1, 4, position=(1.0, 0.0, 5.0), rotor_speed=af.hover_speed()),
    )
    traj = Circle(np.array([0.0, 0.0, 5.0]), 1.0, speed, ramp_s=3.0)
    res = Simulation(plant, controller_cls(VehicleModel.of(af)), Allocator(af), traj).run(12.0)
    after = res.t >= 6.0
    err = res.log["position"][after, 0] - res.log["ref_position"][after, 0]
    ok = bool(np.isfinite(err).all() and np.abs(err).max() < 5.0)
    return rmse(err) if ok else float("nan"), float(np.rad2deg(np.max(res.log["tilt"][after, 0]))), ok


def main() -> None:
    speeds = np.arange(0.5, 4.51, 0.25)
    rows = []
    for v in speeds:
        g = fly(GeoTrack, v)
        p = fly(CascadedPID, v)
        tilt_needed = np.rad2deg(np.arctan(v**2 / 9.81))
        rows.append((v, tilt_needed, g[0], p[0], p[1]))
        print(
            f"v = {v:4.2f} m/s  tilt needed {tilt_needed:5.1f}°  GeoTrack RMSE {100 * g[0]:6.2f} cm  "
            f"PID RMSE {100 * p[0]:7.2f} cm (max tilt {p[1]:5.1f}°)"
        )
    r = np.array(rows)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    ax.semilogy(r[:, 1], 100 * r[:, 2], "o-", color="C3", label="GeoTrack (2.2.3)")
    ax.semilogy(r[:, 1], 100 * r[:, 3], "s-", color="C0", label="cascaded PID (2.2.2)")
    lost = ~np.isfinite(r[:, 3])
    top = 100 * np.nanmax(r[:, 3]) * 2
    ax.semilogy(r[lost, 1], np.full(lost.sum(), top), "x", color="C0", ms=9, label="PID lost the vehicle")
    ax.axvline(30, color="0.6", ls="--", lw=1)
    ax.text(30.5, ax.get_ylim()[0] * 1.5, "30°", color="0.4")
    ax.set_xlabel("tilt the circle needs, atan(v²/(r g)) [deg]")
    ax.set_ylabel("tracking RMSE [cm]")
    ax.set_title("1 m circle at increasing speed, perfect model")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    out = Path(__file__).with_name("pid_vs_geotrack_tilt.png")
    fig.savefig(out, dpi=120)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
