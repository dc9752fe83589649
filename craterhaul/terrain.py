"""Terrain: the one surface model of the kernel, for the plant, the flight software and the planner.

A `Terrain` is a regular grid of heights on square cells. Its frame is set by `mean_slope_deg`
(theta): x across, y up the mean plane, z along the mean plane's normal, the slope frame of the paper
in which everything that moves is simulated. `heights` is then the RELIEF d(x, y), the surface's
offset along the mean plane's normal; the paper's inclined plane is d = 0 exactly. With theta = 0 the
frame is the horizontal map frame (z true vertical) and every query below reduces to the map-frame
formula (`tilted_plane`, the map-frame patches and files, before `to_slope_frame`).

The queries, vectorised over arrays of points (x, y in the terrain's frame, metres):
    height(x, y)          relief d by bilinear interpolation (NaN outside the grid)
    surface_point(x, y)   (..., 3): the point (x, y, d) on the surface
    surface_normal(x, y)  (..., 3): unit outward normal, from the unsmoothed gradient (contact's normal)
    relief_gradient(x, y) (..., 2): (dd/dx, dd/dy), bilinear over the unsmoothed central differences
    tangent_planes(x, y)  (..., 3): (d0, dd/dx, dd/dy) at (x, y): the plane touching the surface there
    plane_coefficients(x, y)  (c, a, b) of that plane as z = c + a x' + b y', one point, fast (the plant's
                          per-body input; `craterhaul.model.surface_gap` gives the gap along its normal)
    normal_at(x, y)       surface_normal for one point as plain floats, fast (per-tick callers)
    resting_height(x, y, mass, gravity_vector, contact_stiffness)  z of a body at rest there (static Hertz
                          penetration along the local normal): where bodies start
    slope_deg(x, y)       TRUE slope against the horizontal (deg): the angle between the footprint-averaged
                          normal and the true vertical (0, sin theta, cos theta)
    downslope(x, y)       (..., 2): xy components of the unit gravity vector projected on the tangent plane
                          (footprint-averaged): the way, and per unit weight the pull, of gravity along
                          the surface; magnitude sin(slope) on the plane. With theta = 0 it points along
                          -grad z as before, with length |grad z| / (1 + |grad z|^2).
    is_obstacle(x, y), contains(x, y), nearest_index(x, y)
Maps on the nodes: slope_map (true slope, deg), step_map (largest relief change within one hop),
obstacle_map, gradient (footprint-averaged dd/dx, dd/dy), true_vertical, gravity_direction.

Sources: `terrain_from_profile(profile)` gives the slope-frame terrain of every model: the plane
(zeros), the synthetic crater (evaluated analytically in the map frame, so a 5 cm patch of a 750 m
crater never needs the whole crater at 5 cm) and files (.npy, .npz, .tif/.tiff via tifffile, meshes
.obj and ascii .ply rasterised), all given in a map frame with +y up-slope and resampled by
`to_slope_frame` (docs/model.md, "Terrain"). Rectangular file cells are resampled to square ones on load.
"""

from __future__ import annotations

import array
import dataclasses
import math
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from craterhaul.errors import UserError, one_line

if TYPE_CHECKING:
    from craterhaul.profile import Profile

ArrayLike = np.ndarray | float


# --------------------------------------------------------------------------------------------
# The terrain grid and its queries


