"""Airframes: mass, inertia, rotor geometry, propellers and motors (thesis 2.1.2, Tables 2.1–2.3).

Airframes live in TOML files (``vehicle/airframes/*.toml``) that a user can copy and edit, or are built
in code from rotor positions, spins and coefficients (:meth:`Airframe.from_rotors`). Either way they are
validated on construction (``Airframe.__post_init__``), with the same errors: every error names the
field (as spelled in the TOML file) and, when loaded, the file.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from rotorswarm.config import Table, load_toml, toml_file
from rotorswarm.errors import ConfigError
from rotorswarm.schema import AIRFRAME, check_tree


@dataclass(frozen=True)
class Rotor:
    """One rotor: where it sits, which way it spins, and its propeller coefficients.

    ``angle_deg`` is the arm's azimuth in the body frame (0° along body x, counter-clockwise seen from
    above), ``arm_m`` its length. ``spin`` is the sign of the rotor's reaction (drag) torque about body
    z: the rotor contributes ``spin * c_Q * ω²`` to τ_z, as in the last rows of (2.7) and (2.9).
    Thrust is ``c_T ω²`` along body z (2.8).
    """

    angle_deg: float
    arm_m: float
    spin: int
    c_T: float
    c_Q: float
    height_m: float = 0.0

    @property
    def position(self) -> np.ndarray:
        """Rotor hub position in the body frame (m), relative to the geometric centre."""
        a = np.deg2rad(self.angle_deg)
        return np.array([self.arm_m * np.cos(a), self.arm_m * np.sin(a), self.height_m])


@dataclass(frozen=True)
class Motor:
    """A rotor's motor: its speed limits and its first-order lag.

    :data:`UNLIMITED_MOTOR` (no limits, no lag) is the default of an airframe built for allocation only. The
    time constant matters to a controller: it sets the default gains and the wrench observer's motor model
    (``VehicleModel.of(airframe)`` takes it), and a vehicle with slow motors flown with none diverges
    (docs/api.md, "Bringing your own plant").

    Parameters
    ----------
    omega_min : float
        The lowest rotor speed commanded (rad/s).
    omega_max : float
        The highest rotor speed commanded (rad/s).
    time_constant : float
        The first-order lag between a speed command and the speed (s): ω̇ = (ω_cmd − ω)/τ.
    """

    omega_min: float
    omega_max: float
    time_constant: float


UNLIMITED_MOTOR = Motor(omega_min=0.0, omega_max=math.inf, time_constant=0.0)
"""No speed limit and no lag: enough for allocation, not for rotorswarm's own plant (which needs a lag)."""


