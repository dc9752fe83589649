"""`craterhaul plan PROFILE --out DIR`: plan the team's hops over terrain (paper section VIII, Fig. 9).

Writes DIR/plan.json (robots' landings, hop order, payload path, timings, terrain) and DIR/plan.png
(shaded terrain, obstacles, each robot's path in its colour with its landing dots, the payload's
path), and prints a short table.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

import numpy as np

from craterhaul.checks import SEED_MAX, check_flag_integer
from craterhaul.errors import UserError, one_line_errors
from craterhaul.output import check_output_path, claim_output_dir, write_json
from craterhaul.profile import load_profile

ROBOT_COLOURS = ("tab:red", "tab:green", "tab:blue", "tab:orange", "tab:purple", "tab:brown",
                 "tab:pink", "tab:olive", "tab:cyan")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("profile", help="mission profile (TOML) with [terrain] and [planner]")
    parser.add_argument("--out", required=True, help="directory for plan.json and plan.png")
    parser.add_argument("--algorithm", help="override planner.algorithm (an OMPL geometric planner)")
    parser.add_argument("--seed", type=int, help="override mission.seed")
    parser.add_argument("--no-picture", action="store_true", help="skip plan.png")
    one_line_errors(parser, "plan")


def plan_document(plan: Any, terrain: Any, profile: Any) -> dict[str, Any]:
    """plan.json's content."""
    return {
        "profile": profile.source,
        "planner": plan.planner,
        "planning_time_s": round(plan.planning_time_s, 6),
        # What the search spent of planner.search_budget: the same on any machine, unlike the time.
        "search_steps": dict(plan.steps),
        "search_budget": profile.planner.search_budget,
        "attempts": plan.attempts,
        "max_hop_m": plan.max_hop_m,
        "max_separation_m": profile.planner.max_separation_m,
        "min_spacing_m": profile.planner.min_spacing_m,
        "seed": profile.mission.seed,
        "robots": [{"id": r, "landings": np.round(points, 4).tolist()}
                   for r, points in enumerate(plan.landings)],
        "hop_order": [[int(r), int(k)] for r, k in plan.hop_order],
        "payload_path": np.round(plan.payload_path, 4).tolist(),
        # How far the modelled payload path starts and ends from payload.start and goal (docs/planning.md).
        "payload_start_miss_m": _rounded(plan.payload_start_miss_m),
        "payload_goal_miss_m": _rounded(plan.payload_goal_miss_m),
        # The payload's orientation (deg) along the path, the formation's turn, its largest jump between
        # consecutive points, and the most thrust a landing needs against the limit the plan kept to.
        "payload_heading_deg": np.round(plan.payload_heading_deg, 3).tolist()
        if plan.payload_heading_deg is not None else None,
        "turn_deg": round(plan.turn_deg, 3),
        "payload_max_jump_m": round(plan.payload_max_jump_m, 4),
        "landing_hold_n": round(plan.landing_hold_n, 3),
        "thrust_limit_n": round(plan.thrust_limit_n, 3),
        "payload_radius_m": profile.payload.radius_m,
        "blocked_regions": [list(region) for region in plan.blocked_regions],
        "terrain": {
            "source": terrain.source,
            "cell_size_m": terrain.cell_size_m,
            "extent_m": list(terrain.extent),
            "shape": list(terrain.shape),
            "slope_limit_deg": terrain.slope_limit_deg,
            "max_step_m": terrain.max_step_m,
            "obstacle_fraction": round(terrain.obstacle_fraction(), 4),
        },
    }


def _rounded(value: float | None) -> float | None:
    return None if value is None else round(float(value), 4)


