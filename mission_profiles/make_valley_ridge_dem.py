"""Write the DEMs of two mission profiles, map frame (+y up-slope), cells 0.06 m by 0.08 m (not square).

valley_ridge.npz (valley_ridge_dem.toml): a 20 deg slope 16 m x 15 m with two valleys and a ridge running up
it (Gaussian troughs and crest, meandering), a shallow bench across and seeded 1 cm roughness.
broad_valley.npz (valley_turn.toml): an 8 deg slope with one broad valley 1.5 m deep, whose flanks turn the
fall line more than 60 deg from straight down the slope: a team that rests the payload on a flank faces
across the slope, so its goal needs a turn.
Deterministic: `python mission_profiles/make_valley_ridge_dem.py` rewrites the same files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

DX, DY = 0.06, 0.08  # m: cells that are not square, as real DEMs often have


def roughness(x: np.ndarray, y: np.ndarray, seed: int, rms_m: float = 0.01) -> np.ndarray:
    rng = np.random.default_rng(seed)
    z = np.zeros_like(x)
    for _ in range(16):
        k = rng.uniform(2 * np.pi / 3.0, 2 * np.pi / 0.5)
        a = rng.uniform(0, 2 * np.pi)
        z += rms_m / 2.0 * np.sin(k * (np.cos(a) * x + np.sin(a) * y) + rng.uniform(0, 2 * np.pi))
    return z


def valley_ridge(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    meander = 0.6 * np.sin(y / 3.0)
    z = y * np.tan(np.radians(20.0))
    z -= 0.45 * np.exp(-(((x - 4.0 - meander) / 1.5) ** 2))  # valley on the left
    # a ridge (sharper ones fold the payload over: docs/planning.md)
    z += 0.25 * np.exp(-(((x - 8.0 + 0.5 * meander) / 1.7) ** 2))
    z -= 0.45 * np.exp(-(((x - 12.0 + meander) / 1.6) ** 2))  # valley on the right
    z -= 0.15 * np.tanh((y - 8.0) / 0.8)  # a shallow bench across the slope
    return z + roughness(x, y, 3)


def broad_valley(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    z = y * np.tan(np.radians(8.0))
    z -= 1.5 * np.exp(-(((x - 8.0) / 3.0) ** 2))
    return z + roughness(x, y, 4, 0.005)


def write(name: str, surface, size_m: tuple[float, float]) -> None:
    xs = np.arange(int(round(size_m[0] / DX)) + 1) * DX
    ys = np.arange(int(round(size_m[1] / DY)) + 1) * DY
    gx, gy = np.meshgrid(xs, ys)
    path = Path(__file__).with_name(name)
    np.savez_compressed(path, heights=surface(gx, gy), cell_size_m=np.array([DX, DY]), origin_m=np.array(0.0))
    print(f"wrote {path}: {len(ys)} x {len(xs)} nodes, cells {DX} m by {DY} m")


def main() -> None:
    write("valley_ridge.npz", valley_ridge, (16.0, 15.0))
    write("broad_valley.npz", broad_valley, (16.0, 16.0))


if __name__ == "__main__":
    main()
