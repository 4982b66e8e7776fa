"""Figures of the reproductions, after the thesis's Figs 3.5–3.14 (PNG, matplotlib Agg)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

COLORS = {"robor+": "C3", "robor": "C0", "geotrack": "C2"}
LABELS = {"robor+": "RobOR+", "robor": "RobOR", "geotrack": "GeoTrack"}


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _axes_response(results, trial: int, path: Path, title: str) -> Path:
    fig, axs = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for f, _info, log in results:
        if f.trial != trial:
            continue
        for k in range(3):
            axs[k].plot(
                log["t"], log["position"][:, 0, k], color=COLORS[f.controller], lw=1.2, label=LABELS[f.controller]
            )
    log = next(r[2] for r in results if r[0].trial == trial)
    for k, name in enumerate("xyz"):
        axs[k].plot(log["t"], log["target_position"][:, 0, k], "k:", lw=1.5, label="waypoint" if k == 0 else None)
        axs[k].set_ylabel(f"{name} [m]")
        axs[k].grid(alpha=0.3)
    axs[0].legend(ncol=4, fontsize=8, loc="upper right")
    axs[-1].set_xlabel("time [s]")
    fig.suptitle(title)
    return _save(fig, path)


def _boxes(rm: dict[str, list[float]], path: Path, title: str, thesis: dict[str, float] | None = None) -> Path:
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    names = list(rm)
    ax.boxplot([rm[c] for c in names], tick_labels=[LABELS[c] for c in names])
    for i, c in enumerate(names):
        ax.scatter(
            np.full(len(rm[c]), i + 1) + np.linspace(-0.12, 0.12, len(rm[c])), rm[c], s=14, color=COLORS[c], zorder=3
        )
        if thesis and c in thesis:
            ax.scatter(
                [i + 1.3], [thesis[c]], marker="*", s=90, color="k", zorder=3, label="thesis mean" if i == 0 else None
            )
    ax.set_ylabel("RMSE [cm]")
    ax.set_title(title)
    ax.grid(alpha=0.3, axis="y")
    if thesis:
        ax.legend()
    return _save(fig, path)


def waypoint_figures(results, rm, trials, out: Path) -> None:
    from rotorswarm.experiments.thesis import THESIS

    first, last = min(f.trial for f, _, _ in results), max(f.trial for f, _, _ in results)
    _axes_response(results, first, out / "fig3_8_first_trial.png", f"waypoints, trial {first + 1} (full battery)")
    _axes_response(results, last, out / "fig3_9_last_trial.png", f"waypoints, trial {last + 1} (battery low)")
    _boxes(rm, out / "fig3_10_rmse_boxes.png", "waypoint RMSE per trial", THESIS["waypoint"]["rmse_cm"])
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for c, v in rm.items():
        ax.plot(trials, v, "o-", color=COLORS[c], label=LABELS[c])
    ax.set_xlabel("trial (battery draining)")
    ax.set_ylabel("RMSE [cm]")
    ax.grid(alpha=0.3)
    ax.legend()
    _save(fig, out / "rmse_by_trial.png")


def eight_figures(results, rm, out: Path, suffix: str = "") -> None:
    from rotorswarm.experiments.thesis import THESIS

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    done = set()
    for f, _info, log in results:
        if f.controller in done:
            continue
        done.add(f.controller)
        p = log["position"][:, 0]
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=COLORS[f.controller], lw=1, label=LABELS[f.controller])
    tp = results[0][2]["target_position"][:, 0]
    ax.plot(tp[:, 0], tp[:, 1], tp[:, 2], "k:", lw=1.5, label="path (3.62)")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend()
    ax.set_title(f"tilted eight, V = {results[0][0].speed:g} m/s")
    _save(fig, out / f"fig3_11_eight_3d{suffix}.png")
    fig, axs = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    done = set()
    for f, _info, log in results:
        if f.controller in done:
            continue
        done.add(f.controller)
        e = log["position"][:, 0] - log["target_position"][:, 0]
        for k in range(3):
            axs[k].plot(log["t"], 100 * e[:, k], color=COLORS[f.controller], lw=1, label=LABELS[f.controller])
    for k, n in enumerate("xyz"):
        axs[k].axhline(0, color="k", ls=":")
        axs[k].set_ylabel(f"e_{n} [cm]")
        axs[k].grid(alpha=0.3)
    axs[0].legend(ncol=3, fontsize=8)
    axs[-1].set_xlabel("time [s]")
    _save(fig, out / f"fig3_12_eight_errors{suffix}.png")
    _boxes(
        rm,
        out / f"fig3_13_rmse_boxes{suffix}.png",
        "eight RMSE per trial",
        THESIS["eight"]["rmse_cm"] if not suffix else None,
    )


def gust_figures(results, rm, out: Path) -> None:
    worst = int(np.argmax(rm))
    fig, axs = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for idx, color, label in (
        (0, "C3", f"trial 1 ({rm[0]:.2f} cm)"),
        (worst, "C0", f"trial {worst + 1} ({rm[worst]:.2f} cm)"),
    ):
        log = results[idx][2]
        e = log["position"][:, 0] - log["target_position"][:, 0]
        for k in range(3):
            axs[k].plot(log["t"], 100 * e[:, k], color=color, lw=1, label=label if k == 0 else None)
    gust = results[0][0].gusts[0]
    for k, n in enumerate("xyz"):
        axs[k].axvspan(gust.t_on, gust.t_off, color="0.9")
        axs[k].axhline(0, color="k", ls=":")
        axs[k].set_ylabel(f"e_{n} [cm]")
        axs[k].grid(alpha=0.3)
    axs[0].legend(fontsize=8)
    axs[-1].set_xlabel("time [s] (grey: fans on)")
    fig.suptitle("RobOR+ hovering in gusts")
    _save(fig, out / "fig3_14_gust_errors.png")


def observer_figures(la, bF0, bT0, lb, trF, trT, out: Path) -> None:
    t = la["t"]
    fig, axs = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    est = la["ctrl_force_estimate"][:, 0] - bF0
    for k, (n, c) in enumerate(zip("xyz", ("C3", "C2", "C0"), strict=False)):
        axs[0].plot(t, est[:, k], color=c, lw=1, label=f"estimated F_ext,{n}")
        axs[0].plot(t, la["f_ext"][:, 0, k], "k--", lw=0.8)
    axs[0].set_ylabel("force [N]")
    axs[0].legend(fontsize=8, ncol=3)
    axs[0].set_title("Exp. 1: applied (dashed) and estimated wrench, estimate minus its initial baseline")
    est = la["ctrl_torque_estimate"][:, 0] - bT0
    for k, (n, c) in enumerate(zip("xyz", ("C3", "C2", "C0"), strict=False)):
        axs[1].plot(t, est[:, k], color=c, lw=1, label=f"estimated τ_ext,{n}")
        axs[1].plot(t, la["tau_ext"][:, 0, k], "k--", lw=0.8)
    axs[1].set_ylabel("torque [N m]")
    axs[1].set_xlabel("time [s]")
    axs[1].legend(fontsize=8, ncol=3)
    for a in axs:
        a.grid(alpha=0.3)
    _save(fig, out / "fig3_5_to_3_7_observer.png")
    fig, axs = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    for k, c in enumerate(("C3", "C2", "C0")):
        axs[0].plot(lb["t"], lb["ctrl_force_estimate"][:, 0, k], color=c, lw=1)
        axs[0].plot(lb["t"], trF[:, k], "k:", lw=0.8)
        axs[1].plot(lb["t"], lb["ctrl_torque_estimate"][:, 0, k], color=c, lw=1)
        axs[1].plot(lb["t"], trT[:, k], "k:", lw=0.8)
    axs[0].set_ylabel("force [N]")
    axs[1].set_ylabel("torque [N m]")
    axs[0].set_title("full chapter-3 vehicle: estimate (colour) against the true unexplained wrench (dotted)")
    axs[1].set_xlabel("time [s]")
    for a in axs:
        a.grid(alpha=0.3)
    _save(fig, out / "observer_vs_truth.png")


def square_figure(results, out: Path) -> Path:
    """Like Fig. 4.3: per-axis response of the three MPC variants on the square (first trial)."""
    colors = {"robust-mpc": "C3", "tube-mpc": "C0", "mpc": "C9"}
    labels = {"robust-mpc": "robust MPC", "tube-mpc": "tube MPC", "mpc": "nominal MPC"}
    fig, axs = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    seen = set()
    for f, _info, log in results:
        if f.controller in seen:
            continue
        seen.add(f.controller)
        for k in range(3):
            axs[k].plot(
                log["t"], log["position"][:, 0, k], color=colors[f.controller], lw=1.2, label=labels[f.controller]
            )
    log = results[0][2]
    for k, n in enumerate("xyz"):
        axs[k].plot(log["t"], log["target_position"][:, 0, k], "k:", lw=1.5)
        axs[k].set_ylabel(f"{n} [m]")
        axs[k].grid(alpha=0.3)
    axs[0].legend(ncol=3, fontsize=8)
    axs[-1].set_xlabel("time [s]")
    fig.suptitle("square waypoints, nominal mass 1.4 kg (plant 1.605 kg)")
    return _save(fig, out / "fig4_3_square.png")


def _draw_boxes_top(ax, obstacles) -> None:
    from matplotlib.patches import Rectangle

    for b in obstacles.boxes:
        lo, hi = b.lo, b.hi
        tall = b.height > 1.5
        ax.add_patch(
            Rectangle(
                (lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], color="C0" if tall else "C9", alpha=0.6 if tall else 0.35
            )
        )
        ax.text(b.center[0], b.center[1], f"{b.height:.1f} m", ha="center", va="center", fontsize=7)


def _draw_boxes_3d(ax, obstacles) -> None:
    for b in obstacles.boxes:
        lo, hi = b.lo, b.hi
        xs = [lo[0], hi[0], hi[0], lo[0], lo[0]]
        ys = [lo[1], lo[1], hi[1], hi[1], lo[1]]
        for z in (0.0, hi[2]):
            ax.plot(xs, ys, [z] * 5, color="C0", lw=0.8)
        for x, y in zip(xs[:4], ys[:4], strict=True):
            ax.plot([x, x], [y, y], [0, hi[2]], color="C0", lw=0.8)


def obstacle_figures(results, names, out: Path) -> None:
    """Like Fig. 4.5: top view and 3D path for every obstacle scenario, boxes drawn."""
    fig, axs = plt.subplots(1, len(results), figsize=(4.2 * len(results), 4.2))
    for ax, name, (f, info, log) in zip(np.atleast_1d(axs), names, results, strict=True):
        obstacles = f.obstacles if not callable(f.obstacles) or hasattr(f.obstacles, "boxes") else f.obstacles(0.0)
        _draw_boxes_top(ax, obstacles)
        p = log["position"][:, 0]
        ax.plot(p[:, 0], p[:, 1], "C3", lw=1.3)
        ax.plot(*f.start[:2], "go")
        ax.plot(*f.goal[:2], "ko", mfc="none", ms=10)
        ax.set_aspect("equal")
        ax.set_xlim(-3.2, 3.2)
        ax.set_ylim(-3.2, 3.2)
        ax.grid(alpha=0.3)
        ax.set_title(f"scenario {name}: {info.get('decision_summary', '')}", fontsize=9)
        ax.set_xlabel("x [m]")
    np.atleast_1d(axs)[0].set_ylabel("y [m]")
    _save(fig, out / "fig4_5_top.png")
    for name, (f, _info, log) in zip(names, results, strict=True):
        fig = plt.figure(figsize=(6.5, 5.5))
        ax = fig.add_subplot(projection="3d")
        obstacles = f.obstacles if hasattr(f.obstacles, "boxes") else f.obstacles(0.0)
        _draw_boxes_3d(ax, obstacles)
        p = log["position"][:, 0]
        ax.plot(p[:, 0], p[:, 1], p[:, 2], "C3", lw=1.3)
        ax.scatter(*f.goal, color="k", s=30)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        ax.set_title(f"scenario {name}")
        _save(fig, out / f"fig4_5_scenario_{name}_3d.png")


def formation_figures(runs, out: Path) -> None:
    """Top views (Figs 5.8–5.16: shape, start, end, trails) and a 3D view for 3D shapes."""
    from rotorswarm.formation.shapes import MovingShape, Sphere

    for case, res in runs:
        P = res.log["position"]
        t_end = float(res.log["t"][-1])
        shape = case.shape.at(t_end) if isinstance(case.shape, MovingShape) else case.shape
        base = shape.shape if isinstance(shape, MovingShape) else shape
        fig = plt.figure(figsize=(5.5, 5))
        three_d = isinstance(base, Sphere)
        ax = fig.add_subplot(projection="3d") if three_d else fig.add_subplot()
        if three_d:
            u, v = np.mgrid[0 : 2 * np.pi : 30j, 0 : np.pi : 15j]
            c = shape.center(t_end) if isinstance(shape, MovingShape) else base.center
            r = (shape.scale(t_end) if isinstance(shape, MovingShape) else 1.0) * base.radius
            ax.plot_wireframe(
                c[0] + r * np.cos(u) * np.sin(v),
                c[1] + r * np.sin(u) * np.sin(v),
                c[2] + r * np.cos(v),
                color="0.8",
                lw=0.5,
            )
            for i in range(P.shape[1]):
                ax.plot(P[:, i, 0], P[:, i, 1], P[:, i, 2], lw=1, color=f"C{i % 10}")
                ax.scatter(*P[-1, i], s=25, color=f"C{i % 10}")
        else:
            curve = shape.retract(
                base.point_at(np.linspace(0, base.length, 400))
                if not isinstance(shape, MovingShape)
                else shape._to_world(base.point_at(np.linspace(0, base.length, 400)), t_end)
            )
            ax.plot(curve[:, 0], curve[:, 1], "k:", lw=1.2, label="shape at the end")
            obstacles = case.extra.get("obstacles")
            for k, cyl in enumerate(getattr(obstacles, "cylinders", ()) or ()):
                ax.add_patch(plt.Circle(cyl.center, cyl.radius, color="0.3", label="obstacle" if k == 0 else None))
            for i in range(P.shape[1]):
                ax.plot(P[:, i, 0], P[:, i, 1], lw=1, color=f"C{i % 10}")
                ax.plot(*P[0, i, :2], "o", mfc="none", color="0.4", label="start" if i == 0 else None)
                ax.plot(*P[-1, i, :2], "o", color=f"C{i % 10}", label="end" if i == 0 else None)
            ax.set_aspect("equal")
            ax.grid(alpha=0.3)
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]")
            ax.legend(loc="best", fontsize=8)
        iu = np.triu_indices(P.shape[1], 1)
        sep = float(np.linalg.norm(P[:, :, None] - P[:, None], axis=3)[:, iu[0], iu[1]].min())
        ax.set_title(f"{case.name}: minimum separation {sep:.2f} m")
        _save(fig, out / f"formation_{case.name}.png")
