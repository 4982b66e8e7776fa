"""The firmware rig: 4 agents on 4 Betaflight 4.6 SITLs in lock-step, positions only from the rig's NatNet stream
read through the ``motioncapture`` library (``rotorswarm mocap``), each agent on ``--vehicle betaflight:tcp:…``.

The mission, beside a CPU hog: a circle, a square from t = 18 s, landing from t = 30 s. Each shape must be flown
within 5 cm and 3 % of balance, no vehicle lost, every vehicle landed and disarmed by its agent; a second run of
the same seed flies the same trajectories (to the tolerance the MSP link's timing allows, measured and stated in
docs/fleet.md).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time

import numpy as np
import pytest

from helpers import fly_rig as fly
from helpers import needs_rig, rig_config
from rotorswarm.formation.specs import preset_spec
from rotorswarm.swarm.pilot import LOCKSTEP_TAKEOFF_S

pytestmark = [pytest.mark.serial]

HOG_S = 600.0
N = 4
SQUARE_AT, LAND_AT, DURATION = 18.0, 30.0, 36.0
REPEAT_S = 12.0  # the second run flies the circle this long
FORMED_S = 3.0  # the climb, before it


def mission() -> list[dict]:
    return [
        {"t": SQUARE_AT, "shape": preset_spec("square", [0.0, 0.0], 1.2, 1.0), "altitude": 1.0},
        {"t": LAND_AT, "land": True},
    ]


def _hog(seconds: float) -> None:  # a bounded busy loop: a CPU hog that cannot outlive its time
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        pass


@needs_rig
def test_four_betaflight_sitls_fly_the_mission_in_lockstep_on_mocap_and_repeat_it(tmp_path):
    cfg = rig_config(duration=DURATION, schedule=mission(), seed=3)
    hog = mp.get_context("spawn").Process(target=_hog, args=(HOG_S,), daemon=True)
    hog.start()
    try:
        res, log, _ = fly(cfg, tmp_path / "a")
    finally:
        hog.terminate()
        hog.join(5)
    world, ground = res["world"], res["mocap"]
    print(json.dumps({k: world[k] for k in ("phases", "realtime_factor", "instant_wall_ms", "events")}, default=float))
    assert world["events"] == [] and world["lost"] == []
    circle, square = world["phases"]
    for phase in (circle, square):  # each shape reached and held after its switch
        assert phase["shape_error_m"] < 0.05, phase
        assert phase["min_separation_m"] > cfg.min_separation - 0.05
    # Balance < 3 % after each switch, and each shape converged (formation/metrics.py: 5 cm and 3 % held from
    # then on). Until the rig calibrated its gyros as Betaflight does at boot (swarm/rig.py), the rate loop
    # flew each gyro's bias and the square settled at 4–6 % (docs/fleet.md).
    for phase in (circle, square):
        assert phase["balance_error"] < 0.03 and phase["converged"], phase
    # Positions only from the rig's motion-capture stream: the mocap process published every agent's poses.
    assert ground["complete"] and min(ground["published"]) > 0.9 * DURATION * cfg.control_hz, ground["published"]
    for i in range(N):
        agent = res[f"agent-{i}"]
        v = agent["vehicle"]
        assert v["vehicle"].startswith("betaflight:tcp:127.0.0.1:") and v["armed_requested"]
        assert v["touched_down"], (i, v)  # landed and disarmed by its agent
        assert v["fused"]["attitude"] > 0.9 * agent["steps"]  # the attitude from Betaflight's own estimate
        assert v["counters"].get("acked MSP_SET_RAW_RC", 0) > 1000
    assert (log["position"][-1, :, 2] < 0.05).all()
    # The same seed again: the same trajectories, to the MSP link's timing (docs/fleet.md).
    _, log2, _ = fly(rig_config(duration=REPEAT_S, seed=3), tmp_path / "b")
    k = min(len(log["t"]), len(log2["t"]))
    diff = np.linalg.norm(log["position"][:k] - log2["position"][:k], axis=2).max(axis=1)
    climb = log["t"][:k] < FORMED_S
    holds = [_holds(run) for run in (tmp_path / "a", tmp_path / "b")]
    print(
        f"two runs of seed 3: largest position difference {diff.max() * 1e3:.2f} mm over {log['t'][k - 1]:.1f} s, "
        f"{diff[climb].max() * 1e3:.2f} mm before t = {FORMED_S:g} s; agents' holds on a lock-step pause: {holds}"
    )
    # Every vehicle took off at the same instant in both runs (the lock-step take-off gate, swarm/pilot.py).
    for run in (tmp_path / "a", tmp_path / "b"):
        for i in range(N):
            assert _take_off_s(run, i) == pytest.approx(LOCKSTEP_TAKEOFF_S), (run, i)
    # Not bit-identical (docs/fleet.md): an RC frame reaches its SITL through the SITL's TCP thread, whose timing
    # against the lock-step packets is not deterministic (an iteration early or late: millimetres), and the
    # agents' failsafe timers run on the wall clock, so a lock-step pause of more than `sensor_timeout` on a
    # busy machine makes the agents hold in one run and not in the other (centimetres).
    assert diff.max() < 0.1


def _log(run, i: int) -> str:
    return (run / "logs" / f"agent-{i}.log").read_text()


def _take_off_s(run, i: int) -> float:
    import re

    got = re.search(r"t = ([0-9.]+) s: taking off", _log(run, i))
    assert got, (run, i)
    return float(got.group(1))


def _holds(run) -> int:
    return sum(_log(run, i).count("holding: no sensor data") for i in range(N))
