"""Shape specifications and the registry of shape types: one place that says what a shape type is.

A shape specification is a small JSON object naming its ``"type"``; the built-in types are::

    {"type": "circle",  "center": [x, y], "radius": r}
    {"type": "polygon", "vertices": [[x, y], ...], "corner_radius": r}      (corner_radius optional)
    {"type": "curve",   "points": [[x, y(, z)], ...]}
    {"type": "sphere",  "center": [x, y, z], "radius": r}
    {"type": "ellipsoid", "center": [x, y, z], "semi_axes": [a, b, c], "rotation_deg": [roll, pitch, yaw]}
                                                                          (rotation_deg optional)

optionally with ``"motion": {"velocity": [vx, vy, vz], "scale_rate": s, "t0": t}``: the shape's centre
moves at ``velocity`` and its size changes by the factor ``1 + s (t − t0)`` (held in [0.25, 4]) from
``t0`` on. 2D shapes fly at the command's ``altitude``.

Each type is a :class:`ShapeType` in one registry. Registering one (:func:`register_shape`) makes it
available to everything that reads specifications: the formation law's cases, the swarm's configuration
and its operator commands (:mod:`rotorswarm.swarm.config`, :mod:`rotorswarm.swarm.operator`), the operator
CLI's named presets, and the draw-and-fly page (``GET /api/shapes``), which moves and scales a spec by the
fields the type declares as points and lengths.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rotorswarm.errors import ConfigError
from rotorswarm.formation.shapes import Circle, ClosedCurve, Ellipsoid, MovingShape, Shape, Sphere, polygon

SCALE_BOUNDS = (0.25, 4.0)  # a moving shape's scale is clipped to this range (its motion's scale_rate)

__all__ = [
    "ShapeType",
    "describe_shapes",
    "local_shape",
    "moved_spec",
    "positive",
    "preset_names",
    "preset_spec",
    "register_shape",
    "shape_from_spec",
    "shape_names",
    "shape_type",
    "spec_center",
    "unregister_shape",
    "vector",
]

Builder = Callable[[dict, str, float | None], tuple[Shape, np.ndarray]]  # (spec, where, altitude) -> (shape, box)
Preset = Callable[[Sequence[float], float, float], dict]  # (center, radius, altitude) -> spec


# -- field checks, for the built-in types and for plugins ------------------------------------------------
def vector(spec: dict, key: str, dims: tuple[int, ...], where: str) -> np.ndarray:
    """``spec[key]`` as finite vectors of one of the lengths ``dims`` (a point or a list of points).

    Raises
    ------
    ConfigError
        Naming ``where.key`` if it is missing, not numbers, or not such vectors.
    """
    if key not in spec:
        raise ConfigError(f"{where}.{key}", "is missing")
    try:
        v = np.asarray(spec[key], float)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}.{key}", f"must be numbers, got {spec[key]!r}") from None
    if v.shape[-1:] not in [(d,) for d in dims] or not np.isfinite(v).all():
        raise ConfigError(f"{where}.{key}", f"must be finite {' or '.join(map(str, dims))}-vectors, got {spec[key]!r}")
    return v


def positive(spec: dict, key: str, where: str) -> float:
    """``spec[key]`` as a finite number > 0, or ConfigError naming ``where.key``."""
    val = spec.get(key)
    if not isinstance(val, (int, float)) or isinstance(val, bool) or not math.isfinite(val) or val <= 0:
        raise ConfigError(f"{where}.{key}", f"must be a positive number, got {val!r}")
    return float(val)


def number(spec: dict, key: str, where: str, default: float) -> float:
    """``spec[key]`` (``default`` if absent) as a finite number, or ConfigError naming ``where.key``."""
    val = spec.get(key, default)
    if not isinstance(val, (int, float)) or isinstance(val, bool) or not math.isfinite(val):
        raise ConfigError(f"{where}.{key}", f"must be a finite number, got {val!r}")
    return float(val)


def _z(altitude: float | None) -> float:
    return 0.0 if altitude is None else float(altitude)


# -- the shape type ---------------------------------------------------------------------------------------
def _local_curve(shape: Shape, center: np.ndarray) -> Shape:
    if not isinstance(shape, ClosedCurve):
        raise ConfigError("shape.type", f"{type(shape).__name__} needs its type's `local` to be moved")
    return ClosedCurve(shape.points - center)


@dataclass(frozen=True)
class ShapeType:
    """One kind of shape specification.

    Parameters
    ----------
    name
        The specification's ``"type"``.
    build
        ``build(spec, where, altitude) -> (shape, box)``: the shape of a well-formed ``spec`` and its
        bounding box ``(2, 3)`` (z NaN for a 2D shape, which is placed at ``altitude``, 0 if None);
        raises :class:`~rotorswarm.errors.ConfigError` naming the bad field under ``where``.
    description
        One line for the operator's page.
    fields
        The specification's fields (other than ``type`` and ``motion``) and what each holds.
    points
        Fields holding a point or a list of points: a moved spec translates and scales them about the
        spec's centre. The first one's mean is the spec's centre unless ``center`` is given.
    lengths
        Fields holding a length or a list of lengths: a scaled spec multiplies them (when present).
    center
        ``center(spec, altitude) -> (3,)`` if the default (the mean of the first points field, z the
        altitude of a 2D spec) does not fit.
    local
        ``local(shape, center) -> Shape``: the built shape about the origin, as a
        :class:`~rotorswarm.formation.shapes.MovingShape` carries it; the default shifts a closed curve's
        points.
    presets
        Named specifications for the operator CLI: ``preset(center, radius, altitude) -> spec``.
    """

    name: str
    build: Builder
    description: str
    fields: Mapping[str, str]
    points: tuple[str, ...]
    lengths: tuple[str, ...] = ()
    center: Callable[[dict, float | None], np.ndarray] | None = None
    local: Callable[[Shape, np.ndarray], Shape] = _local_curve
    presets: Mapping[str, Preset] = field(default_factory=dict)

    def spec_center(self, spec: dict, altitude: float | None = None) -> np.ndarray:
        """The centre of ``spec`` ``(3,)``: see ``center``."""
        if self.center is not None:
            return np.asarray(self.center(spec, altitude), float)
        p = np.asarray(spec[self.points[0]], float)
        c = p if p.ndim == 1 else p.mean(axis=0)
        return c if len(c) == 3 else np.append(c, _z(altitude))

    def moved(self, spec: dict, center: np.ndarray, scale: float) -> dict:
        """``spec`` translated so that its centre is ``center`` (x, y[, z]) and scaled by ``scale`` about it
        (rounded to 0.1 mm); a 2D centre keeps the spec's height."""
        c0 = self.spec_center(spec)
        c = np.asarray(center, float)[:3]
        if len(c) < 3:
            c = np.append(c, c0[2])
        out = dict(spec)
        for key in self.points:
            p = np.asarray(spec[key], float)
            d = p.shape[-1]
            out[key] = np.round(c[:d] + scale * (p - c0[:d]), 4).tolist()
        for key in self.lengths:
            if spec.get(key) is not None:
                out[key] = np.round(np.asarray(spec[key], float) * scale, 4).tolist()
        return out


