"""The paper's figures of a climb: snapshots (Fig. 4 and 5) and every robot's y over time (Fig. 6).

Every figure explains itself: a legend entry for each mark and colour, a colour bar where colour is a value,
units as units. On a terrain run (a profile whose terrain is not the plane) the map figures draw the terrain
under the paths (`draw_terrain`: the relief over the mean plane as a colour image with its colour bar, the
obstacle cells hatched). Each figure is built by a `*_figure` function that returns it (tests read its
legends and colour bars) and written by the function without the suffix.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from craterhaul.output import save_figure  # noqa: E402

if TYPE_CHECKING:
    from craterhaul.terrain import Terrain

ROBOT_COLOURS = ["tab:red", "tab:green", "tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:pink",
                 "tab:olive", "tab:cyan", "tab:gray"]
RELIEF_COLOURS = "gist_earth"
OBSTACLE_COLOUR = "tab:red"


def robot_colour(index: int) -> str:
    return ROBOT_COLOURS[index % len(ROBOT_COLOURS)]


def robot_handles(count: int, marker: str = "o") -> list[Line2D]:
    """Legend entries for the robots' colours."""
    if marker:
        return [Line2D([], [], ls="", marker=marker, ms=8, color=robot_colour(i), mec="k", label=f"robot {i}")
                for i in range(count)]
    return [Line2D([], [], color=robot_colour(i), label=f"robot {i}") for i in range(count)]


def is_terrain_run(terrain: Terrain | None) -> bool:
    """Whether a figure should draw this terrain: a relief that is not the plane (d = 0 everywhere)."""
    return terrain is not None and bool(np.nanmax(np.abs(terrain.heights)) > 0)


def draw_terrain(axis, terrain: Terrain, norm=None):
    """The relief d (m over the mean plane) as a colour image under the paths, obstacle cells hatched.

    Returns (the image, for a colour bar; the obstacles' legend entry)."""
    x_min, x_max, y_min, y_max = terrain.extent
    half = terrain.cell_size_m / 2
    extent = (x_min - half, x_max + half, y_min - half, y_max + half)
    image = axis.imshow(terrain.heights, origin="lower", extent=extent, cmap=RELIEF_COLOURS, norm=norm,
                        interpolation="nearest", zorder=0)
    obstacle = terrain.obstacle_map.astype(float)
    if obstacle.any():
        x_nodes, y_nodes = terrain.node_coordinates()
        axis.contourf(x_nodes, y_nodes, obstacle, levels=[0.5, 1.5], colors="none", hatches=["////"], zorder=1)
        axis.contour(x_nodes, y_nodes, obstacle, levels=[0.5], colors=OBSTACLE_COLOUR, linewidths=0.6, zorder=1)
    handle = Patch(facecolor="none", edgecolor="k", hatch="////",
                   label=f"obstacle: slope > {terrain.slope_limit_deg:g}° or step > {terrain.max_step_m:g} m")
    return image, handle


def relief_colour_bar(figure, image, axes) -> None:
    figure.colorbar(image, ax=axes, label="relief over the mean plane (m)", shrink=0.85)


