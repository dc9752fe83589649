"""Terrain: slope and obstacle maps, file loaders, synthetic crater patches."""

from __future__ import annotations

import math

import numpy as np
import pytest

from craterhaul.errors import UserError
from craterhaul.profile import load_profile
from craterhaul.terrain import (
    CraterParameters,
    Terrain,
    crater_height,
    crater_patch,
    load_height_map,
    load_mesh,
    save_obj,
    terrain_from_profile,
    tilted_plane,
)

PROFILE = "mission_profiles/crater_wall_traverse.toml"


@pytest.mark.parametrize(("tilt", "direction"), [(0.0, 90.0), (15.0, 90.0), (30.0, 37.0), (50.0, 200.0)])
def test_tilted_plane_slope_map_equals_tilt_everywhere(tilt: float, direction: float) -> None:
    plane = tilted_plane((6.0, 4.0), 0.05, tilt, direction)
    assert np.allclose(plane.slope_map, tilt, atol=1e-9)
    assert plane.obstacle_map.any() == (tilt > plane.slope_limit_deg)
    rng = np.random.default_rng(3)
    x, y = rng.uniform(0, 6, 100), rng.uniform(0, 4, 100)
    a = math.radians(direction)
    expected = math.tan(math.radians(tilt)) * (x * math.cos(a) + y * math.sin(a))
    assert np.allclose(plane.height(x, y), expected, atol=1e-9)
    assert np.allclose(plane.slope_deg(x, y), tilt, atol=1e-9)


def test_queries_outside_the_map() -> None:
    plane = tilted_plane((2.0, 2.0), 0.1, 10.0)
    assert np.isnan(plane.height(np.array([-0.5, 1.0]), np.array([1.0, 2.5]))).all()
    blocked = plane.is_obstacle(np.array([-0.5, 1.0, 1.0]), np.array([1.0, 2.5, 1.0]))
    assert blocked.tolist() == [True, True, False]


def test_step_over_a_hop_is_an_obstacle_even_where_the_slope_is_averaged_away() -> None:
    heights = np.zeros((81, 81))
    heights[:, 40:] = 0.5  # a 0.5 m ledge on flat ground
    ledge = Terrain(heights, 0.05, slope_limit_deg=89.0, max_step_m=0.3, step_span_m=0.5)
    assert ledge.obstacle_map[:, 40 - 10:40 + 10].all()  # within one hop of the ledge
    assert not ledge.obstacle_map[:, :29].any() and not ledge.obstacle_map[:, 51:].any()
    gentle = Terrain(heights, 0.05, slope_limit_deg=89.0, max_step_m=0.6)
    assert not gentle.obstacle_map.any()


def test_npy_and_npz_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(5)
    heights = rng.normal(size=(30, 40))
    np.save(tmp_path / "dem.npy", heights)
    loaded = load_height_map(tmp_path / "dem.npy", 0.25)
    assert np.array_equal(loaded.heights, heights) and loaded.cell_size_m == 0.25
    np.savez(tmp_path / "dem.npz", heights=heights, cell_size_m=0.5, origin_m=[2.0, -1.0])
    loaded = load_height_map(tmp_path / "dem.npz")
    assert np.array_equal(loaded.heights, heights)
    assert loaded.cell_size_m == 0.5 and loaded.origin_m == (2.0, -1.0)
    assert loaded.extent == (2.0, 2.0 + 39 * 0.5, -1.0, -1.0 + 29 * 0.5)


def test_obj_mesh_round_trip(tmp_path) -> None:
    patch = crater_patch(CraterParameters(), 2, (0.0, -300.0), (2.0, 1.5), 0.1)
    save_obj(patch, tmp_path / "patch.obj")
    mesh = load_mesh(tmp_path / "patch.obj", 0.1)
    assert mesh.shape == patch.shape
    assert np.allclose(mesh.heights, patch.heights, atol=1e-5)


def test_ply_ascii_mesh(tmp_path) -> None:
    # Two triangles over a unit square of the plane z = x + 2 y.
    text = "\n".join(["ply", "format ascii 1.0", "element vertex 4", "property float x", "property float y",
                      "property float z", "element face 2", "property list uchar int vertex_indices",
                      "end_header", "0 0 0", "1 0 1", "1 1 3", "0 1 2", "3 0 1 2", "3 0 2 3"]) + "\n"
    (tmp_path / "square.ply").write_text(text)
    mesh = load_height_map(tmp_path / "square.ply", 0.25)
    x, y = np.meshgrid(*mesh.node_coordinates())
    assert mesh.shape == (5, 5) and np.allclose(mesh.heights, x + 2 * y)


