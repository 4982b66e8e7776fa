"""The multi-rate simulation runner.

Physics runs at a fixed step (1 kHz by default); every other part runs at its own rate and holds its
output in between (zero-order hold): disturbances, motion capture, IMU and estimator, the controller
(100 Hz in the thesis) and the logger. At a common instant the order is disturbances → sensors →
estimator → controller → log, so the controller always sees the newest measurements.

Between two events the plant is advanced in one compiled call, which is what makes a 1 kHz
simulation with a 100 Hz controller run many times faster than real time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from rotorswarm.control.base import Command, Controller, Reference, StateEstimate
from rotorswarm.disturbance.battery import Battery
from rotorswarm.disturbance.wind import WindField
from rotorswarm.disturbance.wrench import ScheduledWrench
from rotorswarm.errors import ConfigError
from rotorswarm.geometry import rotation_to_euler, tilt_angle
from rotorswarm.sensing.estimator import Estimator, perfect_estimate
from rotorswarm.sim.clock import Clock, SimulatedClock
from rotorswarm.trajectory import Planner, Trajectory
from rotorswarm.vehicle.allocation import Allocator
from rotorswarm.vehicle.dynamics import Multirotors


@dataclass
class Disturbances:
    wind: WindField = field(default_factory=WindField)
    wrench: ScheduledWrench = field(default_factory=ScheduledWrench)
    battery: Battery = field(default_factory=Battery)
    rate_hz: float = 100.0

    def apply(self, t: float, plant: Multirotors) -> None:
        f, tau = self.wrench(t)
        plant.f_ext[:] = f
        plant.tau_ext[:] = tau
        plant.wind[:] = self.wind(t)
        plant.efficiency[:] = self.battery.efficiency(t)


@dataclass
class SimResult:
    """Logged time series (``log``: name → array with time first) and run statistics."""

    log: dict[str, np.ndarray]
    info: dict[str, float | int | bool | str]
    switch_times: list[float]

    @property
    def t(self) -> np.ndarray:
        return self.log["t"]


class _Task:
    __slots__ = ("fn", "name", "next_k", "next_t", "period")

    def __init__(self, name: str, rate_hz: float, fn: Callable[[float], None], dt: float) -> None:
        if not rate_hz > 0:
            raise ConfigError(f"rates.{name}_hz", f"must be > 0, got {rate_hz}")
        self.name, self.period, self.fn = name, 1.0 / rate_hz, fn
        self.next_t = 0.0
        self.next_k = 0

    def advance(self, dt: float) -> None:
        self.next_t += self.period
        self.next_k = math.ceil(self.next_t / dt - 1e-9)


CommandSource = Callable[[float, StateEstimate, Reference], np.ndarray]
"""``(t, estimate, reference) -> rotor speeds (N, M)``: what replaces the controller in a :class:`Simulation`."""


class Simulation:
    """One closed loop: plant, sensing (or perfect state), controller, allocator, disturbances."""

    def __init__(
        self,
        plant: Multirotors,
        controller: Controller,
        allocator: Allocator,
        trajectory: Trajectory,
        estimator: Estimator | None = None,
        disturbances: Disturbances | None = None,
        log_rate_hz: float = 100.0,
        clock: Clock | None = None,
        command_source: CommandSource | None = None,
    ) -> None:
        self.plant = plant
        self.controller = controller
        self.allocator = allocator
        self.trajectory = trajectory
        self.estimator = estimator
        self.disturbances = disturbances or Disturbances()
        self.log_rate_hz = log_rate_hz
        self.rotor_cmd = plant.rotor_speed.copy()
        self.command = None
        self.estimate: StateEstimate | None = None
        self.reference: Reference | None = None
        self.clock: Clock = clock or SimulatedClock()
        # Called with t at each control instant: before the clock is paced and the controller runs (e.g. to
        # apply an operator's request, or to stop the run by raising), and after the command is out.
        self.before_control: list[Callable[[float], None]] = []
        self.after_control: list[Callable[[float], None]] = []
        # Where the rotor-speed commands come from: the controller and the allocator (None, the default),
        # or e.g. the swarm's world process, which sends the sensor data to the agents and returns their
        # commands. The controller then only names the control rate, and the logged command is the wrench
        # of the rotor speeds.
        self.command_source = command_source

    # -- tasks --------------------------------------------------------------------------------
    def _disturb(self, t: float) -> None:
        self.disturbances.apply(t, self.plant)

    def _mocap(self, t: float) -> None:
        assert self.estimator is not None
        self.estimator.mocap.sample(t, self.plant.position, self.plant.attitude)
        self.estimator.on_mocap(t)

    def _imu(self, t: float) -> None:
        assert self.estimator is not None
        p = self.plant
        gyro, accel = self.estimator.imu.measure(p.angular_velocity, p.acceleration, p.attitude)
        self.estimator.on_imu(gyro, accel)
        self.estimator.on_mocap(t)

    def _estimated(self, t: float) -> StateEstimate:
        """The estimator's state at ``t``, or the true state until the estimator is ready (or without one)."""
        p = self.plant
        if self.estimator is None or not self.estimator.ready:
            return perfect_estimate(p.position, p.velocity, p.attitude, p.angular_velocity, p.acceleration)
        return self.estimator.estimate(t)

    def _sense(self, t: float) -> tuple[StateEstimate, Reference]:
        """Estimate and reference (one row per vehicle) at a control instant; kept for the logger."""
        est, ref = self._estimated(t), self.trajectory(t)
        if ref.position.shape[0] != self.plant.n:
            ref = _broadcast_reference(ref, self.plant.n)
        self.estimate, self.reference = est, ref
        return est, ref

    def _control_instant(self, t: float) -> None:
        for hook in self.before_control:
            hook(t)
        self.clock.pace(t)
        self._control(t)
        for hook in self.after_control:
            hook(t)

    def _control(self, t: float) -> None:
        est, ref = self._sense(t)
        if self.command_source is not None:
            self.rotor_cmd = self.command_source(t, est, ref)
            w = self.allocator.speeds_to_wrench(self.rotor_cmd)
            self.command = Command(w[:, 0], w[:, 1:])
            return
        cmd = self.controller.safe_update(t, est, ref)
        self.command = cmd
        self.rotor_cmd = self.allocator(cmd.thrust, cmd.torque)
        # Observers need the wrench of the rotor commands actually sent, after saturation (3.37).
        self.controller.applied(t, self.allocator.speeds_to_wrench(self.rotor_cmd))

    def _plan(self, t: float) -> None:
        assert isinstance(self.trajectory, Planner)
        self.trajectory.update(t, self._estimated(t))

    # -- run ----------------------------------------------------------------------------------
    def run(self, duration: float, progress: Callable[[float], None] | None = None) -> SimResult:
        """Simulate ``duration`` seconds. Ctrl-C stops early and keeps everything logged so far."""
        if not duration > 0:
            raise ConfigError("duration_s", f"must be > 0, got {duration}")
        p = self.plant
        dt = p.dt
        n_end = round(duration / dt)
        tasks = [_Task("disturbance", self.disturbances.rate_hz, self._disturb, dt)]
        if self.estimator is not None:
            tasks.append(_Task("mocap", self.estimator.mocap.rate_hz, self._mocap, dt))
            tasks.append(_Task("imu", self.estimator.imu.rate_hz, self._imu, dt))
        if isinstance(self.trajectory, Planner):
            tasks.append(_Task("planner", self.trajectory.rate_hz, self._plan, dt))
        tasks.append(_Task("control", self.controller.rate_hz, self._control_instant, dt))
        logger = _Logger(p, int(duration * self.log_rate_hz) + 2)
        tasks.append(_Task("log", self.log_rate_hz, lambda t: logger.record(t, self), dt))
        wall0 = time.perf_counter()
        interrupted = False
        k = 0
        last_progress = wall0
        try:
            while True:
                t = k * dt
                for task in tasks:
                    if task.next_k <= k:
                        task.fn(t)
                        task.advance(dt)
                if k >= n_end:
                    break
                k_next = min(min(task.next_k for task in tasks), n_end)
                p.step(self.rotor_cmd, k_next - k)
                k = k_next
                if not np.isfinite(p.state).all():
                    raise FloatingPointError(f"vehicle state became non-finite at t = {k * dt:.3f} s")
                if progress is not None and time.perf_counter() - last_progress > 0.1:
                    progress(k * dt)
                    last_progress = time.perf_counter()
        except KeyboardInterrupt:
            interrupted = True
        wall = time.perf_counter() - wall0
        if progress is not None and not interrupted:
            progress(k * dt)
        sim_time = k * dt
        info: dict[str, float | int | bool | str] = {
            "sim_time_s": sim_time,
            "wall_time_s": wall,
            "realtime_factor": sim_time / wall if wall > 0 else float("inf"),
            "interrupted": interrupted,
            "saturated_commands": self.allocator.saturated_count,
            "yaw_limited_commands": self.allocator.yaw_limited_count,
            "total_commands": self.allocator.command_count,
            "nonfinite_commands": self.controller.nonfinite_count,
            "controller": self.controller.name,
        }
        for key, value in getattr(self.trajectory, "stats", dict)().items():
            info[f"planner_{key}"] = value
        switch = getattr(self.trajectory, "switch_times", lambda: [0.0])()
        return SimResult(logger.finish(), info, list(switch))


