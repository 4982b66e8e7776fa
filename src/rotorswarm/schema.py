"""The one schema of the input files: every scenario and airframe field, its type, unit, default and range.

The parsers (:mod:`rotorswarm.sim.scenario`, :mod:`rotorswarm.vehicle.airframe`) read defaults and ranges
from here through :class:`rotorswarm.config.Table`, and ``python -m rotorswarm.schema`` renders this module
into ``docs/scenario-reference.md`` (a test checks that the committed file equals the rendering).

Besides each field's own range, :data:`LIMITS` bounds what keeps a run finite: the duration, the rates, the
samples a run logs, the length of lists and the size and nesting of files.

API: :class:`Field` (one field; ``check(name, value, source)`` validates a value), :data:`SCENARIO` and
:data:`AIRFRAME` (:class:`Schema`: ``fields``, ``get(path, variant)``, ``children(scope, variant)``),
:data:`LIMITS`, :func:`render` (the Markdown reference).
"""

from __future__ import annotations

import math
import reprlib
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from rotorswarm.errors import ConfigError

REQUIRED: Any = ...  # the default of a field that must be given

#: Bounds that keep every run finite, and why.
LIMITS: dict[str, float] = {
    "duration_s": 3600.0,  # an hour of simulated flight; the longest built-in flight is 140 s
    "rate_hz": 20000.0,  # physics (and any other loop) at most 20 kHz: 50 µs steps, 10x the thesis's fastest loop
    "physics_steps": 3.6e7,  # duration × physics_hz: an hour at 10 kHz
    "log_samples": 1e6,  # duration × log_hz × vehicles rows preallocated by the logger (~0.6 kB each): an hour
    # of one vehicle at 100 Hz fits, 1e6 rows are ~640 MB
    "list_items": 10000,  # waypoints, start positions, gusts, wrench steps, obstacles, … per list
    "file_bytes": 4 * 1024 * 1024,  # a scenario or airframe file (the built-in ones are < 2 kB)
    "depth": 16,  # nesting of tables and lists (the built-in files nest 3 deep)
    "values": 200000,  # values in one file, all lists and tables together
    "horizon": 500,  # planner steps: the condensed QP is horizon² in size
    "rotors": 32,
    "seed": 2**32 - 1,  # numpy seeds any size; a bound keeps the value exact in every file format
}

_short = reprlib.Repr()
_short.maxstring = 40
_short.maxother = 40
_short.maxlist = 6
_short.maxdict = 4
_short.maxlevel = 3


def short(value: Any) -> str:
    """A repr of ``value`` short enough for a one-line error (never recursing through deep nesting)."""
    return _short.repr(value)


def _fmt(x: float) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e12 else f"{x:g}"


