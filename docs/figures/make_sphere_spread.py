"""Figure: final spreads of the thesis's law (5.4) and the Riesz spacing potential on a sphere, N = 4 … 12.

Single integrators at the law's 50 Hz from random starts near the unit sphere (3000 ticks, the start of
``tests/test_spread.py``); each panel is seed 3, titled with its smallest angle over the best known
(``formation/spread.py``). Writes docs/figures/ch5_sphere_spread.png and prints the ratios of seeds 0–4.
Run: .venv/bin/python docs/figures/make_sphere_spread.py
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from scipy.spatial import ConvexHull

from rotorswarm.formation.balancing import swarm_velocity
from rotorswarm.formation.shapes import Sphere
from rotorswarm.formation.spread import TAMMES_DEG, TAMMES_SPACING_S, spread_ratio

SPHERE = Sphere(np.zeros(3), 1.0)
SHOWN = 3


def flow(n: int, seed: int, spacing: str, steps: int = 3000, dt: float = 0.02) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 3))
    x *= rng.uniform(0.7, 1.3, (n, 1)) / np.linalg.norm(x, axis=1, keepdims=True)
    for _ in range(steps):
        x = x + dt * swarm_velocity(SPHERE, x, None, spacing=spacing, spacing_s=TAMMES_SPACING_S, spread_rate=None)
    return x


def main() -> None:
    ns = range(4, 13)
    fig = plt.figure(figsize=(13.5, 3.4))
    u, v = np.mgrid[0 : 2 * np.pi : 20j, 0 : np.pi : 10j]
    for row, (law, colour) in enumerate([("thesis", "C3"), ("riesz", "C0")]):
        for k, n in enumerate(ns):
            runs = [flow(n, seed, law) for seed in range(5)]
            ratios = [spread_ratio(SPHERE, x) for x in runs]
            print(f"{law:6s} N={n:2d} best {TAMMES_DEG[n]:.4f}°: {np.round(ratios, 4).tolist()}")
            x0 = runs[SHOWN] / np.linalg.norm(runs[SHOWN], axis=1, keepdims=True)
            ax = fig.add_subplot(2, 9, row * 9 + k + 1, projection="3d")
            ax.plot_wireframe(np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v), color="0.85", lw=0.3)
            if np.linalg.svd(x0, compute_uv=False)[-1] > 1e-3:
                for s in ConvexHull(x0).simplices:
                    p = x0[np.r_[s, s[:1]]]
                    ax.plot(p[:, 0], p[:, 1], p[:, 2], color=colour, lw=0.6)
            else:  # flat: the polygon in its plane
                _, _, vt = np.linalg.svd(x0)
                order = np.argsort(np.arctan2(x0 @ vt[1], x0 @ vt[0]))
                p = x0[np.r_[order, order[:1]]]
                ax.plot(p[:, 0], p[:, 1], p[:, 2], color=colour, lw=0.8)
            ax.scatter(*x0.T, s=12, color="k", depthshade=False)
            ax.set_axis_off()
            ax.set_box_aspect((1, 1, 1))
            ax.set_title(f"N={n}: {ratios[SHOWN]:.3f}", fontsize=8, pad=-2)
    fig.text(0.005, 0.72, "thesis (5.4)", rotation=90, fontsize=9, color="C3")
    fig.text(0.005, 0.25, "riesz s=80", rotation=90, fontsize=9, color="C0")
    fig.suptitle(
        f"Final spreads from a random start (seed {SHOWN}); title: min pairwise angle / best known (Tammes)",
        fontsize=9,
    )
    fig.subplots_adjust(left=0.02, right=0.99, top=0.88, bottom=0.0, wspace=0.0, hspace=0.05)
    fig.savefig(Path(__file__).with_name("ch5_sphere_spread.png"), dpi=72)


if __name__ == "__main__":
    main()