@dataclass
class Terrain:
    """Heights on grid nodes: heights[j, i] is z (the relief d in a slope frame) at (x0 + i * cell, y0 + j * cell).

    mean_slope_deg: the tilt theta of the frame's x-y plane against the horizontal (0: map frame; the
    mission's environment.slope_deg: the slope frame). The true vertical is (0, sin theta, cos theta).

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
    mean_slope_deg: float = 0.0
    _contact_gradient: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    _plane_table: array.array | None = field(default=None, repr=False)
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
            raise UserError(f"{self.source}: height map has no valid heights (all no data: NaN, or inf in a file)")
        if not (math.isfinite(self.mean_slope_deg) and -90 < self.mean_slope_deg < 90):
            raise UserError(f"{self.source}: mean slope {self.mean_slope_deg!r} deg must be within (-90, 90)")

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
    def _bilinear(self, grid: np.ndarray, x: ArrayLike, y: ArrayLike) -> np.ndarray:
        """`grid` (on the nodes) interpolated bilinearly; points outside take the nearest edge's values, a NaN
        point gives NaN (its index would be garbage)."""
        fi, fj = self._fractional_index(x, y)
        ny, nx = self.heights.shape
        fi, fj = np.clip(fi, 0, nx - 1), np.clip(fj, 0, ny - 1)
        unknown = np.isnan(fi) | np.isnan(fj)
        if unknown.any():
            fi, fj = np.where(unknown, 0.0, fi), np.where(unknown, 0.0, fj)
        i0 = np.minimum(np.floor(fi), nx - 2).astype(np.intp)
        j0 = np.minimum(np.floor(fj), ny - 2).astype(np.intp)
        u, v = fi - i0, fj - j0
        value = ((1 - u) * (1 - v) * grid[j0, i0] + u * (1 - v) * grid[j0, i0 + 1]
                 + (1 - u) * v * grid[j0 + 1, i0] + u * v * grid[j0 + 1, i0 + 1])
        return np.where(unknown, np.nan, value) if unknown.any() else value

    def height(self, x: ArrayLike, y: ArrayLike) -> np.ndarray:
        """z (the relief d in a slope frame) by bilinear interpolation; NaN outside the grid."""
        return np.where(self.contains(x, y), self._bilinear(self.heights, x, y), np.nan)

    def surface_point(self, x: ArrayLike, y: ArrayLike) -> np.ndarray:
        """(..., 3): the point (x, y, d(x, y)) of the surface; z NaN outside the grid."""
        x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        return np.stack([x, y, self.height(x, y)], axis=-1)

    def relief_gradient(self, x: ArrayLike, y: ArrayLike) -> np.ndarray:
        """(..., 2): (dd/dx, dd/dy), the unsmoothed central differences interpolated bilinearly (edge outside)."""
        gx, gy = self.contact_gradient
        return np.stack([self._bilinear(gx, x, y), self._bilinear(gy, x, y)], axis=-1)

    def surface_normal(self, x: ArrayLike, y: ArrayLike) -> np.ndarray:
        """(..., 3): the unit outward normal (-dd/dx, -dd/dy, 1) / norm, in this terrain's frame."""
        g = self.relief_gradient(x, y)
        norm = np.sqrt(1.0 + g[..., 0] ** 2 + g[..., 1] ** 2)
        return np.stack([-g[..., 0] / norm, -g[..., 1] / norm, 1.0 / norm], axis=-1)

    def tangent_planes(self, x: ArrayLike, y: ArrayLike) -> np.ndarray:
        """(..., 3): (d0, dd/dx, dd/dy) of the plane z = d0 + dd/dx (x' - x) + dd/dy (y' - y) touching at (x, y).

        The plant's contact input (`craterhaul.model.surface_gap`). Outside the grid the edge's values
        are continued; no-data nodes count as the map's mean relief.
        """
        g = self.relief_gradient(x, y)
        return np.concatenate([self._bilinear(self.filled_heights, x, y)[..., None], g], axis=-1)

    def plane_coefficients(self, x: float, y: float) -> tuple[float, float, float]:
        """(c, a, b) of the tangent plane z = c + a x' + b y' at one point: `tangent_planes` for a scalar, fast.

        The same bilinear numbers as `tangent_planes` to rounding, about 4 us a point (numpy's calls cost
        30 us for four); outside the grid, the plane at the nearest edge point. `plane_table` holds the
        (d, dd/dx, dd/dy) per node that it and the plant's native lookup read.
        """
        if x != x or y != y:  # NaN: min and max would pass it on to an index
            raise ValueError(f"plane_coefficients at ({x!r}, {y!r}): the point must not be NaN")
        table = self.plane_table
        ny, nx = self.heights.shape
        x_min, x_max, y_min, y_max = self.extent
        x, y = min(max(x, x_min), x_max), min(max(y, y_min), y_max)  # outside: the edge point's plane
        fi = min(max((x - x_min) / self.cell_size_m, 0.0), nx - 1.0)
        fj = min(max((y - y_min) / self.cell_size_m, 0.0), ny - 1.0)
        i, j = min(int(fi), nx - 2), min(int(fj), ny - 2)
        u, v = fi - i, fj - j
        k = 3 * (j * nx + i)
        row = 3 * nx
        w00, w10, w01, w11 = (1 - u) * (1 - v), u * (1 - v), (1 - u) * v, u * v
        d, a, b = (w00 * table[k + m] + w10 * table[k + 3 + m] + w01 * table[k + row + m]
                   + w11 * table[k + row + 3 + m] for m in range(3))
        return d - a * x - b * y, a, b

    def normal_at(self, x: float, y: float) -> tuple[float, float, float]:
        """`surface_normal` at one point as plain floats, fast: about 20 times the numpy call's speed for one point."""
        _, a, b = self.plane_coefficients(x, y)
        inverse = 1.0 / math.sqrt(1.0 + a * a + b * b)
        return -a * inverse, -b * inverse, inverse

    def resting_height(self, x: float, y: float, mass: float, gravity_vector: np.ndarray,
                       contact_stiffness: float) -> float:
        """z of a body of `mass` at rest on the surface at (x, y): its static Hertz penetration along the local
        normal, k_c delta^1.5 = m g_n (g_n: gravity's part into the surface). Where the plant starts its bodies
        and the flight software should start its estimate; on the plane, -(m g cos theta / k_c)^(2/3)."""
        if not (math.isfinite(mass) and mass > 0 and math.isfinite(contact_stiffness) and contact_stiffness > 0):
            raise ValueError(f"resting_height: mass = {mass!r} kg and contact_stiffness = {contact_stiffness!r} "
                             "must be finite and > 0")
        c, a, b = self.plane_coefficients(x, y)
        norm = math.sqrt(1 + a * a + b * b)
        into = -mass * float(np.dot(gravity_vector, [-a / norm, -b / norm, 1 / norm]))
        delta = (max(0.0, into) / contact_stiffness) ** (2.0 / 3.0)
        return c + a * x + b * y - delta * norm

    @property
    def plane_table(self) -> array.array:
        """(d, dd/dx, dd/dy) of every node, node (i, j) at 3 (j nx + i): the contact's relief and gradient."""
        if self._plane_table is None:
            gx, gy = self.contact_gradient
            table = array.array("d")
            table.frombytes(np.stack([self.filled_heights, gx, gy], -1).astype(float).tobytes())  # a copy, not a loop
            self._plane_table = table
        return self._plane_table

    def slope_deg(self, x: ArrayLike, y: ArrayLike) -> np.ndarray:
        """True slope (deg) against the horizontal at the nearest node; NaN outside the grid."""
        j, i = self.nearest_index(x, y)
        return np.where(self.contains(x, y), self.slope_map[j, i], np.nan)

    def downslope(self, x: ArrayLike, y: ArrayLike) -> np.ndarray:
        """(..., 2): xy of the unit gravity vector projected on the (footprint-averaged) tangent plane.

        The way gravity pulls along the surface and, per unit weight, how hard: a payload of weight W
        hanging on the surface feels W * downslope in x, y. Bilinear over the nodes, so continuous.
        With mean_slope_deg = 0 it points along -grad z, length |grad z| / (1 + |grad z|^2).
        """
        gx, gy = self.gradient
        return _gravity_along_surface(self._bilinear(gx, x, y), self._bilinear(gy, x, y), self.mean_slope_deg)

    def is_obstacle(self, x: ArrayLike, y: ArrayLike) -> np.ndarray:
        """True where the nearest node is an obstacle, and everywhere outside the grid."""
        j, i = self.nearest_index(x, y)
        return self.obstacle_map[j, i] | ~self.contains(x, y)

    # ---- maps
    @property
    def gradient(self) -> tuple[np.ndarray, np.ndarray]:
        """(dz/dx, dz/dy) averaged over the robot's footprint (NaN treated as flat, then masked)."""
        if self._gradient is None:
            gy, gx = np.gradient(self.filled_heights, self.cell_size_m)
            # Average the gradient (not the heights): a plane's gradient is constant, so the
            # average is exact up to the edges, where smoothing heights would bend the plane.
            window = max(1, int(round(self.footprint_m / self.cell_size_m)))
            if window > 1:
                from scipy import ndimage  # here, not at the top: 0.4 s of every process's start on a plane

                gx = ndimage.uniform_filter(gx, window, mode="nearest")
                gy = ndimage.uniform_filter(gy, window, mode="nearest")
            self._gradient = (gx, gy)
        return self._gradient

    @property
    def filled_heights(self) -> np.ndarray:
        """Heights with no-data nodes set to the mean (what contact and gradients see)."""
        h = self.heights
        return np.where(np.isnan(h), np.nanmean(h), h) if np.isnan(h).any() else h

    @property
    def contact_gradient(self) -> tuple[np.ndarray, np.ndarray]:
        """(dd/dx, dd/dy) at every node, central differences, unsmoothed: what the plant's contact uses."""
        if self._contact_gradient is None:
            gy, gx = np.gradient(self.filled_heights, self.cell_size_m)
            self._contact_gradient = (gx, gy)
        return self._contact_gradient

    @property
    def true_vertical(self) -> np.ndarray:
        """The true vertical (up) in this terrain's frame: (0, sin theta, cos theta)."""
        t = math.radians(self.mean_slope_deg)
        return np.array([0.0, math.sin(t), math.cos(t)])

    @property
    def slope_map(self) -> np.ndarray:
        """True slope in degrees at every node: the footprint-averaged normal against the true vertical."""
        if self._slope is None:
            gx, gy = self.gradient
            self._slope = _true_slope_deg(gx, gy, self.mean_slope_deg)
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