@dataclass(frozen=True)
class Airframe:
    """A multirotor's rigid-body and actuator parameters (SI units).

    Load one with :func:`load_airframe`; :func:`list_airframes` names the built-in ones.

    Parameters
    ----------
    name : str
        The airframe's name.
    mass : float
        Mass (kg).
    inertia : ndarray, shape (3, 3)
        Inertia about the centre of mass (kg m²), body frame.
    rotors : tuple of Rotor
        The rotors (at least 4): position, spin and propeller coefficients.
    motor : Motor, optional
        Motor speed limits and time constant; :data:`UNLIMITED_MOTOR` if not given (enough for
        allocation and control; rotorswarm's simulator needs a real motor).
    drag_linear : ndarray, shape (3,), optional
        Linear drag coefficients (N s/m), body axes; zero if not given.
    drag_quadratic : float, optional
        Quadratic drag coefficient (N s²/m²); zero if not given.
    propeller : str
        The propeller's name.
    description : str
        One line for ``rotorswarm list``.
    """

    name: str
    mass: float
    inertia: np.ndarray
    rotors: tuple[Rotor, ...]
    motor: Motor = UNLIMITED_MOTOR
    drag_linear: np.ndarray = field(default_factory=lambda: np.zeros(3))
    drag_quadratic: float = 0.0
    propeller: str = ""
    description: str = ""

    def __post_init__(self) -> None:
        """Validate on construction, with the TOML loader's field names: mass, inertia, rotors, coefficients.

        Raises
        ------
        ConfigError
            ``mass_kg`` not finite and positive, ``inertia_kg_m2`` not a symmetric positive definite
            ``(3, 3)`` (or 3 diagonal values), ``rotors`` fewer than 4 or unable to produce independent
            thrust, roll, pitch and yaw (the allocation matrix's rank, e.g. collinear rotors),
            ``rotors[i].c_T`` / ``c_Q`` / ``spin`` / position not finite or out of range, ``motor.*``
            or ``drag.*`` not finite.
        """
        try:
            mass = float(self.mass)
        except (TypeError, ValueError):
            raise ConfigError("mass_kg", f"must be a number (kg), got {self.mass!r}") from None
        if isinstance(self.mass, bool) or not (math.isfinite(mass) and mass > 0):
            raise ConfigError("mass_kg", f"must be > 0 kg, got {mass:g}")
        object.__setattr__(self, "mass", mass)
        object.__setattr__(self, "inertia", _checked_inertia(self.inertia))
        object.__setattr__(self, "rotors", tuple(self.rotors))
        for i, r in enumerate(self.rotors):
            _check_rotor(i, r)
        if len(self.rotors) < 4:
            raise ConfigError("rotors", f"a multirotor needs at least 4 rotors, got {len(self.rotors)}")
        _check_motor(self.motor)
        drag = np.array(self.drag_linear, dtype=float)
        if drag.shape != (3,) or not np.isfinite(drag).all() or (drag < 0).any():
            raise ConfigError("drag.linear_N_s_per_m", f"must be 3 finite values >= 0, got {self.drag_linear!r}")
        object.__setattr__(self, "drag_linear", drag)
        if not (math.isfinite(self.drag_quadratic) and self.drag_quadratic >= 0):
            raise ConfigError("drag.quadratic_N_s2_per_m2", f"must be finite and >= 0, got {self.drag_quadratic!r}")
        from rotorswarm.vehicle.allocation import allocation_matrix

        if np.linalg.matrix_rank(allocation_matrix(self)) < 4:
            raise ConfigError("rotors", "rotor layout cannot produce independent thrust, roll, pitch and yaw")

    @classmethod
    def from_rotors(
        cls,
        name: str,
        mass: float,
        inertia: np.ndarray,
        positions: np.ndarray,
        spins: np.ndarray,
        c_T: float | np.ndarray,
        c_Q: float | np.ndarray,
        motor: Motor | None = None,
        drag_linear: np.ndarray | None = None,
        drag_quadratic: float = 0.0,
        description: str = "",
    ) -> Airframe:
        """An airframe from rotor hub positions, spin directions and propeller coefficients (no TOML).

        Validated like a loaded one (:meth:`__post_init__`): the same :class:`~rotorswarm.errors.ConfigError`
        for a non-positive mass, a non-positive-definite inertia, collinear rotors or a NaN coefficient.

        Parameters
        ----------
        name : str
            The airframe's name.
        mass : float
            Mass (kg).
        inertia : array_like, shape (3,) or (3, 3)
            Inertia about the centre of mass (kg m²), body frame: 3 diagonal values or the matrix.
        positions : array_like, shape (M, 3)
            Rotor hub positions (m), body frame (x forward, z up), from the centre of mass.
        spins : array_like, shape (M,)
            +1 or −1: the sign of each rotor's reaction torque about body z (``spin c_Q ω²``, (2.7)).
        c_T, c_Q : float or array_like, shape (M,)
            Thrust (N s²) and drag-torque (N m s²) coefficients, ``F = c_T ω²``, ``τ = c_Q ω²``.
        motor : Motor, optional
            Speed limits and lag; unlimited (:data:`UNLIMITED_MOTOR`) if not given.
        drag_linear : array_like, shape (3,), optional
            Linear drag (N s/m), body axes; zero if not given.
        drag_quadratic : float
            Quadratic drag (N s²/m²).
        description : str
            One line for listings.

        Returns
        -------
        Airframe
        """
        try:
            pos = np.array(positions, dtype=float)
        except (TypeError, ValueError) as e:
            raise ConfigError("rotors", f"positions must be numbers, got {positions!r}") from e
        if pos.ndim != 2 or pos.shape[1] != 3:
            raise ConfigError("rotors", f"positions must have shape (M, 3), got {pos.shape}")
        m = pos.shape[0]
        per_rotor = {}
        for key, value in (("spin", spins), ("c_T", c_T), ("c_Q", c_Q)):
            arr = np.array(value, dtype=float)
            if arr.ndim == 0:
                arr = np.full(m, float(arr))
            if arr.shape != (m,):
                raise ConfigError(f"rotors.{key}", f"must be one value or {m} (one per rotor), got shape {arr.shape}")
            per_rotor[key] = arr
        rotors = []
        for i in range(m):
            x, y, z = pos[i]
            if not np.isfinite(pos[i]).all():
                raise ConfigError(f"rotors[{i}].position", f"must be finite, got {pos[i].tolist()}")
            spin = per_rotor["spin"][i]
            if spin not in (1.0, -1.0):
                raise ConfigError(f"rotors[{i}].spin", f"must be +1 or -1, got {spin:g}")
            rotors.append(
                Rotor(
                    angle_deg=math.degrees(math.atan2(y, x)),
                    arm_m=math.hypot(x, y),
                    spin=int(spin),
                    c_T=float(per_rotor["c_T"][i]),
                    c_Q=float(per_rotor["c_Q"][i]),
                    height_m=float(z),
                )
            )
        return cls(
            name=name,
            mass=mass,
            inertia=inertia,
            rotors=tuple(rotors),
            motor=UNLIMITED_MOTOR if motor is None else motor,
            drag_linear=np.zeros(3) if drag_linear is None else drag_linear,
            drag_quadratic=drag_quadratic,
            description=description,
        )

    @property
    def n_rotors(self) -> int:
        """The number of rotors M."""
        return len(self.rotors)

    @property
    def c_T(self) -> np.ndarray:
        """Thrust coefficients ``(M,)`` (N s²)."""
        return np.array([r.c_T for r in self.rotors])

    @property
    def c_Q(self) -> np.ndarray:
        """Drag-torque coefficients ``(M,)`` (N m s²)."""
        return np.array([r.c_Q for r in self.rotors])

    @property
    def rotor_positions(self) -> np.ndarray:
        """Rotor hub positions ``(M, 3)`` (m), body frame, from the geometric centre."""
        return np.array([r.position for r in self.rotors])

    @property
    def spins(self) -> np.ndarray:
        """Spin signs ``(M,)`` (+1 or −1) of the rotors' reaction torques about body z."""
        return np.array([r.spin for r in self.rotors], dtype=float)

    def hover_speed(self, g: float = 9.81) -> float:
        """Rotor speed (rad/s) at which equal rotors carry the weight."""
        return float(np.sqrt(self.mass * g / np.sum(self.c_T)))

    def max_thrust(self) -> float:
        """Total thrust (N) with every rotor at ``omega_max``."""
        return float(np.sum(self.c_T) * self.motor.omega_max**2)

    def with_mass(self, mass: float) -> Airframe:
        """A copy with another mass (for controller-model mismatch)."""
        return _replace(self, mass=mass)

    def with_inertia(self, inertia: np.ndarray) -> Airframe:
        """A copy with another inertia (for controller-model mismatch)."""
        return _replace(self, inertia=np.asarray(inertia, dtype=float))