def finite_number(name: str, value: Any, source: str | None = None) -> float:
    """``value`` as a finite float: not a bool, a string or a table, not NaN or ±inf (nor an integer too
    large for a float); otherwise a ConfigError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(name, f"must be a number, got {short(value)}", source)
    try:
        x = float(value)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        raise ConfigError(name, f"must be finite, got {x}", source)
    return x


@dataclass(frozen=True)
class Field:
    """One input field.

    ``path`` is dotted, with ``[]`` for the elements of an array of tables (``disturbances.gusts[].t_on_s``);
    ``variant`` names the ``type`` of the enclosing table the field belongs to ('' for every type). ``kind`` is
    number, integer, string, bool, vector (``length`` numbers), points (a list of ``length``-vectors), table,
    tables (an array of tables) or any. ``lo``/``hi`` bound a number or each element of a vector; ``lo_open``
    makes the lower bound exclusive (``> lo``). ``max_items`` bounds a list's length.
    """

    path: str
    kind: str
    description: str
    unit: str = ""
    default: Any = REQUIRED
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    choices: tuple[str, ...] | None = None
    length: int | None = None
    max_items: int | None = None
    min_items: int = 0
    variant: str = ""

    @property
    def name(self) -> str:
        return self.path.rsplit(".", 1)[-1]

    @property
    def required(self) -> bool:
        return self.default is REQUIRED

    def range_text(self) -> str:
        """The accepted range, as in the error messages: ``> 0``, ``>= 0``, ``in (0, 3600]``."""
        if self.choices:
            return "one of " + ", ".join(self.choices)
        lo, hi = self.lo, self.hi
        if lo is not None and hi is not None:
            return f"in {'(' if self.lo_open else '['}{_fmt(lo)}, {_fmt(hi)}]"
        if lo is not None:
            return f"{'>' if self.lo_open else '>='} {_fmt(lo)}"
        if hi is not None:
            return f"<= {_fmt(hi)}"
        return ""

    def check_scalar(self, name: str, value: Any, source: str | None = None) -> float:
        """``value`` as a float within this field's range (a number, an integer or a vector element)."""
        x = finite_number(name, value, source)
        lo, hi = self.lo, self.hi
        bad_lo = lo is not None and (x <= lo if self.lo_open else x < lo)
        bad_hi = hi is not None and x > hi
        if bad_lo or bad_hi:
            unit = f" {self.unit}" if self.unit and self.unit not in ("1", "-") else ""
            raise ConfigError(name, f"must be {self.range_text()}{unit}, got {x:g}", source)
        return x

    def check(self, name: str, value: Any, source: str | None = None) -> Any:
        """Validate ``value`` for this field (reported as ``name``); returns it converted."""
        kind = self.kind
        if kind == "number":
            return self.check_scalar(name, value, source)
        if kind == "integer":
            x = self.check_scalar(name, value, source)
            if x != int(x):
                raise ConfigError(name, f"must be a whole number, got {x:g}", source)
            return int(x)
        if kind == "string":
            if not isinstance(value, str):
                raise ConfigError(name, f"must be a string, got {short(value)}", source)
            if self.choices is not None and value not in self.choices:
                raise ConfigError(name, f"must be one of {', '.join(self.choices)}; got {short(value)}", source)
            return value
        if kind == "bool":
            if not isinstance(value, bool):
                raise ConfigError(name, f"must be true or false, got {short(value)}", source)
            return value
        if kind == "vector":
            n = self.length
            if not isinstance(value, list | tuple) or (n is not None and len(value) != n):
                raise ConfigError(name, f"must be a list of {n} numbers, got {short(value)}", source)
            return [self.check_scalar(f"{name}[{i}]", v, source) for i, v in enumerate(value)]
        if kind in ("points", "tables"):
            if not isinstance(value, list):
                what = "an array of tables" if kind == "tables" else f"a list of [{', '.join('xyz'[: self.length])}]"
                raise ConfigError(name, f"must be {what}, got {short(value)}", source)
            self.check_items(name, len(value), source)
            return value
        if kind == "table":
            if not isinstance(value, Mapping):
                raise ConfigError(name, f"must be a table, got {short(value)}", source)
            return value
        return value

    def check_items(self, name: str, n: int, source: str | None = None) -> None:
        hi = self.max_items if self.max_items is not None else int(LIMITS["list_items"])
        if not self.min_items <= n <= hi:
            raise ConfigError(name, f"must have {self.min_items} to {hi} items, got {n}", source)


class Schema:
    """The fields of one kind of file, looked up by normalised path (``gusts[]``) and variant."""

    def __init__(self, title: str, fields: Iterable[Field]) -> None:
        self.title = title
        self.fields = tuple(fields)
        self._by = {(f.path, f.variant): f for f in self.fields}
        if len(self._by) != len(self.fields):
            raise ValueError(f"{title}: a field is defined twice")

    def get(self, path: str, variant: str = "") -> Field | None:
        return self._by.get((path, variant)) or self._by.get((path, ""))

    def __getitem__(self, path: str) -> Field:
        f = self.get(path)
        if f is None:
            raise KeyError(path)
        return f

    def default(self, path: str, variant: str = "") -> Any:
        f = self.get(path, variant)
        assert f is not None, path
        return f.default

    def children(self, scope: str, variant: str = "") -> set[str]:
        """The field names allowed directly under ``scope`` (for ``variant``)."""
        prefix = f"{scope}." if scope else ""
        out = set()
        for f in self.fields:
            if f.path.startswith(prefix) and "." not in f.path[len(prefix) :] and f.variant in ("", variant):
                out.add(f.name)
        return out


