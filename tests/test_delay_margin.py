"""The position loop under a loop delay (control/delay_margin.py): the margin formula against the loop's
frequency response and a time-domain simulation, the observer gain that keeps a margin, and the parts the
agents build it from (the MPC's unconstrained gain, the observer's bumpless gain change, the node's
scheduling on the measured delay)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from rotorswarm.control.base import StateEstimate, VehicleModel
from rotorswarm.control.delay_margin import crossover, observer_gain_for_delay, phase_margin
from rotorswarm.control.observer import WrenchObserver
from rotorswarm.errors import ConfigError
from rotorswarm.mpc.linear import AxisMPC

K_V = 20.0 * 0.02 / (20.0 * 0.02**2 * 15 + 0.05)  # the formation MPC's velocity gain, worked out by hand


def _loop(k: float, k_v: float, delay: float, w: np.ndarray) -> np.ndarray:
    s = 1j * w
    return np.exp(-s * delay) * ((k + k_v) * s + k * k_v) / s**2


@pytest.mark.parametrize(("k", "delay"), [(5.0, 0.0), (5.0, 0.09), (1.3, 0.09), (10.0, 0.13), (0.7, 0.2)])
def test_the_margin_is_that_of_the_loop_s_frequency_response(k, delay):
    w = np.logspace(-2, 3, 400_001)
    L = _loop(k, K_V, delay, w)
    i = np.argmin(np.abs(np.abs(L) - 1.0))
    assert w[i] == pytest.approx(crossover(k, K_V), rel=1e-4)
    pm = np.degrees(np.angle(L[i] * np.exp(1j * w[i] * delay))) - np.degrees(w[i] * delay) + 180.0
    assert phase_margin(k, K_V, delay) == pytest.approx(pm, abs=0.05)


def _simulate(k: float, k_v: float, delay: float, t_end: float = 12.0, dt: float = 1e-3) -> np.ndarray:
    """One axis, linear, at 1 kHz: m v̇ = F(t − D) + d, F = m k_v (0 − v) − b̂, and the residual observer
    ḃ̂ = k (m v̇ − F(t) − b̂) written as the momentum residual b̂ = k (m v − m v0 − ∫ (F + b̂)). A unit
    disturbance step at t = 0; returns v(t)."""
    m = 1.0
    lag = round(delay / dt)
    F_hist = np.zeros(lag + 1)
    v = integral = b = 0.0
    out = np.empty(round(t_end / dt))
    for n in range(len(out)):
        F = m * k_v * (0.0 - v) - b
        F_hist = np.roll(F_hist, 1)
        F_hist[0] = F
        v += dt * (F_hist[lag] + 1.0) / m  # the wrench commanded `delay` ago, and the disturbance
        integral += dt * (F + b)  # the observer takes the command as applied now
        b = k * (m * v - integral)
        out[n] = v
    return out


def test_the_delayed_loop_is_unstable_where_the_margin_is_negative_and_settles_where_it_is_kept():
    delay = 0.12
    assert phase_margin(10.0, K_V, delay) < 0
    wild = _simulate(10.0, K_V, delay)
    assert np.abs(wild[-2000:]).max() > 10 * np.abs(wild[:2000]).max()  # the oscillation grows
    k = observer_gain_for_delay(10.0, K_V, delay)
    assert phase_margin(k, K_V, delay) == pytest.approx(60.0, abs=1e-6)
    calm = _simulate(k, K_V, delay)
    # The disturbance is taken up: v returns to zero, and the last seconds are quiet.
    assert np.abs(calm[-2000:]).max() < 0.02 * np.abs(calm).max()


def test_the_gain_is_the_nominal_one_on_a_fast_link_and_falls_with_the_delay():
    assert observer_gain_for_delay(5.0, K_V, 0.014) == 5.0  # loopback: 72° of margin, untouched
    gains = [observer_gain_for_delay(5.0, K_V, d) for d in (0.04, 0.06, 0.08, 0.1, 0.14)]
    assert all(a >= b for a, b in itertools.pairwise(gains)) and gains[0] > gains[-1]
    for d, k in zip((0.06, 0.08, 0.1), gains[1:4], strict=True):
        assert k < 5.0 and phase_margin(k, K_V, d) == pytest.approx(60.0, abs=1e-6)
    assert observer_gain_for_delay(5.0, K_V, 0.5) == 0.5  # no gain keeps it: the floor
    with pytest.raises(ConfigError, match="k_force"):
        observer_gain_for_delay(0.0, K_V, 0.1)
    with pytest.raises(ConfigError, match="delay_margin"):
        phase_margin(1.0, K_V, float("nan"))


@pytest.mark.parametrize("terminal", [(0.0, 20.0), (20.0, 20.0)])
def test_the_mpc_s_unconstrained_gain_is_its_first_input_inside_the_bounds(terminal):
    mpc = AxisMPC(0.02, 15, 0.05, terminal)
    G = mpc.unconstrained_gain()
    if terminal[0] == 0.0:
        assert G == pytest.approx([0.0, K_V])
    rng = np.random.default_rng(0)
    for _ in range(5):
        xi, target = rng.normal(0, 0.1, 2), np.array([rng.normal(0, 0.1), 0.0])
        res = mpc.solve(xi, target, -50.0, 50.0, -100.0, 100.0, 50.0)
        assert res.plan[0] == pytest.approx(-G @ (xi - target), abs=1e-7)


def _est(v: np.ndarray) -> StateEstimate:
    return StateEstimate(np.zeros((1, 3)), v[None], np.eye(3)[None], np.zeros((1, 3)), np.zeros((1, 3)))


def test_a_change_of_the_observer_s_force_gain_is_bumpless():
    model = VehicleModel(mass=1.0, inertia=np.diag([0.01, 0.01, 0.02]))
    obs = WrenchObserver(model, 1, 100.0, k_force=5.0, k_torque=5.0, motor_model=False)
    dt, v, push = 0.01, np.zeros(3), np.array([0.5, -0.2, 0.0])  # an unmodelled push (N)
    hover = np.array([[model.mass * model.gravity, 0.0, 0.0, 0.0]])
    for n in range(300):
        obs.update(n * dt, _est(v))
        obs.applied(n * dt, _est(v), hover)
        v = v + dt * push / model.mass
        if n == 150:
            before = obs.force.copy()
            obs.set_force_gain(1.0)
            assert obs.force == pytest.approx(before)
        if n == 151:
            assert obs.force == pytest.approx(before, abs=0.01 * np.abs(push).max() + 1e-9)
    assert obs.force[0] == pytest.approx(push, abs=0.02)  # still converging on the push
    with pytest.raises(ConfigError, match="k_force"):
        obs.set_force_gain(250.0)  # K_I Δt ≥ 2 at 100 Hz


def test_a_rebased_observer_keeps_its_estimate_and_learns_nothing_from_the_gap():
    """``WrenchObserver.rebase``: an interval whose wrench was not the one recorded (the autopilot flew the
    vehicle) is forgotten; the estimate is kept, and the residual goes on from the next state."""
    model = VehicleModel(mass=1.0, inertia=np.diag([0.01, 0.01, 0.02]))
    hover = np.array([[model.mass * model.gravity, 0.0, 0.0, 0.0]])
    push = np.array([0.3, 0.0, 0.0])

    def fly(obs: WrenchObserver, gap: bool) -> np.ndarray:
        v, dt = np.zeros(3), 0.01
        for n in range(200):
            obs.update(n * dt, _est(v))
            obs.applied(n * dt, _est(v), hover)
            v = v + dt * push / model.mass
        before = obs.force.copy()
        if gap:
            obs.rebase()
        v = v + np.array([0.0, 0.0, -0.5])  # meanwhile the autopilot let it sink: 0.5 m/s down, 1 s later
        obs.update(200 * dt + 1.0, _est(v))
        return before, obs.force.copy()

    before, after = fly(WrenchObserver(model, 1, 100.0, k_force=5.0, k_torque=5.0, motor_model=False), gap=True)
    assert after == pytest.approx(before, abs=1e-9)  # nothing learnt from the gap, the estimate kept
    before, blind = fly(WrenchObserver(model, 1, 100.0, k_force=5.0, k_torque=5.0, motor_model=False), gap=False)
    assert blind[0, 2] < before[0, 2] - 1.0  # without it: a spurious downward "disturbance" of over 1 N
