"""Closed-loop properties of the baseline controllers (GeoTrack 2.2.3, PID 2.2.2)."""

import numpy as np
import pytest

from helpers import make_loop
from rotorswarm.control import make_controller
from rotorswarm.control.base import Command, Controller, Reference, VehicleModel
from rotorswarm.control.geotrack import GeoTrack
from rotorswarm.control.pid import CascadedPID
from rotorswarm.errors import ConfigError
from rotorswarm.geometry import euler_to_rotation, rot_x, rot_y, rotation_angle
from rotorswarm.sim.metrics import rmse
from rotorswarm.sim.runner import Simulation
from rotorswarm.trajectory import Circle, Hover


def test_geotrack_tracks_a_circle_within_2cm_with_a_perfect_model(quad):
    plant, model, alloc = make_loop(quad, position=(1.0, 0.0, 1.0), drag=False)
    traj = Circle(np.array([0.0, 0.0, 1.0]), radius=1.0, speed=1.0, ramp_s=2.0)
    res = Simulation(plant, GeoTrack(model), alloc, traj).run(15.0)
    after = res.t >= 5.0
    err = res.log["position"][after, 0] - res.log["ref_position"][after, 0]
    e = rmse(err)
    print(f"GeoTrack circle RMSE after the transient: {100 * e:.3f} cm")
    assert e < 0.02
    # The circle was really flown: the vehicle went all the way round.
    assert np.ptp(res.log["position"][after, 0, 0]) > 1.9


@pytest.mark.parametrize("axis", [0, 1])
def test_geotrack_recovers_from_170_degrees(quad, axis):
    R0 = (rot_x if axis == 0 else rot_y)(np.deg2rad(170.0))
    plant, model, alloc = make_loop(quad, position=(0.0, 0.0, 10.0), attitude=R0)
    res = Simulation(plant, GeoTrack(model), alloc, Hover(np.array([0.0, 0.0, 10.0]))).run(8.0)
    tilt = np.rad2deg(res.log["tilt"][:, 0])
    assert tilt[0] > 160
    settled = res.t >= 4.0
    print(
        f"170° flip about axis {axis}: tilt after 4 s ≤ {tilt[settled].max():.3f}°, "
        f"altitude lost {10 - res.log['position'][:, 0, 2].min():.2f} m"
    )
    assert tilt[settled].max() < 2.0
    assert np.linalg.norm(res.log["position"][-1, 0] - [0, 0, 10.0]) < 0.05


def test_geotrack_attitude_error_function_decreases_when_attitude_only(quad):
    """Lee et al.'s Ψ = ½tr(I − R_dᵀR) decreases from large errors (Ψ < 2) with zero velocities."""
    plant, model, alloc = make_loop(quad, position=(0.0, 0.0, 50.0), attitude=rot_x(np.deg2rad(120.0)))
    res = Simulation(plant, GeoTrack(model, kx=1e-6, kv=1e-6), alloc, Hover(np.array([0.0, 0.0, 50.0]))).run(3.0)
    R = euler_to_rotation(*res.log["euler"][:, 0].T)
    Rd = res.log["ctrl_attitude_ref"][:, 0]
    psi = 0.5 * (3 - np.trace(np.swapaxes(Rd, 1, 2) @ R, axis1=1, axis2=2))
    assert psi[0] > 1.4 and psi[-1] < 1e-4
    # Monotone up to integration noise at the 10 ms log step.
    assert (np.diff(psi) < 1e-6).all()


def test_mismatch_gives_a_steady_offset_and_a_3_degree_tilt(quad):
    """With the thesis's nominal mass 1.45 kg (plant 1.605), off-centre mass and crooked rotors,
    GeoTrack (no integral action) hovers off the setpoint and tilted ≈3° pitch, −1° roll."""

    def hover(**kw):
        plant, model, alloc = make_loop(quad, **{k: v for k, v in kw.items() if k != "mass"})
        if "mass" in kw:
            model = VehicleModel(kw["mass"], model.inertia)
        res = Simulation(plant, GeoTrack(model), alloc, Hover(np.array([0.0, 0.0, 1.0]))).run(8.0)
        last = res.t >= 6.0
        off = np.mean(res.log["position"][last, 0] - [0, 0, 1.0], axis=0)
        eul = np.rad2deg(np.mean(res.log["euler"][last, 0], axis=0))
        return off, eul

    off0, eul0 = hover()
    off1, eul1 = hover(mass=1.45, com_offset=np.array([0.006, -0.004, 0.0]), thrust_tilt=np.deg2rad([1.0, -3.0]))
    print(f"perfect: offset {100 * off0} cm, rpy {eul0}°;  mismatched: offset {100 * off1} cm, rpy {eul1}°")
    assert np.linalg.norm(off0) < 1e-3 and np.abs(eul0[:2]).max() < 0.05
    # Sags by the unmodelled weight over the position gain: (m − m̂) g / k_x with k_x = 8 m̂.
    predicted = -(quad.mass - 1.45) * 9.81 / (8.0 * 1.45)
    assert abs(off1[2] - predicted) < 0.15 * abs(predicted)
    assert np.linalg.norm(off1[:2]) > 0.03  # and drifts sideways to hold the crooked thrust
    assert abs(eul1[1] - 3.0) < 0.3 and abs(eul1[0] + 1.0) < 0.3


def test_pid_hovers_and_tracks_a_slow_circle(quad):
    plant, model, alloc = make_loop(quad, position=(1.0, 0.0, 1.0), drag=False)
    traj = Circle(np.array([0.0, 0.0, 1.0]), radius=1.0, speed=0.5, ramp_s=2.0)
    res = Simulation(plant, CascadedPID(model), alloc, traj).run(12.0)
    after = res.t >= 6.0
    assert rmse(res.log["position"][after, 0] - res.log["ref_position"][after, 0]) < 0.03


class _NanController(Controller):
    name = "nan"

    def update(self, t, est, ref):
        return Command(np.full(est.n, np.nan), np.full((est.n, 3), np.nan))


def test_a_nan_command_is_replaced_and_counted(quad):
    plant, model, alloc = make_loop(quad)
    c = _NanController(model)
    res = Simulation(plant, c, alloc, Hover(np.array([0.0, 0.0, 1.0]))).run(0.5)
    assert np.isfinite(res.log["rotor_cmd"]).all()
    assert res.info["nonfinite_commands"] == c.nonfinite_count > 0


@pytest.mark.parametrize(
    ("name", "params", "field"),
    [
        ("geotrack", {"kx": -1.0}, "geotrack.kx"),
        ("geotrack", {"kR": [1.0, 0.0, 1.0]}, "geotrack.kR"),
        ("pid", {"kd": float("nan")}, "pid.kd"),
        ("geotrack", {"gain": 1.0}, "controller_params.gain"),
        ("robor++", {}, "controller"),
    ],
)
def test_bad_controller_configuration_is_refused(quad, name, params, field):
    with pytest.raises(ConfigError) as exc:
        make_controller(name, VehicleModel.of(quad), 1, params)
    assert exc.value.field == field


def test_reference_hold_shapes():
    r = Reference.hold(np.array([[1.0, 2.0, 3.0]]), 0.5)
    assert r.position.shape == (1, 3) and r.yaw.shape == (1,)
    assert rotation_angle(np.eye(3)) == 0.0
