"""In-process mission speed (issues 15 and 16): sim time over wall time, and CPU seconds a run.

Each measure is a fresh worker process (`--worker`) that imports the code of one tree, runs the profile
once as `craterhaul simulate` does in a new process (the "first" run: the plant's and the hop solver's
in-process builds included, the native disk cache warm), waits for the hop NLP's native build, then runs it
`--runs` times more (the "warm" runs: what each run of an in-process campaign costs a worker). With
`--before TREE` (a git worktree of the old code, e.g. `git worktree add /tmp/before HEAD`) the measures
alternate old, new, old, new, ... in one call, so both see the same load; the ratios compare them.
Every run's hops and final payload position are printed, so a speed-up that changes results shows.

Usage: bench_inprocess.py [PROFILE ...] [--runs N] [--rounds N] [--before TREE] [--after TREE]
(default profiles: climb_up_15deg, crater_wall_traverse)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DEFAULT_PROFILES = ("climb_up_15deg", "crater_wall_traverse")


def worker(root: str, profile_name: str, runs: int) -> None:
    """In this process: the first run and `runs` warm runs of one profile with the code of `root`; one JSON
    line per run on stdout."""
    sys.path.insert(0, root)
    from craterhaul.app.mission import run_mission
    from craterhaul.profile import load_profile
    from fsw.hop import wait_for_native

    profile = load_profile(Path(root) / "mission_profiles" / f"{profile_name}.toml")
    for index in range(runs + 1):
        cpu = time.process_time()
        summary = run_mission(profile).summary
        cpu = time.process_time() - cpu
        print(json.dumps({"kind": "first" if index == 0 else "warm", "sim_s": summary["sim_time_s"],
                          "wall_s": summary["wall_time_s"], "cpu_s": cpu, "hops": summary["hops"],
                          "success": summary["success"], "payload": summary["payload_final"],
                          "planning_s": (summary.get("plan") or {}).get("planning_s")}), flush=True)
        if index == 0:
            wait_for_native()


def measure(tree: Path, profile: str, runs: int) -> list[dict]:
    """One worker process on `tree`'s code; its runs."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    done = subprocess.run([sys.executable, str(HERE / "bench_inprocess.py"), "--worker", str(tree), profile,
                           "--runs", str(runs)], env=env, capture_output=True, text=True, check=True)
    return [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]


def describe(label: str, rows: list[dict]) -> dict:
    first = [r for r in rows if r["kind"] == "first"]
    warm = [r for r in rows if r["kind"] == "warm"]
    figures = {"first_ratio": statistics.median(r["sim_s"] / r["wall_s"] for r in first),
               "warm_ratio": statistics.median(r["sim_s"] / r["wall_s"] for r in warm),
               "warm_cpu_s": statistics.median(r["cpu_s"] for r in warm),
               "warm_cpu_min_s": min(r["cpu_s"] for r in warm),
               "first_cpu_s": statistics.median(r["cpu_s"] for r in first)}
    results = sorted({(r["hops"], r["success"], tuple(r["payload"])) for r in rows})
    planning = [r["planning_s"] for r in rows if r["planning_s"] is not None]
    each_first = ", ".join(f"{r['sim_s'] / r['wall_s']:.1f}" for r in first)
    print(f"  {label}: first run {figures['first_ratio']:.1f}x real time (median of {len(first)}: "
          f"{each_first}; CPU {figures['first_cpu_s']:.2f} s), warm runs "
          f"{figures['warm_ratio']:.1f}x, CPU {figures['warm_cpu_s']:.2f} s a run (median of {len(warm)}; "
          f"least {figures['warm_cpu_min_s']:.2f} s)"
          f"{f', planning {statistics.median(planning):.2f} s' if planning else ''}")
    for hops, success, payload in results:
        print(f"    hops {hops}, success {success}, payload final {list(payload)}")
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("profiles", nargs="*", default=list(DEFAULT_PROFILES))
    parser.add_argument("--runs", type=int, default=3, help="warm runs in each worker process")
    parser.add_argument("--rounds", type=int, default=3, help="worker processes per tree and profile")
    parser.add_argument("--before", type=Path, default=None, help="a worktree of the old code, alternated")
    parser.add_argument("--after", type=Path, default=None, help="a worktree of the new code (default: this tree)")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        worker(args.worker, args.profiles[0], args.runs)
        return
    sys.path.insert(0, str(HERE))
    from machine import machine_description

    print(machine_description(), flush=True)
    after = args.after.resolve() if args.after else ROOT
    trees = [("before", args.before.resolve()), ("after", after)] if args.before else [("now", after)]
    for profile in args.profiles:
        print(f"{profile}: {args.rounds} rounds of 1 first + {args.runs} warm runs a process", flush=True)
        rows: dict[str, list[dict]] = {label: [] for label, _ in trees}
        for _ in range(args.rounds):
            for label, tree in trees:
                rows[label] += measure(tree, profile, args.runs)
        figures = {label: describe(label, rows[label]) for label, _ in trees}
        if args.before:
            before, after = figures["before"], figures["after"]
            print(f"  after / before: first run {after['first_ratio'] / before['first_ratio']:.2f}x (CPU "
                  f"{after['first_cpu_s'] / before['first_cpu_s']:.2f}), warm runs "
                  f"{after['warm_ratio'] / before['warm_ratio']:.2f}x, CPU a run "
                  f"{after['warm_cpu_s'] / before['warm_cpu_s']:.2f} (least: "
                  f"{after['warm_cpu_min_s'] / before['warm_cpu_min_s']:.2f})")
        print(f"  load average after: {os.getloadavg()[0]:.2f}", flush=True)


if __name__ == "__main__":
    main()
