"""The sweep engine: trials grouped into batches, batches flown by local worker processes or a Ray
cluster, finished batches written as they come, interrupts and failures kept apart.

* Batches (:func:`batches`): trials with the same :func:`~rotorswarm.sweep.batch.batch_key`, in chunks of
  at most ``batch_size`` (and no more than an equal share per worker, so every worker gets a batch).
* Workers: the calling process (``jobs=1``), local worker processes (``jobs > 1``,
  :func:`~rotorswarm.sweep.pool.run_unordered`: the workers ignore SIGINT, the engine stops them), or Ray (``ray="auto"`` or an
  address; one task per batch, scheduled by Ray).
* Resumable: each finished batch is a part file (:mod:`rotorswarm.sweep.table`); a rerun into the same
  folder skips every trial already recorded. SIGINT or SIGTERM (a ``KeyboardInterrupt``) stops the
  workers, merges what finished into ``trials.parquet``, marks the sweep ``partial`` in ``sweep.json``
  and re-raises; a complete sweep gets ``status = "complete"`` and a ``COMPLETE`` marker.
* A failing trial is recorded with its error (:func:`~rotorswarm.sweep.batch.fly_rows`) and the sweep
  goes on.
"""

from __future__ import annotations

import json
import math
import os
import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

from rotorswarm.atomic import write_json_atomically
from rotorswarm.errors import ConfigError
from rotorswarm.sweep import table as tbl
from rotorswarm.sweep.batch import batch_key, batchable, fly_rows
from rotorswarm.sweep.pool import run_unordered
from rotorswarm.sweep.spec import SweepSpec, Trial

STATUS = "sweep.json"
COMPLETE = "COMPLETE"


@dataclass(frozen=True)
class SweepRun:
    """What one call of :func:`run_sweep` did.

    Parameters
    ----------
    out : Path
        The results folder.
    total : int
        Trials in the sweep.
    skipped : int
        Trials found finished from an earlier run.
    flown : int
        Trials flown by this run (ok or failed).
    failed : int
        Trials recorded as failed, in the whole table.
    status : str
        ``"complete"`` or ``"partial"``.
    wall_time_s : float
        This run's wall time.
    """

    out: Path
    total: int
    skipped: int
    flown: int
    failed: int
    status: str
    wall_time_s: float


def batches(trials: list[Trial], batch_size: int, workers: int = 1) -> list[list[Trial]]:
    """Trials grouped by structure, in chunks of at most ``batch_size``, split so ``workers`` all get work."""
    groups: dict[tuple, list[Trial]] = {}
    alone: list[list[Trial]] = []
    plannable: dict[tuple, bool] = {}
    for t in trials:
        key = batch_key(t)
        if key not in plannable:
            plannable[key] = batchable(t)
        if plannable[key]:
            groups.setdefault(key, []).append(t)
        else:
            alone.append([t])
    out = []
    for group in groups.values():
        size = max(1, min(batch_size, math.ceil(len(group) / max(workers, 1))))
        out.extend(group[i : i + size] for i in range(0, len(group), size))
    return out + alone


def _fly_batch(batch: list[Trial], timeseries: bool) -> list[dict[str, Any]]:
    return tbl.rows_for(batch, fly_rows(batch, timeseries))


def _local(work: list[list[Trial]], jobs: int, timeseries: bool) -> Iterator[list[dict[str, Any]]]:
    for _, rows in run_unordered(partial(_fly_batch, timeseries=timeseries), work, jobs):
        yield rows


def check_ray_address(address: str) -> None:
    """Refuse an address with no Ray cluster listening (a one-line error naming it), before anything runs."""
    if address == "auto":
        return
    host, _, port = address.rpartition(":")
    host = host.removeprefix("ray://")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=3.0):
            pass
    except (OSError, ValueError) as exc:
        raise ConfigError("--ray", f"no Ray cluster reachable at {address!r} ({exc})") from None


def connect_ray(address: str) -> Any:
    """``ray.init`` on the cluster at ``address`` (``"auto"``: the one running here); a ConfigError if none."""
    check_ray_address(address)
    try:
        import ray
    except ImportError:
        raise ConfigError("--ray", "Ray is not installed: pip install 'rotorswarm[ray]'") from None

    local = address.removeprefix("ray://").rpartition(":")[0] in ("127.0.0.1", "localhost")
    extra = {"_node_ip_address": "127.0.0.1"} if local else {}
    try:
        ray.init(address=address, log_to_driver=False, configure_logging=False, **extra)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise ConfigError("--ray", f"cannot connect to a Ray cluster at {address!r}: {exc}") from None
    return ray


