"""The firmware rig (``rotorswarm swarm up --firmware betaflight``): the lab's software on simulated physics.

In the lab each UAV's computer runs its agent, reads its pose from the motion capture (``rotorswarm mocap``)
and drives its own flight controller through its vehicle link (:mod:`rotorswarm.bridges.link`). The rig keeps
all of that — the same processes, configuration and links — and replaces only the physical world: this
process (the rig's ``rotorswarm world``)

* simulates the physics of N vehicles (the swarm's plant, mismatch, wind and battery, from the same seed as
  every other run: :func:`~rotorswarm.sim.formation.formation_parts`), each flown by its own Betaflight 4.6
  SITL in its own network namespace, **in lock-step** (:class:`~rotorswarm.bridges.sitl_lockstep.LockstepRig`:
  one state packet per 1 ms physics step, the SITL's clock the packets' simulated time, its motor outputs the
  vehicle's rotor commands; Betaflight's ``QUADP`` mixer on a "+" quadrotor);
* is each vehicle's sensors for its flight controller (the IMU model of the scenario's sensing at 1 kHz, into
  every state packet, the gyro's bias at the start calibrated out as Betaflight does at boot on a real
  vehicle; the attitude as the NED/FRD quaternion Betaflight's SITL takes as its estimate) and the pilot's radio (the UDP RC
  receiver: arm switch low, the MSP-override switch high; silent from ``RADIO_OFF_AFTER_S`` after the start,
  so that Betaflight's failsafe watches the agent's MSP frames, ``msp_override_failsafe = ON``);
* streams every vehicle's pose as OptiTrack Motive does (:class:`~rotorswarm.sensing.natnet.NatNetServer`,
  z up, multicast on loopback), from the scenario's motion-capture model (its noise and latency), for the
  ``rotorswarm mocap`` process to read through the ``motioncapture`` library, exactly as in the lab; the
  agents reach their SITLs only through ``--vehicle betaflight:tcp:127.0.0.1:PORT`` (each SITL's MSP port,
  forwarded out of its namespace).

Lock-step. Each control instant (100 Hz) the world sends the NatNet frame of that instant, waits until the
mocap process has published it (its SENSOR samples, which this process hears) and every agent has answered
it (the setpoint copy each agent puts on its motor key, which the world does not fly: the SITL flies its
vehicle), then runs the 10 physics steps and SITL exchanges to the next instant. libmotioncapture passes no
frame time on, so the frame carries its instant's index in the x position of a reserved rigid body,
:data:`~.fleet.CLOCK_BODY` (:func:`~.fleet.clock_position`), which the mocap process reads as its clock (:mod:`.mocap`); a lab's system has no such
body, and the mocap process stamps frames on arrival there. A process that stops answering (killed, or its
link cut) is waited for no longer after ``ANSWERING_PERIODS`` instants, and is waited for again once it
answers; without the mocap process (no pose published for ``MOCAP_GONE_S``) the world paces itself to the wall
clock (the vehicles' flight controllers fly on).

Before the start the SITLs boot and run ``PRE_ROLL_S`` of simulated time on still, noise-free sensors
(barometer calibration; the gyro's is the rig's own, in :class:`RigWorld`; Betaflight watches its receiver
only from 5 s of uptime), then the world idles at the wall clock's pace on still packets, streaming the vehicles' poses at rest so that the mocap process and
the agents can connect, until the mocap process starts the run (CONTROL start). The simulation (t = 0) and its
random draws begin there, so that two runs of the same seed fly the same inputs.

Faults for tests and drills (``faults`` of the configuration, :func:`check_faults`): ``{"t": 12.0,
"lose_body": 2, "for_s": 1.0}`` leaves a rigid body out of the stream; ``{"t": 12.0, "cut_msp": 1}`` closes a
vehicle's MSP link (its forwarder).
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.atomic import write_json_atomically
from rotorswarm.bridges.betaflight import fdm_bytes, motor_to_rotor_order
from rotorswarm.bridges.frames import ThrustScale
from rotorswarm.errors import ConfigError
from rotorswarm.sensing.imu import IMU
from rotorswarm.sim.clock import SimulatedClock
from rotorswarm.sim.formation import formation_parts
from rotorswarm.sim.runner import Simulation
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.fleet import CLOCK_BODY, check_faults, clock_position
from rotorswarm.swarm.messages import CONTROL_START, CONTROL_STOP, Kind, Message, ReplayWindow, decode
from rotorswarm.swarm.node import case_of
from rotorswarm.swarm.transport import Inbox, close_session, guarded, key, open_session, payload_bytes
from rotorswarm.swarm.world import ANSWERING_PERIODS, VehicleWatch, swarm_metrics
from rotorswarm.trajectory import Hover
from rotorswarm.vehicle.airframe import load_airframe

LOOP_HZ = 1000.0  # one SITL exchange per physics step
IMU_STREAM = 7  # the flight controllers' IMUs draw from the seed's stream [seed, IMU_STREAM]
PRE_ROLL_S = 5.5  # simulated seconds of still sensors before the start (Betaflight watches its receiver from 5 s)
RADIO_OFF_AFTER_S = 3.0  # the pilot's radio falls silent this long after the start (simulated time)
START_WAIT_S = 120.0  # wall seconds the rig waits for the mocap process to start the run
LANDING_DECEL_M_S2 = 0.3  # Betaflight's failsafe landing: its throttle holds this much less than the weight
FAILSAFE_LANDING_S = 10.0  # ... for this long, then disarms (failsafe_landing_time)
MOCAP_GONE_S = 3.0  # wall seconds without the mocap process's samples: it is gone, the world paces itself
RESEND_S = 0.2  # the frame of an instant not yet published is sent again this often (wall s)
BODY_NAME = "uav{}"  # the rig's rigid-body names


def body_name(i: int) -> str:
    """The rig's rigid-body name of vehicle ``i``."""
    return BODY_NAME.format(i)


