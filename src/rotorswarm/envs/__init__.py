"""Gymnasium environments (``docs/envs.md``); importing this package registers their ids.

============================  =========================================================================
id                            what
============================  =========================================================================
``rotorswarm/Hover-v0``       :class:`HoverEnv`; ``gymnasium.make_vec(..., vectorization_mode=
                              "vector_entry_point")`` gives :class:`VectorHoverEnv` on one batched plant
``rotorswarm/Tracking-v0``    :class:`TrackingEnv`
============================  =========================================================================

The action level is a keyword: ``gymnasium.make("rotorswarm/Hover-v0", action="thrust_rates")``.
"""

from __future__ import annotations

import gymnasium as gym

from rotorswarm.envs.core import ACTION_LEVELS
from rotorswarm.envs.flight import FlightEnv, HoverEnv, TrackingEnv
from rotorswarm.envs.vector import VectorHoverEnv

__all__ = ["ACTION_LEVELS", "ENV_IDS", "FlightEnv", "HoverEnv", "TrackingEnv", "VectorHoverEnv"]

ENV_IDS = ("rotorswarm/Hover-v0", "rotorswarm/Tracking-v0")


def _register() -> None:
    if "rotorswarm/Hover-v0" not in gym.registry:
        gym.register(
            "rotorswarm/Hover-v0",
            entry_point="rotorswarm.envs.flight:HoverEnv",
            vector_entry_point="rotorswarm.envs.vector:VectorHoverEnv",
        )
    if "rotorswarm/Tracking-v0" not in gym.registry:
        gym.register("rotorswarm/Tracking-v0", entry_point="rotorswarm.envs.flight:TrackingEnv")


_register()
