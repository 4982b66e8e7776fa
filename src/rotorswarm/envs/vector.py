"""A vectorised hover environment on one batched plant: :class:`VectorHoverEnv`.

The N sub-environments are the N vehicles of ONE :class:`~rotorswarm.vehicle.dynamics.Multirotors`,
integrated by one compiled call per control period inside one
:class:`~rotorswarm.sim.runner.Simulation`; actions, observations, rewards and resets are array
operations over the vehicle axis (no Python loop over vehicles). The vehicles share the world: the
scenario's wind, gusts, turbulence and wrench act on all of them at the simulation's time.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from rotorswarm.control.base import Reference, StateEstimate
from rotorswarm.envs.core import (
    clean_action,
    observation_size,
    observe,
    reward_and_termination,
)
from rotorswarm.envs.flight import _hover_at, configure
from rotorswarm.errors import ConfigError
from rotorswarm.sim.assembly import assemble
from rotorswarm.sim.runner import Simulation
from rotorswarm.sim.scenario import Scenario, flight_spec
from rotorswarm.vehicle.dynamics import IX

MAX_ENVS = 1_000_000


class _Held:
    """A reference that holds one ``Reference`` of N rows (so the runner need not broadcast it each instant)."""

    def __init__(self, ref: Reference) -> None:
        self.ref = ref

    def __call__(self, t: float) -> Reference:
        return self.ref

    def switch_times(self) -> list[float]:
        return [0.0]


class VectorHoverEnv(VectorEnv):
    """``num_envs`` hover tasks on one batched plant; the same spaces, reward and termination as :class:`HoverEnv`.

    Parameters
    ----------
    num_envs : int
        Number of vehicles (sub-environments), 1 to 1,000,000.
    scenario, action, episode_s, far_m, start_noise_m, previous_action, control_hz, rate_max, rate_gain
        As :class:`~rotorswarm.envs.flight.HoverEnv`. The scenario's sensing must be ``perfect``: the
        observation is the true state (a realistic estimator's filters cannot be reset one vehicle at a time).
    render_mode : None
        No rendering.

    Notes
    -----
    Auto-reset follows Gymnasium's default ``AutoresetMode.NEXT_STEP``: the step after a sub-environment
    terminated or was truncated resets it (its action is ignored) and returns its first observation with
    reward 0. Episode time is counted per vehicle; the disturbances run on the simulation's clock.
    """

    def __init__(
        self,
        num_envs: int = 1,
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
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or not 1 <= num_envs <= MAX_ENVS:
            raise ConfigError("num_envs", f"must be a whole number from 1 to {MAX_ENVS:,}, got {num_envs!r}")
        if render_mode is not None:
            raise ConfigError("render_mode", f"only None is supported, got {render_mode!r}")
        self.num_envs = int(num_envs)
        self.render_mode = None
        spec = configure(
            self, scenario, action, episode_s, far_m, start_noise_m, previous_action, control_hz, rate_max, rate_gain
        )
        if spec.sensing.realistic:
            raise ConfigError(
                "sensing", "the vector environment observes the true state; use a perfect-sensing scenario"
            )
        self._hover = _hover_at(spec.reference)
        a = self._map.size
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (a,), np.float32)
        self.single_observation_space = gym.spaces.Box(
            -1.0, 1.0, (observation_size(a, self.previous_action),), np.float32
        )
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": [], "render_fps": self.control_hz}
        self.sim: Simulation | None = None
        n = self.num_envs
        self._action = np.zeros((n, a))
        self._t0 = np.zeros(n)
        self._autoreset = np.zeros(n, dtype=bool)

    def _starts(self, n: int) -> np.ndarray:
        return self._hover.position + self.np_random.uniform(-self.start_noise_m, self.start_noise_m, (n, 3))

    def _command(self, t: float, est: StateEstimate, ref: Reference) -> np.ndarray:
        return self._map.rotor_speeds(self._action, est.angular_velocity)

    def _observe(self) -> np.ndarray:
        p = self.sim.plant
        ref = self._hover(0.0)
        prev = self._action if self.previous_action else None
        return observe(
            p.position, p.velocity, p.attitude, p.angular_velocity, ref.position, ref.velocity, prev, self.far_m
        )

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start all N flights afresh; ``seed`` seeds the environment and the flight's random generator."""
        super().reset(seed=seed)
        n = self.num_envs
        spec = flight_spec(self.scenario, seed=int(self.np_random.integers(0, 2**31 - 1)))
        held = _Held(Reference.hold(np.tile(self._hover.position, (n, 1)), self._hover.yaw))
        spec = replace(spec, reference=held, start=self._starts(n), control_hz=self.control_hz, clock=None)
        sim = assemble(spec)
        sim.command_source = self._command
        self.sim = sim
        self._template = sim.plant.state[0].copy()
        self._action = np.zeros((n, self._map.size))
        self._t0 = np.zeros(n)
        self._autoreset = np.zeros(n, dtype=bool)
        sim.reset()
        return self._observe(), {}

    def step(self, actions):
        if self.sim is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        sim, n = self.sim, self.num_envs
        a = np.asarray(actions, dtype=float).reshape(n, -1)
        if a.shape[1] != self._map.size:
            raise ConfigError("actions", f"expected ({n}, {self._map.size}), got {np.shape(actions)}")
        again = self._autoreset
        a = clean_action(a)
        a[again] = 0.0
        self._action = a
        sim.step()
        p = sim.plant
        ref = self._hover(0.0)
        reward, crashed, ep = reward_and_termination(
            p.position, p.velocity, p.attitude, p.angular_velocity, ref.position, ref.velocity, a, self.far_m
        )
        truncated = (sim.time - self._t0 >= self.episode_s - 1e-9) & ~crashed
        if again.any():
            k = int(again.sum())
            rows = self._template[None, :].repeat(k, axis=0)
            rows[:, IX : IX + 3] = self._starts(k)
            p.state[again] = rows
            self._t0[again] = sim.time
            reward[again], crashed[again], truncated[again] = 0.0, False, False
            ep[again] = np.linalg.norm(p.position[again] - ref.position, axis=1)
        self._autoreset = crashed | truncated
        infos = {"position_error_m": ep, "_position_error_m": np.ones(n, dtype=bool)}
        return self._observe(), reward, crashed, truncated, infos