def _true_slope_deg(gx: np.ndarray, gy: np.ndarray, mean_slope_deg: float) -> np.ndarray:
    """Angle (deg) between the normal (-gx, -gy, 1) and the true vertical (0, sin theta, cos theta).

    atan2(|n x v|, n . v) rather than arccos: exact to rounding near 0 (arctan(|grad|) when theta = 0).
    """
    s, c = math.sin(math.radians(mean_slope_deg)), math.cos(math.radians(mean_slope_deg))
    return np.degrees(np.arctan2(np.sqrt((gy * c + s) ** 2 + gx ** 2), c - gy * s))


def _gravity_along_surface(gx: ArrayLike, gy: ArrayLike, mean_slope_deg: float) -> np.ndarray:
    """xy of the unit gravity -(0, sin theta, cos theta) minus its part along the normal (-gx, -gy, 1)."""
    s, c = math.sin(math.radians(mean_slope_deg)), math.cos(math.radians(mean_slope_deg))
    gx, gy = np.asarray(gx, dtype=float), np.asarray(gy, dtype=float)
    along = (gy * s - c) / (1.0 + gx ** 2 + gy ** 2)  # (g . n) / |(-gx, -gy, 1)|
    return np.stack([gx * along, -s + gy * along], axis=-1)


# --------------------------------------------------------------------------------------------
# Planes