def _checked_inertia(value: object) -> np.ndarray:
    """``value`` as a symmetric positive definite ``(3, 3)`` inertia (3 values are its diagonal), else ``inertia_kg_m2``."""
    try:
        J = np.array(value, dtype=float)
    except (TypeError, ValueError) as e:
        raise ConfigError("inertia_kg_m2", f"must be 3 diagonal values or a 3x3 matrix, got {value!r}") from e
    if J.shape == (3,):
        J = np.diag(J)
    if J.shape != (3, 3):
        raise ConfigError("inertia_kg_m2", f"must be 3 diagonal values or a 3x3 matrix, got shape {J.shape}")
    if not np.isfinite(J).all():
        raise ConfigError("inertia_kg_m2", f"must be finite, got {J.tolist()}")
    if not np.allclose(J, J.T, atol=1e-12):
        raise ConfigError("inertia_kg_m2", "must be symmetric")
    eig = np.linalg.eigvalsh(J)
    if eig.min() <= 0:
        raise ConfigError("inertia_kg_m2", f"must be positive definite (eigenvalues {np.round(eig, 6).tolist()})")
    return J


def _check_rotor(i: int, r: Rotor) -> None:
    """Rotor ``i``'s coefficients finite and positive, its spin ±1 and its position finite (``rotors[i].*``)."""
    for key in ("c_T", "c_Q"):
        value = getattr(r, key)
        if not math.isfinite(value):
            raise ConfigError(f"rotors[{i}].{key}", f"must be finite, got {value}")
        if value <= 0:
            raise ConfigError(f"rotors[{i}].{key}", f"must be > 0, got {value:g}")
    for key in ("angle_deg", "arm_m", "height_m"):
        if not math.isfinite(getattr(r, key)):
            raise ConfigError(f"rotors[{i}].{key}", f"must be finite, got {getattr(r, key)}")
    if r.arm_m < 0:
        raise ConfigError(f"rotors[{i}].arm_m", f"must be >= 0, got {r.arm_m:g}")
    if r.spin not in (1, -1) or isinstance(r.spin, bool):
        raise ConfigError(f"rotors[{i}].spin", f"must be +1 or -1, got {r.spin!r}")


