"""The robustness matrix's report (docs/robustness.md): tables and a figure from a sweep's trials.

Run the sweep, then this on its folder::

    rotorswarm sweep examples/sweeps/robustness.toml --out results/robustness --jobs 2
    python examples/robustness/report.py results/robustness --figure docs/figures/robustness_matrix.png

Prints, per task, a table of the mean RMSE (cm; over the seeds) of each controller in every cell
(airframe × motor lag × model mass), with the cell's largest tilt and lost trials, and then the issue's
three checks: RobOR+ never lost (nor tilted past 90°), RobOR+ RMSE ≤ GeoTrack's in every cell, the 30 g
vehicle with 80 ms motors flies every task with every controller. The figure shows RobOR+'s RMSE over
GeoTrack's per cell (below 1: RobOR+ better).
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

CONTROLLERS = ("geotrack", "robor", "robor+")
SMALL = "crazyflie"
SLOW_LAG_S = 0.08


def _rows(folder: Path) -> list[dict]:
    table = pq.read_table(folder / "trials.parquet").to_pydict()
    rows = [dict(zip(table, values)) for values in zip(*table.values())]
    for r in rows:
        r["task"] = Path(r["scenario"]).stem
    return rows


def _cells(rows: list[dict]) -> dict[tuple, dict[str, list[dict]]]:
    cells: dict[tuple, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        cells[(r["task"], r["airframe"], r["motor_lag_s"], r["mass_error"])][r["controller"]].append(r)
    return cells


def _lag(v: float) -> str:
    return "own" if v == 0 else f"{1000 * v:.0f} ms"


def report(rows: list[dict]) -> tuple[str, dict]:
    """Markdown tables and the checks' outcome."""
    cells = _cells(rows)
    out: list[str] = []
    checks = {"robor+ lost or flipped": [], "robor+ > geotrack": [], f"{SMALL} at 80 ms lost": [], "failed": []}
    for task in sorted({k[0] for k in cells}):
        out.append(f"\n**{task}**: mean RMSE (cm) over the seeds; max tilt (°); lost trials marked ✗\n")
        out.append("| airframe | motor lag | model mass | " + " | ".join(CONTROLLERS) + " | RobOR+ / GeoTrack |")
        out.append("|---|---|---|" + "---|" * (len(CONTROLLERS) + 1))
        for key in sorted(k for k in cells if k[0] == task):
            _, af, lag, mass = key
            c = cells[key]
            parts, rmse = [], {}
            for name in CONTROLLERS:
                trials = c.get(name, [])
                if not trials:
                    parts.append("—")
                    continue
                if any(t["status"] != "ok" for t in trials):
                    checks["failed"].append((key, name))
                rm = float(np.mean([t["rmse_m"] for t in trials])) * 100
                tilt = max(t["max_tilt_deg"] for t in trials)
                lost = sum(bool(t["lost"]) for t in trials)
                rmse[name] = rm
                parts.append(f"{rm:.1f} ({tilt:.0f}°){' ✗' * lost}")
                if name == "robor+" and (lost or tilt > 90):
                    checks["robor+ lost or flipped"].append(key)
                if af == SMALL and lag == SLOW_LAG_S and lost:
                    checks[f"{SMALL} at 80 ms lost"].append((key, name))
            ratio = rmse.get("robor+", np.nan) / rmse.get("geotrack", np.nan)
            if ratio > 1:
                checks["robor+ > geotrack"].append(key)
            mass_s = "nominal" if mass == 0 else f"{100 * mass:+.0f} %"
            out.append(f"| {af} | {_lag(lag)} | {mass_s} | " + " | ".join(parts) + f" | {ratio:.2f} |")
    return "\n".join(out), checks


def figure(rows: list[dict], path: Path) -> None:
    """RobOR+ RMSE / GeoTrack RMSE per cell: tasks × (airframe, lag, mass)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = _cells(rows)
    tasks = sorted({k[0] for k in cells})
    cols = sorted({k[1:] for k in cells})
    M = np.full((len(tasks), len(cols)), np.nan)
    for (task, *rest), c in cells.items():
        g = np.mean([t["rmse_m"] for t in c["geotrack"]])
        p = np.mean([t["rmse_m"] for t in c["robor+"]])
        M[tasks.index(task), cols.index(tuple(rest))] = p / g
    fig, ax = plt.subplots(figsize=(max(8, 0.42 * len(cols)), 3.2))
    im = ax.imshow(np.log2(M), cmap="RdYlGn_r", vmin=-4, vmax=4, aspect="auto")
    ax.set_yticks(range(len(tasks)), tasks)
    ax.set_xticks(
        range(len(cols)),
        [f"{af} {_lag(lag)} {'nominal' if mass == 0 else f'mass {100 * mass:+.0f}%'}" for af, lag, mass in cols],
        rotation=90,
        fontsize=7,
    )
    for i in range(len(tasks)):
        for j in range(len(cols)):
            ax.text(j, i, f"{M[i, j]:.2f}", ha="center", va="center", fontsize=6)
    cb = fig.colorbar(im, ax=ax)
    cb.set_label("log2(RobOR+ RMSE / GeoTrack RMSE)")
    ax.set_title("RobOR+ RMSE over GeoTrack's, per cell (below 1: RobOR+ better)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path, help="the sweep's output folder (trials.parquet)")
    ap.add_argument("--figure", type=Path, help="write the RobOR+/GeoTrack figure here (PNG or PDF)")
    args = ap.parse_args()
    rows = _rows(args.folder)
    text, checks = report(rows)
    print(text)
    print()
    for name, bad in checks.items():
        print(f"{name}: {len(bad)}" + (f"  {bad}" if bad else ""))
    if args.figure:
        figure(rows, args.figure)


if __name__ == "__main__":
    main()
