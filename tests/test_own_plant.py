"""Bring your own plant (issue 13, items 3 and 4): a rotorswarm controller flies a vehicle simulated by
code that is not rotorswarm's, through the validated constructors only.

The plant below is written from the textbook rigid body (Newton–Euler with a unit quaternion,
``q̇ = ½ q ⊗ (0, ω)``), its rotors from first principles (``F_i = c_T ω_i²`` along body z at ``r_i``,
reaction torque ``spin_i c_Q ω_i²``), and integrated with ``scipy.integrate.solve_ivp`` — none of
``rotorswarm.vehicle.dynamics``. A rotorswarm controller sees it only through
:meth:`StateEstimate.from_state`, :meth:`Reference.from_flat_outputs` and
:meth:`Airframe.from_rotors`, and is told the applied wrench every step. A constant push acts on the
plant, which the controllers know nothing of: RobOR+'s wrench observer must find it.

Also here: the named errors of those constructors (bad input is refused before any controller runs,
with the same field names as the TOML loader), a controller with a wrench observer refusing to run
without the applied wrench, and ``import rotorswarm.control`` loading no heavy dependency.
"""

from __future__ import annotations

import copy
import json
import runpy
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from rotorswarm.control import ControllerError, Reference, StateEstimate, VehicleModel, make_controller
from rotorswarm.errors import ConfigError
from rotorswarm.vehicle.airframe import Airframe, Motor, airframe_from_table, builtin_airframe_dir, load_airframe
from rotorswarm.vehicle.allocation import Allocator, allocation_matrix

ROOT = Path(__file__).resolve().parents[1]
G = 9.81
DT = 0.01  # control period (s)
HOVER_S = 4.0  # hover at the circle's start, then one circle
RADIUS, SPEED = 1.0, 1.5  # a 1 m circle at 1.5 m/s
CENTRE = np.array([0.0, 0.0, 1.5])
PUSH = np.array([0.8, -0.5, 0.3])  # N, world frame: an external force the controllers are not told of

# An X quadrotor of 1.5 kg (arms at ±45°, ±135°), described the way another simulator would.
ARM = 0.25
POSITIONS = ARM * np.array([[1, 1, 0], [-1, -1, 0], [1, -1, 0], [-1, 1, 0]]) / np.sqrt(2)
SPINS = np.array([1, 1, -1, -1])
MASS, INERTIA = 1.5, np.diag([0.03, 0.03, 0.05])
C_T, C_Q = 1.9e-5, 2.7e-7


def airframe() -> Airframe:
    return Airframe.from_rotors(
        "x-quad", MASS, np.diag(INERTIA), POSITIONS, SPINS, C_T, C_Q, motor=Motor(0.0, 900.0, 0.0)
    )


# -- the independent plant -------------------------------------------------------------------------------
def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (body to world) of the unit quaternion ``(w, x, y, z)``."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotor_wrench(speeds: np.ndarray) -> tuple[float, np.ndarray]:
    """Collective thrust (N) and body torque (N m) of rotor speeds (rad/s), from first principles."""
    f = C_T * speeds**2
    torque = sum(np.cross(r, [0.0, 0.0, fi]) for r, fi in zip(POSITIONS, f, strict=True))
    torque = torque + np.array([0.0, 0.0, np.sum(SPINS * C_Q * speeds**2)])
    return float(np.sum(f)), torque


def rigid_body(t: float, x: np.ndarray, thrust: float, torque: np.ndarray) -> np.ndarray:
    """Newton–Euler with a quaternion: x = (p, v, q_wxyz, ω_body), z up, gravity −g e3, plus ``PUSH``."""
    v, q, w = x[3:6], x[6:10], x[10:13]
    acc = quat_to_matrix(q) @ np.array([0.0, 0.0, thrust]) / MASS - np.array([0.0, 0.0, G]) + PUSH / MASS
    qw, qv = q[0], q[1:]
    dq = 0.5 * np.concatenate([[-qv @ w], qw * w + np.cross(qv, w)])
    dw = np.linalg.solve(INERTIA, torque - np.cross(w, INERTIA @ w))
    return np.concatenate([v, acc, dq, dw])


def circle(t: float) -> dict[str, np.ndarray | float]:
    """Flat outputs: hold the circle's start, then go round it at ``SPEED`` (yaw fixed at 0)."""
    if t < HOVER_S:
        return {"position": CENTRE + [RADIUS, 0.0, 0.0]}
    w = SPEED / RADIUS
    a = w * (t - HOVER_S)
    c, s = np.cos(a), np.sin(a)
    return {
        "position": CENTRE + RADIUS * np.array([c, s, 0.0]),
        "velocity": RADIUS * w * np.array([-s, c, 0.0]),
        "acceleration": RADIUS * w**2 * np.array([-c, -s, 0.0]),
        "jerk": RADIUS * w**3 * np.array([s, -c, 0.0]),
        "snap": RADIUS * w**4 * np.array([c, s, 0.0]),
    }


