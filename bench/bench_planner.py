"""Bench the team planner (issues 6 and 15): random start/goal queries over each terrain profile.

For every terrain profile (the crater traverse, the DEM with valleys and ridges, the turning valley), QUERIES
random payload start/goal pairs: each end's formation is the one that rests the payload there
(`PayloadStatics.formation`), and a pair is kept when a user's query would pass the checks made before any
search (robots on free ground, the payload's rest clear of obstacles and the map's edge, every robot able to
hold at rest, goal connected to start). The planner is not consulted, so hard pairs stay in. Per profile:
success rate, median and p90 time of the whole plan_team call, the largest payload jump between consecutive
path points (must stay below the hop length), the payload's endpoint error against the asked start and goal,
the largest landing thrust against its limit, and the largest formation turn.

    .venv/bin/python bench/bench_planner.py [--queries 20] [--profiles a.toml,b.toml] [--algorithm NAME]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from craterhaul.errors import UserError  # noqa: E402
from craterhaul.profile import load_profile  # noqa: E402
from craterhaul.terrain import terrain_from_profile  # noqa: E402
from ground.planner import (  # noqa: E402
    PayloadStatics,
    PlanningFailed,
    TeamSpace,
    payload_collision,
    payload_from_profile,
    plan_team,
    settings_from_profile,
)

PROFILES = ["mission_profiles/crater_wall_traverse.toml", "mission_profiles/valley_ridge_dem.toml",
            "mission_profiles/valley_turn.toml"]


def random_queries(profile, terrain, count: int, seed: int) -> list[tuple[tuple, tuple, np.ndarray, np.ndarray]]:
    """(payload start, payload goal, start formation, goal formation) pairs that pass the pre-search checks."""
    rng = np.random.default_rng(seed)
    payload, settings = payload_from_profile(profile), settings_from_profile(profile)
    statics = PayloadStatics(terrain, payload)
    space = TeamSpace(terrain, profile.robots.count, settings, payload, statics.pull)
    limit = settings.landing_hold_fraction * payload.thrust_max_n
    x0, x1, y0, y1 = terrain.extent
    queries, tries = [], 0
    while len(queries) < count:
        tries += 1
        if tries > 400 * count:
            raise RuntimeError(f"{profile.source}: cannot draw {count} feasible queries")
        ends = rng.uniform([x0 + 1.2, y0 + 1.2], [x1 - 1.2, y1 - 3.6], size=(2, 2))
        if np.linalg.norm(ends[1] - ends[0]) < 0.4 * (x1 - x0):
            continue  # long queries: across a good part of the patch
        teams, ok = [], True
        for end in ends:
            team, _ = statics.formation(tuple(end))
            rest, converged = statics.rest(team, statics.guess(team, tuple(end)))
            ok = (converged and bool(space.robots_free(team) and space.separation_ok(team))
                  and payload_collision(space, rest[None, :2], payload) is None
                  and max(statics.hold_need(team, r, rest) for r in range(len(team))) <= limit)
            if not ok:
                break
            teams.append(team)
        if ok and space.disconnection(teams[0], teams[1]) is None:
            queries.append((tuple(ends[0]), tuple(ends[1]), teams[0], teams[1]))
    return queries


def run_profile(path: str, queries: int, seed: int, algorithm: str | None) -> dict:
    profile = load_profile(ROOT / path)
    terrain = terrain_from_profile(profile)
    settings = settings_from_profile(profile)
    if algorithm:
        settings = dataclasses.replace(settings, algorithm=algorithm)
    payload = payload_from_profile(profile)
    pairs = random_queries(profile, terrain, queries, seed)
    times, cpu, jumps, errors, holds, turns, failures = [], [], [], [], [], [], []
    for k, (payload_start, payload_goal, start, goal) in enumerate(pairs):
        began, began_cpu = time.perf_counter(), time.process_time()
        try:
            plan = plan_team(terrain, start, goal, dataclasses.replace(settings, seed=seed + k), payload,
                             payload_start, payload_goal)
        except (PlanningFailed, UserError) as error:
            times.append(time.perf_counter() - began)
            cpu.append(time.process_time() - began_cpu)
            failures.append(str(error))
            continue
        times.append(time.perf_counter() - began)
        cpu.append(time.process_time() - began_cpu)
        jumps.append(plan.payload_max_jump_m)
        errors.append(max(plan.payload_start_miss_m, plan.payload_goal_miss_m))
        holds.append(plan.landing_hold_n)
        turns.append(abs(plan.turn_deg))
    area = (terrain.extent[1] - terrain.extent[0]) * (terrain.extent[3] - terrain.extent[2])
    solved = len(jumps)
    row = {"profile": Path(path).stem, "area_m2": area, "solved": solved, "queries": len(pairs),
           "median_s": statistics.median(times), "p90_s": float(np.percentile(times, 90)),
           "median_cpu_s": statistics.median(cpu),
           "max_jump_m": max(jumps, default=float("nan")), "hop_m": settings.max_hop_m,
           "max_endpoint_error_m": max(errors, default=float("nan")), "max_hold_n": max(holds, default=float("nan")),
           "limit_n": settings.landing_hold_fraction * payload.thrust_max_n, "max_turn_deg": max(turns, default=0.0),
           "failures": failures}
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=20)
    parser.add_argument("--profiles", default=",".join(PROFILES))
    parser.add_argument("--algorithm", help="override planner.algorithm")
    parser.add_argument("--seed", type=int, default=100)
    args = parser.parse_args()
    import ompl

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"{platform.system()} {platform.release()}; Python {platform.python_version()}, "
          f"numpy {np.__version__}, ompl {getattr(ompl, '__version__', '2.x')}; load {os.getloadavg()[0]:.1f}")
    print("times are whole plan_team calls (wall; 'cpu' is this process's CPU time, what a busy machine does not "
          "inflate)")
    print("each call: search, simplification, payload equilibria, hop cutting with the landing check, re-plans; "
          "each profile's own [planner] settings")
    print(f"\n{'profile':<22} {'m^2':>5} {'solved':>7} {'median s':>9} {'p90 s':>7} {'cpu med s':>9} "
          f"{'max jump m':>10} {'hop m':>6} {'end err m':>10} {'hold N':>7} {'limit N':>7} {'turn deg':>8}")
    for path in args.profiles.split(","):
        r = run_profile(path, args.queries, args.seed, args.algorithm)
        print(f"{r['profile']:<22} {r['area_m2']:>5.0f} {r['solved']:>3}/{r['queries']:<3} {r['median_s']:>9.3f} "
              f"{r['p90_s']:>7.3f} {r['median_cpu_s']:>9.3f} {r['max_jump_m']:>10.3f} {r['hop_m']:>6g} "
              f"{r['max_endpoint_error_m']:>10.2e} "
              f"{r['max_hold_n']:>7.2f} {r['limit_n']:>7.2f} {r['max_turn_deg']:>8.1f}", flush=True)
        for reason in sorted(set(r["failures"]))[:4]:
            print(f"{'':<22} failed: {reason}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
