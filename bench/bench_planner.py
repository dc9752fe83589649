"""Bench the team planner (issues 6 and 15): random start/goal queries over each terrain profile.

For every terrain profile (the crater traverse, the DEM with valleys and ridges, the turning valley), QUERIES
random payload start/goal pairs: each end's formation is the one that rests the payload there
(`PayloadStatics.formation`), and a pair is kept when a user's query would pass the checks made before any
search (robots on free ground, the payload's rest clear of obstacles and the map's edge, every robot able to
hold at rest, goal connected to start). The planner is not consulted, so hard pairs stay in. Per profile:
success rate, median and p90 time of the whole plan_team call, the largest payload jump between consecutive
path points (must stay below the hop length), the payload's endpoint error against the asked start and goal,
the largest landing thrust against its limit, the largest formation turn, and the steps of the search budget
(planner.search_budget: an evaluation of OMPL's termination condition 1, a validity check 4) the solved plans
spent, median and largest.
Then, per profile: the steps its own traverse needs, and the steps per CPU second of a hopeless search (the
profile's query with a wall closing the patch, the pre-search checks bypassed), which is what the budget costs
a query that cannot be solved.

With --fly, every solved query is then flown in one process as `craterhaul simulate` flies a profile that
asks for its plan (`[mavlink] upload_plan`): the profile with the query's payload start and goal, and the
query's planner.seed and the beacons around the whole patch, planned again by the
mission and flown; per flight its end, hops, goal error against the profile's tolerance, and the review's
terrain invariant over the recorded truth (`ground.review_terrain`).

    .venv/bin/python bench/bench_planner.py [--queries 20] [--profiles a.toml,b.toml] [--algorithm NAME] [--fly]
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
from craterhaul.terrain import Terrain, terrain_from_profile  # noqa: E402
from ground.planner import (  # noqa: E402
    PayloadStatics,
    PlanningFailed,
    TeamSpace,
    _solve_ompl,
    payload_collision,
    payload_from_profile,
    plan_from_profile,
    settings_from_profile,
    team_endpoints,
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
    times, cpu, jumps, errors, holds, turns, failures, steps = [], [], [], [], [], [], [], []
    solved_queries: list[tuple[tuple, tuple, int]] = []
    for k, (payload_start, payload_goal, _, _) in enumerate(pairs):
        began, began_cpu = time.perf_counter(), time.process_time()
        try:  # planned as the flight plans it (`plan_from_profile`: the profile's goal formation, its checks)
            _, plan = plan_from_profile(query_profile(path, payload_start, payload_goal, seed + k, algorithm))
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
        steps.append(sum(plan.steps.values()))
        solved_queries.append((payload_start, payload_goal, seed + k))
    area = (terrain.extent[1] - terrain.extent[0]) * (terrain.extent[3] - terrain.extent[2])
    solved = len(jumps)
    row = {"profile": Path(path).stem, "area_m2": area, "solved": solved, "queries": len(pairs),
           "median_s": statistics.median(times), "p90_s": float(np.percentile(times, 90)),
           "median_cpu_s": statistics.median(cpu),
           "max_jump_m": max(jumps, default=float("nan")), "hop_m": settings.max_hop_m,
           "max_endpoint_error_m": max(errors, default=float("nan")), "max_hold_n": max(holds, default=float("nan")),
           "limit_n": settings.landing_hold_fraction * payload.thrust_max_n, "max_turn_deg": max(turns, default=0.0),
           "failures": failures, "median_steps": statistics.median(steps) if steps else 0,
           "max_steps": max(steps, default=0), "solved_queries": solved_queries}
    return row


def query_profile(path: str, payload_start: tuple, payload_goal: tuple, seed: int, algorithm: str | None = None):
    """The profile with the query's payload start and goal, its search seed and upload_plan: what is planned and
    flown for one query."""
    from craterhaul.profile import profile_from_dict, profile_to_dict

    profile = load_profile(ROOT / path)
    data = profile_to_dict(profile)
    data["payload"]["start"] = [*map(float, payload_start), data["payload"]["start"][2]]
    data["payload"]["goal"] = [*map(float, payload_goal), data["payload"]["goal"][2]]
    data["planner"]["seed"] = seed  # the query's search seed; mission.seed (the terrain's too) stays
    if algorithm:
        data["planner"]["algorithm"] = algorithm
    data["mavlink"]["upload_plan"] = True
    # Queries span the whole patch, the shipped beacons only their own traverse: for a flight they stand 4 m
    # outside the patch's corners, 3 m up (as the shipped ones stand around their traverse).
    x0, x1, y0, y1 = terrain_from_profile(profile).extent
    data["sensors"]["beacons"] = [[x, y, 3.0] for y in (y0 - 4.0, y1 + 4.0) for x in (x0 - 4.0, x1 + 4.0)]
    return profile_from_dict(data, source=profile.source)


def fly(path: str, payload_start: tuple, payload_goal: tuple, seed: int) -> dict:
    """One solved query flown as `craterhaul simulate` flies a profile with upload_plan: planned by the mission
    from the query's ends and seed, then flown; its end, hops and goal error, and the terrain invariant."""
    from craterhaul.app.mission import run_mission
    from ground.review_terrain import TerrainCheck

    query = query_profile(path, payload_start, payload_goal, seed)
    began = time.process_time()
    try:
        result = run_mission(query)
    except PlanningFailed as error:  # planned again by the mission: its checks may refuse what plan_team passed
        return {"end": "no plan", "success": False, "hops": 0, "goal_error_m": None,
                "tolerance_m": query.mission.goal_tolerance_m, "terrain_break": None, "sim_s": 0.0,
                "cpu_s": time.process_time() - began, "why": str(error)}
    summary = result.summary
    judgement = TerrainCheck(query).judge(result.times, result.robot_positions, result.payload_positions)
    first = judgement.first_break
    return {"end": summary["end"], "success": bool(summary["success"]), "hops": summary["hops"],
            "goal_error_m": summary.get("goal_error_m"), "tolerance_m": query.mission.goal_tolerance_m,
            "terrain_break": None if first is None else first.detail(), "sim_s": summary["sim_time_s"],
            "cpu_s": time.process_time() - began, "why": failure_notes(result)}


