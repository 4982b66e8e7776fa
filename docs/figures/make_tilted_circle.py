"""Figure: six vehicles flying a circle tilted by 30° (a closed curve that is not horizontal), with the full
vehicle simulation (ideal sensing): the curve, each vehicle's path from a grid at 1.5 m, and where they end.

The case is that of ``tests/test_formation_beyond.py`` (radius 1.5 m about (0, 0, 1.8) m, 20 s). Writes
docs/figures/ch5_tilted_circle.png and prints the formation's metrics.
Run: .venv/bin/python docs/figures/make_tilted_circle.py
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from rotorswarm.formation.case import FormationCase, grid_start
from rotorswarm.formation.shapes import ClosedCurve
from rotorswarm.sim.formation import build_formation, formation_metrics
from rotorswarm.sim.plots import equal_axes_3d


def tilted_circle(radius: float = 1.5, tilt_deg: float = 30.0, center=(0.0, 0.0, 1.8), n: int = 120) -> ClosedCurve:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    t = np.deg2rad(tilt_deg)
    pts = np.column_stack([radius * np.cos(a), radius * np.sin(a) * np.cos(t), radius * np.sin(a) * np.sin(t)])
    return ClosedCurve(pts + np.asarray(center))


def main() -> None:
    curve = tilted_circle()
    case = FormationCase(
        "tilted-circle-6", curve, grid_start(6, 1.5, spacing=1.0, seed=1), duration=20.0, altitude=None, realistic=False
    )
    res = build_formation(case).run(case.duration)
    m = formation_metrics(case, res)
    print({k: m[k] for k in ("converged", "time_s", "shape_error_m", "balance_error", "min_separation_m")})
    P = res.log["position"]
    fig = plt.figure(figsize=(6.4, 5.2))
    ax = fig.add_subplot(projection="3d")
    c = np.vstack([curve.points, curve.points[:1]])
    ax.plot(c[:, 0], c[:, 1], c[:, 2], "k:", lw=1.2, label="the curve (tilted 30°)")
    for i in range(P.shape[1]):
        ax.plot(P[:, i, 0], P[:, i, 1], P[:, i, 2], lw=1, color=f"C{i}")
        ax.scatter(*P[-1, i], s=30, color=f"C{i}")
    ax.scatter(*P[0].T, s=20, facecolors="none", edgecolors="0.4", label="start")
    equal_axes_3d(ax, np.vstack([P.reshape(-1, 3), curve.points]))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(
        f"6 UAVs on a tilted circle: shape error {100 * m['shape_error_m']:.1f} cm, "
        f"balance {100 * m['balance_error']:.1f} %",
        fontsize=10,
    )
    ax.legend(fontsize=8, loc="upper left")
    out = Path(__file__).with_name("ch5_tilted_circle.png")
    fig.savefig(out, dpi=110, bbox_inches="tight")
    print(out)


if __name__ == "__main__":
    main()
