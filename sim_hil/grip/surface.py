"""Random rough surfaces and the surface traced by a spine tip (paper section V, Fig. 3).

Heights, grid spacings and radii are in micrometres throughout this module. The loading
direction is the last array axis (+x, increasing column index): a spine is pulled, and drags,
towards increasing x.

Surfaces are periodic (they come out of an FFT), so every neighbourhood operation here wraps
around the patch edges instead of inventing a boundary.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def random_surface(rms_um: float, correlation_length_um: float, shape: int | Sequence[int],
                   spacing_um: float, seed: int) -> np.ndarray:
    """A Gaussian random surface z(x) (1-D profile or 2-D height field) on a regular grid.

    Spectral method: Gaussian white noise is filtered in Fourier space by the square root of
    the power spectrum of the Gaussian autocorrelation C(r) = rms^2 exp(-(r / correlation
    length)^2), so C(correlation length) / C(0) = 1/e. The filter is scaled so the *expected*
    variance is rms^2 exactly (the sample RMS is not forced: it scatters like a real patch).
    The mean is removed (zero DC term): heights are measured from the mean plane.

    `rms_um` is the paper's RMS surface roughness, `shape` the grid (n or (ny, nx)),
    `spacing_um` the grid step, `seed` the seed of the white noise.
    """
    if not rms_um > 0 or not correlation_length_um > 0 or not spacing_um > 0:
        raise ValueError("rms_um, correlation_length_um and spacing_um must be > 0")
    shape = (int(shape),) if np.isscalar(shape) else tuple(int(n) for n in shape)
    if len(shape) not in (1, 2) or min(shape) < 2:
        raise ValueError(f"shape {shape}: must be n or (ny, nx) with every size >= 2")
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal(shape)
    # |k|^2 on the full grid (for the normalisation) and on the rfft half grid (for the filter).
    axes_k = [2 * np.pi * np.fft.fftfreq(n, d=spacing_um) for n in shape]
    half_k = axes_k[:-1] + [2 * np.pi * np.fft.rfftfreq(shape[-1], d=spacing_um)]

    def k_squared(axes: list[np.ndarray]) -> np.ndarray:
        mesh = np.meshgrid(*axes, indexing="ij", sparse=True)
        return sum(k * k for k in mesh)

    # The PSD of exp(-r^2/l^2) is proportional to exp(-k^2 l^2 / 4) in any dimension.
    quarter_l2 = correlation_length_um ** 2 / 4.0
    full_psd = np.exp(-k_squared(axes_k) * quarter_l2)
    full_psd.flat[0] = 0.0
    if not full_psd.any():
        raise ValueError(f"correlation_length_um {correlation_length_um!r}: far longer than the patch "
                         f"({' x '.join(str(n) for n in shape)} points at spacing_um {spacing_um!r}), "
                         "which then has no roughness at all")
    # For unit white noise and numpy's ifft, Var(z) = mean(|H|^2) over the full k grid.
    scale = rms_um / np.sqrt(full_psd.mean())
    filt = np.sqrt(np.exp(-k_squared(half_k) * quarter_l2)) * scale
    filt.flat[0] = 0.0
    axes = tuple(range(len(shape)))
    return np.fft.irfftn(np.fft.rfftn(noise, axes=axes) * filt, s=shape, axes=axes)


def height_field(rms_um: float, correlation_length_um: float, shape: tuple[int, int],
                 spacing_um: float, seed: int) -> np.ndarray:
    """A 3-D rough surface: heights z[y, x] (um) over a (ny, nx) grid. See `random_surface`."""
    if len(shape) != 2:
        raise ValueError(f"shape {shape}: a height field needs (ny, nx)")
    return random_surface(rms_um, correlation_length_um, shape, spacing_um, seed)


def surface_profile(rms_um: float, correlation_length_um: float, points: int, spacing_um: float,
                    seed: int) -> np.ndarray:
    """A 2-D rough surface: a profile z[x] (um) of `points` samples. See `random_surface`."""
    return random_surface(rms_um, correlation_length_um, int(points), spacing_um, seed)


def sample_autocorrelation(heights: np.ndarray, lag_px: int) -> float:
    """The sample autocorrelation rho(lag) = C(lag) / C(0) of a periodic surface.

    Averaged over every axis of the array (x and y for a height field); `lag_px` in samples.
    """
    z = heights - heights.mean()
    axes = tuple(range(z.ndim))
    power = np.abs(np.fft.rfftn(z, axes=axes)) ** 2
    acf = np.fft.irfftn(power, s=z.shape, axes=axes)
    acf /= acf.flat[0]
    values = []
    for axis in range(z.ndim):
        index = [0] * z.ndim
        index[axis] = lag_px % z.shape[axis]
        values.append(acf[tuple(index)])
    return float(np.mean(values))


def traced_surface(heights: np.ndarray, spacing_um: float, tip_radius_um: float) -> np.ndarray:
    """The surface traced by the centre of a spherical spine tip of radius r_s rolled over `heights`.

    traced(x) = max over |u| <= r_s of z(x + u) + sqrt(r_s^2 - |u|^2): a grey dilation with a
    hemispherical structuring element (a semicircle for a profile). Same grid and units as
    `heights`; the centre of a tip resting on a flat surface is at height r_s.

    Computed exactly on the grid, one shifted copy per structuring element offset, in row blocks
    that fit the CPU cache (scipy.ndimage.grey_dilation gives the same numbers about 2x slower).
    """
    if not tip_radius_um > 0 or not spacing_um > 0:
        raise ValueError("tip_radius_um and spacing_um must be > 0")
    radius_px = tip_radius_um / spacing_um
    reach = int(np.floor(radius_px))
    z = np.asarray(heights, dtype=np.float64)
    if z.ndim == 1:
        padded = np.pad(z, reach, mode="wrap")
        out = np.full(z.shape, -np.inf)
        for dx in range(-reach, reach + 1):
            lift = np.sqrt(max(radius_px ** 2 - dx * dx, 0.0)) * spacing_um
            np.maximum(out, padded[reach + dx: reach + dx + z.size] + lift, out=out)
        return out
    if z.ndim != 2:
        raise ValueError("heights must be a profile (1-D) or a height field (2-D)")
    ny, nx = z.shape
    # float32 halves the memory traffic, which is the whole cost; heights of a few mm keep
    # ~1e-4 um resolution, far below any grid spacing used here.
    padded = np.pad(z.astype(np.float32), reach, mode="wrap")
    offsets = [(dy, dx, np.sqrt(radius_px ** 2 - dy * dy - dx * dx) * spacing_um)
               for dy in range(-reach, reach + 1) for dx in range(-reach, reach + 1)
               if dy * dy + dx * dx <= radius_px ** 2]
    offsets_32 = [(dy, dx, np.float32(lift)) for dy, dx, lift in offsets]
    out = np.empty_like(z)
    block = max(1, 32768 // nx)  # ~128 kB of float32 per working array: stays in L2
    for y0 in range(0, ny, block):
        y1 = min(ny, y0 + block)
        acc = np.full((y1 - y0, nx), -np.inf, dtype=np.float32)
        tmp = np.empty_like(acc)
        for dy, dx, lift in offsets_32:
            np.add(padded[reach + y0 + dy: reach + y1 + dy, reach + dx: reach + dx + nx], lift, out=tmp)
            np.maximum(acc, tmp, out=acc)
        out[y0:y1] = acc
    return out


def normal_angle(traced: np.ndarray, spacing_um: float) -> np.ndarray:
    """psi (radians): the angle of the traced surface's normal at every grid point.

    Convention: psi is the inclination of the traced surface to the mean plane, measured in the
    loading direction (+x, the last axis) — equivalently the tilt of its outward normal away from
    the mean-plane normal, towards -x. psi > 0 where the traced surface rises along the pull (a
    face the spine is pulled into), psi = 0 on a flat patch, psi -> 90 deg on a wall facing the
    pull. Central differences with wrap-around.
    """
    slope = (np.roll(traced, -1, axis=-1) - np.roll(traced, 1, axis=-1)) / (2.0 * spacing_um)
    return np.arctan(slope)


def curvature_along_load(heights: np.ndarray, spacing_um: float) -> np.ndarray:
    """Signed curvature kappa = z'' / (1 + z'^2)^(3/2) (1/um) of the section along the load (+x).

    Negative on a convex bump (a peak), positive in a pit. Central differences with wrap-around.
    """
    ahead, behind = np.roll(heights, -1, axis=-1), np.roll(heights, 1, axis=-1)
    slope = (ahead - behind) / (2.0 * spacing_um)
    second = (ahead - 2.0 * heights + behind) / spacing_um ** 2
    return second / (1.0 + slope * slope) ** 1.5
