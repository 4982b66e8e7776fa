"""Plots of a run: per-axis position against the reference (as Fig. 3.8), a 3D path, a top view,
attitude and rotor commands. Uses matplotlib's non-interactive Agg backend.

Every figure is written in each of ``formats`` (``png`` at :data:`DPI` dots per inch, ``pdf``, ``svg``),
every axis carries its label with its unit, 3D views have equal axes (one metre is as long on every
axis, and no axis spans less than :data:`MIN_SPAN_M`, so a 1 cm wobble does not fill the height), and
obstacles (boxes, cylinders) and a formation's shape are drawn when given. Runs of several vehicles (a
formation) get one line per vehicle.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Circle as CirclePatch
from matplotlib.patches import Rectangle
from matplotlib.ticker import MaxNLocator
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from rotorswarm.sim.runner import SimResult

FORMATS = ("png", "pdf", "svg")
"""The file formats a figure can be written in."""
DPI = 150
"""Resolution of PNG figures (dots per inch)."""
MIN_SPAN_M = 1.0
"""The smallest span (m) of an axis of a 3D view."""
MAX_LEGEND_VEHICLES = 8
"""Vehicles named in a legend; the others are drawn without a legend entry."""
OBSTACLE_COLOR = "C0"


# --------------------------------------------------------------------------------------------- helpers
def check_formats(formats: Iterable[str]) -> tuple[str, ...]:
    """``formats`` as a tuple of lower-case names, each one of :data:`FORMATS`; ConfigError (a ValueError)
    naming ``formats`` otherwise."""
    from rotorswarm.errors import ConfigError

    if isinstance(formats, str):
        formats = (formats,)
    out = tuple(str(f).lower().lstrip(".") for f in formats)
    bad = [f for f in out if f not in FORMATS]
    if bad or not out:
        raise ConfigError("formats", f"must be some of {', '.join(FORMATS)}, got {', '.join(out) or 'none'}")
    return tuple(dict.fromkeys(out))


def save_figure(fig, path: Path, formats: Iterable[str] = ("png",), tight: bool = True) -> list[Path]:
    """Write ``fig`` as ``path`` with each format's suffix (PNG at :data:`DPI`; the bounding box grown to
    every title and label, so none is clipped), close it, return the paths."""
    path = Path(path)
    if tight:
        fig.tight_layout()
    paths = []
    for fmt in check_formats(formats):
        p = path.with_suffix(f".{fmt}")
        fig.savefig(p, dpi=DPI, format=fmt, bbox_inches="tight", pad_inches=0.1)
        paths.append(p)
    plt.close(fig)
    return paths


def equal_axes_3d(ax, points: Sequence[np.ndarray], min_span: float = MIN_SPAN_M, margin: float = 0.05) -> np.ndarray:
    """Limits of a 3D axes around ``points`` (arrays ``(…, 3)``) with one scale on every axis: each axis
    spans the data's range plus a margin, at least ``min_span`` and at least a quarter of the longest
    span (so that a thin column of a path stays readable); the box aspect is set to those spans, so one
    metre is as long on every axis. Returns the spans (x, y, z) in metres."""
    pts = np.concatenate([np.asarray(p, float).reshape(-1, 3) for p in points if np.size(p)], axis=0)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) == 0:
        pts = np.zeros((1, 3))
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    span = np.maximum((hi - lo) * (1 + 2 * margin), min_span)
    span = np.maximum(span, span.max() / 4)
    mid = (lo + hi) / 2
    ax.set_xlim(mid[0] - span[0] / 2, mid[0] + span[0] / 2)
    ax.set_ylim(mid[1] - span[1] / 2, mid[1] + span[1] / 2)
    ax.set_zlim(mid[2] - span[2] / 2, mid[2] + span[2] / 2)
    ax.set_box_aspect(tuple(span))
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(5))
    return span


def _label_3d(ax) -> None:
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]", labelpad=8)


def _box_faces(lo: np.ndarray, hi: np.ndarray) -> list[np.ndarray]:
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    c = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0], [x0, y0, z1], [x1, y0, z1], [x1, y1, z1]])
    c = np.vstack([c, [x0, y1, z1]])
    idx = ((0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7))
    return [c[list(f)] for f in idx]


def obstacle_points(obstacles) -> list[np.ndarray]:
    """Corner points of the obstacles (for the axis limits)."""
    pts = []
    for b in getattr(obstacles, "boxes", ()) or ():
        pts += [np.asarray(b.lo, float), np.asarray(b.hi, float)]
    for c in getattr(obstacles, "cylinders", ()) or ():
        x, y = c.center
        pts += [np.array([x - c.radius, y - c.radius, 0.0]), np.array([x + c.radius, y + c.radius, c.height])]
    return pts


def draw_obstacles_3d(ax, obstacles, label: str | None = "obstacle") -> None:
    """Boxes and cylinders of an :class:`~rotorswarm.mpc.obstacles.ObstacleMap` as shaded solids."""
    faces = []
    for b in getattr(obstacles, "boxes", ()) or ():
        faces += _box_faces(np.asarray(b.lo, float), np.asarray(b.hi, float))
    for c in getattr(obstacles, "cylinders", ()) or ():
        a = np.linspace(0, 2 * np.pi, 25)
        x, y = c.center[0] + c.radius * np.cos(a), c.center[1] + c.radius * np.sin(a)
        for k in range(len(a) - 1):
            faces.append(
                np.array(
                    [[x[k], y[k], 0], [x[k + 1], y[k + 1], 0], [x[k + 1], y[k + 1], c.height], [x[k], y[k], c.height]]
                )
            )
        faces.append(np.column_stack([x, y, np.full_like(x, c.height)]))
    if faces:
        coll = Poly3DCollection(faces, facecolor=OBSTACLE_COLOR, edgecolor="0.25", linewidth=0.4, alpha=0.25)
        coll.set_label(label)
        ax.add_collection3d(coll, autolim=False)  # limits: equal_axes_3d (ragged faces are NaN-padded)


def draw_obstacles_top(ax, obstacles, label: str | None = "obstacle", heights: bool = True) -> None:
    """Boxes and cylinders seen from above, with their heights written on them."""
    first = True
    for b in getattr(obstacles, "boxes", ()) or ():
        lo, hi = b.lo, b.hi
        ax.add_patch(
            Rectangle(
                (lo[0], lo[1]),
                hi[0] - lo[0],
                hi[1] - lo[1],
                facecolor=OBSTACLE_COLOR,
                alpha=0.25 + 0.35 * min(b.height / 2.5, 1.0),
                edgecolor="0.25",
                lw=0.6,
                label=label if first else None,
            )
        )
        first = False
        if heights:
            ax.text(b.center[0], b.center[1], f"{b.height:.1f} m", ha="center", va="center", fontsize=7)
    for c in getattr(obstacles, "cylinders", ()) or ():
        ax.add_patch(
            CirclePatch(c.center, c.radius, facecolor="0.35", edgecolor="0.2", lw=0.6, label=label if first else None)
        )
        first = False


def shape_outline(shape, t: float) -> tuple[str, Any] | None:
    """What to draw of a formation's shape at time ``t``: ``("curve", points (K, 3))`` of a closed curve,
    ``("surface", grid (U, V, 3))`` of a sphere or an ellipsoid, or None for a shape it cannot draw."""
    from rotorswarm.formation.shapes import ClosedCurve, Ellipsoid, MovingShape, Sphere

    base, moving = (shape.shape, shape) if isinstance(shape, MovingShape) else (shape, None)
    if isinstance(base, ClosedCurve):
        pts = np.asarray(base.point_at(np.linspace(0.0, base.length, 400)), float)
        return "curve", moving._to_world(pts, t) if moving is not None else pts
    if isinstance(base, (Sphere, Ellipsoid)):
        u, v = np.mgrid[0 : 2 * np.pi : 30j, 0 : np.pi : 15j]
        unit = np.stack([np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)], axis=-1)
        if isinstance(base, Sphere):
            grid = base.center + base.radius * unit
        else:
            grid = base.center + (unit * base.semi_axes) @ base.rotation.T
        return "surface", moving._to_world(grid, t) if moving is not None else grid
    return None


def draw_shape_3d(ax, shape, t: float, label: str = "shape at the end") -> list[np.ndarray]:
    """The shape at ``t`` (dotted curve or wireframe surface); returns its points (for the axis limits)."""
    out = shape_outline(shape, t)
    if out is None:
        return []
    kind, geo = out
    if kind == "curve":
        ax.plot(geo[:, 0], geo[:, 1], geo[:, 2], "k:", lw=1.2, label=label)
        return [geo]
    ax.plot_wireframe(geo[..., 0], geo[..., 1], geo[..., 2], color="0.75", lw=0.5, label=label)
    return [geo]


def draw_shape_top(ax, shape, t: float, label: str = "shape at the end") -> None:
    out = shape_outline(shape, t)
    if out is None:
        return
    kind, geo = out
    if kind == "curve":
        ax.plot(geo[:, 0], geo[:, 1], "k:", lw=1.2, label=label)
    else:  # a surface seen from above: the outline of its projection
        from scipy.spatial import ConvexHull

        xy = geo[..., :2].reshape(-1, 2)
        hull = ConvexHull(xy).vertices
        ring = xy[np.append(hull, hull[0])]
        ax.plot(ring[:, 0], ring[:, 1], "k:", lw=1.2, label=label)


def _vehicle_label(i: int, n: int, base: str) -> str | None:
    if n == 1:
        return base
    return f"UAV {i + 1}" if i < MAX_LEGEND_VEHICLES else None


def _color(i: int, n: int) -> str:
    return "C3" if n == 1 else f"C{i % 10}"


def _vehicles(result: SimResult, vehicle: int | None) -> list[int]:
    n = result.log["position"].shape[1]
    return list(range(n)) if vehicle is None else [vehicle]


def _pathname(path: Path, formats: Iterable[str] | None) -> tuple[Path, tuple[str, ...]]:
    path = Path(path)
    if formats is None:
        formats = (path.suffix.lstrip(".") or "png",)
    return path, check_formats(formats)


# ---------------------------------------------------------------------------------------------- plots
def plot_axes(
    result: SimResult,
    path: Path,
    title: str = "",
    vehicle: int | None = 0,
    formats: tuple[str, ...] | None = ("png",),
) -> list[Path]:
    """x, y and z against time with the reference (dotted); ``vehicle=None``: every vehicle."""
    path, formats = _pathname(path, formats)
    log = result.log
    t = log["t"]
    vs = _vehicles(result, vehicle)
    n = len(vs)
    fig, axs = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for k, name in enumerate("xyz"):
        for j, i in enumerate(vs):
            ref_label = "reference" if j == 0 else None
            axs[k].plot(
                t, log["ref_position"][:, i, k], ":", color="k" if n == 1 else _color(j, n), lw=1.3, label=ref_label
            )
            lab = _vehicle_label(j, n, str(result.info.get("controller", "vehicle")))
            axs[k].plot(t, log["position"][:, i, k], color=_color(j, n), lw=1.2, label=lab)
        axs[k].set_ylabel(f"{name} [m]")
        axs[k].grid(alpha=0.3)
        for s in result.switch_times[1:]:
            axs[k].axvline(s, color="0.8", lw=0.8)
    axs[0].legend(loc="upper right", fontsize=8, ncol=min(n + 1, 5))
    axs[-1].set_xlabel("time [s]")
    fig.suptitle(title or "position against reference")
    return save_figure(fig, path, formats)


def plot_path3d(
    result: SimResult,
    path: Path,
    title: str = "",
    vehicle: int | None = 0,
    formats: tuple[str, ...] | None = ("png",),
    obstacles=None,
    shape=None,
) -> list[Path]:
    """The flown path (and reference) in 3D with equal axes; obstacles, global routes and the shape when given."""
    path, formats = _pathname(path, formats)
    log = result.log
    vs = _vehicles(result, vehicle)
    n = len(vs)
    fig = plt.figure(figsize=(7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    pts: list[np.ndarray] = []
    if obstacles is not None:
        draw_obstacles_3d(ax, obstacles)
        pts += obstacle_points(obstacles)
    if shape is not None:
        pts += draw_shape_3d(ax, shape, float(log["t"][-1]) if len(log["t"]) else 0.0)
    for k, route in enumerate(result.info.get("routes") or []):
        q = np.asarray(route["points_m"], float)
        ax.plot(q[:, 0], q[:, 1], q[:, 2], "--", color="tab:green" if k == 0 else "yellowgreen", lw=1.2,
                label="global route" if k == 0 else ("re-planned route" if k == 1 else None))  # fmt: skip
        pts.append(q)
    for j, i in enumerate(vs):
        r = log["ref_position"][:, i]
        p = log["position"][:, i]
        if n == 1:
            ax.plot(r[:, 0], r[:, 1], r[:, 2], "k:", lw=1.5, label="reference")
            goal = log["target_position"][-1:, i]
            ax.scatter(*goal.T, marker="x", color="k", s=30, label="target at the end")
            pts += [r, goal]
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=_color(j, n), lw=1.2, label=_vehicle_label(j, n, "flown"))
        if len(p):
            ax.scatter(*p[0], color="C2" if n == 1 else "0.4", s=18, label="start" if j == 0 else None)
            if n > 1:
                ax.scatter(*p[-1], color=_color(j, n), s=25)
        pts.append(p)
    _label_3d(ax)
    equal_axes_3d(ax, pts)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(title or "3D path")
    return save_figure(fig, path, formats)


def finish_top_view(ax, margin: float = 0.08) -> None:
    """A top view's axes: equal scale, a margin around the data, grid, x/y labels in m, legend outside."""
    ax.set_aspect("equal")
    ax.margins(margin)
    ax.grid(alpha=0.3)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.02, 0.5))


