"""The controller registry: the one place a controller is added.

A controller class registers itself where it is defined::

    @register_controller("geotrack", "geometric tracking on SE(3), thesis 2.2.3")
    @dataclass
    class GeoTrack(Controller): ...

and is then available to scenarios (``controller = "geotrack"``), ``rotorswarm fly --controller``,
``rotorswarm list``, the experiments and the conformance test (``tests/test_controller_conformance.py``).
A controller from outside the package registers the same way; ``rotorswarm --plugin MODULE`` imports
such a module before the command runs.

The built-in controllers are known by name from the start (:data:`BUILTIN`) but their modules are
imported only when a controller's class is first asked for (``CONTROLLERS[name]``,
:func:`make_controller`): ``import rotorswarm.control`` and ``rotorswarm list`` load neither numba nor
the QP and NLP solvers.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

from rotorswarm.errors import ConfigError

C = TypeVar("C", bound=type)


@dataclass(frozen=True)
class ControllerEntry:
    """A registered controller: its name, class and one-line description."""

    name: str
    cls: type
    description: str


@dataclass(frozen=True)
class DeferredEntry:
    """A built-in controller known by name before its module is imported: where its class is defined."""

    name: str
    module: str
    qualname: str
    description: str


#: The built-in controllers, in registration order: name, module, class and description (the same
#: description as the module's ``@register_controller``; ``tests/test_own_plant.py`` checks they agree).
BUILTIN: tuple[DeferredEntry, ...] = (
    DeferredEntry(
        "geotrack",
        "rotorswarm.control.geotrack",
        "GeoTrack",
        "geometric tracking on SE(3), thesis 2.2.3 (Lee et al. 2010)",
    ),
    DeferredEntry(
        "pid", "rotorswarm.control.pid", "CascadedPID", "cascaded small-angle PID, thesis 2.2.2 (Michael et al. 2010)"
    ),
    DeferredEntry(
        "backstepping",
        "rotorswarm.control.robor",
        "OutputRegulation",
        "backstepping position + SO(3) output-regulation attitude, thesis 3.2, no estimate",
    ),
    DeferredEntry(
        "robor",
        "rotorswarm.control.robor",
        "RobOR",
        "RobOR: 3.2 plus the integral force-disturbance estimate, thesis 3.3",
    ),
    DeferredEntry(
        "robor+",
        "rotorswarm.control.robor",
        "RobORPlus",
        "RobOR+: 3.2 plus the 6D momentum-residual wrench observer in both loops, thesis 3.4",
    ),
    DeferredEntry(
        "mpc",
        "rotorswarm.control.mpc",
        "NominalMPC",
        "MPC position control at 50 Hz, N = 12, SO(3) attitude control, thesis 4.2-4.3",
    ),
    DeferredEntry(
        "tube-mpc",
        "rotorswarm.control.mpc",
        "TubeMPC",
        "tube MPC: LQR feedback, mRPI-tightened constraints, thesis 4.4",
    ),
    DeferredEntry(
        "robust-mpc",
        "rotorswarm.control.mpc",
        "RobustMPC",
        "MPC with the 6D wrench observer in both loops, thesis 4.5",
    ),
    DeferredEntry(
        "obstacle-mpc",
        "rotorswarm.control.obstacle_mpc",
        "ObstacleMPC",
        "robust MPC with obstacle avoidance (IPOPT or SQP/DAQP), thesis 4.6",
    ),
)


class _Registry(Mapping[str, type]):
    """Name → controller class, read-only except through :func:`register_controller`.

    ``CONTROLLERS`` is the one instance: ``CONTROLLERS["geotrack"]`` is the class, ``list(CONTROLLERS)``
    the names in registration order. A built-in controller's module is imported when its class is
    first asked for.
    """

    def __init__(self, deferred: tuple[DeferredEntry, ...] = ()) -> None:
        self._entries: dict[str, ControllerEntry | DeferredEntry] = {d.name: d for d in deferred}

    def __getitem__(self, name: str) -> type:
        if name not in self._entries:
            raise KeyError(name)
        return self.entry(name).cls

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def entry(self, name: str) -> ControllerEntry:
        """The registered entry (name, class, description) of ``name``; unknown names are refused.

        A built-in controller's module is imported here, on first use.
        """
        if name not in self._entries:
            raise ConfigError("controller", f"unknown controller {name!r}; available: {', '.join(sorted(self))}")
        found = self._entries[name]
        if isinstance(found, DeferredEntry):
            importlib.import_module(found.module)  # its @register_controller replaces the deferred entry
            found = self._entries[name]
            if isinstance(found, DeferredEntry):
                raise ConfigError("controller", f"{found.module} did not register a controller named {name!r}")
        return found

    def description(self, name: str) -> str:
        """The one-line description of ``name``, without importing its module."""
        if name not in self._entries:
            raise ConfigError("controller", f"unknown controller {name!r}; available: {', '.join(sorted(self))}")
        return self._entries[name].description

    def add(self, entry: ControllerEntry) -> None:
        """Register ``entry``; a name that is taken is refused (use :func:`register_controller`).

        The class a built-in name was deferred to takes its place (same module and class name).
        """
        old = self._entries.get(entry.name)
        if isinstance(old, DeferredEntry):
            if (old.module, old.qualname) == (entry.cls.__module__, entry.cls.__qualname__):
                self._entries[entry.name] = entry
                return
            raise ConfigError(
                "controller", f"a controller named {entry.name!r} is built in already ({old.module}.{old.qualname})"
            )
        if old is not None:
            raise ConfigError(
                "controller",
                f"a controller named {entry.name!r} is registered already ({old.cls.__qualname__})",
            )
        self._entries[entry.name] = entry

    def remove(self, name: str) -> None:
        """Unregister ``name`` (for tests and plugins that clean up after themselves)."""
        self._entries.pop(name, None)


CONTROLLERS = _Registry(BUILTIN)


def register_controller(name: str, description: str) -> Callable[[C], C]:
    """Class decorator: register a :class:`~rotorswarm.control.base.Controller` dataclass under ``name``.

    A name that is taken already is refused with a :class:`~rotorswarm.errors.ConfigError`.

    Parameters
    ----------
    name : str
        The controller's name in scenarios (``controller = "name"``) and on the command line.
    description : str
        One line for ``rotorswarm list``.

    Returns
    -------
    callable
        The decorator; it returns the class unchanged, with ``cls.name`` set to ``name``.
    """
    if not isinstance(name, str) or not name or not name.strip() == name:
        raise ConfigError("controller", f"a controller's name must be a non-empty word, got {name!r}")

    def deco(cls: C) -> C:
        from rotorswarm.control.base import Controller

        if not (isinstance(cls, type) and issubclass(cls, Controller)):
            raise ConfigError("controller", f"{name!r}: {cls!r} is not a Controller subclass")
        CONTROLLERS.add(ControllerEntry(name, cls, description))
        cls.name = name  # type: ignore[attr-defined]
        return cls

    return deco


def controller_descriptions() -> dict[str, str]:
    """Name → description of every registered controller, in registration order."""
    return {name: CONTROLLERS.description(name) for name in CONTROLLERS}


def controller_parameters(name: str) -> set[str]:
    """The parameters a scenario may set for controller ``name`` (its dataclass fields, less the plumbing)."""
    cls = CONTROLLERS.entry(name).cls
    return {f.name for f in dataclasses.fields(cls) if f.init} - {"model", "n", "rate_hz"}


def make_controller(name: str, model: Any, n: int = 1, params: dict[str, Any] | None = None, rate_hz: float = 100.0):
    """Instantiate a registered controller by name; unknown names and parameters are refused.

    Parameters
    ----------
    name : str
        A registered controller's name (``CONTROLLERS``).
    model : VehicleModel
        The controller's nominal model of the vehicle.
    n : int
        The number of vehicles.
    params : dict, optional
        Values for the controller's own fields (its gains), as in a scenario's ``controller_params``.
    rate_hz : float
        The control rate (Hz).

    Returns
    -------
    Controller
    """
    cls = CONTROLLERS.entry(name).cls
    params = dict(params or {})
    allowed = controller_parameters(name)
    for key in params:
        if key not in allowed:
            raise ConfigError(
                f"controller_params.{key}",
                f"not a parameter of {name} (allowed: {', '.join(sorted(allowed))})",
            )
    return cls(model=model, n=n, rate_hz=rate_hz, **params)
