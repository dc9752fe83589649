"""Issue 4's speed figures: the lockstep SIL against the bare Zenoh lockstep floor, in one call.

Runs `craterhaul sil` for real (plant, N robot processes, ground station recording run.mcap) at
100 Hz flight software and 1 kHz physics, with each command delay asked for (0: strict lockstep;
1: a command acts one frame later, two frames in flight), reads the plant's lockstep statistics, then
measures the bare floor with the same robot count and frames in flight
(`bench_lockstep_floor.measure_floor`). Then the same with 12 robots.

Run: .venv/bin/python bench/bench_sil.py [--sim-seconds 60]
     .venv/bin/python bench/bench_sil.py --robots 3 --delays 0 --baseline /path/to/old/checkout  (before/after)
     .venv/bin/python bench/bench_sil.py --terrain crater_wall_traverse  (terrain against the plane climb, issue 15)
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_lockstep_floor import measure_floor  # noqa: E402
from machine import machine_description  # noqa: E402

from craterhaul.profile import dump_toml  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def cli_of(tree: Path) -> list[str]:
    """How to start `craterhaul` from a source tree: this one, or an older checkout (the CLI moved)."""
    module = "craterhaul.app.cli" if (tree / "craterhaul" / "app" / "cli.py").exists() else "craterhaul.cli"
    return [sys.executable, "-m", module]


def sil_run(robots: int, sim_seconds: float, workdir: Path, delay: int = 0, tree: Path = ROOT,
            profile_name: str = "climb_up_15deg") -> dict:
    """One `craterhaul sil` run of one of the tree's own profiles (climb_up_15deg), changed for the bench."""
    data = tomllib.loads((tree / "mission_profiles" / f"{profile_name}.toml").read_text())
    data["simulation"]["fsw_rate_hz"] = 100.0
    data["simulation"]["command_delay_frames"] = delay
    data["mission"]["time_limit_s"] = sim_seconds
    data["mission"]["name"] = f"bench_sil_{robots}"
    data["robots"]["count"] = robots
    if robots != 3:
        data["robots"]["attach_angles_deg"] = [float(a) for a in np.linspace(40.0, 140.0, robots)]
    tag = ("ours" if tree == ROOT else "baseline") + f"_{profile_name}"
    profile = workdir / f"bench_{robots}_{delay}_{tag}.toml"
    profile.write_text(dump_toml(data))
    out = workdir / f"out_{robots}_{delay}_{tag}"
    shutil.rmtree(out, ignore_errors=True)
    # An older tree runs with its own sources first on the path (its children inherit it).
    env = {**os.environ, "PYTHONPATH": str(tree)} if tree != ROOT else None
    subprocess.run([*cli_of(tree), "sil", str(profile), "--out", str(out), "--quiet"],
                   capture_output=True, text=True, timeout=1800, env=env, cwd=tree)
    for line in (out / "logs" / "plant.log").read_text().splitlines():
        if line.startswith("plant-stats "):
            stats = json.loads(line.split(" ", 1)[1])
            stats["realtime_factor"] = stats["sim_s"] / stats["wall_s"]
            return stats
    raise RuntimeError(f"no plant statistics in {out / 'logs' / 'plant.log'}")


def alternated(sides: dict[str, object], pairs: int, run) -> dict[str, list[float]]:
    """frames/s of `run(side)` for each side, the sides alternated pair by pair in one call (the machine's
    speed drifts within minutes); a run where robots left the team is printed and not counted."""
    rates: dict[str, list[float]] = {label: [] for label in sides}
    labels = list(sides)
    for pair in range(pairs):
        for label in labels if pair % 2 == 0 else labels[::-1]:
            stats = run(sides[label])
            clean = not (stats["robots_lost"] or stats["departures"])
            if clean:
                rates[label].append(stats["frames_per_s"])
            print(f"pair {pair + 1}: {label:24s} {stats['frames_per_s']:,.0f} frames/s"
                  f"{'' if clean else ' (robots left the team: not counted)'}", flush=True)
    return rates


def compare(baseline: Path, robots: int, delay: int, sim_seconds: float, pairs: int) -> None:
    """This tree against `baseline`, alternated in one call."""
    with tempfile.TemporaryDirectory() as scratch:
        rates = alternated({"ours": ROOT, "baseline": baseline}, pairs,
                           lambda tree: sil_run(robots, sim_seconds, Path(scratch), delay, tree))
    ours, theirs = rates["ours"], rates["baseline"]
    print(f"{robots} robots, command delay {delay}, {sim_seconds:g} s of sim, {pairs} alternated pairs: "
          f"ours median {np.median(ours):,.0f} frames/s, baseline ({baseline}) median {np.median(theirs):,.0f}; "
          f"ratio {np.median(ours) / np.median(theirs):.3f}")


