"""Rigid-body dynamics, allocation and airframe files."""

from dataclasses import replace

import numpy as np
import pytest

from rotorswarm.config import load_toml
from rotorswarm.errors import ConfigError
from rotorswarm.geometry import expm_so3
from rotorswarm.vehicle.airframe import (
    airframe_from_table,
    builtin_airframe_dir,
    list_airframes,
    load_airframe,
)
from rotorswarm.vehicle.allocation import Allocator, allocation_matrix, force_allocation_matrix
from rotorswarm.vehicle.dynamics import Multirotors, PlantParameters, derivative_reference, make_state


def test_free_rigid_body_conserves_angular_momentum_and_energy(quad):
    """Torque-free tumbling (rotors off, no gravity, no drag): |L| = |R J ω| and ½ωᵀJω are constant."""
    af = replace(quad, inertia=np.diag([0.027, 0.036, 0.047]), drag_linear=np.zeros(3), drag_quadratic=0.0)
    params = PlantParameters.from_airframes(af, 3, gravity=0.0)
    w0 = np.array([[3.0, 0.2, 0.1], [0.05, 4.0, 0.1], [1.0, -2.0, 3.0]])  # near the intermediate axis too
    state = make_state(3, 4, attitude=expm_so3(np.array([0.3, -0.2, 1.0])), angular_velocity=w0)
    plant = Multirotors(params, state, dt=1e-3)
    J = af.inertia

    def invariants():
        w = plant.angular_velocity
        L = np.einsum("nij,nj->ni", plant.attitude, w @ J.T)
        return np.linalg.norm(L, axis=1), 0.5 * np.einsum("ni,ni->n", w, w @ J.T)

    L0, E0 = invariants()
    wmax = []
    for _ in range(20):  # 20 s
        plant.step(np.zeros((3, 4)), 1000)
        wmax.append(np.abs(plant.angular_velocity[1]).max())
    L1, E1 = invariants()
    np.testing.assert_allclose(L1, L0, rtol=1e-8)
    np.testing.assert_allclose(E1, E0, rtol=1e-8)
    R = plant.attitude
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    # The body spun near its intermediate axis really tumbles (the test is not trivially static).
    assert plant.angular_velocity[1, 1] < 3.9 or np.abs(plant.angular_velocity[1, [0, 2]]).max() > 0.5


@pytest.mark.parametrize("name", ["quad", "hexa"])
def test_hover_at_exact_hover_thrust_stays_put(name, request):
    af = request.getfixturevalue(name)
    plant = Multirotors(
        PlantParameters.from_airframes(af, 2),
        make_state(2, af.n_rotors, position=[0.0, 0.0, 1.0], rotor_speed=af.hover_speed()),
    )
    plant.step(np.full((2, af.n_rotors), af.hover_speed()), 10_000)  # 10 s
    np.testing.assert_allclose(plant.position, [[0, 0, 1.0]] * 2, atol=1e-9)
    np.testing.assert_allclose(plant.velocity, 0.0, atol=1e-9)
    np.testing.assert_allclose(plant.attitude, np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-9)


def test_compiled_kernel_matches_numpy_reference(quad):
    """One RK4 step of the kernel against RK4 on the independent numpy right-hand side."""
    rng = np.random.default_rng(3)
    n = 5
    params = PlantParameters.from_airframes(
        quad,
        n,
        com_offset=rng.normal(0, 0.01, (n, 3)),
        thrust_tilt=rng.normal(0, 0.05, (n, 2)),
        efficiency=0.9,
    )
    state = make_state(
        n,
        4,
        position=rng.normal(size=(n, 3)),
        velocity=rng.normal(size=(n, 3)),
        attitude=expm_so3(rng.normal(size=(n, 3))),
        angular_velocity=rng.normal(size=(n, 3)),
        rotor_speed=rng.uniform(300, 600, (n, 4)),
    )
    plant = Multirotors(params, state.copy(), dt=1e-3)
    plant.ground_z = -np.inf  # the free dynamics (some start below z = 0)
    cmd = rng.uniform(200, 700, (n, 4))
    plant.f_ext[:] = rng.normal(size=(n, 3))
    plant.tau_ext[:] = rng.normal(0, 0.1, (n, 3))
    plant.wind[:] = rng.normal(size=(n, 3))
    plant.step(cmd, 1)

    def f(s):
        return derivative_reference(s, params, cmd, plant.f_ext, plant.tau_ext, plant.wind)

    h = 1e-3
    k1 = f(state)
    k2 = f(state + h / 2 * k1)
    k3 = f(state + h / 2 * k2)
    k4 = f(state + h * k3)
    expected = state + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    # The kernel also re-orthonormalises R, which moves it by O(h^5) here.
    np.testing.assert_allclose(plant.state, expected, atol=1e-9)


