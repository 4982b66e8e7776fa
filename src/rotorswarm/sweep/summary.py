"""A sweep's summary: RMSE statistics per controller and parameter level, and its figures.

:func:`summary_rows` gives, for each controller and each level of each swept parameter (the grid's
values; a random sweep's draws binned into quintiles labelled by their medians, or its ``values`` when it draws from them), the number of trials, the failed and lost ones,
and the mean, median and 90th percentile of ``rmse_m``. :func:`write_figures` draws box plots of the
RMSE per controller and the RMSE against each swept parameter (median and 10–90 % band per controller).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from rotorswarm.sweep.spec import SweepSpec


def _columns(table: pa.Table) -> dict[str, np.ndarray]:
    return {n: np.asarray(table.column(n).to_pylist(), dtype=object) for n in table.schema.names}


def _levels(spec: SweepSpec, name: str, values: np.ndarray) -> tuple[np.ndarray, list[float]]:
    """Each trial's level of parameter ``name`` and the levels (a random sweep's quintile medians)."""
    x = values.astype(float)
    if spec.mode == "grid" or spec.parameters[name][0] == "choice":
        levels = sorted(set(x.tolist()))
        return x, levels
    edges = np.quantile(x, np.linspace(0, 1, 6)) if len(x) else np.zeros(6)
    idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, 4)
    # Each quintile is labelled by the median of the values drawn in it.
    level = np.full(len(x), np.nan)
    levels = []
    for i in range(5):
        members = idx == i
        if members.any():
            level[members] = float(np.median(x[members]))
            levels.append(float(level[members][0]))
    return level, levels


def _stats(rmse: np.ndarray) -> tuple[float, float, float]:
    r = rmse[np.isfinite(rmse)]
    if not len(r):
        return float("nan"), float("nan"), float("nan")
    return float(np.mean(r)), float(np.median(r)), float(np.percentile(r, 90))


def summary_rows(spec: SweepSpec, table: pa.Table) -> list[dict[str, Any]]:
    """One row per controller (``parameter`` = ``"all"``) and per controller × swept parameter × level."""
    c = _columns(table)
    ctrl = c["controller"]
    ok = c["status"] == "ok"
    rmse = np.array([np.nan if v is None else float(v) for v in c["rmse_m"]])
    lost = np.array([bool(v) for v in c["lost"]])
    out: list[dict[str, Any]] = []

    def row(name: str, level: Any, mask: np.ndarray, controller: str) -> dict[str, Any]:
        mean, p50, p90 = _stats(rmse[mask & ok])
        return {
            "controller": controller,
            "parameter": name,
            "level": level,
            "trials": int(mask.sum()),
            "failed": int((mask & ~ok).sum()),
            "lost": int((mask & ok & lost).sum()),
            "rmse_mean_m": mean,
            "rmse_p50_m": p50,
            "rmse_p90_m": p90,
        }

    for controller in spec.controllers:
        m = ctrl == controller
        out.append(row("all", "", m, controller))
    for name in sorted(spec.parameters):
        x, levels = _levels(spec, name, c[name])
        for controller in spec.controllers:
            for lv in levels:
                mask = (ctrl == controller) & np.isclose(x, lv)
                if mask.any():
                    out.append(row(name, lv, mask, controller))
    return out


def write_figures(spec: SweepSpec, table: pa.Table, out: Path, formats: tuple[str, ...] = ("png",)) -> list[Path]:
    """``rmse_box.*`` (RMSE per controller) and ``rmse_vs_<parameter>.*``; returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = _columns(table)
    ok = c["status"] == "ok"
    rmse = np.array([np.nan if v is None else float(v) for v in c["rmse_m"]])
    good = ok & np.isfinite(rmse)
    written: list[Path] = []
    fig, ax = plt.subplots(figsize=(6, 4))
    data = [rmse[good & (c["controller"] == k)] for k in spec.controllers]
    ax.boxplot([d if len(d) else [np.nan] for d in data], tick_labels=list(spec.controllers))
    ax.set_ylabel("position RMSE (m)")
    ax.set_title(f"{spec.name}: RMSE per controller ({int(good.sum())} trials)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    for fmt in formats:
        p = out / f"rmse_box.{fmt}"
        fig.savefig(p, dpi=120)
        written.append(p)
    plt.close(fig)
    for name in sorted(spec.parameters):
        x, levels = _levels(spec, name, c[name])
        fig, ax = plt.subplots(figsize=(6, 4))
        for k in spec.controllers:
            med, lo, hi = [], [], []
            for lv in levels:
                r = rmse[good & (c["controller"] == k) & np.isclose(x, lv)]
                med.append(np.median(r) if len(r) else np.nan)
                lo.append(np.percentile(r, 10) if len(r) else np.nan)
                hi.append(np.percentile(r, 90) if len(r) else np.nan)
            (line,) = ax.plot(levels, med, "o-", label=k)
            ax.fill_between(levels, lo, hi, color=line.get_color(), alpha=0.2)
        ax.set_xlabel(name)
        ax.set_ylabel("position RMSE (m): median, 10–90 %")
        ax.set_title(f"{spec.name}: RMSE against {name}")
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        for fmt in formats:
            p = out / f"rmse_vs_{name}.{fmt}"
            fig.savefig(p, dpi=120)
            written.append(p)
        plt.close(fig)
    return written