def compare_terrain(terrain_profile: str, sim_seconds: float, pairs: int) -> None:
    """The SIL on a terrain profile against the plane climb, 3 robots, same rates and sim time, alternated in
    one call: the terrain's cost per frame (contact on the local normal, the hop over the terrain)."""
    with tempfile.TemporaryDirectory() as scratch:
        rates = alternated({"climb_up_15deg": "climb_up_15deg", terrain_profile: terrain_profile}, pairs,
                           lambda name: sil_run(3, sim_seconds, Path(scratch), 0, ROOT, name))
    plane, terrain = rates["climb_up_15deg"], rates[terrain_profile]
    print(f"3 robots, 100 Hz, {sim_seconds:g} s of sim, {pairs} alternated pairs: {terrain_profile} median "
          f"{np.median(terrain):,.0f} frames/s, climb_up_15deg (plane) median {np.median(plane):,.0f}; "
          f"ratio {np.median(terrain) / np.median(plane):.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sim-seconds", type=float, default=60.0)
    parser.add_argument("--robots", type=int, nargs="*", default=[3, 12])
    parser.add_argument("--delays", type=int, nargs="*", default=[0, 1],
                        help="simulation.command_delay_frames to run (1 keeps two frames in flight)")
    parser.add_argument("--baseline", type=Path, help="another checkout (e.g. a git worktree of an older commit) "
                        "to alternate with this tree, for a before/after ratio in one call")
    parser.add_argument("--pairs", type=int, default=5, help="with --baseline or --terrain: alternated pairs of runs")
    parser.add_argument("--terrain", metavar="PROFILE", help="a terrain profile of mission_profiles/ (its stem) to "
                        "alternate with the plane climb, for the terrain's frames/s ratio in one call")
    args = parser.parse_args()
    print(f"machine: {machine_description()}")
    if args.terrain:
        compare_terrain(args.terrain, args.sim_seconds, args.pairs)
        return
    if args.baseline:
        for robots in args.robots:
            for delay in args.delays:
                compare(args.baseline.resolve(), robots, delay, args.sim_seconds, args.pairs)
        return
    with tempfile.TemporaryDirectory() as scratch:
        for robots in args.robots:
            rates = {}
            for delay in args.delays:
                ours = sil_run(robots, args.sim_seconds, Path(scratch), delay)
                for _ in range(2):
                    if not (ours["robots_lost"] or ours["departures"]):
                        break
                    # A robot whose liveliness lapsed (a process starved of CPU past the 1 s lease) leaves
                    # the team, and the plant then runs on without waiting for it: such a rate says nothing.
                    print(f"   ({robots} robots, command delay {delay}: {ours['departures']} departure(s) from the "
                          f"team mid-run, {ours['robots_lost']} robot(s) out of it at the end; "
                          f"{ours['frames_per_s']:,.0f} frames/s does not count; running it again)", flush=True)
                    ours = sil_run(robots, args.sim_seconds, Path(scratch), delay)
                if ours["robots_lost"] or ours["departures"]:
                    print(f"   ({robots} robots, command delay {delay}: robots left the team in three runs; "
                          "no figure)", flush=True)
                    continue
                rates[delay] = ours["frames_per_s"]
                print(f"{robots} robots, 100 Hz flight software, 1 kHz physics, ground recording, command delay "
                      f"{delay}: {ours['frames_per_s']:,.0f} lockstep frames/s = {ours['realtime_factor']:.1f}x "
                      f"real time; round trip per frame median {ours['round_trip_median_us']:.0f} us, "
                      f"p99 {ours['round_trip_p99_us']:.0f} us; lost {ours['lost_frames']}, "
                      f"repeated {ours['repeated_replies']}", flush=True)
            # The floors after our runs, in the same call: strict lockstep, and with the frames in flight
            # that a command delay gives (delay + 1).
            floors = {}
            for depth in sorted({1, *(delay + 1 for delay in args.delays)}):
                try:
                    floor = measure_floor(robots=robots, steps=2000, repeats=3, depth=depth)
                except RuntimeError as error:  # a robot not up in 30 s on a loaded machine: once more
                    print(f"   (floor run failed: {error}; running it again)", flush=True)
                    floor = measure_floor(robots=robots, steps=2000, repeats=3, depth=depth)
                floors[depth] = floor["steps_per_s"]
                print(f"   bare Zenoh floor, 1 + {robots} processes, {depth} frame{'s' if depth > 1 else ''} in "
                      f"flight: {floor['steps_per_s']:,.0f} steps/s (step median {floor['round_trip_median_us']:.0f}"
                      f" us, p99 {floor['round_trip_p99_us']:.0f} us)", flush=True)
            for delay, rate in rates.items():
                print(f"   command delay {delay}: ours is {rate / floors[delay + 1]:.2f} of the floor with as many "
                      f"frames in flight ({rate / floors[1]:.2f} of the strict floor)")


if __name__ == "__main__":
    main()
