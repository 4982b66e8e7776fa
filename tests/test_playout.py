"""The setpoint playout buffer (swarm/playout.py): a varying link delay flown as a fixed one."""

from __future__ import annotations

import numpy as np
import pytest

from rotorswarm.errors import ConfigError
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.playout import PLAYOUT_WINDOW, Playout

TICK = 0.002  # the inner loop's period at 500 Hz
PERIOD = 0.02  # setpoints at 50 Hz


def _fly(playout: Playout, lags: np.ndarray, until: float) -> dict[float, float]:
    """Setpoints for samples k·PERIOD arriving after ``lags[k]`` (order kept, as on one flow), played at
    every inner tick; returns each flown setpoint's sample stamp → the time it was first flown."""
    arrive = np.maximum.accumulate(np.arange(len(lags)) * PERIOD + lags)  # a later one never overtakes
    flown: dict[float, float] = {}
    k = 0
    for now in np.arange(0.0, until, TICK):
        while k < len(lags) and arrive[k] <= now + 1e-12:
            playout.push(0, k * PERIOD, now, k)
            k += 1
        due = playout.due(0, now)
        if due is not None:
            flown.setdefault(due[0], now)
    return flown


def test_jittered_arrivals_are_flown_at_a_fixed_delay_after_their_sample():
    rng = np.random.default_rng(1)
    lags = 0.06 + 0.02 * rng.uniform(-1, 1, 1500)  # 60 ± 20 ms round trip
    p = Playout(1, TICK, "auto")
    flown = _fly(p, lags, 1500 * PERIOD)
    delay = float(p.delay[0])
    # On one flow a setpoint waits for the one before it: its lag is the running maximum's.
    lag = np.maximum.accumulate(np.arange(len(lags)) * PERIOD + lags) - np.arange(len(lags)) * PERIOD
    # The delay covers the 95th percentile of the recent lags, rounded up to a tick.
    assert np.quantile(lag[-PLAYOUT_WINDOW:], 0.95) - 1e-9 <= delay <= lag.max() + TICK
    waited = np.array([flown[s] - s for s in flown if s > 10.0])
    # Nearly every setpoint is flown the same time after its sample, to within a tick (the delay follows
    # its quantile by a tick up or down) ...
    assert np.mean(np.abs(waited - np.median(waited)) <= TICK + 1e-9) > 0.9
    # ... where on arrival the time from sample to flight wanders over the lags' whole spread.
    direct = _fly(Playout(1, TICK, 0.0), lags, 1500 * PERIOD)
    assert np.ptp([direct[s] - s for s in direct if s > 10.0]) > 10 * TICK
    assert p.late[0] < 0.1 * len(lags)


def test_a_setpoint_overtaken_by_a_newer_one_due_is_dropped_and_none_is_flown_early():
    p = Playout(2, TICK, 0.05)
    p.push(0, 0.00, 0.03, "a")
    p.push(0, 0.02, 0.031, "b")
    assert p.due(0, 0.049) is None  # none before its time
    assert p.due(0, 0.05) == (0.00, "a")
    assert p.due(0, 0.071) == (0.02, "b")
    p.push(0, 0.04, 0.1, "c")  # arrives after its time: flown at once, counted late
    p.push(0, 0.06, 0.1, "d")
    assert p.due(0, 0.1) == (0.04, "c")  # "d" (due at 0.11) waits
    assert p.late[0] == 1 and p.late[1] == 0
    p.push(0, 0.04, 0.1, "again")  # not newer than one waiting: ignored
    assert p.due(0, 0.2) == (0.06, "d") and p.due(0, 0.3) is None
    assert p.due(1, 1.0) is None  # another vehicle's queue is its own


def test_on_loopback_the_automatic_delay_is_a_few_ticks_and_it_is_bounded():
    p = Playout(1, TICK, "auto", max_delay_s=0.12)
    _fly(p, np.full(300, 0.003), 300 * PERIOD)
    assert TICK < p.delay[0] <= 3 * TICK  # 3 ms of arrival delay: flown at the second tick after the sample
    slow = Playout(1, TICK, "auto", max_delay_s=0.12)
    _fly(slow, np.full(300, 0.4), 320 * PERIOD)  # a link slower than the buffer is meant for
    assert slow.delay[0] == pytest.approx(0.12)


@pytest.mark.parametrize("bad", [-0.01, 2.0, float("nan"), "soon", True])
def test_a_bad_playout_delay_is_refused_naming_the_field(bad):
    with pytest.raises(ConfigError, match="playout_delay"):
        Playout(1, TICK, bad)
    args = dict(
        n=2,
        reach=1,
        shape={"type": "circle", "center": [0, 0], "radius": 1.0},
        altitude=1.0,
        start=[[0, 0, 0], [1, 0, 0]],
    )
    assert SwarmConfig(**args).playout_delay == "auto"
    with pytest.raises(ConfigError, match="playout_delay"):
        SwarmConfig(**args, playout_delay=bad)
