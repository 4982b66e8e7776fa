"""Bad input never flies: mutated scenario and airframe files give one-line errors naming the field.

Every case goes through the validation only (``scenario_from_table``, ``airframe_from_table``,
``load_scenario(path)``: a scenario is built once, nothing is flown) and must end, within a bounded time,
in a :class:`ConfigError` whose message is one line and names the field, never in another exception or a hang.
The mutations are deterministic (seeded). The committed ``docs/scenario-reference.md`` must equal the
schema's rendering.
"""

from __future__ import annotations

import copy
import math
import random
import signal
import time
import warnings
from contextlib import contextmanager
from pathlib import Path

import pytest

from rotorswarm import schema
from rotorswarm.config import load_toml
from rotorswarm.errors import ConfigError
from rotorswarm.schema import AIRFRAME, LIMITS, SCENARIO
from rotorswarm.sim.scenario import builtin_scenario_dir, check_duration, load_scenario, scenario_from_table
from rotorswarm.vehicle.airframe import airframe_from_table, builtin_airframe_dir

SCENARIOS = sorted(p.stem for p in builtin_scenario_dir().glob("*.toml"))
AIRFRAMES = sorted(p.stem for p in builtin_airframe_dir().glob("*.toml"))
CASE_SECONDS = 10.0  # generous on 2 shared cores; a validation takes well under a second


@contextmanager
def deadline(seconds: float = CASE_SECONDS):
    """Fail a case that does not finish in ``seconds`` (a hang), instead of waiting for it."""

    def expire(*_):
        raise TimeoutError(f"did not finish within {seconds} s")

    old = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _scenario(name: str) -> dict:
    return load_toml(builtin_scenario_dir() / f"{name}.toml")


def _airframe(name: str) -> dict:
    return load_toml(builtin_airframe_dir() / f"{name}.toml")


def _build(kind: str, data: dict):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the hexarotor's inertia warning
        if kind == "scenario":
            return scenario_from_table(data, source="mut.toml")
        return airframe_from_table(data, source="mut.toml")


def refused(kind: str, data: dict, names: str | None) -> ConfigError:
    """Validate ``data``: it must raise a one-line ConfigError mentioning ``names`` (a field), in bounded time."""
    t0 = time.perf_counter()
    with deadline():
        try:
            _build(kind, data)
        except ConfigError as exc:
            err = exc
        else:
            pytest.fail(f"accepted a bad {kind} (expected an error naming {names!r})")
    msg = str(err)
    assert "\n" not in msg and len(msg) < 600, msg
    assert msg.startswith("mut.toml: ") or err.source is None, msg
    if names is not None:
        assert names in msg, f"{names!r} not named in: {msg}"
    assert time.perf_counter() - t0 < CASE_SECONDS
    return err


# --- the classes of the issue --------------------------------------------------------------------------------


def _set(path: str, value):
    """A mutation setting dotted ``path`` (``a.b`` or ``a.b[2]``) to ``value``, creating tables on the way."""

    def mutate(t: dict) -> None:
        keys = path.split(".")
        for k in keys[:-1]:
            t = t.setdefault(k, {})
        last = keys[-1]
        if "[" in last:
            k, i = last[:-1].split("[")
            t[k][int(i)] = value
        else:
            t[last] = value

    return mutate