def _n(path, description, unit="", default=REQUIRED, **kw) -> Field:
    return Field(path, "number", description, unit, default, **kw)


def _pos(path, description, unit="", default=REQUIRED, hi=None, **kw) -> Field:
    return Field(path, "number", description, unit, default, lo=0.0, lo_open=True, hi=hi, **kw)


def _nonneg(path, description, unit="", default=REQUIRED, hi=None, **kw) -> Field:
    return Field(path, "number", description, unit, default, lo=0.0, hi=hi, **kw)


def _vec(path, description, unit="", default=REQUIRED, length=3, **kw) -> Field:
    return Field(path, "vector", description, unit, default, length=length, **kw)


def _str(path, description, default=REQUIRED, choices=None, **kw) -> Field:
    return Field(path, "string", description, "", default, choices=choices, **kw)


def _tab(path, description, kind="table", **kw) -> Field:
    return Field(path, kind, description, "", kw.pop("default", {} if kind == "table" else []), **kw)


_RATE = LIMITS["rate_hz"]
_ZERO3 = [0.0, 0.0, 0.0]
# The IMU's noise fields (rotorswarm.sensing.imu.NOISE_FIELDS) and their defaults (the IMU dataclass's).
IMU_NOISE = {
    "gyro_noise_density": (0.003, "rad/s/√Hz", "gyro white noise density"),
    "gyro_bias_init": (0.01, "rad/s", "std of the gyro's initial bias"),
    "gyro_bias_walk": (0.0005, "rad/s²/√Hz", "gyro bias random walk"),
    "accel_noise_density": (0.03, "m/s²/√Hz", "accelerometer white noise density"),
    "accel_bias_init": (0.05, "m/s²", "std of the accelerometer's initial bias"),
    "accel_bias_walk": (0.002, "m/s³/√Hz", "accelerometer bias random walk"),
}