@dataclass
class Flight:
    t: np.ndarray
    position: np.ndarray
    reference: np.ndarray
    force_estimate: np.ndarray | None

    def errors(self, t0: float, t1: float) -> np.ndarray:
        keep = (self.t >= t0) & (self.t < t1)
        return np.linalg.norm(self.position[keep] - self.reference[keep], axis=1)


def fly(controller: str, duration: float) -> Flight:
    """Fly ``controller`` on the independent plant for ``duration`` s, from rest at the first reference."""
    af = airframe()
    ctrl = make_controller(controller, VehicleModel.of(af), n=1)
    alloc = Allocator(af)
    x = np.concatenate([circle(0.0)["position"], np.zeros(3), [1.0, 0.0, 0.0, 0.0], np.zeros(3)])
    wrench = None
    ts, ps, refs, bfs = [], [], [], []
    for k in range(round(duration / DT)):
        t = k * DT
        est = StateEstimate.from_state(x[0:3], x[3:6], x[6:10], x[10:13], quaternion_order="wxyz")
        ref = Reference.from_flat_outputs(**circle(t))
        cmd = ctrl.safe_update(t, est, ref, applied=wrench)
        speeds = alloc(cmd.thrust, cmd.torque)[0]
        wrench = alloc.speeds_to_wrench(speeds[None])  # what the rotors will produce, told at the next step
        thrust, torque = rotor_wrench(speeds)
        sol = solve_ivp(rigid_body, (t, t + DT), x, args=(thrust, torque), rtol=1e-7, atol=1e-9)
        x = sol.y[:, -1]
        x[6:10] /= np.linalg.norm(x[6:10])  # the plant keeps its own quaternion unit
        ts.append(t)
        ps.append(est.position[0])
        refs.append(ref.position[0])
        bfs.append(ctrl.telemetry.get("force_estimate", np.full((1, 3), np.nan))[0])
    return Flight(np.array(ts), np.array(ps), np.array(refs), np.array(bfs))


CIRCLE_END = HOVER_S + 2 * np.pi * RADIUS / SPEED  # one revolution


@pytest.fixture(scope="module")
def flights() -> dict[str, Flight]:
    return {name: fly(name, CIRCLE_END) for name in ("geotrack", "robor+")}


