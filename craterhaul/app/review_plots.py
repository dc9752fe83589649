"""The review's figures (PNG): heights (Fig. 6), tensions, grip timeline, payload path, estimator error.

Each has a legend for every mark and colour and units as units; on a terrain run (the review judged the truth on
a terrain that is not the plane: `LogReview.terrain_model`) the payload path is drawn over the relief with its
colour bar and the obstacle cells (`craterhaul.app.plots.draw_terrain`). `*_figure` functions return the figure.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from craterhaul.app.plots import (  # noqa: E402
    draw_terrain,
    is_terrain_run,
    plot_robot_heights,
    relief_colour_bar,
    robot_colour,
)
from craterhaul.modes import GripState  # noqa: E402
from craterhaul.output import save_figure  # noqa: E402
from ground.review import FIGURES, LogReview  # noqa: E402

GRIP_COLOURS = {GripState.ENGAGED: "tab:green", GripState.SLIPPING: "tab:red", GripState.RELEASED: "0.85"}
MAX_POINTS = 4000  # plotted samples per series: a 1000-pixel-wide PNG shows no more; keeps long logs quick


def _stride(count: int) -> int:
    return max(1, count // MAX_POINTS)


def envelope(times: np.ndarray, values: np.ndarray, points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """At most about `points` samples of a series, keeping each bucket's minimum and maximum (so a
    one-sample tension spike still shows, which plain striding would drop)."""
    count = len(values)
    buckets = points // 2
    if count <= points:
        return times, values
    size = count // buckets
    used = size * buckets
    grid = values[:used].reshape(buckets, size)
    base = np.arange(buckets) * size
    keep = np.unique(np.concatenate([base + np.nanargmin(grid, axis=1), base + np.nanargmax(grid, axis=1),
                                     np.arange(used, count)]))
    return times[keep], values[keep]


def plot_review(review: LogReview, out: Path, title: str) -> list[str]:
    """Write every figure the log has data for; returns the file names written (all in `FIGURES`)."""
    written: list[str] = []
    times = np.asarray(review.truth_times)
    positions, payload = review.matrix("truth_positions"), review.matrix("truth_payload")
    step = _stride(len(times))
    if len(times) and positions.ndim == 3:
        # Fig. 6 shares one time axis for every robot: stride (hops last many samples, nothing is lost).
        goal = review.profile.payload.goal if review.profile is not None else None
        plot_robot_heights(times[::step], positions[::step], payload[::step], f"{title}: y over time",
                           out / "robot_heights.png", goal=goal)
        written.append("robot_heights.png")
        _save(payload_path_figure(positions[::step], payload[::step], title, review.terrain_model, goal),
              out / "payload_path.png")
        written.append("payload_path.png")
    tensions = review.matrix("truth_tensions")
    if len(times) and tensions.ndim == 2 and tensions.size:
        _save(tether_tensions_figure(times, tensions, title), out / "tether_tensions.png")
        written.append("tether_tensions.png")
    if any(track.grip_changes for track in review.robots.values()):
        _grip_timeline(review, times, title, out / "grip_timeline.png")
        written.append("grip_timeline.png")
    if _estimator_error(review, title, out / "estimator_error.png"):
        written.append("estimator_error.png")
    assert set(written) <= set(FIGURES), written
    return written


def _save(figure, path: Path) -> None:
    save_figure(figure, path)
    plt.close(figure)


def tether_tensions_figure(times: np.ndarray, tensions: np.ndarray, title: str):
    figure, axis = plt.subplots(figsize=(8, 3.5))
    for i in range(tensions.shape[1]):
        axis.plot(*envelope(times, tensions[:, i]), color=robot_colour(i), lw=0.8, label=f"tether {i} (robot {i})")
    axis.set_xlabel("time (s)")
    axis.set_ylabel("tension (N)")
    axis.set_title(f"{title}: tether tensions")
    axis.grid(alpha=0.3)
    axis.legend(fontsize=8)
    return figure


# A path figure draws only the samples whose x and y are finite and within this many metres of the payload's
# median position: a diverging plant's last frames or a corrupted log (1e18 m) would otherwise set the axes'
# extent (with an equal aspect, matplotlib's transform then fails with "Singular matrix") and squash the path
# into a point. 100 km is far beyond any mission's patch, yet a float there still resolves well under a micrometre.
SANE_EXTENT_M = 1e5


def sane_xy(positions: np.ndarray, payload: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Copies of the robots' (time, robot, >= 2) and the payload's (time, >= 2) samples with x and y set to NaN
    where they are not finite or lie farther than `SANE_EXTENT_M` from the payload's median (NaN: not drawn)."""
    positions = np.array(positions, dtype=float)
    payload = np.array(payload, dtype=float)
    finite = payload[..., :2][np.isfinite(payload[..., :2]).all(axis=-1)]
    if not len(finite):  # no payload sample to centre on: the robots' finite ones
        xy = positions[..., :2].reshape(-1, 2)
        finite = xy[np.isfinite(xy).all(axis=-1)]
    centre = np.median(finite, axis=0) if len(finite) else np.zeros(2)
    for samples in (positions, payload):
        xy = samples[..., :2]
        with np.errstate(invalid="ignore"):
            kept = (np.abs(xy - centre) <= SANE_EXTENT_M).all(axis=-1)  # NaN and inf compare False
        xy[~kept] = np.nan
    return positions, payload


