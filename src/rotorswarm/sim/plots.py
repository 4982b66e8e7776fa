"""Plots of a run: per-axis position against the reference (as Fig. 3.8), a 3D path, attitude and
rotor commands. Uses matplotlib's non-interactive Agg backend; writes PNG files."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from rotorswarm.sim.runner import SimResult


def plot_axes(result: SimResult, path: Path, title: str = "", vehicle: int = 0) -> Path:
    log = result.log
    t = log["t"]
    fig, axs = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for k, name in enumerate("xyz"):
        axs[k].plot(t, log["ref_position"][:, vehicle, k], "k:", lw=1.5, label="reference")
        axs[k].plot(t, log["position"][:, vehicle, k], "C3", lw=1.2, label=result.info.get("controller", "vehicle"))
        axs[k].set_ylabel(f"{name} [m]")
        axs[k].grid(alpha=0.3)
        for s in result.switch_times[1:]:
            axs[k].axvline(s, color="0.8", lw=0.8)
    axs[0].legend(loc="upper right")
    axs[-1].set_xlabel("time [s]")
    fig.suptitle(title or "position against reference")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_path3d(result: SimResult, path: Path, title: str = "", vehicle: int = 0) -> Path:
    log = result.log
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    r = log["ref_position"][:, vehicle]
    p = log["position"][:, vehicle]
    ax.plot(r[:, 0], r[:, 1], r[:, 2], "k:", lw=1.5, label="reference")
    ax.plot(p[:, 0], p[:, 1], p[:, 2], "C3", lw=1.2, label="flown")
    ax.scatter(*p[0], color="C2", s=20, label="start")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.legend()
    ax.set_title(title or "3D path")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_attitude(result: SimResult, path: Path, vehicle: int = 0) -> Path:
    log = result.log
    t = log["t"]
    fig, axs = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    eul = np.rad2deg(log["euler"][:, vehicle])
    for k, name in enumerate(("roll", "pitch", "yaw")):
        axs[0].plot(t, eul[:, k], lw=1, label=name)
    axs[0].plot(t, np.rad2deg(log["tilt"][:, vehicle]), "k", lw=1, label="tilt")
    axs[0].set_ylabel("angle [deg]")
    axs[0].legend(ncol=4, fontsize=8)
    axs[0].grid(alpha=0.3)
    axs[1].plot(t, log["rotor_cmd"][:, vehicle], lw=0.8)
    axs[1].set_ylabel("rotor command [rad/s]")
    axs[1].set_xlabel("time [s]")
    axs[1].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_run(result: SimResult, out: Path, title: str = "") -> dict[str, Path]:
    return {
        "plot_axes": plot_axes(result, out / "position.png", title),
        "plot_3d": plot_path3d(result, out / "path3d.png", title),
        "plot_attitude": plot_attitude(result, out / "attitude.png"),
    }
