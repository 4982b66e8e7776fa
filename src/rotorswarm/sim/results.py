"""Writing a run to a results folder.

A results folder holds

- ``timeseries.parquet``: the log, one column per signal (``position_x``, ``position_x_0`` … for several
  vehicles; see :func:`timeseries_columns`), each column's ``unit`` and ``description`` in its Arrow field
  metadata (units in :data:`UNITS`, SI, angles in rad), the run's ``rotorswarm`` version and info in the
  file's key-value metadata (key ``rotorswarm``, JSON);
- ``timeseries.csv``: the same columns, only on request (``csv=True``);
- ``run.mcap``: JSON messages with Foxglove schemas, for Foxglove Studio (see :func:`write_mcap`);
- ``metrics.json``: the metrics, the run's ``info``, ``"interrupted"``, and the completion marker
  ``"complete": true`` with the list of ``files`` written;
- ``scenario.json``: what was flown, self-contained: the airframe by value (its TOML table, see
  :func:`airframe_table`), so :func:`scenario_from_results` rebuilds it without the original files;
- the plots (``position.png``, ``path3d.png``, ``attitude.png``);
- ``COMPLETE``: written last, once everything else is in place.

The folder is written into a hidden sibling (``.NAME.partial-…``) and renamed into place at the end, so a
folder named ``out`` is always whole; a process killed while writing leaves only the hidden sibling, which
has no ``COMPLETE`` marker. A non-empty ``out`` is refused unless ``overwrite=True``, which replaces it
as a whole (no stale plots). Ctrl-C (or a SIGTERM turned into ``KeyboardInterrupt``) while the data files
are written is held until they are; during the plots it stops the plotting; either way the folder is
finished with what it holds, marked ``"interrupted": true``, and the ``KeyboardInterrupt`` is raised again.
"""

from __future__ import annotations

import contextlib
import csv as _csv
import json
import math
import os
import secrets
import shutil
import signal
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm._version import __version__
from rotorswarm.errors import ConfigError
from rotorswarm.sim.runner import SimResult
from rotorswarm.vehicle.airframe import Airframe

_AXES = ("x", "y", "z")

# The unit and description of each logged signal (the log's keys), defined once: SI, angles in rad.
# (metrics.json keeps its units in its keys: ``_m``, ``_deg``, ``_s``.)
UNITS: dict[str, tuple[str, str]] = {
    "t": ("s", "simulated time"),
    "position": ("m", "true position, world frame"),
    "velocity": ("m/s", "true velocity, world frame"),
    "euler": ("rad", "true attitude as Z-Y-X Euler angles (roll, pitch, yaw)"),
    "angular_velocity": ("rad/s", "true angular velocity, body frame"),
    "tilt": ("rad", "angle between the body z axis and the world z axis"),
    "ref_position": ("m", "reference position given to the controller"),
    "ref_velocity": ("m/s", "reference velocity given to the controller"),
    "est_position": ("m", "estimated position"),
    "est_velocity": ("m/s", "estimated velocity"),
    "thrust_cmd": ("N", "commanded collective thrust"),
    "torque_cmd": ("N m", "commanded torque, body frame"),
    "rotor_cmd": ("rad/s", "commanded rotor speed"),
    "rotor_speed": ("rad/s", "actual rotor speed"),
    "f_ext": ("N", "external force, world frame"),
    "tau_ext": ("N m", "external torque, body frame"),
    "wind": ("m/s", "wind velocity, world frame"),
    "efficiency": ("1", "battery/rotor efficiency factor"),
    "target_position": ("m", "target position the user gave (waypoint or path)"),
    "acceleration": ("m/s^2", "true acceleration, world frame"),
    "angular_acceleration": ("rad/s^2", "true angular acceleration, body frame"),
    "wrench_sent": ("N, N m", "wrench of the rotor speeds sent: thrust (N), then torque x, y, z (N m)"),
}
_WRENCH_UNITS = ("N", "N m", "N m", "N m")


def column_unit(key: str, j: int | None = None) -> tuple[str, str]:
    """Unit and description of the column ``j`` (or the only column) of the logged signal ``key``."""
    if key == "wrench_sent" and j is not None and j < 4:
        return _WRENCH_UNITS[j], UNITS[key][1]
    if key in UNITS:
        return UNITS[key]
    if key.startswith("ctrl_"):
        return "", f"controller telemetry {key[5:]!r} (unit not declared by the controller)"
    return "", ""


