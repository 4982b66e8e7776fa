"""The per-UAV formation stack (thesis 5.3, (5.15)–(5.24)), for N vehicles at once.

Each UAV runs the balancing law (5.4) on its own and its neighbours' positions; the law's output ẋ_i is
the *terminal velocity reference* of an MPC in velocity mode (erratum 15): zero stage cost, terminal cost
on the velocity error (and, for horizontal closed curves, on the altitude; a closed curve that is not
horizontal is flown in 3D like a sphere), N = 15 at 50 Hz, (5.16)–(5.19). The position
law is F' = m ū[0] − b̂_F, the attitude law is that of chapter 3 with ω_ref = (0, 0, ψ_ref − ψ) and the
observer's b̂_τ (5.21)–(5.24). The cycle graph's order is taken from the agents' order along the shape
at the first step (erratum 14), and re-taken at a law tick that finds the ring out of the agents' order
along the shape (:func:`~rotorswarm.formation.balancing.repair_ring`).

Vectorised here over the vehicles for simulation; every quantity a vehicle uses is its own or its graph
neighbours', so the same code runs per UAV in the swarm runtime.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from rotorswarm.control.base import Command, Controller, Reference, StateEstimate, positive_gain
from rotorswarm.control.laws import AttitudeSetpoint
from rotorswarm.control.mpc import acceleration_to_command
from rotorswarm.control.observer import WrenchObserver
from rotorswarm.control.prediction import predict
from rotorswarm.errors import ConfigError
from rotorswarm.formation.avoidance import Separation, safe_velocity
from rotorswarm.formation.balancing import (
    cycle_neighbours,
    cycle_order,
    repair_ring,
    ring_order,
    swarm_velocity,
)
from rotorswarm.formation.shapes import ClosedCurve, MovingShape, Shape, compile_kernels
from rotorswarm.formation.spread import DEFAULT_SPACING, DEFAULT_SPACING_S, check_spacing, has_spread
from rotorswarm.mpc.limits import MPCLimits
from rotorswarm.mpc.linear import AxisMPC, BlockMPC

FORMATION_VELOCITY = (1.5, 1.5, 1.0)  # m/s, the velocity box of the formation MPC (5.17)


def formation_limits(position_min: tuple = (-4.0, -4.0, 0.2), position_max: tuple = (4.0, 4.0, 3.5)) -> MPCLimits:
    """The formation MPC's bounds with the position box set to a flight area (a swarm's geofence)."""
    return MPCLimits(velocity=FORMATION_VELOCITY, position_min=tuple(position_min), position_max=tuple(position_max))


@dataclass
class FormationController(Controller):
    """Balancing law + velocity-mode MPC + SO(3) attitude control + wrench observer, for N vehicles."""

    shape: Shape | None = None
    altitude: float | None = None  # 2D shapes: the MPC also holds this altitude
    k_r: float = 1.0
    k_b: float = 1.0
    v_max: float = 1.0
    mpc_rate_hz: float = 50.0
    horizon: int = 15
    input_weight: float = 0.05
    velocity_weight: float = 20.0
    altitude_weight: float = 20.0
    limits: MPCLimits = field(default_factory=formation_limits)
    k_rot: float = 12.0
    k_omega: np.ndarray | float = (14.0, 14.0, 8.0)
    k_force: float = 5.0
    k_torque: float = 10.0
    observer: bool = True
    min_separation: float = 0.6  # m; the safety filter keeps agents this far apart (0 turns it off)
    vertical_separation: float = 0.0  # m; between stacked agents (downwash); 0 means min_separation
    obstacles: object | None = None  # an ObstacleMap to keep away from (e.g. the gateposts)
    obstacle_clearance: float = 0.3  # m, from the obstacles' surfaces
    separation_rate: float = 1.5  # 1/s, γ of the barrier functions (formation/avoidance.py)
    schedule: tuple = ()  # ((t_s, shape, altitude), ...): switch the target shape in flight
    spacing: str = DEFAULT_SPACING  # a sphere's spacing term: "best" ("riesz" on spheres), "thesis" (5.4), "riesz"
    spacing_s: float = DEFAULT_SPACING_S  # the Riesz exponent of spacing="riesz"
    order_repair: bool = True  # a ring out of the agents' order along a closed curve is re-taken from it
    name: ClassVar[str] = "formation"

    def __post_init__(self) -> None:
        if self.shape is None:
            raise ConfigError("formation.shape", "a formation needs a target shape")
        positive_gain("formation.k_r", self.k_r, 1)
        positive_gain("formation.k_b", self.k_b, 1)
        self.spacing, self.spacing_s = check_spacing(self.spacing, self.spacing_s)
        if self.spacing == "riesz":  # asked for by name: only where it acts ("best" is it wherever it can be)
            for sh in (self.shape, *(entry[1] for entry in self.schedule)):
                b = sh.shape if isinstance(sh, MovingShape) else sh
                if not isinstance(b, ClosedCurve) and not has_spread(sh):
                    raise ConfigError(
                        "formation.spacing", f"spacing {self.spacing!r} needs a sphere or an ellipsoid (or a curve)"
                    )
        self._kw = positive_gain("formation.k_omega", self.k_omega)
        self.dt = 1.0 / self.mpc_rate_hz
        self._every = max(1, round(self.rate_hz / self.mpc_rate_hz))
        vel = AxisMPC(self.dt, self.horizon, self.input_weight, (0.0, self.velocity_weight))
        alt = AxisMPC(self.dt, self.horizon, self.input_weight, (self.altitude_weight, self.velocity_weight))
        self.velocity_gain = float(
            vel.unconstrained_gain()[1]
        )  # K_v (1/s): the MPC as a velocity loop (delay_margin.py)
        base = self.shape.shape if isinstance(self.shape, MovingShape) else self.shape
        self.cycle = isinstance(base, ClosedCurve)  # the cycle graph (erratum 14)
        self.planar = self.cycle and base.horizontal  # flown at an altitude; other curves follow their height
        for _, sh, sh_alt in self.schedule:
            b = sh.shape if isinstance(sh, MovingShape) else sh
            if isinstance(b, ClosedCurve) and b.horizontal and sh_alt is None and self.altitude is None:
                raise ConfigError("formation.schedule", "a 2D shape in the schedule needs an altitude")
        compile_kernels()  # any shape may be switched to in flight
        if self.planar and self.altitude is None:
            raise ConfigError("formation.altitude", "a 2D shape needs the altitude to fly it at")
        if self.min_separation > 0:
            cap = self.shape.capacity(self.min_separation)
            if self.n > cap:
                raise ConfigError(
                    "formation.n",
                    f"{self.n} agents do not fit on the shape at {self.min_separation} m separation (it holds {cap})",
                )
        self._sep = None
        if self.min_separation > 0 or self.obstacles is not None:
            self._sep = Separation(
                max(self.min_separation, 0.0), self.vertical_separation, self.obstacle_clearance, self.separation_rate
            )
        bounds = self.limits.bounds(self.model.gravity)
        self._box = (bounds[2] + 0.01, bounds[3] - 0.01)
        # Two QPs: 2D shapes also hold the altitude, 3D shapes track the law's velocity on all axes.
        self._blocks = {True: BlockMPC((vel, vel, alt), *bounds), False: BlockMPC((vel, vel, vel), *bounds)}
        self.obs = (
            WrenchObserver(self.model, self.n, self.rate_hz, self.k_force, self.k_torque) if self.observer else None
        )
        self.reset()

    def reset(self) -> None:
        super().reset()
        self._tick = 0
        self._next_switch = 0
        self._acc = np.zeros((self.n, 3))
        self.neighbours: np.ndarray | None = None
        self._order: np.ndarray | None = None  # the ring's agents slot by slot (the order repair's state)
        self.ring_repairs = 0
        self.failures = 0
        self.avoidance = {"filtered": 0, "slack": 0, "failed": 0}  # agent-steps the safety filter changed
        self.v_des = np.zeros((self.n, 3))
        self.setpoint: AttitudeSetpoint | None = None  # the last step's thrust, R_ref and ω_ref
        self._est: StateEstimate | None = None
        self.in_flight: list[np.ndarray] = []  # the commands sent and not yet flown (see :meth:`update`)
        self.predicted: StateEstimate | None = None  # the state the last command was computed for
        if self.obs is not None:
            self.obs.reset()

    def set_shape(self, shape: Shape, altitude: float | None = None) -> None:
        """Switch the target shape in flight; the cycle order is taken anew from the agents' positions."""
        self.shape = shape
        base = shape.shape if isinstance(shape, MovingShape) else shape
        self.cycle = isinstance(base, ClosedCurve)
        self.planar = self.cycle and base.horizontal
        if altitude is not None:
            self.altitude = altitude
        self.neighbours = None

    def _law(self, t: float, x: np.ndarray) -> np.ndarray:
        shape = self.shape.at(t) if isinstance(self.shape, MovingShape) else self.shape
        if self.cycle:
            if self.neighbours is None:
                self._order = cycle_order(shape, x)
                self.neighbours = cycle_neighbours(self._order)
            elif self.order_repair:
                self._repair(shape, x)
            return swarm_velocity(shape, x, self.neighbours, k_r=self.k_r, k_b=self.k_b, v_max=self.v_max)
        return swarm_velocity(
            shape, x, None, k_r=self.k_r, k_b=self.k_b, v_max=self.v_max, spacing=self.spacing, spacing_s=self.spacing_s
        )

    def _repair(self, shape: Shape, x: np.ndarray) -> None:
        """The order repair (:func:`~rotorswarm.formation.balancing.repair_ring`) at this law tick: a ring out
        of the agents' order along the curve is replaced by that order."""
        if self.n < 4:  # every order of 3 agents is the same graph
            return
        if self._order is None or not np.array_equal(cycle_neighbours(self._order), self.neighbours):
            self._order = ring_order(self.neighbours)  # a cycle set from outside
        order = repair_ring(shape, x, self._order)
        if order is not self._order and not np.array_equal(order, self._order):
            self.ring_repairs += 1
            self._order = order
            self.neighbours = cycle_neighbours(order)

    def _safe(self, x: np.ndarray, v: np.ndarray, agents: np.ndarray | None = None) -> np.ndarray:
        """The law's velocities of ``agents`` (default all) through the collision-avoidance filter
        (formation/avoidance.py), given the positions ``x`` of every agent to keep away from."""
        if self._sep is None:
            return v
        v, counts = safe_velocity(x, v, self._sep, self.obstacles, agents)
        for k, c in counts.items():
            self.avoidance[k] += c
        return v

    def update(self, t: float, est: StateEstimate, ref: Reference) -> Command:
        """The command at ``t``. With :attr:`in_flight` set (the ``(N, 4)`` wrenches already sent that the
        vehicles will fly before this command, oldest first; a swarm agent whose commands arrive late sets it,
        :class:`~rotorswarm.swarm.node.OnboardNode`), the MPC and the attitude law work on the state those
        commands will have brought (:func:`~rotorswarm.control.prediction.predict`); the observer and the
        formation law on the state measured. :attr:`in_flight` is consumed."""
        self._est = est
        while self._next_switch < len(self.schedule) and t >= self.schedule[self._next_switch][0]:
            _, shape, alt = self.schedule[self._next_switch]
            self.set_shape(shape, alt)
            self._next_switch += 1
        bF = np.zeros((self.n, 3))
        bT = np.zeros((self.n, 3))
        if self.obs is not None:
            bF, bT = self.obs.update(t, est)
        ctl = est
        if self.in_flight:
            produced = self.obs.produced if self.obs is not None else None
            ctl = predict(self.model, est, self.in_flight, 1.0 / self.rate_hz, bF, bT, produced)
            self.in_flight = []
        self.predicted = ctl
        if self._tick % self._every == 0:
            x = est.position
            self.v_des = self._safe(x, self._law(t, x))
            target = np.stack([np.zeros((self.n, 3)), self.v_des], axis=2)  # (N, 3, [p, v])
            if self.planar:
                target[:, 2, 0] = self.altitude
            # A vehicle outside the position box (e.g. still on the ground, z = 0 < z_min) is planned for
            # from the box's edge: the QP stays feasible and the plan leads it back inside.
            xi0 = np.stack([np.clip(ctl.position, self._box[0], self._box[1]), ctl.velocity], axis=2)
            self._acc, ok = self._blocks[self.planar].first_inputs(xi0, target)  # solve_batch's plan[0], ok
            if not ok.all():
                self.failures += int((~ok).sum())
                self._acc[~ok] = np.clip(-2.0 * ctl.velocity[~ok], -3.0, 3.0)  # hold: brake to a stop
        self._tick += 1
        cmd, self.setpoint = acceleration_to_command(
            self.model, self._acc, ctl, ref.yaw, self.k_rot, self._kw, bF, bT
        )  # (5.19)–(5.24); the setpoint is what an agent in attitude mode sends its vehicle's autopilot
        self.telemetry = {"v_des": self.v_des.copy()}
        return cmd

    def applied(self, t: float, wrench: np.ndarray, measured: np.ndarray | None = None) -> None:
        """The ``(N, 4)`` wrench sent at ``t`` (and that of measured rotor speeds, if reported), for the observer."""
        if self.obs is not None and self._est is not None:
            self.obs.applied(t, self._est, wrench, measured)