def tilted_plane(size_m: tuple[float, float], cell_size_m: float, slope_deg: float,
                 direction_deg: float = 90.0, **limits: float) -> Terrain:
    """A plane rising at slope_deg towards direction_deg (90: up +y, the paper's inclined plane)."""
    if not (math.isfinite(slope_deg) and -90 < slope_deg < 90):  # tan(90 deg) is 1.6e16, not a plane
        raise ValueError(f"slope_deg = {slope_deg!r}: must be within (-90, 90)")
    nx = int(round(size_m[0] / cell_size_m)) + 1
    ny = int(round(size_m[1] / cell_size_m)) + 1
    x, y = np.meshgrid(np.arange(nx) * cell_size_m, np.arange(ny) * cell_size_m)
    a = math.radians(direction_deg)
    z = math.tan(math.radians(slope_deg)) * (x * math.cos(a) + y * math.sin(a))
    return Terrain(z, cell_size_m, source=f"plane {slope_deg:g} deg", **limits)


def slope_plane(extent_x_m: tuple[float, float], extent_y_m: tuple[float, float], cell_size_m: float,
                slope_deg: float, **limits: float) -> Terrain:
    """The paper's inclined plane in its own slope frame: relief d = 0 exactly, tilt slope_deg."""
    nx = int(round((extent_x_m[1] - extent_x_m[0]) / cell_size_m)) + 1
    ny = int(round((extent_y_m[1] - extent_y_m[0]) / cell_size_m)) + 1
    return Terrain(np.zeros((max(ny, 2), max(nx, 2))), cell_size_m, origin_m=(extent_x_m[0], extent_y_m[0]),
                   source=f"plane {slope_deg:g} deg", mean_slope_deg=slope_deg, **limits)


# --------------------------------------------------------------------------------------------
# From the map frame (z true vertical, +y up-slope) to the slope frame of a mean plane


def _fill_columns(z: np.ndarray) -> np.ndarray:
    """NaN nodes filled along each column by linear interpolation (all-NaN columns stay NaN)."""
    if not np.isnan(z).any():
        return z
    filled = z.copy()
    rows = np.arange(z.shape[0])
    for i in range(z.shape[1]):
        valid = ~np.isnan(z[:, i])
        if valid.any() and not valid.all():
            filled[~valid, i] = np.interp(rows[~valid], rows[valid], z[valid, i])
    return filled


def to_slope_frame(terrain: Terrain, slope_deg: float, pivot_m: tuple[float, float] = (0.0, 0.0),
                   pivot_slope_y_m: float | None = None, rows_m: tuple[float, int] | None = None) -> Terrain:
    """Resample a map-frame terrain (z true vertical, +y up-slope) as relief over the mean plane of slope_deg.

    The rotation about x by theta through the map point (y, z) = pivot_m, which lands at slope-frame
    y = pivot_slope_y_m (default pivot_m[0]) on the plane: y_s = y_p' + (y_h - y_p) cos + (z_h - z_p) sin,
    d = -(y_h - y_p) sin + (z_h - z_p) cos. x is unchanged. Per column, y_s(y_h) is monotone while no
    face leans back past 90 - theta deg (dz/dy > -cot theta); where it folds the terrain is refused, by
    place. rows_m = (first y_s, count) of the slope-frame rows; by default every row some column covers.
    Rows a column does not reach, and no-data nodes, are NaN (obstacles).
    """
    if terrain.mean_slope_deg != 0.0:
        raise ValueError(f"{terrain.source}: already tilted by {terrain.mean_slope_deg:g} deg")
    s, c = math.sin(math.radians(slope_deg)), math.cos(math.radians(slope_deg))
    y_p, z_p = pivot_m
    y_p_slope = y_p if pivot_slope_y_m is None else pivot_slope_y_m
    xs, ys = terrain.node_coordinates()
    z = _fill_columns(terrain.heights)
    missing = np.isnan(terrain.heights).astype(float)
    y_s = y_p_slope + (ys[:, None] - y_p) * c + (z - z_p) * s
    relief = -(ys[:, None] - y_p) * s + (z - z_p) * c
    folds = np.diff(y_s, axis=0) <= 0
    if folds.any():
        j, i = (int(k[0]) for k in np.nonzero(folds))
        rise = (z[j + 1, i] - z[j, i]) / terrain.cell_size_m
        raise UserError(f"{terrain.source}: the surface folds over the {slope_deg:g} deg mean plane at x = "
                        f"{xs[i]:.4g} m, y = {ys[j]:.4g} m (map frame): its face leans back "
                        f"(dz/dy = {rise:.3g}, past -cot {slope_deg:g} deg = {-c / s:.3g})")
    cell = terrain.cell_size_m
    if rows_m is None:
        finite = y_s[:, ~np.isnan(y_s).all(axis=0)]
        first = y_p_slope + math.floor((np.nanmin(finite[0]) - y_p_slope) / cell + 1e-9) * cell
        rows_m = (first, int(math.floor((np.nanmax(finite[-1]) - first) / cell + 1e-9)) + 1)
    targets = rows_m[0] + np.arange(rows_m[1]) * cell
    out = np.full((rows_m[1], len(xs)), np.nan)
    for i in range(len(xs)):
        if np.isnan(y_s[0, i]):
            continue
        column = np.interp(targets, y_s[:, i], relief[:, i], left=np.nan, right=np.nan)
        gaps = np.interp(targets, y_s[:, i], missing[:, i]) > 0
        out[:, i] = np.where(gaps, np.nan, column)
    return dataclasses.replace(terrain, heights=out, origin_m=(terrain.origin_m[0], float(rows_m[0])),
                               mean_slope_deg=slope_deg, _slope=None, _obstacle=None, _gradient=None,
                               _contact_gradient=None, _plane_table=None)