SCENARIO = Schema(
    "Scenario files",
    [
        _str("name", "the scenario's name"),
        _str("description", "one line shown by `rotorswarm list`", ""),
        _str("airframe", "a built-in airframe's name (`rotorswarm list`) or the path of an airframe file"),
        _str("controller", "a registered controller (`rotorswarm list`); `formation` for a [formation] scenario"),
        _tab("controller_params", "the controller's parameters (its dataclass fields), checked by their types"),
        _pos("duration_s", "simulated flight time", "s", hi=LIMITS["duration_s"]),
        Field("seed", "integer", "seed of every random draw of the flight", "", 0, lo=0, hi=LIMITS["seed"]),
        _tab("initial", "the vehicle's initial state"),
        _vec("initial.position_m", "initial position (world frame, z up)", "m", [0.0, 0.0, 1.0]),
        _vec("initial.velocity_m_s", "initial velocity", "m/s", _ZERO3),
        _vec("initial.attitude_rpy_deg", "initial roll, pitch, yaw", "deg", _ZERO3),
        _vec("initial.angular_velocity_rad_s", "initial body rates", "rad/s", _ZERO3),
        _tab("rates", "loop rates; log_hz and control_hz must not exceed physics_hz"),
        _pos("rates.physics_hz", "rigid-body integration rate", "Hz", 1000.0, hi=_RATE),
        _pos("rates.control_hz", "controller rate (<= physics_hz)", "Hz", 100.0, hi=_RATE),
        _pos(
            "rates.log_hz", "logging rate (<= physics_hz; duration_s × log_hz × vehicles <= 1e6)", "Hz", 100.0, hi=_RATE
        ),
        _tab("metrics", "how the flight is scored"),
        _nonneg("metrics.settle_s", "time excluded from the error metrics at the start", "s", 1.0),
        # reference
        _tab(
            "reference", "the reference trajectory (the planner's target when there is a [planner])", default=REQUIRED
        ),
        _str("reference.type", "kind of reference", choices=("hover", "circle", "waypoints", "lemniscate")),
        _vec("reference.position_m", "where to hover", "m", variant="hover"),
        _n("reference.yaw_deg", "heading", "deg", 0.0, variant="hover"),
        _vec("reference.center_m", "the circle's centre", "m", variant="circle"),
        _pos("reference.radius_m", "the circle's radius", "m", variant="circle"),
        _pos("reference.speed_m_s", "speed along the circle", "m/s", variant="circle"),
        _n("reference.yaw_deg", "heading", "deg", 0.0, variant="circle"),
        _nonneg("reference.ramp_s", "time to ramp up to speed", "s", 0.0, variant="circle"),
        Field(
            "reference.points_m",
            "points",
            "the waypoints, [[x, y, z], …] (1 to 10000)",
            "m",
            length=3,
            min_items=1,
            variant="waypoints",
        ),
        _pos("reference.hold_s", "time at each waypoint", "s", variant="waypoints"),
        _nonneg(
            "reference.transition_s", "smooth transition between waypoints (0: steps)", "s", 0.0, variant="waypoints"
        ),
        _n("reference.yaw_deg", "heading", "deg", 0.0, variant="waypoints"),
        _nonneg("reference.start_s", "time of the first move", "s", 0.0, variant="waypoints"),
        _pos("reference.speed_m_s", "speed along the eight (3.62)-(3.63)", "m/s", 1.25, variant="lemniscate"),
        _pos("reference.duration_s", "duration of the eight", "s", 60.0, variant="lemniscate"),
        _nonneg("reference.start_s", "time the eight starts", "s", 0.0, variant="lemniscate"),
        _pos("reference.scale", "size of the eight relative to (3.62)", "1", 1.0, variant="lemniscate"),
        _nonneg(
            "reference.ramp_s", "the speed rises from 0 over this long (0: a step)", "s", 0.0, variant="lemniscate"
        ),
        # sensing
        _tab("sensing", "the sensing chain of 2.2.1"),
        _str("sensing.mode", "perfect: the controller gets the true state", "perfect", ("perfect", "realistic")),
        _pos("sensing.velocity_cutoff_hz", "velocity filter cutoff", "Hz", 12.0, hi=_RATE),
        _pos("sensing.accel_cutoff_hz", "accelerometer filter cutoff", "Hz", 15.0, hi=_RATE),
        Field(
            "sensing.rotor_telemetry",
            "bool",
            "the vehicles report their rotor speeds (ESC telemetry) to the observer's motor model (beyond the thesis)",
            "",
            False,
        ),
        _tab("sensing.mocap", "motion capture"),
        _pos("sensing.mocap.rate_hz", "capture rate", "Hz", 120.0, hi=_RATE),
        _nonneg("sensing.mocap.latency_s", "delivery latency", "s", 0.008, hi=1.0),
        _nonneg("sensing.mocap.position_noise_m", "position noise (std)", "m", 0.0005),
        _nonneg("sensing.mocap.attitude_noise_deg", "attitude noise (std)", "deg", 0.1),
        _tab("sensing.imu", "the IMU"),
        _pos("sensing.imu.rate_hz", "IMU rate", "Hz", 120.0, hi=_RATE),
        *(_nonneg(f"sensing.imu.{k}", d, u, v) for k, (v, u, d) in IMU_NOISE.items()),
        _tab("sensing.attitude_filter", "the complementary attitude filter"),
        _nonneg("sensing.attitude_filter.k_p", "proportional gain", "1/s", 5.0),
        _nonneg("sensing.attitude_filter.k_i", "integral gain", "1/s²", 0.5),
        # disturbances
        _tab("disturbances", "what acts on the vehicle"),
        _pos("disturbances.rate_hz", "rate of the disturbance models (turbulence)", "Hz", 100.0, hi=_RATE),
        _tab("disturbances.mismatch", "what the controller believes, against the plant (chapter 3)"),
        _pos("disturbances.mismatch.nominal_mass_kg", "the controller's mass (default: the airframe's)", "kg", None),
        _vec(
            "disturbances.mismatch.nominal_inertia_kg_m2",
            "the controller's diagonal inertia",
            "kg m²",
            None,
            lo=0.0,
            lo_open=True,
        ),
        _vec(
            "disturbances.mismatch.inertia_scale",
            "the controller's inertia as a factor of the airframe's",
            "1",
            None,
            lo=0.0,
            lo_open=True,
        ),
        _vec("disturbances.mismatch.com_offset_m", "the plant's centre-of-mass offset", "m", _ZERO3),
        _vec(
            "disturbances.mismatch.thrust_tilt_deg", "the rotor axes' lean (roll, pitch)", "deg", [0.0, 0.0], length=2
        ),
        _tab("disturbances.wind", "constant wind"),
        _vec("disturbances.wind.velocity_m_s", "wind velocity", "m/s", _ZERO3),
        _tab("disturbances.gusts", "gusts (fans) switched on and off", "tables"),
        _nonneg("disturbances.gusts[].t_on_s", "switch-on time", "s"),
        _pos("disturbances.gusts[].t_off_s", "switch-off time", "s"),
        _vec("disturbances.gusts[].velocity_m_s", "the gust's velocity", "m/s"),
        _nonneg("disturbances.gusts[].ramp_s", "ramp time", "s", 0.5),
        _tab("disturbances.dryden", "Dryden turbulence"),
        _vec("disturbances.dryden.sigma_m_s", "turbulence intensity per axis", "m/s"),
        _vec("disturbances.dryden.length_m", "turbulence length scale per axis", "m", lo=0.0, lo_open=True),
        _pos("disturbances.dryden.mean_speed_m_s", "mean wind speed the turbulence is advected by", "m/s"),
        _vec("disturbances.dryden.direction", "direction of the mean wind", "1", [1.0, 0.0, 0.0]),
        _tab("disturbances.wrench", "external force and torque steps (weights hung on the vehicle)", "tables"),
        _nonneg("disturbances.wrench[].t_on_s", "time applied", "s"),
        _pos("disturbances.wrench[].t_off_s", "time removed (default: never)", "s", None),
        _vec("disturbances.wrench[].force_N", "force (world frame)", "N", _ZERO3),
        _vec("disturbances.wrench[].torque_Nm", "torque (body frame)", "N m", _ZERO3),
        _tab("disturbances.battery", "battery drain: thrust efficiency over trials or time"),
        _n("disturbances.battery.efficiency_full", "thrust efficiency, full battery", "1", 1.0, lo=0.3, hi=1.2),
        _n("disturbances.battery.efficiency_empty", "thrust efficiency, empty battery", "1", 1.0, lo=0.3, hi=1.2),
        Field("disturbances.battery.n_trials", "integer", "trials a battery lasts", "", 1, lo=1, hi=1e6),
        Field("disturbances.battery.trial", "integer", "this trial (< n_trials)", "", 0, lo=0, hi=1e6),
        _nonneg("disturbances.battery.drain_per_s", "efficiency lost per second", "1/s", 0.0),
        # planner
        _tab("planner", "an online planner in front of the controller; the reference becomes its target"),
        _str(
            "planner.type",
            "jerk: the MPC planner of 3.5; obstacle: the obstacle NMPC of 4.6",
            "jerk",
            ("jerk", "obstacle"),
        ),
        _str("planner.mode", "cost structure (3.5)", "auto", ("auto", "waypoint", "path"), variant="jerk"),
        _pos("planner.dt_s", "step of the planner's horizon", "s", 0.05, hi=10.0, variant="jerk"),
        Field("planner.horizon", "integer", "steps in the horizon", "", 20, lo=1, hi=LIMITS["horizon"], variant="jerk"),
        _pos("planner.rate_hz", "re-planning rate", "Hz", 20.0, hi=_RATE, variant="jerk"),
        _tab("planner.limits", "box constraints (3.61)", variant="jerk"),
        _vec("planner.limits.jerk_m_s3", "jerk limit per axis", "m/s³", [120.0, 120.0, 60.0], lo=0.0, lo_open=True),
        _vec(
            "planner.limits.acceleration_m_s2",
            "acceleration limit per axis",
            "m/s²",
            [14.0, 14.0, 6.0],
            lo=0.0,
            lo_open=True,
        ),
        _vec("planner.limits.velocity_m_s", "velocity limit per axis", "m/s", [3.0, 3.0, 1.5], lo=0.0, lo_open=True),
        _vec("planner.limits.position_min_m", "position box, lower corner", "m", [-4.0, -4.0, 0.2]),
        _vec("planner.limits.position_max_m", "position box, upper corner", "m", [4.0, 4.0, 3.5]),
        _tab("planner.weights", "weights of (3.60)", variant="jerk"),
        _pos("planner.weights.jerk", "input weight", "", 1e-4),
        _vec(
            "planner.weights.waypoint_terminal",
            "terminal weights (position, velocity, acceleration)",
            "",
            [400.0, 40.0, 4.0],
        ),
        _vec("planner.weights.path_stage", "stage weights (position, velocity, acceleration)", "", [200.0, 2.0, 0.02]),
        _str("planner.solver", "NLP solver", "sqp", ("sqp", "ipopt"), variant="obstacle"),
        _pos("planner.rate_hz", "re-planning rate", "Hz", 50.0, hi=_RATE, variant="obstacle"),
        Field(
            "planner.guide",
            "bool",
            "fly along a global route, re-planned when the field changes (beyond the thesis); false: the thesis's planner",
            "",
            True,
            variant="obstacle",
        ),
        _nonneg(
            "planner.horizon_s",
            "span of the NMPC's growing steps (0: N = 12 steps of 20 ms, the thesis's)",
            "s",
            1.2,
            hi=10.0,
            variant="obstacle",
        ),
        _pos("planner.input_weight", "input weight", "", 0.5, variant="obstacle"),
        _vec(
            "planner.terminal_weight",
            "terminal weights (position, velocity)",
            "",
            [30.0, 12.0],
            length=2,
            lo=0.0,
            lo_open=True,
            variant="obstacle",
        ),
        _tab(
            "planner.limits",
            "the NMPC's limits (accel_min, accel_max, velocity, position_min, position_max)",
            variant="obstacle",
        ),
        # obstacles
        _tab(
            "obstacles",
            "static obstacles, flown by obstacle-mpc or an obstacle planner; start, goal and waypoints must keep clear",
        ),
        _tab("obstacles.boxes", "boxes standing on the floor", "tables", max_items=1000),
        _vec("obstacles.boxes[].center_m", "centre (x, y)", "m", length=2),
        _vec("obstacles.boxes[].size_m", "size (x, y)", "m", length=2, lo=0.0, lo_open=True),
        _pos("obstacles.boxes[].height_m", "height", "m"),
        _tab("obstacles.cylinders", "vertical cylinders standing on the floor", "tables", max_items=1000),
        _vec("obstacles.cylinders[].center_m", "centre (x, y)", "m", length=2),
        _pos("obstacles.cylinders[].radius_m", "radius", "m"),
        _pos("obstacles.cylinders[].height_m", "height", "m"),
        # formation
        _tab("formation", "N vehicles flying to a shape (the formation stack of 5.3)", default=None),
        Field("formation.shape", "any", 'a shape specification, e.g. { type = "circle", … } (`rotorswarm list`)'),
        Field("formation.agents", "integer", "number of UAVs (or give start_m)", "", None, lo=2, hi=1000),
        Field(
            "formation.start_m",
            "points",
            "start positions [[x, y, z], …]",
            "m",
            None,
            length=3,
            min_items=2,
            max_items=1000,
        ),
        _pos("formation.altitude_m", "altitude of a 2D shape", "m", 1.0),
        _pos("formation.nominal_mass_scale", "the mass the vehicles' software believes, as a factor", "1", 0.9),
    ],
)