_REGISTRY: dict[str, ShapeType] = {}


def register_shape(kind: ShapeType) -> ShapeType:
    """Add a shape type; returns it. A name (or preset name) already taken is refused with ConfigError.

    Parameters
    ----------
    kind : ShapeType
        The type, with a name (and presets) not yet registered.

    Returns
    -------
    ShapeType
        ``kind``.
    """
    if not isinstance(kind, ShapeType):
        raise ConfigError("shape.type", f"must be registered as a ShapeType, got {type(kind).__name__}")
    if not isinstance(kind.name, str) or not kind.name:
        raise ConfigError("shape.type", f"a shape type needs a name, got {kind.name!r}")
    if kind.name in _REGISTRY:
        raise ConfigError("shape.type", f"a shape type {kind.name!r} is already registered")
    if not kind.points:
        raise ConfigError(f"shape.{kind.name}.points", "a shape type needs at least one points field")
    taken = set(kind.presets) & set(preset_names())
    if taken:
        raise ConfigError("shape.preset", f"preset {sorted(taken)[0]!r} is already registered")
    _REGISTRY[kind.name] = kind
    return kind


def unregister_shape(name: str) -> ShapeType:
    """Remove a registered shape type (a plugin's, or a test's); returns it."""
    try:
        return _REGISTRY.pop(name)
    except KeyError:
        raise ConfigError("shape.type", f"no shape type {name!r} is registered") from None