def square_cells(heights: np.ndarray, cell_size_m: tuple[float, float]) -> tuple[np.ndarray, float]:
    """Heights on cells dx by dy resampled bilinearly to square cells of min(dx, dy) (NaN spreads to its cells)."""
    dx, dy = cell_size_m
    if dx == dy:
        return heights, dx
    cell = min(dx, dy)
    ny, nx = heights.shape
    cols = int(math.floor((nx - 1) * dx / cell + 1e-9)) + 1
    rows = int(math.floor((ny - 1) * dy / cell + 1e-9)) + 1
    jj, ii = np.meshgrid(np.arange(rows) * cell / dy, np.arange(cols) * cell / dx, indexing="ij")
    from scipy import ndimage  # as in Terrain.gradient

    return ndimage.map_coordinates(heights, [jj, ii], order=1, mode="nearest"), cell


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
    """Boulders as smooth domes 0.7 r (1 - (d/r)^2)^1.5, drawn per 8 m cell from that cell's own seed.

    Any patch agrees. The dome's steepest flank is 46 deg: a spherical cap's vertical edge would lean back
    past 90 - theta over the wall's mean plane, where the slope frame cannot hold it (`to_slope_frame`).
    """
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
                z = z + np.where(near, 0.7 * radius * np.clip(1 - d2, 0, None) ** 1.5, 0.0)
    return z


def _crater_grid(params: CraterParameters, seed: int, center_m: tuple[float, float], size_x_m: float,
                 local_y_m: tuple[float, float], cell_size_m: float) -> np.ndarray:
    """Crater heights on a patch's nodes: local x in [-size_x/2, size_x/2], local y from local_y_m (up-slope)."""
    cx, cy = center_m
    radius = math.hypot(cx, cy)
    if radius < 1e-9:
        raise UserError("terrain.patch_center_m = [0, 0]: the crater centre has no up-slope direction")
    ux, uy = cx / radius, cy / radius  # up-slope = radially outward
    nx = int(round(size_x_m / cell_size_m)) + 1
    ny = int(round((local_y_m[1] - local_y_m[0]) / cell_size_m)) + 1
    lx, ly = np.meshgrid(np.arange(nx) * cell_size_m - size_x_m / 2, local_y_m[0] + np.arange(ny) * cell_size_m)
    # local x = (uy, -ux), local y = (ux, uy): right-handed, y up-slope.
    return crater_height(cx + lx * uy + ly * ux, cy - lx * ux + ly * uy, params, seed)


def crater_patch(params: CraterParameters, seed: int, center_m: tuple[float, float],
                 size_m: tuple[float, float], cell_size_m: float, **limits: float) -> Terrain:
    """A patch of the crater wall in the MAP frame (z true vertical): local y points up-slope (radially out).

    center_m is the patch centre in the crater frame (crater centre at the origin). The local
    frame's origin is the patch's lower-left corner, so x in [0, size_x], y in [0, size_y].
    """
    z = _crater_grid(params, seed, center_m, size_m[0], (-size_m[1] / 2, size_m[1] / 2), cell_size_m)
    cx, cy = center_m
    return Terrain(z, cell_size_m, source=f"synthetic crater seed {seed} at ({cx:g}, {cy:g})", **limits)


