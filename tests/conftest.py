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
