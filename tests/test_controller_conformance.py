"""Every registered controller, batched over vehicles as control/base.py promises: finite commands of the
right shapes, each vehicle controlled on its own state, and ``reset`` forgetting everything."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from rotorswarm.control import CONTROLLERS, Reference, StateEstimate, VehicleModel, make_controller
from rotorswarm.errors import ConfigError
from rotorswarm.geometry import euler_to_rotation
from rotorswarm.mpc.obstacles import ObstacleMap, StaticObstacles
from rotorswarm.vehicle.airframe import list_airframes, load_airframe
from rotorswarm.vehicle.allocation import Allocator

# Every built-in airframe: quadrotors and the hexarotor, 1.3 to 1.8 kg, 4 and 6 rotors.
with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # the thesis's hexarotor inertia (docs/model.md)
    AIRFRAMES = {name: load_airframe(name) for name in list_airframes()}
# What a controller needs beyond the defaults to be built at all.
REQUIRED = {"obstacle-mpc": {"obstacles": StaticObstacles(ObstacleMap()), "solver": "sqp"}}
STEPS = 12  # 0.12 s at 100 Hz: six MPC solves at 50 Hz


def states(n: int) -> list[StateEstimate]:
    """``STEPS`` estimates of ``n`` vehicles, each at its own place, speed and attitude, drifting slowly."""
    rng = np.random.default_rng(7)
    p0 = np.array([[0.0, 0.0, 1.0], [0.8, -0.5, 1.4], [-0.6, 0.7, 0.7]])[:n] + 0.05 * rng.standard_normal((n, 3))
    v0 = np.array([[0.0, 0.0, 0.0], [0.3, 0.1, -0.2], [-0.2, -0.3, 0.1]])[:n]
    rpy = np.array([[0.0, 0.0, 0.0], [0.1, -0.05, 0.3], [-0.08, 0.12, -0.2]])[:n]
    R = np.stack([euler_to_rotation(*a) for a in rpy])
    w = np.array([[0.0, 0.0, 0.0], [0.2, -0.1, 0.05], [-0.1, 0.3, 0.0]])[:n]
    return [StateEstimate(p0 + k * 0.01 * v0, v0.copy(), R.copy(), w.copy(), np.zeros((n, 3))) for k in range(STEPS)]


def fly(ctrl, ests: list[StateEstimate], af: str) -> list[tuple[np.ndarray, np.ndarray]]:
    alloc = Allocator(AIRFRAMES[af])
    out = []
    for k, est in enumerate(ests):
        t = 0.01 * k
        ref = Reference.hold(np.broadcast_to([0.0, 0.0, 1.0], (est.n, 3)), 0.0)
        cmd = ctrl.safe_update(t, est, ref)
        ctrl.applied(t, alloc.speeds_to_wrench(alloc(cmd.thrust, cmd.torque)))
        out.append((cmd.thrust.copy(), cmd.torque.copy()))
    return out


def build(name: str, n: int, af: str):
    return make_controller(name, VehicleModel.of(AIRFRAMES[af]), n, REQUIRED.get(name, {}))


@pytest.fixture(params=sorted(CONTROLLERS))
def name(request) -> str:
    return request.param


@pytest.fixture(params=sorted(AIRFRAMES))
def af(request) -> str:
    return request.param


def test_one_vehicle_gets_finite_commands_of_the_right_shape(name, af):
    model = VehicleModel.of(AIRFRAMES[af])
    cmds = fly(build(name, 1, af), states(1), af)
    for thrust, torque in cmds:
        assert thrust.shape == (1,) and torque.shape == (1, 3)
        assert np.isfinite(thrust).all() and np.isfinite(torque).all()
        assert 0.3 * model.mass * model.gravity < thrust[0] < 3 * model.mass * model.gravity


def test_three_vehicles_are_each_controlled_on_their_own_state(name, af):
    try:
        ctrl = build(name, 3, af)
    except ConfigError as e:  # a controller may refuse a batch, but must say so clearly
        assert e.field == "n" and "vehicle" in str(e)
        return
    batch = fly(ctrl, states(3), af)
    for thrust, torque in batch:
        assert thrust.shape == (3,) and torque.shape == (3, 3)
        assert np.isfinite(thrust).all() and np.isfinite(torque).all()
    # Different states give different commands …
    thrust, torque = batch[-1]
    rows = np.column_stack([thrust, torque])
    assert np.linalg.norm(rows[0] - rows[1]) > 1e-6 and np.linalg.norm(rows[1] - rows[2]) > 1e-6
    # … and each vehicle's are those it would get flying alone.
    for i in range(3):
        alone = fly(build(name, 1, af), [StateEstimate(*(a[i : i + 1] for a in _fields(e))) for e in states(3)], af)
        for (tb, qb), (ta, qa) in zip(batch, alone, strict=True):
            np.testing.assert_allclose(tb[i], ta[0], rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(qb[i], qa[0], rtol=1e-9, atol=1e-9)


def _fields(e: StateEstimate) -> tuple[np.ndarray, ...]:
    return e.position, e.velocity, e.attitude, e.angular_velocity, e.acceleration


def test_reset_forgets_everything(name, af):
    ctrl = build(name, 1, af)
    first = fly(ctrl, states(1), af)
    ctrl.reset()
    again = fly(ctrl, states(1), af)
    for (t1, q1), (t2, q2) in zip(first, again, strict=True):
        np.testing.assert_allclose(t1, t2, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(q1, q2, rtol=1e-12, atol=1e-12)


def test_every_controller_is_described():
    from rotorswarm.control import controller_descriptions

    for name, desc in controller_descriptions().items():
        assert len(desc) > 10, name
