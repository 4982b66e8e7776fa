"""The position loop's phase margin under a loop delay, and the observer gain that keeps it.

Beyond the thesis (issue #20). Across a network the wrench a UAV commands takes effect a loop delay ``D``
later (sample out, setpoint back, played out: swarm/playout.py), and the wrench observer of (3.37)–(5.22),
which takes the command as applied at once, then closes a second loop through that delay. One axis of the
chapter-5 stack, linearised with no constraint active:

* the plant, m v̇(t) = F(t − D) + d (the thrust acceleration of (5.16), the disturbance d);
* the velocity-mode MPC (5.17), whose first input is a linear feedback u = K_v (v* − v) when no bound is
  active (:meth:`~rotorswarm.mpc.linear.AxisMPC.unconstrained_gain`), and the force law
  F = m u − b̂ (5.19);
* the residual observer (3.38), ḃ̂ = k (m v̇ − F − b̂), with F the wrench *commanded* now.

Eliminating F and b̂ (with v* = 0) gives the characteristic equation s² + e^(−sD) ((k + K_v) s + k K_v) = 0,
that of the loop

    L(s) = e^(−sD) ((k + K_v) s + k K_v) / s²,

a double integrator under a lead: the observer adds its gain k to the loop's velocity gain. ``|L(jω)| = 1``
at ω_c² = ((k + K_v)² + √((k + K_v)⁴ + 4 k² K_v²)) / 2, and the phase margin is

    φ_m = atan2((k + K_v) ω_c, k K_v) − ω_c D.

With the formation stack's gains (K_v = 2.35 1/s at 50 Hz, k = 5 1/s) φ_m is 72° at D = 14 ms, 39° at
D = 90 ms, and 17° with k = 10: a formation flown across hosts then wanders (measured in
docs/reliability.md, "Across hosts"). :func:`observer_gain_for_delay` gives the largest k up to the nominal
one that keeps a margin: the observer is slowed just enough, and not at all on a fast link.
"""

from __future__ import annotations

import math

from rotorswarm.errors import ConfigError

DEFAULT_MARGIN_DEG = 60.0  # the classical robust target for a loop's phase margin
MIN_OBSERVER_GAIN = 0.5  # 1/s: below this the observer no longer takes up a disturbance within seconds


def crossover(k: float, k_v: float) -> float:
    """ω_c (rad/s), where ``|L(jω)| = 1``, for observer gain ``k`` and velocity gain ``k_v`` (1/s)."""
    a, b = k + k_v, k * k_v
    return math.sqrt((a * a + math.sqrt(a**4 + 4.0 * b * b)) / 2.0)


def phase_margin(k: float, k_v: float, delay: float) -> float:
    """The phase margin (degrees) of ``L(s)`` with observer gain ``k`` (1/s), velocity gain ``k_v`` (1/s)
    and loop delay ``delay`` (s); negative when the loop is unstable."""
    if k < 0 or k_v <= 0 or delay < 0 or not all(map(math.isfinite, (k, k_v, delay))):
        raise ConfigError("delay_margin", f"needs k ≥ 0, k_v > 0 and delay ≥ 0, got {k}, {k_v}, {delay}")
    w = crossover(k, k_v)
    return math.degrees(math.atan2((k + k_v) * w, k * k_v) - w * delay)


def observer_gain_for_delay(
    k_nominal: float,
    k_v: float,
    delay: float,
    margin_deg: float = DEFAULT_MARGIN_DEG,
    k_min: float = MIN_OBSERVER_GAIN,
) -> float:
    """The largest observer gain in ``[k_min, k_nominal]`` whose loop keeps ``margin_deg`` of phase margin
    under ``delay``: ``k_nominal`` itself if it does, ``k_min`` if none does.

    For a delay the margin falls as k grows (the crossover rises faster than the lead's phase), so the
    boundary is found by bisection on ``[k_min, k_nominal]``."""
    if not (k_nominal > 0 and k_min > 0):
        raise ConfigError("observer.k_force", f"gains must be > 0, got {k_nominal}, {k_min}")
    if phase_margin(k_nominal, k_v, delay) >= margin_deg:
        return float(k_nominal)
    lo, hi = min(k_min, k_nominal), float(k_nominal)
    if phase_margin(lo, k_v, delay) < margin_deg:
        return lo
    for _ in range(40):  # to ~1e-12 of the interval
        mid = 0.5 * (lo + hi)
        if phase_margin(mid, k_v, delay) >= margin_deg:
            lo = mid
        else:
            hi = mid
    return lo