def _columns(result: SimResult) -> list[tuple[str, np.ndarray, str, str]]:
    """(name, values, unit, description) of each column of the log."""
    log = result.log
    t = log["t"]
    n = log["position"].shape[1]
    cols = [("t", t, *column_unit("t"))]
    for key, arr in log.items():
        if key == "t":
            continue
        for v in range(n):
            suffix = f"_{v}" if n > 1 else ""
            desc_v = f" (vehicle {v})" if n > 1 else ""
            sub = arr[:, v]
            if sub.ndim > 2:
                sub = sub.reshape(len(t), -1)
            if sub.ndim == 1:
                unit, desc = column_unit(key)
                cols.append((f"{key}{suffix}", sub, unit, desc + desc_v))
            else:
                width = sub.shape[1]
                labels = _AXES if width == 3 and key not in ("euler",) else [str(i) for i in range(width)]
                if key == "euler":
                    labels = ["roll", "pitch", "yaw"]
                for j in range(width):
                    unit, desc = column_unit(key, j)
                    cols.append((f"{key}_{labels[j]}{suffix}", sub[:, j], unit, desc + desc_v))
    return cols


def timeseries_columns(result: SimResult) -> tuple[list[str], np.ndarray]:
    """Flatten the log into named columns (vehicle index as a suffix when there are several)."""
    cols = _columns(result)
    names = [c[0] for c in cols]
    return names, np.column_stack([c[1] for c in cols]) if cols else np.zeros((0, 0))


