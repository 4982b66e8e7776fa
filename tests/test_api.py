"""The public API: what ``import rotorswarm`` exports, that it is documented, and that docs/api.md runs.

The documentation test follows python-control's ``test_parameter_docs``: over every name in
``rotorswarm.__all__``

* it has a docstring of its own (not a dataclass's generated signature);
* a class: every public method and property (its own or inherited from a rotorswarm class) has a docstring;
  every dataclass field (``dataclasses.fields``, less private ``_fields``) is named in the class docstring's
  numpy-style ``Parameters`` or ``Attributes`` section; a class that is not a dataclass names the
  parameters of its ``__init__`` in its ``Parameters`` section;
* a function: every parameter (less ``*args``/``**kwargs``) is named in its ``Parameters`` section.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import re
import subprocess
import sys
import types
from pathlib import Path

import pytest

import rotorswarm

ROOT = Path(__file__).resolve().parents[1]
API_DOC = ROOT / "docs" / "api.md"
PUBLIC = [n for n in rotorswarm.__all__ if not n.startswith("__")]
HEAVY = ("numba", "casadi", "scipy", "matplotlib", "daqp")


# -- numpy-style docstring sections --------------------------------------------------------------------------
def sections(doc: str | None) -> dict[str, list[str]]:
    """Section title → its lines, for a docstring cleaned by :func:`inspect.cleandoc`."""
    lines = inspect.cleandoc(doc or "").splitlines()
    out: dict[str, list[str]] = {}
    current = None
    i = 0
    while i < len(lines):
        line = lines[i]
        nxt = lines[i + 1] if i + 1 < len(lines) else ""
        if line.strip() and not line.startswith(" ") and re.fullmatch(r"-{3,}", nxt.strip()):
            current = line.strip()
            out[current] = []
            i += 2
            continue
        if current is not None:
            out[current].append(line)
        i += 1
    return out


def documented(doc: str | None, *titles: str) -> set[str]:
    """The names of the entries (unindented lines ``name : type`` or ``a, b : type``) of the sections."""
    names: set[str] = set()
    secs = sections(doc)
    for title in titles:
        for line in secs.get(title, []):
            if line.strip() and not line.startswith((" ", "\t")):
                head = line.split(" : ")[0].split(":")[0] if " : " in line else line
                names |= {n.strip().strip("`*").strip() for n in head.split(",") if n.strip()}
    return names


def own_doc(obj: object) -> str | None:
    """A class's own docstring (not a base class's nor a dataclass's generated ``Name(field: ...)``)."""
    if inspect.isclass(obj):
        doc = obj.__dict__.get("__doc__")
        if not doc or doc.startswith(f"{obj.__name__}("):
            return None
        return doc
    return inspect.getdoc(obj)