def _ray(work: list[list[Trial]], timeseries: bool) -> Iterator[list[dict[str, Any]]]:
    import ray

    remote = ray.remote(num_cpus=1, max_retries=0)(_fly_batch)
    refs = [remote.remote(b, timeseries) for b in work]
    try:
        while refs:
            done, refs = ray.wait(refs, num_returns=1)
            yield ray.get(done[0])
    finally:
        for r in refs:
            ray.cancel(r, force=True)
        ray.shutdown()


def _write_status(out: Path, spec: SweepSpec, status: str, counts: dict[str, Any]) -> None:
    data = {"name": spec.name, "status": status, **counts, "spec": _spec_json(spec)}
    write_json_atomically(out / STATUS, data)


def _spec_json(spec: SweepSpec) -> dict[str, Any]:
    return json.loads(json.dumps(asdict(spec), default=list))


def _check_out(out: Path, spec: SweepSpec) -> None:
    if out.exists() and not out.is_dir():
        raise ConfigError("--out", f"{out} is a file, not a results folder")
    if out.is_dir() and any(out.iterdir()):
        status = out / STATUS
        if not status.is_file():
            raise ConfigError("--out", f"{out} is not empty and holds no sweep; choose another folder")
        old = json.loads(status.read_text()).get("spec", {})
        new = _spec_json(spec)
        free = ("source", "batch_size", "max_trials", "description")  # how it runs, not what it flies
        if {k: v for k, v in old.items() if k not in free} != {k: v for k, v in new.items() if k not in free}:
            raise ConfigError("--out", f"{out} holds another sweep (a different spec); choose another folder")


def run_sweep(
    spec: SweepSpec,
    out: str | Path,
    jobs: int | None = None,
    ray: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> SweepRun:
    """Fly a sweep into ``out`` (resuming a sweep there), batch by batch; see the module docstring.

    Parameters
    ----------
    spec : SweepSpec
        The sweep (:func:`~rotorswarm.sweep.spec.load_sweep`).
    out : str or Path
        The results folder: ``trials.parquet``, ``sweep.json`` (status), ``COMPLETE`` when complete.
    jobs : int, optional
        Local worker processes (default: one per core); ignored with ``ray``.
    ray : str, optional
        Run on the Ray cluster at this address (``"auto"``: the one running on this machine).
    progress : callable, optional
        ``progress(done, total)`` after each finished batch (trials, including earlier runs').

    Returns
    -------
    SweepRun

    Raises
    ------
    KeyboardInterrupt
        On SIGINT/SIGTERM, after the finished trials are written and the sweep is marked partial.
    """
    out = Path(out)
    t0 = time.perf_counter()
    _check_out(out, spec)
    jobs = jobs or os.cpu_count() or 1
    if jobs < 1:
        raise ConfigError("--jobs", f"must be >= 1, got {jobs}")
    trials = spec.trials()
    done_ids = tbl.finished_ids(out) if out.is_dir() else set()
    todo = [t for t in trials if t.trial_id not in done_ids]
    skipped = len(trials) - len(todo)
    work = batches(todo, spec.batch_size, 1 if ray else jobs)
    if ray:
        connect_ray(ray)  # an unreachable address is refused before the folder is written
        results = _ray(work, spec.timeseries)
    else:
        results = _local(work, jobs, spec.timeseries)
    out.mkdir(parents=True, exist_ok=True)
    (out / COMPLETE).unlink(missing_ok=True)
    counts = {"total": len(trials), "skipped": skipped}
    _write_status(out, spec, "partial", counts | {"finished": skipped})
    flown = 0
    if progress:
        progress(skipped, len(trials))
    status = "partial"
    try:
        for rows in results:
            tbl.write_part(out, rows, spec.timeseries)
            flown += len(rows)
            if progress:
                progress(skipped + flown, len(trials))
        status = "complete"
    finally:
        results.close()  # stops the workers (and cancels Ray's tasks) on an interrupt
        if ray:
            import ray as ray_module

            ray_module.shutdown()
        n = tbl.consolidate(out, spec.timeseries)
        failed = _failed(out)
        wall = time.perf_counter() - t0
        final = status if n >= len(trials) else "partial"
        _write_status(
            out,
            spec,
            final,
            counts | {"finished": n, "flown": flown, "failed": failed, "wall_time_s": wall},
        )
        if final == "complete":
            (out / COMPLETE).write_text("")
    return SweepRun(out, len(trials), skipped, flown, failed, final, wall)


def _failed(out: Path) -> int:
    table = tbl.read(out)
    if table is None:
        return 0
    return sum(1 for s in table.column("status").to_pylist() if s != "ok")