@pytest.mark.parametrize(("name", "content", "message"), [
    ("missing.npy", None, "no such terrain file"),
    ("dem.txt", b"1 2 3", "unknown terrain file type"),
    ("bad.npy", b"not numpy at all", "not a readable .npy"),
    ("flat.npy", "1d", "must be 2-D"),
    ("bad.obj", b"v 0 0 0\nv 1 x 0\n", "bad OBJ line"),
    ("bin.ply", b"ply\nformat binary_little_endian 1.0\nend_header\n", "only ascii PLY"),
    ("empty.obj", b"# nothing\n", "need a surface"),
    ("dem.tif", b"II*\x00", "not a readable TIFF"),
])
def test_bad_files_give_one_line_errors(tmp_path, name: str, content, message: str) -> None:
    path = tmp_path / name
    if content == "1d":
        np.save(path, np.arange(5.0))
    elif content is not None:
        path.write_bytes(content)
    with pytest.raises(UserError) as caught:
        load_height_map(path, 0.1)
    text = str(caught.value)
    assert name in text and message in text and "\n" not in text


def test_crater_patch_is_seeded_and_analytic() -> None:
    params = CraterParameters()
    a = crater_patch(params, 4, (10.0, -290.0), (4.0, 4.0), 0.05)
    b = crater_patch(params, 4, (10.0, -290.0), (4.0, 4.0), 0.05)
    c = crater_patch(params, 5, (10.0, -290.0), (4.0, 4.0), 0.05)
    assert np.array_equal(a.heights, b.heights) and not np.array_equal(a.heights, c.heights)
    # A sub-patch is the same terrain: features are evaluated at the points, not generated globally.
    big = crater_patch(params, 4, (10.0, -290.0), (8.0, 8.0), 0.05)
    assert np.allclose(big.heights[40:121, 40:121], a.heights, atol=1e-9)


def test_crater_wall_is_victoria_like() -> None:
    smooth = CraterParameters(cliff_height_m=0, ridge_amplitude_m=0, boulder_density_per_m2=0,
                              roughness_rms_m=0, undulation_m=0, wall_slope_deg=28.0)
    r = np.linspace(0.0, 450.0, 9001)
    z = crater_height(np.zeros_like(r), -r, smooth, 1)
    slope = np.degrees(np.arctan(np.abs(np.gradient(z, r))))
    assert slope.max() == pytest.approx(28.0, abs=0.3)
    assert z.max() == pytest.approx(smooth.rim_height_m, abs=0.01)  # raised rim at 375 m
    assert r[np.argmax(z)] == pytest.approx(375.0, abs=0.1)
    wall = crater_patch(CraterParameters(), 7, (18.0, -296.0), (16.0, 16.0), 0.05)
    median = float(np.median(wall.slope_map))
    assert 15.0 < median < 30.0  # walls of 15-30 deg ...
    assert wall.slope_map.max() > 50.0  # ... with steeper cliffs
    assert 0.02 < wall.obstacle_fraction() < 0.4


def test_terrain_from_the_mission_profile() -> None:
    terrain = terrain_from_profile(load_profile(PROFILE))
    assert terrain.shape == (321, 321) and terrain.cell_size_m == 0.05
    assert terrain.extent == (0.0, 16.0, 0.0, 16.0)
    assert "synthetic crater" in terrain.source


# ---- the slope frame (issue 15): relief over the mission's mean plane


def _profile_with_terrain(tmp_path, terrain: dict, slope_deg: float = 24.0):
    from craterhaul.profile import profile_from_dict

    raw = {"environment": {"slope_deg": slope_deg}, "terrain": terrain}
    profile = profile_from_dict(raw)
    return profile