ISSUE_CASES = [
    # (scenario, mutation, the field the error names)
    ("hover", _set("duration_s", 1e12), "duration_s"),
    ("hover", _set("duration_s", math.inf), "duration_s"),
    ("hover", _set("duration_s", 10**400), "duration_s"),  # an integer too large for a float
    ("hover", lambda t: t.update(duration_s=3000.0, rates={"log_hz": 1000.0}), "rates.log_hz"),  # 3e6 samples
    ("hover", _set("rates", {"log_hz": 1e9}), "rates.log_hz"),
    ("hover", _set("rates", {"physics_hz": 1e8}), "rates.physics_hz"),
    ("hover", lambda t: t.update(duration_s=3600.0, rates={"physics_hz": 20000.0, "log_hz": 10.0}), "duration_s"),
    ("circle", _set("rates", {"log_hz": 2000.0}), "rates.log_hz"),  # above physics_hz
    ("hover", _set("seed", 1.5), "seed"),
    ("hover", _set("seed", -1), "seed"),
    ("hover", _set("seed", True), "seed"),
    ("circle", _set("controller_params", {"kx": "x"}), "controller_params.kx"),
    ("circle", _set("controller_params", {"kx": [1.0, "a", 2.0]}), "controller_params.kx"),
    ("circle", _set("controller_params", {"min_thrust_fraction": [0.1, 0.2]}), "controller_params.min_thrust_fraction"),
    ("circle", _set("controller_params", {"kx": {"a": 1}}), "controller_params.kx"),
    ("circle", lambda t: t.update(controller="pid", controller_params={"kp": "x"}), "controller_params.kp"),
    ("circle", lambda t: t.update(controller="pid", controller_params={"max_tilt_deg": [1, 2]}), "max_tilt_deg"),
    ("eight", _set("planner.horizon", 20.5), "planner.horizon"),
    ("eight", _set("planner.horizon", 10**9), "planner.horizon"),
    ("waypoints", _set("reference.points_m", [[0.0, 0.0, 1.0]] * (LIMITS["list_items"] + 1)), "reference.points_m"),
    ("waypoints", _set("reference.points_m", [[0.0, 0.0, 1.0]] * 2_000_000), "reference.points_m"),  # ~50 MB as TOML
    ("waypoints", _set("reference.points_m", []), "reference.points_m"),
    ("waypoints", _set("reference.points_m[1]", [0.0, 1.0]), "reference.points_m[1]"),
    (
        "gusts",
        _set("disturbances.gusts", [{"t_on_s": 1.0, "t_off_s": 2.0, "velocity_m_s": [0, 0, 0]}] * 20000),
        "gusts",
    ),
    ("gusts", _set("disturbances.battery", {"n_trials": 2.5}), "disturbances.battery.n_trials"),
    ("gusts", _set("disturbances.battery", {"trial": 0.5}), "disturbances.battery.trial"),
    ("hover", _set("metrics", {"settle_s": "soon"}), "metrics.settle_s"),
    ("hover", _set("metrics", {"settle_s": {"a": 1}}), "metrics.settle_s"),
    ("hover", _set("metrics", {"rmse": 1.0}), "metrics.rmse"),
    ("hover", _set("sensing", {"mocap": {"latency_s": 1e6}}), "sensing.mocap.latency_s"),
    ("hover", _set("reference", "hover"), "reference"),
    ("hover", _set("rates", 5), "rates"),
]


def _deep(depth: int):
    v: object = 1.0
    for _ in range(depth):
        v = [v]
    return v


ISSUE_CASES += [
    ("hover", _set("initial.position_m", _deep(5000)), "initial.position_m"),
    ("hover", _set("controller_params", {"kx": _deep(5000)}), "controller_params.kx"),
]


@pytest.mark.parametrize(
    "name,mutate,field", ISSUE_CASES, ids=[f"{c[0]}-{c[2]}-{i}" for i, c in enumerate(ISSUE_CASES)]
)
def test_the_issues_bad_inputs_are_refused_naming_the_field(name, mutate, field):
    data = _scenario(name)
    mutate(data)
    refused("scenario", data, field)


def test_a_waypoint_inside_an_obstacle_is_refused():
    """The issue's silent accept: a waypoint inside a box, flown at 56° tilt."""
    for name in ("obstacles", "obstacles-planner"):
        data = _scenario(name)
        box = data["obstacles"]["boxes"][-1]
        inside = [box["center_m"][0], box["center_m"][1], box["height_m"] / 2]
        data["reference"] = {"type": "waypoints", "points_m": [[2.5, 0.0, 1.0], inside, [2.5, 0.0, 1.0]], "hold_s": 5.0}
        refused("scenario", data, "reference.points_m[1]")
    data = _scenario("obstacles")
    data["reference"] = {"type": "waypoints", "points_m": [[2.5, 0.0, 1.0]], "hold_s": 5.0}
    with deadline():
        _build("scenario", data)  # waypoints clear of the boxes are flown


