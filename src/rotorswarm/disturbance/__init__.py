"""Disturbances: model mismatch, wind (constant, gusts, Dryden turbulence), scheduled wrenches, battery."""

from rotorswarm.disturbance.battery import Battery
from rotorswarm.disturbance.mismatch import ModelMismatch
from rotorswarm.disturbance.wind import ConstantWind, DrydenTurbulence, Gust, WindField
from rotorswarm.disturbance.wrench import ScheduledWrench, WrenchStep

__all__ = [
    "Battery",
    "ConstantWind",
    "DrydenTurbulence",
    "Gust",
    "ModelMismatch",
    "ScheduledWrench",
    "WindField",
    "WrenchStep",
]