def rig_fields(n: int, base_port: int, airframe: str = "quadroxl") -> dict[str, Any]:
    """The configuration fields of a firmware rig of ``n`` vehicles from ``base_port`` (``swarm up --firmware``):
    lock-step, attitude setpoints, every agent's vehicle its SITL's forwarded MSP port, the poses from the
    rig's NatNet stream through ``motioncapture``'s optitrack backend."""
    probe = SwarmConfig.__new__(SwarmConfig)  # only for the port layout (SwarmConfig.rig_port)
    probe.n, probe.base_port, probe.firmware = n, base_port, "betaflight"
    return {
        "firmware": "betaflight",
        "lockstep": True,
        "command_mode": "attitude",
        "airframe": airframe,
        "vehicles": {str(i): f"betaflight:tcp:127.0.0.1:{probe.rig_port('msp', i)}" for i in range(n)},
        # Lock-step samples come when the whole pipeline (physics, SITLs, NatNet, mocap, every agent) has run: on
        # a busy machine a gap of a few tenths of a second of wall time is no lost link.
        "sensor_timeout": 0.5,
        "mocap": {
            "system": "optitrack",
            "host": "127.0.0.1",
            "bodies": {body_name(i): i for i in range(n)},
            "options": {"port_command": str(probe.rig_port("natnet"))},
        },
    }