def failure_notes(result) -> str:
    """Why a flight failed, in a line: its first warnings (failed grips, infeasible hops, SAFE), each with the
    robot's tether tension and speed then (from the recorded truth), and the payload's slide in the first 5 s."""
    times, robots, tensions = result.times, result.robot_positions, result.tensions
    notes = []
    for time_s, robot, severity, text in result.events:
        if severity not in ("WARNING", "CRITICAL") or len(notes) >= 3:
            continue
        k = int(np.clip(np.searchsorted(times, time_s), 1, len(times) - 1))
        speed = np.linalg.norm(robots[k, robot] - robots[k - 1, robot]) / max(times[k] - times[k - 1], 1e-9)
        notes.append(f"t {time_s:.1f} s {text.split(': ', 1)[-1]} (tether {tensions[k, robot]:.1f} N, "
                     f"{speed:.2f} m/s)")
    early = int(np.searchsorted(times, 5.0))
    slide = float(np.linalg.norm(result.payload_positions[min(early, len(times) - 1), :2]
                                 - result.payload_positions[0, :2]))
    return "; ".join(notes) + f"; payload slid {slide:.2f} m in the first 5 s"


def own_plan_steps(path: str) -> tuple[dict[str, int], int, float]:
    """The steps (search, simplification), attempts and CPU seconds of the profile's own traverse."""
    began = time.process_time()
    _, plan = plan_from_profile(load_profile(ROOT / path))
    return plan.steps, plan.attempts, time.process_time() - began


