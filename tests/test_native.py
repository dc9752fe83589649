"""Native builds stay bounded whatever the profile, and die with the process that started them (issue 17)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from craterhaul import native
from craterhaul.model import InputLayout, PhysicalConstants, StateLayout, build_step_function
from craterhaul.profile import load_profile
from craterhaul.statics import initial_robot_positions, node_positions_body

ROOT = Path(__file__).resolve().parents[1]
# A C file that takes gcc about a minute at -O2 (an idle core), generated in a blink.
SLOW_SOURCE = "".join(f"double f{i}(double x) {{ return x * {i} + 1.0 / (x + {i}); }}\n" for i in range(40000))


def _compiler_available() -> bool:
    return native.shared_library("probe", lambda path: path.write_text("int probe;")) is not None


def _team_state(robots: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """A disturbed team of three with all spines engaged: robot 0's capacity is below the load its anchor
    offset makes (it slips mid-interval), the others' are far above. Returns (x, u, c, slipping robot)."""
    profile = load_profile(ROOT / "mission_profiles" / "climb_up_15deg.toml")
    constants = PhysicalConstants.from_profile(profile)
    rng = np.random.default_rng(17)
    layout, inputs = StateLayout(robots), InputLayout(robots)
    s, u_slices = layout.slices(), inputs.slices()
    x = np.zeros(layout.size)
    # The plant's start (tethers taut at their slots), shaken.
    x[s["r"]] = (initial_robot_positions(profile) + rng.normal(0, 0.01, (robots, 3))).ravel()
    x[s["v"]] = rng.normal(0, 0.3, 3 * robots)
    x[s["R"]] = [*profile.payload.start[:2], -0.001]
    x[s["V"]] = rng.normal(0, 0.1, 3)
    x[s["phi"]], x[s["omega"]], x[s["hold"]] = 0.05, -0.2, 1.0
    u = np.zeros(inputs.size)
    u[u_slices["thrust"]] = rng.normal(0, 3.0, 3 * robots)
    u[u_slices["anchor"]] = (x[s["r"]].reshape(robots, 3)[:, :2] + rng.normal(0, 0.004, (robots, 2))).ravel()
    u[u_slices["capacity"]] = [2.0, 1e3, 1e3]
    u[u_slices["nodes"]] = node_positions_body(profile.robots.attach_angles_deg, profile.payload.radius_m).ravel()
    return x, u, constants.as_vector(), 0


@pytest.mark.parametrize("scheme", ["verlet", "symplectic_euler"])
def test_the_looped_interval_gives_the_unrolled_numbers_to_the_bit(scheme):
    """Chunks of 8 steps folded (plus 1-step folds for the rest) against the same 50 steps written out,
    tensions and grip loads included (those of the last substep), through a slip mid-interval."""
    x, u, c, slipping = _team_state(3)
    unrolled = build_step_function(3, 1e-3, 50, scheme, unroll=50)
    looped = build_step_function(3, 1e-3, 50, scheme, unroll=8)
    assert (unrolled.class_name(), looped.class_name()) == ("SXFunction", "MXFunction")
    expected = [np.asarray(value) for value in unrolled(x, u, c)]
    got = [np.asarray(value) for value in looped(x, u, c)]
    for name, want, have in zip(unrolled.name_out(), expected, got, strict=True):
        assert np.array_equal(want, have), name
    hold = expected[0][StateLayout(3).slices()["hold"]].ravel()
    assert hold[slipping] == 0.0 and hold[1] == hold[2] == 1.0  # the latch ran inside the loop
    assert np.count_nonzero(expected[1]) >= 2  # taut tethers: the tensions compared are not all zeros


def test_the_default_interval_is_unrolled_up_to_the_bound_and_looped_beyond():
    assert build_step_function(3, 1e-3, 20).is_a("SXFunction")  # the paper's 1 kHz / 50 Hz: as before
    assert build_step_function(3, 1e-5, 2000).is_a("MXFunction")
    with pytest.raises(ValueError, match="unroll = 0"):
        build_step_function(3, 1e-3, 20, unroll=0)


def _generated_source_size(function: ca.Function, folder: Path) -> int:
    generator = ca.CodeGenerator("interval.c", {"with_header": False})
    generator.add(function)
    generator.generate(str(folder) + os.sep)
    return (folder / "interval.c").stat().st_size


def test_generated_c_and_work_memory_stay_bounded_whatever_the_physics_rate(tmp_path):
    """At 100 kHz a 50 Hz frame is 2,000 steps: unrolled, that C was about 100 times the 20-step one."""
    sizes, memory = {}, {}
    for substeps in (1, 20, 2000, 1999, 200000):
        function = build_step_function(3, 1e-5, substeps)
        sizes[substeps], memory[substeps] = _generated_source_size(function, tmp_path), function.sz_w()
    per_step = (sizes[20] - sizes[1]) / 19
    assert per_step > 1000  # unrolled, every step adds this much C
    for substeps in (2000, 1999, 200000):
        assert sizes[substeps] < 2 * sizes[20], substeps
        assert memory[substeps] < 20 * memory[20], substeps
    assert sizes[200000] < 1.2 * sizes[2000]


