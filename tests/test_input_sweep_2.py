"""Input nobody meant, second sweep: a terrain file that is a corrupt archive, holds inf or a height no surface
has, or is a directory; a log whose truth runs off to 1e18 m (a diverging plant, a corrupted log) drawn as a
payload path; `gcs keygen` given an empty path or a directory. Each is one line naming the field and the value
and exit 2 (or, for the log, the figures written and the review's own exit), never a traceback, nothing written."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from test_input_sweep import _one_line, _rewrite, _run

from craterhaul.errors import UserError
from craterhaul.profile import load_profile
from craterhaul.terrain import MAX_HEIGHT_M, load_height_map, load_mesh, terrain_from_profile
from ground.review_synthetic import write_log

ROOT = Path(__file__).resolve().parents[1]
VALLEY = ROOT / "mission_profiles" / "valley_turn.toml"  # terrain.file = "broad_valley.npz", beside it


def _command_on(command: str, profile: Path, out: Path, tmp_path: Path) -> list[str]:
    """The command line of `command` on `profile`: review reads it beside a synthetic log."""
    if command == "review":
        write_log(tmp_path / "log.mcap", 60)
        return ["review", str(tmp_path / "log.mcap"), "--profile", str(profile), "--out", str(out)]
    return [command, str(profile), "--out", str(out)] + (["--quiet"] if command == "simulate" else [])


def _valley_with(tmp_path: Path, name: str) -> Path:
    """valley_turn.toml copied into tmp_path with terrain.file = `name` (a file beside it)."""
    text = VALLEY.read_text(encoding="utf-8")
    assert 'file = "broad_valley.npz"' in text
    profile = tmp_path / "profile.toml"
    profile.write_text(text.replace('file = "broad_valley.npz"', f'file = "{name}"'), encoding="utf-8")
    return profile


def _valley_heights() -> dict[str, np.ndarray]:
    with np.load(ROOT / "mission_profiles" / "broad_valley.npz") as archive:
        return {key: archive[key] for key in archive.keys()}


def _corrupt_npz(path: Path, how: str) -> None:
    whole = (ROOT / "mission_profiles" / "broad_valley.npz").read_bytes()
    if how == "cut":  # a copy stopped part way: the zip's directory at the end is gone
        path.write_bytes(whole[:300])
    elif how == "overwritten":  # bytes of the member written over: its CRC fails
        middle = len(whole) // 2
        path.write_bytes(whole[:middle] + b"x" * 64 + whole[middle + 64:])
    elif how == "compressed":  # a savez_compressed archive with its deflate stream broken
        np.savez_compressed(path, heights=np.zeros((40, 40)), cell_size_m=0.05)
        data = bytearray(path.read_bytes())
        data[100:140] = b"y" * 40
        path.write_bytes(bytes(data))
    else:  # not a zip at all (np.load took it for a pickle)
        path.write_bytes(b"not an archive")


@pytest.mark.parametrize(("how", "words"), [
    ("cut", "File is not a zip file"), ("overwritten", "Bad CRC-32"),
    ("compressed", "while decompressing"), ("text", "not a zip file")])
@pytest.mark.parametrize("command", ["simulate", "plan", "review"])
def test_a_corrupt_npz_terrain_is_one_line_naming_the_field(how, words, command, tmp_path, capsys):
    _corrupt_npz(tmp_path / "dem.npz", how)
    profile = _valley_with(tmp_path, "dem.npz")
    out = tmp_path / "out"
    code, _, err = _run(_command_on(command, profile, out, tmp_path), capsys)
    assert code == 2 and _one_line(err), err
    assert "terrain.file = 'dem.npz'" in err and str(tmp_path / "dem.npz") in err, err
    assert "not a readable .npz archive" in err and words in err, err
    assert not out.exists()  # refused before anything was written


def test_an_npz_renamed_npy_or_a_text_npy_says_it_has_no_numpy_header(tmp_path):
    shutil.copy(ROOT / "mission_profiles" / "broad_valley.npz", tmp_path / "renamed.npy")
    (tmp_path / "text.npy").write_text("1 2 3\n4 5 6\n")
    for name in ("renamed.npy", "text.npy"):
        with pytest.raises(UserError, match=r"not a readable \.npy array \(no NumPy header"):
            load_height_map(tmp_path / name, 0.05)


@pytest.mark.parametrize("command", ["simulate", "plan", "review"])
def test_a_directory_named_as_the_terrain_file_is_a_directory(command, tmp_path, capsys):
    (tmp_path / "dem.npz").mkdir()
    profile = _valley_with(tmp_path, "dem.npz")
    out = tmp_path / "out"
    code, _, err = _run(_command_on(command, profile, out, tmp_path), capsys)
    assert code == 2 and _one_line(err), err
    assert "terrain.file = 'dem.npz'" in err and "is a directory" in err and "no such" not in err, err
    assert not out.exists()


@pytest.mark.parametrize("node", [(10, 10), (0, 0)])  # (0, 0): the origin node the slope frame pivots on
@pytest.mark.parametrize("suffix", [".npz", ".npy"])
def test_inf_in_a_height_map_is_no_data_as_nan_is(node, suffix, tmp_path):
    """+inf and -inf load as NaN does: the same slope-frame terrain to the bit (it overflowed int() at the
    pivot, or folded the map, or left the tether nodes NaN)."""
    arrays = _valley_heights()
    terrains = {}
    for value in (np.nan, np.inf, -np.inf):
        heights = arrays["heights"].copy()
        heights[node] = value
        name = f"dem_{value}{suffix}"
        if suffix == ".npz":
            np.savez(tmp_path / name, heights=heights, cell_size_m=arrays["cell_size_m"])
        else:
            np.save(tmp_path / name, heights)
        profile = load_profile(_valley_with(tmp_path, name))
        terrains[value] = terrain_from_profile(profile)
    reference = terrains[np.nan]
    assert np.isnan(reference.heights).any() and np.isfinite(reference.heights).any()
    for value in (np.inf, -np.inf):
        assert np.array_equal(terrains[value].heights, reference.heights, equal_nan=True), value
        assert terrains[value].origin_m == reference.origin_m
        assert np.array_equal(terrains[value].obstacle_map, reference.obstacle_map)


def test_inf_in_a_height_map_plans(tmp_path, capsys):
    arrays = _valley_heights()
    heights = arrays["heights"].copy()
    heights[0, 0], heights[10, 10] = np.inf, -np.inf
    np.savez(tmp_path / "dem.npz", heights=heights, cell_size_m=arrays["cell_size_m"])
    profile = _valley_with(tmp_path, "dem.npz")
    code, out, err = _run(["plan", str(profile), "--out", str(tmp_path / "plan"), "--no-picture"], capsys)
    assert code == 0 and "Traceback" not in err, err
    assert json.loads((tmp_path / "plan" / "plan.json").read_text())


def test_a_map_of_only_inf_says_it_has_no_data(tmp_path):
    np.save(tmp_path / "dem.npy", np.full((20, 20), np.inf))
    with pytest.raises(UserError, match=r"dem\.npy: height map has no valid heights \(all no data"):
        load_height_map(tmp_path / "dem.npy", 0.05)


@pytest.mark.parametrize("value", [1e308, -3.4028235e38])  # -3.4e38: float32's no-data fill without its tag
def test_a_height_no_surface_has_is_refused_at_its_node(value, tmp_path, capsys):
    arrays = _valley_heights()
    heights = arrays["heights"].copy()
    heights[7, 9] = value
    np.savez(tmp_path / "dem.npz", heights=heights, cell_size_m=arrays["cell_size_m"])
    code, _, err = _run(["plan", str(_valley_with(tmp_path, "dem.npz")), "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and _one_line(err), err
    assert f"height {value:.6g} m at row 7, column 9 is beyond +-{MAX_HEIGHT_M:g} m" in err, err
    assert not (tmp_path / "out").exists()


def test_a_mesh_vertex_at_inf_is_refused_and_an_inf_height_is_no_data(tmp_path):
    (tmp_path / "across.obj").write_text("v 0 0 0\nv 1 0 1\nv inf 1 2\nf 1 2 3\n")
    with pytest.raises(UserError, match=r"vertex 3 at x, y = inf, 1.0: must be finite"):
        load_mesh(tmp_path / "across.obj", 0.25)
    # A unit square of two triangles; the second's far vertex has no height: its nodes are no data.
    (tmp_path / "up.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 inf\nf 1 2 3\nf 1 3 4\n")
    mesh = load_mesh(tmp_path / "up.obj", 0.25)
    xs, ys = np.meshgrid(*mesh.node_coordinates())
    below = xs >= ys - 1e-9  # the first triangle (y <= x), which covers its own diagonal
    assert np.all(mesh.heights[below] == 0.0) and np.isnan(mesh.heights[~below]).all()


def test_the_valid_terrain_profiles_load_as_before():
    for name in ("crater_wall_traverse", "valley_turn", "valley_ridge_dem"):
        terrain = terrain_from_profile(load_profile(ROOT / "mission_profiles" / f"{name}.toml"))
        assert np.isfinite(terrain.heights).any() and not np.isinf(terrain.heights).any(), name


# ---- review figures of a log whose truth runs away


def _runaway_log(tmp_path: Path, value: float, first: int) -> Path:
    """A 200-frame synthetic log whose truth from frame `first` on has every body's y at `value` (x kept)."""
    clean, runaway = tmp_path / "clean.mcap", tmp_path / "runaway.mcap"
    write_log(clean, 200, overrides={(f, r): {"position": [2.0, value, 0.0]} for f in range(first, 200)
                                     for r in range(3)})

    def change(topic: str, index: int, data: bytes) -> bytes:
        if topic != "truth" or index < first:
            return data
        document = json.loads(data)
        document["robot_positions"] = [[p[0], value, p[2]] for p in document["robot_positions"]]
        document["payload_position"][1] = value
        return json.dumps(document).encode()

    _rewrite(clean, runaway, change)
    return runaway


