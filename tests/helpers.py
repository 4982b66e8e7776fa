"""Shared helpers for the tests."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from rotorswarm.bridges.firmware import SitlError, find_sitl
from rotorswarm.control.base import VehicleModel
from rotorswarm.formation.case import grid_start
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.launch import SwarmProcesses, free_base_port, number_along_shape
from rotorswarm.swarm.rig import rig_fields
from rotorswarm.vehicle.allocation import Allocator
from rotorswarm.vehicle.dynamics import Multirotors, PlantParameters, make_state


def make_loop(airframe, position=(0.0, 0.0, 1.0), attitude=None, drag=True, **plant_kw):
    """Plant, nominal model and allocator for one vehicle; ``drag=False`` makes the model perfect."""
    from dataclasses import replace

    af = airframe if drag else replace(airframe, drag_linear=np.zeros(3), drag_quadratic=0.0)
    params = PlantParameters.from_airframes(af, 1, **plant_kw)
    state = make_state(1, af.n_rotors, position=position, attitude=attitude, rotor_speed=af.hover_speed())
    return Multirotors(params, state), VehicleModel.of(af), Allocator(af)


# -- the firmware rig (swarm/rig.py): tests/test_fleet_rig.py, tests/test_fleet_faults.py -----------------------------
RIG_CIRCLE = {"type": "circle", "center": [0.0, 0.0], "radius": 1.0}


try:
    find_sitl(variant="rig")
    HAVE_RIG = True
except SitlError:
    HAVE_RIG = False
needs_rig = pytest.mark.skipif(not HAVE_RIG, reason="the rig SITL is not built (make sitl)")


def rig_config(n: int = 4, duration: float = 20.0, schedule: list | None = None, **extra) -> SwarmConfig:
    """A firmware rig of ``n`` vehicles on the ground, on free ports."""
    base = free_base_port(2 * n + 4)
    start = grid_start(n, 0.0, spacing=1.0, seed=0)
    fields = {**rig_fields(n, base), **extra}
    return SwarmConfig(
        n=n,
        shape=RIG_CIRCLE,
        altitude=1.0,
        start=number_along_shape(RIG_CIRCLE, start).tolist(),
        base_port=base,
        duration=duration,
        schedule=schedule if schedule is not None else [],
        **fields,
    )


def fly_rig(cfg: SwarmConfig, run: Path, timeout_s: float = 240.0) -> tuple[dict, dict[str, np.ndarray], float]:
    """Run the rig to its end: (results, the world's log, wall seconds)."""
    procs = SwarmProcesses(cfg, run)
    t0 = time.monotonic()
    try:
        procs.start()
        code = procs.wait_world(timeout_s)
        assert code == 0, (code, (run / "logs" / "world.out").read_text()[-2000:])
        procs.wait_agents_landed(20.0)
    finally:
        procs.stop()
    wall = time.monotonic() - t0
    table = pq.read_table(run / "world.parquet").to_pydict()
    t = np.array(table["t"])
    pos = np.stack([np.column_stack([table[f"position_{a}_{i}"] for a in "xyz"]) for i in range(cfg.n)], axis=1)
    return procs.results(), {"t": t, "position": pos}, wall