def test_threaded_and_serial_kernels_agree_bit_for_bit(hexa):
    """``Multirotors.parallel`` only changes which cores integrate the vehicles, never the numbers."""
    rng = np.random.default_rng(5)
    n = 80
    params = PlantParameters.from_airframes(hexa, n, com_offset=rng.normal(0, 0.01, (n, 3)))
    state = make_state(
        n,
        6,
        position=rng.normal(size=(n, 3)),
        attitude=expm_so3(rng.normal(0, 0.3, size=(n, 3))),
        angular_velocity=rng.normal(size=(n, 3)),
        rotor_speed=rng.uniform(300, 600, (n, 6)),
    )
    plants = [Multirotors(params, state.copy()) for _ in range(2)]
    plants[1].parallel = True
    cmd = rng.uniform(200, 700, (n, 6))
    for p in plants:
        p.wind[:] = 0.5
        p.step(cmd, 7)
    np.testing.assert_array_equal(plants[0].state, plants[1].state)
    np.testing.assert_array_equal(plants[0].acceleration, plants[1].acceleration)


def test_a_vehicle_integrated_in_a_block_equals_it_integrated_alone(hexa):
    """The kernel integrates vehicles in SIMD blocks: no vehicle's numbers depend on its block-mates or on
    where the blocks split (70 vehicles: two full blocks and a partial one, some on the ground)."""
    rng = np.random.default_rng(8)
    n = 70
    com = rng.normal(0, 0.01, (n, 3))
    params = PlantParameters.from_airframes(hexa, n, com_offset=com)
    pos = rng.normal(size=(n, 3))
    pos[::9, 2] = 0.0  # resting on the ground
    state = make_state(
        n,
        6,
        position=pos,
        attitude=expm_so3(rng.normal(0, 0.3, size=(n, 3))),
        angular_velocity=rng.normal(size=(n, 3)),
        rotor_speed=rng.uniform(300, 600, (n, 6)),
    )
    cmd = rng.uniform(200, 700, (n, 6))
    wind = rng.normal(size=(n, 3))
    together = Multirotors(params, state.copy())
    together.wind[:] = wind
    together.step(cmd, 9)
    for i in (0, 31, 32, 45, 64, 69):
        one = PlantParameters.from_airframes(hexa, 1, com_offset=com[i : i + 1])
        alone = Multirotors(one, state[i : i + 1].copy())
        alone.wind[:] = wind[i]
        alone.step(cmd[i : i + 1], 9)
        np.testing.assert_array_equal(alone.state[0], together.state[i])
        np.testing.assert_array_equal(alone.acceleration[0], together.acceleration[i])
        assert alone.on_ground[0] == together.on_ground[i]


def test_motor_lag_and_efficiency(quad):
    """First-order lag to η·command: after one time constant the speed is 63 % of the way."""
    params = PlantParameters.from_airframes(quad, 1, efficiency=0.9, gravity=0.0)
    plant = Multirotors(params, make_state(1, 4, rotor_speed=0.0))
    tau = quad.motor.time_constant
    plant.step(np.full((1, 4), 500.0), round(tau / 1e-3))
    np.testing.assert_allclose(plant.rotor_speed, 0.9 * 500 * (1 - np.exp(-1)), rtol=1e-3)
    plant.step(np.full((1, 4), 5000.0), 2000)  # commands above the limit saturate at omega_max
    np.testing.assert_allclose(plant.rotor_speed, quad.motor.omega_max, rtol=1e-6)


def test_quadrotor_allocation_is_2_7_and_2_8(quad):
    d, km, cT, cQ = 0.29, quad.c_Q[0] / quad.c_T[0], quad.c_T[0], quad.c_Q[0]
    expected = np.array([[1, 1, 1, 1], [0, 0, -d, d], [-d, d, 0, 0], [km, km, -km, -km]])
    np.testing.assert_allclose(force_allocation_matrix(quad), expected, atol=1e-15)
    # (2.8): c_T d (ω4² − ω3²), c_T d (ω2² − ω1²), c_Q (ω1² + ω2² − ω3² − ω4²)
    w2 = np.array([1.0, 2.0, 3.0, 4.0])
    T, tx, ty, tz = allocation_matrix(quad) @ w2
    np.testing.assert_allclose([T, tx, ty, tz], [cT * 10, cT * d * (4 - 3), cT * d * (2 - 1), cQ * (1 + 2 - 3 - 4)])


