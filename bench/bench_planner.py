"""Bench the team planner (issue 6): medians over random feasible start/goal pairs on crater wall.

Target: the default planner on a 16 m x 16 m patch of crater wall at 5 cm cells with three robots,
median under 0.5 s over 50 random feasible pairs, every one solved within 5 s. LBKPIECE1 (the
paper's planner) and RRTConnect are measured beside it on the same pairs, and a 1,024 m^2 patch and
six robots show how the time grows. A pair is feasible when both formations are valid (robots off
obstacles, separation bounds met, hanging payload clear) and each robot's goal is connected to its
start in the free map; the planner is not consulted, so hard pairs stay in.

    .venv/bin/python bench/bench_planner.py [--queries 50] [--algorithms BKPIECE1,LBKPIECE1,RRTConnect]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from craterhaul.errors import UserError  # noqa: E402
from craterhaul.terrain import CraterParameters, Terrain, crater_patch  # noqa: E402
from ground.planner import (  # noqa: E402
    DEFAULT_ALGORITHM,
    PAPER_ALGORITHM,
    PayloadModel,
    PlannerSettings,
    TeamSpace,
    formation,
    payload_offset,
    plan_team,
)

PATCH_CENTER = (18.0, -296.0)  # the crater_wall_traverse patch (mission seed 7)
TERRAIN_SEED = 7
REACH = 2.0  # payload radius 1 m + tether rest length 1 m
RETRIES = int(os.environ.get("BENCH_RETRIES", "8"))


def attach_angles(robots: int) -> list[float]:
    """Tether nodes spread over the payload's upper rim (60-120 deg for three, 40-140 for six)."""
    if robots == 3:
        return [60.0, 90.0, 120.0]
    return list(np.linspace(40.0, 140.0, robots))


def feasible_pairs(terrain: Terrain, robots: int, count: int, seed: int,
                   settings: PlannerSettings, payload: PayloadModel) -> list[tuple[np.ndarray, np.ndarray]]:
    """Random start/goal formations that pass the checks a user's query must pass (seeded)."""
    rng = np.random.default_rng(seed)
    space = TeamSpace(terrain, robots, settings, payload)
    angles = attach_angles(robots)
    x0, x1, y0, y1 = terrain.extent
    pairs: list[tuple[np.ndarray, np.ndarray]] = []
    tries = 0
    while len(pairs) < count:
        tries += 1
        if tries > 200 * count:
            raise RuntimeError("cannot draw feasible pairs on this terrain")
        centres = rng.uniform([x0 + 1.5, y0 + 1.2], [x1 - 1.5, y1 - 3.0], size=(2, 2))
        if np.linalg.norm(centres[1] - centres[0]) < 0.4 * (x1 - x0):
            continue  # keep the queries long: across a good part of the patch
        start, goal = (formation(tuple(c), REACH, angles) for c in centres)
        if not (space.valid(start) and space.valid(goal)):
            continue
        j, i = terrain.nearest_index(centres[:, 0], centres[:, 1])
        if (space.clearance_m[j, i] < payload.radius_m).any():
            continue
        if space.disconnection(start, goal) is not None:
            continue
        pairs.append((start, goal))
    return pairs