def test_the_plant_is_not_rotorswarms_own():
    """The plant's rotors agree with rotorswarm's allocation for the airframe built from the same data
    (so the test checks conventions, it does not share them)."""
    af = airframe()
    speeds = np.array([400.0, 420.0, 410.0, 430.0])
    thrust, torque = rotor_wrench(speeds)
    np.testing.assert_allclose(allocation_matrix(af) @ speeds**2, [thrust, *torque], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", ["geotrack", "robor+"])
def test_a_rotorswarm_controller_hovers_on_an_outside_plant(flights, name):
    err = flights[name].errors(2.0, HOVER_S)  # after the start-up transient
    assert np.isfinite(err).all()
    # GeoTrack has no integral: the 1 N push leaves an offset of about |PUSH| / k_x = 8 cm.
    assert err.max() < (0.2 if name == "geotrack" else 0.05)


@pytest.mark.parametrize("name", ["geotrack", "robor+"])
def test_a_rotorswarm_controller_tracks_a_circle_on_an_outside_plant(flights, name):
    err = flights[name].errors(HOVER_S, CIRCLE_END)
    settled = flights[name].errors(HOVER_S + 1.5, CIRCLE_END)  # after the jump from rest to 1.5 m/s
    assert err.max() < 0.6
    assert np.sqrt(np.mean(settled**2)) < (0.25 if name == "geotrack" else 0.1)


def test_robor_plus_learns_the_unknown_push_from_the_applied_wrench(flights):
    """The observer's force estimate converges to the push: only possible if the applied wrench reached it."""
    f = flights["robor+"]
    b = f.force_estimate[(f.t > 2.0) & (f.t < HOVER_S)].mean(axis=0)
    np.testing.assert_allclose(b, PUSH, atol=0.15)
    assert f.errors(2.0, HOVER_S).mean() < 0.5 * flights["geotrack"].errors(2.0, HOVER_S).mean()


def test_the_api_doc_shows_the_example():
    example = (ROOT / "examples" / "own_plant.py").read_text()
    code = example[example.index("import numpy") :]
    assert f"```python\n{code}```" in (ROOT / "docs" / "api.md").read_text()


def test_the_example_flies(capsys):
    runpy.run_path(str(ROOT / "examples" / "own_plant.py"), run_name="__main__")
    out = capsys.readouterr().out
    rmse = float(out.split("RMSE")[1].split()[0])
    assert 0.0 < rmse < 0.2


# -- a controller with an observer cannot be left blind --------------------------------------------------
def _est() -> StateEstimate:
    return StateEstimate.from_state(
        [0.0, 0.0, 1.0], np.zeros(3), [1.0, 0.0, 0.0, 0.0], np.zeros(3), quaternion_order="wxyz"
    )


@pytest.mark.parametrize("name", ["robor+", "robust-mpc"])
def test_a_controller_whose_applied_wrench_was_never_given_cannot_run_silently(name):
    ctrl = make_controller(name, VehicleModel.of(airframe()), n=1)
    assert ctrl.observes_wrench
    ref = Reference.hold([0.0, 0.0, 1.0])
    ctrl.safe_update(0.0, _est(), ref)
    with pytest.raises(ControllerError) as exc:
        ctrl.safe_update(0.01, _est(), ref)
    assert exc.value.field == "applied" and "applied(t, wrench)" in str(exc.value)
    with pytest.raises(ControllerError):  # calling update directly is no way round it
        ctrl.update(0.01, _est(), ref)


@pytest.mark.parametrize("name", ["robor+", "robust-mpc"])
def test_the_applied_wrench_given_either_way_lets_the_controller_run(name):
    model = VehicleModel.of(airframe())
    ref = Reference.hold([0.0, 0.0, 1.0])
    hover = np.array([[MASS * G, 0.0, 0.0, 0.0]])
    by_call, by_argument = make_controller(name, model, n=1), make_controller(name, model, n=1)
    for k in range(5):
        a = by_call.safe_update(0.01 * k, _est(), ref)
        by_call.applied(0.01 * k, hover)
        b = by_argument.safe_update(0.01 * k, _est(), ref, applied=None if k == 0 else hover)
        np.testing.assert_array_equal(a.thrust, b.thrust)
        np.testing.assert_array_equal(a.torque, b.torque)
    by_call.reset()  # a reset forgets the step that waits for its wrench
    by_call.safe_update(0.0, _est(), ref)


def test_a_wrench_of_the_wrong_shape_is_refused():
    ctrl = make_controller("robor+", VehicleModel.of(airframe()), n=1)
    ctrl.safe_update(0.0, _est(), Reference.hold([0.0, 0.0, 1.0]))
    with pytest.raises(ConfigError) as exc:
        ctrl.applied(0.0, np.zeros((1, 3)))
    assert exc.value.field == "applied.wrench"
    with pytest.raises(ConfigError):
        ctrl.applied(0.0, np.full((1, 4), np.nan))
    # The wrench of measured rotor speeds (ESC telemetry) is checked the same way, under its own name.
    good = np.array([[15.0, 0.0, 0.0, 0.0]])
    for bad in (np.zeros((2, 4)), np.array([[np.inf, 0.0, 0.0, 0.0]])):
        with pytest.raises(ConfigError) as exc:
            ctrl.applied(0.0, good, measured=bad)
        assert exc.value.field == "applied.measured"


@pytest.mark.parametrize("name", ["geotrack", "robor", "mpc"])
def test_controllers_without_an_observer_do_not_need_the_wrench(name):
    ctrl = make_controller(name, VehicleModel.of(airframe()), n=1)
    assert not ctrl.observes_wrench
    for k in range(3):
        assert np.isfinite(ctrl.safe_update(0.01 * k, _est(), Reference.hold([0.0, 0.0, 1.0])).thrust).all()


# -- bad input: named errors before any controller runs --------------------------------------------------
GOOD_STATE = {"position": [0.0, 0.0, 1.0], "velocity": [0.1, 0.0, 0.0], "quaternion": [1.0, 0.0, 0.0, 0.0]}


def _state(**changes) -> StateEstimate:
    kw = {**GOOD_STATE, "body_rates": [0.0, 0.0, 0.1], "quaternion_order": "wxyz", **changes}
    return StateEstimate.from_state(**kw)


@pytest.mark.parametrize(
    ("changes", "field", "words"),
    [
        ({"position": [0.0, np.nan, 1.0]}, "position", "finite"),
        ({"velocity": [0.0, 0.0, np.inf]}, "velocity", "finite"),
        ({"body_rates": [np.nan, 0.0, 0.0]}, "body_rates", "finite"),
        ({"acceleration": [0.0, 0.0, np.nan]}, "acceleration", "finite"),
        ({"quaternion": [1.0, 0.1, 0.0, 0.0]}, "quaternion", "unit"),
        ({"quaternion": [0.0, 0.0, 0.0, 0.0]}, "quaternion", "unit"),
        ({"quaternion": [1.0, 0.0, 0.0]}, "quaternion", "shape"),
        ({"position": [0.0, 0.0]}, "position", "shape"),
        ({"velocity": np.zeros((2, 3))}, "velocity", "rows"),
        ({"body_rates": np.zeros((1, 1, 3))}, "body_rates", "shape"),
        ({"quaternion_order": "zyxw"}, "quaternion_order", "wxyz"),
    ],
)
def test_a_bad_state_is_refused_naming_the_field(changes, field, words):
    with pytest.raises(ConfigError) as exc:
        _state(**changes)
    assert exc.value.field == field and words in str(exc.value)


def test_the_quaternion_order_is_required_and_means_what_it_says():
    with pytest.raises(TypeError):
        StateEstimate.from_state(GOOD_STATE["position"], np.zeros(3), [1.0, 0.0, 0.0, 0.0], np.zeros(3))
    a = 0.3  # a yaw of 0.3 rad: the same rotation in both orders
    q = np.array([np.cos(a / 2), 0.0, 0.0, np.sin(a / 2)])
    wxyz = _state(quaternion=q).attitude[0]
    xyzw = _state(quaternion=np.roll(q, -1), quaternion_order="xyzw").attitude[0]
    np.testing.assert_allclose(wxyz, quat_to_matrix(q), atol=1e-12)
    np.testing.assert_allclose(xyzw, wxyz, atol=1e-12)
    # within the tolerance a slightly long quaternion is normalised, not refused
    np.testing.assert_allclose(_state(quaternion=q * (1 + 5e-4)).attitude[0], wxyz, atol=1e-12)


def test_a_batch_of_states_and_flat_outputs():
    n = 3
    est = StateEstimate.from_state(
        np.ones((n, 3)), np.zeros((n, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)), np.zeros(3), quaternion_order="xyzw"
    )
    assert est.n == n and est.attitude.shape == (n, 3, 3) and est.angular_velocity.shape == (n, 3)
    ref = Reference.from_flat_outputs(np.ones((n, 3)), velocity=[1.0, 0.0, 0.0], yaw=[0.0, 0.1, 0.2])
    assert ref.position.shape == ref.snap.shape == (n, 3) and ref.yaw.shape == ref.yaw_rate.shape == (n,)
    np.testing.assert_array_equal(ref.velocity[:, 0], 1.0)
    one = Reference.from_flat_outputs([1.0, 2.0, 3.0], yaw=0.5)
    assert one.position.shape == (1, 3) and one.yaw.tolist() == [0.5] and not one.jerk.any()


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"position": [0.0, 0.0]}, "position"),
        ({"position": [0.0, 0.0, 1.0], "velocity": [np.nan, 0.0, 0.0]}, "velocity"),
        ({"position": np.zeros((2, 3)), "snap": np.zeros((3, 3))}, "snap"),
        ({"position": [0.0, 0.0, 1.0], "yaw": np.nan}, "yaw"),
        ({"position": np.zeros((2, 3)), "yaw_rate": [0.0, 0.0, 0.0]}, "yaw_rate"),
        ({"position": "here"}, "position"),
    ],
)
def test_bad_flat_outputs_are_refused_naming_the_field(kw, field):
    with pytest.raises(ConfigError) as exc:
        Reference.from_flat_outputs(**kw)
    assert exc.value.field == field