def _check_motor(motor: Motor) -> None:
    """Speed limits ``0 <= omega_min < omega_max`` and a lag ``>= 0`` (``motor.*``)."""
    if not (math.isfinite(motor.omega_min) and motor.omega_min >= 0):
        raise ConfigError("motor.omega_min_rad_s", f"must be finite and >= 0, got {motor.omega_min!r}")
    if math.isnan(motor.omega_max) or motor.omega_max <= motor.omega_min:
        raise ConfigError("motor.omega_min_rad_s", f"must be below omega_max_rad_s ({motor.omega_max:g})")
    if not (math.isfinite(motor.time_constant) and motor.time_constant >= 0):
        raise ConfigError("motor.time_constant_s", f"must be finite and >= 0, got {motor.time_constant!r}")


def _replace(af: Airframe, **changes: object) -> Airframe:
    from dataclasses import replace

    return replace(af, **changes)


_AIRFRAME_FIELDS = AIRFRAME.children("")


def _inertia(t: Table) -> np.ndarray:
    raw = t.raw("inertia_kg_m2")
    if isinstance(raw, list) and len(raw) == 3 and all(not isinstance(r, list) for r in raw):
        J = np.diag(t.vector("inertia_kg_m2", 3))
    elif isinstance(raw, list) and len(raw) == 3 and all(isinstance(r, list) and len(r) == 3 for r in raw):
        rows = [Table({"row": r}, t._name("inertia_kg_m2"), t.source).vector("row", 3) for r in raw]
        J = np.array(rows)
    elif raw is None or isinstance(raw, dict):
        raise t.error("inertia_kg_m2", "must be 3 diagonal values or a 3x3 matrix, got a table")
    else:
        raise t.error("inertia_kg_m2", "must be 3 diagonal values or a 3x3 matrix")
    if not np.allclose(J, J.T, atol=1e-12):
        raise t.error("inertia_kg_m2", "must be symmetric")
    eig = np.linalg.eigvalsh(J)
    if eig.min() <= 0:
        raise t.error("inertia_kg_m2", f"must be positive definite (eigenvalues {np.round(eig, 6).tolist()})")
    # A rigid body's principal moments obey the triangle inequality; the thesis's simulated hexarotor
    # (Table 2.2) does not, so this is a warning rather than an error.
    if eig[2] > eig[0] + eig[1] + 1e-12:
        warnings.warn(
            f"{t.source}: inertia_kg_m2: principal moments {np.round(eig, 4).tolist()} violate the "
            "triangle inequality of a rigid body",
            stacklevel=2,
        )
    return J