def test_hexarotor_allocation_is_2_9(hexa):
    d, km = 0.215, hexa.c_Q[0] / hexa.c_T[0]
    s, c = np.sin(np.pi / 6), np.cos(np.pi / 6)
    expected = np.array(
        [
            [1, 1, 1, 1, 1, 1],
            [d * s, -d * s, -d, -d * s, d * s, d],
            [-d * c, -d * c, 0, d * c, d * c, 0],
            [km, -km, -km, -km, km, km],
        ]
    )
    np.testing.assert_allclose(force_allocation_matrix(hexa), expected, atol=1e-15)


@pytest.mark.parametrize("name", ["quad", "hexa"])
def test_allocation_composed_with_its_inverse_is_identity(name, request):
    af = request.getfixturevalue(name)
    B = allocation_matrix(af)
    alloc = Allocator(af)
    np.testing.assert_allclose(B @ alloc.B_pinv, np.eye(4), atol=1e-9)
    # And through the allocator, for wrenches inside the motor limits.
    rng = np.random.default_rng(1)
    T = rng.uniform(0.8, 1.2, 50) * af.mass * 9.81
    tau = rng.normal(0, 0.05, (50, 3)) * np.array([1, 1, 0.2])
    w = alloc(T, tau)
    np.testing.assert_allclose(alloc.speeds_to_wrench(w), np.column_stack([T, tau]), rtol=1e-9, atol=1e-9)
    assert alloc.saturated_count == 0


def test_allocator_saturates_counts_and_never_emits_nan(quad):
    alloc = Allocator(quad)
    w = alloc(np.array([200.0, np.nan, 15.0]), np.array([[0, 0, 0], [0, 0, 0], [0, 0, 50.0]]))
    assert np.isfinite(w).all()
    assert (w <= quad.motor.omega_max + 1e-9).all() and (w >= quad.motor.omega_min - 1e-9).all()
    assert alloc.saturated_count == 3
    assert alloc.yaw_limited_count >= 1


def test_builtin_airframes_load_and_match_the_tables():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        afs = {n: load_airframe(n) for n in list_airframes()}
    thesis = {"quadroxl", "quadroxl_camera", "quadrol", "hexarotor"}  # the others: tests/test_airframe_scales.py
    assert thesis <= set(afs)
    assert afs["quadroxl"].mass == 1.605 and afs["quadroxl_camera"].mass == 1.715
    assert afs["quadrol"].mass == 1.055 and afs["hexarotor"].mass == 1.588
    np.testing.assert_allclose(np.diag(afs["quadrol"].inertia), [0.022, 0.021, 0.042])
    assert afs["hexarotor"].c_T[0] == 8.549e-6 and afs["quadroxl"].c_T[0] == 1.938e-5
    for name in thesis:
        assert afs[name].max_thrust() > 2 * afs[name].mass * 9.81


def _table():
    return load_toml(builtin_airframe_dir() / "quadroxl.toml")


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda t: t.pop("mass_kg"), "mass_kg"),
        (lambda t: t.__setitem__("mass_kg", -1.0), "mass_kg"),
        (lambda t: t.__setitem__("mass_kg", float("nan")), "mass_kg"),
        (lambda t: t.__setitem__("inertia_kg_m2", [0.1, -0.2, 0.3]), "inertia_kg_m2"),
        (lambda t: t.__setitem__("inertia_kg_m2", [[1, 2, 0], [2, 1, 0], [0, 0, 1]]), "inertia_kg_m2"),
        (lambda t: t["motor"].pop("omega_max_rad_s"), "motor.omega_max_rad_s"),
        (lambda t: t["motor"].__setitem__("omega_max_rad_s", 300.0), "motor.omega_max_rad_s"),
        (lambda t: t["rotors"][2].__setitem__("spin", 2), "rotors[2].spin"),
        (lambda t: t.__setitem__("rotors", t["rotors"][:3]), "rotors"),
        (lambda t: t.__setitem__("colour", "red"), "colour"),
        (lambda t: t["propeller"].__setitem__("c_T", "big"), "propeller.c_T"),
    ],
)
def test_bad_airframe_files_name_the_field(mutate, field):
    t = _table()
    mutate(t)
    with pytest.raises(ConfigError) as exc:
        airframe_from_table(t, source="my.toml")
    assert exc.value.field == field
    assert str(exc.value).startswith("my.toml: " + field)


