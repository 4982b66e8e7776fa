"""The autopilot under each agent (swarm/autopilot.py): fresh commands pass, late ones give a level hold on
simulation time, silence gives a physical landing on the plant's ground, and a fresh command takes over."""

from __future__ import annotations

import numpy as np
import pytest

from rotorswarm.control.base import StateEstimate
from rotorswarm.control.laws import AttitudeSetpoint
from rotorswarm.errors import ConfigError
from rotorswarm.formation.case import FormationCase, case_airframe, grid_start, onboard_model
from rotorswarm.formation.shapes import Circle
from rotorswarm.geometry import rot_x, rotation_angle
from rotorswarm.swarm.autopilot import Autopilot, AutopilotSettings, Flight
from rotorswarm.vehicle.airframe import load_airframe
from rotorswarm.vehicle.allocation import Allocator
from rotorswarm.vehicle.dynamics import Multirotors, PlantParameters, make_state

RATE = 100.0


def _setup(n: int = 2, **kw):
    case = FormationCase("ap", Circle((0, 0, 1.0), 1.0), grid_start(n, 1.5), realistic=False)
    model, _ = onboard_model(case)
    af = load_airframe(case.airframe)
    plant = Multirotors(
        PlantParameters.from_airframes(af, n),
        make_state(n, af.n_rotors, position=case.start, rotor_speed=af.hover_speed()),
    )
    return plant, Autopilot(model, Allocator(af), n, AutopilotSettings(**kw)), af


def _est(plant: Multirotors) -> StateEstimate:
    return StateEstimate(
        plant.position.copy(), plant.velocity.copy(), plant.attitude.copy(), plant.angular_velocity.copy()
    )


def _tilt_deg(plant: Multirotors) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(plant.attitude[:, 2, 2], -1, 1)))


def test_fresh_commands_pass_and_a_silent_agents_vehicle_holds_then_lands_physically():
    plant, ap, af = _setup()
    stuck = np.full((2, af.n_rotors), af.hover_speed())
    stuck[:, 0] *= 1.08  # an unbalanced command: open loop it would roll the vehicle over
    answered = np.array([0.0, 0.0])
    tilt, z = [], []
    for k in range(int(8 * RATE)):
        t = k / RATE
        if k < 100:
            answered[:] = t  # both agents answer every sample for 1 s…
        else:
            answered[0] = t  # …then agent 1 falls silent
        cmd = stuck if k >= 100 else np.full((2, af.n_rotors), af.hover_speed())
        speeds, _ = ap(t, _est(plant), cmd, answered, plant.on_ground)
        if k >= 100:
            assert np.array_equal(speeds[0], cmd[0])  # agent 0's fresh commands pass unchanged
        assert np.isfinite(speeds).all()
        plant.step(speeds, int(1000 / RATE))
        if k >= 100:
            tilt.append(_tilt_deg(plant)[1])
            z.append(plant.position[1, 2])
    assert ap.flight[1] == Flight.LANDED and plant.on_ground[1]
    assert max(tilt) < 10.0  # held level: never the flip of an open-loop hold
    assert plant.touchdowns[1] >= 1 and plant.impact_speed[1] < 0.5  # a landing, not a fall
    assert np.allclose(plant.rotor_speed[1], 0.0, atol=1.0)  # motors off on the ground
    hold = np.array(z[:40])  # the 0.4 s hold after the silence began
    assert np.abs(hold - 1.5).max() < 0.05


def test_a_fresh_command_takes_a_landed_vehicle_back():
    plant, ap, af = _setup(1)
    ap.flight[:] = Flight.LANDED
    speeds, changes = ap(1.0, _est(plant), np.full((1, af.n_rotors), 500.0), np.array([1.0]), plant.on_ground)
    assert changes == [(0, Flight.LANDED, Flight.AGENT)] and np.allclose(speeds, 500.0)


def test_a_vehicle_never_commanded_holds_where_it_is():
    plant, ap, af = _setup(1)
    for k in range(600):
        speeds, _ = ap(k / RATE, _est(plant), np.zeros((1, af.n_rotors)), np.array([-np.inf]), plant.on_ground)
        plant.step(speeds, 10)
    assert ap.flight[0] == Flight.LANDED  # no agent at all: it lands after land_after_s
    assert plant.impact_speed[0] < 0.5 and plant.on_ground[0]


