"""Clocks for the simulation runner: simulated time as fast as it computes, or paced to the wall clock.

The runner asks its clock to :meth:`~Clock.pace` each control instant ``t`` (simulation time, s) before
the controller runs. A :class:`SimulatedClock` returns at once; a :class:`WallClock` sleeps until
``t / speed`` seconds of wall time have passed since the first instant. When the computation falls behind
by more than ``max_lag_s`` the wall clock *slips* (the lag is forgiven and counted) instead of catching up
in a burst, which would hand the control loop a run of instants with no time between them.
"""

from __future__ import annotations

import math
import time
from typing import Protocol, runtime_checkable

from rotorswarm.errors import ConfigError


@runtime_checkable
class Clock(Protocol):
    """What the runner needs of a clock."""

    def pace(self, t: float) -> None:
        """Return when simulation time ``t`` may begin."""


class SimulatedClock:
    """Simulation time, as fast as the computation goes (the default).

    Attributes
    ----------
    slips : int
        Always 0: a simulated clock never falls behind.
    """

    slips = 0

    def pace(self, t: float) -> None:
        """Return at once: simulated time ``t`` may always begin."""
        return None


class WallClock:
    """Simulation time paced to the wall clock at ``speed`` × real time.

    Parameters
    ----------
    speed : float
        Simulated seconds per wall-clock second (1 is real time).
    max_lag_s : float
        How far (wall-clock seconds) the computation may fall behind before the clock slips.

    Attributes
    ----------
    slips : int
        How many times the clock slipped.
    """

    def __init__(self, speed: float = 1.0, max_lag_s: float = 0.25) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ConfigError("speed", f"must be a finite number > 0, got {speed}")
        if not (math.isfinite(max_lag_s) and max_lag_s > 0):
            raise ConfigError("max_lag_s", f"must be a finite number > 0, got {max_lag_s}")
        self.speed, self.max_lag_s = speed, max_lag_s
        self.wall0: float | None = None
        self.slips = 0

    def wall_at(self, t: float) -> float:
        """The monotonic wall time at which simulation time ``t`` is due."""
        if self.wall0 is None:
            self.wall0 = time.monotonic() - t / self.speed
        return self.wall0 + t / self.speed

    def pace(self, t: float) -> None:
        """Sleep until simulation time ``t`` is due, or slip if the computation is too far behind."""
        lag = self.wall_at(t) - time.monotonic()
        if lag > 0:
            time.sleep(lag)
        elif lag < -self.max_lag_s:
            self.slips += 1
            assert self.wall0 is not None
            self.wall0 -= lag