def snapshots_figure(times, robot_positions, payload_positions, payload_phi, nodes, radius: float, goal,
                     title: str, count: int = 6, terrain: Terrain | None = None):
    """Snapshots of the team on the slope, as in the paper's Fig. 4 and 5 (the caller saves and closes it)."""
    robot_positions, payload_positions = np.asarray(robot_positions), np.asarray(payload_positions)
    picks = np.linspace(0, len(times) - 1, count).astype(int)
    figure, axes = plt.subplots(1, count, figsize=(2.6 * count, 4.8), sharey=True, squeeze=False)
    axes = axes[0]
    angle = np.linspace(0, 2 * np.pi, 90)
    y_low = min(robot_positions[:, :, 1].min(), payload_positions[:, 1].min()) - radius - 0.3
    y_high = max(robot_positions[:, :, 1].max(), payload_positions[:, 1].max(), goal[1]) + radius + 0.3
    x_mid = float(np.mean(payload_positions[:, 0]))
    drawn = is_terrain_run(terrain)
    norm = matplotlib.colors.Normalize(*np.nanpercentile(terrain.heights, [0, 100])) if drawn else None
    image = obstacle = None
    for axis, k in zip(axes, picks, strict=True):
        if drawn:
            image, obstacle = draw_terrain(axis, terrain, norm)
        centre, phi = payload_positions[k], payload_phi[k]
        axis.fill(centre[0] + radius * np.cos(angle), centre[1] + radius * np.sin(angle), color="0.8", ec="0.3",
                  alpha=0.85, zorder=2)
        rotation = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
        for i, node in enumerate(nodes):
            attach = centre[:2] + rotation @ node
            robot = robot_positions[k, i]
            axis.plot([attach[0], robot[0]], [attach[1], robot[1]], color="0.2", lw=0.8, zorder=3)
            axis.plot(robot[0], robot[1], "o", ms=9, color=robot_colour(i), mec="k", zorder=4)
        axis.plot(goal[0], goal[1], "k+", ms=10, mew=1.5, zorder=5)
        axis.set_title(f"t = {times[k]:.0f} s", fontsize=9)
        axis.set_aspect("equal")
        axis.set_xlim(x_mid - 2.6, x_mid + 2.6)
        axis.set_ylim(y_low, y_high)
        axis.set_xlabel("x across the slope (m)", fontsize=8)
    axes[0].set_ylabel("y up the slope (m)")
    handles = [*robot_handles(len(nodes)),
               Patch(facecolor="0.8", edgecolor="0.3", label=f"payload disc (radius {radius:g} m)"),
               Line2D([], [], color="0.2", lw=0.8, label="tether"),
               Line2D([], [], ls="", marker="+", ms=10, mew=1.5, color="k", label="payload goal")]
    if obstacle is not None:
        handles.append(obstacle)
    figure.legend(handles=handles, loc="lower center", ncol=min(len(handles), 7), fontsize=8, frameon=False)
    figure.subplots_adjust(bottom=0.16)
    if image is not None:
        relief_colour_bar(figure, image, list(axes))
    figure.suptitle(title)
    return figure


def plot_snapshots(times, robot_positions, payload_positions, payload_phi, nodes, radius: float, goal,
                   title: str, path: str | Path, count: int = 6, terrain: Terrain | None = None) -> None:
    """Write `snapshots_figure` as a PNG."""
    figure = snapshots_figure(times, robot_positions, payload_positions, payload_phi, nodes, radius, goal, title,
                              count, terrain)
    save_figure(figure, path)
    plt.close(figure)


def robot_heights_figure(times, robot_positions, payload_positions, title: str, goal=None):
    """Every robot's y position over time (the paper's Fig. 6), with the payload's (and its goal's)."""
    robot_positions = np.asarray(robot_positions)
    figure, axis = plt.subplots(figsize=(8, 4))
    for i in range(robot_positions.shape[1]):
        axis.plot(times, robot_positions[:, i, 1], color=robot_colour(i), label=f"robot {i}")
    axis.plot(times, np.asarray(payload_positions)[:, 1], color="k", ls="--", label="payload")
    if goal is not None:
        axis.axhline(goal[1], color="k", ls=":", lw=0.8, label="payload goal")
    axis.set_xlabel("time (s)")
    axis.set_ylabel("y up the slope (m)")
    axis.set_title(title)
    axis.grid(alpha=0.3)
    axis.legend(loc="best", fontsize=8)
    return figure


def plot_robot_heights(times, robot_positions, payload_positions, title: str, path: str | Path,
                       goal=None) -> None:
    """Write `robot_heights_figure` as a PNG."""
    figure = robot_heights_figure(times, robot_positions, payload_positions, title, goal)
    save_figure(figure, path)
    plt.close(figure)
