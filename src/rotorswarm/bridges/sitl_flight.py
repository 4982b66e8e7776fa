"""Fly a scenario with Betaflight SITL in the loop, beside the same flight with rotorswarm's own attitude loop.

:func:`fly_betaflight` builds the scenario's flight exactly as ``rotorswarm fly`` does (plant,
disturbances, mismatch, sensing, reference: :func:`~rotorswarm.sim.scenario.flight_spec`), replaces the
controller by :class:`~rotorswarm.bridges.betaflight.BetaflightLoop` (rotorswarm's position law, the
attitude-to-rate law, Betaflight's rate loop and mixer) and runs it paced to the wall clock.
:func:`fly_own` flies the same spec with rotorswarm's own controller (GeoTrack's attitude loop).

``python -m rotorswarm.bridges.sitl_flight SCENARIO[@SECONDS]… [--duration S] [--out DIR]`` flies each scenario
both ways, re-running itself in a private network namespace (``unshare -rn``) first, and prints one
JSON line per flight (RMSE, latency percentiles, missed exchanges); ``--out`` also writes the logs
(``<scenario>.npz``: ``bf_*`` the Betaflight flight's log, ``loop_*`` the bridge's outer loop at 100 Hz,
``own_*`` the flight with rotorswarm's own loop) for the figure in ``docs/bridges.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.bridges.betaflight import (
    BetaflightConfig,
    BetaflightLoop,
    BetaflightSitl,
    SitlLink,
    in_private_netns,
    private_netns_command,
)
from rotorswarm.bridges.firmware import SitlError
from rotorswarm.bridges.msp import MspClient, MspError
from rotorswarm.control.registry import make_controller
from rotorswarm.errors import ConfigError
from rotorswarm.sensing.imu import IMU
from rotorswarm.sim.assembly import assemble
from rotorswarm.sim.clock import WallClock
from rotorswarm.sim.metrics import summarize
from rotorswarm.sim.runner import SimResult
from rotorswarm.sim.scenario import flight_spec, load_scenario


def fly_betaflight(
    scenario: str, duration: float | None = None, config: BetaflightConfig | None = None, attempts: int = 3
) -> tuple[SimResult, dict[str, Any]]:
    """Fly ``scenario`` (a built-in name or a TOML path) with Betaflight SITL in the loop.

    A SITL that does not arm (seen now and then on a loaded machine: it keeps its boot-grace flag) is
    stopped and started again, up to ``attempts`` times; ``start_attempts`` in the figures says how many it took.
    Must run in a private network namespace (see :func:`~rotorswarm.bridges.betaflight.private_netns_command`).

    Returns
    -------
    SimResult, dict
        The simulation's log and the bridge's figures: ``latency_ms_p50``/``_p99``/``_max``, ``exchanges``,
        ``missed``, ``throttle_map``, ``armed_at_end`` and ``arming_disabled_at_end`` (Betaflight's reasons,
        e.g. ``RUNAWAY`` or ``FAILSAFE`` after a disarm in the air), ``clock_slips``, ``start_attempts``.

    Raises
    ------
    SitlError
        If the SITL cannot be started, configured or armed (one line saying why).
    """
    cfg = config or BetaflightConfig()
    sc = load_scenario(scenario)
    if sc.formation is not None or sc.controller != "geotrack":
        raise ConfigError("scenario", f"the Betaflight bridge flies single-vehicle geotrack scenarios, not {sc.name}")
    dur = float(sc.duration if duration is None else duration)
    spec = flight_spec(sc)
    if cfg.exchange_hz > spec.physics_hz:
        raise ConfigError("betaflight.exchange_hz", f"must not exceed the scenario's physics_hz ({spec.physics_hz:g})")
    sim = assemble(replace(spec, control_hz=cfg.exchange_hz))
    law = make_controller("geotrack", sim.controller.model, 1, dict(spec.controller_params), cfg.outer_hz)
    imu_rng = np.random.default_rng(spec.seed + 7919)
    imu = IMU(1, cfg.exchange_hz, **spec.sensing.imu_noise, gravity=sim.plant.params.gravity, rng=imu_rng)
    p = sim.plant
    still = (p.attitude[0].copy(), p.position[0].copy(), np.zeros(3))
    errors: list[str] = []
    relaunches = 0
    for _attempt in range(attempts):
        sitl = BetaflightSitl(cfg)
        link = None
        try:
            try:
                sitl.start()
                link = SitlLink()
                loop = BetaflightLoop(law, sc.airframe, imu, cfg, link, plant=p)
                msp = MspClient.connect(timeout_s=cfg.start_timeout_s)
            except (SitlError, MspError) as e:
                errors.append(str(e))
                continue
            relaunches += sitl.relaunches
            with msp:
                try:
                    t_arm = time.monotonic()
                    loop.arm(msp, still)
                    arm_s = time.monotonic() - t_arm
                    loop.calibrate(still)
                except (SitlError, MspError) as e:
                    errors.append(str(e))
                    continue
                sim.command_source = loop
                loop.msp = msp
                # Behind by more than two exchanges, the clock slips instead of catching up in a burst: a
                # burst of packets 2 ms apart in simulated time but microseconds apart in real time makes
                # the SITL's clock race (simRate ≫ 1) past its RC failsafe. Slipping pauses it instead.
                sim.clock = WallClock(max_lag_s=2.0 / cfg.exchange_hz)
                result = sim.run(dur)
                end_status = msp.status()
                armed = end_status.armed
                break
        except MspError as e:
            raise SitlError(f"Betaflight SITL stopped answering MSP: {e}") from e
        finally:
            if link is not None:
                link.close()
            sitl.stop()
    else:
        raise SitlError(f"Betaflight SITL failed to arm in {attempts} starts: {errors[-1]}")
    lat = np.asarray(loop.latency_s) * 1e3
    info = {
        "latency_ms_p50": float(np.percentile(lat, 50)) if len(lat) else float("nan"),
        "latency_ms_p99": float(np.percentile(lat, 99)) if len(lat) else float("nan"),
        "latency_ms_max": float(lat.max()) if len(lat) else float("nan"),
        "exchanges": len(lat) + loop.missed,
        "start_attempts": len(errors) + 1,
        "arm_s": arm_s,
        "start_errors": errors,
        "stalled_boots": relaunches,
        "missed": loop.missed,
        "throttle_map": list(loop.throttle_map),
        "armed_at_end": bool(armed),
        "arming_disabled_at_end": list(end_status.arming_disabled),
        "disarmed_at_s": loop.disarmed_at,
        "disarm_reasons": list(loop.disarm_reasons),
        "clock_slips": sim.clock.slips,
        "exchange_hz": cfg.exchange_hz,
        "outer_hz": cfg.outer_hz,
    }
    result.log["loop_t"] = np.asarray(loop.log["t"])
    result.log["loop_rates_cmd"] = np.asarray(loop.log["rates_cmd"])
    result.log["loop_motor"] = np.asarray(loop.log["motor"])
    return result, info


def fly_own(scenario: str, duration: float | None = None) -> SimResult:
    """The same flight with rotorswarm's own controller and allocator (simulated time)."""
    sc = load_scenario(scenario)
    sim = assemble(flight_spec(sc))
    return sim.run(float(sc.duration if duration is None else duration))


