"""``rotorswarm sweep SPEC.toml --out DIR``: a Monte-Carlo robustness sweep (:mod:`rotorswarm.sweep`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rotorswarm.cli.render import console, number, progress_bar, table


def add_sweep_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``sweep`` with the command line's subparsers."""
    s = sub.add_parser(
        "sweep",
        help="fly a Monte-Carlo robustness sweep (grid or random) and summarise it",
        description="Fly every trial of a sweep file (controllers × airframes × scenarios × swept parameters × "
        "seeds), batched into vectorised simulations, on local worker processes or a Ray cluster. Results: "
        "DIR/trials.parquet (one row per trial), sweep.json, summary.json, figures. A rerun into the same DIR "
        "skips the finished trials; Ctrl-C keeps them and marks the sweep partial (exit 130).",
    )
    s.add_argument("spec", help="the sweep file (.toml; see docs/sweeps.md)")
    s.add_argument("--out", required=True, metavar="DIR", help="results folder (a rerun resumes the sweep there)")
    s.add_argument("--jobs", type=int, metavar="N", help="local worker processes (default: one per core)")
    s.add_argument("--ray", metavar="auto|ADDRESS", help="run on a Ray cluster (auto: the one on this machine)")
    s.add_argument("--no-plots", action="store_true", help="skip the figures")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_sweep)


def cmd_sweep(args: argparse.Namespace) -> int:
    from rotorswarm.sweep import load_sweep, run_sweep
    from rotorswarm.sweep import table as tbl
    from rotorswarm.sweep.summary import summary_rows, write_figures

    spec = load_sweep(args.spec)  # every field checked before anything flies
    out = Path(args.out)
    with progress_bar(not args.quiet, "{task.completed}/{task.total} trials") as prog:
        task = prog.add_task(f"sweep {spec.name}", total=spec.size())
        run = run_sweep(
            spec, out, jobs=args.jobs, ray=args.ray, progress=lambda d, n: prog.update(task, completed=d, total=n)
        )
    result = tbl.read(out)
    rows = summary_rows(spec, result) if result is not None else []
    (out / "summary.json").write_text(json.dumps(rows, indent=2) + "\n")
    if not args.no_plots and result is not None:
        write_figures(spec, result, out)
    shown = [r for r in rows if r["parameter"] == "all"]
    console.print(
        table(
            f"rotorswarm sweep {spec.name}",
            ("controller", "trials", "failed", "lost", "RMSE mean (cm)", "median (cm)", "p90 (cm)"),
            [
                (
                    r["controller"],
                    r["trials"],
                    r["failed"],
                    r["lost"],
                    number(r["rmse_mean_m"], 100),
                    number(r["rmse_p50_m"], 100),
                    number(r["rmse_p90_m"], 100),
                )
                for r in shown
            ],
            right_from=1,
        )
    )
    for name in sorted(spec.parameters):
        levels = sorted({r["level"] for r in rows if r["parameter"] == name})
        cells = {(r["controller"], r["level"]): r for r in rows if r["parameter"] == name}
        console.print(
            table(
                f"median RMSE (cm) [p90] against {name}",
                (name, *spec.controllers),
                [
                    (
                        f"{lv:g}",
                        *(
                            f"{number(cells[(c, lv)]['rmse_p50_m'], 100)} [{number(cells[(c, lv)]['rmse_p90_m'], 100)}]"
                            if (c, lv) in cells
                            else "—"
                            for c in spec.controllers
                        ),
                    )
                    for lv in levels
                ],
                right_from=0,
            )
        )
    console.print(
        f"{run.flown} trials flown, {run.skipped} already done, {run.failed} failed; {run.status}; "
        f"results in [bold]{out.resolve()}[/bold]; took {run.wall_time_s:.1f} s"
    )
    return 0
