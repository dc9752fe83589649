"""Speed of the grip model (issue 3): median of several repeats, with the machine it ran on.

Budgets: analysing a 1024 x 1024 surface for three tip radii < 2 s; a 1,000-landing capacity
distribution (model built from a fresh surface, then 1,000 grip attempts) < 1 s.
Exit status 1 if a budget is exceeded.
"""

from __future__ import annotations

import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import scipy

from sim_hil.grip.capacity import GripCapacityModel, landing_capacity_n
from sim_hil.grip.engagement import engage
from sim_hil.grip.materials import MATERIALS
from sim_hil.grip.surface import height_field

REPEATS = 5


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def median_time(work: Callable[[], object], repeats: int = REPEATS) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        work()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> int:
    print(f"machine: {cpu_model()}, {os.cpu_count()} cores; python {platform.python_version()}, "
          f"numpy {np.__version__}, scipy {scipy.__version__}; median of {REPEATS} repeats")
    spacing, tips = 5.0, (10.0, 50.0, 100.0)
    heights = height_field(100.0, 100.0, (1024, 1024), spacing, seed=1)
    generate = median_time(lambda: height_field(100.0, 100.0, (1024, 1024), spacing, seed=1))

    def analyse() -> None:
        for radius in tips:
            engagement = engage(heights, spacing, radius, friction=0.3, load_angle_deg=0.0)
            landing_capacity_n(heights, spacing, engagement, MATERIALS["basalt"], 1000.0)

    analysis = median_time(analyse)
    print(f"surface 1024x1024 (100 um RMS, 100 um correlation, 5 um grid): generate {generate:.3f} s")
    print(f"analyse it for r_s = 10, 50, 100 um (traced surface, psi, grip points, r_a, f_max, drag): "
          f"{analysis:.3f} s  (budget 2 s)")

    results = {"analysis": (analysis, 2.0)}
    for correlation in (100.0, 500.0):
        def distribution(correlation: float = correlation) -> np.ndarray:
            model = GripCapacityModel.from_surface(100.0, correlation, "basalt", 25.0, 40, seed=1)
            return model.sample(1000, np.random.default_rng(1))

        seconds = median_time(distribution)
        model = GripCapacityModel.from_surface(100.0, correlation, "basalt", 25.0, 40, seed=1)
        grid = model.parameters["grid"]
        print(f"1,000-landing f_load distribution, r_s 25 um, 40 spines, correlation {correlation:g} um "
              f"({grid[0]}x{grid[1]} at {model.parameters['spacing_um']:g} um, surface included): "
              f"{seconds:.3f} s  (budget 1 s)")
        results[f"distribution_{correlation:g}"] = (seconds, 1.0)
    rng = np.random.default_rng(2)
    per_draw = median_time(lambda: [model.draw(rng) for _ in range(10000)]) / 10000
    print(f"one draw(): {per_draw * 1e6:.1f} us")
    over = [name for name, (seconds, budget) in results.items() if seconds > budget]
    if over:
        print(f"OVER BUDGET: {', '.join(over)}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