def airframe_from_table(data: dict, source: str | None = None) -> Airframe:
    """Build and validate an :class:`Airframe` from a parsed TOML table."""
    check_tree(data, source)  # size and nesting bounded before any element is read
    t = Table(data, "", source, AIRFRAME)
    t.check_unknown()
    name = t.string("name")
    mass = t.number("mass_kg")
    J = _inertia(t)
    prop = t.table("propeller")
    prop.check_unknown()
    c_T = prop.number("c_T")
    c_Q = prop.number("c_Q")
    mot = t.table("motor")
    mot.check_unknown()
    motor = Motor(
        omega_min=mot.number("omega_min_rad_s"),
        omega_max=mot.number("omega_max_rad_s"),
        time_constant=mot.number("time_constant_s"),
    )
    if motor.omega_min >= motor.omega_max:
        raise mot.error("omega_min_rad_s", f"must be below omega_max_rad_s ({motor.omega_max:g})")
    drag = t.table("drag")
    drag.check_unknown()
    drag_lin = drag.vector("linear_N_s_per_m")
    drag_quad = drag.number("quadratic_N_s2_per_m2")
    rotors = []
    if not t.has("rotors"):
        raise t.error("rotors", "missing required array of tables [[rotors]]")
    for rt in t.tables("rotors"):
        rt.check_unknown()
        spin = rt.raw("spin")
        if spin not in (1, -1) or isinstance(spin, bool):
            raise rt.error("spin", f"must be +1 or -1, got {spin!r}")
        rotors.append(
            Rotor(
                angle_deg=rt.number("angle_deg"),
                arm_m=rt.number("arm_m"),
                spin=int(spin),
                c_T=rt.number("c_T", c_T),
                c_Q=rt.number("c_Q", c_Q),
                height_m=rt.number("height_m"),
            )
        )
    if len(rotors) < 4:
        raise t.error("rotors", f"a multirotor needs at least 4 rotors, got {len(rotors)}")
    try:  # the dataclass validates the rest (the allocation's rank among it), with the same field names
        af = Airframe(
            name=name,
            mass=mass,
            inertia=J,
            rotors=tuple(rotors),
            motor=motor,
            drag_linear=drag_lin,
            drag_quadratic=drag_quad,
            propeller=prop.string("name", ""),
            description=t.string("description", ""),
        )
    except ConfigError as e:
        if e.source is not None:
            raise
        raise ConfigError(e.field, str(e).removeprefix(f"{e.field}: "), source) from None
    if af.max_thrust() <= af.mass * 9.81:
        raise mot.error(
            "omega_max_rad_s",
            f"maximum thrust {af.max_thrust():.2f} N does not lift the weight {af.mass * 9.81:.2f} N",
        )
    return af


DEFAULT_SWARM_AIRFRAME = "hexarotor_physical"
"""The airframe ``swarm`` and ``ui`` fly by default: the thesis's hexarotor with alternating spins and a
physical inertia. The as-printed ``hexarotor`` (kept for the chapter 5 reproductions) couples roll and yaw
through its printed spin signs (THESIS-NOTES erratum 16) and has a third of this one's yaw authority
(:func:`rotorswarm.vehicle.capacity.torque_authority`)."""


def builtin_airframe_dir() -> Path:
    return Path(str(resources.files("rotorswarm") / "vehicle" / "airframes"))


def list_airframes() -> list[str]:
    """Names of the built-in airframes (file stems).

    Returns
    -------
    list of str
    """
    return sorted(p.stem for p in builtin_airframe_dir().glob("*.toml"))


def load_airframe(name_or_path: str | Path) -> Airframe:
    """Load a built-in airframe by name (``"quadroxl"``) or any airframe TOML file by path.

    Parameters
    ----------
    name_or_path : str or Path
        A built-in airframe's name (:func:`list_airframes`) or the path of a TOML file.

    Returns
    -------
    Airframe
        Validated; a bad field raises :class:`~rotorswarm.errors.ConfigError` naming it and the file.
    """
    p = toml_file(name_or_path, builtin_airframe_dir(), "airframe")
    return airframe_from_table(load_toml(p), source=p.name)
