"""Figures of a run (sim/plots.py) and the metrics and tables they go with (sim/metrics.py, cli/render.py)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pytest
from PIL import Image

from rotorswarm.formation.shapes import Circle
from rotorswarm.mpc.obstacles import Box, Cylinder, ObstacleMap
from rotorswarm.sim import plots
from rotorswarm.sim.metrics import summarize
from rotorswarm.sim.runner import SimResult

G = 9.81


def _result(position: np.ndarray, tilt_deg: np.ndarray | None = None, target=(0.0, 0.0, 1.0), dt=0.01) -> SimResult:
    """A logged run of the vehicles at ``position`` (T, N, 3) hovering at ``target``."""
    T, n, _ = position.shape
    t = dt * np.arange(T)
    tilt = np.zeros((T, n)) if tilt_deg is None else np.deg2rad(np.broadcast_to(tilt_deg[:, None], (T, n)))
    euler = np.zeros((T, n, 3))
    euler[..., 0] = tilt
    ref = np.broadcast_to(np.asarray(target, float), (T, n, 3)).copy()
    log = {
        "t": t,
        "position": position,
        "ref_position": ref,
        "target_position": ref.copy(),
        "euler": euler,
        "tilt": tilt,
        "rotor_cmd": 400.0 + 10 * np.sin(t[:, None, None] + np.arange(4)) * np.ones((T, n, 4)),
    }
    info = {
        "controller": "geotrack",
        "total_commands": T,
        "saturated_commands": 0,
        "nonfinite_commands": 0,
        "sim_time_s": float(t[-1]),
        "wall_time_s": 1.0,
        "realtime_factor": float(t[-1]),
        "interrupted": False,
    }
    return SimResult(log, info, [0.0])


@pytest.fixture
def hover() -> SimResult:
    """A hover at 1 m with a 1 cm wobble in z."""
    t = 0.01 * np.arange(300)
    p = np.zeros((len(t), 1, 3))
    p[:, 0, 0] = 0.3 * np.sin(t)
    p[:, 0, 1] = 0.2 * np.cos(t)
    p[:, 0, 2] = 1.0 + 0.01 * np.sin(5 * t)
    return _result(p)


OBSTACLES = ObstacleMap(boxes=(Box((0.5, 0.0), (0.4, 0.4), 1.5),), cylinders=(Cylinder((-0.5, 0.5), 0.1, 2.0),))


def _figures(monkeypatch) -> list:
    """Collect the figures the plot functions make instead of closing them."""
    figs: list = []
    monkeypatch.setattr(plots.plt, "close", lambda fig: figs.append(fig))
    return figs


def test_each_format_is_written(hover, tmp_path):
    paths = plots.plot_run(hover, tmp_path, "hover", formats=("png", "pdf", "svg"))
    for stem in ("position", "path3d", "attitude"):
        for fmt in ("png", "pdf", "svg"):
            assert (tmp_path / f"{stem}.{fmt}").stat().st_size > 1000
    assert paths["plot_axes"] == tmp_path / "position.png" and paths["plot_3d_svg"] == tmp_path / "path3d.svg"
    assert len(paths) == 9
    with Image.open(tmp_path / "position.png") as im:
        assert im.info["dpi"][0] >= 150 - 1e-6
    with pytest.raises(ValueError, match="png, pdf, svg"):
        plots.plot_run(hover, tmp_path, formats=("jpeg",))


def test_3d_axes_are_equal_and_a_wobble_does_not_fill_the_height(hover, tmp_path, monkeypatch):
    figs = _figures(monkeypatch)
    plots.plot_path3d(hover, tmp_path / "p.png")
    ax = figs[0].axes[0]
    spans = np.array([np.ptp(ax.get_xlim3d()), np.ptp(ax.get_ylim3d()), np.ptp(ax.get_zlim3d())])
    aspect = np.asarray(ax.get_box_aspect(), float)
    np.testing.assert_allclose(aspect / aspect[0], spans / spans[0], rtol=1e-6)
    assert spans[2] >= plots.MIN_SPAN_M  # a 1 cm wobble in z is drawn on at least a metre
    for name in ("x", "y", "z"):
        assert getattr(ax, f"get_{name}label")().endswith("[m]")


def test_rotor_plot_has_a_legend_and_every_axis_a_label(hover, tmp_path, monkeypatch):
    figs = _figures(monkeypatch)
    plots.plot_run(hover, tmp_path, obstacles=OBSTACLES, shape=Circle((0.0, 0.0, 1.0), 1.0))
    assert len(figs) == 4  # position, 3D, attitude, top view
    for fig in figs:
        for ax in fig.axes:
            assert ax.get_ylabel(), fig
            if ax.name == "3d":
                assert ax.get_xlabel() and ax.get_zlabel()
        assert fig.axes[-1].get_xlabel()
    angle_ax, rotor_ax = figs[2].axes
    labels = [t.get_text() for t in rotor_ax.get_legend().get_texts()]
    assert labels == ["rotor 1", "rotor 2", "rotor 3", "rotor 4"]
    assert "tilt" in [t.get_text() for t in angle_ax.get_legend().get_texts()]
    assert "[" in rotor_ax.get_ylabel() and "[" in angle_ax.get_ylabel()


def test_obstacles_and_the_shape_are_drawn(hover, tmp_path, monkeypatch):
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    figs = _figures(monkeypatch)
    plots.plot_path3d(hover, tmp_path / "p.png", obstacles=OBSTACLES, shape=Circle((0.0, 0.0, 1.0), 1.0))
    plots.plot_top(hover, tmp_path / "t.png", obstacles=OBSTACLES, shape=Circle((0.0, 0.0, 1.0), 1.0))
    ax3, top = figs[0].axes[0], figs[1].axes[0]
    assert any(isinstance(c, Poly3DCollection) for c in ax3.collections)
    assert ax3.get_zlim3d()[1] >= 2.0  # the cylinder's top is inside the axes
    assert len(top.patches) >= 2  # box, cylinder (the circle is a closed curve: a dotted line)
    legend = [t.get_text() for t in top.get_legend().get_texts()]
    assert "obstacle" in legend and "shape at the end" in legend


def test_a_formation_gets_one_line_per_vehicle(tmp_path, monkeypatch):
    t = 0.01 * np.arange(200)
    a = np.arange(3) * 2 * np.pi / 3
    p = np.stack([np.cos(a + 0 * t[:, None]), np.sin(a + 0 * t[:, None]), np.ones((len(t), 3))], axis=-1)
    figs = _figures(monkeypatch)
    paths = plots.plot_run(_result(p), tmp_path, shape=Circle((0.0, 0.0, 1.0), 1.0))
    assert "plot_top" in paths
    ax3 = figs[1].axes[0]
    assert [ln.get_label() for ln in ax3.get_lines() if ln.get_label().startswith("UAV")] == ["UAV 1", "UAV 2", "UAV 3"]


def test_a_falling_vehicle_is_lost_with_the_time():
    t = 0.01 * np.arange(300)
    p = np.zeros((len(t), 1, 3))
    p[:, 0, 2] = 10.0 - 0.5 * G * t**2  # dropped from the 10 m target: below the ground at 1.43 s
    m = summarize(_result(p, target=(0.0, 0.0, 10.0)), settle_s=1.0)
    assert m["lost"] is True
    # 5 m from the target (LOST_DISTANCE_M) at sqrt(2 * 5 / g) = 1.01 s, and never back
    assert m["lost_at_s"] == pytest.approx(np.sqrt(10 / G), abs=0.02)
    steady = summarize(_result(np.full((300, 1, 3), [0.0, 0.0, 1.0])))
    assert steady["lost"] is False and steady["lost_at_s"] is None


def test_a_flip_reports_its_whole_flight_tilt_apart_from_the_settled_one():
    from rotorswarm.sim.fly import fly_scenario
    from rotorswarm.sim.scenario import load_scenario

    m = fly_scenario(load_scenario("flip")).metrics
    assert m["max_tilt_deg"] > 150.0  # the 170° start
    assert m["settled_max_tilt_deg"] < 10.0  # after settle_s = 4 s
    assert m["max_error_m"] >= m["settled_max_error_m"]
    assert m["lost"] is False


def test_the_flight_table_has_units_precision_and_the_lost_flag():
    from rich.console import Console

    from rotorswarm.cli.render import metrics_table

    row = {
        "scenario": "flip",
        "controller": "geotrack",
        "rmse_m": 133.92123456,
        "max_error_m": 16.0,
        "max_tilt_deg": 170.00001,
        "settled_max_tilt_deg": 0.2345,
        "realtime_factor": 12.3456,
        "lost": True,
        "lost_at_s": 1.0123,
    }
    console = Console(width=250, record=True)
    console.print(metrics_table([row], "rotorswarm fly flip"))
    text = console.export_text()
    for s in ("RMSE [cm]", "max tilt [deg]", "settled max tilt [deg]", "13392.12", "170.0", "0.2", "12.3"):
        assert s in text, s
    assert "LOST at 1.0 s" in text
    assert "133.921" not in text and "12.3456" not in text


def test_formation_rows_give_one_value_per_cell():
    from rotorswarm.experiments.formations import rows

    m = {
        "cases": {
            "circle-6": {
                "converged": True,
                "time_s": 6.6000000000000005,
                "shape_error_m": 0.022,
                "balance_error": 0.013,
                "min_separation_m": 1.0,
                "arrival_spread_s": None,
            }
        }
    }
    out = rows(m)
    assert [r[1] for r in out][:2] == ["converged", "converged at"]
    assert out[1][2] == "6.6 s" and out[2][2] == "2.2 cm" and out[-1][2] == "—"
    assert all(";" not in r[2] for r in out)


def teardown_module() -> None:
    plt.close("all")