AIRFRAME = Schema(
    "Airframe files",
    [
        _str("name", "the airframe's name"),
        _str("description", "one line shown by `rotorswarm list`", ""),
        _pos("mass_kg", "mass", "kg"),
        Field(
            "inertia_kg_m2", "any", "inertia: 3 diagonal values or a symmetric positive definite 3x3 matrix", "kg m²"
        ),
        _tab("propeller", "default propeller coefficients of every rotor", default=REQUIRED),
        _str("propeller.name", "the propeller's name", ""),
        _pos("propeller.c_T", "thrust coefficient, F = c_T ω²", "N/(rad/s)²", hi=1.0),
        _pos("propeller.c_Q", "drag torque coefficient, τ = c_Q ω²", "N m/(rad/s)²", hi=1.0),
        _tab("motor", "motor limits and lag", default=REQUIRED),
        _nonneg("motor.omega_min_rad_s", "minimum rotor speed (< omega_max_rad_s)", "rad/s", hi=1e5),
        _pos("motor.omega_max_rad_s", "maximum rotor speed (must lift the weight)", "rad/s", hi=1e5),
        _pos("motor.time_constant_s", "first-order lag time constant", "s", hi=10.0),
        _tab("drag", "aerodynamic drag"),
        _vec("drag.linear_N_s_per_m", "linear drag per body axis", "N s/m", _ZERO3, lo=0.0),
        _nonneg("drag.quadratic_N_s2_per_m2", "quadratic drag", "N s²/m²", 0.0),
        _tab("rotors", "the rotors (4 to 32), layout of (2.7)", "tables", min_items=4, max_items=int(LIMITS["rotors"])),
        _n("rotors[].angle_deg", "arm azimuth in the body frame (0: body x, counter-clockwise)", "deg"),
        _pos("rotors[].arm_m", "arm length", "m"),
        Field("rotors[].spin", "integer", "sign of the reaction torque about body z: +1 or -1", "", lo=-1, hi=1),
        _n("rotors[].height_m", "hub height above the centre", "m", 0.0),
        _pos("rotors[].c_T", "thrust coefficient (default: the propeller's)", "N/(rad/s)²", None, hi=1.0),
        _pos("rotors[].c_Q", "drag torque coefficient (default: the propeller's)", "N m/(rad/s)²", None, hi=1.0),
    ],
)


