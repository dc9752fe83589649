"""Benchmark of configuration design (issue 7): the paper's NSGA-II run with real climb simulations.

alpha 15 deg (24 bits), population 50, 21 generations, every fitness a simulated climb of the
profile's team on the batched plant. Prints the machine, then one line per repeat (wall time, CPU
of the parent and of the workers, the load average after it) and the median. Every repeat starts
with empty in-process caches, so it pays what a fresh `craterhaul optimize` pays with a warm disk
cache (C generation for the cache key, loading the shared objects); a cold disk cache adds the
compiles (about 0.4-6 s per robot bucket). Budget: 60 s on a 2-core machine.
Usage: bench_optimizer.py [PROFILE] [--repeat N] [--workers N]
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import dataclasses  # noqa: E402

import numpy as np  # noqa: E402
from machine import cpu_model  # noqa: E402

from craterhaul.app import fitness_climb  # noqa: E402
from craterhaul.app.optimizer import optimize_configuration  # noqa: E402
from craterhaul.profile import load_profile  # noqa: E402


def load_average() -> str:
    return ", ".join(f"{v:.1f}" for v in os.getloadavg())


def machine() -> str:
    return f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}, load average {load_average()}"


def clear_caches() -> None:
    """Forget the native climbs this process built or loaded (the disk cache stays)."""
    for cache in (fitness_climb.frame_functions, fitness_climb.climb_expression, fitness_climb.climb_function):
        cache.cache_clear()


def children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("profile", nargs="?", default="mission_profiles/climb_up_15deg.toml")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--workers", type=int, default=None)
    args = parser.parse_args()
    profile = load_profile(args.profile)
    optimizer = dataclasses.replace(profile.optimizer, node_angle_deg=15.0, population=50, generations=21,
                                    **({"workers": args.workers} if args.workers else {}))
    profile = dataclasses.replace(profile, optimizer=optimizer)
    print(f"machine: {machine()}")
    print(f"profile: {args.profile}, alpha 15 deg, population 50, 21 generations, "
          f"{optimizer.workers} workers, fuel budget {optimizer.fuel_budget_n_s:g} N s")
    times = []
    cpus = []
    for repeat in range(args.repeat):
        clear_caches()
        began, cpu, workers_cpu = time.perf_counter(), time.process_time(), children_cpu()
        result = optimize_configuration(profile)  # the worker pool is shut down (and reaped) at its end
        elapsed = time.perf_counter() - began
        parent, children = time.process_time() - cpu, children_cpu() - workers_cpu
        times.append(elapsed)
        cpus.append(parent + children)
        best = result.best_genotype
        print(f"run {repeat + 1}: {elapsed:.1f} s wall, CPU {parent:.1f} s parent + {children:.1f} s workers, "
              f"{result.evaluations} evaluations, {result.simulated} climbs simulated, "
              f"{result.simulated / elapsed:.1f} climbs/s wall, {result.simulated / (parent + children):.1f} "
              f"per CPU s, "
              f"front {len(result.genotypes)}, best {np.flatnonzero(best) * 15} "
              f"fitness {result.fitness[result.best]:.3f}; load average after: {load_average()}", flush=True)
    print(f"median: {statistics.median(times):.1f} s wall, {statistics.median(cpus):.1f} s CPU "
          f"(budget 60 s wall) over {len(times)} run(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