def flight_controller_imu(imu: IMU, seed: int) -> tuple[IMU, np.ndarray]:
    """(IMU, gyro zero) of the flight controllers: the scenario's IMU model ``imu`` sampled at the SITLs'
    :data:`LOOP_HZ` (its noise density and bias walk per second, as specified; the estimator's own IMU runs at
    its own rate), drawing from its own stream ``[seed, IMU_STREAM]``, and the gyro's bias at the start.

    A real Betaflight calibrates its gyro at boot (the bias it reads at rest becomes the gyro's zero) but skips
    that on its SITL's virtual gyro (``gyroSetCalibrationCycles``, ``sensors/gyro.c``), so the rig takes the
    zero off every packet, and what Betaflight flies is the bias's walk since, as on a real vehicle.
    Uncalibrated, the rate loop held the whole bias (0.01 rad/s per axis at one standard deviation) and the
    attitude-to-rate law met it with a steady attitude error of bias/k_R: tilt the position loop asked for and
    never got (docs/fleet.md, "The gyro's calibration")."""
    fc = replace(imu, rate_hz=LOOP_HZ, rng=np.random.default_rng([seed, IMU_STREAM]))
    return fc, fc.gyro_bias.copy()


def pilot_channels(override: bool = True) -> list[int]:
    """The pilot's radio in the rig: sticks centred, throttle low, arm switch (AUX1) low, the MSP-override
    switch (AUX2) high (the agent's MSP frames fly the masked channels, ARM among them)."""
    from rotorswarm.bridges.sitl_lockstep import sticks

    return sticks(arm=False, override=override)


def failsafe_cli(airframe, mass_kg: float, gravity: float = 9.81) -> list[str]:
    """Betaflight's failsafe for the rig's vehicles: on losing the agent's MSP frames (and the radio), level
    (angle mode) at a throttle :data:`LANDING_DECEL_M_S2` short of the weight, then disarm after
    :data:`FAILSAFE_LANDING_S` — what a pilot sets as "slightly below hover" on the real vehicle (here
    from its true mass and the SITL's throttle → motor map, m ≈ 0.005 + 0.992 stick). MSP throughput raised
    for the agents' telemetry (the serial task at 2 kHz)."""
    scale = ThrustScale.of(airframe)
    m = float(scale.motor_command(mass_kg * (gravity - LANDING_DECEL_M_S2)))
    stick = (m - 0.005) / 0.992
    return [
        f"set failsafe_throttle = {round(1000 + 1000 * min(max(stick, 0.0), 1.0))}",
        f"set failsafe_landing_time = {round(FAILSAFE_LANDING_S)}",
        "set serial_update_rate_hz = 2000",
    ]


