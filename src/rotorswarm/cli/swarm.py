"""``rotorswarm swarm up|down|keys``, ``world``, ``agent`` and ``operator``: the swarm runtime (:mod:`rotorswarm.swarm`)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from rich.markup import escape

from rotorswarm.cli.render import console, table
from rotorswarm.vehicle.airframe import DEFAULT_SWARM_AIRFRAME


def _config(path: str):
    from rotorswarm.swarm.config import SwarmConfig

    return SwarmConfig.load(path)


def shape_spec(args: argparse.Namespace) -> dict[str, Any]:
    """The shape specification of ``--shape NAME --radius R --center X Y [Z] --altitude Z``: a preset of the
    shape registry (:func:`rotorswarm.formation.specs.preset_spec`)."""
    from rotorswarm.formation.specs import preset_spec

    return preset_spec(args.shape, args.center, args.radius, args.altitude)


def add_shape_args(p: argparse.ArgumentParser) -> None:
    from rotorswarm.formation.specs import preset_names

    p.add_argument("--shape", default="circle", help=f"{' | '.join(preset_names())} (default circle)")
    p.add_argument("--radius", type=float, default=1.2, help="radius, or circumradius of a polygon (m)")
    p.add_argument("--center", type=float, nargs="+", default=[0.0, 0.0], metavar="X", help="centre x y [z] (m)")
    p.add_argument("--altitude", type=float, default=1.0, help="altitude of a 2D shape (m)")


def cmd_world(args: argparse.Namespace) -> int:
    cfg = _config(args.config)
    if cfg.firmware:  # the firmware rig's world: the physics, the SITLs, the NatNet stream (swarm/rig.py)
        from rotorswarm.swarm.rig import run_rig

        summary = run_rig(cfg, args.run)
        return 1 if summary.get("interrupted") and args.run is None else 0
    from rotorswarm.swarm.world import run_world

    summary = run_world(cfg, args.run)
    return 1 if summary.get("interrupted") and args.run is None else 0


def cmd_agent(args: argparse.Namespace) -> int:
    from rotorswarm.swarm.agent import run_agent

    return run_agent(_config(args.config), args.id, args.run, vehicle=args.vehicle, bench=args.bench)


def cmd_mocap(args: argparse.Namespace) -> int:
    from rotorswarm.swarm.mocap import run_mocap

    summary = run_mocap(_config(args.config), args.run)
    return 130 if summary.get("interrupted") else 0


def add_security_args(p: argparse.ArgumentParser) -> None:
    """The options of ``swarm keys`` and ``swarm up --security`` (:mod:`rotorswarm.swarm.security`)."""
    p.add_argument("--security", action="store_true", help="up: mutual-TLS links and Zenoh access control")
    p.add_argument("--config", metavar="CFG", help="keys: the swarm's config.json")
    p.add_argument(
        "--out",
        metavar="PATH",
        help="keys: the key folder (default: the config's keys, or keys/ beside it); config: the file (swarm.json)",
    )
    p.add_argument("--days", type=int, default=365, help="keys: days the certificates are valid (default 365)")


def cmd_swarm(args: argparse.Namespace) -> int:
    from rotorswarm.swarm.launch import swarm_down

    if args.action == "down":
        pids = swarm_down(args.run)
        console.print(f"stopped {len(pids)} processes of {args.run}")
        return 0
    if args.action == "keys":
        return _swarm_keys(args)
    if args.action == "config":
        return _swarm_config(args)
    return _swarm_up(args)


def _swarm_keys(args: argparse.Namespace) -> int:
    """``swarm keys --config CFG [--out DIR]``: a CA and one certificate and key per process of the swarm."""
    from rotorswarm.errors import ConfigError
    from rotorswarm.swarm.security import config_hosts, make_swarm_keys

    if not getattr(args, "config", None):
        raise ConfigError("config", "swarm keys needs --config CFG (the swarm's config.json)")
    cfg = _config(args.config)
    out = Path(args.out) if getattr(args, "out", None) else Path(cfg.keys or Path(args.config).parent / "keys")
    files = make_swarm_keys(cfg, out, days=getattr(args, "days", 365))
    rows = [(name, str(path), str(path.with_suffix(".key"))) for name, path in files.items()]
    console.print(table(f"swarm {cfg.name}: keys in {out}", ("process", "certificate", "private key (0600)"), rows))
    hint = "" if cfg.security else f' Set "security": true and "keys": "{out}" in the config to use them.'
    console.print(
        f"hosts in the certificates: {', '.join(config_hosts(cfg))}. Each machine needs ca.pem and its own "
        f"<process>.pem and .key; ca.key stays here (docs/swarm-security.md).{hint}",
        markup=False,
    )
    return 0


def _build_config(args: argparse.Namespace, base: int, security: bool, keys: str = "", **extra: Any):
    """The SwarmConfig the ``swarm up``/``swarm config`` options describe."""
    from rotorswarm.formation.case import grid_start
    from rotorswarm.swarm.config import SwarmConfig
    from rotorswarm.swarm.launch import number_along_shape

    spec = shape_spec(args)
    start = grid_start(args.agents, args.altitude, seed=args.seed)
    if getattr(args, "firmware", None):  # the firmware rig (swarm/rig.py): its vehicles, links and mocap
        from rotorswarm.swarm.rig import rig_fields

        airframe = args.airframe if args.airframe != DEFAULT_SWARM_AIRFRAME else "quadroxl"
        rig = rig_fields(args.agents, base, airframe)
        extra = {**{k: v for k, v in rig.items() if k not in ("airframe", "lockstep", "command_mode")}, **extra}
        start[:, 2] = 0.0  # on the ground: the agents arm and take off
        args = argparse.Namespace(**{**vars(args), "airframe": airframe, "lockstep": True, "command_mode": "attitude"})
    return SwarmConfig(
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
        security=security,
        keys=keys,
        command_mode=args.command_mode,
        transport=args.transport,
        **extra,
    )


def _swarm_config(args: argparse.Namespace) -> int:
    """``swarm config --hosts world=IP 0=IP 1=IP … --out FILE``: a configuration for processes on several
    machines (each process's endpoint on its host; world on ``--base-port``, agent i on ``base + 1 + i``)."""
    from rotorswarm.errors import ConfigError

    hosts: dict[str, str] = {}
    for item in args.hosts or []:
        who, sep, host = item.partition("=")
        if not sep or not host or (who != "world" and not who.isdigit()):
            raise ConfigError("hosts", f"each entry is world=HOST or I=HOST (an agent id), got {item!r}")
        hosts[who] = host
    missing = [w for w in ["world", *map(str, range(args.agents))] if w not in hosts]
    if missing:
        raise ConfigError("hosts", f"no host for {', '.join(missing)} (give world=HOST and I=HOST for each agent)")
    extra = set(hosts) - {"world", *map(str, range(args.agents))}
    if extra:
        raise ConfigError("hosts", f"{', '.join(sorted(extra))}: not a process of a swarm of {args.agents}")
    base = args.base_port or 7500
    security = bool(getattr(args, "security", False))
    scheme = "tls" if security else "tcp"
    ports = {"world": base, **{str(i): base + 1 + i for i in range(args.agents)}}
    endpoints = {w: f"{scheme}/{hosts[w]}:{ports[w]}" for w in ports}
    keys = "keys" if security else ""
    cfg = _build_config(args, base, security, keys=keys, endpoints=endpoints)
    out = Path(args.out or "swarm.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    cfg.save(out)
    rows = [
        (w, endpoints[w], f"rotorswarm {'world' if w == 'world' else 'agent --id ' + w} --config {out.name}")
        for w in ports
    ]
    console.print(table(f"swarm {cfg.name}: {out}", ("process", "endpoint", "start it with"), rows))
    note = f" Then `rotorswarm swarm keys --config {out}` and copy each machine its keys." if security else ""
    console.print(
        f"Copy {out} to every machine; each process needs its port open ({scheme}"
        f"{' and udp' if cfg.transport == 'tcp+udp' else ''}).{note}",
        markup=False,
    )
    return 0


def _swarm_up(args: argparse.Namespace) -> int:
    from rich.progress import BarColumn, Progress, TextColumn

    from rotorswarm.swarm.launch import SwarmProcesses, exit_code, free_base_port, run_outcome

    # The firmware rig needs, after the world's and the agents' ports, its own and one MSP port per vehicle.
    base = args.base_port or free_base_port(2 * args.agents + 3 if getattr(args, "firmware", None) else args.agents)
    run = Path(args.run)
    security = bool(getattr(args, "security", False))
    cfg = _build_config(args, base, security, keys=str((run / "keys").resolve()) if security else "")
    if security:  # a fresh CA and certificates for this run (swarm/security.py)
        from rotorswarm.swarm.security import make_swarm_keys

        make_swarm_keys(cfg, cfg.keys)
    swarm = SwarmProcesses(cfg, run)
    swarm.start()
    console.print(
        f"swarm [bold]{cfg.name}[/bold]: world + {cfg.n} agents on {cfg.host} ports {base}–{base + cfg.n}"
        f"{' (mutual TLS, access control; keys in ' + escape(cfg.keys) + ')' if cfg.security else ''}; "
        f"logs in {run / 'logs'}; stop with Ctrl-C or `rotorswarm swarm down --run {run}`"
    )
    t0 = time.monotonic()
    interrupted = False
    try:
        with Progress(
            TextColumn("[bold]flying"), BarColumn(), TextColumn("{task.fields[procs]}"), console=console, transient=True
        ) as prog:
            task = prog.add_task("fly", total=cfg.duration, procs="")
            while swarm.wait_world(0.25) is None:
                prog.update(task, completed=min(time.monotonic() - t0, cfg.duration), procs=f"{len(swarm.alive())} up")
        if not swarm.wait_agents_landed():  # a world that died leaves its agents to land themselves
            console.print("[yellow]agents still running after the world ended: stopping them[/yellow]")
    except KeyboardInterrupt:
        interrupted = True
        console.print("[yellow]interrupted: stopping every process[/yellow]")
    codes = swarm.stop()
    res = swarm.results()
    rows = []
    for name, code in codes.items():
        r = res.get(name, {})
        age = r.get("neighbour_age_ms") or {}
        rows.append(
            (
                name,
                code,
                r.get("mode", ""),
                f"{r.get('missed_fraction', 0) * 100:.2f} %" if "missed_fraction" in r else "",
                f"{age.get('p50', float('nan')):.1f} / {age.get('p99', float('nan')):.1f}" if age else "",
                sum(r.get("rejected", {}).values()) if r.get("rejected") is not None else "",
            )
        )
    cols = ("process", "exit", "mode", "missed deadlines", "neighbour age p50/p99 [ms]", "rejected")
    console.print(
        table(f"swarm {cfg.name}: {cfg.n} agents, {'lock-step' if cfg.lockstep else 'real time'}", cols, rows)
    )
    world = res.get("world", {})
    labels = (
        ("shape_error_m", "shape error [m]"),
        ("balance_error", "balance error"),
        ("min_separation_m", "min separation [m]"),
    )
    formation = [(label, f"{world[key]:.4f}") for key, label in labels if isinstance(world.get(key), (int, float))]
    if formation:
        console.print(table("formation at the end", ("quantity", "value"), formation))
    if world.get("interrupted"):
        console.print("[yellow]the run was stopped before its end[/yellow]")
    outcome = run_outcome(cfg, world, None if interrupted else codes)
    for code, line in outcome:
        console.print(f"[red]problem ({code}):[/red] {escape(line)}")
    return exit_code(outcome, interrupted)  # stopped by `swarm down`: the run is not judged, and that is no error


def cmd_operator(args: argparse.Namespace) -> int:
    from rotorswarm.swarm.operator import Operator, next_command_seq, parse_command, shape_command

    cfg = _config(args.config)
    seq = args.seq if args.seq is not None else next_command_seq()
    cmd: dict[str, Any] | None = None
    if args.action == "shape":
        cmd = shape_command(seq, shape_spec(args), args.altitude)
        parse_command(json.dumps(cmd), cfg)  # refused here, with the reason, before it is sent
    elif args.action in ("land", "kill"):  # kill: every agent disarms its vehicle now (motors off)
        cmd = {"v": 1, "seq": seq, "type": args.action, "stamp": time.time()}
    op = Operator(cfg)
    try:
        if cmd is not None:
            time.sleep(0.5)  # let the links come up
            op.send(cmd, check=False)
            console.print(f"sent: {json.dumps(cmd)}", markup=False)
        op.wait_for(lambda o: len(o.status) >= cfg.n + (0 if cmd else 1), args.wait)
        time.sleep(0.3)
        rows = [
            (who, st.get("mode", ""), f"{st.get('t', 0):.2f}", st.get("neighbours"), st.get("command"))
            for who, st in sorted(op.status.items())
        ]
        console.print(table(f"swarm {cfg.name}: status", ("who", "mode", "t [s]", "neighbours", "last command"), rows))
        for ev in op.events:
            console.print(f"{ev.get('who')}: {ev.get('event')} — {ev.get('reason')}", markup=False)
    finally:
        op.close()
    return 0