@pytest.mark.parametrize(
    "kw, field",
    [
        ({"hold_after_s": 0.0}, "autopilot.hold_after_s"),
        ({"land_after_s": 0.001}, "autopilot.land_after_s"),
        ({"max_force_fraction": 1.0}, "autopilot.max_force_fraction"),
        ({"max_force_fraction": float("nan")}, "autopilot.max_force_fraction"),
    ],
)
def test_bad_settings_name_the_field(kw, field):
    with pytest.raises(ConfigError) as e:
        AutopilotSettings(**kw)
    assert e.value.field == field


INNER = 500.0


def _setpoint(n: int, thrust: np.ndarray, R: np.ndarray) -> AttitudeSetpoint:
    return AttitudeSetpoint(np.asarray(thrust, float), np.broadcast_to(R, (n, 3, 3)).copy(), np.zeros((n, 3)))


def test_attitude_mode_the_inner_loop_flies_the_agents_attitude_setpoint():
    """Attitude mode: the agent's (thrust, R_ref) is flown by the autopilot's 500 Hz SO(3) loop on the plant:
    a 15° roll setpoint is reached (< 1° after 0.4 s), with the thrust commanded, and no NaN on the way."""
    plant, _, af = _setup(1)
    model, _ = onboard_model(FormationCase("ap", Circle((0, 0, 1.0), 1.0), grid_start(1, 1.5), realistic=False))
    ap = Autopilot(model, Allocator(af), 1, AutopilotSettings(inner_hz=INNER), attitude=True)
    R_d = rot_x(np.deg2rad(15.0))
    hover = model.mass * model.gravity
    sp = _setpoint(1, [hover / np.cos(np.deg2rad(15.0))], R_d)
    err = []
    for k in range(int(0.6 * INNER)):
        t = k / INNER
        if k % 5 == 0:  # the agents' control rate, 100 Hz
            ap.decide(t, _est(plant), np.array([t]), plant.on_ground)
        speeds = ap.inner(t, _est(plant), sp)
        assert np.isfinite(speeds).all()
        plant.step(speeds, 2)
        err.append(np.degrees(rotation_angle(R_d.T @ plant.attitude[0])))
    assert ap.flight[0] == Flight.AGENT
    assert max(err[int(0.4 * INNER) :]) < 1.0, max(err[int(0.4 * INNER) :])
    thrust = Allocator(af).speeds_to_wrench(speeds)[0, 0]
    assert abs(thrust - sp.thrust[0]) < 0.02 * sp.thrust[0]


@pytest.mark.parametrize("attitude", [False, True])
def test_the_hand_back_after_a_hold_is_bumpless(attitude):
    """An agent silent for 0.3 s (a hold) whose next command differs from the hold: the rotor speeds pass
    from the autopilot's to the agent's over handback_s, each 2 ms step at most its share of the difference,
    and end exactly on the agent's command (rotor-speed mode). Without the blend they would jump at once."""
    plant, _, af = _setup(1)
    model, _ = onboard_model(FormationCase("ap", Circle((0, 0, 1.0), 1.0), grid_start(1, 1.5), realistic=False))
    settings = AutopilotSettings(inner_hz=INNER, handback_s=0.25)
    ap = Autopilot(model, Allocator(af), 1, settings, attitude=attitude)
    hover = model.mass * model.gravity
    if attitude:
        cmd = _setpoint(1, [1.15 * hover], np.eye(3))  # the agent asks for 15 % more thrust, level
    else:
        cmd = np.full((1, af.n_rotors), 1.07 * af.hover_speed())
    answered, out = np.array([0.0]), []
    for k in range(int(1.2 * INNER)):
        t = k / INNER
        if t < 0.2 or t >= 0.5:
            answered[:] = t
        if k % 5 == 0:
            ap.decide(t, _est(plant), answered, plant.on_ground)
        speeds = ap.inner(t, _est(plant), cmd)
        plant.step(speeds, 2)
        out.append((t, ap.flight[0], speeds[0].copy()))
    t = np.array([o[0] for o in out])
    flight = np.array([o[1] for o in out])
    speeds = np.array([o[2] for o in out])
    assert (flight[(t > 0.3) & (t < 0.45)] == Flight.HOLD).all()  # held while silent
    back = int(np.flatnonzero((t >= 0.5) & (flight == Flight.AGENT))[0])
    assert ap.handback_from[0] == pytest.approx(t[back])
    step = np.abs(np.diff(speeds[back - 1 : back + int(0.25 * INNER) + 1], axis=0)).max()
    jump = np.abs(speeds[back - 1] - (cmd[0] if not attitude else speeds[back + int(0.3 * INNER)])).max()
    assert jump > 5.0 * step, (jump, step)  # a jump spread over the blend, not taken at once
    if not attitude:
        assert np.array_equal(speeds[back + int(0.26 * INNER)], cmd[0])  # the agent's command, exactly, after it