def _broadcast_reference(ref: Reference, n: int) -> Reference:
    def b(a: np.ndarray) -> np.ndarray:
        return np.broadcast_to(a, (n, *a.shape[1:])).copy()

    return Reference(
        *(
            b(getattr(ref, f))
            for f in (
                "position",
                "velocity",
                "acceleration",
                "jerk",
                "snap",
                "yaw",
                "yaw_rate",
                "yaw_acceleration",
            )
        )
    )


class _Logger:
    """Preallocated arrays at the log rate; ``finish`` trims them to what was recorded."""

    def __init__(self, plant: Multirotors, capacity: int) -> None:
        n, m = plant.n, plant.params.n_rotors
        shapes = {
            "t": (),
            "position": (n, 3),
            "velocity": (n, 3),
            "euler": (n, 3),
            "angular_velocity": (n, 3),
            "tilt": (n,),
            "ref_position": (n, 3),
            "ref_velocity": (n, 3),
            "est_position": (n, 3),
            "est_velocity": (n, 3),
            "thrust_cmd": (n,),
            "torque_cmd": (n, 3),
            "rotor_cmd": (n, m),
            "rotor_speed": (n, m),
            "f_ext": (n, 3),
            "tau_ext": (n, 3),
            "wind": (n, 3),
            "efficiency": (n,),
            "target_position": (n, 3),
            "acceleration": (n, 3),
            "angular_acceleration": (n, 3),
            "wrench_sent": (n, 4),
        }
        self.data = {k: np.full((capacity, *s), np.nan) for k, s in shapes.items()}
        self.extra: dict[str, np.ndarray] = {}
        self.i = 0
        self.capacity = capacity

    def record(self, t: float, sim: Simulation) -> None:
        if self.i >= self.capacity or sim.estimate is None:
            return
        p, d, i = sim.plant, self.data, self.i
        d["t"][i] = t
        d["position"][i] = p.position
        d["velocity"][i] = p.velocity
        d["euler"][i] = rotation_to_euler(p.attitude)
        d["angular_velocity"][i] = p.angular_velocity
        d["tilt"][i] = tilt_angle(p.attitude)
        d["ref_position"][i] = sim.reference.position
        d["ref_velocity"][i] = sim.reference.velocity
        d["est_position"][i] = sim.estimate.position
        d["est_velocity"][i] = sim.estimate.velocity
        d["thrust_cmd"][i] = sim.command.thrust
        d["torque_cmd"][i] = sim.command.torque
        d["rotor_cmd"][i] = sim.rotor_cmd
        d["rotor_speed"][i] = p.rotor_speed
        d["f_ext"][i] = p.f_ext
        d["tau_ext"][i] = p.tau_ext
        d["wind"][i] = p.wind
        d["efficiency"][i] = p.efficiency[:, 0]
        target = getattr(sim.trajectory, "target", None)
        d["target_position"][i] = sim.reference.position if target is None else target(t).position
        d["acceleration"][i] = p.acceleration
        d["angular_acceleration"][i] = p.angular_acceleration
        d["wrench_sent"][i] = sim.allocator.speeds_to_wrench(sim.rotor_cmd)
        for key, val in sim.controller.telemetry.items():
            val = np.asarray(val)
            if 1 <= val.ndim <= 3 and val.shape[0] == p.n:
                if key not in self.extra:
                    self.extra[key] = np.full((self.capacity, *val.shape), np.nan)
                self.extra[key][i] = val
        self.i += 1

    def finish(self) -> dict[str, np.ndarray]:
        out = {k: v[: self.i] for k, v in self.data.items()}
        out.update({f"ctrl_{k}": v[: self.i] for k, v in self.extra.items()})
        return out