def draw_routes_top(ax, routes: list[dict]) -> None:
    """The global routes of a run (``SimResult.info["routes"]``) from above: the first dashed, re-plans
    lighter; the axes' limits take them in, as the paths."""
    for k, r in enumerate(routes):
        pts = np.asarray(r["points_m"], float)
        first = k == 0
        ax.plot(
            pts[:, 0],
            pts[:, 1],
            "--",
            color="tab:green" if first else "yellowgreen",
            lw=1.4 if first else 1.0,
            label="global route" if first else ("re-planned route" if k == 1 else None),
        )


def plot_top(
    result: SimResult,
    path: Path,
    title: str = "",
    vehicle: int | None = None,
    formats: tuple[str, ...] | None = ("png",),
    obstacles=None,
    shape=None,
) -> list[Path]:
    """The paths seen from above (x–y, equal axes), start and end of each vehicle; obstacles and the shape."""
    path, formats = _pathname(path, formats)
    log = result.log
    vs = _vehicles(result, vehicle)
    n = len(vs)
    fig, ax = plt.subplots(figsize=(6.5, 6))
    if obstacles is not None:
        draw_obstacles_top(ax, obstacles)
    if shape is not None:
        draw_shape_top(ax, shape, float(log["t"][-1]) if len(log["t"]) else 0.0)
    draw_routes_top(ax, result.info.get("routes") or [])
    for j, i in enumerate(vs):
        p = log["position"][:, i]
        if n == 1:
            r = log["ref_position"][:, i]
            ax.plot(r[:, 0], r[:, 1], "k:", lw=1.3, label="reference")
        ax.plot(p[:, 0], p[:, 1], color=_color(j, n), lw=1.1, label=_vehicle_label(j, n, "flown"))
        if len(p):
            ax.plot(*p[0, :2], "o", mfc="none", color="0.4", label="start" if j == 0 else None)
            ax.plot(*p[-1, :2], "o", color=_color(j, n), label="end" if j == 0 else None)
    if obstacles is not None and n == 1 and "target_position" in log and len(log["t"]):
        ax.plot(*log["target_position"][-1, 0, :2], "*", color="k", ms=11, label="goal")
    finish_top_view(ax, 0.08)
    ax.set_title(title or "top view")
    return save_figure(fig, path, formats)