class RigWorld(Simulation):
    """The rig's world (see the module's description).

    Parameters
    ----------
    cfg : SwarmConfig
        A swarm with ``firmware = "betaflight"``.
    log : logging.Logger
        Where to log.
    rig : LockstepRig, optional
        The SITLs (default: one per vehicle, configured for the rig).
    """

    def __init__(self, cfg: SwarmConfig, log, rig=None) -> None:
        from rotorswarm.bridges.sitl_lockstep import LockstepConfig, LockstepRig
        from rotorswarm.sensing.natnet import NatNetServer

        if cfg.firmware != "betaflight":
            raise ConfigError("firmware", f"the rig flies Betaflight SITLs, got {cfg.firmware!r}")
        self.cfg, self.log = cfg, log
        self.case = case_of(cfg)
        plant, ctrl, alloc, est, dist = formation_parts(self.case)
        super().__init__(
            plant, ctrl, alloc, Hover(np.zeros(3)), est, dist, clock=SimulatedClock(), command_source=self._instant
        )
        n = cfg.n
        self.airframe = load_airframe(cfg.airframe)
        self.order = motor_to_rotor_order(self.airframe)  # Betaflight's QUADP motor k → the airframe's rotor
        self.scale = ThrustScale.of(self.airframe)
        plant.state[:, 2] = 0.0  # on the ground at their starts, rotors stopped
        plant.state[:, 18:] = 0.0
        self.rotor_cmd = np.zeros_like(self.rotor_cmd)
        self.imu = None
        if est is not None:
            self.imu, self.gyro_zero = flight_controller_imu(est.imu, cfg.seed)
        true_mass = float(np.max(plant.params.mass))
        lc = LockstepConfig(
            msp_override_failsafe=True,
            failsafe_procedure="AUTO-LAND",
            failsafe_delay_s=0.2,
            extra_cli=tuple(failsafe_cli(self.airframe, true_mass, float(plant.params.gravity))),
        )
        self.rig = rig or LockstepRig(n, lc, msp_ports=[cfg.rig_port("msp", i) for i in range(n)])
        bodies = {body_name(i): i + 1 for i in range(n)} | {CLOCK_BODY: n + 1}
        data_port = cfg.rig_port("natnet-data")
        group = f"239.255.{(data_port >> 8) & 0xFF}.{data_port & 0xFF}"
        self.natnet = NatNetServer(
            bodies, command_port=cfg.rig_port("natnet"), data_port=data_port, multicast_group=group
        )
        self.fast_loops.append(("firmware", LOOP_HZ, self._exchange))
        self.watch = VehicleWatch(plant)
        self.events: list[dict[str, Any]] = []
        self.faults = check_faults(cfg.faults, n)
        self.lost_bodies: dict[int, float] = {}  # vehicle → until when (s) its body is left out
        self.motors = np.zeros((n, 4))
        self.sitl_t = 0.0  # the SITLs' clock (s): the pre-roll, the idle wait, then the flight
        self._sitl_k = 0
        self.started = False
        self.stopped = False
        self.radio_on = True
        self.frame = 0
        self.mocap_gone = False  # no pose published for MOCAP_GONE_S: the world paces itself
        self.missed = np.zeros(n, int)  # instants in a row an agent did not answer
        self.waited_s: list[float] = []
        self.instant_s: list[float] = []  # wall time from one control instant to the next
        self._instant_at: float | None = None
        self.late = Counter()
        # The network: listen where the agents reach the rig, and link to the mocap process (the ground).
        self.session = open_session(cfg.listen_endpoints("rig"), cfg.endpoints_of("world"), None)
        self.handler_errors: dict[str, int] = {}
        self.sensors = Inbox(
            self._accept_sensor, window=ReplayWindow(), on_reject=lambda w: log.warning("sensor: %s", w)
        )
        self.answers = Inbox(
            self._accept_answer, window=ReplayWindow(max_regress=1.0), on_reject=lambda w: log.warning("answer: %s", w)
        )
        self._subs = [
            self.session.declare_subscriber(key(cfg.name, "sensor", "*"), self.sensors),
            self.session.declare_subscriber(key(cfg.name, "motor", "*"), self.answers),
            self.session.declare_subscriber(
                key(cfg.name, "control"), guarded(self._on_control, self.handler_errors, log)
            ),
        ]
        self.ground_nonce: int | None = None

    # -- messages -----------------------------------------------------------------------------------------
    def _accept_sensor(self, msg: Message) -> str | None:
        if msg.kind != Kind.SENSOR or msg.sender >= self.cfg.n:
            return f"{msg.kind.name} from {msg.sender} on a sensor key"
        return None

    def _accept_answer(self, msg: Message) -> str | None:
        if msg.kind != Kind.SETPOINT or msg.sender >= self.cfg.n:
            return f"{msg.kind.name} from {msg.sender} on a motor key"
        return None

    def _on_control(self, sample) -> None:
        msg = decode(payload_bytes(sample, 64))
        if msg.kind != Kind.CONTROL or msg.sender != 0:
            return
        code = int(msg.body[0])
        if code == CONTROL_START and not self.started:
            self.ground_nonce = msg.nonce
            self.started = True
        elif code == CONTROL_STOP and msg.nonce == self.ground_nonce:
            self.stopped = True

    # -- the SITLs ----------------------------------------------------------------------------------------
    def _still_step(self, rc: bool) -> None:
        """One SITL exchange on still, noise-free sensors (before the start)."""
        self._sitl_k += 1
        self.sitl_t = self._sitl_k / LOOP_HZ
        p = self.plant
        fdms = [
            fdm_bytes(
                self.sitl_t,
                np.zeros(3),
                np.array([0.0, 0.0, p.params.gravity]),
                p.attitude[i],
                p.position[i],
                np.zeros(3),
            )
            for i in range(self.cfg.n)
        ]
        if rc and self._sitl_k % 10 == 0:
            self.rig.send_rc(self.sitl_t, [pilot_channels()] * self.cfg.n)
        self.rig.step(self.sitl_t, fdms)

    def start_sitls(self) -> None:
        """Boot every SITL and run the pre-roll (:data:`PRE_ROLL_S` of still sensors, the radio on)."""
        t0 = time.monotonic()
        self.rig.start()
        for _ in range(round(PRE_ROLL_S * LOOP_HZ)):
            self._still_step(rc=True)
        self.log.info(
            "%d SITLs up and calibrated in %.1f s (MSP on %s)",
            self.cfg.n,
            time.monotonic() - t0,
            self.rig.msp_addresses,
        )

    def wait_for_start(self, timeout: float = START_WAIT_S) -> bool:
        """Idle at the wall clock's pace on still packets, streaming the poses at rest, until CONTROL start."""
        end = time.monotonic() + timeout
        k, t0 = 0, time.monotonic()
        while not self.started and time.monotonic() < end:
            self._still_step(rc=True)
            k += 1
            if k % 10 == 0:  # 100 Hz: the poses at rest, the clock body at −1 (before the start)
                self._stream(-1, self.plant.position, self.plant.attitude)
            time.sleep(max(0.0, t0 + k / LOOP_HZ - time.monotonic()))
        return self.started

    def _exchange(self, t: float) -> None:
        """One physics step's SITL exchange: each vehicle's IMU in, its motor outputs as its rotor commands."""
        if self.stopped:
            return
        p = self.plant
        if self.imu is not None:
            gyro, accel = self.imu.measure(p.angular_velocity, p.acceleration, p.attitude)
            gyro = gyro - self.gyro_zero  # the boot calibration (above)
        else:
            gyro = p.angular_velocity
            accel = np.einsum("nji,nj->ni", p.attitude, p.acceleration + np.array([0.0, 0.0, p.params.gravity]))
        self._sitl_k += 1
        self.sitl_t = self._sitl_k / LOOP_HZ
        fdms = [
            fdm_bytes(self.sitl_t, gyro[i], accel[i], p.attitude[i], p.position[i], p.velocity[i])
            for i in range(self.cfg.n)
        ]
        if self.radio_on and self._sitl_k % 10 == 0:
            self.rig.send_rc(self.sitl_t, [pilot_channels()] * self.cfg.n)
        self.motors = self.rig.step(self.sitl_t, fdms)
        rotor = np.empty((self.cfg.n, 4))
        rotor[:, self.order] = self.scale.rotor_speed(self.motors)
        self.rotor_cmd = rotor

    # -- the control instant ------------------------------------------------------------------------------
    def _stream(self, index: int, position: np.ndarray, attitude: np.ndarray, lost: set[int] | None = None) -> None:
        poses = {body_name(i): (position[i], attitude[i]) for i in range(self.cfg.n) if i not in (lost or set())}
        poses[CLOCK_BODY] = (clock_position(index), np.eye(3))
        self.natnet.publish(self.frame, self.sitl_t, poses)
        self.frame += 1

    def _faults_at(self, t: float) -> set[int]:
        for f in [f for f in self.faults if f["t"] <= t + 1e-9]:
            self.faults.remove(f)
            if "lose_body" in f:
                self.lost_bodies[f["lose_body"]] = t + f.get("for_s", 0.0)
                self._event("body left out", f["lose_body"], f"for {f.get('for_s', 0.0):g} s (fault)")
            else:
                self._cut_msp(f["cut_msp"])
        self.lost_bodies = {i: until for i, until in self.lost_bodies.items() if until > t + 1e-9}
        return set(self.lost_bodies)

    def _cut_msp(self, i: int) -> None:
        sitl = self.rig.sitls[i]
        for f in list(getattr(sitl, "_forwarders", [])):
            f.close()
        self._event("MSP link cut", i, "its forwarder closed (fault)")

    def _instant(self, t: float, est, ref) -> np.ndarray:
        """Control instant ``t``: events, the pose frame, and the lock-step wait for the mocap and the agents."""
        cfg = self.cfg
        now = time.monotonic()
        if self._instant_at is not None:
            self.instant_s.append(now - self._instant_at)
        self._instant_at = now
        for what, i, why in self.watch.update(self.plant):
            self._event(what, i, why)
        if self.radio_on and t >= RADIO_OFF_AFTER_S:
            self.radio_on = False
            self.log.info("t = %.2f s: the pilot's radio falls silent (failsafe on the agents' MSP frames)", t)
        lost = self._faults_at(t)
        if self.estimator is not None and (got := self.estimator.mocap.latest(t)) is not None:
            _, position, attitude = got
        else:
            position, attitude = self.plant.position, self.plant.attitude
        # The frame's time is its index's: the runner's control instants may fall one physics step late (its
        # schedule adds the control period up in floating point), and the mocap process stamps index / rate.
        index = round(t * cfg.control_hz)
        self._stream(index, position, attitude, lost)
        self._wait(index / cfg.control_hz, lost, lambda: self._stream(index, position, attitude, lost))
        return self.rotor_cmd

    def _wait(self, t: float, lost: set[int], resend) -> None:
        """Until the mocap process has published instant ``t`` (the frame sent again every
        :data:`RESEND_S`: a datagram may be lost) and every answering agent has answered it."""
        cfg = self.cfg
        t0 = time.monotonic()
        want = [i for i in range(cfg.n) if i not in lost]

        def published() -> bool:
            return all((g := self.sensors.latest.get(i)) is not None and g[0].stamp >= t - 1e-9 for i in want)

        if not self.mocap_gone:
            while not self.sensors.wait(published, RESEND_S):
                if time.monotonic() - t0 > MOCAP_GONE_S:
                    self.mocap_gone = True
                    self._event(
                        "mocap silent", -1, f"no pose published for {MOCAP_GONE_S:g} s: pacing to the wall clock"
                    )
                    break
                resend()
        if self.mocap_gone:
            if published():  # the mocap process is back
                self.mocap_gone = False
            time.sleep(max(0.0, 1.0 / cfg.control_hz - (time.monotonic() - t0)))
            self.waited_s.append(time.monotonic() - t0)
            return

        def answered(i: int) -> bool:
            g = self.answers.latest.get(i)
            return g is not None and g[0].stamp >= t - 1e-9

        waiting = [i for i in range(cfg.n) if self.missed[i] < ANSWERING_PERIODS and i not in lost]
        end = time.monotonic() + cfg.command_timeout
        while not self.answers.wait(lambda: all(answered(i) for i in waiting), min(RESEND_S, end - time.monotonic())):
            if time.monotonic() >= end:
                break
            resend()  # the mocap sends the instant's samples again, and an agent that has answered, its answer
        for i in range(cfg.n):
            if answered(i):
                self.missed[i] = 0
            else:
                self.missed[i] += 1
                self.late[i] += 1
        self.waited_s.append(time.monotonic() - t0)

    def _event(self, what: str, i: int, why: str) -> None:
        self.events.append({"t": round(self.time, 4), "event": what, "vehicle": i, "reason": why})
        self.log.info("t = %.2f s: %s, vehicle %d: %s", self.time, what, i, why)

    def close(self) -> None:
        self.natnet.close()
        self.rig.stop()
        close_session(self.session, log=self.log)