def check_tree(data: Any, source: str | None = None, path: str = "") -> None:
    """Refuse data nested deeper than ``LIMITS['depth']``, lists longer than ``LIMITS['list_items']`` or more
    than ``LIMITS['values']`` values in all, before any element is parsed (iteratively: no recursion)."""
    max_depth, max_items, budget = int(LIMITS["depth"]), int(LIMITS["list_items"]), int(LIMITS["values"])
    stack = [(data, path or "<root>", 0)]
    count = 0
    while stack:
        node, name, depth = stack.pop()
        if isinstance(node, Mapping):
            items = [(f"{name}.{k}" if name != "<root>" else str(k), v) for k, v in node.items()]
        elif isinstance(node, list | tuple):
            if len(node) > max_items:
                raise ConfigError(name, f"must have at most {max_items} items, got {len(node)}", source)
            items = [(f"{name}[{i}]", v) for i, v in enumerate(node)]
        else:
            continue
        if depth >= max_depth:
            raise ConfigError(name, f"nested deeper than {max_depth} levels", source)
        count += len(items)
        if count > budget:
            raise ConfigError(name, f"too many values (a file holds at most {budget})", source)
        stack.extend((v, k, depth + 1) for k, v in items)


def _default_text(f: Field) -> str:
    if f.required:
        return "required"
    if f.default is None:
        return "—"
    if isinstance(f.default, str):
        return f'"{f.default}"' if f.default else '""'
    if isinstance(f.default, bool):
        return str(f.default).lower()
    if isinstance(f.default, dict | list) and not f.default:
        return "{}" if isinstance(f.default, dict) else "[]"
    if isinstance(f.default, list):
        return "[" + ", ".join(_fmt(x) for x in f.default) + "]"
    return _fmt(f.default)