def shape_names() -> tuple[str, ...]:
    """The registered shape types' names, in the order of registration."""
    return tuple(_REGISTRY)


def shape_type(name: Any, where: str = "shape") -> ShapeType:
    """The registered type ``name``, or ConfigError naming ``where.type``."""
    kind = _REGISTRY.get(name) if isinstance(name, str) else None
    if kind is None:
        raise ConfigError(f"{where}.type", f"must be one of {', '.join(_REGISTRY)}, got {name!r}")
    return kind


# -- specifications ---------------------------------------------------------------------------------------
def shape_from_spec(
    spec: Any, where: str = "shape", altitude: float | None = None, until: float | None = None
) -> tuple[Shape, np.ndarray]:
    """Build a shape from its specification; also returns its bounding box ``(2, 3)`` (z unset for 2D).

    2D shapes given by (x, y) points are placed at ``altitude`` (0 if None). A ``"motion"`` makes the
    shape a :class:`~rotorswarm.formation.shapes.MovingShape` (see the module docstring); its box is then
    the one it sweeps from its ``t0`` to ``until`` (:func:`swept_box`), or, with ``until`` None, its box at
    ``t0``.

    Parameters
    ----------
    spec : dict
        The specification, e.g. ``{"type": "circle", "center": [0, 0], "radius": 1.5}``.
    where : str
        The field the specification came from, for errors (``"formation.shape"``).
    altitude : float, optional
        The height (m) of a 2D shape.
    until : float, optional
        The time (s) up to which a moving shape's box is swept (the end of the flight).

    Returns
    -------
    shape : Shape
    box : ndarray, shape (2, 3)
        The bounding box (lower and upper corner); z is NaN for a 2D shape.
    """
    if not isinstance(spec, dict):
        raise ConfigError(where, f"must be an object with a 'type', got {type(spec).__name__}")
    kind = shape_type(spec.get("type"), where)
    shape, box = kind.build(spec, where, altitude)
    motion = spec.get("motion")
    if motion is not None:
        if not isinstance(motion, dict):
            raise ConfigError(f"{where}.motion", "must be an object")
        vel = vector(motion, "velocity", (3,), f"{where}.motion") if "velocity" in motion else np.zeros(3)
        rate = number(motion, "scale_rate", f"{where}.motion", 0.0)
        t0 = number(motion, "t0", f"{where}.motion", 0.0)
        if until is not None:
            box = swept_box(box, _own_center(shape), vel, rate, until - t0)
        shape = _moving(kind, shape, vel, rate, t0)
    return shape, box


def swept_box(box: np.ndarray, center: np.ndarray, velocity: np.ndarray, scale_rate: float, span: float) -> np.ndarray:
    """The box ``(2, 3)`` a moving shape sweeps over ``span`` seconds of its motion (:func:`_moving`).

    Its box at time τ after ``t0`` is ``c0 + v τ + (box − c0) s(τ)``, with ``s = clip(1 + rate τ, 0.25, 4)``:
    piecewise linear in τ, so its extremes lie at τ = 0, τ = ``span`` or where ``s`` reaches a clip bound.
    """
    taus = [0.0, max(float(span), 0.0)]
    if scale_rate != 0.0:
        taus += [tk for bound in SCALE_BOUNDS if 0.0 < (tk := (bound - 1.0) / scale_rate) < taus[1]]
    corners = []
    for tau in taus:
        s = float(np.clip(1.0 + scale_rate * tau, *SCALE_BOUNDS))
        corners.append(center + velocity * tau + (box - center) * s)
    c = np.array(corners)  # (k, 2, 3); NaN z (a 2D shape) stays NaN
    return np.stack([c.min(axis=(0, 1)), c.max(axis=(0, 1))])


def _own_center(shape: Shape) -> np.ndarray:
    """A built shape's centre: its ``center`` if it has one, else the mean of a closed curve's points."""
    if hasattr(shape, "center"):
        return np.array(shape.center, float)
    if isinstance(shape, ClosedCurve):
        return shape.points.mean(axis=0)
    return np.zeros(3)


def _moving(kind: ShapeType, shape: Shape, vel: np.ndarray, rate: float, t0: float) -> MovingShape:
    c0 = _own_center(shape)
    return MovingShape(
        kind.local(shape, c0),
        center=lambda t: c0 + vel * max(t - t0, 0.0),
        scale=lambda t: float(np.clip(1.0 + rate * max(t - t0, 0.0), *SCALE_BOUNDS)),
    )