def _run_metadata(result: SimResult, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    n = int(result.log["position"].shape[1])
    return _jsonable({"version": __version__, "vehicles": n, "info": result.info, **(extra or {})})


def write_parquet(result: SimResult, path: Path, metadata: dict[str, Any] | None = None) -> None:
    """The log as Parquet: one float64 column per signal, ``unit``/``description`` in each field's metadata,
    ``rotorswarm`` (JSON: version, vehicles, info, and ``metadata``) in the file's metadata."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = _columns(result)
    fields = [
        pa.field(name, pa.float64(), metadata={"unit": unit, "description": desc}) for name, _, unit, desc in cols
    ]
    schema = pa.schema(fields, metadata={"rotorswarm": json.dumps(_run_metadata(result, metadata), allow_nan=False)})
    table = pa.Table.from_arrays([pa.array(np.asarray(c[1], dtype=float)) for c in cols], schema=schema)
    # Byte-stream split (no dictionary) compresses float signals best: about half the size of the CSV.
    pq.write_table(table, path, compression="zstd", use_dictionary=False, use_byte_stream_split=True)


def write_csv(result: SimResult, path: Path) -> None:
    """The log as CSV (header of column names, ``%.9g`` values), written in one block."""
    names, data = timeseries_columns(result)
    with open(path, "w", newline="") as fh:
        _csv.writer(fh).writerow(names)
        if data.size:
            np.savetxt(fh, data, fmt="%.9g", delimiter=",")


# -- MCAP with Foxglove schemas -----------------------------------------------------------------------

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
}
_VEC3 = {
    "type": "object",
    "title": "foxglove.Vector3",
    "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
}
_QUAT = {
    "type": "object",
    "title": "foxglove.Quaternion",
    "properties": {k: {"type": "number"} for k in ("x", "y", "z", "w")},
}
_POSE = {"type": "object", "title": "foxglove.Pose", "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = {"type": "object", "title": "foxglove.Color", "properties": {k: {"type": "number"} for k in "rgba"}}
_POINT3 = {
    "type": "object",
    "title": "foxglove.Point3",
    "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
}


def _obj(title: str, props: dict[str, Any]) -> dict[str, Any]:
    return {"type": "object", "title": title, "properties": props}


def _arr(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


_CUBE = _obj("foxglove.CubePrimitive", {"pose": _POSE, "size": _VEC3, "color": _COLOR})
_SPHERE = _obj("foxglove.SpherePrimitive", {"pose": _POSE, "size": _VEC3, "color": _COLOR})
_CYLINDER = _obj(
    "foxglove.CylinderPrimitive",
    {
        "pose": _POSE,
        "size": _VEC3,
        "bottom_scale": {"type": "number"},
        "top_scale": {"type": "number"},
        "color": _COLOR,
    },
)
_LINE = _obj(
    "foxglove.LinePrimitive",
    {
        "type": {
            "type": "integer",
            "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST",
            "oneOf": [{"const": 0, "title": "LINE_STRIP"}, {"const": 1, "title": "LINE_LOOP"}, {"const": 2}],
        },
        "pose": _POSE,
        "thickness": {"type": "number"},
        "scale_invariant": {"type": "boolean"},
        "points": _arr(_POINT3),
        "color": _COLOR,
        "colors": _arr(_COLOR),
        "indices": _arr({"type": "integer", "minimum": 0}),
    },
)
_ENTITY = _obj(
    "foxglove.SceneEntity",
    {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "id": {"type": "string"},
        "lifetime": {**_TIME, "title": "duration"},
        "frame_locked": {"type": "boolean"},
        "metadata": _arr(_obj("foxglove.KeyValuePair", {"key": {"type": "string"}, "value": {"type": "string"}})),
        "arrows": _arr({"type": "object"}),
        "cubes": _arr(_CUBE),
        "spheres": _arr(_SPHERE),
        "cylinders": _arr(_CYLINDER),
        "lines": _arr(_LINE),
        "triangles": _arr({"type": "object"}),
        "texts": _arr({"type": "object"}),
        "models": _arr({"type": "object"}),
    },
)

FOXGLOVE_SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.FrameTransform": _obj(
        "foxglove.FrameTransform",
        {
            "timestamp": _TIME,
            "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"},
            "translation": _VEC3,
            "rotation": _QUAT,
        },
    ),
    "foxglove.PosesInFrame": _obj(
        "foxglove.PosesInFrame", {"timestamp": _TIME, "frame_id": {"type": "string"}, "poses": _arr(_POSE)}
    ),
    "foxglove.SceneUpdate": _obj(
        "foxglove.SceneUpdate",
        {
            "deletions": _arr(
                _obj(
                    "foxglove.SceneEntityDeletion",
                    {"timestamp": _TIME, "type": {"type": "integer"}, "id": {"type": "string"}},
                )
            ),
            "entities": _arr(_ENTITY),
        },
    ),
}
"""The JSON schemas (``encoding="jsonschema"``) of the Foxglove messages in ``run.mcap``."""

MCAP_TOPICS = {
    "/tf": "foxglove.FrameTransform",  # one per vehicle and log sample: world -> uav<i>
    "/poses": "foxglove.PosesInFrame",  # one per log sample: every vehicle's pose in "world"
    "/scene": "foxglove.SceneUpdate",  # once, at the first sample: obstacles and the formation's shape
}


def euler_to_quaternion(euler: np.ndarray) -> np.ndarray:
    """Z-Y-X Euler angles ``(..., 3)`` (roll, pitch, yaw; rad) to quaternions ``(..., 4)`` as (x, y, z, w)."""
    e = np.asarray(euler, float) / 2.0
    cr, sr = np.cos(e[..., 0]), np.sin(e[..., 0])
    cp, sp = np.cos(e[..., 1]), np.sin(e[..., 1])
    cy, sy = np.cos(e[..., 2]), np.sin(e[..., 2])
    return np.stack(
        [
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy,
        ],
        axis=-1,
    )


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _pose(p, q=(0.0, 0.0, 0.0, 1.0)) -> dict[str, Any]:
    return {
        "position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
        "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
    }


def _entity(ns: int, eid: str, **prims: list[dict[str, Any]]) -> dict[str, Any]:
    ent: dict[str, Any] = {
        "timestamp": _stamp(ns),
        "frame_id": "world",
        "id": eid,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
    }
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        ent[kind] = prims.get(kind, [])
    return ent


_OBSTACLE_COLOR = {"r": 0.8, "g": 0.3, "b": 0.2, "a": 0.6}
_SHAPE_COLOR = {"r": 0.1, "g": 0.5, "b": 0.9, "a": 1.0}


def scene_entities(ns: int, obstacles: Any = None, shape: Any = None, altitude: float | None = None) -> list[dict]:
    """SceneEntity dicts: each obstacle (boxes and cylinders standing on the floor, as in
    :mod:`rotorswarm.mpc.obstacles`) and the formation's shape (a closed curve as a line strip, at
    ``altitude`` when it is planar; a sphere as a sphere)."""
    ents = []
    if obstacles is not None:
        for i, b in enumerate(getattr(obstacles, "boxes", ())):
            cube = {
                "pose": _pose((b.center[0], b.center[1], b.height / 2)),
                "size": {"x": float(b.size[0]), "y": float(b.size[1]), "z": float(b.height)},
                "color": _OBSTACLE_COLOR,
            }
            ents.append(_entity(ns, f"box{i}", cubes=[cube]))
        for i, c in enumerate(getattr(obstacles, "cylinders", ())):
            cyl = {
                "pose": _pose((c.center[0], c.center[1], c.height / 2)),
                "size": {"x": 2 * float(c.radius), "y": 2 * float(c.radius), "z": float(c.height)},
                "bottom_scale": 1.0,
                "top_scale": 1.0,
                "color": _OBSTACLE_COLOR,
            }
            ents.append(_entity(ns, f"cylinder{i}", cylinders=[cyl]))
    if shape is not None:
        inner = getattr(shape, "shape", shape)  # a MovingShape: the shape it moves (at its start)
        pts = getattr(inner, "points", None)
        if pts is not None:
            pts = np.array(pts, float)
            if altitude is not None:
                pts[:, 2] = altitude
            pts = np.vstack([pts, pts[:1]])  # closed: back to the first point
            line = {
                "type": 0,
                "pose": _pose((0.0, 0.0, 0.0)),
                "thickness": 0.02,
                "scale_invariant": False,
                "points": [{"x": float(x), "y": float(y), "z": float(z)} for x, y, z in pts],
                "color": _SHAPE_COLOR,
                "colors": [],
                "indices": [],
            }
            ents.append(_entity(ns, "shape", lines=[line]))
        elif hasattr(inner, "radius") and hasattr(inner, "center"):
            d = 2 * float(inner.radius)
            sph = {
                "pose": _pose(inner.center),
                "size": {"x": d, "y": d, "z": d},
                "color": {**_SHAPE_COLOR, "a": 0.25},
            }
            ents.append(_entity(ns, "shape", spheres=[sph]))
    return ents


def write_mcap(
    result: SimResult, path: Path, obstacles: Any = None, shape: Any = None, altitude: float | None = None
) -> dict[str, int]:
    """``run.mcap``: JSON-encoded channels with the Foxglove schemas of :data:`FOXGLOVE_SCHEMAS` on the
    topics of :data:`MCAP_TOPICS`. Log and publish times are the simulated time in ns from 0. Returns the
    message count per topic."""
    from mcap.writer import Writer

    log = result.log
    t = log["t"]
    ns = np.round(np.asarray(t, float) * 1e9).astype(np.int64)
    quat = euler_to_quaternion(log["euler"])
    pos = log["position"]
    counts = dict.fromkeys(MCAP_TOPICS, 0)
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="rotorswarm")
        ids = {}
        for topic, name in MCAP_TOPICS.items():
            if topic == "/scene" and obstacles is None and shape is None:
                continue
            sid = w.register_schema(name, "jsonschema", json.dumps(FOXGLOVE_SCHEMAS[name]).encode())
            ids[topic] = w.register_channel(topic, "json", sid)

        def put(topic: str, k: int, data: str) -> None:
            counts[topic] += 1
            w.add_message(ids[topic], int(ns[k]), data.encode(), int(ns[k]), sequence=counts[topic])

        # The messages are formatted directly (json.dumps of the same dicts is 3x slower for big swarms);
        # every value is finite (the runner stops on a non-finite state), so repr() is valid JSON.
        rows = np.concatenate([pos, quat], axis=-1).tolist()
        for k in range(len(t)):
            stamp = json.dumps(_stamp(int(ns[k])))
            if k == 0 and "/scene" in ids:
                ents = scene_entities(int(ns[k]), obstacles, shape, altitude)
                put("/scene", k, json.dumps({"deletions": [], "entities": ents}, allow_nan=False))
            poses = []
            for v, (x, y, z, qx, qy, qz, qw) in enumerate(rows[k]):
                tr = f'{{"x":{x!r},"y":{y!r},"z":{z!r}}}'
                rot = f'{{"x":{qx!r},"y":{qy!r},"z":{qz!r},"w":{qw!r}}}'
                poses.append(f'{{"position":{tr},"orientation":{rot}}}')
                put(
                    "/tf",
                    k,
                    f'{{"timestamp":{stamp},"parent_frame_id":"world","child_frame_id":"uav{v}",'
                    f'"translation":{tr},"rotation":{rot}}}',
                )
            put("/poses", k, f'{{"timestamp":{stamp},"frame_id":"world","poses":[{",".join(poses)}]}}')
        w.finish()
    return {k: v for k, v in counts.items() if k in ids}


# -- JSON, scenario -----------------------------------------------------------------------------------


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json(obj: Any, path: Path) -> None:
    path.write_text(json.dumps(_jsonable(obj), indent=2, allow_nan=False) + "\n")


def airframe_table(af: Airframe) -> dict[str, Any]:
    """The airframe by value: its TOML table (the fields of ``vehicle/airframes/*.toml``), which
    :func:`rotorswarm.vehicle.airframe.airframe_from_table` reads back to the same airframe."""
    r0 = af.rotors[0]
    return _jsonable(
        {
            "name": af.name,
            "description": af.description,
            "mass_kg": float(af.mass),
            "inertia_kg_m2": np.asarray(af.inertia, float).tolist(),
            "propeller": {"name": af.propeller, "c_T": float(r0.c_T), "c_Q": float(r0.c_Q)},
            "motor": {
                "omega_min_rad_s": float(af.motor.omega_min),
                "omega_max_rad_s": float(af.motor.omega_max),
                "time_constant_s": float(af.motor.time_constant),
            },
            "drag": {
                "linear_N_s_per_m": np.asarray(af.drag_linear, float).tolist(),
                "quadratic_N_s2_per_m2": float(af.drag_quadratic),
            },
            "rotors": [
                {
                    "angle_deg": float(r.angle_deg),
                    "arm_m": float(r.arm_m),
                    "spin": int(r.spin),
                    "height_m": float(r.height_m),
                    "c_T": float(r.c_T),
                    "c_Q": float(r.c_Q),
                }
                for r in af.rotors
            ],
        }
    )


def scenario_table(sc: Any) -> dict[str, Any]:
    """What a :class:`~rotorswarm.sim.scenario.Scenario` flew, self-contained: its table with the airframe
    by value (:func:`airframe_table`) and the controller it was flown by."""
    table = dict(sc.table)
    table["airframe"] = airframe_table(sc.airframe)
    table["controller"] = sc.controller
    if sc.controller_params or "controller_params" in table:
        table["controller_params"] = dict(sc.controller_params)
    return table


def scenario_from_results(data: dict[str, Any] | str | Path, source: str | None = None) -> Any:
    """The :class:`~rotorswarm.sim.scenario.Scenario` of a results folder's ``scenario.json`` (a path to it
    or its folder, or its parsed table), with the airframe it holds by value."""
    from rotorswarm.sim.scenario import scenario_from_table

    if not isinstance(data, dict):
        p = Path(data)
        p = p / "scenario.json" if p.is_dir() else p
        source = source or str(p)
        data = json.loads(p.read_text())
    return scenario_from_table(data, source)


# -- the results folder -------------------------------------------------------------------------------

COMPLETE = "COMPLETE"


def check_out(out: Path, overwrite: bool = False) -> None:
    """Refuse ``out`` if it is a file, or a non-empty folder without ``overwrite``."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError("out", f"{out} is a file, not a results folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise ConfigError("out", f"{out} is not empty; choose another folder or pass --overwrite to replace it")


@contextlib.contextmanager
def _held_interrupts() -> Iterator[list[int]]:
    """Hold SIGINT (and SIGTERM, if Python handles it) until the block ends; yields the signals received."""
    got: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield got
        return
    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        handler = signal.getsignal(sig)
        if callable(handler):
            old[sig] = handler
            signal.signal(sig, lambda signum, frame: got.append(signum))
    try:
        yield got
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def write_results(
    result: SimResult,
    metrics: dict[str, Any],
    scenario_table: dict[str, Any],
    out: Path,
    plots: bool = True,
    title: str = "",
    *,
    overwrite: bool = False,
    csv: bool = False,
    mcap: bool = True,
    formats: tuple[str, ...] = ("png",),
    obstacles: Any = None,
    shape: Any = None,
    altitude: float | None = None,
) -> dict[str, Path]:
    """Write everything about one run to the results folder ``out`` (see the module docstring) and return
    the paths written. ``scenario_table`` should hold the airframe by value (:func:`scenario_table`);
    ``obstacles`` (an :class:`~rotorswarm.mpc.obstacles.ObstacleMap`) and ``shape`` (a formation's
    :class:`~rotorswarm.formation.shapes.Shape`, at ``altitude`` if planar) go into ``run.mcap``."""
    out = Path(out)
    check_out(out, overwrite)
    plot = _plotter(formats, obstacles, shape) if plots else None
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}-{secrets.token_hex(3)}"
    tmp.mkdir()
    names = {"timeseries": "timeseries.parquet", "metrics": "metrics.json", "scenario": "scenario.json"}
    if csv:
        names["timeseries_csv"] = "timeseries.csv"
    if mcap:
        names["mcap"] = "run.mcap"
    run_interrupted = bool(result.info.get("interrupted", False))
    interrupted_during = "run" if run_interrupted else None
    try:
        with _held_interrupts() as held:
            run_meta = {"scenario": metrics.get("scenario"), "controller": metrics.get("controller")}
            write_parquet(result, tmp / names["timeseries"], run_meta)
            if csv:
                write_csv(result, tmp / names["timeseries_csv"])
            write_json(scenario_table, tmp / names["scenario"])
            if mcap:
                write_mcap(result, tmp / names["mcap"], obstacles, shape, altitude)
        files = dict(names)
        try:
            if held and interrupted_during is None:
                interrupted_during = "writing"
            if plot is not None and not held and len(result.t):  # an empty log (stopped at once) has no plots
                files.update({k: Path(p).name for k, p in plot(result, tmp, title).items()})
        except KeyboardInterrupt:
            held.append(signal.SIGINT)
            interrupted_during = interrupted_during or "plots"
            files.update({p.stem: p.name for p in tmp.iterdir() if p.name not in names.values()})
        with _held_interrupts() as held_end:
            final = {
                **metrics,
                "info": result.info,
                "interrupted": run_interrupted or bool(held),
                "interrupted_during": interrupted_during,
                "complete": True,
                "files": sorted({*files.values(), COMPLETE}),
            }
            write_json(final, tmp / names["metrics"])
            (tmp / COMPLETE).write_text(json.dumps({"interrupted": final["interrupted"]}) + "\n")
            _move_into_place(tmp, out)
    except BaseException as exc:
        if not isinstance(exc, KeyboardInterrupt) and tmp.exists():
            exc.add_note(f"partial results (no {COMPLETE} marker) left in {tmp}")
        raise
    if held or held_end:
        raise KeyboardInterrupt  # the folder is written; the caller stops as Ctrl-C asked
    return {key: out / name for key, name in files.items()} | {"complete": out / COMPLETE}


def _plotter(formats: tuple[str, ...], obstacles: Any = None, shape: Any = None):
    """``(result, folder, title) -> paths``: the plots in ``formats``, with the obstacles and the shape."""
    from rotorswarm.sim.plots import check_formats, plot_run

    fmts = check_formats(tuple(formats))  # an unknown format is refused here, before anything is written
    return lambda result, out, title: plot_run(result, out, title=title, formats=fmts, obstacles=obstacles, shape=shape)


def _move_into_place(tmp: Path, out: Path) -> None:
    """Rename the finished ``tmp`` to ``out``; an existing ``out`` (empty, or replaced under overwrite) is
    moved aside first and removed after."""
    if not out.exists():
        os.rename(tmp, out)
        return
    if out.is_dir() and not any(out.iterdir()):
        os.rename(tmp, out)  # rename(2) replaces an empty directory
        return
    old = out.parent / f".{out.name}.old-{os.getpid()}-{secrets.token_hex(3)}"
    os.rename(out, old)
    try:
        os.rename(tmp, out)
    except BaseException:
        os.rename(old, out)
        raise
    shutil.rmtree(old, ignore_errors=True)