# Each mistake made in code (Airframe.from_rotors) and in a TOML file: the same field, the same message.
QUADROXL = tomllib.loads((builtin_airframe_dir() / "quadroxl.toml").read_text())
XL_POSITIONS = 0.29 * np.array([[1, 0, 0], [-1, 0, 0], [0, -1, 0], [0, 1, 0]])
XL = {
    "name": "QuadroXL",
    "mass": 1.605,
    "inertia": [0.027, 0.026, 0.047],
    "positions": XL_POSITIONS,
    "spins": [1, 1, -1, -1],
    "c_T": 1.938e-5,
    "c_Q": 2.688e-7,
}


def _collinear(d: dict) -> None:
    for r, x in zip(d["rotors"], (-0.3, -0.1, 0.1, 0.3), strict=True):
        r.update(angle_deg=0.0, arm_m=abs(x)) if x > 0 else r.update(angle_deg=180.0, arm_m=-x)


def _nan_rotor(d: dict) -> None:
    d["rotors"][2]["c_T"] = float("nan")


MISTAKES = {
    "zero mass": ({"mass": 0.0}, lambda d: d.update(mass_kg=0.0), "mass_kg"),
    "negative mass": ({"mass": -1.2}, lambda d: d.update(mass_kg=-1.2), "mass_kg"),
    "indefinite inertia": (
        {"inertia": [0.027, -0.026, 0.047]},
        lambda d: d.update(inertia_kg_m2=[0.027, -0.026, 0.047]),
        "inertia_kg_m2",
    ),
    "collinear rotors": (
        {"positions": [[-0.3, 0, 0], [-0.1, 0, 0], [0.1, 0, 0], [0.3, 0, 0]]},
        _collinear,
        "rotors",
    ),
    "NaN coefficient": ({"c_T": [1.938e-5, 1.938e-5, np.nan, 1.938e-5]}, _nan_rotor, "rotors[2].c_T"),
}