def run_case(terrain: Terrain, robots: int, queries: int, algorithms: list[str],
             seed: int) -> dict[str, tuple[int, int, float]]:
    """Plan every pair with every algorithm; print and return {name: (solved, pairs, median s)}."""
    angles = attach_angles(robots)
    payload = PayloadModel(radius_m=1.0, offset_m=payload_offset(REACH, angles))
    base = PlannerSettings(time_limit_s=5.0)
    pairs = feasible_pairs(terrain, robots, queries, seed, base, payload)
    area = (terrain.extent[1] - terrain.extent[0]) * (terrain.extent[3] - terrain.extent[2])
    print(f"\n{area:.0f} m^2 at {terrain.cell_size_m * 100:g} cm ({terrain.shape[1]} x {terrain.shape[0]} "
          f"nodes, {terrain.obstacle_fraction():.0%} obstacles), {robots} robots ({2 * robots}-D), "
          f"{queries} pairs")
    print(f"{'planner':<12} {'solved':>7} {'median s':>9} {'p90 s':>7} {'max s':>7} {'mean plans':>10} "
          f"{'median hops':>11}")
    results: dict[str, tuple[int, int, float]] = {}
    for name in algorithms:
        times, plans, hops, failures = [], [], [], []
        for k, (start, goal) in enumerate(pairs):
            settings = PlannerSettings(algorithm=name, time_limit_s=5.0, payload_retries=RETRIES,
                                       seed=seed + k)
            began = time.perf_counter()
            try:
                plan = plan_team(terrain, start, goal, settings, payload,
                                 tuple(formation_centre(start, angles)))
            except UserError as error:
                times.append(time.perf_counter() - began)
                failures.append(str(error))
                continue
            times.append(time.perf_counter() - began)
            plans.append(plan.attempts)
            hops.append(len(plan.hop_order))
        solved = len(plans)
        p90 = float(np.percentile(times, 90))
        print(f"{name:<12} {solved:>3}/{len(pairs):<3} {statistics.median(times):>9.3f} {p90:>7.3f} "
              f"{max(times):>7.3f} {statistics.mean(plans) if plans else float('nan'):>10.2f} "
              f"{statistics.median(hops) if hops else 0:>11.0f}")
        for reason in sorted(set(failures))[:3]:
            print(f"{'':<12} failed: {reason}")
        results[name] = (solved, len(pairs), statistics.median(times))
    return results


def formation_centre(team: np.ndarray, angles: list[float]) -> np.ndarray:
    """The payload centre a formation was built around (inverse of `formation`)."""
    a = np.radians(angles)
    return team.mean(axis=0) - REACH * np.array([np.cos(a).mean(), np.sin(a).mean()])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=50)
    parser.add_argument("--growth-queries", type=int, default=20, help="pairs for the larger cases")
    parser.add_argument("--algorithms", default=",".join(dict.fromkeys([DEFAULT_ALGORITHM, PAPER_ALGORITHM,
                                                                        "BKPIECE1", "RRTConnect"])))
    parser.add_argument("--seed", type=int, default=100)
    args = parser.parse_args()
    algorithms = args.algorithms.split(",")
    import ompl

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"{platform.system()} {platform.release()}; Python {platform.python_version()}, "
          f"numpy {np.__version__}, ompl {getattr(ompl, '__version__', '2.x')}")
    print(f"default planner {DEFAULT_ALGORITHM}; time limit 5 s; times are whole plan_team calls "
          "(search, simplification, payload check and re-plans, hop cutting)")
    params = CraterParameters()
    small = crater_patch(params, TERRAIN_SEED, PATCH_CENTER, (16.0, 16.0), 0.05)
    large = crater_patch(params, TERRAIN_SEED, PATCH_CENTER, (32.0, 32.0), 0.05)
    target = run_case(small, 3, args.queries, algorithms, args.seed)
    growth = [run_case(large, 3, args.growth_queries, algorithms, args.seed),
              run_case(small, 6, args.growth_queries, algorithms, args.seed),
              run_case(large, 6, args.growth_queries, algorithms, args.seed)]
    # The default: every target pair solved within 5 s and median under 0.5 s; among those, the most
    # growth pairs solved, then the lowest target median.
    meeting = [n for n, (solved, pairs, median) in target.items() if solved == pairs and median < 0.5]
    if meeting:
        best = max(meeting, key=lambda n: (sum(g[n][0] for g in growth), -target[n][2]))
        print(f"\nmeets the target: {', '.join(meeting)}; best: {best} (default now {DEFAULT_ALGORITHM})")
    else:
        print("\nno planner meets the target")
    return 0


if __name__ == "__main__":
    sys.exit(main())