@pytest.mark.parametrize("value", [1e18, -1e18, 1e300])
def test_a_truth_at_1e18_still_draws_the_payload_path_and_exits_by_its_invariants(value, tmp_path, capsys):
    log = _runaway_log(tmp_path, value, 195)
    out = tmp_path / "out"
    code, stdout, err = _run(["review", str(log), "--out", str(out)], capsys)
    assert "Traceback" not in err and "Singular" not in err, err
    report = json.loads((out / "review.json").read_text())
    held = all(entry["held"] for entry in report["invariants"].values())
    read_whole = report["file"]["complete"] and not report["summary"]["parse_errors"]
    assert code == (1 if not held else 0 if read_whole else 3), (code, report["invariants"], report["file"])
    assert (out / "payload_path.png").stat().st_size > 0 and "payload_path.png" in stdout


def test_the_path_figure_draws_only_finite_samples_near_the_payload():
    from craterhaul.app.review_plots import SANE_EXTENT_M, payload_path_figure, sane_xy

    frames = 50
    positions = np.zeros((frames, 3, 3))
    positions[:, :, 0] = [2.0, 3.0, 4.0]
    positions[:, :, 1] = np.linspace(10, 9, frames)[:, None]
    payload = np.column_stack([np.full(frames, 3.0), np.linspace(8, 7, frames), np.zeros(frames)])
    positions[-3:, :, 1], payload[-2:, 1], positions[5, 1, 0] = 1e18, np.inf, np.nan
    positions[6, 2, 0] = 3.0 + SANE_EXTENT_M  # on the bound: drawn
    kept_positions, kept_payload = sane_xy(positions, payload)
    assert np.isnan(kept_positions[-3:, :, :2]).all() and np.isnan(kept_payload[-2:, :2]).all()
    assert np.isnan(kept_positions[5, 1, :2]).all() and kept_positions[6, 2, 0] == 3.0 + SANE_EXTENT_M
    assert np.array_equal(kept_positions[:-3, 0], positions[:-3, 0]) and positions[-1, 0, 1] == 1e18  # a copy
    figure = payload_path_figure(positions, payload, "runaway")
    axis = figure.axes[0]
    figure.canvas.draw()  # "Singular matrix" was raised here
    assert axis.get_ylim()[1] < 1e6
    end = next(line for line in axis.get_lines() if line.get_label() == "payload end")
    assert end.get_ydata()[0] == payload[-3, 1]  # the last sample drawn, not the runaway one


# ---- gcs keygen's path


def test_gcs_keygen_to_an_empty_path_says_so(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, _, err = _run(["gcs", "keygen", ""], capsys)
    assert code == 2 and _one_line(err) and "an empty path" in err and "already exists" not in err, err
    assert list(tmp_path.iterdir()) == []


def test_gcs_keygen_to_a_directory_says_is_a_directory(tmp_path, capsys):
    (tmp_path / "keys").mkdir()
    for target in ("keys", "keys/"):
        code, _, err = _run(["gcs", "keygen", f"{tmp_path}/{target}"], capsys)
        assert code == 2 and _one_line(err) and "is a directory" in err and "already exists" not in err, err
    assert list((tmp_path / "keys").iterdir()) == []
    code, out, err = _run(["gcs", "keygen", str(tmp_path / "keys" / "ground.key")], capsys)
    assert code == 0 and (tmp_path / "keys" / "ground.key").stat().st_mode & 0o777 == 0o600, err
    code, _, err = _run(["gcs", "keygen", str(tmp_path / "keys" / "ground.key")], capsys)
    assert code == 2 and "already exists" in err, err