def _type_text(f: Field) -> str:
    if f.kind == "vector":
        return f"{f.length} numbers"
    if f.kind == "points":
        return f"list of {f.length}-vectors"
    if f.kind == "tables":
        return "array of tables"
    return f.kind


def _range(f: Field) -> str:
    parts = []
    r = f.range_text()
    if r:
        parts.append(("each " if f.kind == "vector" else "") + r)
    if f.kind in ("points", "tables"):
        hi = f.max_items if f.max_items is not None else int(LIMITS["list_items"])
        parts.append(f"{f.min_items} to {hi} items")
    return "; ".join(parts)


def _table(schema: Schema) -> list[str]:
    out = ["| field | type | unit | default | range | description |", "|---|---|---|---|---|---|"]
    for f in schema.fields:
        path = f"`{f.path}`" + (f" (type = {f.variant})" if f.variant else "")
        cells = [path, _type_text(f), f.unit, _default_text(f), _range(f), f.description]
        out.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return out


def render() -> str:
    """The Markdown reference of every scenario and airframe field (``docs/scenario-reference.md``)."""
    lines = [
        "# Scenario and airframe reference",
        "",
        "<!-- generated by `python -m rotorswarm.schema > docs/scenario-reference.md`; do not edit -->",
        "",
        "Every field of a scenario file (`scenarios/*.toml`) and an airframe file (`vehicle/airframes/*.toml`),",
        "in SI units. Fields marked `(type = …)` belong to that `type` of their table; `[]` marks the",
        "elements of an array of tables. A file is validated completely before anything flies: a bad value",
        "is reported in one line naming the field and the accepted range.",
        "",
        "## Limits",
        "",
        "Bounds that keep every run finite:",
        "",
        f"- `duration_s` at most {_fmt(LIMITS['duration_s'])} s; every rate at most {_fmt(LIMITS['rate_hz'])} Hz;"
        " `control_hz` and `log_hz` at most `physics_hz`.",
        f"- `duration_s × physics_hz` at most {_fmt(LIMITS['physics_steps'])} steps; `duration_s × log_hz`"
        f" × vehicles at most {_fmt(LIMITS['log_samples'])} logged samples.",
        f"- Lists at most {int(LIMITS['list_items'])} items; files at most {int(LIMITS['file_bytes']) // 1024**2} MB,"
        f" {int(LIMITS['values'])} values and {int(LIMITS['depth'])} levels of nesting; UTF-8.",
        f"- `planner.horizon` at most {int(LIMITS['horizon'])} steps; at most {int(LIMITS['rotors'])} rotors.",
        "",
        "## " + SCENARIO.title,
        "",
        *_table(SCENARIO),
        "",
        "`controller_params` are the chosen controller's parameters (`rotorswarm list`); numbers, vectors, strings",
        "and booleans are checked against the controller's parameter types.",
        "",
        "## " + AIRFRAME.title,
        "",
        *_table(AIRFRAME),
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.stdout.write(render())