def payload_path_figure(positions: np.ndarray, payload: np.ndarray, title: str, terrain=None, goal=None):
    """The robots' and the payload's paths on the slope; over the relief on a terrain run. Only the samples
    `sane_xy` keeps are drawn; the payload's start and end marks are its first and last such samples."""
    positions, payload = sane_xy(positions, payload)
    drawn = is_terrain_run(terrain)
    figure, axis = plt.subplots(figsize=(6.2 if drawn else 5, 6))
    obstacle = None
    if drawn:
        image, obstacle = draw_terrain(axis, terrain)
        relief_colour_bar(figure, image, axis)
    for i in range(positions.shape[1]):
        axis.plot(positions[:, i, 0], positions[:, i, 1], color=robot_colour(i), lw=1.0 if drawn else 0.6,
                  alpha=0.9 if drawn else 0.5, label=f"robot {i}")
    axis.plot(payload[:, 0], payload[:, 1], color="k", lw=1.5, label="payload")
    kept = np.flatnonzero(np.isfinite(payload[:, :2]).all(axis=-1))
    if len(kept):
        axis.plot(payload[kept[0], 0], payload[kept[0], 1], "ko", ms=6, mfc="w", label="payload start")
        axis.plot(payload[kept[-1], 0], payload[kept[-1], 1], "k^", ms=7, label="payload end")
    if goal is not None:
        axis.plot(goal[0], goal[1], "k+", ms=10, mew=1.5, label="payload goal")
    if drawn and np.isfinite(positions[:, :, :2]).any() and np.isfinite(payload[:, 1]).any():
        margin = 1.5
        axis.set_xlim(np.nanmin(positions[:, :, 0]) - margin, np.nanmax(positions[:, :, 0]) + margin)
        axis.set_ylim(np.nanmin(payload[:, 1]) - margin, np.nanmax(positions[:, :, 1]) + margin)
    axis.set_aspect("equal")
    axis.set_xlabel("x across the slope (m)")
    axis.set_ylabel("y up the slope (m)")
    axis.set_title(f"{title}: payload path")
    axis.grid(alpha=0.3)
    handles, _ = axis.get_legend_handles_labels()
    # Below the axes: inside, it hid the paths it explains.
    axis.legend(handles=handles + ([obstacle] if obstacle is not None else []), fontsize=7, loc="upper center",
                bbox_to_anchor=(0.5, -0.1), ncol=2, frameon=False)
    return figure


def _grip_timeline(review: LogReview, truth_times: np.ndarray, title: str, path: Path) -> None:
    figure = grip_timeline_figure(review, truth_times, title)
    save_figure(figure, path)
    plt.close(figure)


def grip_timeline_figure(review: LogReview, truth_times: np.ndarray, title: str):
    """Each robot's grip state over time, one bar row per robot (the caller saves and closes it)."""
    robots = sorted(review.robots)
    ends = [float(truth_times[-1])] if len(truth_times) else []
    ends += [track.times[-1] for track in review.robots.values() if track.times]
    end = max(ends, default=0.0)
    figure, axis = plt.subplots(figsize=(8, 0.6 * len(robots) + 1.2))
    for row, robot in enumerate(robots):
        changes = review.robots[robot].grip_changes
        spans: dict[str, list[tuple[float, float]]] = {}
        for k, (start, state) in enumerate(changes):
            stop = changes[k + 1][0] if k + 1 < len(changes) else end
            spans.setdefault(state, []).append((start, max(stop - start, 1e-3)))
        for state, bars in spans.items():  # one collection per state: thousands of hops stay quick
            axis.broken_barh(bars, (row - 0.4, 0.8), color=GRIP_COLOURS.get(state, "tab:purple"))
    axis.set_yticks(range(len(robots)), [f"robot {i}" for i in robots])
    axis.set_xlabel("time (s)")
    axis.set_title(f"{title}: grip state")
    handles = [matplotlib.patches.Patch(color=c, label=s) for s, c in GRIP_COLOURS.items()]
    if any(state not in GRIP_COLOURS for track in review.robots.values() for _, state in track.grip_changes):
        handles.append(matplotlib.patches.Patch(color="tab:purple", label="other"))
    # Outside the axes on the right: above them it sat on the title, inside on the bars.
    axis.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    return figure


def _estimator_error(review: LogReview, title: str, path: Path) -> bool:
    figure = estimator_error_figure(review, title)
    if figure is None:
        return False
    _save(figure, path)
    return True


def estimator_error_figure(review: LogReview, title: str):
    """Each robot's position estimate less the truth, x and y, in its 3 sigma band (None: nothing matched)."""
    matched = {robot: review.estimator_errors(robot) for robot in sorted(review.robots)}
    matched = {robot: m for robot, m in matched.items() if m is not None}
    if not matched:
        return None
    figure, axes = plt.subplots(len(matched), 2, figsize=(10, 2.2 * len(matched) + 0.6), sharex=True,
                                squeeze=False, layout="constrained")
    for row, (robot, (times, error, sigma)) in enumerate(matched.items()):
        step = _stride(len(times))
        for column, (axis_name, k) in enumerate((("x", 0), ("y", 1))):
            axis = axes[row, column]
            band = 3 * sigma[::step, k]
            axis.fill_between(times[::step], -band, band, color=robot_colour(robot), alpha=0.2, lw=0,
                              label="±3σ (the estimator's own)")
            axis.plot(*envelope(times, error[:, k]), color=robot_colour(robot), lw=0.7, label="estimate - truth")
            axis.axhline(0, color="k", lw=0.5)
            outside = float(np.mean(np.abs(error[:, k]) > 3 * sigma[:, k])) * 100
            axis.set_title(f"robot {robot} {axis_name}: {outside:.1f} % outside ±3σ", fontsize=8)
            axis.set_ylabel(f"{axis_name} error (m)")
            axis.grid(alpha=0.3)
    for axis in axes[-1]:
        axis.set_xlabel("time (s)")
    for row in axes:  # every robot's colour explained, in its own row
        row[0].legend(fontsize=7, loc="upper right")
    figure.suptitle(f"{title}: estimator error against the plant's truth")
    return figure