def test_unknown_airframe_name():
    with pytest.raises(ConfigError, match="unknown airframe 'quadroXXL'"):
        load_airframe("quadroXXL")


def test_nan_in_a_state_is_refused():
    with pytest.raises(ConfigError, match="position"):
        make_state(1, 4, position=[0.0, np.nan, 1.0])
    with pytest.raises(ConfigError, match="attitude"):
        make_state(1, 4, attitude=np.diag([1.0, 1.0, -1.0]))


def test_the_ground_stops_a_falling_vehicle_and_records_the_impact(quad):
    """Free fall from 2 m (no drag, rotors off): it lands at sqrt(2 g h), rests on the ground with nothing
    sensed, and takes off again when its thrust exceeds its weight."""
    params = replace(
        PlantParameters.from_airframes(quad, 2),
        drag_linear=np.zeros((2, 3)),
        drag_quadratic=np.zeros(2),
    )
    plant = Multirotors(params, make_state(2, 4, position=np.array([[0, 0, 2.0], [1, 0, 0.0]]), rotor_speed=0.0))
    assert list(plant.on_ground) == [False, True]  # the second starts on it: no touchdown
    for _ in range(30):
        plant.step(np.zeros((2, 4)), 50)
    assert np.allclose(plant.position[:, 2], 0.0) and np.allclose(plant.velocity, 0.0)
    assert plant.on_ground.all() and list(plant.touchdowns) == [1, 0]
    assert plant.touchdown_speed[0] == pytest.approx(np.sqrt(2 * params.gravity * 2.0), rel=0.01)
    assert np.isnan(plant.touchdown_speed[1]) and plant.impact_speed[1] == 0.0
    assert np.allclose(plant.acceleration, 0.0)  # at rest: an accelerometer reads the ground's push only
    plant.step(np.full((2, 4), 1.2 * quad.hover_speed()), 1000)
    assert (plant.position[:, 2] > 0.1).all() and not plant.on_ground.any()


def test_no_ground_when_asked(quad):
    plant = Multirotors(PlantParameters.from_airframes(quad), make_state(1, 4, position=[0, 0, 1.0], rotor_speed=0.0))
    plant.ground_z = -np.inf
    plant.step(np.zeros((1, 4)), 1000)
    assert plant.position[0, 2] < -1.0 and plant.touchdowns[0] == 0


@pytest.mark.parametrize("name", ["quad", "hexa"])
def test_compiled_allocation_is_the_yaw_last_rule(name, request):
    # The allocator's kernel against its definition in numpy: ω² = B⁺(T, τx, τy, 0) + s·B⁺(0, 0, 0, τz)
    # with the largest s in [0, 1] keeping every rotor inside [ω_min², ω_max²], then clipped; counts
    # of yaw-limited and saturated commands; non-finite rows command idle and count as saturated.
    af = request.getfixturevalue(name)
    alloc = Allocator(af)
    rng = np.random.default_rng(5)
    n = 500
    T = rng.uniform(-0.2, 2.5, n) * af.mass * 9.81
    tau = rng.normal(0, 1.0, (n, 3)) * np.array([0.3, 0.3, 0.2]) * af.mass
    T[7], tau[9, 2], tau[11, 0] = np.nan, np.inf, -np.inf
    w = alloc(T, tau)
    lo, hi = af.motor.omega_min**2, af.motor.omega_max**2
    ok = np.isfinite(T) & np.isfinite(tau).all(axis=1)
    T0, tau0 = np.where(ok, T, 0.0), np.where(ok[:, None], tau, 0.0)
    base = np.column_stack([T0, tau0[:, :2], np.zeros(n)]) @ alloc.B_pinv.T
    yaw = np.outer(tau0[:, 2], alloc.B_pinv[:, 3])
    with np.errstate(divide="ignore", invalid="ignore"):
        room = np.where(yaw > 0, (hi - base) / yaw, np.where(yaw < 0, (lo - base) / yaw, np.inf))
    s = np.clip(room.min(axis=1), 0.0, 1.0)
    w2 = base + s[:, None] * yaw
    clipped = ((w2 < lo - 1e-9) | (w2 > hi + 1e-9)).any(axis=1)
    np.testing.assert_allclose(w, np.sqrt(np.clip(w2, lo, hi)), rtol=1e-12)
    assert alloc.yaw_limited_count == np.count_nonzero(s < 1) > 0
    assert alloc.saturated_count == np.count_nonzero(clipped | (s < 1) | ~ok)
    assert alloc.command_count == n and np.isfinite(w).all()
