"""``rotorswarm reproduce``: run an experiment of the thesis (:mod:`rotorswarm.experiments`).

Its trials fly on the sweep engine's workers and are kept in ``OUT/trials`` as they finish
(:func:`~rotorswarm.experiments.flights.kept_trials`): Ctrl-C or SIGTERM exits 130 keeping them, and the
same command again flies only the trials still missing. A complete run removes them.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

from rotorswarm.cli.render import console, progress_bar, table


def cmd_reproduce(args: argparse.Namespace) -> int:
    from rotorswarm.experiments import members, reproduce, summary_rows
    from rotorswarm.experiments.flights import kept_trials

    members(args.name)  # an unknown name is refused before anything runs
    out = Path(args.out)
    t0 = time.perf_counter()
    with progress_bar(not args.quiet, "{task.completed}/{task.total} flights") as prog:

        def progress(name: str):
            task = prog.add_task(f"reproduce {name}", total=None)
            return lambda done, total: prog.update(task, completed=done, total=total)

        # Finished trials are kept in out/trials: an interrupted run keeps them and a rerun resumes.
        with kept_trials(out / "trials"):
            results = reproduce(args.name, out, quick=args.quick, jobs=args.jobs, progress=progress)
    shutil.rmtree(out / "trials", ignore_errors=True)  # complete: the kept trials are no longer needed
    title = f"rotorswarm reproduce {args.name}" + (" --quick" if args.quick else "")
    console.print(table(title, ("experiment", "quantity", "rotorswarm", "thesis"), summary_rows(results)))
    console.print(
        f"results in [bold]{out.resolve()}[/bold] (metrics.json and figures); took {time.perf_counter() - t0:.1f} s"
    )
    return 0
