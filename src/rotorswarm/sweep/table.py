"""A sweep's results table: one Parquet row per trial, with units in the schema's metadata.

While a sweep runs, every finished batch is written atomically as a part file (``parts/*.parquet``);
:func:`consolidate` merges the parts and the table so far into ``trials.parquet`` (atomically), so an
interrupted sweep keeps every finished trial and a rerun reads which trials are done
(:func:`finished_ids`). Each column's unit is in its field metadata (``unit``) and all of them in the
schema metadata (``units``, JSON).
"""

from __future__ import annotations

import json
import uuid
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from rotorswarm.atomic import replace_atomically
from rotorswarm.sweep.batch import METRICS
from rotorswarm.sweep.spec import PARAMETERS, Trial

TABLE = "trials.parquet"
PARTS = "parts"

_TRIAL_COLUMNS: list[tuple[str, pa.DataType, str]] = [
    ("trial_id", pa.string(), ""),
    ("status", pa.string(), ""),
    ("error", pa.string(), ""),
    ("scenario", pa.string(), ""),
    ("controller", pa.string(), ""),
    ("airframe", pa.string(), ""),
    ("duration_s", pa.float64(), "s"),
    ("settle_s", pa.float64(), "s"),
    ("seed", pa.int64(), ""),
    *[(name, pa.float64(), p.unit) for name, p in PARAMETERS.items()],
    *[(name, pa.bool_() if name == "lost" else pa.float64(), unit) for name, (unit, _) in METRICS.items()],
    ("batch_trials", pa.int64(), ""),
]
_SERIES = [("t_s", pa.list_(pa.float64()), "s"), ("error_m", pa.list_(pa.float64()), "m")]


def schema(timeseries: bool = False) -> pa.Schema:
    """The table's schema; units in each field's metadata and, as JSON, in the schema's."""
    cols = _TRIAL_COLUMNS + (_SERIES if timeseries else [])
    fields = [pa.field(n, t, metadata={"unit": u}) for n, t, u in cols]
    units = {n: u for n, _, u in cols}
    meaning = {n: d for n, (_, d) in METRICS.items()} | {n: p.description for n, p in PARAMETERS.items()}
    return pa.schema(fields, metadata={"units": json.dumps(units), "meaning": json.dumps(meaning)})


def rows_for(trials: list[Trial], results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Full rows: each trial's description and parameters with its result (metrics, or its error)."""
    out = []
    for t, r in zip(trials, results):
        row: dict[str, Any] = {
            "trial_id": t.trial_id,
            "scenario": t.scenario,
            "controller": t.controller,
            "airframe": t.airframe,
            "duration_s": t.duration,
            "settle_s": t.settle,
            "seed": t.seed,
            **t.values,
            "batch_trials": len(trials),
        }
        row.update(r)
        out.append(row)
    return out


def _atomic_write(table: pa.Table, path: Path) -> None:
    replace_atomically(path, lambda p: pq.write_table(table, p))


def write_part(out: Path, rows: list[dict[str, Any]], timeseries: bool = False) -> Path:
    """Write one finished batch's rows as a part file (atomically); returns its path."""
    parts = out / PARTS
    parts.mkdir(parents=True, exist_ok=True)
    path = parts / f"part-{uuid.uuid4().hex}.parquet"
    _atomic_write(pa.Table.from_pylist(rows, schema=schema(timeseries)), path)
    return path


def _tables(out: Path) -> list[pa.Table]:
    paths = [out / TABLE] if (out / TABLE).is_file() else []
    paths += sorted((out / PARTS).glob("part-*.parquet")) if (out / PARTS).is_dir() else []
    return [pq.read_table(p) for p in paths]


def read(out: Path) -> pa.Table | None:
    """Every finished trial so far (the table and the parts not yet merged), one row per trial id."""
    tables = _tables(Path(out))
    if not tables:
        return None
    table = pa.concat_tables(tables, promote_options="default")
    ids = table.column("trial_id").to_pylist()
    seen: set[str] = set()
    keep = []
    for i, tid in enumerate(ids):
        if tid not in seen:
            seen.add(tid)
            keep.append(i)
    return table.take(keep)


def finished_ids(out: Path) -> set[str]:
    """The ids of the trials already recorded (ok or failed)."""
    table = read(out)
    return set() if table is None else set(table.column("trial_id").to_pylist())


def consolidate(out: Path, timeseries: bool = False) -> int:
    """Merge the parts into ``trials.parquet`` (atomically), delete them; returns the number of rows."""
    out = Path(out)
    table = read(out)
    if table is None:
        table = schema(timeseries).empty_table()
    table = table.cast(schema(timeseries)) if table.schema.names == schema(timeseries).names else table
    table = table.replace_schema_metadata(schema(timeseries).metadata)
    _atomic_write(table, out / TABLE)
    if (out / PARTS).is_dir():
        for p in (out / PARTS).glob("part-*.parquet"):
            p.unlink()
        (out / PARTS).rmdir()
    return table.num_rows
