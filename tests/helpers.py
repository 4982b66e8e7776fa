"""Shared helpers for the tests."""

from __future__ import annotations

import time
from collections.abc import Callable, Collection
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


class RigProcesses(SwarmProcesses):
    """The rig's processes, the agents of ``bench`` started in bench mode (``rotorswarm agent --bench``)."""

    def __init__(self, cfg: SwarmConfig, run: Path, bench: Collection[int] = ()) -> None:
        super().__init__(cfg, run)
        self.bench = set(bench)

    def start_agent(self, i: int):
        return self._spawn(f"agent-{i}", ["agent", "--id", str(i), *(["--bench"] * (i in self.bench))])


def wait_rig_time(run: Path, t: float, timeout_s: float = 120.0) -> float:
    """Wait until the rig's world has logged simulated time ``t`` (its ``world.parts/``, written every wall
    second: about 0.3 s of simulated time late with 4 vehicles); the time logged then."""
    from rotorswarm.sim.chunks import logged_until

    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            if (got := logged_until(run, "world")) >= t:
                return got
        except (FileNotFoundError, OSError, ValueError):  # no part yet, or one being renamed into place
            pass
        time.sleep(0.05)
    raise AssertionError(f"the rig did not reach t = {t:g} s within {timeout_s:g} s")


def fly_rig(
    cfg: SwarmConfig,
    run: Path,
    timeout_s: float = 240.0,
    during: Callable[[RigProcesses], None] | None = None,
    bench: Collection[int] = (),
) -> tuple[dict, dict[str, np.ndarray], float]:
    """Run the rig to its end: (results, the world's log, wall seconds). ``during(procs)`` runs once every
    process has started (a fault drill: kill one); the agents of ``bench`` run in bench mode. The log holds
    ``t``, ``position`` and ``velocity`` (each (T, N, 3))."""
    procs = RigProcesses(cfg, run, bench)
    t0 = time.monotonic()
    try:
        procs.start()
        if during is not None:
            during(procs)
        code = procs.wait_world(timeout_s)
        assert code == 0, (code, (run / "logs" / "world.out").read_text()[-2000:])
        procs.wait_agents_landed(20.0)
    finally:
        procs.stop()
    wall = time.monotonic() - t0
    table = pq.read_table(run / "world.parquet").to_pydict()
    t = np.array(table["t"])

    def vectors(what: str) -> np.ndarray:
        return np.stack([np.column_stack([table[f"{what}_{a}_{i}"] for a in "xyz"]) for i in range(cfg.n)], axis=1)

    return procs.results(), {"t": t, "position": vectors("position"), "velocity": vectors("velocity")}, wall