def metrics_of(result: SimResult, scenario: str) -> dict[str, Any]:
    """The standard metrics (:func:`~rotorswarm.sim.metrics.summarize`) with the scenario's settle time."""
    sc = load_scenario(scenario)
    m = summarize(result, settle_s=float(sc.metrics.get("settle_s", 1.0)))
    keys = (
        "rmse_m",
        "tracking_rmse_m",
        "waypoint_rmse_m",
        "max_error_m",
        "settled_max_error_m",
        "max_tilt_deg",
        "lost",
    )
    return {k: m[k] for k in keys} | {"sim_time_s": m["sim_time_s"]}


def main(argv: list[str] | None = None) -> int:
    """Fly scenarios both ways and print one JSON line each; exit 1 with one line if the SITL fails."""
    ap = argparse.ArgumentParser(prog="python -m rotorswarm.bridges.sitl_flight", description=__doc__.split("\n")[0])
    ap.add_argument("scenarios", nargs="+", help="built-in scenario names or TOML paths, NAME@SECONDS for a duration")
    ap.add_argument("--duration", type=float, default=None, help="seconds per flight (default the scenario's)")
    ap.add_argument("--out", type=Path, default=None, help="write <scenario>.npz logs here")
    ap.add_argument("--no-baseline", action="store_true", help="skip the flight with rotorswarm's own loop")
    ap.add_argument("--cli", action="append", default=[], help="an extra Betaflight CLI line (repeatable)")
    ap.add_argument("--k-r", type=float, nargs=3, default=None, help="attitude-to-rate gains (1/s)")
    ap.add_argument("--max-rate", type=float, default=None, help="body rate at full stick (deg/s)")
    args = ap.parse_args(argv)
    if not in_private_netns():
        try:
            cmd = private_netns_command([sys.executable, "-m", "rotorswarm.bridges.sitl_flight", *sys.argv[1:]])
        except SitlError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        return subprocess.call(cmd, env=os.environ.copy())
    for item in args.scenarios:
        name, _, dur = item.partition("@")
        try:
            duration = float(dur) if dur else args.duration
        except ValueError:
            print(f"error: scenario {item!r}: the duration after @ must be a number of seconds", file=sys.stderr)
            return 1
        try:
            cfg = BetaflightConfig(extra_cli=tuple(args.cli))
            if args.k_r is not None:
                cfg = replace(cfg, k_R=tuple(args.k_r))
            if args.max_rate is not None:
                cfg = replace(cfg, max_rate_deg_s=args.max_rate)
            res, info = fly_betaflight(name, duration, cfg)
        except (SitlError, ConfigError, OSError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        row = {"scenario": name, "betaflight": metrics_of(res, name), **info}
        if not args.no_baseline:
            own = fly_own(name, duration)
            row["own"] = metrics_of(own, name)
        if args.out is not None:
            args.out.mkdir(parents=True, exist_ok=True)
            arrays = {(k if k.startswith("loop_") else f"bf_{k}"): v for k, v in res.log.items()}
            if not args.no_baseline:
                arrays |= {f"own_{k}": v for k, v in own.log.items()}
            np.savez_compressed(args.out / f"{Path(name).stem}.npz", **arrays)
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
