"""Every figure the CLI writes explains itself: a legend entry for each mark and colour, a colour bar where colour
encodes a value, units as units (µm, °), and on a terrain run the terrain under the paths (issue 15).

The figures are read as matplotlib objects before they are saved (each `*_figure` builder returns its figure);
no pixel is compared.
"""

from __future__ import annotations

import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.text import Text  # noqa: E402

from craterhaul.app import plots, review_plots  # noqa: E402
from craterhaul.profile import load_profile  # noqa: E402
from craterhaul.terrain import Terrain  # noqa: E402
from ground.review import FIGURES, review_log  # noqa: E402
from ground.review_synthetic import write_log  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RELIEF_LABEL = "relief over the mean plane (m)"
# Units as ASCII stand-ins: "um" for µm, "deg" for °, "psi" for ψ, "3 sigma" for ±3σ.
ASCII_UNITS = re.compile(r"(\bum\b|\bdeg\b|\bpsi\b|\bsigma\b)")


def _texts(figure) -> list[str]:
    figure.canvas.draw()  # colour bar labels and tick labels exist once drawn
    return [t.get_text() for t in figure.findobj(Text) if t.get_text()]


def _legend_labels(figure) -> list[str]:
    legends = [*figure.legends, *(a.get_legend() for a in figure.axes if a.get_legend() is not None)]
    return [t.get_text() for legend in legends for t in legend.get_texts()]


def _colour_bar_labels(figure) -> list[str]:
    """The labels of the colour bars of every image and filled contour in the figure."""
    mappables = [m for axis in figure.axes for m in (*axis.images, *axis.collections)
                 if getattr(m, "colorbar", None) is not None]
    return sorted({m.colorbar.ax.get_ylabel() for m in mappables})


def _assert_readable(figure) -> None:
    texts = _texts(figure)
    assert not [t for t in texts if ASCII_UNITS.search(t)], [t for t in texts if ASCII_UNITS.search(t)]
    for axis in figure.axes:
        for label in (axis.get_xlabel(), axis.get_ylabel()):
            assert not label or re.search(r"\(.+\)$", label), f"no unit in the axis label {label!r}"


def _crater_like_terrain() -> Terrain:
    """A 6 m x 14 m relief on a 20 deg mean slope with a cliff band across it (an obstacle) at y 5-6 m."""
    x, y = np.meshgrid(np.arange(0, 6.01, 0.1), np.arange(0, 14.01, 0.1))
    heights = 0.2 * np.sin(x) + np.clip(y - 5.0, 0.0, 1.0) * 1.5
    return Terrain(heights, 0.1, mean_slope_deg=20.0, source="test relief")


def _climb(steps: int = 50, robots: int = 3):
    times = np.linspace(0.0, 100.0, steps)
    payload = np.stack([2.0 + 0 * times, 1.5 + 0.08 * times, 0 * times], axis=1)
    positions = np.stack([payload + [-1.0 + i, 2.0, 0.0] for i in range(robots)], axis=1)
    return times, positions, payload, 0.01 * times


def _snapshots(terrain=None):
    from craterhaul.statics import node_positions_body

    times, positions, payload, phi = _climb()
    nodes = node_positions_body([60.0, 90.0, 120.0], 1.0)
    return plots.snapshots_figure(times, positions, payload, phi, nodes, 1.0, [2.0, 10.0, 0.0], "climb",
                                  terrain=terrain)


def test_snapshots_explain_the_robots_the_payload_disc_the_tether_and_the_goal():
    figure = _snapshots()
    assert _legend_labels(figure) == ["robot 0", "robot 1", "robot 2", "payload disc (radius 1 m)", "tether",
                                      "payload goal"]
    assert _colour_bar_labels(figure) == [] and not any(axis.images for axis in figure.axes)  # the plane: none
    _assert_readable(figure)
    plt.close(figure)


def test_snapshots_of_a_terrain_run_draw_the_relief_with_its_colour_bar_and_the_obstacles():
    terrain = _crater_like_terrain()
    assert terrain.obstacle_map.any()
    figure = _snapshots(terrain)
    labels = _legend_labels(figure)
    assert labels[-1] == "obstacle: slope > 35° or step > 0.3 m" and "payload goal" in labels
    panels = [axis for axis in figure.axes if axis.get_title().startswith("t = ")]
    assert len(panels) == 6 and all(len(axis.images) == 1 for axis in panels)
    assert _colour_bar_labels(figure) == [RELIEF_LABEL]
    _assert_readable(figure)
    plt.close(figure)