def test_durations_from_the_command_line_are_bounded():
    """What ``rotorswarm fly --duration`` must call (``Scenario.with_duration``) before it flies."""
    sc = load_scenario("hover")
    for bad in (math.inf, math.nan, 1e12, -1.0, 0.0, "10"):
        with pytest.raises(ConfigError) as exc:
            sc.with_duration(bad)
        assert exc.value.field == "--duration" and "\n" not in str(exc.value)
    assert load_scenario("observer-weights").with_duration(3600.0).duration == 3600.0  # an hour at 100 Hz fits
    data = _scenario("hover")
    data["rates"] = {"log_hz": 500.0}
    with pytest.raises(ConfigError, match=r"rates\.log_hz"):
        scenario_from_table(data).with_duration(3600.0)  # 1.8e6 samples
    assert sc.with_duration(2.5).duration == 2.5
    sc.duration = math.inf  # set directly (as the command line does today): checked() refuses it
    with pytest.raises(ConfigError, match="duration_s"):
        sc.checked()
    for bad in (1.5, -1, 2**40, "3"):
        with pytest.raises(ConfigError, match="--seed"):
            load_scenario("hover").with_seed(bad)
    assert load_scenario("hover").with_seed(7).seed == 7
    assert check_duration(12.0) == 12.0


# --- files: encoding, nesting, size ---------------------------------------------------------------------------


def _refused_file(path: Path, names: str) -> str:
    t0 = time.perf_counter()
    with deadline():
        with pytest.raises(ConfigError) as exc:
            load_scenario(path)
    msg = str(exc.value)
    assert "\n" not in msg and names in msg, msg
    assert time.perf_counter() - t0 < CASE_SECONDS
    return msg


