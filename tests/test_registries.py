"""Nothing the package registers is left out of its registry (#architecture-2, item 4).

A controller is registered where it is defined (``@register_controller``) but the built-in ones are known
by name before their modules are imported (``control/registry.py`` ``BUILTIN``), and an experiment
registers itself when ``rotorswarm.experiments`` imports its module. A decorated controller missing from
``BUILTIN``, or an experiment module the package does not import, would silently never be offered: these
tests read every module of the package with :mod:`ast` and fail naming it.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "rotorswarm"


def _module(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _calls(tree: ast.AST, name: str):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            if (isinstance(f, ast.Name) and f.id == name) or (isinstance(f, ast.Attribute) and f.attr == name):
                yield node


def decorated_controllers() -> set[tuple[str, str, str]]:
    """(name, module, class) of every class decorated ``@register_controller("name", …)`` in the package."""
    out = set()
    for path in sorted(PACKAGE.rglob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if not isinstance(node, ast.ClassDef):
                continue
            for dec in node.decorator_list:
                if isinstance(dec, ast.Call) and getattr(dec.func, "id", getattr(dec.func, "attr", "")) == (
                    "register_controller"
                ):
                    name = dec.args[0]
                    assert isinstance(name, ast.Constant), f"{path}: {node.name}'s controller name is not a literal"
                    out.add((name.value, _module(path), node.name))
    return out


def test_every_decorated_controller_is_a_builtin_entry():
    from rotorswarm.control.registry import BUILTIN

    found = decorated_controllers()
    assert len(found) >= 9  # the scan sees the package's controllers (GeoTrack, PID, the RobORs, the MPCs, …)
    listed = {(d.name, d.module, d.qualname) for d in BUILTIN}
    missing = found - listed
    assert not missing, f"decorated but not in control/registry.py BUILTIN (never offered): {sorted(missing)}"
    stale = listed - found
    assert not stale, f"in BUILTIN but no such decorated class: {sorted(stale)}"


def test_every_experiment_module_is_imported_and_registered():
    import sys

    import rotorswarm.experiments
    from rotorswarm.experiments.registry import EXPERIMENTS

    registering = []
    for path in sorted((PACKAGE / "experiments").glob("*.py")):
        if path.stem in ("__init__", "registry"):
            continue
        if any(True for _ in _calls(ast.parse(path.read_text()), "register_experiment")):
            registering.append(_module(path))
    assert len(registering) >= 7
    assert rotorswarm.experiments is not None
    not_imported = [m for m in registering if m not in sys.modules]
    assert not not_imported, f"register an experiment but rotorswarm.experiments does not import them: {not_imported}"
    for m in registering:
        exp = sys.modules[m].EXPERIMENT
        assert EXPERIMENTS[exp.name] is exp, m
