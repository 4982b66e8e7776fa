"""Compile every cached numba kernel once, in one process: ``python -m rotorswarm.kernels``.

numba writes each kernel's machine code to its cache (``__pycache__`` beside the source) the first time a
process compiles it. Two processes compiling the same kernel at the same moment — the test runner's two
workers on a fresh clone — can leave one of them loading a cache file the other is still writing: a
segmentation fault in ``expm_so3`` on 2026-12-18. ``make test`` therefore runs this first; it is also
what a deployment runs once so that no vehicle's first control step waits for a compilation.
"""

from __future__ import annotations

import time

import numpy as np


def compile_all() -> dict[str, float]:
    """Import and call every cached kernel with small inputs; returns the seconds each family took."""
    out: dict[str, float] = {}

    def timed(name: str, fn) -> None:
        t0 = time.perf_counter()
        fn()
        out[name] = round(time.perf_counter() - t0, 2)

    def geometry() -> None:
        from rotorswarm.geometry import attitude_from_thrust_and_yaw, cross, expm_so3, hat, vee

        v = np.array([[0.1, -0.2, 0.3]])
        cross(v, v), vee(hat(v)), expm_so3(v)
        f = np.array([[0.0, 0.0, 9.81]])
        attitude_from_thrust_and_yaw(f, np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1))

    def control() -> None:
        from rotorswarm.control.laws import so3_torque

        R = np.eye(3)[None]
        z = np.zeros((1, 3))
        so3_torque(np.eye(3), R, z, R, z, z, 12.0, np.ones(3), z)

    def shapes() -> None:
        from rotorswarm.formation.shapes import compile_kernels

        compile_kernels()

    def flights() -> None:  # the plant, allocation, sensing, the formation MPC's screen
        from rotorswarm.formation.case import FormationCase, grid_start
        from rotorswarm.formation.shapes import Circle
        from rotorswarm.sim.formation import build_formation
        from rotorswarm.vehicle.airframe import load_airframe
        from rotorswarm.vehicle.dynamics import PARALLEL_MIN_VEHICLES, Multirotors, PlantParameters, make_state

        case = FormationCase("warm-up", Circle((0, 0, 1.0), 1.2), grid_start(4, 1.0), duration=0.1)
        build_formation(case).run(0.05)
        af, n = load_airframe("quadroxl"), PARALLEL_MIN_VEHICLES  # the plant's threaded kernel too
        plant = Multirotors(PlantParameters.from_airframes(af, n), make_state(n, af.n_rotors))
        plant.parallel = True
        plant.step(plant.rotor_speed, 1)

    for name, fn in (("geometry", geometry), ("control", control), ("shapes", shapes), ("flights", flights)):
        timed(name, fn)
    return out


if __name__ == "__main__":
    t0 = time.perf_counter()
    took = compile_all()
    print(f"numba kernels compiled or loaded in {time.perf_counter() - t0:.1f} s: {took}")
