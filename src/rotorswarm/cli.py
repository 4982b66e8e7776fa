"""The ``rotorswarm`` command line: fly scenarios, list what is available, run the showcase."""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from rotorswarm.errors import ConfigError

console = Console(width=None if sys.stdout.isatty() else 140)

SUMMARY_KEYS = (
    ("rmse_m", "RMSE [cm]", 100.0),
    ("waypoint_rmse_m", "waypoint RMSE [cm]", 100.0),
    ("max_error_m", "max error [cm]", 100.0),
    ("steady_tilt_deg", "steady tilt [deg]", 1.0),
    ("max_tilt_deg", "max tilt [deg]", 1.0),
    ("saturation_fraction", "saturated [%]", 100.0),
    ("realtime_factor", "x real time", 1.0),
)


def _fly_one(scenario, out: Path | None, plots: bool, quiet: bool) -> dict[str, Any]:
    from rotorswarm.sim.metrics import summarize
    from rotorswarm.sim.results import write_results
    from rotorswarm.sim.scenario import build_simulation

    sim = build_simulation(scenario)
    duration = scenario.duration
    show = not quiet and duration >= 3.0
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.fields[simt]}"),
        TimeRemainingColumn(),
        console=console,
        disable=not show,
        transient=True,
    ) as prog:
        task = prog.add_task(f"{scenario.name} · {scenario.controller}", total=duration, simt="")
        result = sim.run(duration, progress=lambda t: prog.update(task, completed=t, simt=f"{t:6.2f} s"))
    metrics = summarize(result, settle_s=scenario.metrics.get("settle_s", 1.0))
    metrics.update({"scenario": scenario.name, "controller": scenario.controller})
    if out is not None:
        paths = write_results(
            result,
            metrics,
            scenario.table | {"controller": scenario.controller},
            out,
            plots,
            title=f"{scenario.name} — {scenario.controller}",
        )
        metrics["_paths"] = {k: str(v) for k, v in paths.items()}
    if result.info["interrupted"]:
        console.print(
            f"[yellow]interrupted: results hold everything logged up to t = {result.info['sim_time_s']:.2f} s[/yellow]"
        )
    return metrics


def summary_table(rows: list[dict[str, Any]], title: str = "summary") -> Table:
    table = Table(title=title)
    table.add_column("scenario")
    table.add_column("controller")
    for _, label, _ in SUMMARY_KEYS:
        table.add_column(label, justify="right")
    for r in rows:
        cells = []
        for key, _, scale in SUMMARY_KEYS:
            v = r.get(key)
            cells.append("—" if v is None or v != v else f"{v * scale:.2f}")
        table.add_row(r["scenario"], r["controller"], *cells)
    return table


