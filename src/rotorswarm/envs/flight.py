"""Gymnasium environments for one multirotor: :class:`HoverEnv` and :class:`TrackingEnv`.

Each episode is one flight built by :func:`rotorswarm.sim.assembly.assemble` from a scenario (built-in name
or TOML path), so its disturbances, model mismatch and sensing apply; the policy replaces the controller
through the simulation's ``command_source`` and one :meth:`step` is one control period of
:meth:`rotorswarm.sim.runner.Simulation.step`. See ``docs/envs.md`` for spaces, reward and termination.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from rotorswarm.control.base import Reference, StateEstimate
from rotorswarm.envs.core import (
    ActionMap,
    check_action_level,
    check_positive,
    clean_action,
    observation_size,
    observe,
    reward_and_termination,
)
from rotorswarm.errors import ConfigError
from rotorswarm.sim.assembly import FlightSpec, assemble, nominal_model
from rotorswarm.sim.runner import Simulation
from rotorswarm.sim.scenario import Scenario, flight_spec, load_scenario
from rotorswarm.trajectory import Circle, Hover, Lemniscate, Trajectory

TRACKING_REFERENCES = ("scenario", "circle", "lemniscate")


def _load(scenario: str | Path | Scenario) -> Scenario:
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if sc.formation is not None:
        raise ConfigError("scenario", f"{sc.name!r} is a [formation] scenario; the environments fly one vehicle")
    return sc


def _hover_at(ref: Trajectory) -> Hover:
    r0 = ref(0.0)
    return Hover(np.asarray(r0.position[0], float).copy(), float(r0.yaw[0]))


def configure(
    env: Any,
    scenario: str | Path | Scenario,
    action: str,
    episode_s: float | None,
    far_m: float,
    start_noise_m: float,
    previous_action: bool,
    control_hz: float | None,
    rate_max: Any,
    rate_gain: Any,
) -> FlightSpec:
    """Check an environment's options and set them on ``env`` (scenario, action level and map, episode
    length, crash distance, start noise, rates); returns the scenario's flight. Errors name the option."""
    env.action_level = check_action_level(action)
    env.scenario = _load(scenario)
    env.far_m = check_positive("far_m", far_m)
    env.episode_s = check_positive("episode_s", env.scenario.duration if episode_s is None else episode_s)
    if not (np.isfinite(start_noise_m) and start_noise_m >= 0):
        raise ConfigError("start_noise_m", f"must be a finite number >= 0, got {start_noise_m!r}")
    env.start_noise_m = float(start_noise_m)
    env.previous_action = bool(previous_action)
    spec = flight_spec(env.scenario)
    if control_hz is not None:
        control_hz = check_positive("control_hz", control_hz)
        if control_hz > spec.physics_hz:
            raise ConfigError("control_hz", f"must not exceed the physics rate {spec.physics_hz:g} Hz")
    env.control_hz = spec.control_hz if control_hz is None else control_hz
    model, allocator = nominal_model(spec.airframe, spec.mismatch)
    env._map = ActionMap(env.action_level, spec.airframe, model, allocator, rate_max, rate_gain)
    return spec