def _percentiles(a: np.ndarray) -> dict[str, float] | None:
    a = np.asarray(a, float)
    if not len(a):
        return None
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def mission_metrics(cfg: SwarmConfig, log: dict[str, np.ndarray], flying: np.ndarray) -> list[dict[str, Any]]:
    """The formation over each shape of the mission (the configuration's shape, then each scheduled one until
    the next entry): :func:`~rotorswarm.swarm.world.swarm_metrics` of each phase, with its span."""
    phases: list[tuple[float, dict, float | None]] = [(0.0, cfg.shape, cfg.altitude)]
    ends: list[float] = []
    for t, _shape, alt, spec in cfg.scheduled_shapes():
        ends.append(t)
        if "land" not in spec:
            phases.append((t, spec, alt))
    out = []
    for since, spec, alt in phases:
        until = next((e for e in ends if e > since + 1e-9), cfg.duration)
        m = swarm_metrics(cfg, log, flying, spec, alt, since=since, until=until)
        out.append({"since_s": since, "until_s": until, "shape": spec.get("type"), **m})
    return out


def run_rig(cfg: SwarmConfig, run_dir: str | Path | None = None) -> dict[str, Any]:
    """The rig's ``rotorswarm world`` process: boot the SITLs, wait for the start, fly ``duration`` in
    lock-step, write ``world.json`` (events, the formation against the last shape, the real-time factor)."""
    from rotorswarm.sim.chunks import ChunkedLog
    from rotorswarm.swarm.process import ignore_interrupts, setup_logging, terminate_as_interrupt

    terminate_as_interrupt()
    run_dir = Path(run_dir) if run_dir else None
    log = setup_logging("world", run_dir / "logs" if run_dir else None)
    world = RigWorld(cfg, log)
    summary: dict[str, Any] = {"firmware": cfg.firmware, "interrupted": False, "events": world.events}
    res = None
    try:
        world.start_sitls()
        if not world.wait_for_start():
            raise ConfigError("mocap", f"the run was not started within {START_WAIT_S:g} s (is `rotorswarm mocap` up?)")
        log.info("started: the flight from t = 0 (the SITLs' clock at %.2f s)", world.sitl_t)
        chunks = ChunkedLog(world, run_dir, "world", 1.0, {"swarm": cfg.name}) if run_dir else None
        res = world.run(
            cfg.duration, progress=(lambda t: chunks.flush() if chunks is not None and chunks.due() else None)
        )
        summary["interrupted"] = bool(res.info["interrupted"])
        if chunks is not None:
            chunks.complete(res)
    except KeyboardInterrupt:
        summary["interrupted"] = True
    finally:
        ignore_interrupts()
        world.close()
    if res is not None:
        flying = ~world.watch.crashed & ~world.watch.flipped & (world.plant.position[:, 2] > 0.2)
        summary["lost"] = np.flatnonzero(world.watch.crashed | world.watch.flipped).tolist()
        # Each vehicle's fastest touchdown (m/s, 0 if it never came down; "crashed" past CRASH_SPEED_M_S).
        summary["impact_speed_m_s"] = world.plant.impact_speed.tolist()
        summary.update(swarm_metrics(cfg, res.log, flying))
        summary["realtime_factor"] = res.info["realtime_factor"]
        summary["late_answers"] = [int(world.late[i]) for i in range(cfg.n)]
        waited = np.array(world.waited_s) * 1e3
        summary["lockstep_wait_ms"] = _percentiles(waited)
        summary["instant_wall_ms"] = _percentiles(np.array(world.instant_s) * 1e3)  # a control period, end to end
        summary["phases"] = mission_metrics(cfg, res.log, ~world.watch.crashed & ~world.watch.flipped)
        summary["natnet"] = (
            world.natnet.stats().__dict__ if hasattr(world.natnet.stats(), "__dict__") else str(world.natnet.stats())
        )
    summary["complete"] = True
    if run_dir:
        write_json_atomically(run_dir / "world.json", summary)
        (run_dir / "COMPLETE").write_text("world.json world.parquet\n")
    return summary
