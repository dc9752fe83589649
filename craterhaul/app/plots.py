"""The paper's figures of a climb: snapshots (Fig. 4 and 5) and every robot's y over time (Fig. 6)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from craterhaul.output import save_figure  # noqa: E402

ROBOT_COLOURS = ["tab:red", "tab:green", "tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:pink",
                 "tab:olive", "tab:cyan", "tab:gray"]


def robot_colour(index: int) -> str:
    return ROBOT_COLOURS[index % len(ROBOT_COLOURS)]


def plot_snapshots(times, robot_positions, payload_positions, payload_phi, nodes, radius: float, goal,
                   title: str, path: str | Path, count: int = 6) -> None:
    """Snapshots of the team on the slope, as in the paper's Fig. 4 and 5."""
    robot_positions, payload_positions = np.asarray(robot_positions), np.asarray(payload_positions)
    picks = np.linspace(0, len(times) - 1, count).astype(int)
    figure, axes = plt.subplots(1, count, figsize=(2.6 * count, 4.2), sharey=True)
    angle = np.linspace(0, 2 * np.pi, 90)
    y_low = min(robot_positions[:, :, 1].min(), payload_positions[:, 1].min()) - radius - 0.3
    y_high = max(robot_positions[:, :, 1].max(), payload_positions[:, 1].max(), goal[1]) + radius + 0.3
    x_mid = float(np.mean(payload_positions[:, 0]))
    for axis, k in zip(np.atleast_1d(axes), picks, strict=True):
        centre, phi = payload_positions[k], payload_phi[k]
        axis.fill(centre[0] + radius * np.cos(angle), centre[1] + radius * np.sin(angle), color="0.8", ec="0.3")
        rotation = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
        for i, node in enumerate(nodes):
            attach = centre[:2] + rotation @ node
            robot = robot_positions[k, i]
            axis.plot([attach[0], robot[0]], [attach[1], robot[1]], color="0.2", lw=0.8)
            axis.plot(robot[0], robot[1], "o", ms=9, color=robot_colour(i), mec="k")
        axis.plot(goal[0], goal[1], "k+", ms=10)
        axis.set_title(f"t = {times[k]:.0f} s", fontsize=9)
        axis.set_aspect("equal")
        axis.set_xlim(x_mid - 2.6, x_mid + 2.6)
        axis.set_ylim(y_low, y_high)
        axis.set_xlabel("x (m)")
    np.atleast_1d(axes)[0].set_ylabel("y up the slope (m)")
    figure.suptitle(title)
    save_figure(figure, path)
    plt.close(figure)


def plot_robot_heights(times, robot_positions, payload_positions, title: str, path: str | Path) -> None:
    """Every robot's y position over time (the paper's Fig. 6), with the payload's."""
    robot_positions = np.asarray(robot_positions)
    figure, axis = plt.subplots(figsize=(8, 4))
    for i in range(robot_positions.shape[1]):
        axis.plot(times, robot_positions[:, i, 1], color=robot_colour(i), label=f"robot {i}")
    axis.plot(times, np.asarray(payload_positions)[:, 1], color="k", ls="--", label="payload")
    axis.set_xlabel("time (s)")
    axis.set_ylabel("y (m)")
    axis.set_title(title)
    axis.grid(alpha=0.3)
    axis.legend(loc="best", fontsize=8)
    save_figure(figure, path)
    plt.close(figure)
