"""The ``rotorswarm`` command line: parse, call the library, render the rows it returns.

One module per family of commands: :mod:`.fly` (fly, demo, list), :mod:`.reproduce`, :mod:`.swarm`
(swarm, world, agent, operator) and :mod:`.ui`; :mod:`.render` draws the tables and progress bars.
"""

from __future__ import annotations

import argparse
import signal
import sys

from rich.markup import escape

from rotorswarm.cli.fly import cmd_demo, cmd_fly, cmd_list
from rotorswarm.cli.render import console
from rotorswarm.cli.reproduce import cmd_reproduce
from rotorswarm.cli.swarm import (
    add_security_args,
    add_shape_args,
    cmd_agent,
    cmd_mocap,
    cmd_operator,
    cmd_swarm,
    cmd_world,
)
from rotorswarm.cli.sweep import add_sweep_parser
from rotorswarm.cli.ui import cmd_ui
from rotorswarm.errors import ConfigError
from rotorswarm.swarm.outcome import EXIT_CODES


def build_parser() -> argparse.ArgumentParser:
    """The parser of every command (plugins must be loaded first: their names appear in the help)."""
    from rotorswarm.control import CONTROLLERS
    from rotorswarm.experiments import groups, names, ordered
    from rotorswarm.sim.plots import FORMATS
    from rotorswarm.vehicle.airframe import DEFAULT_SWARM_AIRFRAME, list_airframes

    p = argparse.ArgumentParser(
        prog="rotorswarm",
        description="Robust nonlinear control and simulation of "
        "multirotor UAVs (thesis: Onboard Robust Nonlinear Control for Multiple "
        "Multirotor UAVs).",
    )
    p.add_argument(
        "--plugin",
        action="append",
        default=[],
        metavar="MODULE",
        help="import a plugin first (a module name or a .py file) that registers controllers, shapes or "
        "experiments; repeatable; also read from $ROTORSWARM_PLUGINS",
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
        help="controller to fly (repeat to compare several; one of "
        + ", ".join(CONTROLLERS)
        + "); default: the scenario's",
    )
    f.add_argument(
        "--out",
        metavar="DIR",
        help="results folder: timeseries.parquet, run.mcap, metrics.json, scenario.json, plots, COMPLETE "
        "(refused if not empty, unless --overwrite)",
    )
    f.add_argument("--overwrite", action="store_true", help="replace a non-empty results folder")
    f.add_argument("--duration", type=float, metavar="S", help="override the scenario duration (s)")
    f.add_argument("--seed", type=int, help="override the scenario's random seed")
    f.add_argument("--no-plots", action="store_true", help="skip the plots")
    f.add_argument("--format", action="append", choices=FORMATS, help="plot file format (repeatable; default png)")
    f.add_argument("--csv", action="store_true", help="also write timeseries.csv")
    f.add_argument("--no-mcap", action="store_true", help="skip run.mcap (the Foxglove log)")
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
        description="Reproduce a thesis experiment and compare it with the thesis's numbers: "
        + "; ".join(f"{e.name} ({e.section}) {e.title}" for e in ordered())
        + "; or a group: "
        + ", ".join(f"{g} ({' + '.join(m)})" for g, m in groups().items())
        + ".",
    )
    r.add_argument("name", help=" | ".join(names()))
    r.add_argument("--out", required=True, metavar="DIR", help="results folder")
    r.add_argument("--quick", action="store_true", help="fewer and shorter trials (a smoke run)")
    r.add_argument("--jobs", type=int, metavar="N", help="worker processes (default: one per core)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=cmd_reproduce)
    add_sweep_parser(sub)
    d = sub.add_parser(
        "demo",
        help="fly the showcase and print where its plots are",
        description="Fly a short showcase and write plots.",
    )
    d.add_argument("--out", default="results/demo", metavar="DIR", help="results folder (default results/demo)")
    d.add_argument("--overwrite", action="store_true", help="replace the showcase's earlier results")
    d.add_argument("--quiet", action="store_true", help="no progress bars")
    d.set_defaults(func=cmd_demo)
    sw = sub.add_parser(
        "swarm",
        help="start (up) or stop (down) a world and N agent processes over Zenoh; make its keys (keys) or a multi-host config (config)",
        description="swarm up: write the swarm's config, start the world and one process per agent, fly, "
        "print a summary; Ctrl-C stops every process. swarm down: stop the processes of a run. "
        "swarm keys: make a swarm CA and one certificate per process (docs/swarm-security.md). "
        "swarm config --hosts world=IP 0=IP …: write a config for processes on several machines.",
        epilog="exit status of swarm up (the most serious outcome; docs/swarm.md): "
        + "; ".join(f"{code} {what}" for code, what in EXIT_CODES.items()),
    )
    sw.add_argument("action", choices=["up", "down", "keys", "config"])
    sw.add_argument("--hosts", nargs="+", metavar="WHO=HOST", help="config: world=HOST and I=HOST for every agent")
    sw.add_argument(
        "--command-mode",
        choices=["rotor_speeds", "attitude"],
        default="rotor_speeds",
        help="what agents send their vehicles: rotor speeds (the thesis) or attitude setpoints (default rotor_speeds)",
    )
    sw.add_argument(
        "--transport",
        choices=["tcp", "tcp+udp"],
        default="tcp",
        help="tcp+udp: the control streams on UDP (default tcp)",
    )
    sw.add_argument("--run", default="runs/swarm", metavar="DIR", help="run folder: config, logs, results")
    sw.add_argument("--agents", type=int, default=6, help="number of UAVs (default 6)")
    add_shape_args(sw)
    add_security_args(sw)
    sw.add_argument("--duration", type=float, default=30.0, help="flight time (s)")
    sw.add_argument("--lockstep", action="store_true", help="world waits for every agent each step (repeatable)")
    sw.add_argument(
        "--firmware",
        choices=["betaflight"],
        help="up: the firmware rig: each vehicle flown by its own Betaflight SITL in lock-step, the poses from the "
        "rig's motion-capture stream (`rotorswarm mocap`), the agents on --vehicle betaflight (docs/fleet.md); "
        "needs `make sitl`; a '+' quadrotor (default airframe quadroxl)",
    )
    sw.add_argument("--loss", type=float, default=0.0, help="injected loss between agents (0..1)")
    sw.add_argument("--delay", type=float, nargs=2, default=[0.0, 0.0], metavar=("MIN", "MAX"), help="delay (s)")
    sw.add_argument("--seed", type=int, default=0)
    sw.add_argument("--name", default="swarm", help="swarm name (the key prefix)")
    sw.add_argument(
        "--airframe",
        default=DEFAULT_SWARM_AIRFRAME,
        help=f"one of {', '.join(list_airframes())} (default {DEFAULT_SWARM_AIRFRAME})",
    )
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
    a.add_argument(
        "--vehicle",
        metavar="KIND:ADDRESS",
        help="this UAV's flight controller: sim (the world's, default), betaflight:tcp:HOST:PORT or "
        "betaflight:/dev/ttyACM0[:BAUD] (MSP), mavlink:udpin:HOST:PORT (PX4/ArduPilot offboard); "
        "default: the config's vehicles",
    )
    a.add_argument(
        "--bench",
        action="store_true",
        help="bench mode: connect and read telemetry, never arm or spin a motor; every message that would "
        "have gone out is logged (<run>/agent-I.bench.jsonl)",
    )
    a.set_defaults(func=cmd_agent)
    m = sub.add_parser(
        "mocap",
        help="the motion-capture ground process of a swarm of real vehicles",
        description="Read the lab's motion-capture system (the config's mocap: OptiTrack, Vicon, Qualisys, "
        "VRPN, through the motioncapture library), call the roll, start the run and publish each agent's "
        "pose as its sensor sample, in the world's place.",
    )
    m.add_argument("--config", required=True, help="the swarm's config.json")
    m.add_argument("--run", metavar="DIR", help="run folder for logs and mocap.json")
    m.set_defaults(func=cmd_mocap)
    o = sub.add_parser(
        "operator",
        help="send formation commands to a swarm and read its status",
        description="operator shape: fly a new shape; operator land; operator kill (every vehicle disarms "
        "at once); operator status.",
    )
    o.add_argument("action", choices=["shape", "land", "kill", "status"])
    o.add_argument("--config", required=True, help="the swarm's config.json")
    add_shape_args(o)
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
    ui.add_argument(
        "--airframe",
        default=DEFAULT_SWARM_AIRFRAME,
        help=f"a built-in airframe ({', '.join(list_airframes())}) or an airframe file (default {DEFAULT_SWARM_AIRFRAME})",
    )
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


def _plugins(argv: list[str] | None) -> list[str]:
    """The ``--plugin`` options of ``argv``, read before the full parser is built."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--plugin", action="append", default=[])
    return pre.parse_known_args(argv)[0].plugin


def main(argv: list[str] | None = None) -> int:
    from rotorswarm.plugins import load_plugins

    try:
        load_plugins(_plugins(argv))
    except ConfigError as exc:
        console.print(f"[red]error:[/red] {escape(str(exc))}", highlight=False, soft_wrap=True)
        return 2
    args = build_parser().parse_args(argv)
    # SIGTERM behaves like Ctrl-C: the runner stops and keeps what it logged.
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        console.print(f"[red]error:[/red] {escape(str(exc))}", highlight=False, soft_wrap=True)
        return 2
    except KeyboardInterrupt:
        console.print("[yellow]interrupted[/yellow]")
        return 130


if __name__ == "__main__":
    sys.exit(main())
