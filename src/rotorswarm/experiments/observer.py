"""Exp. 1 (3.6.2): the 6D wrench observer of RobOR+ against known weights and torques hung on a hovering
vehicle (Figs 3.5–3.7), and against the true unexplained wrench of the full chapter-3 vehicle."""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.control.base import VehicleModel
from rotorswarm.disturbance.wrench import WrenchStep
from rotorswarm.experiments import figures
from rotorswarm.experiments.flights import Conditions, Flight, flight_spec, run_flights
from rotorswarm.experiments.registry import Experiment, Row, register_experiment
from rotorswarm.experiments.thesis import THESIS
from rotorswarm.geometry import euler_to_rotation
from rotorswarm.sim.assembly import nominal_model
from rotorswarm.sim.results import write_json


def observer_schedule(scale: float = 1.0) -> tuple[tuple[WrenchStep, ...], list[float], float]:
    """The weights of Exp. 1 (forces), then the two torque tests, times scaled by ``scale``."""
    az = np.deg2rad(-60.0)
    u = np.array([np.cos(az), np.sin(az), 0.0])
    s = scale
    steps = (
        # 87 g, 221 g and 443 g in total hung along −z at 35, 46, 57 s (0.85, 2.17, 4.35 N) ...
        WrenchStep(35 * s, float("inf"), np.array([0.0, 0.0, -0.85])),
        WrenchStep(46 * s, float("inf"), np.array([0.0, 0.0, -1.32])),
        # ... and the 222 g weight taken off again at 69 s, leaving 2.17 N.
        WrenchStep(57 * s, 69 * s, np.array([0.0, 0.0, -2.18])),
        # 0.22, 1.19, 2.53 N in the xy plane at azimuth −60°, removed in the same order.
        WrenchStep(97 * s, 127 * s, 0.22 * u),
        WrenchStep(107 * s, 132 * s, 0.97 * u),
        WrenchStep(119 * s, 137 * s, 1.34 * u),
        # 27 g at 37.5 cm: 0.099 N m about x, then (rope and pulley) about z; taken as pure torques.
        WrenchStep(150 * s, 170 * s, torque=np.array([0.099, 0.0, 0.0])),
        WrenchStep(185 * s, 205 * s, torque=np.array([0.0, 0.0, 0.099])),
    )
    changes = sorted({st.t_on for st in steps} | {st.t_off for st in steps if np.isfinite(st.t_off)})
    return steps, changes, 215 * s


def true_disturbance(log: dict, model: VehicleModel) -> tuple[np.ndarray, np.ndarray]:
    """The wrench the residual estimates, from the plant's truth: what the nominal model cannot explain
    given the commanded wrench (3.36)–(3.38). ``b_F = m̂ a + m̂ g e3 − R T e3``; ``b_τ = Ĵω̇ + ω×Ĵω − τ``."""
    R = euler_to_rotation(*log["euler"][:, 0].T)
    T = log["wrench_sent"][:, 0, 0]
    bF = model.mass * log["acceleration"][:, 0] + np.array([0, 0, model.mass * model.gravity]) - R[:, :, 2] * T[:, None]
    w = log["angular_velocity"][:, 0]
    Jw = w @ model.inertia.T
    bT = log["angular_acceleration"][:, 0] @ model.inertia.T + np.cross(w, Jw) - log["wrench_sent"][:, 0, 1:]
    return bF, bT


def _settled_errors(t, est, truth, changes, settle: float) -> tuple[list[float], list[float]]:
    """Per interval between schedule changes, from ``settle`` s after the change: the norm of the mean
    estimation error, and the norm of the mean true value (what the 5 % tolerance refers to)."""
    edges = [*changes, t[-1] + 1e-9]
    errs, mags = [], []
    for a, b in itertools.pairwise(edges):
        m = (t >= a + settle) & (t < b)
        if m.sum() > 10:
            errs.append(float(np.linalg.norm(np.mean(est[m] - truth[m], axis=0))))
            mags.append(float(np.linalg.norm(np.mean(truth[m], axis=0))))
    return errs, mags


def run(
    out: Path, quick: bool = False, jobs: int | None = None, progress=None, conditions: Conditions | None = None
) -> dict[str, Any]:
    cond = conditions or Conditions()
    scale = 0.6 if quick else 1.0
    steps, changes, duration = observer_schedule(scale)
    # Run A: the weights against a balanced vehicle (mass and inertia mismatch, noise, vents): the estimate's
    # change from its pre-experiment baseline is compared with the applied weights.
    # Run B: the full chapter-3 vehicle: the estimate against the true unexplained wrench.
    fa = Flight("robor+", "hover", 0, seed=4000, duration=duration, conditions=cond.balanced(), wrench=steps)
    fb = Flight("robor+", "hover", 0, seed=4001, duration=duration, conditions=cond, wrench=steps)
    results = run_flights([fa, fb], jobs, progress)
    spec = flight_spec(fb)
    model, _ = nominal_model(spec.airframe, spec.mismatch)
    settle = 4.0
    out_m: dict[str, Any] = {}
    (_, _, la), (_, _, lb) = results
    t = la["t"]
    base = t < changes[0]
    bF0 = np.mean(la["ctrl_force_estimate"][base & (t > 5.0), 0], axis=0)
    bT0 = np.mean(la["ctrl_torque_estimate"][base & (t > 5.0), 0], axis=0)
    # Applied: the world-frame force; the torque schedule is in the body frame.
    fF, aF = _settled_errors(t, la["ctrl_force_estimate"][:, 0] - bF0, la["f_ext"][:, 0], changes, settle)
    fT, aT = _settled_errors(t, la["ctrl_torque_estimate"][:, 0] - bT0, la["tau_ext"][:, 0], changes, settle)
    trF, trT = true_disturbance(lb, model)
    gF, _ = _settled_errors(lb["t"], lb["ctrl_force_estimate"][:, 0], trF, changes, settle)
    gT, _ = _settled_errors(lb["t"], lb["ctrl_torque_estimate"][:, 0], trT, changes, settle)
    tolF = [max(0.05 * a, 0.05) for a in aF]
    tolT = [max(0.05 * a, 0.005) for a in aT]
    out_m = {
        "force_error_N": max(fF),
        "torque_error_Nm": max(fT),
        "per_step_force_error_N": fF,
        "per_step_torque_error_Nm": fT,
        "per_step_applied_force_N": aF,
        "per_step_applied_torque_Nm": aT,
        "within_tolerance": bool(all(e <= tol for e, tol in zip(fF + fT, tolF + tolT, strict=True))),
        "baseline_estimate": {"force_N": bF0.tolist(), "torque_Nm": bT0.tolist()},
        "full_mismatch": {"force_error_vs_true_N": max(gF), "torque_error_vs_true_Nm": max(gT)},
        "settle_s": settle,
        "schedule_changes_s": changes,
        "tolerance": "5 % of the applied force/torque or 0.05 N / 0.005 N m, whichever is larger",
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(out_m, out / "metrics.json")
    figures.observer_figures(la, bF0, bT0, lb, trF, trT, out)
    return out_m


def rows(o: dict[str, Any]) -> list[Row]:
    th = THESIS["observer"]["outcome"]
    return [
        ("1 observer", "worst settled force error", f"{o['force_error_N']:.3f} N", th),
        ("1 observer", "worst settled torque error", f"{o['torque_error_Nm']:.4f} N m", th),
    ]


EXPERIMENT = register_experiment(
    Experiment("observer", "3.6.2", "Exp. 1: the wrench observer against known weights", run, rows, group="chapter3")
)