def test_attitude_setpoint_messages_are_checked():
    from rotorswarm.swarm.messages import Kind, MessageError, decode, encode, setpoint_body, split_setpoint

    R = rot_x(0.4)
    body = setpoint_body(9.0, R, [0.0, 0.1, -0.2])
    T, R2, w = split_setpoint(decode(encode(Kind.SETPOINT, 1, 1, 0.5, 0.0, 7, body)).body)
    assert T == 9.0 and np.allclose(R2, R, atol=1e-12) and np.allclose(w, [0.0, 0.1, -0.2])
    for bad, reason in (
        (np.r_[-1.0, body[1:]], "out of range"),
        (np.r_[body[:1], 0, 0, 0, 0.1, body[5:]], "bad quaternion"),
    ):
        with pytest.raises(MessageError) as e:
            decode(encode(Kind.SETPOINT, 1, 1, 0.5, 0.0, 7, bad))
        assert e.value.reason == reason
    with pytest.raises(MessageError):
        encode(Kind.SETPOINT, 1, 1, 0.5, 0.0, 7, body[:7])  # 8 numbers


@pytest.mark.parametrize(
    "kw, field",
    [
        ({"command_mode": "thrust"}, "command_mode"),
        ({"inner_hz": 20.0}, "inner_hz"),
        ({"inner_hz": "fast"}, "inner_hz"),
    ],
)
def test_a_bad_command_mode_or_inner_rate_is_refused_naming_the_field(kw, field):
    from rotorswarm.swarm.config import SwarmConfig

    with pytest.raises(ConfigError) as e:
        SwarmConfig(
            n=3, shape={"type": "circle", "center": [0, 0], "radius": 1.0}, start=grid_start(3, 1.0).tolist(), **kw
        )
    assert e.value.field == field


def test_a_fenced_vehicle_descends_whatever_its_agent_sends():
    plant, ap, af = _setup(1)
    cmd = np.full((1, af.n_rotors), 1.2 * af.hover_speed())  # the agent would climb
    for k in range(int(8 * RATE)):
        t = k / RATE
        if k == 50:
            ap.fenced[0] = True
        speeds, _ = ap(t, _est(plant), cmd, np.array([t]), plant.on_ground)
        plant.step(speeds, int(1000 / RATE))
    assert ap.flight[0] == Flight.LANDED and plant.on_ground[0] and plant.impact_speed[0] < 0.5


def test_the_inner_loop_passes_through_only_while_it_changes_nothing():
    """Rotor-speed mode with every vehicle on its agent's fresh command (and no hand-back blending): the
    inner loop's output is the agents' speeds, so the world may skip its ticks between instants. Not while
    one vehicle holds or blends back, and never in attitude mode (the inner loop flies the setpoint)."""
    plant, ap, af = _setup(handback_s=0.25)
    hover = np.full((2, af.n_rotors), af.hover_speed())
    assert not ap.passes_through(0.0)  # never commanded: both hold
    for k in range(20):
        ap(k / RATE, _est(plant), hover, np.full(2, k / RATE), plant.on_ground)
    assert ap.passes_through(0.195) and np.array_equal(ap.inner(0.195, _est(plant), hover), hover)
    ap(0.2, _est(plant), hover, np.array([0.2, 0.0]), plant.on_ground)  # agent 1 late: its vehicle holds
    assert ap.flight[1] == Flight.HOLD and not ap.passes_through(0.205)
    ap(0.21, _est(plant), hover, np.array([0.21, 0.21]), plant.on_ground)  # back: blending for 0.25 s
    assert not ap.passes_through(0.3) and ap.passes_through(0.47)
    model, _ = onboard_model(FormationCase("ap", Circle((0, 0, 1.0), 1.0), grid_start(1, 1.5), realistic=False))
    assert not Autopilot(model, Allocator(af), 1, AutopilotSettings(), attitude=True).passes_through(1.0)


