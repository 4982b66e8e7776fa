"""The results folder: Parquet and MCAP read back with their own libraries, a self-contained scenario.json,
refusing a non-empty folder, overwriting it, and what an interruption or a crash while writing leaves."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader

import rotorswarm
from rotorswarm.errors import ConfigError
from rotorswarm.formation.shapes import Circle
from rotorswarm.geometry import euler_to_rotation
from rotorswarm.mpc.obstacles import Box, Cylinder, ObstacleMap
from rotorswarm.sim import results
from rotorswarm.sim.fly import fly_scenario
from rotorswarm.sim.results import (
    COMPLETE,
    FOXGLOVE_SCHEMAS,
    UNITS,
    airframe_table,
    scenario_from_results,
    timeseries_columns,
    write_mcap,
    write_results,
)
from rotorswarm.sim.runner import SimResult
from rotorswarm.sim.scenario import build_simulation, load_scenario
from rotorswarm.vehicle.airframe import airframe_from_table, list_airframes, load_airframe


def _hover(duration: float = 1.0):
    sc = load_scenario("hover")
    sc.duration = duration
    return sc


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    out = tmp_path_factory.mktemp("res") / "hover"
    return fly_scenario(_hover(1.0), out, plots=False, csv=True), out


def _metrics(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())


def test_parquet_reads_back_with_units_and_the_logged_values(flown):
    f, out = flown
    table = pq.read_table(out / "timeseries.parquet")
    names, data = timeseries_columns(f.result)
    assert table.column_names == names and table.num_rows == len(f.result.t) > 50
    np.testing.assert_array_equal(np.column_stack([table[c].to_numpy() for c in names]), data)
    unit = {c: table.schema.field(c).metadata[b"unit"].decode() for c in names}
    assert unit["t"] == "s" and unit["position_x"] == "m" and unit["velocity_z"] == "m/s"
    assert unit["euler_roll"] == unit["tilt"] == "rad" and unit["angular_velocity_x"] == "rad/s"
    assert unit["thrust_cmd"] == "N" and unit["torque_cmd_x"] == "N m" and unit["rotor_speed_0"] == "rad/s"
    assert unit["wrench_sent_0"] == "N" and unit["wrench_sent_3"] == "N m"
    assert all(table.schema.field(c).metadata[b"description"] for c in names if not c.startswith("ctrl_"))
    assert set(UNITS) <= set(f.result.log)
    meta = json.loads(table.schema.metadata[b"rotorswarm"])
    assert meta["version"] == rotorswarm.__version__ and meta["vehicles"] == 1
    assert meta["info"]["sim_time_s"] == f.result.info["sim_time_s"] and meta["scenario"] == "hover"
    # CSV only on request, the same columns
    head = (out / "timeseries.csv").read_text().splitlines()
    assert head[0].split(",") == names and len(head) == len(f.result.t) + 1


def test_mcap_reads_back_with_foxglove_schemas_and_one_pose_per_sample(flown):
    f, out = flown
    with open(out / "run.mcap", "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        schemas = {s.id: s for s in summary.schemas.values()}
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == {"/tf", "/poses"}  # no obstacles, no shape: no /scene
        for c in channels.values():
            s = schemas[c.schema_id]
            assert c.message_encoding == "json" and s.encoding == "jsonschema"
            assert json.loads(s.data) == FOXGLOVE_SCHEMAS[s.name]
        assert schemas[channels["/tf"].schema_id].name == "foxglove.FrameTransform"
        assert schemas[channels["/poses"].schema_id].name == "foxglove.PosesInFrame"
        counts = {topic: summary.statistics.channel_message_counts[c.id] for topic, c in channels.items()}
        assert counts == {"/tf": len(f.result.t), "/poses": len(f.result.t)}
        msgs = [(ch.topic, m.log_time, json.loads(m.data)) for _, ch, m in reader.iter_messages()]
    tf = [m for topic, _, m in msgs if topic == "/tf"]
    props = FOXGLOVE_SCHEMAS["foxglove.FrameTransform"]["properties"]
    assert all(set(m) == set(props) for m in tf)
    assert {(m["parent_frame_id"], m["child_frame_id"]) for m in tf} == {("world", "uav0")}
    k = len(tf) // 2
    assert tf[k]["translation"] == dict(zip("xyz", f.result.log["position"][k, 0].tolist(), strict=True))
    t_ns = [t for topic, t, _ in msgs if topic == "/poses"]
    assert t_ns == np.round(f.result.t * 1e9).astype(int).tolist()


def _fake_result(n: int, samples: int) -> SimResult:
    rng = np.random.default_rng(1)
    t = np.arange(samples) * 0.01
    log = {
        "t": t,
        "position": rng.normal(size=(samples, n, 3)),
        "euler": rng.uniform(-1.0, 1.0, size=(samples, n, 3)),
        "tilt": rng.uniform(0.0, 1.0, size=(samples, n)),
    }
    return SimResult(log, {"interrupted": False, "sim_time_s": float(t[-1])}, [0.0])


def test_mcap_of_a_formation_holds_every_vehicle_the_shape_and_the_obstacles(tmp_path):
    res = _fake_result(3, 20)
    obstacles = ObstacleMap((Box((1.0, 2.0), (0.5, 0.4), 1.5),), (Cylinder((-1.0, 0.0), 0.2, 2.0),))
    counts = write_mcap(res, tmp_path / "run.mcap", obstacles, Circle((0.0, 0.0), 1.5), altitude=1.2)
    assert counts == {"/tf": 60, "/poses": 20, "/scene": 1}
    with open(tmp_path / "run.mcap", "rb") as fh:
        msgs = [(s.name, ch.topic, json.loads(m.data)) for s, ch, m in make_reader(fh).iter_messages()]
    tf = [m for _, topic, m in msgs if topic == "/tf"]
    assert [m["child_frame_id"] for m in tf[:3]] == ["uav0", "uav1", "uav2"]
    # the quaternion is the logged attitude
    q = tf[4]["rotation"]
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    np.testing.assert_allclose(R, euler_to_rotation(*res.log["euler"][1, 1]), atol=1e-12)
    poses = [m for _, topic, m in msgs if topic == "/poses"]
    assert len(poses[0]["poses"]) == 3 and poses[0]["frame_id"] == "world"
    (name, _, scene), *_ = [m for m in msgs if m[1] == "/scene"]
    assert name == "foxglove.SceneUpdate"
    ents = {e["id"]: e for e in scene["entities"]}
    assert set(ents) == {"box0", "cylinder0", "shape"}
    entity_fields = set(FOXGLOVE_SCHEMAS["foxglove.SceneUpdate"]["properties"]["entities"]["items"]["properties"])
    assert all(set(e) == entity_fields for e in ents.values())
    cube = ents["box0"]["cubes"][0]
    assert cube["size"] == {"x": 0.5, "y": 0.4, "z": 1.5} and cube["pose"]["position"]["z"] == 0.75
    assert ents["cylinder0"]["cylinders"][0]["size"]["x"] == pytest.approx(0.4)
    line = ents["shape"]["lines"][0]
    pts = np.array([[p["x"], p["y"], p["z"]] for p in line["points"]])
    assert line["type"] == 0 and np.allclose(pts[0], pts[-1]) and np.allclose(pts[:, 2], 1.2)
    np.testing.assert_allclose(np.linalg.norm(pts[:, :2], axis=1), 1.5)


def test_a_non_empty_out_is_refused_before_flying_and_overwrite_replaces_it(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "stale.png").write_bytes(b"old")
    flew = []
    with pytest.raises(ConfigError) as err:
        fly_scenario(_hover(0.5), out, plots=False, progress=flew.append)
    assert err.value.field == "out" and str(out) in str(err.value) and not flew
    assert sorted(p.name for p in out.iterdir()) == ["stale.png"]
    with pytest.raises(ConfigError):  # the writer refuses it too
        write_results(_fake_result(1, 3), {}, {}, out, plots=False)
    f = fly_scenario(_hover(0.5), out, plots=False, overwrite=True)
    names = sorted(p.name for p in out.iterdir())
    assert "stale.png" not in names and COMPLETE in names and f.paths["complete"] == out / COMPLETE
    assert names == sorted(_metrics(out)["files"])
    assert _metrics(out)["complete"] is True and _metrics(out)["interrupted"] is False
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no partial or old sibling left
    with pytest.raises(ConfigError) as err:  # an unknown plot format, also before flying
        fly_scenario(_hover(0.5), tmp_path / "fmt", formats=("bmp",), progress=flew.append)
    assert err.value.field == "formats" and not flew and not (tmp_path / "fmt").exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    fly_scenario(_hover(0.5), empty, plots=False)  # an empty folder is fine
    assert (empty / COMPLETE).exists()


def test_a_run_stopped_by_ctrl_c_in_progress_keeps_its_data_marked_interrupted(tmp_path):
    def stop(t):
        raise KeyboardInterrupt

    f = fly_scenario(_hover(30.0), tmp_path / "r", plots=False, progress=stop)
    assert f.interrupted and f.result.info["sim_time_s"] < 30.0
    m = _metrics(tmp_path / "r")
    assert m["interrupted"] is True and m["interrupted_during"] == "run" and m["complete"] is True
    assert json.loads((tmp_path / "r" / COMPLETE).read_text()) == {"interrupted": True}
    table = pq.read_table(tmp_path / "r" / "timeseries.parquet")
    assert table.num_rows == len(f.result.t) > 0
    np.testing.assert_array_equal(table["position_z"].to_numpy(), f.result.log["position"][:, 0, 2])


def test_a_run_stopped_by_a_hook_keeps_its_data_marked_interrupted(tmp_path):
    sc = _hover(3.0)
    sim = build_simulation(sc)

    def hook(t):
        if t >= 0.5:
            raise KeyboardInterrupt

    sim.before_control.append(hook)
    res = sim.run(sc.duration)
    assert res.info["interrupted"] and res.t[-1] == pytest.approx(0.49)
    write_results(res, {"interrupted": True}, results.scenario_table(sc), tmp_path / "r", plots=False)
    m = _metrics(tmp_path / "r")
    assert m["interrupted"] is True and m["complete"] is True and m["info"]["sim_time_s"] == pytest.approx(0.5)
    assert pq.read_table(tmp_path / "r" / "timeseries.parquet").num_rows == len(res.t) == 50


def test_ctrl_c_while_plotting_finishes_the_folder_marked_and_raises(tmp_path, monkeypatch):
    import rotorswarm.sim.plots as plots

    def half_plots(result, out, title="", **kw):
        (out / "position.png").write_bytes(b"png")
        raise KeyboardInterrupt

    monkeypatch.setattr(plots, "plot_run", half_plots)
    res = _fake_result(1, 10)
    with pytest.raises(KeyboardInterrupt):
        write_results(res, {"interrupted": False}, {}, tmp_path / "r", plots=True)
    m = _metrics(tmp_path / "r")
    assert m["interrupted"] is True and m["interrupted_during"] == "plots" and m["complete"] is True
    assert {"timeseries.parquet", "run.mcap", "position.png", COMPLETE} <= set(m["files"])
    assert (tmp_path / "r" / COMPLETE).exists()


def test_a_crash_while_writing_leaves_no_marker_and_no_half_folder_in_place(tmp_path, monkeypatch):
    def crash(*args, **kwargs):
        raise RuntimeError("killed")

    monkeypatch.setattr(results, "write_mcap", crash)  # after timeseries.parquet and scenario.json are written
    out = tmp_path / "new"
    with pytest.raises(RuntimeError, match="killed") as err:
        write_results(_fake_result(1, 10), {}, {}, out, plots=False)
    assert not out.exists()
    (partial,) = tmp_path.glob(".new.partial-*")
    assert "timeseries.parquet" in os.listdir(partial) and not (partial / COMPLETE).exists()
    assert not (partial / "metrics.json").exists() and str(partial) in "".join(err.value.__notes__)
    # overwriting: the old folder stays whole until the new one is
    old = tmp_path / "old"
    old.mkdir()
    (old / "metrics.json").write_text("{}")
    with pytest.raises(RuntimeError):
        write_results(_fake_result(1, 10), {}, {}, old, plots=False, overwrite=True)
    assert os.listdir(old) == ["metrics.json"]


def test_airframe_tables_read_back_to_the_same_airframes():
    import warnings

    for name in list_airframes():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            af = load_airframe(name)
            back = airframe_from_table(json.loads(json.dumps(airframe_table(af))))
        for field in ("name", "mass", "rotors", "motor", "drag_quadratic", "propeller", "description"):
            assert getattr(back, field) == getattr(af, field), (name, field)
        np.testing.assert_array_equal(back.inertia, af.inertia)
        np.testing.assert_array_equal(back.drag_linear, af.drag_linear)


def test_scenario_json_is_self_contained_and_flies_the_same_first_second(tmp_path):
    sc = load_scenario("circle")
    sc.duration = 1.0
    f = fly_scenario(sc, tmp_path / "r", plots=False, mcap=False)
    assert not (tmp_path / "r" / "run.mcap").exists()
    table = json.loads((tmp_path / "r" / "scenario.json").read_text())
    assert isinstance(table["airframe"], dict) and table["airframe"]["mass_kg"] == sc.airframe.mass
    again = scenario_from_results(tmp_path / "r")
    assert again.table == table and again.controller == sc.controller
    res = build_simulation(again).run(1.0)
    np.testing.assert_allclose(res.log["position"], f.result.log["position"], rtol=0, atol=1e-12)
    # the airframe is really read from the file: a heavier one sags
    table["airframe"]["mass_kg"] *= 1.3
    heavier = build_simulation(scenario_from_results(table)).run(1.0)
    assert np.abs(heavier.log["position"] - f.result.log["position"]).max() > 1e-3


def test_sigterm_during_fly_keeps_the_results_marked_interrupted(tmp_path):
    out = tmp_path / "r"
    script = textwrap.dedent(
        f"""
        import sys
        import rotorswarm.sim.fly as fly
        orig = fly.fly_scenario
        def wrapped(sc, out, plots, progress=None, **kw):
            def p(t):
                print("flying", flush=True)
                progress(t)
            return orig(sc, out, plots, progress=p, **kw)
        fly.fly_scenario = wrapped
        from rotorswarm.cli import main
        sys.exit(main(["fly", "hover", "--duration", "600", "--out", {str(out)!r}, "--no-plots", "--quiet"]))
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "flying"
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
    finally:
        proc.kill()
    m = _metrics(out)
    assert m["interrupted"] is True and m["complete"] is True and (out / COMPLETE).exists()
    assert pq.read_table(out / "timeseries.parquet").num_rows > 0
    assert proc.returncode == 130  # an interrupted flight is not a success