def plot_attitude(
    result: SimResult, path: Path, vehicle: int = 0, formats: tuple[str, ...] | None = ("png",), title: str = ""
) -> list[Path]:
    """Roll, pitch, yaw and tilt (deg) and each rotor's commanded speed (rad/s), with legends."""
    path, formats = _pathname(path, formats)
    log = result.log
    t = log["t"]
    fig, axs = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    eul = np.rad2deg(log["euler"][:, vehicle])
    for k, name in enumerate(("roll", "pitch", "yaw")):
        axs[0].plot(t, eul[:, k], lw=1, label=name)
    axs[0].plot(t, np.rad2deg(log["tilt"][:, vehicle]), "k", lw=1, label="tilt")
    axs[0].set_ylabel("angle [deg]")
    axs[0].legend(ncol=4, fontsize=8, loc="upper right")
    axs[0].grid(alpha=0.3)
    cmd = log["rotor_cmd"][:, vehicle]
    for m in range(cmd.shape[1]):
        axs[1].plot(t, cmd[:, m], lw=0.8, label=f"rotor {m + 1}")
    axs[1].set_ylabel("rotor command [rad/s]")
    axs[1].set_xlabel("time [s]")
    axs[1].legend(ncol=min(cmd.shape[1], 8), fontsize=8, loc="upper right")
    axs[1].grid(alpha=0.3)
    n = log["position"].shape[1]
    fig.suptitle(title or ("attitude and rotor commands" + (f", UAV {vehicle + 1} of {n}" if n > 1 else "")))
    return save_figure(fig, path, formats)