def hopeless_rate(path: str, budget: int) -> tuple[int, float]:
    """Steps and CPU seconds a search spends on the profile's query with a 3 m wall closing the patch half-way
    up: `_solve_ompl` directly, since plan_team's disconnection check would refuse it before any search."""
    profile = load_profile(ROOT / path)
    terrain = terrain_from_profile(profile)
    _, ys = terrain.node_coordinates()
    wall_y = 0.5 * (profile.payload.start[1] + profile.payload.goal[1]) + 1.8  # the robots' side of the payload
    wall = np.broadcast_to((np.abs(ys - wall_y) < 0.3)[:, None], terrain.shape)
    closed = Terrain(terrain.heights + 3.0 * wall, terrain.cell_size_m, origin_m=terrain.origin_m, source="closed")
    start, goal = team_endpoints(profile, terrain)
    settings, payload = settings_from_profile(profile), payload_from_profile(profile)
    space = TeamSpace(closed, profile.robots.count, settings, payload, PayloadStatics(closed, payload).pull)
    space.admit_endpoints([start, goal])
    began = time.process_time()
    solved = _solve_ompl(space, start, goal, settings, budget, settings.seed, {})
    assert solved.path is None, f"{path}: the closed patch was crossed"
    return solved.steps, time.process_time() - began


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=20)
    parser.add_argument("--profiles", default=",".join(PROFILES))
    parser.add_argument("--algorithm", help="override planner.algorithm")
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--no-hopeless", action="store_true", help="skip the hopeless searches (a budget each)")
    parser.add_argument("--fly", action="store_true", help="fly every solved query in one process (simulate)")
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
          f"{'max jump m':>10} {'hop m':>6} {'end err m':>10} {'hold N':>7} {'limit N':>7} {'turn deg':>8} "
          f"{'steps med':>9} {'steps max':>9}")
    rows = []
    for path in args.profiles.split(","):
        r = run_profile(path, args.queries, args.seed, args.algorithm)
        rows.append((path, r))
        print(f"{r['profile']:<22} {r['area_m2']:>5.0f} {r['solved']:>3}/{r['queries']:<3} {r['median_s']:>9.3f} "
              f"{r['p90_s']:>7.3f} {r['median_cpu_s']:>9.3f} {r['max_jump_m']:>10.3f} {r['hop_m']:>6g} "
              f"{r['max_endpoint_error_m']:>10.2e} "
              f"{r['max_hold_n']:>7.2f} {r['limit_n']:>7.2f} {r['max_turn_deg']:>8.1f} "
              f"{r['median_steps']:>9.0f} {r['max_steps']:>9}", flush=True)
        for reason in sorted(set(r["failures"]))[:4]:
            print(f"{'':<22} failed: {reason}")
    print("\nsteps of the search budget (planner.search_budget) for each profile's own traverse, and a hopeless search")
    for path in args.profiles.split(","):
        steps, attempts, cpu_s = own_plan_steps(path)
        line = (f"{Path(path).stem:<22} own plan: {steps.get('solve', 0)} search + {steps.get('simplify', 0)} "
                f"simplify steps in {attempts} attempt(s), {cpu_s:.2f} s CPU")
        if not args.no_hopeless:
            budget = load_profile(ROOT / path).planner.search_budget
            spent, hopeless_cpu_s = hopeless_rate(path, budget)
            line += (f"; hopeless: {spent} steps (the budget) in {hopeless_cpu_s:.2f} s CPU, "
                     f"{spent / hopeless_cpu_s:.0f} steps/s")
        print(line, flush=True)
    if args.fly:
        fly_all(rows)
    return 0


def fly_all(rows: list[tuple[str, dict]]) -> None:
    """Every solved query of every profile flown; a line per flight and a tally per profile."""
    print("\nevery solved query flown in one process (simulate, upload_plan): end, hops, goal error, terrain")
    for path, row in rows:
        flights = []
        for k, (start, goal, seed) in enumerate(row["solved_queries"]):
            flight = fly(path, start, goal, seed)
            flights.append(flight)
            error = flight["goal_error_m"]
            print(f"{row['profile']:<22} query {k:>2}: {flight['end']:<12} {flight['hops']:>4} hops, goal error "
                  f"{'-' if error is None else f'{error:.3f}'} m of {flight['tolerance_m']:g}, "
                  f"terrain {'held' if flight['terrain_break'] is None else 'BROKEN: ' + flight['terrain_break']}, "
                  f"{flight['sim_s']:.0f} s sim in {flight['cpu_s']:.1f} s CPU", flush=True)
            if not flight["success"] or flight["terrain_break"] is not None:
                print(f"{'':<22} payload ({start[0]:.2f}, {start[1]:.2f}) to ({goal[0]:.2f}, {goal[1]:.2f}), "
                      f"planner.seed {seed}: {flight['why']}", flush=True)
        good = sum(1 for f in flights if f["success"] and f["terrain_break"] is None)
        print(f"{row['profile']:<22} flown {len(flights)}: {good} succeeded with the terrain invariant held",
              flush=True)


if __name__ == "__main__":
    sys.exit(main())
