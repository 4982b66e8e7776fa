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
    from rotorswarm.control import controller_descriptions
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
    for name, desc in sorted(controller_descriptions().items()):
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
    console.print(
        "next: draw a formation and fly it in the browser: [bold]rotorswarm ui[/bold] (or [bold]make ui[/bold]), "
        "then open [bold]http://127.0.0.1:8765/[/bold]"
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


def _swarm_config(path: str):
    from rotorswarm.swarm.config import SwarmConfig

    return SwarmConfig.load(path)


def cmd_world(args: argparse.Namespace) -> int:
    from rotorswarm.swarm.world import run_world

    summary = run_world(_swarm_config(args.config), args.run)
    return 1 if summary.get("interrupted") and args.run is None else 0


def cmd_agent(args: argparse.Namespace) -> int:
    from rotorswarm.swarm.agent import run_agent

    return run_agent(_swarm_config(args.config), args.id, args.run)


def _shape_spec(args: argparse.Namespace) -> dict[str, Any]:
    if args.shape == "circle":
        return {"type": "circle", "center": list(args.center[:2]), "radius": args.radius}
    if args.shape == "sphere":
        c = list(args.center) if len(args.center) == 3 else [*args.center[:2], args.altitude]
        return {"type": "sphere", "center": c, "radius": args.radius}
    if args.shape in ("triangle", "square", "hexagon"):
        import numpy as np

        k = {"triangle": 3, "square": 4, "hexagon": 6}[args.shape]
        a = np.pi / 2 + 2 * np.pi * np.arange(k) / k + (np.pi / 4 if k == 4 else 0.0)
        v = np.column_stack([args.center[0] + args.radius * np.cos(a), args.center[1] + args.radius * np.sin(a)])
        return {"type": "polygon", "vertices": v.round(6).tolist()}
    raise ConfigError("shape", f"unknown shape {args.shape!r}")


def cmd_swarm(args: argparse.Namespace) -> int:
    from rotorswarm.swarm.launch import swarm_down

    if args.action == "down":
        pids = swarm_down(args.run)
        console.print(f"stopped {len(pids)} processes of {args.run}")
        return 0
    return _swarm_up(args)


def _swarm_up(args: argparse.Namespace) -> int:
    import numpy as np

    from rotorswarm.swarm.config import SwarmConfig
    from rotorswarm.swarm.launch import SwarmProcesses, default_start, free_base_port, number_along_shape

    spec = _shape_spec(args)
    start = default_start(args.agents, args.altitude, seed=args.seed)
    base = args.base_port or free_base_port(args.agents)
    cfg = SwarmConfig(
        n=args.agents,
        shape=spec,
        altitude=args.altitude,
        start=number_along_shape(spec, start).tolist(),
        name=args.name,
        base_port=base,
        lockstep=args.lockstep,
        duration=args.duration,
        loss=args.loss,
        delay=tuple(args.delay),
        seed=args.seed,
        airframe=args.airframe,
    )
    run = Path(args.run)
    swarm = SwarmProcesses(cfg, run)
    swarm.start()
    console.print(
        f"swarm [bold]{cfg.name}[/bold]: world + {cfg.n} agents on {cfg.host} ports {base}–{base + cfg.n}; "
        f"logs in {run / 'logs'}; stop with Ctrl-C or `rotorswarm swarm down --run {run}`"
    )
    t0 = time.monotonic()
    try:
        with Progress(
            TextColumn("[bold]flying"), BarColumn(), TextColumn("{task.fields[procs]}"), console=console, transient=True
        ) as prog:
            task = prog.add_task("fly", total=cfg.duration, procs="")
            while swarm.wait_world(0.25) is None:
                prog.update(task, completed=min(time.monotonic() - t0, cfg.duration), procs=f"{len(swarm.alive())} up")
    except KeyboardInterrupt:
        console.print("[yellow]interrupted: stopping every process[/yellow]")
    codes = swarm.stop()
    res = swarm.results()
    world = res.get("world", {})
    table = Table(title=f"swarm {cfg.name}: {cfg.n} agents, {'lock-step' if cfg.lockstep else 'real time'}")
    for col in ("process", "exit", "mode", "missed deadlines", "neighbour age p50/p99 [ms]", "rejected"):
        table.add_column(col)
    for name, code in codes.items():
        r = res.get(name, {})
        age = r.get("neighbour_age_ms") or {}
        table.add_row(
            name,
            str(code),
            str(r.get("mode", "")),
            f"{r.get('missed_fraction', 0) * 100:.2f} %" if "missed_fraction" in r else "",
            f"{age.get('p50', float('nan')):.1f} / {age.get('p99', float('nan')):.1f}" if age else "",
            str(sum(r.get("rejected", {}).values())) if r.get("rejected") is not None else "",
        )
    console.print(table)
    for key in ("shape_error_m", "balance_error", "min_separation_m"):
        if key in world:
            console.print(f"{key}: {np.round(world[key], 4)}")
    return 0


def cmd_operator(args: argparse.Namespace) -> int:
    import json

    from rotorswarm.swarm.operator import Operator, parse_command, shape_command

    cfg = _swarm_config(args.config)
    if args.action == "shape":
        cmd = shape_command(args.seq if args.seq is not None else int(time.time()), _shape_spec(args), args.altitude)
        parse_command(json.dumps(cmd), cfg)  # refused here, with the reason, before it is sent
    elif args.action == "land":
        cmd = {"v": 1, "seq": args.seq if args.seq is not None else int(time.time()), "type": "land"}
    else:
        cmd = None
    op = Operator(cfg)
    try:
        if cmd is not None:
            time.sleep(0.5)  # let the links come up
            op.send(cmd, check=False)
            console.print(f"sent: {json.dumps(cmd)}")
        op.wait_for(lambda o: len(o.status) >= cfg.n + (0 if cmd else 1), args.wait)
        time.sleep(0.3)
        table = Table(title=f"swarm {cfg.name}: status")
        for col in ("who", "mode", "t [s]", "neighbours", "last command"):
            table.add_column(col)
        for who, st in sorted(op.status.items()):
            table.add_row(
                who, str(st.get("mode", "")), f"{st.get('t', 0):.2f}", str(st.get("neighbours")), str(st.get("command"))
            )
        console.print(table)
        for ev in op.events:
            console.print(f"{ev.get('who')}: {ev.get('event')} — {escape(str(ev.get('reason')))}")
    finally:
        op.close()
    return 0


def _shape_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--shape", default="circle", help="circle | triangle | square | hexagon | sphere (default circle)")
    p.add_argument("--radius", type=float, default=1.2, help="radius, or circumradius of a polygon (m)")
    p.add_argument("--center", type=float, nargs="+", default=[0.0, 0.0], metavar="X", help="centre x y [z] (m)")
    p.add_argument("--altitude", type=float, default=1.0, help="altitude of a 2D shape (m)")


def cmd_ui(args: argparse.Namespace) -> int:
    from rotorswarm.swarm.config import Geofence
    from rotorswarm.web.live import SimFormation, SwarmFormation
    from rotorswarm.web.server import serve

    if args.host not in ("127.0.0.1", "localhost", "::1"):
        console.print(f"[yellow]warning:[/yellow] serving on {args.host}: anyone who reaches it can fly the swarm")
    if args.swarm:
        live = SwarmFormation(_swarm_config(args.swarm))
        what = f"the running swarm of {args.swarm}"
    else:
        area = Geofence(tuple(args.area[:3]), tuple(args.area[3:])) if args.area else Geofence()
        live = SimFormation(
            area, args.min_separation, speed=args.speed, airframe=args.airframe, realistic=not args.ideal
        )
        what = f"the in-process simulation ({args.airframe}s, {args.speed:g} × real time)"
    console.print(f"rotorswarm ui: open [bold]http://{args.host}:{args.port}/[/bold] (driving {what}); Ctrl-C stops")
    serve(live, args.host, args.port, args.ws_hz)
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
    sw = sub.add_parser(
        "swarm",
        help="start (up) or stop (down) a world and N agent processes over Zenoh",
        description="swarm up: write the swarm's config, start the world and one process per agent, fly, "
        "print a summary; Ctrl-C stops every process. swarm down: stop the processes of a run.",
    )
    sw.add_argument("action", choices=["up", "down"])
    sw.add_argument("--run", default="runs/swarm", metavar="DIR", help="run folder: config, logs, results")
    sw.add_argument("--agents", type=int, default=6, help="number of UAVs (default 6)")
    _shape_args(sw)
    sw.add_argument("--duration", type=float, default=30.0, help="flight time (s)")
    sw.add_argument("--lockstep", action="store_true", help="world waits for every agent each step (repeatable)")
    sw.add_argument("--loss", type=float, default=0.0, help="injected loss between agents (0..1)")
    sw.add_argument("--delay", type=float, nargs=2, default=[0.0, 0.0], metavar=("MIN", "MAX"), help="delay (s)")
    sw.add_argument("--seed", type=int, default=0)
    sw.add_argument("--name", default="swarm", help="swarm name (the key prefix)")
    sw.add_argument("--airframe", default="hexarotor")
    sw.add_argument("--base-port", type=int, help="first port (default: a free range)")
    sw.set_defaults(func=cmd_swarm)
    w = sub.add_parser("world", help="the simulator process of a swarm", description="Run the world of a swarm.")
    w.add_argument("--config", required=True, help="the swarm's config.json")
    w.add_argument("--run", metavar="DIR", help="run folder for logs and results")
    w.set_defaults(func=cmd_world)
    a = sub.add_parser("agent", help="one UAV's onboard process", description="Run agent --id I of a swarm.")
    a.add_argument("--id", type=int, required=True, help="agent id (0..n-1, numbered along the shape)")
    a.add_argument("--config", required=True, help="the swarm's config.json")
    a.add_argument("--run", metavar="DIR", help="run folder for logs and results")
    a.set_defaults(func=cmd_agent)
    o = sub.add_parser(
        "operator",
        help="send formation commands to a swarm and read its status",
        description="operator shape: fly a new shape; operator land; operator status.",
    )
    o.add_argument("action", choices=["shape", "land", "status"])
    o.add_argument("--config", required=True, help="the swarm's config.json")
    _shape_args(o)
    o.add_argument("--seq", type=int, help="command sequence number (default: the time)")
    o.add_argument("--wait", type=float, default=2.0, help="seconds to collect status reports")
    o.set_defaults(func=cmd_operator)
    ui = sub.add_parser(
        "ui",
        help="the draw-and-fly web page: draw a shape, fly it, watch the swarm",
        description="Serve the draw-and-fly page: draw the formation's shape, start, watch the UAVs live, change "
        "the shape in flight. Drives the in-process formation simulation, or a running swarm with --swarm.",
    )
    ui.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1, this machine only)")
    ui.add_argument("--port", type=int, default=8765, help="port (default 8765)")
    ui.add_argument("--swarm", metavar="CONFIG", help="drive the running swarm of this config.json (swarm up)")
    ui.add_argument("--speed", type=float, default=1.0, help="simulation speed, × real time (default 1)")
    ui.add_argument("--airframe", default="hexarotor", help="hexarotor (the thesis's) or quadrotor")
    ui.add_argument("--ideal", action="store_true", help="perfect state instead of motion capture, IMU, estimator")
    ui.add_argument(
        "--area",
        type=float,
        nargs=6,
        metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
        help="simulation: the flight area's corners (m; default -5 -5 0.2 5 5 4)",
    )
    ui.add_argument("--min-separation", type=float, default=0.6, help="simulation: between UAVs (m, default 0.6)")
    ui.add_argument("--ws-hz", type=float, default=30.0, help="live updates per second (default 30)")
    ui.set_defaults(func=cmd_ui)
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