def crater_patch_slope_frame(params: CraterParameters, seed: int, center_m: tuple[float, float],
                             size_m: tuple[float, float], cell_size_m: float, slope_deg: float,
                             **limits: float) -> Terrain:
    """The patch as relief over the mean plane of slope_deg through its centre: x in [0, size_x], y in [0, size_y].

    size_m is measured along the mean plane (the slope frame, where the mission's coordinates live);
    the plane passes through the crater's surface at the patch centre, which sits at (size_x/2, size_y/2, 0).
    The map-frame patch evaluated is taller than size_y by a margin, widened until every column covers it.
    """
    cx, cy = center_m
    source = f"synthetic crater seed {seed} at ({cx:g}, {cy:g})"
    z_center = float(_crater_grid(params, seed, center_m, 0.0, (0.0, 0.0), cell_size_m)[0, 0])
    half = size_m[1] / 2
    rows = (0.0, int(round(size_m[1] / cell_size_m)) + 1)
    margin = 0.1 * size_m[1] + 2.0
    for _ in range(8):
        reach = math.ceil((half + margin) / cell_size_m) * cell_size_m
        z = _crater_grid(params, seed, center_m, size_m[0], (-reach, reach), cell_size_m)
        patch = Terrain(z, cell_size_m, origin_m=(0.0, half - reach), source=source, **limits)
        y_s = half + (np.arange(z.shape[0])[:, None] * cell_size_m - reach) * math.cos(math.radians(slope_deg)) \
            + (z - z_center) * math.sin(math.radians(slope_deg))
        if y_s[0].max() <= 0.0 and y_s[-1].min() >= size_m[1]:
            return to_slope_frame(patch, slope_deg, pivot_m=(half, z_center), pivot_slope_y_m=half, rows_m=rows)
        margin *= 2
    raise UserError(f"{source}: the wall departs too far from the {slope_deg:g} deg mean plane "
                    f"(environment.slope_deg) to cover a {size_m[1]:g} m patch")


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


def _pair(path: Path, name: str, value: np.ndarray) -> tuple[float, float]:
    """A scalar or a pair from a file's field (a scalar stands for both axes)."""
    flat = np.asarray(value, dtype=float).ravel()
    if flat.size not in (1, 2) or not np.isfinite(flat).all():
        raise UserError(f"{path}: {name} = {flat.tolist()}: must be one number or two [x, y]")
    return (float(flat[0]), float(flat[-1]))


# Heights beyond this (m) are no surface's: Mars spans -8 to +22 km. A float32 GeoTIFF's no-data fill
# (-3.4e38) without its GDAL_NODATA tag lands here, and would overflow the gradients (1e308 / 0.05 m).
MAX_HEIGHT_M = 1e6


def load_height_map(path: str | Path, cell_size_m: float | None = None, **limits: float) -> Terrain:
    """A map-frame DEM (z true vertical) from .npy (2-D array), .npz (array 'heights', optional
    'cell_size_m' (one number or [dx, dy]) and 'origin_m' (one number or [x, y])), .tif/.tiff
    (GeoTIFF through tifffile: ModelPixelScale and ModelTiepoint), or a mesh .obj / ascii .ply
    rasterised at cell_size_m. Cells that are not square are resampled to square ones of the smaller side.

    No data: NaN, and +-inf too, is no data (an obstacle), as the mesh loader's uncovered nodes (its -inf
    fill) and a GeoTIFF's GDAL_NODATA value are: tools write inf as a no-data fill, and no surface has an
    infinite height (kept, it overflowed the slope frame's rows or folded the map). A finite height beyond
    +-MAX_HEIGHT_M is refused in one line: it is a no-data fill that is not marked as one."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: is a directory, not a terrain file")
    if not path.is_file():
        raise UserError(f"{path}: no such terrain file")
    suffix = path.suffix.lower()
    if suffix in (".obj", ".ply"):
        if cell_size_m is None:
            raise UserError(f"{path}: a mesh needs a cell size to rasterise at (terrain.cell_size_m)")
        return load_mesh(path, cell_size_m, **limits)
    origin = (0.0, 0.0)
    cells = None if cell_size_m is None else (float(cell_size_m), float(cell_size_m))
    if suffix == ".npy":
        heights = _load_npy(path)
    elif suffix == ".npz":
        heights, file_cells, file_origin = _load_npz(path)
        cells, origin = file_cells or cells, file_origin or origin
    elif suffix in (".tif", ".tiff"):
        heights, cells, origin = _load_geotiff(path)
    else:
        raise UserError(f"{path}: unknown terrain file type '{suffix}' (use .npy, .npz, .tif, .obj or .ply)")
    if heights.dtype.kind not in "fiu":
        raise UserError(f"{path}: height map must hold numbers, not {heights.dtype}")
    if heights.ndim != 2:
        raise UserError(f"{path}: height map must be 2-D, not shape {heights.shape}")
    if cells is None:
        raise UserError(f"{path}: no cell size in the file; set terrain.cell_size_m")
    if not all(math.isfinite(v) and v > 0 for v in cells):
        raise UserError(f"{path}: cell size {list(cells)} must be positive")
    heights, cell = square_cells(_no_data_as_nan(path, heights), cells)
    return Terrain(heights, cell, origin_m=origin, source=str(path), **limits)


def _no_data_as_nan(path: Path, heights: np.ndarray) -> np.ndarray:
    """The file's heights as floats, +-inf as NaN (no data, `load_height_map`); a height beyond MAX_HEIGHT_M refused."""
    heights = heights.astype(float)  # a copy: the file's own array is not changed
    heights[np.isinf(heights)] = np.nan
    with np.errstate(invalid="ignore"):
        beyond = np.abs(heights) > MAX_HEIGHT_M
    if beyond.any():
        row, column = (int(k[0]) for k in np.nonzero(beyond))
        raise UserError(f"{path}: height {heights[row, column]:.6g} m at row {row}, column {column} is beyond "
                        f"+-{MAX_HEIGHT_M:g} m, no surface's (an unmarked no-data fill? write NaN there)")
    return heights


