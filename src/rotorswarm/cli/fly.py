"""``rotorswarm fly``, ``demo`` and ``list``."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from rotorswarm.cli.render import console, metrics_table, progress_bar, table


def _fly(sc, out: Path | None, args: argparse.Namespace) -> dict:
    """Fly one scenario with the output options of ``args``; the row of its metrics."""
    from rotorswarm.sim.fly import fly_scenario

    with progress_bar(not args.quiet and sc.duration >= 3.0, "{task.fields[simt]}") as prog:
        task = prog.add_task(f"{sc.name} · {sc.controller}", total=sc.duration, simt="")
        flown = fly_scenario(
            sc,
            out,
            not getattr(args, "no_plots", False),
            progress=lambda t: prog.update(task, completed=t, simt=f"{t:6.2f} s"),
            overwrite=args.overwrite,
            csv=getattr(args, "csv", False),
            mcap=not getattr(args, "no_mcap", False),
            formats=tuple(getattr(args, "format", None) or ("png",)),
        )
    row = flown.metrics | ({"_dir": str(out)} if out is not None else {})
    if flown.interrupted:
        console.print(
            f"[yellow]interrupted: results hold everything logged up to t = "
            f"{flown.result.info['sim_time_s']:.2f} s[/yellow]"
        )
        row["_interrupted"] = True
    return row


def _outs(args: argparse.Namespace, names: list[str]) -> list[Path | None]:
    """The results folder of each flight, every one checked before any flies."""
    from rotorswarm.sim.results import check_out

    if args.out is None:
        return [None] * len(names)
    outs = [Path(args.out) / (n if len(names) > 1 else "") for n in names]
    for o in outs:
        check_out(o, args.overwrite)
    return outs


def cmd_fly(args: argparse.Namespace) -> int:
    from rotorswarm.sim.scenario import load_scenario

    sc = load_scenario(args.scenario)
    if args.duration is not None:
        sc.with_duration(args.duration)
    if args.seed is not None:
        sc.with_seed(args.seed)
    # Every combination is checked (built, once) before any of them flies; a flight takes its build.
    runs = [sc.with_controller(name).checked() for name in args.controller] if args.controller else [sc.checked()]
    outs = _outs(args, [s.controller for s in runs])
    rows = []
    for s, out in zip(runs, outs, strict=True):
        rows.append(_fly(s, out, args))
        if rows[-1].get("_interrupted"):
            break
    console.print(metrics_table(rows, f"rotorswarm fly {sc.name}"))
    for r in rows:
        if "_dir" in r:
            console.print(f"[dim]{r['controller']}: results in {r['_dir']}[/dim]")
    return 130 if any(r.get("_interrupted") for r in rows) else 0


def cmd_demo(args: argparse.Namespace) -> int:
    from rotorswarm.sim.scenario import load_scenario

    out = Path(args.out)
    console.print(
        "[bold]rotorswarm demo[/bold]: GeoTrack and PID on a 1 m circle, GeoTrack under the thesis's "
        "chapter 3 mismatch, and a 170° flip recovery"
    )
    t0 = time.perf_counter()
    plan = [("circle", "geotrack"), ("circle", "pid"), ("hover-mismatch", "geotrack"), ("flip", "geotrack")]
    from rotorswarm.sim.results import check_out

    for scen, ctrl in plan:
        check_out(out / f"{scen}-{ctrl}", args.overwrite)
    rows = []
    for scen, ctrl in plan:
        rows.append(_fly(load_scenario(scen).with_controller(ctrl), out / f"{scen}-{ctrl}", args))
        if rows[-1].get("_interrupted"):
            break
    console.print(metrics_table(rows, "rotorswarm demo"))
    if any(r.get("_interrupted") for r in rows):
        return 130
    console.print(
        f"plots and data in [bold]{out.resolve()}[/bold] (PNG plots, timeseries.parquet, run.mcap, "
        f"metrics.json per run); took {time.perf_counter() - t0:.1f} s"
    )
    console.print(
        "next: draw a formation and fly it in the browser: [bold]rotorswarm ui[/bold] (or [bold]make ui[/bold]), "
        "then open [bold]http://127.0.0.1:8765/[/bold]"
    )
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    from rotorswarm.config import load_toml
    from rotorswarm.control import controller_descriptions
    from rotorswarm.experiments import ordered
    from rotorswarm.formation.specs import describe_shapes
    from rotorswarm.sim.scenario import builtin_scenario_dir, list_scenarios
    from rotorswarm.vehicle.airframe import list_airframes, load_airframe

    rows = []
    for name in list_airframes():
        af = load_airframe(name)
        rows.append((name, f"{af.mass:.3f}", af.n_rotors, af.propeller, af.description))
    console.print(table("airframes", ("name", "mass [kg]", "rotors", "propeller", "description"), rows))
    console.print(table("controllers", ("name", "description"), sorted(controller_descriptions().items())))
    shapes = [(d["name"], d.get("description", "")) for d in describe_shapes()]
    console.print(table("formation shapes", ("type", "description"), shapes))
    console.print(
        table(
            "experiments (rotorswarm reproduce)",
            ("name", "section", "what"),
            [(e.name, e.section, e.title) for e in ordered()],
        )
    )
    rows = [(n, str(load_toml(builtin_scenario_dir() / f"{n}.toml").get("description", ""))) for n in list_scenarios()]
    console.print(table(f"scenarios ({builtin_scenario_dir()})", ("name", "description"), rows))
    return 0
