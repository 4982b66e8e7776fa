"""Figures of the reproductions, after the thesis's Figs 3.5–3.14, 4.3, 4.5 and 5.8–5.16 (matplotlib Agg).

Each public function takes ``formats`` (some of png, pdf, svg; PNG at
:data:`rotorswarm.sim.plots.DPI`); the file names given are the PNG's, the other formats take the same
stem. 3D views have equal axes (:func:`rotorswarm.sim.plots.equal_axes_3d`)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from rotorswarm.sim.plots import (
    draw_obstacles_3d,
    draw_shape_3d,
    equal_axes_3d,
    finish_top_view,
    obstacle_points,
    save_figure,
)

COLORS = {"robor+": "C3", "robor": "C0", "geotrack": "C2"}
LABELS = {"robor+": "RobOR+", "robor": "RobOR", "geotrack": "GeoTrack"}


def _save(fig, path: Path, formats: tuple[str, ...] = ("png",)) -> Path:
    """Write ``fig`` in every format; returns the path of the first."""
    return save_figure(fig, path, formats)[0]


def _axes_response(results, trial: int, path: Path, title: str, formats=("png",)) -> Path:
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
    return _save(fig, path, formats)


def _boxes(
    rm: dict[str, list[float]], path: Path, title: str, thesis: dict[str, float] | None = None, formats=("png",)
) -> Path:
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
    return _save(fig, path, formats)


def waypoint_figures(results, rm, trials, out: Path, formats: tuple[str, ...] = ("png",)) -> None:
    from rotorswarm.experiments.thesis import THESIS

    first, last = min(f.trial for f, _, _ in results), max(f.trial for f, _, _ in results)
    _axes_response(
        results, first, out / "fig3_8_first_trial.png", f"waypoints, trial {first + 1} (full battery)", formats
    )
    _axes_response(results, last, out / "fig3_9_last_trial.png", f"waypoints, trial {last + 1} (battery low)", formats)
    _boxes(rm, out / "fig3_10_rmse_boxes.png", "waypoint RMSE per trial", THESIS["waypoint"]["rmse_cm"], formats)
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for c, v in rm.items():
        ax.plot(trials, v, "o-", color=COLORS[c], label=LABELS[c])
    ax.set_xlabel("trial (battery draining)")
    ax.set_ylabel("RMSE [cm]")
    ax.grid(alpha=0.3)
    ax.legend()
    _save(fig, out / "rmse_by_trial.png", formats)


def eight_figures(results, rm, out: Path, suffix: str = "", formats: tuple[str, ...] = ("png",)) -> None:
    from rotorswarm.experiments.thesis import THESIS

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    done = set()
    pts = []
    for f, _info, log in results:
        if f.controller in done:
            continue
        done.add(f.controller)
        p = log["position"][:, 0]
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=COLORS[f.controller], lw=1, label=LABELS[f.controller])
        pts.append(p)
    tp = results[0][2]["target_position"][:, 0]
    ax.plot(tp[:, 0], tp[:, 1], tp[:, 2], "k:", lw=1.5, label="path (3.62)")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]", labelpad=8)
    equal_axes_3d(ax, [*pts, tp])
    ax.legend()
    ax.set_title(f"tilted eight, V = {results[0][0].speed:g} m/s")
    _save(fig, out / f"fig3_11_eight_3d{suffix}.png", formats)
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
    _save(fig, out / f"fig3_12_eight_errors{suffix}.png", formats)
    _boxes(
        rm,
        out / f"fig3_13_rmse_boxes{suffix}.png",
        "eight RMSE per trial",
        THESIS["eight"]["rmse_cm"] if not suffix else None,
        formats,
    )


def gust_figures(results, rm, out: Path, formats: tuple[str, ...] = ("png",)) -> None:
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
    _save(fig, out / "fig3_14_gust_errors.png", formats)


def observer_figures(la, bF0, bT0, lb, trF, trT, out: Path, formats: tuple[str, ...] = ("png",)) -> None:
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
    _save(fig, out / "fig3_5_to_3_7_observer.png", formats)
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
    _save(fig, out / "observer_vs_truth.png", formats)


def square_figure(results, out: Path, formats: tuple[str, ...] = ("png",)) -> Path:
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
    return _save(fig, out / "fig4_3_square.png", formats)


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


def _square_limits(ax, pts: list[np.ndarray], margin: float = 0.3, least: float = 6.4) -> None:
    """x and y limits of one span around every point (x, y, …), at least ``least`` metres wide."""
    xy = np.concatenate([np.asarray(p, float).reshape(-1, np.shape(p)[-1])[:, :2] for p in pts])
    xy = xy[np.isfinite(xy).all(axis=1)]
    lo, hi = xy.min(axis=0) - margin, xy.max(axis=0) + margin
    span = max(float((hi - lo).max()), least)
    mid = (lo + hi) / 2
    ax.set_xlim(mid[0] - span / 2, mid[0] + span / 2)
    ax.set_ylim(mid[1] - span / 2, mid[1] + span / 2)


def _obstacles_of(f):
    return f.obstacles if not callable(f.obstacles) or hasattr(f.obstacles, "boxes") else f.obstacles(0.0)


def obstacle_figures(results, names, out: Path, formats: tuple[str, ...] = ("png",)) -> None:
    """Like Fig. 4.5: top view and 3D path for every obstacle scenario, boxes drawn, with the global route
    (``info["obstacle_route_m"]`` or ``info["planner_route_m"]``, where the flight had one) dashed; at most
    four top views a row."""
    import textwrap

    cols = min(4, len(results))
    nrows = -(-len(results) // cols)
    fig, axs = plt.subplots(nrows, cols, figsize=(4.4 * cols, 5.0 * nrows), squeeze=False)
    for ax in axs.ravel()[len(results) :]:
        ax.set_visible(False)
    for ax, name, (f, info, log) in zip(axs.ravel(), names, results, strict=False):
        obstacles = _obstacles_of(f)
        _draw_boxes_top(ax, obstacles)
        p = log["position"][:, 0]
        route = np.asarray(info.get("obstacle_route_m") or info.get("planner_route_m") or np.zeros((0, 3)), float)
        if len(route):
            ax.plot(route[:, 0], route[:, 1], "k--", lw=1.0, label="route")
        ax.plot(p[:, 0], p[:, 1], "C3", lw=1.3, label="flown")
        ax.plot(*f.start[:2], "go", label="start")
        ax.plot(*f.goal[:2], "ko", mfc="none", ms=10, label="goal")
        ax.set_aspect("equal")
        pts = [p, np.asarray(f.start), np.asarray(f.goal), *obstacle_points(obstacles)]
        _square_limits(ax, [*pts, route] if len(route) else pts)
        ax.grid(alpha=0.3)
        title = f"scenario {name}: {info.get('decision_summary', '')}".strip().rstrip(":")
        ax.set_title(textwrap.fill(title, 40), fontsize=9)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    axs.ravel()[0].legend(fontsize=7, loc="lower left")
    _save(fig, out / "fig4_5_top.png", formats)
    for name, (f, _info, log) in zip(names, results, strict=True):
        fig = plt.figure(figsize=(7, 6))
        ax = fig.add_subplot(projection="3d")
        obstacles = _obstacles_of(f)
        draw_obstacles_3d(ax, obstacles)
        p = log["position"][:, 0]
        route = np.asarray(_info.get("obstacle_route_m") or _info.get("planner_route_m") or np.zeros((0, 3)), float)
        if len(route):
            ax.plot(route[:, 0], route[:, 1], route[:, 2], "k--", lw=1.0, label="route")
        ax.plot(p[:, 0], p[:, 1], p[:, 2], "C3", lw=1.3, label="flown")
        ax.scatter(*f.start, color="g", s=25, label="start")
        ax.scatter(*f.goal, color="k", s=30, label="goal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]", labelpad=8)
        equal_axes_3d(
            ax, [p, np.asarray(f.start), np.asarray(f.goal), *obstacle_points(obstacles), route.reshape(-1, 3)]
        )
        ax.legend(fontsize=8, loc="upper left")
        ax.set_title(f"scenario {name}")
        _save(fig, out / f"fig4_5_scenario_{name}_3d.png", formats)


def formation_figures(runs, out: Path, formats: tuple[str, ...] = ("png",)) -> None:
    """Top views (Figs 5.8–5.16: shape, start, end, trails) and a 3D view for 3D shapes."""
    from rotorswarm.formation.metrics import holds_altitude

    for case, res in runs:
        P = res.log["position"]
        t_end = float(res.log["t"][-1])
        three_d = not holds_altitude(case.shape)
        fig = plt.figure(figsize=(6.5, 6) if three_d else (6, 5.5))
        ax = fig.add_subplot(projection="3d") if three_d else fig.add_subplot()
        if three_d:
            pts = draw_shape_3d(ax, case.shape, t_end)
            for i in range(P.shape[1]):
                ax.plot(P[:, i, 0], P[:, i, 1], P[:, i, 2], lw=1, color=f"C{i % 10}")
                ax.scatter(*P[0, i], s=20, facecolors="none", edgecolors="0.4", label="start" if i == 0 else None)
                ax.scatter(*P[-1, i], s=25, color=f"C{i % 10}", label="end" if i == 0 else None)
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]")
            ax.set_zlabel("z [m]", labelpad=8)
            equal_axes_3d(ax, [*pts, P])
            ax.legend(loc="upper left", fontsize=8)
        else:
            from rotorswarm.sim.plots import shape_outline

            outline = shape_outline(case.shape, t_end)
            curve = outline[1] if outline is not None and outline[0] == "curve" else np.zeros((0, 3))
            ax.plot(curve[:, 0], curve[:, 1], "k:", lw=1.2, label="shape at the end")
            obstacles = case.extra.get("obstacles")
            for k, cyl in enumerate(getattr(obstacles, "cylinders", ()) or ()):
                ax.add_patch(plt.Circle(cyl.center, cyl.radius, color="0.3", label="obstacle" if k == 0 else None))
            for i in range(P.shape[1]):
                ax.plot(P[:, i, 0], P[:, i, 1], lw=1, color=f"C{i % 10}")
                ax.plot(*P[0, i, :2], "o", mfc="none", color="0.4", label="start" if i == 0 else None)
                ax.plot(*P[-1, i, :2], "o", color=f"C{i % 10}", label="end" if i == 0 else None)
            finish_top_view(ax, 0.06)
        iu = np.triu_indices(P.shape[1], 1)
        sep = float(np.linalg.norm(P[:, :, None] - P[:, None], axis=3)[:, iu[0], iu[1]].min())
        ax.set_title(f"{case.name}: minimum separation {sep:.2f} m")
        _save(fig, out / f"formation_{case.name}.png", formats)
