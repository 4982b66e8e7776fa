"""``rotorswarm reproduce``: run an experiment of the thesis (:mod:`rotorswarm.experiments`)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from rotorswarm.cli.render import console, progress_bar, table


def cmd_reproduce(args: argparse.Namespace) -> int:
    from rotorswarm.experiments import members, reproduce, summary_rows

    members(args.name)  # an unknown name is refused before anything runs
    out = Path(args.out)
    t0 = time.perf_counter()
    with progress_bar(not args.quiet, "{task.completed}/{task.total} flights") as prog:

        def progress(name: str):
            task = prog.add_task(f"reproduce {name}", total=None)
            return lambda done, total: prog.update(task, completed=done, total=total)

        results = reproduce(args.name, out, quick=args.quick, jobs=args.jobs, progress=progress)
    title = f"rotorswarm reproduce {args.name}" + (" --quick" if args.quick else "")
    console.print(table(title, ("experiment", "quantity", "rotorswarm", "thesis"), summary_rows(results)))
    console.print(
        f"results in [bold]{out.resolve()}[/bold] (metrics.json and figures); took {time.perf_counter() - t0:.1f} s"
    )
    return 0
