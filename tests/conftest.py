from __future__ import annotations

import pytest

from rotorswarm.vehicle.airframe import load_airframe


@pytest.fixture(scope="session")
def quad():
    return load_airframe("quadroxl")


@pytest.fixture(scope="session")
def hexa():
    with pytest.warns(UserWarning, match="triangle inequality"):
        return load_airframe("hexarotor")


# Modules whose tests start processes or servers, or fly in real time: `make test` runs them after the
# others, one at a time, so that their timing is not shared with a second test worker's load.
SERIAL_MODULES = frozenset(
    {
        "test_betaflight",
        "test_chunks",
        "test_faults",
        "test_hostile_messages",
        "test_mavlink",
        "test_swarm_runtime",
        "test_swarm_netns",
        "test_swarm_security",
        "test_sweep",
        "test_sweep_ray",
        "test_web",
        "test_web_e2e",
        "test_web_hardening",
    }
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if item.module is not None and item.module.__name__.rsplit(".", 1)[-1] in SERIAL_MODULES:
            item.add_marker(pytest.mark.serial)