def test_bad_files_are_refused_before_parsing(tmp_path):
    hover = (builtin_scenario_dir() / "hover.toml").read_text()
    cases = {
        "latin1.toml": (hover.replace("baseline", "baseline caf\xe9").encode("latin-1"), "file"),
        "binary.toml": (bytes(range(256)) * 4, "file"),
        "deep.toml": (hover.encode() + b"\nx = " + b"[" * 5000 + b"]" * 5000 + b"\n", "file"),
        "deep-ok-syntax.toml": (
            hover.encode() + b"\n[metrics]\nsettle_s = " + b"[" * 40 + b"]" * 40 + b"\n",
            "metrics",
        ),
        "syntax.toml": (hover.encode() + b"\nduration_s = = 3\n", "syntax"),
        "inline-deep.toml": (hover.encode() + b"\nq = " + b"{a = " * 3000 + b"1" + b"}" * 3000 + b"\n", "file"),
        "dir.toml": (None, "path"),
    }
    for name, (content, field) in cases.items():
        p = tmp_path / name
        if content is None:
            p.mkdir()
        else:
            p.write_bytes(content)
        _refused_file(p, field)
    # 50 MB of waypoints: refused by its size, without being parsed
    big = tmp_path / "huge-waypoints.toml"
    with open(big, "w") as fh:
        fh.write(hover.replace('type = "hover"', 'type = "waypoints"\nhold_s = 1.0\npoints_m = ['))
        fh.write("[0.0, 0.0, 1.0], " * (50 * 1024 * 1024 // 17))
        fh.write("]\n")
    t0 = time.perf_counter()
    _refused_file(big, "file")
    assert time.perf_counter() - t0 < 2.0


def test_file_limits_are_the_schemas():
    assert LIMITS["file_bytes"] <= 16 * 1024 * 1024 and LIMITS["depth"] >= 4
    for name in SCENARIOS:
        assert (builtin_scenario_dir() / f"{name}.toml").stat().st_size < LIMITS["file_bytes"]


# --- random mutations of every built-in file ------------------------------------------------------------------


def _leaves(data, prefix=()):
    """(path, value) of every number and vector of numbers (a list of numbers) in ``data``."""
    if isinstance(data, dict):
        for k, v in data.items():
            yield from _leaves(v, (*prefix, k))
    elif isinstance(data, list) and data and all(isinstance(x, dict) for x in data):
        for i, v in enumerate(data):
            yield from _leaves(v, (*prefix, i))
    elif isinstance(data, list) and data and all(isinstance(x, list) for x in data):
        for i, v in enumerate(data):
            yield from _leaves(v, (*prefix, i))
    elif isinstance(data, int | float | list) and not isinstance(data, bool):
        yield prefix, data


def _dotted(path) -> str:
    out = ""
    for k in path:
        out += f"[{k}]" if isinstance(k, int) else (f".{k}" if out else k)
    return out


def _schema_path(path) -> str:
    """The schema's path of a leaf: array-of-tables indices become ``[]``, vector rows are dropped."""
    out = ""
    for i, k in enumerate(path):
        if isinstance(k, int):
            if i + 1 < len(path) and isinstance(path[i + 1], str):
                out += "[]"
        else:
            out += f".{k}" if out else k
    return out


def _put(data, path, value):
    for k in path[:-1]:
        data = data[k]
    data[path[-1]] = value


def _get(data, path):
    for k in path:
        data = data[k]
    return data


def _spec(kind: str, data: dict, path):
    sch = SCENARIO if kind == "scenario" else AIRFRAME
    p = _schema_path(path)
    variant = ""
    if p.startswith(("reference.", "planner.")):
        variant = data[p.split(".")[0]].get("type", "jerk" if p.startswith("planner") else "")
    return sch.get(p, variant)


def _named(path) -> str:
    """What the error must mention: the dotted path, or for controller parameters the parameter's name."""
    if path[0] == "controller_params":
        return str(path[1])
    return _dotted(path)


def _mutations(kind: str, data: dict, rng: random.Random, per_class: int):
    """(class, mutated copy, the name the error must mention) for one file."""
    leaves = list(_leaves(data))
    numbers = [(p, v) for p, v in leaves if not isinstance(v, list)]
    vectors = [(p, v) for p, v in leaves if isinstance(v, list)]
    sch = SCENARIO if kind == "scenario" else AIRFRAME
    out = []

    def pick(items, n=per_class):
        return rng.sample(items, min(n, len(items)))

    def add(cls, path, value, named):
        d = copy.deepcopy(data)
        _put(d, path, value)
        out.append((cls, d, named))

    for p, _ in pick(leaves):
        add("wrong-type", p, rng.choice(["x", True, "1.0"]), _named(p))
    for p, _ in pick(numbers):
        add("nan-inf", p, rng.choice([math.nan, math.inf, -math.inf]), _named(p))
    for p, v in pick(vectors):
        i = rng.randrange(len(v))
        add("nan-inf", (*p, i), rng.choice([math.nan, math.inf]), _named(p))
    for p, _ in pick(leaves):
        add("nested-table", p, {"value": 1.0}, _named(p))
    for p, v in pick(vectors):
        add("string-for-vector", p, ", ".join(str(x) for x in v), _named(p))
    for p, v in pick(vectors):
        add("wrong-length", p, v[:-1] if rng.random() < 0.5 else [*v, 0.0], _named(p))
    bounded = [(p, v) for p, v in numbers if p[0] != "controller_params" and _spec(kind, data, p) is not None]
    lower = [(p, v) for p, v in bounded if _spec(kind, data, p).lo is not None and _spec(kind, data, p).lo >= 0]
    for p, _ in pick(lower):
        add("negative", p, -rng.choice([1e-3, 1.0, 1e6]), _named(p))
    upper = [(p, v) for p, v in bounded if _spec(kind, data, p).hi is not None]
    for p, _ in pick(upper):
        add("huge", p, rng.choice([_spec(kind, data, p).hi * 10 + 1, 1e300, 10**30]), _named(p))
    # unknown fields in a random table
    tables = [()] + [p for p, v in _tables(data)]
    for p in pick(tables):
        d = copy.deepcopy(data)
        _get(d, p)["bogus_field"] = 1.0
        out.append(("unknown-field", d, "bogus_field"))
    # delete a required field
    required = [p for p, v in _all(data) if _spec(kind, data, p) is not None and _spec(kind, data, p).required]
    for p in pick(required):
        d = copy.deepcopy(data)
        del _get(d, p[:-1])[p[-1]]
        out.append(("delete-required", d, _dotted(p)))
    assert sch is not None
    return out


def _tables(data, prefix=()):
    for k, v in data.items():
        if isinstance(v, dict) and k != "controller_params" and (*prefix, k) != ("controller_params",):
            yield (*prefix, k), v
            yield from _tables(v, (*prefix, k))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for i, x in enumerate(v):
                yield (*prefix, k, i), x
                yield from _tables(x, (*prefix, k, i))


def _all(data, prefix=()):
    for k, v in data.items():
        yield (*prefix, k), v
        if isinstance(v, dict):
            yield from _all(v, (*prefix, k))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for i, x in enumerate(v):
                yield from _all(x, (*prefix, k, i))


FILES = [("scenario", n) for n in SCENARIOS] + [("airframe", n) for n in AIRFRAMES]


@pytest.mark.parametrize("kind,name", FILES, ids=[f"{k}-{n}" for k, n in FILES])
def test_mutated_builtin_files_are_refused_naming_the_field(kind, name):
    data = _scenario(name) if kind == "scenario" else _airframe(name)
    rng = random.Random(f"{kind}:{name}")
    cases = _mutations(kind, data, rng, per_class=6)
    assert len(cases) >= 20
    counts: dict[str, int] = {}
    for cls, d, named in cases:
        refused(kind, d, named)
        counts[cls] = counts.get(cls, 0) + 1
    assert {"wrong-type", "nan-inf", "nested-table", "unknown-field", "delete-required"} <= set(counts)


@pytest.mark.parametrize("kind,name", FILES, ids=[f"{k}-{n}" for k, n in FILES])
def test_random_values_anywhere_give_a_config_error_or_a_valid_build(kind, name):
    """Any value in any field: a valid build or a one-line ConfigError, never another exception or a hang."""
    data = _scenario(name) if kind == "scenario" else _airframe(name)
    rng = random.Random(f"any:{kind}:{name}")
    pool = [0, -0.0, 1e-300, -1e300, 1e300, 2**70, -(2**70), 0.5, 7, [], [1.0], [[1.0]], {}, "", "é", False]
    leaves = [p for p, _ in _all(data)]
    for _ in range(40):
        d = copy.deepcopy(data)
        p = rng.choice(leaves)
        _put(d, p, copy.deepcopy(rng.choice(pool)))
        t0 = time.perf_counter()
        with deadline():
            try:
                _build(kind, d)
            except ConfigError as exc:
                assert "\n" not in str(exc), str(exc)
        assert time.perf_counter() - t0 < CASE_SECONDS


# --- the command line ------------------------------------------------------------------------------------------


def test_the_cli_refuses_bad_files_with_one_error_line(tmp_path, capsys):
    from rotorswarm.cli import main

    hover = (builtin_scenario_dir() / "hover.toml").read_text()
    bad = {
        "seed.toml": (hover.replace("duration_s = 5.0", "duration_s = 5.0\nseed = 1.5"), "seed"),
        "long.toml": (hover.replace("duration_s = 5.0", "duration_s = 1e12"), "duration_s"),
        "rates.toml": (hover + "\n[rates]\nphysics_hz = 1e8\n", "physics_hz"),
        "gain.toml": (hover + '\n[controller_params]\nkx = "x"\n', "controller_params.kx"),
        "latin1.toml": (None, "file"),
    }
    for name, (text, field) in bad.items():
        p = tmp_path / name
        if text is None:
            p.write_bytes("name = 'caf\xe9'\n".encode("latin-1"))
        else:
            p.write_text(text)
        with deadline(60.0):
            rc = main(["fly", str(p), "--quiet", "--no-plots"])
        out = capsys.readouterr()
        text_out = out.out + out.err
        assert rc == 2, text_out
        lines = [ln for ln in text_out.splitlines() if ln.strip()]
        assert lines[0].startswith("error:") and sum(ln.startswith("error:") for ln in lines) == 1, text_out
        assert field in " ".join(lines), text_out
    for value in ("inf", "1e12", "nan"):
        with deadline(60.0):
            rc = main(["fly", "hover", "--duration", value, "--quiet", "--no-plots"])
        out = capsys.readouterr().out
        assert rc == 2 and out.startswith("error:") and "duration" in out and len(out.strip().splitlines()) == 1, out


# --- the reference cannot drift --------------------------------------------------------------------------------


def test_the_committed_reference_is_the_schemas_rendering():
    doc = Path(__file__).resolve().parents[1] / "docs" / "scenario-reference.md"
    assert doc.read_text() == schema.render(), "run: python -m rotorswarm.schema > docs/scenario-reference.md"


def test_every_schema_default_is_the_librarys():
    """The schema's defaults for fields that a library dataclass also defaults agree with it."""
    from rotorswarm.config import Table
    from rotorswarm.control.planner import PlannerLimits, PlannerWeights
    from rotorswarm.sensing.imu import IMU, NOISE_FIELDS
    from rotorswarm.sim.assembly import SensingSpec

    d = SensingSpec()
    assert (
        SCENARIO.default("sensing.mocap.rate_hz") == d.mocap_hz and SCENARIO.default("sensing.imu.rate_hz") == d.imu_hz
    )
    for key, value in {
        "sensing.mocap.latency_s": d.latency_s,
        "sensing.mocap.position_noise_m": d.position_noise_m,
        "sensing.mocap.attitude_noise_deg": d.attitude_noise_deg,
        "sensing.velocity_cutoff_hz": d.velocity_cutoff_hz,
        "sensing.accel_cutoff_hz": d.accel_cutoff_hz,
        "sensing.attitude_filter.k_p": d.attitude_k_p,
        "sensing.attitude_filter.k_i": d.attitude_k_i,
        "planner.weights.jerk": PlannerWeights().jerk,
    }.items():
        assert SCENARIO.default(key) == value, key
    assert set(schema.IMU_NOISE) == set(NOISE_FIELDS)
    for k in NOISE_FIELDS:
        assert SCENARIO.default(f"sensing.imu.{k}") == IMU.__dataclass_fields__[k].default, k
    lim = PlannerLimits()
    for key, attr in [("jerk_m_s3", "jerk"), ("acceleration_m_s2", "acceleration"), ("velocity_m_s", "velocity")]:
        assert SCENARIO.default(f"planner.limits.{key}") == getattr(lim, attr).tolist()
    assert SCENARIO.default("planner.limits.position_max_m") == lim.position_max.tolist()
    assert SCENARIO.default("planner.limits.position_min_m") == lim.position_min.tolist()
    assert tuple(SCENARIO.default("planner.weights.path_stage")) == PlannerWeights().path_stage
    assert Table({}, "", None, SCENARIO).table("rates").number("physics_hz") == 1000.0
    from rotorswarm.mpc.limits import OBSTACLE_WEIGHTS

    assert SCENARIO.get("planner.input_weight", "obstacle").default == OBSTACLE_WEIGHTS["input_weight"]
    assert tuple(SCENARIO.get("planner.terminal_weight", "obstacle").default) == OBSTACLE_WEIGHTS["terminal_weight"]
