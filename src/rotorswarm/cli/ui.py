"""``rotorswarm ui``: the draw-and-fly page (:mod:`rotorswarm.web`)."""

from __future__ import annotations

import argparse

from rotorswarm.cli.render import console


def cmd_ui(args: argparse.Namespace) -> int:
    from rotorswarm.swarm.config import Geofence, SwarmConfig
    from rotorswarm.web.live import LiveFormation, SimFormation, SwarmFormation
    from rotorswarm.web.server import ServerLimits, serve

    if args.host not in ("127.0.0.1", "localhost", "::1"):
        console.print(f"[yellow]warning:[/yellow] serving on {args.host}: anyone who reaches it can fly the swarm")
    live: LiveFormation
    if args.swarm:
        live = SwarmFormation(SwarmConfig.load(args.swarm))
        what = f"the running swarm of {args.swarm}"
    else:
        area = Geofence(tuple(args.area[:3]), tuple(args.area[3:])) if args.area else Geofence()
        live = SimFormation(
            area, args.min_separation, speed=args.speed, airframe=args.airframe, realistic=not args.ideal
        )
        what = f"the in-process simulation ({args.airframe}s, {args.speed:g} × real time)"
    console.print(f"rotorswarm ui: open [bold]http://{args.host}:{args.port}/[/bold] (driving {what}); Ctrl-C stops")
    # Bodies ≤ 1 MiB (413 before parsing), headers within 10 s, idle keep-alive 5 s, 256 connections
    # (docs/web.md, Hardening); the defaults are meant for a page on this machine or a lab network.
    serve(live, args.host, args.port, args.ws_hz, limits=ServerLimits())
    return 0