def test_a_build_past_its_time_limit_runs_interpreted_with_one_line(tmp_path, monkeypatch, capfd):
    if not _compiler_available():
        pytest.skip("no C compiler")
    monkeypatch.setenv("CRATERHAUL_CACHE", str(tmp_path))
    monkeypatch.setattr(native, "BUILD_TIME_LIMIT_S", 0.5)  # the slow source needs many seconds on any machine
    capfd.readouterr()
    assert native.shared_library("slow", lambda path: path.write_text(SLOW_SOURCE)) is None
    errors = capfd.readouterr().err.splitlines()
    failures = [line for line in errors if "took over 0.5 s (the limit); it runs interpreted" in line]
    assert len(failures) == 1 and not any("Traceback" in line for line in errors)
    assert [path.name for path in (tmp_path / "craterhaul" / "native").iterdir() if path.suffix != ".lock"] == []


def test_a_library_recorded_under_a_recipe_is_found_without_writing_its_source_again(tmp_path, monkeypatch):
    """What a robot process's start skips: the hop NLP's C source (0.56 CPU-s) once its recipe is on record."""
    if not _compiler_available():
        pytest.skip("no C compiler")
    monkeypatch.setenv("CRATERHAUL_CACHE", str(tmp_path))
    written = []

    def write(path):
        written.append(path.name)
        path.write_text("double twice(double x) { return 2 * x; }\n")

    first = native.shared_library("recipe_probe", write, recipe="probe1")
    assert first is not None and written == ["recipe_probe.c"]
    assert native.shared_library("recipe_probe", write, recipe="probe1") == first and len(written) == 1
    assert native.shared_library("recipe_probe", write, recipe="probe2") == first and len(written) == 2  # new recipe
    first.unlink()  # a library gone from the cache: built again from its source, not a dangling record
    again = native.shared_library("recipe_probe", write, recipe="probe1")
    assert again == first and again.exists() and len(written) == 3


def test_a_build_past_its_memory_limit_runs_interpreted_with_one_line(tmp_path, monkeypatch, capfd):
    if not _compiler_available():
        pytest.skip("no C compiler")
    monkeypatch.setenv("CRATERHAUL_CACHE", str(tmp_path))
    monkeypatch.setattr(native, "BUILD_MEMORY_LIMIT_BYTES", 16 * 2**20)  # too little for cc1 to run at all
    x = ca.SX.sym("x")
    function = ca.Function("bounded_probe", [x], [ca.sin(x) * 2])
    capfd.readouterr()
    assert native.compile_function(function) is function  # the interpreted function, same signature
    assert float(function(1.0)) == pytest.approx(2 * np.sin(1.0))
    errors = capfd.readouterr().err.splitlines()
    assert len([line for line in errors if "building bounded_probe failed within its bounds" in line]) == 1
    assert not any("Traceback" in line for line in errors)


def _running_matching(text: str) -> list[str]:
    """Command lines of live processes (not zombies) that mention `text`."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            command = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue  # ended while we looked
        if text in command and state != "Z":
            found.append(command)
    return found


def _wait_until(condition, deadline_s: float) -> bool:
    deadline = time.monotonic() + deadline_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the death signal is Linux's PR_SET_PDEATHSIG")
def test_a_parent_killed_during_a_build_leaves_no_compiler_and_no_file(tmp_path):
    """SIGKILL runs no atexit: the compiler group must go by itself, with its scratch files and partial output.
    Without the guard gcc's cc1 runs on for about a minute and then writes the partial library."""
    if not _compiler_available():
        pytest.skip("no C compiler")
    temporary, cache = tmp_path / "tmp", tmp_path / "cache"
    temporary.mkdir()
    code = textwrap.dedent("""
        from craterhaul.native import shared_library
        from tests.test_native import SLOW_SOURCE
        shared_library("slow", lambda path: path.write_text(SLOW_SOURCE))
    """)
    environment = {**os.environ, "TMPDIR": str(temporary), "CRATERHAUL_CACHE": str(cache)}
    parent = subprocess.Popen([sys.executable, "-c", code], env=environment, cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        # The build is under way once cc1 itself runs (its command line names the scratch source).
        started = _wait_until(lambda: any("cc1" in command for command in _running_matching(str(temporary))), 120)
    finally:
        parent.kill()
        parent.wait()
    assert started, "the compiler never started"
    assert _wait_until(lambda: not _running_matching(str(temporary)), 60), _running_matching(str(temporary))
    assert list(temporary.iterdir()) == []
    assert [path.name for path in (cache / "craterhaul" / "native").iterdir() if path.suffix != ".lock"] == []