def test_ctrl_c_while_the_data_is_written_is_held_until_it_is(tmp_path, monkeypatch):
    write_csv = results.write_csv

    def csv_then_ctrl_c(*args):
        write_csv(*args)
        os.kill(os.getpid(), signal.SIGINT)  # held: the MCAP after it is still written

    monkeypatch.setattr(results, "write_csv", csv_then_ctrl_c)
    # Python's own Ctrl-C handler, even if this process inherited SIGINT ignored (started in the background).
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    request_restore = old
    with pytest.raises(KeyboardInterrupt):
        write_results(_fake_result(2, 10), {}, {}, tmp_path / "r", plots=True, csv=True)
    m = _metrics(tmp_path / "r")
    assert m["interrupted"] is True and m["interrupted_during"] == "writing" and m["complete"] is True
    assert sorted(m["files"]) == sorted(os.listdir(tmp_path / "r"))
    assert "run.mcap" in m["files"] and not any(f.endswith(".png") for f in m["files"])  # plots skipped
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    signal.signal(signal.SIGINT, request_restore)


def test_a_run_stopped_before_its_first_sample_still_leaves_a_marked_folder(tmp_path, monkeypatch):
    import rotorswarm.sim.fly as fly

    def stop_at_once(sc, seed=None):
        sim = build_simulation(sc, seed)
        sim.before_control.append(lambda t: (_ for _ in ()).throw(KeyboardInterrupt()))
        return sim

    monkeypatch.setattr(fly, "build_simulation", stop_at_once)
    f = fly_scenario(_hover(2.0), tmp_path / "r")
    assert f.interrupted and len(f.result.t) == 0
    m = _metrics(tmp_path / "r")
    assert m["interrupted"] is True and m["complete"] is True and m["scenario"] == "hover"
    assert pq.read_table(tmp_path / "r" / "timeseries.parquet").num_rows == 0


