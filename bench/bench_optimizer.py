"""Benchmark of configuration design (issue 7): the paper's NSGA-II run with real climb simulations.

alpha 15 deg (24 bits), population 50, 21 generations, every fitness a simulated climb of the
profile's team on the batched plant. Prints the machine, then one line per repeat and the median.
Budget: 60 s on a 2-core machine. Usage: bench_optimizer.py [PROFILE] [--repeat N] [--workers N]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import dataclasses  # noqa: E402

import numpy as np  # noqa: E402
from machine import cpu_model  # noqa: E402

from craterhaul.profile import load_profile  # noqa: E402
from ground.optimizer import optimize_configuration  # noqa: E402


def machine() -> str:
    model = cpu_model()
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    return f"{model}, {os.cpu_count()} cores, Python {platform.python_version()}, load average {load}"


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
    for repeat in range(args.repeat):
        began, cpu = time.perf_counter(), time.process_time()
        result = optimize_configuration(profile)
        elapsed = time.perf_counter() - began
        times.append(elapsed)
        best = result.best_genotype
        print(f"run {repeat + 1}: {elapsed:.1f} s wall ({time.process_time() - cpu:.1f} s parent CPU), "
              f"{result.evaluations} evaluations, {result.simulated} climbs simulated "
              f"({elapsed / max(result.simulated, 1) * 1e3:.0f} ms each), front {len(result.genotypes)}, "
              f"best {np.flatnonzero(best) * 15} fitness {result.fitness[result.best]:.3f}", flush=True)
    print(f"median: {statistics.median(times):.1f} s (budget 60 s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
