"""Plugins: modules from outside the package that register controllers, shapes or experiments.

A plugin is a Python module — importable by name, or a ``.py`` file by path — that registers what it adds
when it is imported (:func:`rotorswarm.control.register_controller`,
:func:`rotorswarm.formation.specs.register_shape`, :func:`rotorswarm.experiments.register_experiment`).
``rotorswarm --plugin PLUGIN …`` loads it before the command runs, and so does every process a command
starts (the swarm's world and agents): the CLI passes plugins on in the environment variable
``ROTORSWARM_PLUGINS`` (paths or module names separated by ``os.pathsep``).
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
from pathlib import Path
from types import ModuleType

from rotorswarm.errors import ConfigError

ENV = "ROTORSWARM_PLUGINS"


def load_plugin(plugin: str) -> ModuleType:
    """Import ``plugin`` (a module name, or a path to a ``.py`` file) once; errors name the plugin.

    Parameters
    ----------
    plugin : str
        An importable module name, or a path ending in ``.py``.

    Returns
    -------
    module
        The imported module (a file's is kept in ``sys.modules`` so that it is imported once).
    """
    path = Path(plugin)
    if plugin.endswith(".py"):
        if not path.is_file():
            raise ConfigError("plugin", f"no such file: {plugin}")
        name = f"rotorswarm_plugin_{path.resolve().stem}_{abs(hash(str(path.resolve()))):x}"
        if name in sys.modules:
            return sys.modules[name]
        spec = importlib.util.spec_from_file_location(name, path)
        if spec is None or spec.loader is None:
            raise ConfigError("plugin", f"cannot load {plugin} as a Python module")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        try:
            spec.loader.exec_module(module)
        except ConfigError:
            del sys.modules[name]
            raise
        except Exception as e:
            del sys.modules[name]
            raise ConfigError("plugin", f"{plugin} failed to load: {type(e).__name__}: {e}") from e
        return module
    try:
        return importlib.import_module(plugin)
    except ImportError as e:
        raise ConfigError("plugin", f"cannot import {plugin!r}: {e}") from None


def load_plugins(plugins: list[str] | tuple[str, ...] = ()) -> list[ModuleType]:
    """Load ``plugins`` and those named in ``$ROTORSWARM_PLUGINS``; afterwards the variable names them all,
    so that child processes load the same."""
    named = [p for p in os.environ.get(ENV, "").split(os.pathsep) if p]
    todo = [*named, *(str(Path(p).resolve()) if p.endswith(".py") else p for p in plugins)]
    todo = list(dict.fromkeys(todo))
    modules = [load_plugin(p) for p in todo]
    if todo:
        os.environ[ENV] = os.pathsep.join(todo)
    return modules