def test_the_cli_checks_every_results_folder_before_anything_flies(tmp_path, capsys):
    from rotorswarm.cli import main

    (tmp_path / "r" / "pid").mkdir(parents=True)
    (tmp_path / "r" / "pid" / "old.png").write_bytes(b"x")
    argv = ["fly", "hover", "--duration", "0.3", "--controller", "geotrack", "--controller", "pid", "--quiet"]
    assert main([*argv, "--out", str(tmp_path / "r"), "--no-plots"]) == 2
    assert "is not empty" in capsys.readouterr().out
    assert not (tmp_path / "r" / "geotrack").exists()  # refused before the first controller flew
    assert main([*argv, "--out", str(tmp_path / "r"), "--overwrite", "--format", "svg"]) == 0
    assert not (tmp_path / "r" / "pid" / "old.png").exists()  # replaced, not mixed
    assert list((tmp_path / "r" / "pid").glob("*.svg")) and (tmp_path / "r" / "geotrack" / COMPLETE).exists()


def test_a_formation_scenario_json_is_self_contained_too(tmp_path):
    from rotorswarm.sim.scenario import scenario_from_table

    table = {
        "name": "three-on-a-circle",
        "airframe": "hexarotor",
        "duration_s": 1.0,
        "seed": 2,
        "formation": {"shape": {"type": "circle", "center": [0.0, 0.0], "radius": 1.0}, "agents": 3},
    }
    flown = fly_scenario(scenario_from_table(table), tmp_path / "r", plots=False)
    saved = json.loads((tmp_path / "r" / "scenario.json").read_text())
    assert isinstance(saved["airframe"], dict)  # by value, not by name
    again = scenario_from_results(tmp_path / "r")
    assert again.formation is not None and again.airframe.mass == flown.scenario.airframe.mass
    np.testing.assert_array_equal(again.airframe.inertia, flown.scenario.airframe.inertia)
    res = build_simulation(again).run(1.0)
    np.testing.assert_allclose(res.log["position"], flown.result.log["position"], rtol=0, atol=1e-12)