def public_members(cls: type) -> list[str]:
    """Public methods and properties of ``cls``, its own and those inherited from rotorswarm classes."""
    out = set()
    fields = {f.name for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else set()
    for base in cls.__mro__:
        if not base.__module__.startswith("rotorswarm"):
            continue
        for name, member in vars(base).items():
            if name.startswith("_") or name in fields:  # a field's default (a function) is no method
                continue
            if isinstance(member, (staticmethod, classmethod)):
                member = member.__func__
            if inspect.isfunction(member) or isinstance(member, property):
                out.add(name)
    return sorted(out)


def parameters(fn) -> list[str]:
    skip = (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
    return [p.name for p in inspect.signature(fn).parameters.values() if p.kind not in skip and p.name != "self"]


def test_the_section_parser():
    doc = """Summary.

    Parameters
    ----------
    a, b : float
        Two numbers.
    c
        Untyped.

    Attributes
    ----------
    d : int
        A count: with a colon.
    """
    assert documented(doc, "Parameters") == {"a", "b", "c"}
    assert documented(doc, "Attributes") == {"d"}
    assert documented(doc, "Returns") == set()


# -- the documentation test ------------------------------------------------------------------------------
@pytest.mark.parametrize("name", PUBLIC)
def test_public_name_has_a_docstring(name):
    obj = getattr(rotorswarm, name)
    if not (inspect.isclass(obj) or callable(obj)):
        obj = type(obj)  # a registry instance: its class says what it is
    doc = own_doc(obj)
    assert doc and doc.strip(), f"rotorswarm.{name} has no docstring"


@pytest.mark.parametrize("name", [n for n in PUBLIC if inspect.isclass(getattr(rotorswarm, n))])
def test_public_methods_have_docstrings(name):
    cls = getattr(rotorswarm, name)
    missing = [m for m in public_members(cls) if not inspect.getdoc(getattr(cls, m, None))]
    assert not missing, f"rotorswarm.{name}: undocumented public methods or properties {missing}"


@pytest.mark.parametrize("name", [n for n in PUBLIC if dataclasses.is_dataclass(getattr(rotorswarm, n))])
def test_dataclass_fields_are_documented(name):
    cls = getattr(rotorswarm, name)
    named = documented(own_doc(cls), "Parameters", "Attributes")
    missing = [f.name for f in dataclasses.fields(cls) if not f.name.startswith("_") and f.name not in named]
    assert not missing, f"rotorswarm.{name}: fields not in its Parameters/Attributes sections: {missing}"


@pytest.mark.parametrize(
    "name",
    [
        n
        for n in PUBLIC
        if inspect.isclass(getattr(rotorswarm, n))
        and not dataclasses.is_dataclass(getattr(rotorswarm, n))
        and "__init__" in vars(getattr(rotorswarm, n))
    ],
)
def test_constructor_parameters_are_documented(name):
    cls = getattr(rotorswarm, name)
    named = documented(own_doc(cls), "Parameters") | documented(cls.__init__.__doc__, "Parameters")
    missing = [p for p in parameters(cls.__init__) if p not in named]
    assert not missing, f"rotorswarm.{name}(): parameters not in its Parameters section: {missing}"


@pytest.mark.parametrize("name", [n for n in PUBLIC if inspect.isfunction(getattr(rotorswarm, n))])
def test_function_parameters_are_documented(name):
    fn = getattr(rotorswarm, name)
    named = documented(fn.__doc__, "Parameters")
    missing = [p for p in parameters(fn) if p not in named]
    assert not missing, f"rotorswarm.{name}(): parameters not in its Parameters section: {missing}"


# -- the package ---------------------------------------------------------------------------------------------
def test_every_public_name_resolves_to_its_module():
    assert set(rotorswarm.__all__) == {"ConfigError", "__version__", *rotorswarm._LAZY}
    assert len(rotorswarm.__all__) == len(set(rotorswarm.__all__))
    for name in PUBLIC:
        obj = getattr(rotorswarm, name)
        module = rotorswarm._LAZY.get(name)
        if module is not None:
            assert obj is getattr(sys.modules[module], name)
    assert set(PUBLIC) <= set(dir(rotorswarm))
    with pytest.raises(AttributeError, match="no attribute"):
        rotorswarm.no_such_name  # noqa: B018


def test_import_is_cheap():
    """``import rotorswarm`` imports none of the heavy dependencies; the first use of a name does."""
    code = (
        "import json, sys, rotorswarm; "
        "assert rotorswarm.ConfigError.__module__ == 'rotorswarm.errors'; "
        f"print(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert json.loads(out.stdout) == []
    code = "import sys, rotorswarm; rotorswarm.Simulation; print('numba' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "True"


# -- docs/api.md ---------------------------------------------------------------------------------------------
def code_blocks() -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", API_DOC.read_text(), flags=re.S | re.M)


def test_api_doc_names_every_export():
    text = API_DOC.read_text()
    missing = [n for n in PUBLIC if f"`{n}`" not in text]
    assert not missing, f"docs/api.md does not mention {missing}"


def test_api_doc_has_examples():
    blocks = code_blocks()
    assert len(blocks) >= 2
    first = [line for line in blocks[0].splitlines() if line.strip() and not line.lstrip().startswith("#")]
    assert len(first) <= 10, "the first example should stay 10 lines"


def registered() -> tuple[set[str], set[str], set[str]]:
    from rotorswarm.control.registry import CONTROLLERS
    from rotorswarm.experiments.registry import EXPERIMENTS
    from rotorswarm.formation.specs import shape_names

    return set(CONTROLLERS), set(shape_names()), set(EXPERIMENTS)


@pytest.mark.parametrize("index", range(len(code_blocks())))
def test_api_doc_example_runs(index, tmp_path, monkeypatch):
    """Each ``python`` block of docs/api.md runs on its own (in a fresh module, in a scratch folder); what
    it registers is unregistered afterwards."""
    from rotorswarm.control.registry import CONTROLLERS
    from rotorswarm.experiments.registry import EXPERIMENTS
    from rotorswarm.formation.specs import unregister_shape

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    module = types.ModuleType(f"api_doc_block_{index}")
    monkeypatch.setitem(sys.modules, module.__name__, module)  # dataclasses look their module up
    before = registered()
    try:
        code = compile(code_blocks()[index], f"{API_DOC.name}[python block {index}]", "exec")
        exec(code, module.__dict__)
    finally:
        controllers, shapes, experiments = (now - then for now, then in zip(registered(), before, strict=True))
        for name in controllers:
            CONTROLLERS.remove(name)
        for name in shapes:
            unregister_shape(name)
        for name in experiments:
            EXPERIMENTS.pop(name)
