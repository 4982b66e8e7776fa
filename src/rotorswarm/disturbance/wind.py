"""Wind: a constant stream (the lab's vents), gusts switched on and off (the fans of Exp. 4), and
Dryden turbulence. The wind velocity (world frame, m/s) enters the plant through aerodynamic drag
on the air-relative velocity (see :mod:`rotorswarm.vehicle.dynamics`).

Dryden turbulence (MIL-F-8785C form) uses shaping filters driven by unit-intensity white noise with
mean wind speed ``V`` and scale lengths ``L``::

    H_u(s) = σ_u √(2L_u/V) / (1 + (L_u/V) s)
    H_v(s) = σ_v √(L_v/V) (1 + √3 (L_v/V) s) / (1 + (L_v/V) s)²       (and likewise w)

These gains give each component the standard deviation σ exactly (the variance integral of |H|²
is σ²), which the tests check. The filters are discretised once with a zero-order hold
(:func:`scipy.signal.cont2discrete`); components are expressed along the mean-wind direction,
its horizontal normal, and z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import cont2discrete

from rotorswarm.errors import ConfigError


@dataclass(frozen=True)
class ConstantWind:
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __call__(self, t: float) -> np.ndarray:
        return np.asarray(self.velocity, float)


@dataclass(frozen=True)
class Gust:
    """Wind ``velocity`` (m/s) switched on at ``t_on`` and off at ``t_off`` with smooth ramps."""

    t_on: float
    t_off: float
    velocity: np.ndarray
    ramp_s: float = 0.5

    def __post_init__(self) -> None:
        if not self.t_off > self.t_on:
            raise ConfigError("disturbances.gusts.t_off_s", f"must be after t_on_s ({self.t_on})")
        if self.ramp_s < 0:
            raise ConfigError("disturbances.gusts.ramp_s", "must be >= 0")

    def __call__(self, t: float) -> np.ndarray:
        r = max(self.ramp_s, 1e-9)
        up = min(max((t - self.t_on) / r, 0.0), 1.0)
        down = min(max((self.t_off - t) / r, 0.0), 1.0)
        k = min(up, down)
        k = k * k * (3.0 - 2.0 * k)  # C¹ smoothstep
        return k * np.asarray(self.velocity, float)


class DrydenTurbulence:
    """Dryden turbulence for ``n`` vehicles, advanced at a fixed ``dt``; see the module docstring."""

    def __init__(
        self,
        sigma: np.ndarray | float,
        length_scale: np.ndarray | float,
        mean_speed: float,
        dt: float,
        direction: np.ndarray | None = None,
        n: int = 1,
        rng: np.random.Generator | None = None,
    ) -> None:
        sig = np.broadcast_to(np.asarray(sigma, float), (3,)).copy()
        L = np.broadcast_to(np.asarray(length_scale, float), (3,)).copy()
        if (sig < 0).any():
            raise ConfigError("disturbances.dryden.sigma_m_s", "must be >= 0")
        if (L <= 0).any():
            raise ConfigError("disturbances.dryden.length_m", "must be > 0")
        if not mean_speed > 0:
            raise ConfigError("disturbances.dryden.mean_speed_m_s", "must be > 0 (the filters scale with it)")
        d = np.array([1.0, 0.0, 0.0]) if direction is None else np.asarray(direction, float)
        d = d - d[2] * np.array([0.0, 0.0, 1.0])
        nd = np.linalg.norm(d)
        d = np.array([1.0, 0.0, 0.0]) if nd < 1e-9 else d / nd
        self.frame = np.stack([d, np.cross([0.0, 0.0, 1.0], d), [0.0, 0.0, 1.0]], axis=1)
        self.dt = dt
        self.n = n
        self.rng = np.random.default_rng() if rng is None else rng
        self.sigma = sig
        self.systems = []
        for k in range(3):
            tau = L[k] / mean_speed
            if k == 0:
                A = np.array([[-1.0 / tau]])
                B = np.array([[1.0]])
                C = np.array([[sig[k] * math.sqrt(2.0 * tau) / tau]])
                D = np.array([[0.0]])
            else:
                # (1 + √3 τ s)/(1 + τ s)² in controllable canonical form.
                a1, a0 = 2.0 / tau, 1.0 / tau**2
                A = np.array([[0.0, 1.0], [-a0, -a1]])
                B = np.array([[0.0], [1.0]])
                K = sig[k] * math.sqrt(tau)
                C = K * np.array([[1.0 / tau**2, math.sqrt(3.0) / tau]])
                D = np.array([[0.0]])
            Ad, Bd, Cd, _Dd, _ = cont2discrete((A, B, C, D), dt, method="zoh")
            self.systems.append((Ad, Bd, Cd))
        self.states = [np.zeros((n, s[0].shape[0])) for s in self.systems]

    def for_vehicles(self, n: int, rng: np.random.Generator) -> DrydenTurbulence:
        """The same turbulence (filters, intensities, direction) for ``n`` vehicles, drawn from ``rng``, at rest.

        ``rng`` may give each vehicle its own generator (:class:`~rotorswarm.sensing.generators.VehicleGenerators`):
        vehicle ``i`` of the copy then sees what a one-vehicle turbulence drawn from generator ``i`` sees.
        """
        out = object.__new__(DrydenTurbulence)
        out.__dict__.update(self.__dict__)
        out.n, out.rng = n, rng
        out.states = [np.zeros((n, s[0].shape[0])) for s in self.systems]
        return out

    def step(self) -> np.ndarray:
        """Advance one ``dt`` and return the turbulence velocity ``(n, 3)`` in the world frame."""
        out = np.zeros((self.n, 3))
        for k, (Ad, Bd, Cd) in enumerate(self.systems):
            # Unit-intensity white noise held over dt has variance 1/dt.
            w = self.rng.standard_normal((self.n, 1)) / math.sqrt(self.dt)
            self.states[k] = self.states[k] @ Ad.T + w @ Bd.T
            out[:, k] = (self.states[k] @ Cd.T)[:, 0]
        return out @ self.frame.T


@dataclass
class WindField:
    """Sum of a constant wind, gusts and optional turbulence, for ``n`` vehicles."""

    constant: ConstantWind = field(default_factory=ConstantWind)
    gusts: tuple[Gust, ...] = ()
    turbulence: DrydenTurbulence | None = None
    n: int = 1

    def __call__(self, t: float) -> np.ndarray:
        w = self.constant(t) + sum((g(t) for g in self.gusts), np.zeros(3))
        out = np.broadcast_to(w, (self.n, 3)).copy()
        if self.turbulence is not None:
            out += self.turbulence.step()
        return out