def _magic(path: Path, length: int) -> bytes:
    try:
        with path.open("rb") as handle:
            return handle.read(length)
    except OSError as error:
        raise UserError(f"{path}: cannot read ({error.strerror})") from None


def _load_npy(path: Path) -> np.ndarray:
    # Without numpy's magic, np.load takes the file for a pickle and says so, which names nothing the user did.
    if _magic(path, 6) != b"\x93NUMPY":
        raise UserError(f"{path}: not a readable .npy array (no NumPy header: not written by numpy.save)")
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as error:  # a cut file, or one of objects
        raise UserError(f"{path}: not a readable .npy array ({error})") from None


def _load_npz(path: Path) -> tuple[np.ndarray, tuple[float, float] | None, tuple[float, float] | None]:
    if _magic(path, 4) != b"PK\x03\x04":  # an .npz is a zip; np.load would take anything else for a pickle
        raise UserError(f"{path}: not a readable .npz archive (not a zip file: not written by numpy.savez)")
    try:
        with np.load(path, allow_pickle=False) as archive:
            names = list(archive.keys())
            key = next((k for k in ("heights", "height", "z", "dem") if k in names),
                       names[0] if len(names) == 1 else None)
            if key is None:
                raise UserError(f"{path}: .npz has arrays {names}; name the height map 'heights'")
            heights = archive[key]
            cells = _pair(path, "cell_size_m", archive["cell_size_m"]) if "cell_size_m" in names else None
            origin = _pair(path, "origin_m", archive["origin_m"]) if "origin_m" in names else None
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as error:  # a cut or overwritten archive
        raise UserError(f"{path}: not a readable .npz archive ({error})") from None
    return heights, cells, origin


# GeoTIFF keys (GeoTIFF 1.0, section 2.6): pixel size in map units, and tie points pixel (i, j, k) -> (x, y, z).
_MODEL_PIXEL_SCALE, _MODEL_TIEPOINT, _GDAL_NODATA = 33550, 33922, 42113


