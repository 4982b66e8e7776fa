"""Local worker processes for many independent flights: results as they finish, stopped on an interrupt.

The one process pool of the package: the sweep engine (:mod:`rotorswarm.sweep.engine`) and the thesis's
experiments (:func:`rotorswarm.experiments.flights.run_flights`, hence ``rotorswarm reproduce``) fly
their trials through :func:`run_unordered`. The workers ignore SIGINT (Ctrl-C reaches the whole
process group), so only the calling process sees the interrupt; when the caller stops reading (an
interrupt, an error, or the end), the pending tasks are cancelled and the workers terminated, and every
result already handed out stays with the caller.
"""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any, TypeVar

T = TypeVar("T")


def _ignore_interrupts() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def run_unordered(fn: Callable[[T], Any], items: Sequence[T], jobs: int) -> Iterator[tuple[int, Any]]:
    """``(index, fn(items[index]))`` as each finishes, on ``jobs`` worker processes (1: in this process).

    Parameters
    ----------
    fn : callable
        A picklable function of one item.
    items : sequence
        The work.
    jobs : int
        Worker processes; 1 (or a single item) runs in the calling process, in order.

    Yields
    ------
    tuple of (int, object)
        The item's index and its result. An exception of ``fn`` is raised here.
    """
    if jobs <= 1 or len(items) <= 1:
        for i, item in enumerate(items):
            yield i, fn(item)
        return
    ex = ProcessPoolExecutor(max_workers=min(jobs, len(items)), initializer=_ignore_interrupts)
    try:
        index: dict[Future, int] = {ex.submit(fn, item): i for i, item in enumerate(items)}
        pending = set(index)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in sorted(done, key=index.__getitem__):
                yield index[f], f.result()
    finally:
        procs = list((getattr(ex, "_processes", None) or {}).values())
        ex.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=5)