def spec_center(spec: dict, altitude: float | None = None) -> np.ndarray:
    """The centre ``(3,)`` of a (well-formed) specification; z is ``altitude`` (0 if None) for a 2D one."""
    return shape_type(spec.get("type")).spec_center(spec, altitude)


def moved_spec(spec: dict, center: np.ndarray, scale: float) -> dict:
    """``spec`` with its centre at ``center`` and scaled by ``scale`` about it (:meth:`ShapeType.moved`)."""
    return shape_type(spec.get("type")).moved(spec, center, scale)


def local_shape(spec: dict, shape: Shape, center: np.ndarray) -> Shape:
    """``shape``, built from ``spec``, moved so that ``center`` is at the origin."""
    return shape_type(spec.get("type")).local(shape, np.asarray(center, float))


def preset_names() -> tuple[str, ...]:
    """The named presets of every registered type (the operator CLI's ``--shape`` choices)."""
    return tuple(name for kind in _REGISTRY.values() for name in kind.presets)


def preset_spec(name: str, center: Sequence[float], radius: float, altitude: float) -> dict:
    """The specification of preset ``name`` of size ``radius`` about ``center`` (x, y[, z]); a 3D preset
    given a 2D centre is centred at ``altitude``."""
    for kind in _REGISTRY.values():
        if name in kind.presets:
            return kind.presets[name](center, radius, altitude)
    raise ConfigError("shape", f"unknown shape {name!r}: one of {', '.join(preset_names())}")


def describe_shapes() -> list[dict[str, Any]]:
    """The registered types for the operator's page: name, description, fields, which fields are points
    and lengths (how the page moves and scales a spec), and the presets."""
    return [
        {
            "name": k.name,
            "description": k.description,
            "fields": dict(k.fields),
            "points": list(k.points),
            "lengths": list(k.lengths),
            "presets": list(k.presets),
        }
        for k in _REGISTRY.values()
    ]


# -- the built-in types -----------------------------------------------------------------------------------
def _build_circle(spec: dict, where: str, altitude: float | None) -> tuple[Shape, np.ndarray]:
    c = vector(spec, "center", (2, 3), where)
    r = positive(spec, "radius", where)
    box = np.array([[c[0] - r, c[1] - r, np.nan], [c[0] + r, c[1] + r, np.nan]])
    return Circle(np.array([c[0], c[1], _z(altitude)]), r), box


def _build_sphere(spec: dict, where: str, altitude: float | None) -> tuple[Shape, np.ndarray]:
    c = vector(spec, "center", (3,), where)
    r = positive(spec, "radius", where)
    return Sphere(c, r), np.array([c - r, c + r])