def _load_geotiff(path: Path) -> tuple[np.ndarray, tuple[float, float], tuple[float, float]]:
    """Band 1 of a GeoTIFF, rows turned to run y-up; cells from ModelPixelScale, origin from ModelTiepoint."""
    import tifffile

    try:
        with tifffile.TiffFile(path) as tif:
            page = tif.pages[0]
            band = page.asarray()
            tags = {tag.code: tag.value for tag in page.tags.values()}
    except Exception as error:  # a damaged TIFF raises struct, index and key errors from deep inside
        raise UserError(f"{path}: not a readable TIFF ({error})") from None
    if band.ndim == 3:
        band = band[..., 0] if band.shape[-1] <= 4 else band[0]
    if _MODEL_PIXEL_SCALE not in tags:
        raise UserError(f"{path}: no ModelPixelScale tag: not a GeoTIFF (no cell size)")
    scale = tags[_MODEL_PIXEL_SCALE]
    cells = (abs(float(scale[0])), abs(float(scale[1])))
    tie = tags.get(_MODEL_TIEPOINT, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    rows = band.shape[0]
    # Pixel (i, j) lies at (X + (i - I) dx, Y - (j - J) dy): the last row is the southern, lowest y.
    origin = (float(tie[3]) - float(tie[0]) * cells[0], float(tie[4]) - (rows - 1 - float(tie[1])) * cells[1])
    heights = band.astype(float)
    nodata = tags.get(_GDAL_NODATA)
    if nodata not in (None, ""):
        try:
            heights[heights == float(str(nodata).strip("\x00 "))] = np.nan
        except ValueError:
            raise UserError(f"{path}: GDAL_NODATA = {nodata!r} is not a number") from None
    return heights[::-1].copy(), cells, origin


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
    unplaced = ~np.isfinite(vertices[:, :2]).all(axis=1)  # a z of inf or NaN is no data; an x or y places nothing
    if unplaced.any():
        k = int(np.argmax(unplaced))
        raise UserError(f"{path}: vertex {k + 1} at x, y = {float(vertices[k, 0])!r}, {float(vertices[k, 1])!r}: "
                        "must be finite numbers")
    x_min, y_min = vertices[:, 0].min(), vertices[:, 1].min()
    nx = int(math.floor((vertices[:, 0].max() - x_min) / cell_size_m + 1e-9)) + 1
    ny = int(math.floor((vertices[:, 1].max() - y_min) / cell_size_m + 1e-9)) + 1
    if nx < 2 or ny < 2:
        raise UserError(f"{path}: mesh spans less than two cells of {cell_size_m:g} m")
    heights = np.full((ny, nx), -np.inf)
    triangles = vertices[faces]
    # A triangle with a vertex of no height (inf or NaN z) is no data: its nodes stay uncovered unless others cover.
    for a, b, c in triangles[np.isfinite(triangles[:, :, 2]).all(axis=1)]:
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
    heights = _no_data_as_nan(path, heights)  # nodes no triangle covers (-inf): no data, hence obstacles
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
    """The SLOPE-FRAME terrain of the profile's [terrain] section, tilted by environment.slope_deg.

    'plane': relief 0 over environment.extent_*_m. 'synthetic_crater': the patch (size along the mean
    plane) through the wall's surface at its centre. 'file': the DEM or mesh in its map frame (+y up-slope),
    rotated about x through its origin node's height (the slope frame's y starts at origin_m's y).
    The result is cached per process by what it depends on (a file by its path, size and time): one Terrain
    shared by every caller, to be read, not changed.
    """
    key = (repr(profile.terrain), profile.environment.slope_deg, tuple(profile.environment.extent_x_m),
           tuple(profile.environment.extent_y_m), profile.mission.seed, _file_stamp(profile))
    if key not in _TERRAINS:
        if len(_TERRAINS) >= 8:
            _TERRAINS.pop(next(iter(_TERRAINS)))
        _TERRAINS[key] = _build_terrain(profile)
    return _TERRAINS[key]


_TERRAINS: dict[tuple, Terrain] = {}


def _terrain_path(profile: Profile) -> Path:
    path = Path(profile.terrain.file)
    if not path.is_absolute() and profile.source not in ("<defaults>", "<dict>"):
        beside = Path(profile.source).parent / path
        path = beside if beside.exists() else path
    return path


def _file_stamp(profile: Profile) -> tuple:
    if profile.terrain.model != "file" or not profile.terrain.file:
        return ()
    path = _terrain_path(profile)
    try:
        stat = path.stat()
    except OSError:
        return (str(path),)
    return (str(path.resolve()), stat.st_size, stat.st_mtime_ns)


def _build_terrain(profile: Profile) -> Terrain:
    section, env = profile.terrain, profile.environment
    limits = dict(slope_limit_deg=section.slope_limit_deg, max_step_m=section.max_step_m,
                  step_span_m=section.step_span_m, footprint_m=section.footprint_m)
    seed = profile.mission.seed + section.seed
    if section.model == "plane":
        return slope_plane(tuple(env.extent_x_m), tuple(env.extent_y_m), section.cell_size_m, env.slope_deg,
                           **limits)
    if section.model == "synthetic_crater":
        params = CraterParameters(
            diameter_m=section.crater_diameter_m, depth_m=section.crater_depth_m,
            rim_height_m=section.rim_height_m, wall_slope_deg=section.wall_slope_deg,
            cliff_height_m=section.cliff_height_m, cliff_slope_deg=section.cliff_slope_deg,
            cliff_band_spacing_m=section.cliff_band_spacing_m, cliff_gap_length_m=section.cliff_gap_length_m,
            ridge_amplitude_m=section.ridge_amplitude_m, ridge_wavelength_m=section.ridge_wavelength_m,
            boulder_density_per_m2=section.boulder_density_per_m2,
            boulder_max_radius_m=section.boulder_max_radius_m, roughness_rms_m=section.roughness_rms_m)
        return crater_patch_slope_frame(params, seed, tuple(section.patch_center_m), tuple(section.patch_size_m),
                                        section.cell_size_m, env.slope_deg, **limits)
    if not section.file:
        raise UserError("terrain.file is empty: model = 'file' needs a height-map or mesh path")
    try:
        return file_in_slope_frame(load_height_map(_terrain_path(profile), section.cell_size_m, **limits),
                                   env.slope_deg)
    except UserError as error:  # the file's own words, after the profile field that named it
        raise UserError(one_line(f"terrain.file = {section.file!r}: {error}")) from None


def file_in_slope_frame(terrain: Terrain, slope_deg: float) -> Terrain:
    """A map-frame DEM as relief over the mean plane through its origin node (the map's mean if it has no data)."""
    pivot_z = float(terrain.filled_heights[0, 0])
    return to_slope_frame(terrain, slope_deg, pivot_m=(terrain.origin_m[1], pivot_z))
