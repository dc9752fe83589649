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