def test_plane_terrain_is_zero_relief_with_the_true_slope_and_gravity_along_it() -> None:
    profile = load_profile("mission_profiles/climb_up_15deg.toml")
    plane = terrain_from_profile(profile)
    assert plane.mean_slope_deg == 15.0 and not np.any(plane.heights)
    x, y = np.array([1.0, 3.5]), np.array([2.0, 7.25])
    np.testing.assert_array_equal(plane.surface_normal(x, y), [[0.0, 0.0, 1.0]] * 2)
    np.testing.assert_array_equal(plane.plane_coefficients(1.0, 2.0), (0.0, 0.0, 0.0))
    assert np.allclose(plane.slope_map, 15.0, atol=1e-12)
    np.testing.assert_allclose(plane.downslope(x, y), [[0.0, -math.sin(math.radians(15.0))]] * 2, atol=1e-15)
    np.testing.assert_allclose(plane.true_vertical, [0.0, math.sin(math.radians(15)), math.cos(math.radians(15))])


def test_map_frame_downslope_points_down_the_gradient() -> None:
    plane = tilted_plane((4.0, 4.0), 0.1, 30.0, direction_deg=37.0)
    down = plane.downslope(np.array([1.0, 2.0]), np.array([1.5, 2.5]))
    a = math.radians(37.0)
    grad = math.tan(math.radians(30.0)) * np.array([math.cos(a), math.sin(a)])
    np.testing.assert_allclose(down, [-grad / (1 + grad @ grad)] * 2, atol=1e-12)
    # per unit weight, the pull along the surface is sin(slope) long in 3-D; its xy part is sin cos
    assert np.hypot(*down[0]) == pytest.approx(math.sin(math.radians(30)) * math.cos(math.radians(30)))


def test_a_tilted_plane_file_becomes_zero_relief_and_keeps_its_true_slope(tmp_path) -> None:
    # The map-frame plane rising 24 deg up +y and 10 deg across x, on cells 0.2 m by 0.25 m, origin a scalar.
    dx, dy = 0.2, 0.25
    ys, xs = np.meshgrid(np.arange(41) * dy, np.arange(31) * dx, indexing="ij")
    tan_up, tan_across = math.tan(math.radians(24.0)), math.tan(math.radians(10.0))
    np.savez(tmp_path / "plane.npz", heights=7.0 + ys * tan_up + xs * tan_across, cell_size_m=[dx, dy], origin_m=1.5)
    loaded = load_height_map(tmp_path / "plane.npz")
    assert loaded.cell_size_m == dx and loaded.origin_m == (1.5, 1.5)  # square cells of the smaller side
    profile = _profile_with_terrain(tmp_path, {"model": "file", "file": str(tmp_path / "plane.npz")})
    terrain = terrain_from_profile(profile)
    assert terrain.mean_slope_deg == 24.0 and terrain.cell_size_m == dx
    valid = ~np.isnan(terrain.heights)
    assert valid.mean() > 0.8
    # Relief over the 24 deg mean plane: only the across-slope tilt, rotated (x tan 10 cos 24).
    x, _ = np.meshgrid(*terrain.node_coordinates())
    expected = (x - 1.5) * tan_across * math.cos(math.radians(24.0))
    np.testing.assert_allclose(terrain.heights[valid], expected[valid], atol=1e-9)
    true_slope = math.degrees(math.acos(1 / math.sqrt(1 + tan_up**2 + tan_across**2)))
    # Away from the no-data corners (filled with the mean, so their neighbours' gradients are not the plane's):
    from scipy import ndimage

    inner = ndimage.binary_erosion(valid, iterations=3)
    assert inner.mean() > 0.6
    assert np.allclose(terrain.slope_map[inner], true_slope, atol=1e-6)


def test_slope_frame_crater_patch_lies_on_the_crater(tmp_path) -> None:
    profile = load_profile(PROFILE)
    terrain = terrain_from_profile(profile)
    section = profile.terrain
    theta = math.radians(terrain.mean_slope_deg)
    rng = np.random.default_rng(8)
    x_s, y_s = rng.uniform(0.5, 15.5, 200), rng.uniform(0.5, 15.5, 200)
    d = terrain.height(x_s, y_s)
    # Back to the map frame: rotate by -theta about x through the patch centre (8 m, 8 m; the surface there).
    params = CraterParameters(boulder_density_per_m2=section.boulder_density_per_m2)
    cx, cy = section.patch_center_m
    r = math.hypot(cx, cy)
    ux, uy = cx / r, cy / r
    seed = profile.mission.seed + section.seed
    z_center = float(crater_height(np.array([cx]), np.array([cy]), params, seed)[0])
    lx = x_s - 8.0
    ly = (y_s - 8.0) * math.cos(theta) - d * math.sin(theta)
    z_h = z_center + (y_s - 8.0) * math.sin(theta) + d * math.cos(theta)
    truth = crater_height(cx + lx * uy + ly * ux, cy - lx * ux + ly * uy, params, seed)
    assert np.median(np.abs(truth - z_h)) < 2e-4 and np.max(np.abs(truth - z_h)) < 5e-3  # bilinear at 5 cm
    # The true slope does not depend on the frame: the map-frame patch has the same median.
    flat = crater_patch(params, seed, (cx, cy), (16.0, 16.0), 0.05)
    assert np.median(terrain.slope_map) == pytest.approx(np.median(flat.slope_map), abs=0.5)


