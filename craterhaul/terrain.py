"""Terrain: digital elevation models for planning (ground) and for contact (plant).

A `Terrain` is a regular grid of heights z(x, y) in the slope frame of the paper (x across, y up-slope,
metres), with the slope map and the obstacle map the planner needs (paper section VIII: "steep
gradients were marked as obstacles"). It comes from a height-map file (.npy, .npz, GeoTIFF where
rasterio is importable), a triangle mesh (.obj, ascii .ply) rasterised onto the grid, a tilted plane, or
a synthetic crater evaluated analytically at the grid's points, so a 5 cm patch of a 750 m crater
never needs the whole crater at 5 cm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

from craterhaul.errors import UserError

if TYPE_CHECKING:
    from craterhaul.profile import Profile

ArrayLike = np.ndarray | float


# --------------------------------------------------------------------------------------------
# The terrain grid and its queries


@dataclass
class Terrain:
    """Heights on grid nodes: heights[j, i] is z at (x0 + i * cell, y0 + j * cell).

    slope_limit_deg: cells steeper than this (averaged over `footprint_m`, the robot's contact
    patch) are obstacles. max_step_m over step_span_m: cells from which the ground rises or falls
    more than max_step_m within one hop of length step_span_m are obstacles too (ledges and
    boulders that a slope average smooths away). NaN heights (no data) are obstacles.
    """

    heights: np.ndarray
    cell_size_m: float
    origin_m: tuple[float, float] = (0.0, 0.0)
    slope_limit_deg: float = 35.0
    max_step_m: float = 0.3
    step_span_m: float = 0.5
    footprint_m: float = 0.3
    source: str = "array"
    _slope: np.ndarray | None = field(default=None, repr=False)
    _obstacle: np.ndarray | None = field(default=None, repr=False)
    _gradient: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.heights = np.asarray(self.heights, dtype=float)
        if self.heights.ndim != 2 or min(self.heights.shape) < 2:
            raise UserError(f"{self.source}: height map must be a 2-D array of at least 2 x 2, "
                            f"not shape {self.heights.shape}")
        if not (self.cell_size_m > 0 and math.isfinite(self.cell_size_m)):
            raise UserError(f"{self.source}: cell size {self.cell_size_m!r} must be a positive number")
        if np.isnan(self.heights).all():
            raise UserError(f"{self.source}: height map has no valid heights (all NaN)")

    # ---- geometry
    @property
    def shape(self) -> tuple[int, int]:
        return self.heights.shape  # (ny, nx)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the grid nodes."""
        ny, nx = self.heights.shape
        x0, y0 = self.origin_m
        return x0, x0 + (nx - 1) * self.cell_size_m, y0, y0 + (ny - 1) * self.cell_size_m

    def contains(self, x: ArrayLike, y: ArrayLike) -> np.ndarray:
        x_min, x_max, y_min, y_max = self.extent
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        return (x >= x_min) & (x <= x_max) & (y >= y_min) & (y <= y_max)

    def _fractional_index(self, x: ArrayLike, y: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        x0, y0 = self.origin_m
        return ((np.asarray(x, dtype=float) - x0) / self.cell_size_m,
                (np.asarray(y, dtype=float) - y0) / self.cell_size_m)

    def nearest_index(self, x: ArrayLike, y: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """(row, column) of the nearest node, clipped to the grid."""
        fi, fj = self._fractional_index(x, y)
        ny, nx = self.heights.shape
        return (np.clip(np.rint(fj), 0, ny - 1).astype(np.intp),
                np.clip(np.rint(fi), 0, nx - 1).astype(np.intp))

    # ---- queries, vectorised over arrays of points
    def height(self, x: ArrayLike, y: ArrayLike) -> np.ndarray:
        """z by bilinear interpolation; NaN outside the grid."""
        fi, fj = self._fractional_index(x, y)
        ny, nx = self.heights.shape
        i0 = np.clip(np.floor(fi), 0, nx - 2).astype(np.intp)
        j0 = np.clip(np.floor(fj), 0, ny - 2).astype(np.intp)
        u, v = fi - i0, fj - j0
        h = self.heights
        z = ((1 - u) * (1 - v) * h[j0, i0] + u * (1 - v) * h[j0, i0 + 1]
             + (1 - u) * v * h[j0 + 1, i0] + u * v * h[j0 + 1, i0 + 1])
        return np.where(self.contains(x, y), z, np.nan)

    def slope_deg(self, x: ArrayLike, y: ArrayLike) -> np.ndarray:
        """Local slope (deg) at the nearest node; NaN outside the grid."""
        j, i = self.nearest_index(x, y)
        return np.where(self.contains(x, y), self.slope_map[j, i], np.nan)

    def downslope(self, x: ArrayLike, y: ArrayLike) -> np.ndarray:
        """-grad z at the nearest node, shape (..., 2): the way a hanging payload is pulled."""
        gx, gy = self.gradient
        j, i = self.nearest_index(x, y)
        return np.stack([-gx[j, i], -gy[j, i]], axis=-1)

    def is_obstacle(self, x: ArrayLike, y: ArrayLike) -> np.ndarray:
        """True where the nearest node is an obstacle, and everywhere outside the grid."""
        j, i = self.nearest_index(x, y)
        return self.obstacle_map[j, i] | ~self.contains(x, y)

    # ---- maps
    @property
    def gradient(self) -> tuple[np.ndarray, np.ndarray]:
        """(dz/dx, dz/dy) averaged over the robot's footprint (NaN treated as flat, then masked)."""
        if self._gradient is None:
            h = self.heights
            filled = np.where(np.isnan(h), np.nanmean(h), h)
            gy, gx = np.gradient(filled, self.cell_size_m)
            # Average the gradient (not the heights): a plane's gradient is constant, so the
            # average is exact up to the edges, where smoothing heights would bend the plane.
            window = max(1, int(round(self.footprint_m / self.cell_size_m)))
            if window > 1:
                gx = ndimage.uniform_filter(gx, window, mode="nearest")
                gy = ndimage.uniform_filter(gy, window, mode="nearest")
            self._gradient = (gx, gy)
        return self._gradient

    @property
    def slope_map(self) -> np.ndarray:
        """Slope in degrees at every node."""
        if self._slope is None:
            gx, gy = self.gradient
            self._slope = np.degrees(np.arctan(np.hypot(gx, gy)))
        return self._slope

    @property
    def step_map(self) -> np.ndarray:
        """Largest height change from each node to the nodes one hop (step_span_m) away, in 8 directions."""
        h = np.where(np.isnan(self.heights), np.nanmean(self.heights), self.heights)
        k = max(1, int(round(self.step_span_m / self.cell_size_m)))
        kd = max(1, int(round(self.step_span_m / self.cell_size_m / math.sqrt(2))))
        step = np.zeros_like(h)
        ny, nx = h.shape
        for dj, di in ((0, k), (k, 0), (kd, kd), (kd, -kd)):
            if dj >= ny or abs(di) >= nx:
                continue
            # node [j, i] against node [j + dj, i + di]; the difference counts at both ends of the hop.
            rows_a, rows_b = slice(0, ny - dj), slice(dj, ny)
            cols_a, cols_b = slice(max(0, -di), nx - max(0, di)), slice(max(0, di), nx - max(0, -di))
            diff = np.abs(h[rows_b, cols_b] - h[rows_a, cols_a])
            np.maximum(step[rows_a, cols_a], diff, out=step[rows_a, cols_a])
            np.maximum(step[rows_b, cols_b], diff, out=step[rows_b, cols_b])
        return step

    @property
    def obstacle_map(self) -> np.ndarray:
        """Boolean map: too steep, too high a step over a hop, or no data."""
        if self._obstacle is None:
            self._obstacle = ((self.slope_map > self.slope_limit_deg)
                              | (self.step_map > self.max_step_m)
                              | np.isnan(self.heights))
        return self._obstacle

    def obstacle_fraction(self) -> float:
        return float(self.obstacle_map.mean())

    def node_coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        """1-D arrays of the node x and y coordinates."""
        ny, nx = self.heights.shape
        x0, y0 = self.origin_m
        return x0 + np.arange(nx) * self.cell_size_m, y0 + np.arange(ny) * self.cell_size_m


# --------------------------------------------------------------------------------------------
# Planes


def tilted_plane(size_m: tuple[float, float], cell_size_m: float, slope_deg: float,
                 direction_deg: float = 90.0, **limits: float) -> Terrain:
    """A plane rising at slope_deg towards direction_deg (90: up +y, the paper's inclined plane)."""
    nx = int(round(size_m[0] / cell_size_m)) + 1
    ny = int(round(size_m[1] / cell_size_m)) + 1
    x, y = np.meshgrid(np.arange(nx) * cell_size_m, np.arange(ny) * cell_size_m)
    a = math.radians(direction_deg)
    z = math.tan(math.radians(slope_deg)) * (x * math.cos(a) + y * math.sin(a))
    return Terrain(z, cell_size_m, source=f"plane {slope_deg:g} deg", **limits)


# --------------------------------------------------------------------------------------------
# Synthetic crater, analytic so any patch can be evaluated at any resolution


@dataclass(frozen=True)
class CraterParameters:
    """A bowl with a raised rim; Victoria-like defaults (Mars, about 750 m across, 70 m deep).

    The smooth wall is a smoothstep from floor to rim whose steepest slope is wall_slope_deg; on top
    of it lie terraced cliff bands (layered strata, cliff_slope_deg steep where present), radial
    ridges and gullies, boulders and fine roughness.
    """

    diameter_m: float = 750.0
    depth_m: float = 70.0
    rim_height_m: float = 5.0
    wall_slope_deg: float = 24.0
    cliff_height_m: float = 2.0
    cliff_slope_deg: float = 60.0
    cliff_band_spacing_m: float = 22.0
    cliff_gap_length_m: float = 14.0
    ridge_amplitude_m: float = 0.8
    ridge_wavelength_m: float = 7.0
    boulder_density_per_m2: float = 0.01
    boulder_max_radius_m: float = 0.8
    roughness_rms_m: float = 0.01
    undulation_m: float = 1.0

    @property
    def rim_radius_m(self) -> float:
        return self.diameter_m / 2

    @property
    def floor_radius_m(self) -> float:
        # smoothstep's steepest slope is 1.5 (rise / run): pick the run that gives wall_slope_deg.
        run = 1.5 * (self.depth_m + self.rim_height_m) / math.tan(math.radians(self.wall_slope_deg))
        return max(0.05 * self.rim_radius_m, self.rim_radius_m - run)


def _seeded(seed: int, *keys: int) -> np.random.Generator:
    # Non-negative entropy words only; every feature family and cell gets its own stream.
    return np.random.default_rng([seed & 0xFFFFFFFF, *[(k + (1 << 31)) & 0xFFFFFFFF for k in keys]])


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def crater_height(x: np.ndarray, y: np.ndarray, params: CraterParameters, seed: int) -> np.ndarray:
    """z at crater-frame points (centre at the origin, rim crest at z = rim_height_m)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    r = np.hypot(x, y)
    theta = np.arctan2(y, x)
    rim, floor = params.rim_radius_m, params.floor_radius_m
    arc = theta * rim  # along-rim coordinate (m at the rim); radial features stay radial

    # Bowl, raised rim, ejecta apron decaying outside.
    t = (r - floor) / (rim - floor)
    z = np.where(r <= rim, -params.depth_m + (params.depth_m + params.rim_height_m) * _smoothstep(t),
                 params.rim_height_m * np.exp(-(r - rim) / (0.25 * rim)))
    wall = np.clip(np.minimum(t, (1.2 - t) / 0.2), 0.0, 1.0)  # 1 on the wall, fading on floor and rim

    rng = _seeded(seed, 1)
    # Gentle undulation (tens of metres) so the wall is not a perfect cone.
    for _ in range(6):
        k = rng.uniform(2 * np.pi / 80, 2 * np.pi / 20) * np.array([math.cos(a := rng.uniform(0, 2 * np.pi)),
                                                                      math.sin(a)])
        z = z + params.undulation_m / 6 ** 0.5 * np.sin(k[0] * x + k[1] * y + rng.uniform(0, 2 * np.pi))

    # Terraced cliff bands: steps down-slope of radius r_c(theta), present where the along-rim gap
    # field is positive, so bands have breaches the team can climb through.
    if params.cliff_height_m > 0:
        width = params.cliff_height_m / math.tan(math.radians(params.cliff_slope_deg))
        spacing = params.cliff_band_spacing_m
        phases = rng.uniform(0, 2 * np.pi, size=4)
        wobble = (0.15 * spacing * np.sin(arc / 37.0 + phases[0])
                  + 0.08 * spacing * np.sin(arc / 11.0 + phases[1]))
        band_coord = (r - floor + wobble) / spacing
        nearest = np.round(band_coord)
        u = (band_coord - nearest) * spacing  # metres from the nearest band's foot line
        gap_k = 2 * np.pi / (2 * params.cliff_gap_length_m)
        presence = (np.sin(arc * gap_k + nearest * 2.1 + phases[2])
                    + 0.5 * np.sin(arc * gap_k * 2.7 + nearest * 1.3 + phases[3]))
        present = np.clip(2.0 * presence, 0.0, 1.0)
        # The cliff's rise is taken back by gentler benches within +-bench of it, so each band is a
        # local feature (no seams between bands or at a breach's edge) and the wall keeps its mean slope.
        bench = 0.2 * spacing
        step = 0.5 * np.tanh(2 * u / width) - 0.5 * np.clip(u / bench, -1.0, 1.0)
        z = z + params.cliff_height_m * present * step * wall

    # Radial ridges and gullies: sharp crests (cusp of 1-|sin|), meandering with radius.
    if params.ridge_amplitude_m > 0:
        lam = params.ridge_wavelength_m
        phase = rng.uniform(0, 2 * np.pi, size=3)
        meander = 0.6 * np.sin(r / 9.0 + phase[0]) + 0.3 * np.sin(r / 3.1 + phase[1])
        envelope = 0.6 + 0.4 * np.sin(arc / (3.3 * lam) + phase[2])
        ridges = (1 - np.abs(np.sin(np.pi * arc / lam + meander))) ** 1.5
        z = z + params.ridge_amplitude_m * envelope * ridges * wall

    z = z + _boulders(x, y, params, seed)

    # Fine roughness: a seeded sum of sinusoids with wavelengths 0.4-4 m, RMS roughness_rms_m.
    if params.roughness_rms_m > 0:
        count = 32
        wavelengths = np.exp(rng.uniform(math.log(0.4), math.log(4.0), size=count))
        amplitude = wavelengths / np.sqrt(np.sum(wavelengths ** 2) / 2) * params.roughness_rms_m
        angles = rng.uniform(0, 2 * np.pi, size=count)
        phases = rng.uniform(0, 2 * np.pi, size=count)
        for lam_i, a_i, ang, ph in zip(wavelengths, amplitude, angles, phases, strict=True):
            k = 2 * np.pi / lam_i
            z = z + a_i * np.sin(k * (math.cos(ang) * x + math.sin(ang) * y) + ph)
    return z


def _boulders(x: np.ndarray, y: np.ndarray, params: CraterParameters, seed: int) -> np.ndarray:
    """Boulders as spherical caps, drawn per 8 m cell from that cell's own seed (so any patch agrees)."""
    z = np.zeros(np.broadcast(x, y).shape)
    if params.boulder_density_per_m2 <= 0 or z.size == 0:
        return z
    cell = 8.0
    reach = params.boulder_max_radius_m
    ix0, ix1 = int(np.floor((np.min(x) - reach) / cell)), int(np.floor((np.max(x) + reach) / cell))
    iy0, iy1 = int(np.floor((np.min(y) - reach) / cell)), int(np.floor((np.max(y) + reach) / cell))
    if (ix1 - ix0 + 1) * (iy1 - iy0 + 1) > 40_000:
        raise UserError(f"boulders over {(ix1 - ix0 + 1) * (iy1 - iy0 + 1)} cells: extract a smaller patch")
    for ix in range(ix0, ix1 + 1):
        for iy in range(iy0, iy1 + 1):
            rng = _seeded(seed, 2, ix, iy)
            for _ in range(rng.poisson(params.boulder_density_per_m2 * cell * cell)):
                bx, by = (ix + rng.uniform()) * cell, (iy + rng.uniform()) * cell
                # Power-law sizes: many small boulders, few large ones.
                radius = 0.15 + (reach - 0.15) * rng.uniform() ** 3
                if math.hypot(bx, by) > params.rim_radius_m * 1.3:
                    continue
                near = (np.abs(x - bx) < radius) & (np.abs(y - by) < radius)
                if not near.any():
                    continue
                d2 = ((x - bx) ** 2 + (y - by) ** 2) / radius ** 2
                z = z + np.where(near, 0.7 * radius * np.sqrt(np.clip(1 - d2, 0, None)), 0.0)
    return z


def crater_patch(params: CraterParameters, seed: int, center_m: tuple[float, float],
                 size_m: tuple[float, float], cell_size_m: float, **limits: float) -> Terrain:
    """A patch of the crater wall in the slope frame: local y points up-slope (radially outward).

    center_m is the patch centre in the crater frame (crater centre at the origin). The local
    frame's origin is the patch's lower-left corner, so x in [0, size_x], y in [0, size_y].
    """
    cx, cy = center_m
    radius = math.hypot(cx, cy)
    if radius < 1e-9:
        raise UserError("terrain.patch_center_m = [0, 0]: the crater centre has no up-slope direction")
    ux, uy = cx / radius, cy / radius  # up-slope = radially outward
    nx = int(round(size_m[0] / cell_size_m)) + 1
    ny = int(round(size_m[1] / cell_size_m)) + 1
    lx, ly = np.meshgrid(np.arange(nx) * cell_size_m - size_m[0] / 2,
                         np.arange(ny) * cell_size_m - size_m[1] / 2)
    # local x = (uy, -ux), local y = (ux, uy): right-handed, y up-slope.
    wx = cx + lx * uy + ly * ux
    wy = cy - lx * ux + ly * uy
    z = crater_height(wx, wy, params, seed)
    return Terrain(z, cell_size_m, source=f"synthetic crater seed {seed} at ({cx:g}, {cy:g})", **limits)


def crater_overview(params: CraterParameters, seed: int, cell_size_m: float = 2.0) -> Terrain:
    """The whole crater at a coarse cell (for context pictures), in the crater frame."""
    half = params.rim_radius_m * 1.3
    n = int(round(2 * half / cell_size_m)) + 1
    x, y = np.meshgrid(np.linspace(-half, half, n), np.linspace(-half, half, n))
    small = CraterParameters(**{**params.__dict__, "boulder_density_per_m2": 0.0, "roughness_rms_m": 0.0})
    return Terrain(crater_height(x, y, small, seed), cell_size_m, origin_m=(-half, -half),
                   source=f"synthetic crater seed {seed}", footprint_m=cell_size_m, step_span_m=cell_size_m,
                   max_step_m=math.inf)


# --------------------------------------------------------------------------------------------
# Files


def load_height_map(path: str | Path, cell_size_m: float | None = None, **limits: float) -> Terrain:
    """A DEM from .npy (2-D array), .npz (array 'heights', optional 'cell_size_m' and 'origin_m'),
    .tif/.tiff (with rasterio), or a mesh .obj / ascii .ply rasterised at cell_size_m."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such terrain file")
    suffix = path.suffix.lower()
    if suffix in (".obj", ".ply"):
        if cell_size_m is None:
            raise UserError(f"{path}: a mesh needs a cell size to rasterise at (terrain.cell_size_m)")
        return load_mesh(path, cell_size_m, **limits)
    origin = (0.0, 0.0)
    if suffix == ".npy":
        try:
            heights = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as error:
            raise UserError(f"{path}: not a readable .npy array ({error})") from None
    elif suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as archive:
                names = list(archive.keys())
                key = next((k for k in ("heights", "height", "z", "dem") if k in names),
                           names[0] if len(names) == 1 else None)
                if key is None:
                    raise UserError(f"{path}: .npz has arrays {names}; name the height map 'heights'")
                heights = archive[key]
                if "cell_size_m" in names:
                    cell_size_m = float(archive["cell_size_m"])
                if "origin_m" in names:
                    origin = tuple(float(v) for v in np.asarray(archive["origin_m"]).ravel()[:2])
        except (ValueError, OSError) as error:
            raise UserError(f"{path}: not a readable .npz archive ({error})") from None
    elif suffix in (".tif", ".tiff"):
        heights, cell_size_m = _load_geotiff(path)
    else:
        raise UserError(f"{path}: unknown terrain file type '{suffix}' (use .npy, .npz, .tif, .obj or .ply)")
    if heights.dtype.kind not in "fiu":
        raise UserError(f"{path}: height map must hold numbers, not {heights.dtype}")
    if heights.ndim != 2:
        raise UserError(f"{path}: height map must be 2-D, not shape {heights.shape}")
    if cell_size_m is None:
        raise UserError(f"{path}: no cell size in the file; set terrain.cell_size_m")
    return Terrain(heights.astype(float), float(cell_size_m), origin_m=origin, source=str(path), **limits)


def _load_geotiff(path: Path) -> tuple[np.ndarray, float]:
    try:
        import rasterio  # optional; only where installed
    except ModuleNotFoundError:
        raise UserError(f"{path}: reading GeoTIFF needs rasterio, which is not installed "
                        "(convert to .npy or .npz)") from None
    with rasterio.open(path) as dataset:
        band = dataset.read(1, masked=True).astype(float).filled(np.nan)
        cell = abs(dataset.transform.a)
    return band[::-1].copy(), float(cell)  # rasters run north-down; the grid runs y-up


def _parse_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    vertices: list[list[float]] = []
    faces: list[list[int]] = []
    for number, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "v":
                vertices.append([float(v) for v in parts[1:4]])
                if len(vertices[-1]) != 3:
                    raise ValueError("vertex needs x y z")
            elif parts[0] == "f":
                index = [int(p.split("/")[0]) for p in parts[1:]]
                index = [i - 1 if i > 0 else len(vertices) + i for i in index]
                if len(index) < 3:
                    raise ValueError("face needs 3 vertices")
                faces.extend([index[0], index[k], index[k + 1]] for k in range(1, len(index) - 1))
        except ValueError as error:
            raise UserError(f"{path}:{number}: bad OBJ line ({error})") from None
    return np.array(vertices, dtype=float).reshape(-1, 3), np.array(faces, dtype=np.intp).reshape(-1, 3)


def _parse_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with path.open("rb") as handle:
        raw = handle.read()
    head, sep, body = raw.partition(b"end_header")
    if not head.startswith(b"ply") or not sep:
        raise UserError(f"{path}: not a PLY file (no 'ply' ... 'end_header')")
    header = head.decode("ascii", errors="replace").splitlines()
    if not any(line.strip() == "format ascii 1.0" for line in header):
        raise UserError(f"{path}: only ascii PLY is supported (save as 'format ascii 1.0')")
    elements: list[tuple[str, int, list[str]]] = []
    for line in header:
        parts = line.split()
        if parts[:1] == ["element"]:
            elements.append((parts[1], int(parts[2]), []))
        elif parts[:1] == ["property"] and elements:
            elements[-1][2].append(parts[-1])
    lines = body.decode("ascii", errors="replace").split("\n")[1:]
    vertices, faces, at = [], [], 0
    try:
        for name, count, props in elements:
            chunk = lines[at:at + count]
            at += count
            if len(chunk) < count:
                raise ValueError(f"{name}: expected {count} lines, found {len(chunk)}")
            if name == "vertex":
                ix, iy, iz = props.index("x"), props.index("y"), props.index("z")
                for row in chunk:
                    values = row.split()
                    vertices.append([float(values[ix]), float(values[iy]), float(values[iz])])
            elif name == "face":
                for row in chunk:
                    values = [int(v) for v in row.split()]
                    index = values[1:1 + values[0]]
                    faces.extend([index[0], index[k], index[k + 1]] for k in range(1, len(index) - 1))
    except (ValueError, IndexError) as error:
        raise UserError(f"{path}: bad PLY body ({error})") from None
    return np.array(vertices, dtype=float).reshape(-1, 3), np.array(faces, dtype=np.intp).reshape(-1, 3)


def load_mesh(path: str | Path, cell_size_m: float, **limits: float) -> Terrain:
    """Rasterise a triangle mesh (z up) onto a grid: each node takes the highest triangle above it."""
    path = Path(path)
    vertices, faces = _parse_obj(path) if path.suffix.lower() == ".obj" else _parse_ply(path)
    if len(vertices) < 3 or len(faces) == 0:
        raise UserError(f"{path}: mesh has {len(vertices)} vertices and {len(faces)} triangles; "
                        "need a surface")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise UserError(f"{path}: a face refers to a vertex that does not exist")
    x_min, y_min = vertices[:, 0].min(), vertices[:, 1].min()
    nx = int(math.floor((vertices[:, 0].max() - x_min) / cell_size_m + 1e-9)) + 1
    ny = int(math.floor((vertices[:, 1].max() - y_min) / cell_size_m + 1e-9)) + 1
    if nx < 2 or ny < 2:
        raise UserError(f"{path}: mesh spans less than two cells of {cell_size_m:g} m")
    heights = np.full((ny, nx), -np.inf)
    for a, b, c in vertices[faces]:
        lo = np.floor((np.minimum(np.minimum(a, b), c)[:2] - (x_min, y_min)) / cell_size_m - 1e-9)
        hi = np.ceil((np.maximum(np.maximum(a, b), c)[:2] - (x_min, y_min)) / cell_size_m + 1e-9)
        i0, j0 = max(0, int(lo[0])), max(0, int(lo[1]))
        i1, j1 = min(nx - 1, int(hi[0])), min(ny - 1, int(hi[1]))
        if i1 < i0 or j1 < j0:
            continue
        gx, gy = np.meshgrid(x_min + np.arange(i0, i1 + 1) * cell_size_m,
                             y_min + np.arange(j0, j1 + 1) * cell_size_m)
        det = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1])
        if abs(det) < 1e-15:
            continue  # vertical or degenerate triangle: no height of its own
        w0 = ((b[1] - c[1]) * (gx - c[0]) + (c[0] - b[0]) * (gy - c[1])) / det
        w1 = ((c[1] - a[1]) * (gx - c[0]) + (a[0] - c[0]) * (gy - c[1])) / det
        w2 = 1 - w0 - w1
        inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
        z = w0 * a[2] + w1 * b[2] + w2 * c[2]
        view = heights[j0:j1 + 1, i0:i1 + 1]
        np.copyto(view, np.maximum(view, np.where(inside, z, -np.inf)))
    heights[np.isinf(heights)] = np.nan  # nodes no triangle covers: no data, hence obstacles
    return Terrain(heights, cell_size_m, origin_m=(float(x_min), float(y_min)), source=str(path), **limits)


def save_obj(terrain: Terrain, path: str | Path) -> None:
    """Write the grid as a triangle mesh (two triangles per cell), e.g. for other tools or tests."""
    xs, ys = terrain.node_coordinates()
    gx, gy = np.meshgrid(xs, ys)
    ny, nx = terrain.shape
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in zip(gx.ravel(), gy.ravel(), terrain.heights.ravel(),
                                                              strict=True)]
    for j in range(ny - 1):
        for i in range(nx - 1):
            v = j * nx + i + 1
            lines.append(f"f {v} {v + 1} {v + nx + 1}")
            lines.append(f"f {v} {v + nx + 1} {v + nx}")
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


# --------------------------------------------------------------------------------------------
# From a profile


def terrain_from_profile(profile: Profile) -> Terrain:
    """The terrain the profile's [terrain] section describes ('plane' takes [environment])."""
    section = profile.terrain
    limits = dict(slope_limit_deg=section.slope_limit_deg, max_step_m=section.max_step_m,
                  step_span_m=section.step_span_m, footprint_m=section.footprint_m)
    seed = profile.mission.seed + section.seed
    if section.model == "plane":
        env = profile.environment
        size = (env.extent_x_m[1] - env.extent_x_m[0], env.extent_y_m[1] - env.extent_y_m[0])
        plane = tilted_plane(size, section.cell_size_m, env.slope_deg, **limits)
        plane.origin_m = (env.extent_x_m[0], env.extent_y_m[0])
        return plane
    if section.model == "synthetic_crater":
        params = CraterParameters(
            diameter_m=section.crater_diameter_m, depth_m=section.crater_depth_m,
            rim_height_m=section.rim_height_m, wall_slope_deg=section.wall_slope_deg,
            cliff_height_m=section.cliff_height_m, cliff_slope_deg=section.cliff_slope_deg,
            cliff_band_spacing_m=section.cliff_band_spacing_m, cliff_gap_length_m=section.cliff_gap_length_m,
            ridge_amplitude_m=section.ridge_amplitude_m, ridge_wavelength_m=section.ridge_wavelength_m,
            boulder_density_per_m2=section.boulder_density_per_m2,
            boulder_max_radius_m=section.boulder_max_radius_m, roughness_rms_m=section.roughness_rms_m)
        return crater_patch(params, seed, tuple(section.patch_center_m), tuple(section.patch_size_m),
                            section.cell_size_m, **limits)
    if not section.file:
        raise UserError("terrain.file is empty: model = 'file' needs a height-map or mesh path")
    path = Path(section.file)
    if not path.is_absolute() and profile.source not in ("<defaults>", "<dict>"):
        beside = Path(profile.source).parent / path
        path = beside if beside.exists() else path
    return load_height_map(path, section.cell_size_m, **limits)
