"""The Gymnasium environments (issue [api]): Gymnasium's checker, seeding, a held hover, the vector env, bad input;
and the runner's reset/step against run."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import rotorswarm.envs
from rotorswarm.envs import ACTION_LEVELS, ENV_IDS, HoverEnv, TrackingEnv, VectorHoverEnv
from rotorswarm.errors import ConfigError
from rotorswarm.sim.scenario import build_simulation, load_scenario


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize("action", ACTION_LEVELS)
def test_check_env_passes_for_every_id_and_action_level(env_id, action):
    env = gym.make(env_id, action=action)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker's warnings count as failures
        check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert env.action_space.shape == (4,)  # a quadrotor: 4 rotor speeds, or thrust and 3 torques / rates
    env.close()


def test_check_env_with_realistic_sensing_and_disturbances():
    check_env(HoverEnv(scenario="gusts", action="thrust_rates"), skip_render_check=True)


def test_ids_are_registered_on_import():
    assert set(ENV_IDS) <= set(gym.registry)
    assert gym.registry["rotorswarm/Hover-v0"].vector_entry_point == "rotorswarm.envs.vector:VectorHoverEnv"
    assert rotorswarm.envs.HoverEnv is HoverEnv


def _rollout(env, seed, steps=60):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(1)
    out = [obs]
    for _ in range(steps):
        obs, r, term, trunc, _ = env.step(0.3 * rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        out.append(np.r_[obs, r])
        if term or trunc:
            break
    return np.concatenate(out)


def test_same_seed_same_episode_other_seed_other_episode():
    env = HoverEnv(scenario="gusts", action="thrust_torque")  # turbulence and sensor noise from the flight's RNG
    a, b = _rollout(env, 7), _rollout(env, 7)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, _rollout(env, 8))


def _hover_policy(obs: np.ndarray, far_m: float = 2.0) -> np.ndarray:
    """A hand-written thrust + body-rates policy: PD on position, body z turned toward the wanted thrust."""
    e, ev, R = obs[0:3] * far_m, obs[3:6] * 5.0, obs[6:15].reshape(3, 3)
    acc = -8.0 * e - 4.0 * ev + np.array([0.0, 0.0, 9.81])
    thrust = np.dot(acc, R[:, 2]) / 9.81 - 1.0
    rates = 6.0 * R.T @ np.cross(R[:, 2], acc / np.linalg.norm(acc))
    rates[2] = -2.0 * np.arctan2(R[1, 0], R[0, 0])
    return np.clip(np.r_[thrust, rates / [4.0, 4.0, 2.0]], -1, 1).astype(np.float32)


@pytest.mark.parametrize("scenario", ["hover", "gusts"])
def test_hand_written_policy_holds_hover_for_seconds(scenario):
    env = HoverEnv(scenario=scenario, action="thrust_rates", episode_s=6.0)
    obs, _ = env.reset(seed=3)
    errors, done = [], False
    while not done:
        obs, _, term, trunc, info = env.step(_hover_policy(obs))
        assert not term, f"crashed at t = {info['t']:.2f} s"
        errors.append(info["position_error_m"])
        done = trunc
    assert info["t"] == pytest.approx(6.0)
    assert max(errors[-200:]) < 0.2  # the last 2 s near the target, in gusts with sensing noise and a wrong mass


def test_hover_thrust_alone_survives_and_falling_terminates():
    env = HoverEnv(action="thrust_torque", episode_s=3.0, start_noise_m=0.0)
    env.reset(seed=0)
    for _ in range(300):
        _, reward, term, trunc, _ = env.step(np.zeros(4, np.float32))  # a = 0 is the nominal hover thrust
        assert not term and reward > 0.5
    assert trunc
    env.reset(seed=0)
    for _ in range(300):
        _, reward, term, _, _ = env.step(np.array([-1, 0, 0, 0], np.float32))  # no thrust: falls from 1 m
        if term:
            break
    assert term and reward == -10.0


def test_tracking_env_follows_builtin_references():
    for ref in ("circle", "lemniscate"):
        env = TrackingEnv(reference=ref, action="thrust_torque")
        obs, _ = env.reset(seed=0)
        assert np.abs(obs[:3]).max() <= 0.1 / 2.0 + 1e-6  # starts on the reference (within the start noise)
        check_env(env, skip_render_check=True)


def test_vector_env_shapes_and_autoreset():
    n = 16
    env = gym.make_vec("rotorswarm/Hover-v0", num_envs=n, vectorization_mode="vector_entry_point", episode_s=0.05)
    assert isinstance(env.unwrapped, VectorHoverEnv)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (n, 22) and obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert env.action_space.shape == (n, 4)
    fall = np.zeros((n, 4), np.float32)
    fall[: n // 2, 0] = -1.0  # half fall with no thrust
    for _ in range(5):  # 0.05 s: every episode truncated together
        obs, rew, term, trunc, info = env.step(fall)
    assert obs.shape == (n, 22) and rew.shape == term.shape == trunc.shape == (n,)
    assert trunc.all() and not term.any()
    assert info["position_error_m"].shape == (n,)
    obs, rew, term, trunc, _ = env.step(fall)  # NEXT_STEP auto-reset: first observations, reward 0
    assert (rew == 0).all() and not term.any() and not trunc.any()
    assert np.abs(obs[:, 2] * 2.0).max() <= 0.1 + 1e-6  # back at the start height
    assert (obs[:, 18:] == 0).all()  # no previous action after a reset
    obs, rew, term, trunc, _ = env.step(np.zeros((n, 4), np.float32))
    assert (rew > 0.5).all()


def test_vector_env_crash_resets_only_the_crashed_vehicles():
    env = VectorHoverEnv(num_envs=8, far_m=0.05, start_noise_m=0.0)
    env.reset(seed=0)
    act = np.zeros((8, 4), np.float32)
    act[:3, 0] = 1.0  # three climb out of the 5 cm box
    for _ in range(40):
        _, _, term, trunc, _ = env.step(act)
        if term.any():
            break
    assert term[:3].all() and not term[3:].any() and not trunc.any()
    _, rew, term, _, _ = env.step(act)
    assert (rew[:3] == 0).all() and not term[:3].any()
    assert np.allclose(env.sim.plant.position[:3], env.sim.plant.position[3:6])  # back at the start


def test_vector_env_matches_single_env_dynamics():
    single = HoverEnv(start_noise_m=0.0, action="thrust_torque")
    vec = VectorHoverEnv(num_envs=3, start_noise_m=0.0, action="thrust_torque")
    o1, _ = single.reset(seed=0)
    ov, _ = vec.reset(seed=0)
    a = np.array([0.1, 0.02, -0.01, 0.0], np.float32)
    for _ in range(20):
        o1, r1, *_ = single.step(a)
        ov, rv, *_ = vec.step(np.tile(a, (3, 1)))
    np.testing.assert_allclose(ov, np.tile(o1, (3, 1)), atol=1e-6)
    np.testing.assert_allclose(rv, r1, atol=1e-9)


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: HoverEnv(action="attitude"), "action"),
        (lambda: gym.make("rotorswarm/Tracking-v0", action="rpm"), "action"),
        (lambda: TrackingEnv(reference="spiral"), "reference"),
        (lambda: HoverEnv(far_m=0.0), "far_m"),
        (lambda: HoverEnv(episode_s=-1.0), "episode_s"),
        (lambda: HoverEnv(render_mode="human"), "render_mode"),
        (lambda: HoverEnv(control_hz=5000.0), "control_hz"),
        (lambda: HoverEnv(action="thrust_rates", rate_gain=-1.0), "rate_gain"),
        (lambda: HoverEnv(scenario="no-such-scenario"), None),
        (lambda: VectorHoverEnv(num_envs=0), "num_envs"),
        (lambda: VectorHoverEnv(num_envs=2.5), "num_envs"),
        (lambda: VectorHoverEnv(num_envs=True), "num_envs"),
        (lambda: VectorHoverEnv(num_envs=4, action="x"), "action"),
        (lambda: VectorHoverEnv(num_envs=4, scenario="gusts"), "sensing"),
    ],
)
def test_bad_kwargs_raise_config_error_naming_the_field(make, field):
    with pytest.raises(ConfigError) as exc:
        make()
    if field is not None:
        assert exc.value.field == field


# -- Simulation.reset / step --------------------------------------------------------------------------
def test_step_by_step_is_run():
    """reset + step() per control period gives run's numbers, to the last bit (same task order, same chunks)."""
    sc = load_scenario("circle")  # capture, IMU and estimator: tasks at 100 and 120 Hz interleave
    ran_sim = build_simulation(sc)
    ran = ran_sim.run(1.0)
    sim = build_simulation(sc)
    assert sim.reset(log_duration=1.0) == 0.0
    while sim.time < 1.0 - 1e-9:
        sim.step()
    stepped = sim.result()
    assert sim.time == pytest.approx(1.0)
    for key in ("position", "velocity", "rotor_cmd", "est_position", "thrust_cmd"):
        # run also does the tasks at t = 1 s (its last log row); a step stops before the controller there
        np.testing.assert_array_equal(stepped.log[key], ran.log[key][:-1], err_msg=key)
    np.testing.assert_array_equal(sim.plant.state, ran_sim.plant.state)


def test_step_until_and_hooks():
    sim = build_simulation(load_scenario("hover"))
    seen = []
    sim.before_control.append(lambda t: seen.append(("before", round(t, 6))))
    sim.after_control.append(lambda t: seen.append(("after", round(t, 6))))
    sim.reset()
    assert seen == []  # paused before the first controller
    assert sim.step() == pytest.approx(0.01)
    assert seen == [("before", 0.0), ("after", 0.0)]
    assert sim.step(until=0.055) == pytest.approx(0.055)
    assert [t for k, t in seen if k == "before"] == [0.0, 0.01, 0.02, 0.03, 0.04, 0.05]
    assert sim.step() == pytest.approx(0.06)
    with pytest.raises(ConfigError, match="until"):
        sim.step(until=0.01)
    with pytest.raises(ConfigError, match="state"):
        sim.reset(state=np.zeros((2, 3)))