def test_the_writers_write_pngs(tmp_path):
    from craterhaul.statics import node_positions_body

    times, positions, payload, phi = _climb()
    nodes = node_positions_body([60.0, 90.0, 120.0], 1.0)
    plots.plot_snapshots(times, positions, payload, phi, nodes, 1.0, [2.0, 10.0, 0.0], "climb",
                         tmp_path / "snapshots.png", terrain=_crater_like_terrain())
    plots.plot_robot_heights(times, positions, payload, "climb", tmp_path / "robot_y.png", goal=[2.0, 10.0])
    for name in ("snapshots.png", "robot_y.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name


def test_robot_y_names_every_line_and_the_goal():
    times, positions, payload, _ = _climb()
    figure = plots.robot_heights_figure(times, positions, payload, "climb", goal=[2.0, 10.0])
    assert _legend_labels(figure) == ["robot 0", "robot 1", "robot 2", "payload", "payload goal"]
    assert figure.axes[0].get_xlabel() == "time (s)" and figure.axes[0].get_ylabel() == "y up the slope (m)"
    _assert_readable(figure)
    plt.close(figure)


@pytest.fixture(scope="module")
def crater_review(tmp_path_factory):
    """A synthetic log on the crater traverse's terrain, reviewed with the profile it carries."""
    path = tmp_path_factory.mktemp("crater") / "log.mcap"
    write_log(path, 400, profile=load_profile(ROOT / "mission_profiles" / "crater_wall_traverse.toml"))
    return review_log(path)


def test_the_review_writes_every_figure(crater_review, tmp_path):
    written = review_plots.plot_review(crater_review, tmp_path, "crater")
    assert set(written) == set(FIGURES)
    for name in written:
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG", name


def test_the_reviews_payload_path_lies_on_the_terrain_it_judged(crater_review):
    positions, payload = crater_review.matrix("truth_positions"), crater_review.matrix("truth_payload")
    figure = review_plots.payload_path_figure(positions, payload, "crater", crater_review.terrain_model,
                                              crater_review.profile.payload.goal)
    labels = _legend_labels(figure)
    assert labels == ["robot 0", "robot 1", "robot 2", "payload", "payload start", "payload end", "payload goal",
                      "obstacle: slope > 35° or step > 0.3 m"]
    assert len(figure.axes[0].images) == 1 and _colour_bar_labels(figure) == [RELIEF_LABEL]
    _assert_readable(figure)
    plt.close(figure)
    plane = review_plots.payload_path_figure(positions, payload, "plane")  # no terrain: nothing under the paths
    assert not plane.axes[0].images and "obstacle" not in " ".join(_legend_labels(plane))
    plt.close(plane)


def test_the_reviews_time_series_name_every_colour(crater_review):
    times = np.asarray(crater_review.truth_times)
    tensions = review_plots.tether_tensions_figure(times, crater_review.matrix("truth_tensions"), "crater")
    assert _legend_labels(tensions) == ["tether 0 (robot 0)", "tether 1 (robot 1)", "tether 2 (robot 2)"]
    estimator = review_plots.estimator_error_figure(crater_review, "crater")
    assert _legend_labels(estimator) == ["±3σ (the estimator's own)", "estimate - truth"] * 3  # a legend a row
    grips = review_plots.grip_timeline_figure(crater_review, times, "crater")
    assert _legend_labels(grips) == ["ENGAGED", "SLIPPING", "RELEASED"]
    for figure in (tensions, estimator, grips):
        _assert_readable(figure)
        plt.close(figure)


def test_the_grip_figure_writes_micrometres_and_degrees(tmp_path, monkeypatch, capsys):
    from craterhaul.app.cli import main
    from craterhaul.app.commands import grip

    figures = []

    def keep(*args, **kwargs):
        figures.append(original(*args, **kwargs))
        return figures[-1]

    original = grip.grip_figure
    monkeypatch.setattr(grip, "grip_figure", keep)
    assert main(["grip", "--out", str(tmp_path / "grip"), "--grid", "128", "--tips-um", "10", "50",
                 "--landings", "20"]) == 0
    capsys.readouterr()
    assert (tmp_path / "grip" / "fig3_grip.png").read_bytes()[:4] == b"\x89PNG"
    figure = figures[0]
    assert _colour_bar_labels(figure) == ["height (µm)"]
    labels = _legend_labels(figure)
    assert labels[:2] == ["section (along the load)", "window drawn on the right"]
    assert labels[2] == "surface" and labels[3].startswith("tip centre, r_s = 10 µm")
    assert labels[-1].startswith("grip point: ψ ≥ ψ_min = ") and labels[-1].endswith("°")
    _assert_readable(figure)