def _late_two_in_six(plant, ap, cmd, seconds: float) -> tuple[np.ndarray, int]:
    """Fly ``cmd`` through ``ap`` for ``seconds``: control instants at 50 Hz, the inner loop at 500 Hz; the
    agent answers every instant for 2 s, then is late for 2 instants in every 6. The heights after 2 s
    and the instants the autopilot flew."""
    answered, z, held = np.array([0.0]), [], 0
    every = round(INNER / 50.0)
    for k in range(int(seconds * INNER)):
        t = k / INNER
        if k % every == 0:
            if t < 2.0 or (k // every) % 6 < 4:
                answered[:] = t
            ap.decide(t, _est(plant), answered, plant.on_ground)
            held += int(ap.flight[0] != Flight.AGENT)
        plant.step(ap.inner(t, _est(plant), cmd), 2)
        z.append(plant.position[0, 2])
    return np.array(z)[int(2 * INNER) :], held


@pytest.mark.parametrize("compensated", [True, False], ids=["with b̂_F", "without"])
def test_a_vehicle_held_again_and_again_keeps_its_altitude_with_the_force_estimate(compensated):
    """The hold's thrust takes the autopilot's own b̂_F (swarm/autopilot.py): the vehicle is 1/0.9 times as
    heavy as its model believes, and its agent, whose rotor speeds hover it exactly, is late for 2 instants
    in every 6 (a hold, then a hand-back blend, over and over, as on a loaded machine). With the estimate the
    vehicle stays within 2 cm of its height for 10 s; without it (``max_force_fraction = 0``, the hold on the
    model's mass and an integral that restarts at each hold) every hold sinks it, and it comes down to the
    ground: the 16-agent CI failure of 2026-12-18."""
    plant, base, af = _setup(1)
    frac = AutopilotSettings().max_force_fraction if compensated else 0.0
    ap = Autopilot(base.model, base.allocator, 1, AutopilotSettings(inner_hz=INNER, max_force_fraction=frac))
    cmd = np.full((1, af.n_rotors), af.hover_speed())  # the true vehicle's hover
    z, held = _late_two_in_six(plant, ap, cmd, 12.0)
    assert held > 150  # the pattern holds the vehicle a third of the time
    if compensated:
        assert np.abs(z - 1.5).max() < 0.02, (z.min(), z.max())
        assert ap.force_estimate[0, 2] == pytest.approx(-(1 / 0.9 - 1) * base.model.mass * 9.81, rel=0.05)
    else:
        assert z.min() < 0.5  # the cause of the sink, shown: the same pattern without the estimate


def test_the_hold_s_force_estimate_is_bounded():
    """A ground contact or a collision shows up in b̂_F as a push; the hold compensates at most
    ``max_force_fraction`` of the weight, so its thrust never goes to zero in the air."""
    _, ap, _ = _setup(2)
    weight = ap.model.mass * ap.model.gravity
    ap.force_estimate[:] = [[0.0, 0.0, 5.0 * weight], [0.0, 0.1 * weight, 0.0]]
    b = ap._bounded_force(np.array([0, 1]))
    assert np.linalg.norm(b[0]) == pytest.approx(ap.s.max_force_fraction * weight)
    assert b[1] == pytest.approx([0.0, 0.1 * weight, 0.0])  # within the bound: as estimated


@pytest.mark.parametrize("airframe", ["crazyflie", "quad3kg"])
@pytest.mark.parametrize("scale", [0.8, 1.2])
def test_the_held_altitude_holds_on_other_airframes_and_either_mass_error(airframe, scale):
    """The same late-agent pattern on a 30 g and a 3 kg quadrotor whose software believes its mass 20 % low
    or 20 % high: the hold's b̂_F keeps each within 2 cm of its height (without it, measured once: on the
    ground, or 3.5 m higher)."""
    case = FormationCase(
        "ap", Circle((0, 0, 1.0), 1.0), grid_start(1, 1.5), realistic=False, airframe=airframe, nominal_mass_scale=scale
    )
    model, allocator = onboard_model(case)
    af = case_airframe(airframe)
    plant = Multirotors(
        PlantParameters.from_airframes(af, 1),
        make_state(1, af.n_rotors, position=case.start, rotor_speed=af.hover_speed()),
    )
    ap = Autopilot(model, allocator, 1, AutopilotSettings(inner_hz=INNER))
    cmd = np.full((1, af.n_rotors), af.hover_speed())
    z, _ = _late_two_in_six(plant, ap, cmd, 8.0)
    assert np.abs(z - 1.5).max() < 0.02