@pytest.mark.parametrize("mistake", sorted(MISTAKES))
def test_an_airframe_built_in_code_gets_the_toml_loaders_error(mistake):
    in_code, in_file, field = MISTAKES[mistake]
    with pytest.raises(ConfigError) as from_code:
        Airframe.from_rotors(**{**XL, **in_code})
    table = copy.deepcopy(QUADROXL)
    in_file(table)
    with pytest.raises(ConfigError) as from_file:
        airframe_from_table(table, "mine.toml")
    assert from_code.value.field == from_file.value.field == field
    assert from_file.value.source == "mine.toml"
    assert str(from_file.value) == f"mine.toml: {from_code.value}"


def test_the_dataclass_validates_itself_not_only_the_loader():
    good = Airframe.from_rotors(**XL)
    from dataclasses import replace

    with pytest.raises(ConfigError) as exc:
        replace(good, mass=float("nan"))
    assert exc.value.field == "mass_kg"
    with pytest.raises(ConfigError) as exc:
        good.with_inertia(np.diag([0.027, 0.026, 0.0]))
    assert exc.value.field == "inertia_kg_m2"
    with pytest.raises(ConfigError) as exc:
        Airframe.from_rotors(**{**XL, "positions": XL_POSITIONS[:3], "spins": [1, 1, -1]})
    assert exc.value.field == "rotors" and "at least 4" in str(exc.value)
    with pytest.raises(ConfigError) as exc:
        Airframe.from_rotors(**{**XL, "spins": [1, 1, -1, 0]})
    assert exc.value.field == "rotors[3].spin"


def test_an_airframe_from_rotor_positions_allocates_like_the_toml_one():
    """Rotor positions, spins and coefficients alone (no motor, no drag) give QuadroXL's allocation."""
    mine, theirs = Airframe.from_rotors(**XL), load_airframe("quadroxl")
    np.testing.assert_allclose(allocation_matrix(mine), allocation_matrix(theirs), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(mine.rotor_positions, XL_POSITIONS, atol=1e-15)
    speeds = Allocator(mine)(np.array([mine.mass * G]), np.zeros((1, 3)))
    np.testing.assert_allclose(speeds, mine.hover_speed(), rtol=1e-9)


# -- import rotorswarm.control is cheap --------------------------------------------------------------------
def test_importing_the_controllers_loads_no_heavy_dependency_until_one_is_built():
    heavy = ("numba", "scipy", "casadi", "daqp")
    code = (
        "import json, sys, rotorswarm.control as c; "
        "names, descriptions = list(c.CONTROLLERS), c.controller_descriptions(); "
        f"before = [m for m in {heavy!r} if m in sys.modules]; "
        "c.make_controller('geotrack', c.VehicleModel(1.0, [[0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.02]])); "
        "print(json.dumps([before, 'numba' in sys.modules, names]))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    before, numba_after, names = json.loads(out.stdout)
    assert before == [] and numba_after
    assert {"geotrack", "robor+", "robust-mpc", "obstacle-mpc"} <= set(names)


def test_the_deferred_builtin_entries_match_their_modules():
    """Names and descriptions known before import are those the modules register."""
    from rotorswarm.control.registry import BUILTIN, CONTROLLERS

    for d in BUILTIN:
        entry = CONTROLLERS.entry(d.name)
        assert (entry.cls.__module__, entry.cls.__qualname__, entry.description) == (
            d.module,
            d.qualname,
            d.description,
        )
