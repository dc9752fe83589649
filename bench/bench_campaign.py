"""Benchmark of seeded campaigns on Dask (issue 16).

1. Throughput (runs/s) of in-process campaign runs on a local cluster of 1 and of 2 workers, alternated
   in one call (1, 2, 1, 2, ...): each measure starts its cluster and warms every worker (a 2 s run
   that loads the native plant and the hop solver) before the clock starts, then times --runs-each
   whole runs of the profile, drawn by the campaign's seed from its [campaign] ranges (the same runs
   for both worker counts). Prints every measure, the medians and their ratio. Target: >= 1.7.
2. The wall time of a whole `craterhaul campaign PROFILE --runs 200` in process (the command itself,
   cluster start-up, outputs and figures included), and its figures. Target: < 5 minutes on 2 cores.
The profile is used as it is: nothing shortened but what its own [campaign] says.
Usage: bench_campaign.py [PROFILE] [--rounds N] [--runs-each N] [--campaign-runs N] [--skip-throughput]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_description  # noqa: E402

from craterhaul.app.campaign import campaign_seed, draw_runs, run_campaign, run_in_process  # noqa: E402
from craterhaul.app.cli import main as craterhaul  # noqa: E402
from craterhaul.app.cluster import dask_client  # noqa: E402
from craterhaul.profile import Profile, load_profile  # noqa: E402


def warm(profile: Profile) -> None:
    """On a worker: one 2 s run, so the native plant and the hop solver are loaded before the clock starts."""
    short = dataclasses.replace(profile, campaign=dataclasses.replace(profile.campaign, time_limit_s=2.0))
    run_in_process(short, draw_runs(short, 1, 0)[0])


def throughput(profile: Profile, workers: int, runs: int) -> float:
    """Runs per second of `runs` campaign runs on a warmed local cluster of `workers` processes."""
    specs = draw_runs(profile, runs, campaign_seed(profile))
    with dask_client(None, workers) as client:
        client.wait_for_workers(workers, timeout=120)
        client.run(warm, profile)
        began = time.perf_counter()
        rows = run_campaign(client, profile, specs)
        elapsed = time.perf_counter() - began
    errors = sum(1 for row in rows if row["error"])
    cpu = sum(row.get("cpu_time_s") or 0.0 for row in rows)
    print(f"  {workers} worker(s): {runs} runs in {elapsed:.1f} s = {runs / elapsed:.3f} runs/s; the runs' CPU "
          f"{cpu:.1f} s ({cpu / runs:.2f} s a run, {cpu / elapsed:.2f} cores busy), longest run "
          f"{max(row['wall_time_s'] for row in rows):.1f} s, load average {os.getloadavg()[0]:.1f}"
          f"{f', {errors} with an error' if errors else ''}", flush=True)
    return runs / elapsed


def whole_campaign(profile_path: str, runs: int, keep: Path | None = None) -> None:
    with tempfile.TemporaryDirectory(prefix="bench-campaign-") as work:
        out = keep if keep is not None else Path(work) / "out"
        began = time.perf_counter()
        code = craterhaul(["campaign", profile_path, "--runs", str(runs), "--out", str(out), "--quiet"])
        elapsed = time.perf_counter() - began
        summary = json.loads((out / "campaign.json").read_text())
    figures = summary["figures"]
    cpu = sum(row.get("cpu_time_s") or 0.0 for row in summary["runs"])
    print(f"  the runs' CPU {cpu:.0f} s ({cpu / runs:.2f} s a run), load average {os.getloadavg()[0]:.1f} at the end")
    print(f"{runs}-run in-process campaign of {summary['profile']} on {summary['worker_threads']} local workers: "
          f"{elapsed:.1f} s wall ({elapsed / 60:.2f} min), exit {code}, target < 300 s")
    print(f"  succeeded {figures['succeeded']}/{figures['runs']}, errors {figures['errors']}, most released at once "
          f"{figures['max_released_at_once']}, largest payload fall-back {figures['max_payload_fall_back_m']} m, "
          f"longest detection latency {figures['max_detection_latency_s']} s, {figures['slips']} slips, "
          f"{figures['failed_grips']} failed grips")
    for kind, entry in figures["by_kind"].items():
        print(f"  {kind:20s} {entry['succeeded']:4d}/{entry['runs']:<4d} {100 * entry['success_rate']:5.1f}%")
    ends: dict[str, int] = {}
    for row in summary["runs"]:
        ends[row["end"]] = ends.get(row["end"], 0) + 1
    print("  ends: " + ", ".join(f"{end} {count}" for end, count in sorted(ends.items())))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("profile", nargs="?", default="mission_profiles/climb_up_15deg.toml")
    parser.add_argument("--rounds", type=int, default=2, help="alternations of 1 and 2 workers")
    parser.add_argument("--runs-each", type=int, default=8, help="runs per throughput measure")
    parser.add_argument("--campaign-runs", type=int, default=200)
    parser.add_argument("--skip-throughput", action="store_true")
    parser.add_argument("--skip-campaign", action="store_true")
    parser.add_argument("--keep", type=Path, default=None, metavar="DIR",
                        help="keep the whole campaign's outputs (campaign.json, .csv, figures) in DIR (new)")
    args = parser.parse_args()
    profile = load_profile(args.profile)
    print(f"machine: {machine_description()}")
    print(f"profile: {args.profile}, [campaign] as given (fault kinds {', '.join(profile.campaign.fault_kinds)}; "
          f"time limit {profile.campaign.time_limit_s or profile.mission.time_limit_s:g} s of sim)", flush=True)
    if not args.skip_throughput:
        rates: dict[int, list[float]] = {1: [], 2: []}
        for round_number in range(args.rounds):
            print(f"round {round_number + 1}:", flush=True)
            for workers in (1, 2):
                rates[workers].append(throughput(profile, workers, args.runs_each))
        one, two = statistics.median(rates[1]), statistics.median(rates[2])
        print(f"throughput median: 1 worker {one:.3f} runs/s, 2 workers {two:.3f} runs/s, ratio {two / one:.2f} "
              "(target >= 1.7)", flush=True)
    if not args.skip_campaign:
        whole_campaign(args.profile, args.campaign_runs, args.keep)
    return 0


if __name__ == "__main__":
    sys.exit(main())
