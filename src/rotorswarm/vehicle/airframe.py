"""Airframes: mass, inertia, rotor geometry, propellers and motors (thesis 2.1.2, Tables 2.1–2.3).

Airframes live in TOML files (``vehicle/airframes/*.toml``) that a user can copy and edit. They are
validated on load: every error names the field and the file.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from rotorswarm.config import Table, load_toml, toml_file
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
    """Motor speed limits (rad/s) and first-order lag time constant (s)."""

    omega_min: float
    omega_max: float
    time_constant: float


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
    motor : Motor
        Motor speed limits and time constant.
    drag_linear : ndarray, shape (3,)
        Linear drag coefficients (N s/m), body axes.
    drag_quadratic : float
        Quadratic drag coefficient (N s²/m²).
    propeller : str
        The propeller's name.
    description : str
        One line for ``rotorswarm list``.
    """

    name: str
    mass: float
    inertia: np.ndarray
    rotors: tuple[Rotor, ...]
    motor: Motor
    drag_linear: np.ndarray
    drag_quadratic: float
    propeller: str = ""
    description: str = ""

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
    from rotorswarm.vehicle.allocation import allocation_matrix

    if np.linalg.matrix_rank(allocation_matrix(af)) < 4:
        raise t.error("rotors", "rotor layout cannot produce independent thrust, roll, pitch and yaw")
    if af.max_thrust() <= af.mass * 9.81:
        raise mot.error(
            "omega_max_rad_s",
            f"maximum thrust {af.max_thrust():.2f} N does not lift the weight {af.mass * 9.81:.2f} N",
        )
    return af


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