class FlightEnv(gym.Env):
    """One vehicle flown by a policy at one action level; the base of :class:`HoverEnv` and :class:`TrackingEnv`.

    Parameters
    ----------
    scenario : str, path or Scenario
        Where the airframe, disturbances, model mismatch, sensing, rates and start come from.
    action : {"rotor_speeds", "thrust_torque", "thrust_rates"}
        The action level (see :mod:`rotorswarm.envs.core`).
    episode_s : float, optional
        Episode length (s) after which it is truncated; default the scenario's ``duration_s``.
    far_m : float, default 2.0
        Distance from the reference that ends the episode; also the position-error scale of the observation.
    start_noise_m : float, default 0.1
        Half-width of the uniform random offset of the start position, per axis.
    previous_action : bool, default True
        Append the previous action to the observation.
    control_hz : float, optional
        Policy rate; default the scenario's control rate.
    rate_max, rate_gain : float or 3 floats
        ``"thrust_rates"`` only: the body rates at ``|a| = 1`` (rad/s) and the rate loop's gain (1/s).
    render_mode : None
        No rendering.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012

    def __init__(
        self,
        scenario: str | Path | Scenario = "hover",
        action: str = "thrust_torque",
        episode_s: float | None = None,
        far_m: float = 2.0,
        start_noise_m: float = 0.1,
        previous_action: bool = True,
        control_hz: float | None = None,
        rate_max: Any = (4.0, 4.0, 2.0),
        rate_gain: Any = 20.0,
        render_mode: str | None = None,
    ) -> None:
        spec = configure(
            self, scenario, action, episode_s, far_m, start_noise_m, previous_action, control_hz, rate_max, rate_gain
        )
        if render_mode is not None:
            raise ConfigError("render_mode", f"only None is supported, got {render_mode!r}")
        self.render_mode = None
        self._reference = self._task_reference(spec)
        a = self._map.size
        self.action_space = gym.spaces.Box(-1.0, 1.0, (a,), np.float32)
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (observation_size(a, self.previous_action),), np.float32)
        self.metadata = {"render_modes": [], "render_fps": self.control_hz}
        self.sim: Simulation | None = None
        self._action = np.zeros((1, a))

    # -- what the task flies ------------------------------------------------------------------
    def _task_reference(self, spec: FlightSpec) -> Trajectory | None:
        """The reference of every episode, or None to take the scenario's (rebuilt each episode)."""
        return None

    def _flight(self, seed: int) -> FlightSpec:
        spec = flight_spec(self.scenario, seed=seed)
        ref = spec.reference if self._reference is None else self._reference
        start = np.atleast_2d(spec.start).astype(float) if self._reference is None else ref(0.0).position.copy()
        start = start + self.np_random.uniform(-self.start_noise_m, self.start_noise_m, start.shape)
        return replace(spec, reference=ref, start=start, control_hz=self.control_hz, clock=None)

    # -- the policy as the simulation's command source -----------------------------------------
    def _command(self, t: float, est: StateEstimate, ref: Reference) -> np.ndarray:
        return self._map.rotor_speeds(self._action, est.angular_velocity)

    def _observe(self, ref: Reference | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        sim = self.sim
        assert sim is not None
        est = sim.estimated()
        if ref is None:
            ref = sim.trajectory(sim.time)
        prev = self._action.astype(np.float32) if self.previous_action else None
        obs = observe(
            est.position, est.velocity, est.attitude, est.angular_velocity, ref.position, ref.velocity, prev, self.far_m
        )
        return obs[0], {"t": sim.time}

    # -- gymnasium ---------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start a new flight; ``seed`` seeds the environment and, through it, the flight's random generator."""
        super().reset(seed=seed)
        flight_seed = int(self.np_random.integers(0, 2**31 - 1))
        sim = assemble(self._flight(flight_seed))
        sim.command_source = self._command
        self.sim = sim
        self._action = np.zeros((1, self._map.size))
        sim.reset()
        return self._observe()

    def step(self, action):
        if self.sim is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        a = np.asarray(action, dtype=float).reshape(1, -1)
        if a.shape[1] != self._map.size:
            raise ConfigError("action", f"expected {self._map.size} values, got {a.shape[1]}")
        self._action = clean_action(a)
        sim = self.sim
        sim.step()
        p = sim.plant
        ref = sim.trajectory(sim.time)
        reward, crashed, ep = reward_and_termination(
            p.position, p.velocity, p.attitude, p.angular_velocity, ref.position, ref.velocity, self._action, self.far_m
        )
        obs, info = self._observe(ref)
        info["position_error_m"] = float(ep[0])
        truncated = bool(sim.time >= self.episode_s - 1e-9) and not bool(crashed[0])
        return obs, float(reward[0]), bool(crashed[0]), truncated, info


class HoverEnv(FlightEnv):
    """Hold the position (and heading) of the scenario's reference at t = 0, under its disturbances and sensing.

    The default scenario is ``"hover"``; ``scenario="gusts"`` hovers in fans and turbulence with realistic
    sensing and a wrong model.
    """

    def _task_reference(self, spec: FlightSpec) -> Trajectory | None:
        return _hover_at(spec.reference)


class TrackingEnv(FlightEnv):
    """Follow a moving reference: the scenario's (``reference="scenario"``), or a built-in ``"circle"``
    (1 m radius at 1 m/s about (0, 0, 1) m, 2 s ramp) or ``"lemniscate"`` (the thesis's figure eight at
    1.25 m/s). The default scenario is ``"circle"``; with a built-in reference the vehicle starts on it."""

    def __init__(self, scenario: str | Path | Scenario = "circle", reference: str = "scenario", **kwargs: Any) -> None:
        if reference not in TRACKING_REFERENCES:
            raise ConfigError("reference", f"must be one of {', '.join(TRACKING_REFERENCES)}, got {reference!r}")
        self.reference_kind = reference
        super().__init__(scenario, **kwargs)

    def _task_reference(self, spec: FlightSpec) -> Trajectory | None:
        if self.reference_kind == "circle":
            return Circle(np.array([0.0, 0.0, 1.0]), 1.0, 1.0, 0.0, 2.0)
        if self.reference_kind == "lemniscate":
            return Lemniscate(1.25, max(self.episode_s, 1.0))
        return None
