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
    """What acts on the vehicles from outside, updated at ``rate_hz`` and held in between.

    Parameters
    ----------
    wind : WindField
        Constant wind, gusts and turbulence (default still air).
    wrench : ScheduledWrench
        Scheduled external forces and torques (default none).
    battery : Battery
        Motor efficiency over time, a draining battery (default full).
    rate_hz : float
        Update rate (Hz).
    """

    wind: WindField = field(default_factory=WindField)
    wrench: ScheduledWrench = field(default_factory=ScheduledWrench)
    battery: Battery = field(default_factory=Battery)
    rate_hz: float = 100.0

    def apply(self, t: float, plant: Multirotors) -> None:
        """Set the plant's external wrench, wind and motor efficiency to their values at time ``t``."""
        f, tau = self.wrench(t)
        plant.f_ext[:] = f
        plant.tau_ext[:] = tau
        plant.wind[:] = self.wind(t)
        plant.efficiency[:] = self.battery.efficiency(t)


@dataclass
class SimResult:
    """Logged time series (``log``: name → array with time first) and run statistics.

    Parameters
    ----------
    log : dict of str to ndarray
        Signal → samples at the log rate, time first: ``t`` ``(T,)``, ``position`` ``(T, N, 3)``,
        ``ref_position``, ``est_position``, ``euler``, ``thrust_cmd``, ``rotor_cmd``, ``f_ext``, … and the
        controller's telemetry as ``ctrl_<key>``.
    info : dict
        Run statistics: ``sim_time_s``, ``wall_time_s``, ``realtime_factor``, ``interrupted``, the
        allocator's and controller's counters, ``controller``, and a planner's ``planner_<key>``.
    switch_times : list of float
        The times (s) at which the reference gave a new waypoint.
    """

    log: dict[str, np.ndarray]
    info: dict[str, float | int | bool | str]
    switch_times: list[float]

    @property
    def t(self) -> np.ndarray:
        """The log's sample times ``(T,)`` (s)."""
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
    """One closed loop: plant, sensing (or perfect state), controller, allocator, disturbances.

    Usually built by :func:`~rotorswarm.sim.assembly.assemble` (or
    :func:`~rotorswarm.sim.scenario.build_simulation`). :meth:`run` flies a whole duration;
    :meth:`reset` and :meth:`step` drive the same loop one control period at a time.

    Parameters
    ----------
    plant : Multirotors
        The vehicles' dynamics.
    controller : Controller
        The controller (its ``rate_hz`` is the control rate).
    allocator : Allocator
        Thrust and torque → rotor speeds, on the controller's nominal airframe.
    trajectory : Trajectory
        The reference (a :class:`~rotorswarm.trajectory.Planner` is re-planned at its own rate).
    estimator : Estimator, optional
        The sensing chain; None gives the controller the true state.
    disturbances : Disturbances, optional
        Wind, wrench and battery; default none.
    log_rate_hz : float
        The log rate (Hz).
    clock : Clock, optional
        Paces the control instants (default :class:`~rotorswarm.sim.clock.SimulatedClock`).
    command_source : callable, optional
        ``(t, estimate, reference) -> rotor speeds (N, M)`` in place of the controller and allocator.
    rotor_telemetry : bool
        The vehicles report their rotor speeds (ESC telemetry): at each control instant the wrench of the
        plant's rotor speeds is given to the controller with the wrench sent (``Controller.applied``'s
        ``measured``), for an observer's motor model to start from. Default False (the thesis).

    Attributes
    ----------
    estimate : StateEstimate or None
        The estimate at the last control instant.
    reference : Reference or None
        The reference at the last control instant.
    command : Command or None
        The last command.
    rotor_cmd : ndarray, shape (N, M)
        The rotor speeds commanded (rad/s).
    before_control, after_control : list of callable
        Hooks called with ``t`` at each control instant, before the controller and after its command.
    fast_loops : list of (str, float, callable)
        Loops ``(name, rate_hz, fn(t))`` at rates of their own, run after the controller when both are due.
    """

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
        rotor_telemetry: bool = False,
    ) -> None:
        self.plant = plant
        self.rotor_telemetry = bool(rotor_telemetry)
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
        # Loops of their own rate that run after the controller at an instant where both are due, as
        # ``(name, rate_hz, fn(t))``: e.g. the swarm world's autopilot inner loop (swarm/world.py).
        self.fast_loops: list[tuple[str, float, Callable[[float], None]]] = []
        # Where the rotor-speed commands come from: the controller and the allocator (None, the default),
        # or e.g. the swarm's world process, which sends the sensor data to the agents and returns their
        # commands. The controller then only names the control rate, and the logged command is the wrench
        # of the rotor speeds.
        self.command_source = command_source
        # The loop's schedule and where it stands (see _start); built by reset(), step() or run().
        self._tasks: list[_Task] | None = None
        self._logger: _Logger | None = None
        self._control_index = 0
        self._k = 0
        self._next = 0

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
        # Observers need the wrench of the rotor commands actually sent, after saturation (3.37), and, with
        # rotor telemetry, that of the rotor speeds at this instant.
        measured = self.allocator.speeds_to_wrench(self.plant.rotor_speed) if self.rotor_telemetry else None
        self.controller.applied(t, self.allocator.speeds_to_wrench(self.rotor_cmd), measured)

    def _plan(self, t: float) -> None:
        assert isinstance(self.trajectory, Planner)
        self.trajectory.update(t, self._estimated(t))

    # -- the loop ------------------------------------------------------------------------------
    def _start(self, log_duration: float | None) -> None:
        """Build the task schedule from t = 0 (and the logger, for ``log_duration`` seconds if given)."""
        dt = self.plant.dt
        tasks = [_Task("disturbance", self.disturbances.rate_hz, self._disturb, dt)]
        if self.estimator is not None:
            tasks.append(_Task("mocap", self.estimator.mocap.rate_hz, self._mocap, dt))
            tasks.append(_Task("imu", self.estimator.imu.rate_hz, self._imu, dt))
        if isinstance(self.trajectory, Planner):
            tasks.append(_Task("planner", self.trajectory.rate_hz, self._plan, dt))
        self._control_index = len(tasks)
        tasks.append(_Task("control", self.controller.rate_hz, self._control_instant, dt))
        tasks.extend(_Task(name, rate, fn, dt) for name, rate, fn in self.fast_loops)
        self._logger = None
        if log_duration is not None:
            logger = _Logger(self.plant, self.allocator, int(log_duration * self.log_rate_hz) + 2)
            tasks.append(_Task("log", self.log_rate_hz, lambda t: logger.record(t, self), dt))
            self._logger = logger
        self._tasks = tasks
        # Where the loop stands: physics step ``_k``, and the tasks at that instant before ``_next`` have run.
        self._k = 0
        self._next = 0

    def _advance(self, k_end: int, stop: int, progress: Callable[[float], None] | None = None) -> None:
        """Run the loop from where it stands to physics step ``k_end``, where only ``tasks[:stop]`` run.

        At every instant the due tasks run in the order of the schedule, then the plant is integrated in
        one call up to the next instant at which a task is due (or ``k_end``).
        """
        tasks, p = self._tasks, self.plant
        dt = p.dt
        k, i = self._k, self._next
        last_progress = time.perf_counter()
        while True:
            t = k * dt
            last = len(tasks) if k < k_end else stop
            while i < last:
                task = tasks[i]
                if task.next_k <= k:
                    task.fn(t)
                    task.advance(dt)
                i += 1
                self._next = i
            if k >= k_end:
                break
            k_next = min(min(task.next_k for task in tasks), k_end)
            p.step(self.rotor_cmd, k_next - k)
            k = k_next
            i = 0
            self._k, self._next = k, 0
            if not np.isfinite(p.state).all():
                raise FloatingPointError(f"vehicle state became non-finite at t = {k * dt:.3f} s")
            if progress is not None and time.perf_counter() - last_progress > 0.1:
                progress(k * dt)
                last_progress = time.perf_counter()

    @property
    def time(self) -> float:
        """Simulation time (s) where the loop stands: 0 before the first :meth:`reset`, :meth:`step` or :meth:`run`."""
        return self._k * self.plant.dt

    @property
    def control_period(self) -> float:
        """Seconds between two control instants (``1 / controller.rate_hz``)."""
        return 1.0 / self.controller.rate_hz

    def reset(
        self, state: np.ndarray | None = None, *, log_duration: float | None = None, reset_controller: bool = True
    ) -> float:
        """Restart the loop at t = 0, paused at the first control instant.

        Parameters
        ----------
        state : numpy.ndarray, optional
            Plant state ``(N, 18 + M)`` to start from (see :mod:`rotorswarm.vehicle.dynamics`); by default the
            plant keeps its current state. The plant's step counter restarts either way.
        log_duration : float, optional
            Log at ``log_rate_hz`` for this many seconds (read with :meth:`result`); by default nothing is
            logged, which is what a reinforcement-learning loop wants.
        reset_controller : bool, default True
            Clear the controller's memory (:meth:`~rotorswarm.control.base.Controller.reset`).

        Returns
        -------
        float
            The simulation time, 0.0.

        Notes
        -----
        The tasks due at t = 0 that come before the controller (disturbances, motion capture, IMU,
        planner) have run when this returns, so :meth:`estimated` is the estimate the controller will
        see; the first :meth:`step` runs the controller at t = 0. The estimator, disturbances and
        reference keep their own state: for a fresh random flight build a new simulation with
        :func:`rotorswarm.sim.assembly.assemble`.
        """
        p = self.plant
        if state is not None:
            arr = np.asarray(state, float)
            if arr.shape != p.state.shape:
                raise ConfigError("state", f"shape {arr.shape} does not match the plant's {p.state.shape}")
            if not np.isfinite(arr).all():
                raise ConfigError("state", "must be finite")
            p.state[:] = arr
        p.steps, p.time = 0, 0.0
        if reset_controller:
            self.controller.reset()
        self.command = None
        self.estimate = self.reference = None
        self._start(log_duration)
        self._advance(0, self._control_index)
        return 0.0

    def step(self, until: float | None = None) -> float:
        """Advance the loop by one control period, or to the time ``until``.

        Parameters
        ----------
        until : float, optional
            Simulation time (s) to advance to; rounded to the physics step. By default the next control
            instant after the current time.

        Returns
        -------
        float
            The simulation time reached.

        Notes
        -----
        The order of the tasks is :meth:`run`'s: at each instant disturbances → sensors → planner →
        controller (with the ``before_control`` hooks, the clock and the ``command_source``) →
        ``after_control`` hooks → log. A step ends *before* the controller at the instant it reaches:
        the sensors have measured there (:meth:`estimated` is fresh) and the next step starts by
        computing the command, so an outside agent (e.g. a ``command_source`` reading a policy's action)
        decides between two steps. Without a :meth:`reset` first, the loop starts at t = 0 as it stands.
        """
        if self._tasks is None:
            self._start(None)
        dt = self.plant.dt
        if until is None:
            control = self._tasks[self._control_index]
            # The control task is due here and has not run yet (a pause), or it is due later.
            k_end = control.next_k
            if k_end <= self._k:
                k_end = max(self._k + 1, math.ceil((control.next_t + control.period) / dt - 1e-9))
        else:
            k_end = round(until / dt)
            if k_end < self._k:
                raise ConfigError("until", f"{until} s lies before the simulation time {self.time:.6g} s")
        self._advance(k_end, self._control_index)
        return self.time

    def routes(self) -> list[dict[str, object]]:
        """Every global route planned in the run (an obstacle controller's or planner's route follower,
        :mod:`rotorswarm.mpc.follow`): ``[{"t_s": planned at, "points_m": vertices (K, 3)}, …]``, first to
        last; empty without one. In :meth:`result`'s ``info["routes"]``, for the plots."""
        for owner in (self.controller, self.trajectory):
            follower = getattr(owner, "follower", None)
            if follower is not None and getattr(follower, "routes", None):
                return [{"t_s": float(t), "points_m": np.asarray(p).tolist()} for t, p in follower.routes]
        return []

    def estimated(self) -> StateEstimate:
        """What the controller would see now: the estimator's state, or the true state (perfect sensing)."""
        return self._estimated(self.time)

    def result(self, info: dict[str, float | int | bool | str] | None = None) -> SimResult:
        """The log since the last :meth:`reset` (with ``log_duration``) or :meth:`run`, and run statistics."""
        out: dict[str, float | int | bool | str] = {
            "sim_time_s": self.time,
            **(info or {}),
            "saturated_commands": self.allocator.saturated_count,
            "yaw_limited_commands": self.allocator.yaw_limited_count,
            "total_commands": self.allocator.command_count,
            "nonfinite_commands": self.controller.nonfinite_count,
            "controller": self.controller.name,
            "touchdowns": int(self.plant.touchdowns.sum()),  # vehicles that hit the ground (vehicle/dynamics.py)
            "max_impact_speed_m_s": float(self.plant.impact_speed.max(initial=0.0)),
        }
        for key, value in getattr(self.trajectory, "stats", dict)().items():
            out[f"planner_{key}"] = value
        routes = self.routes()
        if routes:
            out["routes"] = routes  # type: ignore[assignment]
        switch = getattr(self.trajectory, "switch_times", lambda: [0.0])()
        log = self._logger.finish() if self._logger is not None else {}
        return SimResult(log, out, list(switch))

    def logged_since(self, row: int) -> tuple[dict[str, np.ndarray], int]:
        """The log rows from ``row`` on (copies, the same keys as :attr:`SimResult.log`) and the next row.

        For writing a running simulation's log incrementally (:mod:`rotorswarm.sim.chunks`): call it with
        the row it returned last time.
        """
        lg = self._logger
        if lg is None:
            return {}, row
        end = lg.i
        return lg.rows(row, end), end

    def run(self, duration: float, progress: Callable[[float], None] | None = None) -> SimResult:
        """Simulate ``duration`` seconds from t = 0 and log them.

        Parameters
        ----------
        duration : float
            Seconds to simulate; the tasks due at ``duration`` run too (the last log row is there).
        progress : callable, optional
            Called with the simulation time about every 0.1 s of wall time, and at the end.

        Returns
        -------
        SimResult
            The log and the run's statistics (``sim_time_s``, ``wall_time_s``, ``realtime_factor``,
            ``interrupted``, allocator and controller counters, the planner's statistics).

        Notes
        -----
        The same loop as :meth:`reset` and :meth:`step` (the schedule restarts at t = 0; the plant, the
        controller and the rest keep their state). Ctrl-C stops early and keeps everything logged so far.
        """
        if not duration > 0:
            raise ConfigError("duration_s", f"must be > 0, got {duration}")
        n_end = round(duration / self.plant.dt)
        self._start(duration)
        wall0 = time.perf_counter()
        interrupted = False
        try:
            self._advance(n_end, len(self._tasks), progress)
        except KeyboardInterrupt:
            interrupted = True
        wall = time.perf_counter() - wall0
        if progress is not None and not interrupted:
            progress(self.time)
        sim_time = self.time
        return self.result(
            {
                "sim_time_s": sim_time,
                "wall_time_s": wall,
                "realtime_factor": sim_time / wall if wall > 0 else float("inf"),
                "interrupted": interrupted,
            }
        )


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

    def __init__(self, plant: Multirotors, allocator: Allocator, capacity: int) -> None:
        n, m = plant.n, plant.params.n_rotors
        self.allocator = allocator
        shapes = {
            "t": (),
            "position": (n, 3),
            "velocity": (n, 3),
            "attitude": (n, 3, 3),
            "angular_velocity": (n, 3),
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
        }
        self.data = {k: np.full((capacity, *s), np.nan) for k, s in shapes.items()}
        # The log's signals in their documented order; ``finish`` derives euler, tilt and wrench_sent.
        self.keys = [k for k in shapes if k != "attitude"]
        self.keys.insert(self.keys.index("velocity") + 1, "euler")
        self.keys.insert(self.keys.index("angular_velocity") + 1, "tilt")
        self.keys.append("wrench_sent")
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
        d["attitude"][i] = p.attitude
        d["angular_velocity"][i] = p.angular_velocity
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
        for key, val in sim.controller.telemetry.items():
            val = np.asarray(val)
            if 1 <= val.ndim <= 3 and val.shape[0] == p.n:
                if key not in self.extra:
                    self.extra[key] = np.full((self.capacity, *val.shape), np.nan)
                self.extra[key][i] = val
        self.i += 1

    def rows(self, start: int, end: int) -> dict[str, np.ndarray]:
        """Copies of rows ``start:end`` of every signal, with the derived ones (euler, tilt, wrench_sent)
        computed once over those rows rather than at every sample."""
        out = {k: v[start:end].copy() for k, v in self.data.items()}
        attitude = out.pop("attitude")
        rotor_cmd = out["rotor_cmd"]
        sent = self.allocator.speeds_to_wrench(rotor_cmd.reshape(-1, rotor_cmd.shape[-1]))
        derived = {
            "euler": rotation_to_euler(attitude),
            "tilt": tilt_angle(attitude),
            "wrench_sent": sent.reshape(*rotor_cmd.shape[:-1], 4),
        }
        out = {k: out[k] if k in out else derived[k] for k in self.keys}
        out.update({f"ctrl_{k}": v[start:end].copy() for k, v in self.extra.items()})
        return out

    def finish(self) -> dict[str, np.ndarray]:
        return self.rows(0, self.i)