def _build_ellipsoid(spec: dict, where: str, altitude: float | None) -> tuple[Shape, np.ndarray]:
    c = vector(spec, "center", (3,), where)
    a = vector(spec, "semi_axes", (3,), where)
    if a.ndim != 1 or not (a > 0).all():
        raise ConfigError(f"{where}.semi_axes", f"must be 3 positive lengths, got {spec['semi_axes']!r}")
    Q = np.eye(3)
    if spec.get("rotation_deg") is not None:
        roll, pitch, yaw = np.deg2rad(vector(spec, "rotation_deg", (3,), where))
        # R = Rz(yaw) Ry(pitch) Rx(roll): the ellipsoid's axes in world coordinates (z up).
        cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
        Q = np.array(
            [
                [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                [-sp, cp * sr, cp * cr],
            ]
        )
    half = np.sqrt(((Q * a) ** 2).sum(axis=1))  # the half-widths of the axis-aligned box around it
    return Ellipsoid(c, a, Q), np.array([c - half, c + half])


def _curve_points(spec: dict, key: str, where: str, altitude: float | None) -> tuple[np.ndarray, np.ndarray]:
    """A closed curve's points as given, at least 3 (x, y[, z]), and as 3D points (2D ones at the altitude)."""
    pts = vector(spec, key, (2, 3), where)
    if pts.ndim != 2 or len(pts) < 3:
        raise ConfigError(f"{where}.{key}", "needs at least 3 points")
    return pts, pts if pts.shape[1] == 3 else np.column_stack([pts, np.full(len(pts), _z(altitude))])


def _points_box(pts: np.ndarray) -> np.ndarray:
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if pts.shape[1] == 3:
        return np.array([lo, hi])
    return np.array([[lo[0], lo[1], np.nan], [hi[0], hi[1], np.nan]])


def _build_polygon(spec: dict, where: str, altitude: float | None) -> tuple[Shape, np.ndarray]:
    pts, flat = _curve_points(spec, "vertices", where, altitude)
    cr = None if spec.get("corner_radius") is None else number(spec, "corner_radius", where, 0.0)
    if cr is not None and cr < 0:
        raise ConfigError(f"{where}.corner_radius", f"must be >= 0 (0 keeps the corners sharp), got {cr:g}")
    return polygon(flat, cr), _points_box(pts)


def _build_curve(spec: dict, where: str, altitude: float | None) -> tuple[Shape, np.ndarray]:
    pts, flat = _curve_points(spec, "points", where, altitude)
    return ClosedCurve(flat), _points_box(pts)


def _circle_preset(center: Sequence[float], radius: float, altitude: float) -> dict:
    return {"type": "circle", "center": list(center[:2]), "radius": radius}


def _sphere_preset(center: Sequence[float], radius: float, altitude: float) -> dict:
    c = list(center) if len(center) == 3 else [*center[:2], altitude]
    return {"type": "sphere", "center": c, "radius": radius}


def _ellipsoid_preset(center: Sequence[float], radius: float, altitude: float) -> dict:
    c = list(center) if len(center) == 3 else [*center[:2], altitude]
    return {"type": "ellipsoid", "center": c, "semi_axes": [1.5 * radius, radius, 0.6 * radius]}


def _regular_polygon(k: int) -> Preset:
    """The preset of a regular ``k``-gon with a vertex (a square: an edge) at the top."""

    def preset(center: Sequence[float], radius: float, altitude: float) -> dict:
        a = np.pi / 2 + 2 * np.pi * np.arange(k) / k + (np.pi / 4 if k == 4 else 0.0)
        v = np.column_stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)])
        return {"type": "polygon", "vertices": v.round(6).tolist()}

    return preset


register_shape(
    ShapeType(
        "circle",
        _build_circle,
        "a horizontal circle at the altitude flown",
        {"center": "[x, y] (m)", "radius": "m"},
        points=("center",),
        lengths=("radius",),
        local=lambda shape, c: Circle(np.zeros(3), shape.radius),
        presets={"circle": _circle_preset},
    )
)
register_shape(
    ShapeType(
        "polygon",
        _build_polygon,
        "a convex polygon with rounded corners, at the altitude flown",
        {
            "vertices": "[[x, y], ...] (m), at least 3",
            "corner_radius": "m (optional; default 10 % of the shortest edge)",
        },
        points=("vertices",),
        lengths=("corner_radius",),
        presets={"triangle": _regular_polygon(3), "square": _regular_polygon(4), "hexagon": _regular_polygon(6)},
    )
)
register_shape(
    ShapeType(
        "curve",
        _build_curve,
        "any closed curve through its points (2D at the altitude flown, or 3D)",
        {"points": "[[x, y(, z)], ...] (m), at least 3"},
        points=("points",),
    )
)
register_shape(
    ShapeType(
        "sphere",
        _build_sphere,
        "a sphere (3D: the swarm spreads over its surface)",
        {"center": "[x, y, z] (m)", "radius": "m"},
        points=("center",),
        lengths=("radius",),
        local=lambda shape, c: Sphere(np.zeros(3), shape.radius),
        presets={"sphere": _sphere_preset},
    )
)
register_shape(
    ShapeType(
        "ellipsoid",
        _build_ellipsoid,
        "an ellipsoid (3D: the swarm spreads over its surface)",
        {
            "center": "[x, y, z] (m)",
            "semi_axes": "[a, b, c] (m), along its own axes",
            "rotation_deg": "[roll, pitch, yaw] (deg) of its axes, R = Rz(yaw) Ry(pitch) Rx(roll) (optional)",
        },
        points=("center",),
        lengths=("semi_axes",),
        local=lambda shape, c: Ellipsoid(np.zeros(3), shape.semi_axes, shape.rotation),
        presets={"ellipsoid": _ellipsoid_preset},
    )
)