def plot_run(
    result: SimResult,
    out: Path,
    title: str = "",
    formats: tuple[str, ...] = ("png",),
    obstacles=None,
    shape=None,
) -> dict[str, Path]:
    """All plots of a run in ``out``: position, path3d, attitude and (with several vehicles, obstacles or a
    shape) a top view, each in every format of ``formats``. Keys: ``plot_axes``, ``plot_3d``,
    ``plot_attitude``, ``plot_top`` for the first format, with ``_pdf``/``_svg``/``_png`` appended for the
    others."""
    out = Path(out)
    formats = check_formats(formats)
    n = result.log["position"].shape[1]
    every = None if n > 1 else 0
    written = {
        "plot_axes": plot_axes(result, out / "position.png", title, vehicle=every, formats=formats),
        "plot_3d": plot_path3d(result, out / "path3d.png", title, every, formats, obstacles, shape),
        "plot_attitude": plot_attitude(result, out / "attitude.png", formats=formats),
    }
    if n > 1 or obstacles is not None or shape is not None:
        written["plot_top"] = plot_top(result, out / "top.png", title, every, formats, obstacles, shape)
    paths: dict[str, Path] = {}
    for key, ps in written.items():
        for k, p in enumerate(ps):
            paths[key if k == 0 else f"{key}_{formats[k]}"] = p
    return paths
