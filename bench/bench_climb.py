"""Issue 2's speed figures: the in-process climb, 50 systems stepped together, one hop optimization.

Run: .venv/bin/python bench/bench_climb.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from machine import machine_description, median_of  # noqa: E402

from craterhaul.app.mission import run_mission  # noqa: E402
from craterhaul.model import PhysicalConstants  # noqa: E402
from craterhaul.profile import load_profile  # noqa: E402
from craterhaul.statics import formation_slots, node_positions_body  # noqa: E402
from fsw.hop import HopOptimizer, wait_for_native  # noqa: E402
from sim_hil.batch import BatchDynamics  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def climb(profile_name: str, repeats: int) -> None:
    profile = load_profile(ROOT / "mission_profiles" / f"{profile_name}.toml")
    run_mission(profile)  # build the solvers out of the timing
    # Time the warm-cache case: a cold cache compiles the hop NLP (about 15 s, in the background).
    if not wait_for_native():
        print("  (no native hop NLP: hops solved interpreted)")
    ratios, walls, hop_ms = [], [], []
    for _ in range(repeats):
        summary = run_mission(profile).summary
        ratios.append(summary["sim_time_s"] / summary["wall_time_s"])
        walls.append(summary["wall_time_s"])
        hop_ms.append(summary["hop_solve_ms_median"])
    print(f"{profile_name}: {summary['sim_time_s']:.1f} s of sim, wall median {np.median(walls):.2f} s "
          f"-> {np.median(ratios):.0f}x real time (runs: {', '.join(f'{r:.0f}x' for r in ratios)}); "
          f"physics {profile.simulation.physics_rate_hz:g} Hz, flight software {profile.simulation.fsw_rate_hz:g} Hz, "
          f"hop solve median {np.median(hop_ms):.1f} ms; success {summary['success']}")


def batch(systems: int, repeats: int) -> None:
    profile = load_profile(ROOT / "mission_profiles" / "climb_up_15deg.toml")
    constants = PhysicalConstants.from_profile(profile)
    nodes = node_positions_body(profile.robots.attach_angles_deg, profile.payload.radius_m)
    dynamics = BatchDynamics(3, systems, 1e-3, 20)
    rng = np.random.default_rng(0)

    def reset() -> None:
        for b in range(systems):
            dynamics.constants[b] = constants.as_vector()
            dynamics.nodes[b] = nodes
            slots = formation_slots([3.0, 2.0], nodes, constants) + rng.normal(0, 0.05, (3, 2))
            dynamics.view("r")[b] = np.column_stack([slots, np.full(3, 0.05)])
            dynamics.view("R")[b] = [3.0, 2.0, 0.0]
            dynamics.view("hold")[b] = 0.0
            dynamics.thrust[b] = rng.normal(0, 2.0, (3, 3))

    sim_seconds = 10.0
    intervals = int(sim_seconds / (1e-3 * 20))

    def measure() -> float:
        reset()
        began = time.perf_counter()
        for _ in range(intervals):
            dynamics.advance()
        return systems * sim_seconds / (time.perf_counter() - began)

    rate, values = median_of(repeats, measure)
    print(f"{systems} systems stepped together at 1 kHz: {rate:,.0f} system-seconds per wall second "
          f"(runs: {', '.join(f'{v:,.0f}' for v in values)})")


def hops(repeats: int) -> None:
    profile = load_profile(ROOT / "mission_profiles" / "climb_up_15deg.toml")
    constants = PhysicalConstants.from_profile(profile)
    hop = profile.hop
    node = np.array([3.5, 2.87, 0.0])
    for solver in ("fatrop", "ipopt"):
        rng = np.random.default_rng(1)
        arguments = (constants, profile.robots.thrust_max_n, hop.duration_s, hop.intervals, hop.clearance_m)
        HopOptimizer(*arguments, solver=solver)
        wait_for_native()
        first, next_hop = [], []
        for _ in range(repeats * 10):
            optimizer = HopOptimizer(*arguments, solver=solver)
            start = np.array([4.04, 3.80, 0.0]) + np.append(rng.normal(0, 0.01, 2), 0)
            target = np.array([4.05, 4.09, 0.0])
            first.append(optimizer.solve(start, target, node, warm=False).solve_time_s)
            # The next hop of the same robot: one gait step further, the payload followed (IPOPT starts it
            # from the first hop's solution; fatrop starts every hop from the straight-line guess).
            shift = np.array([0.0, 0.29, 0.0]) + np.append(rng.normal(0, 0.01, 2), 0)
            next_hop.append(optimizer.solve(start + shift, target + shift, node + shift, warm=True).solve_time_s)
        kind = "warm-started" if solver == "ipopt" else "from the guess"
        print(f"hop optimization, {solver} ({hop.intervals} intervals): "
              f"first hop median {np.median(first) * 1e3:.1f} ms, "
              f"next hop ({kind}) median {np.median(next_hop) * 1e3:.1f} ms "
              f"(p90 {np.percentile(next_hop, 90) * 1e3:.1f} ms) over {len(next_hop)} hops")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"machine: {machine_description()}")
    climb("climb_up_15deg", args.repeats)
    climb("climb_down_15deg", args.repeats)
    batch(50, args.repeats)
    hops(args.repeats)


if __name__ == "__main__":
    main()