def draw_plan(terrain: Any, plan: Any, path: Path, title: str = "", payload_start: Any = None,
              payload_goal: Any = None) -> None:
    """A picture like the paper's Fig. 9: shaded terrain, obstacles, robot paths and landings, and the
    payload's start and goal from the profile when given."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    from craterhaul.app.plots import draw_terrain, relief_colour_bar

    x0, x1, y0, y1 = terrain.extent
    fig, ax = plt.subplots(figsize=(8.8, 8))
    # The same terrain picture as every other figure of a terrain run: relief with its colour bar, obstacles hatched.
    image, obstacle_entry = draw_terrain(ax, terrain)
    relief_colour_bar(fig, image, ax)
    heights = np.where(np.isnan(terrain.heights), np.nanmin(terrain.heights), terrain.heights)
    levels = np.linspace(np.nanmin(heights), np.nanmax(heights), 16)
    ax.contour(*terrain.node_coordinates(), heights, levels=levels, colors="k", linewidths=0.3, alpha=0.5)
    for bx, by, br in plan.blocked_regions:
        ax.add_patch(Circle((bx, by), br, fill=False, ls=":", color="k", lw=1.0))
    payload = plan.payload_path
    ax.plot(payload[:, 0], payload[:, 1], color="white", lw=2.0, ls="--", label="payload")
    for r in range(plan.robot_count):
        colour = ROBOT_COLOURS[r % len(ROBOT_COLOURS)]
        ax.plot(plan.team_path[:, r, 0], plan.team_path[:, r, 1], color=colour, lw=1.2, label=f"robot {r}")
        ax.plot(plan.landings[r][:, 0], plan.landings[r][:, 1], "o", color=colour, ms=3.0)
    start, goal = plan.team_path[0], plan.team_path[-1]
    ax.plot(start[:, 0], start[:, 1], "s", mfc="none", mec="white", ms=8, label="robots' start formation")
    ax.plot(goal[:, 0], goal[:, 1], "*", color="yellow", mec="k", ms=12, label="robots' goal formation")
    if payload_start is not None:
        ax.plot(*payload_start[:2], "o", mfc="none", mec="white", mew=2.0, ms=11, label="payload start")
    if payload_goal is not None:
        ax.plot(*payload_goal[:2], "P", color="white", mec="k", ms=11, label="payload goal")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x across slope (m)")
    ax.set_ylabel("y up-slope (m)")
    ax.set_title(title or f"{plan.planner}: {plan.planning_time_s:.2f} s, hops ≤ {plan.max_hop_m:g} m", fontsize=9)
    handles, _ = ax.get_legend_handles_labels()
    if plan.blocked_regions:
        handles.append(Circle((0, 0), 1, fill=False, ls=":", color="k", label="payload region blocked on re-plan"))
    ax.legend(handles=[*handles, obstacle_entry], loc="upper left", bbox_to_anchor=(0.0, -0.08), ncol=3,
              fontsize=8, framealpha=0.9, facecolor="0.7")  # grey: the white payload marks show
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from ground.planner import PlanningFailed, available_algorithms, plan_from_profile

    check_output_path(args.out)
    profile = load_profile(args.profile)
    if args.algorithm is not None:  # an empty one is checked (and refused), not taken for the default
        if args.algorithm not in available_algorithms():
            raise UserError(f"--algorithm {args.algorithm!r}: not an OMPL geometric planner "
                            f"(e.g. {', '.join(available_algorithms()[:12])}, ...)")
        profile = dataclasses.replace(profile, planner=dataclasses.replace(profile.planner,
                                                                           algorithm=args.algorithm))
    check_flag_integer("--seed", args.seed, 0, SEED_MAX)
    if args.seed is not None:
        profile = dataclasses.replace(profile, mission=dataclasses.replace(profile.mission, seed=args.seed))
    try:
        terrain, plan = plan_from_profile(profile)  # a plan that cannot be made is refused before --out is touched
    except PlanningFailed as failure:  # no plan (exit 1) is not bad input (exit 2)
        print(f"no plan: {failure}", file=sys.stderr)
        return 1
    out = claim_output_dir(args.out, "plan")
    document = plan_document(plan, terrain, profile)
    write_json(out / "plan.json", document)
    written = [out / "plan.json"]
    if not args.no_picture:
        draw_plan(terrain, plan, out / "plan.png", payload_start=profile.payload.start,
                  payload_goal=profile.payload.goal)
        written.append(out / "plan.png")
    print(f"planner {plan.planner}: {plan.planning_time_s:.3f} s, {sum(plan.steps.values()):,} of "
          f"{profile.planner.search_budget:,} search steps, {plan.attempts} plan(s), "
          f"terrain {terrain.source} ({terrain.obstacle_fraction():.0%} obstacles)")
    print(f"{'robot':>5} {'landings':>8} {'path m':>8} {'longest hop m':>13}")
    for r, points in enumerate(plan.landings):
        hops = np.linalg.norm(np.diff(points, axis=0), axis=1) if len(points) > 1 else np.zeros(1)
        length = float(np.sum(np.linalg.norm(np.diff(plan.team_path[:, r], axis=0), axis=1)))
        print(f"{r:>5} {len(points):>8} {length:>8.2f} {hops.max():>13.3f}")
    if plan.payload_start_miss_m is not None and plan.payload_goal_miss_m is not None:
        print(f"payload path starts {plan.payload_start_miss_m:.2f} m from payload.start and ends "
              f"{plan.payload_goal_miss_m:.2f} m from its goal (docs/planning.md, payload at rest)")
    print(f"payload at rest along the path: largest jump {plan.payload_max_jump_m:.3f} m (hop {plan.max_hop_m:g} m), "
          f"turn {plan.turn_deg:.1f} deg; landings need at most {plan.landing_hold_n:.1f} N of the "
          f"{plan.thrust_limit_n:.1f} N allowed")
    print(f"payload path {len(plan.payload_path)} points; hops {len(plan.hop_order)}; "
          f"wrote {' and '.join(map(str, written))}")
    return 0