def test_a_face_leaning_back_past_the_mean_plane_is_refused_by_place(tmp_path) -> None:
    ys, _ = np.meshgrid(np.arange(40) * 0.1, np.arange(20) * 0.1, indexing="ij")
    heights = ys * math.tan(math.radians(24.0))
    heights[25:, 7] -= 1.0  # at y = 2.4..2.5 m the ground drops 1 m over one 0.1 m cell: leans back
    np.save(tmp_path / "overhang.npy", heights)
    profile = _profile_with_terrain(tmp_path, {"model": "file", "file": str(tmp_path / "overhang.npy"),
                                               "cell_size_m": 0.1})
    with pytest.raises(UserError, match=r"folds over the 24 deg mean plane at x = 0.7 m, y = 2.4 m"):
        terrain_from_profile(profile)


def test_geotiff_with_pixel_scale_tiepoint_and_nodata(tmp_path) -> None:
    import tifffile

    raster = np.arange(12, dtype=np.float32).reshape(3, 4)  # row 0 is the north (highest y) row
    raster[0, 0] = -9999.0
    tags = [(33550, "d", 3, (0.5, 0.75, 0.0), False), (33922, "d", 6, (0.0, 0.0, 0.0, 100.0, 200.0, 0.0), False),
            (42113, "s", 0, "-9999", False)]
    tifffile.imwrite(tmp_path / "dem.tif", raster, extratags=tags)
    dem = load_height_map(tmp_path / "dem.tif")
    assert dem.cell_size_m == 0.5
    assert dem.origin_m == (100.0, 200.0 - 2 * 0.75)  # the southern row's y
    # Resampled from 0.75 m rows to 0.5 m: the bottom row is the raster's last, the top its first.
    np.testing.assert_array_equal(dem.heights[0], raster[-1])
    assert np.isnan(dem.heights[-1, 0]) and dem.heights[-1, 3] == 3.0
    assert dem.shape == (4, 4)


def test_a_mesh_file_in_the_slope_frame(tmp_path) -> None:
    up = tilted_plane((3.0, 3.0), 0.1, 20.0)
    save_obj(up, tmp_path / "up.obj")
    profile = _profile_with_terrain(tmp_path, {"model": "file", "file": str(tmp_path / "up.obj"), "cell_size_m": 0.1},
                                    slope_deg=20.0)
    terrain = terrain_from_profile(profile)
    valid = ~np.isnan(terrain.heights)
    assert valid.mean() > 0.9 and np.abs(terrain.heights[valid]).max() < 1e-5
    assert terrain.extent[3] == pytest.approx(3.0 / math.cos(math.radians(20.0)), abs=0.1)  # longer along the slope


def test_scalar_queries_match_the_vectorised_ones() -> None:
    terrain = terrain_from_profile(load_profile(PROFILE))
    rng = np.random.default_rng(2)
    for x, y in zip(rng.uniform(-1, 17, 50), rng.uniform(-1, 17, 50), strict=True):
        inside = 0 <= x <= 16 and 0 <= y <= 16
        np.testing.assert_allclose(terrain.normal_at(x, y), terrain.surface_normal(x, y), atol=1e-12)
        d0, a, b = terrain.tangent_planes(x, y)
        c, a2, b2 = terrain.plane_coefficients(x, y)
        assert (a2, b2) == pytest.approx((a, b), abs=1e-12)
        xc, yc = min(max(x, 0.0), 16.0), min(max(y, 0.0), 16.0)  # off the grid: the edge point's plane
        assert c + a2 * xc + b2 * yc == pytest.approx(d0, abs=1e-12)
        if inside:
            assert d0 == pytest.approx(float(terrain.height(x, y)), abs=1e-12)