def cmd_fly(args: argparse.Namespace) -> int:
    from rotorswarm.sim.scenario import load_scenario

    sc = load_scenario(args.scenario)
    controllers = args.controller or [sc.controller]
    if args.duration is not None:
        if not args.duration > 0:
            raise ConfigError("--duration", f"must be > 0, got {args.duration}")
        sc.duration = args.duration
    if args.seed is not None:
        sc.seed = args.seed
    rows = []
    for name in controllers:
        s = sc.with_controller(name)
        # Validate the whole combination before flying any of it.
        from rotorswarm.sim.scenario import build_simulation

        build_simulation(s)
        out = None
        if args.out is not None:
            out = Path(args.out) / name if len(controllers) > 1 else Path(args.out)
        rows.append(_fly_one(s, out, not args.no_plots, args.quiet))
    console.print(summary_table(rows, f"rotorswarm fly {sc.name}"))
    for r in rows:
        if "_paths" in r:
            console.print(f"[dim]{r['controller']}: results in {Path(r['_paths']['metrics']).parent}[/dim]")
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    from rotorswarm.control import CONTROLLER_DESCRIPTIONS
    from rotorswarm.sim.scenario import builtin_scenario_dir, list_scenarios
    from rotorswarm.vehicle.airframe import list_airframes, load_airframe

    t = Table(title="airframes")
    for c in ("name", "mass [kg]", "rotors", "propeller", "description"):
        t.add_column(c)
    for name in list_airframes():
        af = load_airframe(name)
        t.add_row(name, f"{af.mass:.3f}", str(af.n_rotors), af.propeller, af.description)
    console.print(t)
    t = Table(title="controllers")
    t.add_column("name")
    t.add_column("description")
    for name, desc in sorted(CONTROLLER_DESCRIPTIONS.items()):
        t.add_row(name, desc)
    console.print(t)
    t = Table(title=f"scenarios ({builtin_scenario_dir()})")
    t.add_column("name")
    t.add_column("description")
    from rotorswarm.config import load_toml

    for name in list_scenarios():
        data = load_toml(builtin_scenario_dir() / f"{name}.toml")
        t.add_row(name, str(data.get("description", "")))
    console.print(t)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from rotorswarm.sim.scenario import load_scenario

    out = Path(args.out)
    rows = []
    console.print(
        "[bold]rotorswarm demo[/bold]: GeoTrack and PID on a 1 m circle, GeoTrack under the thesis's "
        "chapter 3 mismatch, and a 170° flip recovery"
    )
    t0 = time.perf_counter()
    plan = [("circle", "geotrack"), ("circle", "pid"), ("hover-mismatch", "geotrack"), ("flip", "geotrack")]
    for scen, ctrl in plan:
        sc = load_scenario(scen).with_controller(ctrl)
        rows.append(_fly_one(sc, out / f"{scen}-{ctrl}", True, args.quiet))
    console.print(summary_table(rows, "rotorswarm demo"))
    console.print(
        f"plots and data in [bold]{out.resolve()}[/bold] (position.png, path3d.png, attitude.png, "
        f"timeseries.csv, metrics.json per run); took {time.perf_counter() - t0:.1f} s"
    )
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from rotorswarm.sim.experiments import CHAPTER3, EXPERIMENTS, chapter3_summary, reproduce

    names = list(CHAPTER3) if args.name == "chapter3" else [args.name]
    if args.name != "chapter3" and args.name not in EXPERIMENTS:
        raise ConfigError(
            "experiment", f"unknown experiment {args.name!r}; available: {', '.join([*EXPERIMENTS, 'chapter3'])}"
        )
    out = Path(args.out)
    t0 = time.perf_counter()
    results = {}
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} flights"),
        TimeRemainingColumn(),
        console=console,
        disable=args.quiet,
        transient=True,
    ) as prog:
        for name in names:
            task = prog.add_task(f"reproduce {name}", total=None)

            def progress(done: int, total: int, task=task) -> None:
                prog.update(task, completed=done, total=total)

            sub = out / name if args.name == "chapter3" else out
            results[name] = reproduce(name, sub, quick=args.quick, jobs=args.jobs, progress=progress)
    summary = chapter3_summary(results)
    if args.name == "chapter3":
        (out / "summary.md").write_text(summary)
    table = Table(title=f"rotorswarm reproduce {args.name}" + (" --quick" if args.quick else ""))
    for col in ("experiment", "quantity", "rotorswarm", "thesis"):
        table.add_column(col)
    for line in summary.splitlines()[4:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 4:
            table.add_row(*(escape(c) for c in cells))
    console.print(table)
    console.print(
        f"results in [bold]{out.resolve()}[/bold] (metrics.json and figures); took {time.perf_counter() - t0:.1f} s"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rotorswarm",
        description="Robust nonlinear control and simulation of "
        "multirotor UAVs (thesis: Onboard Robust Nonlinear Control for Multiple "
        "Multirotor UAVs).",
    )
    sub = p.add_subparsers(dest="command", required=True)
    f = sub.add_parser(
        "fly",
        help="fly a scenario and write its results",
        description="Fly a built-in scenario (by name) or a scenario file (by path).",
    )
    f.add_argument("scenario", help="built-in scenario name or path to a .toml scenario file")
    f.add_argument(
        "--controller",
        action="append",
        metavar="NAME",
        help="controller to fly (repeat to compare several); default: the scenario's",
    )
    f.add_argument("--out", metavar="DIR", help="results folder (timeseries.csv, metrics.json, plots)")
    f.add_argument("--duration", type=float, metavar="S", help="override the scenario duration (s)")
    f.add_argument("--seed", type=int, help="override the scenario's random seed")
    f.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    f.add_argument("--quiet", action="store_true", help="no progress bar")
    f.set_defaults(func=cmd_fly)
    ls = sub.add_parser(
        "list",
        help="list airframes, controllers and scenarios",
        description="List the built-in airframes, controllers and scenarios.",
    )
    ls.set_defaults(func=cmd_list)
    r = sub.add_parser(
        "reproduce",
        help="reproduce an experiment of the thesis",
        description="Reproduce a thesis experiment: observer, waypoint, eight, gusts, or chapter3 "
        "(all four and a summary table beside the thesis's numbers).",
    )
    r.add_argument("name", help="observer | waypoint | eight | gusts | chapter3 | mpc-square | obstacles | formations")
    r.add_argument("--out", required=True, metavar="DIR", help="results folder")
    r.add_argument("--quick", action="store_true", help="fewer and shorter trials (a smoke run)")
    r.add_argument("--jobs", type=int, metavar="N", help="worker processes (default: one per core)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=cmd_reproduce)
    d = sub.add_parser(
        "demo",
        help="fly the showcase and print where its plots are",
        description="Fly a short showcase and write plots.",
    )
    d.add_argument("--out", default="results/demo", metavar="DIR", help="results folder (default results/demo)")
    d.add_argument("--quiet", action="store_true", help="no progress bars")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # SIGTERM behaves like Ctrl-C: the runner stops and keeps what it logged.
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        console.print(f"[red]error:[/red] {exc}")
        return 2
    except KeyboardInterrupt:
        console.print("[yellow]interrupted[/yellow]")
        return 130


if __name__ == "__main__":
    sys.exit(main())
