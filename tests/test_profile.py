"""Bad profiles never get in (issue 17): every problem is one line naming the key, the value and what
is allowed; the CLI exits 2 and writes nothing; what is accepted runs without going non-finite.

Run this file as a script for a long fuzzing run with counts: `python tests/test_profile.py 20000`.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import re
import subprocess
import sys
import tempfile
import typing
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from craterhaul.app.cli import main
from craterhaul.errors import UserError
from craterhaul.messages import ActuatorCommand
from craterhaul.profile import (
    MAX_PHYSICS_STEPS_PER_FRAME,
    MAX_PROFILE_BYTES,
    MAX_STRING_CHARS,
    MISSION_SECTIONS,
    Profile,
    ProfileError,
    _describe_limits,
    dump_toml,
    load_profile,
    profile_from_dict,
    profile_to_dict,
)
from sim_hil.plant import Plant

ROOT = Path(__file__).resolve().parents[1]
PROFILES = ROOT / "mission_profiles"
SHIPPED = sorted(PROFILES.glob("*.toml"))
CLIMB_UP = PROFILES / "climb_up_15deg.toml"


def _set(text: str, key: str, value: str) -> str:
    """The profile text with the first `key = ...` line given `value` (its comment dropped)."""
    changed, count = re.subn(rf"^{re.escape(key)} = [^\n]*", lambda _: f"{key} = {value}", text, count=1,
                             flags=re.M)
    assert count == 1, key
    return changed


def _in_section(text: str, section: str, key: str, value: str) -> str:
    """Like `_set`, for a key that more than one section has (mass_kg, stiffness_n_m, ...)."""
    head, _, body = text.partition(f"[{section}]\n")
    assert body, section
    return head + f"[{section}]\n" + _set(body, key, value)


def _refusal(path: Path, data: str | bytes) -> str:
    """Write `data` to `path`, load it, and return the one-line refusal."""
    path.write_bytes(data.encode() if isinstance(data, str) else data)
    with pytest.raises(ProfileError) as caught:
        load_profile(path)
    message = str(caught.value)
    assert message and "\n" not in message and len(message) < 1000, message
    return message


def _numeric_keys(data: dict) -> list[tuple[str, str]]:
    return [(section, key) for section, table in data.items() if isinstance(table, dict) for key, value in table.items()
            if (isinstance(value, int | float) and not isinstance(value, bool))
            or (isinstance(value, list) and value and not isinstance(value[0], str))]


# ------------------------------------------------------------------------------------------------
# The file itself


def test_an_integer_beyond_float_range_on_any_numeric_key_is_named_not_a_traceback() -> None:
    data = profile_to_dict(load_profile(CLIMB_UP))
    keys = _numeric_keys(data)
    assert len(keys) > 100  # every number of every section, lists included
    for section, key in keys:
        mutant = copy.deepcopy(data)
        value = mutant[section][key]
        if isinstance(value, list):  # the first entry (of the first entry, for lists of points)
            inner = value[0] if isinstance(value[0], list) else value
            inner[0] = 10**400
        else:
            mutant[section][key] = 10**400
        with pytest.raises(ProfileError, match=rf"^{section}\.{key}(\[0\])*( = |\b).*401 digits"):
            profile_from_dict(mutant)


def test_an_integer_past_float_range_through_the_file(tmp_path) -> None:
    text = _in_section(CLIMB_UP.read_text(), "payload", "mass_kg", "1" + "0" * 400)
    message = _refusal(tmp_path / "p.toml", text)
    assert message == "payload.mass_kg = 1000...00 (an integer of 401 digits): must be > 0 and <= 10000"
    # Past Python's 4300-digit limit the TOML reader itself gives up: still one line.
    assert "not valid TOML" in _refusal(tmp_path / "p.toml", _set(text, "seed", "9" * 5000))


def test_a_non_utf8_byte_anywhere_is_refused_with_its_line(tmp_path) -> None:
    data = CLIMB_UP.read_bytes()
    for offset in range(0, len(data), 37):
        message = _refusal(tmp_path / "p.toml", data[:offset] + b"\xff" + data[offset:])
        line = data.count(b"\n", 0, offset) + 1
        assert f"byte 0xff at line {line}," in message and "is not UTF-8" in message


def test_an_oversize_file_string_or_nesting_is_refused(tmp_path) -> None:
    text = CLIMB_UP.read_text()
    padded = text + "#" * MAX_PROFILE_BYTES
    assert f"more than {MAX_PROFILE_BYTES // 1024} KiB" in _refusal(tmp_path / "p.toml", padded)
    long_name = _set(text, "name", '"' + "x" * (MAX_STRING_CHARS + 1) + '"')
    assert f"must be at most {MAX_STRING_CHARS} characters" in _refusal(tmp_path / "p.toml", long_name)
    assert "mission.name = 'a\\nb': must not hold control characters" in _refusal(
        tmp_path / "p.toml", _set(text, "name", r'"a\nb"'))
    assert "nested too deeply" in _refusal(tmp_path / "p.toml", text + "\n[sensors]\nbeacons = " + "[" * 5000)
    assert "must be [x, y, z]" in _refusal(tmp_path / "p.toml", text + "\n[sensors]\nbeacons = [[1.0], [2.0], [3.0]]")
    assert _refusal(tmp_path / "p.toml", text + '\n[sensors]\n"a\\nb" = 1\n').startswith("'sensors.a\\nb': unknown key")


# ------------------------------------------------------------------------------------------------
# Values the model cannot simulate: each one ran to NaN, hung, or "succeeded" absurdly (issue 17)

IMPOSSIBLE = [
    ("payload", "mass_kg", "1e308", "payload.mass_kg = 1e+308: must be > 0 and <= 10000"),
    ("payload", "mass_kg", "1e-30", "with payload.mass_kg = 1e-30: the stiffest oscillation"),
    ("tether", "stiffness_n_m", "1e308", "tether.stiffness_n_m = 1e+308: must be >= 0.1 and <= 100000"),
    ("hop", "duration_s", "1e30", "hop.duration_s = 1e+30: must be >= 0.1 and <= 30"),
    ("robots", "thrust_max_n", "1e-300", "robots.thrust_max_n = 1e-300: must exceed the robot's weight"),
    ("robots", "thrust_max_n", "1e308", "robots.thrust_max_n = 1e+308: must be > 0 and <= 10000"),
    ("simulation", "fsw_rate_hz", "0.001", "simulation.fsw_rate_hz = 0.001: must be >= 1 and <= 1000"),
    ("simulation", "fsw_rate_hz", "1e-307", "simulation.fsw_rate_hz = 1e-307: must be >= 1"),  # was a traceback
    ("simulation", "physics_rate_hz", "1e5", "simulation.physics_rate_hz = 100000.0: must be >= 100 and <= 20000"),
    ("payload", "start", "[3.0, 2.0, 1e308]", "payload.start[2] = 1e+308: must be >= -10000 and <= 10000"),
    ("payload", "start", "[3.0, 2.0, 0.5]", "payload.start = [3.0, 2.0, 0.5]: z must be within 0.1 m of the plane"),
    ("mission", "time_limit_s", "1e30", "mission.time_limit_s = 1e+30: must be > 0 and <= 7200"),
    ("mission", "seed", str(2**64), "mission.seed = 18446744073709551616: must be >= 0 and <= 4294967295"),
    ("payload", "mass_kg", "nan", "payload.mass_kg = nan: must be a finite number > 0 and <= 10000"),
    # The robots' starting slots were 1e300 m away (the payload's weight over k_t): found by the fuzzer.
    ("tether", "stiffness_n_m", "1e-300", "tether.stiffness_n_m = 1e-300: must be >= 0.1 and <= 100000"),
    ("tether", "stiffness_n_m", "0.2", "tether.stiffness_n_m = 0.2: 3 tethers (robots.count) hold payload.mass_kg "
                                       "= 10.0 on environment.slope_deg = 15.0 only stretched 6.988 m each; must be "
                                       "at most 5 x tether.rest_length_m = 5 m"),
]


@pytest.mark.parametrize(("section", "key", "value", "message"), IMPOSSIBLE)
def test_a_value_the_model_cannot_simulate_is_refused_with_its_bound(tmp_path, section, key, value,
                                                                      message) -> None:
    text = _in_section(CLIMB_UP.read_text(), section, key, value)
    assert message in _refusal(tmp_path / "p.toml", text)


@pytest.mark.parametrize(("beacons", "message"), [
    ("[[1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0]]", "0 m from sensors.beacons[0] = [1.0, 1.0, 1.0]"),
    ("[[-4.0, -4.0, 3.0], [5.0, 5.0, 3.0], [14.0, 14.0, 3.0]]", "nearly on one line (spread 0 m"),
    ("[[-4.0, -4.0, 3.0], [14.0, -4.0, 3.0], [5.0, 1.0, 3.0]]", "payload.start = [3.0, 2.0, 0.0]: outside the "
                                                                 "beacons' area"),
    ("[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]", "2 beacons; must be 3 to 16"),
])
def test_beacons_must_span_the_plane_around_the_payloads_way(tmp_path, beacons, message) -> None:
    text = CLIMB_UP.read_text() + f"\n[sensors]\nbeacons = {beacons}\n"
    assert message in _refusal(tmp_path / "p.toml", text)


def test_cross_field_rules_name_both_keys_and_values(tmp_path) -> None:
    text = CLIMB_UP.read_text()
    # Earth's gravity on a 2 kg robot: 19.6 N of weight against 15 N of thrust.
    heavy = _in_section(_set(text, "gravity_m_s2", "9.81"), "robots", "mass_kg", "2.0")
    assert _refusal(tmp_path / "p.toml", heavy) == (
        "robots.thrust_max_n = 15.0: must exceed the robot's weight m_r g = 19.62 N (robots.mass_kg = 2.0, "
        "environment.gravity_m_s2 = 9.81), or no robot can hop off the slope and up it")
    steps = _set(text, "physics_rate_hz", "10000.0")
    assert (f"simulation.physics_rate_hz = 10000.0: 200 physics steps per frame of simulation.fsw_rate_hz = 50.0; "
            f"must be at most {MAX_PHYSICS_STEPS_PER_FRAME}") in _refusal(tmp_path / "p.toml", steps)
    assert "must divide simulation.physics_rate_hz = 1000.0 into whole steps" in _refusal(
        tmp_path / "p.toml", _set(text, "fsw_rate_hz", "30.0"))
    assert "sensors.beacon_rate_hz = 100.0: must be at most simulation.fsw_rate_hz = 50.0" in _refusal(
        tmp_path / "p.toml", text + "\n[sensors]\nbeacon_rate_hz = 100.0\n")
    assert "its 400 intervals (hop.intervals) of 0.00375 s must each last at least one frame" in _refusal(
        tmp_path / "p.toml", _set(text, "intervals", "400"))
    assert "payload.goal = [3.1, 40.0, 0.0]: outside the slope's extent" in _refusal(
        tmp_path / "p.toml", _set(text, "goal", "[3.1, 40.0, 0.0]"))


def test_the_planners_terrain_must_fit_in_memory_and_hold_the_payloads_way(tmp_path) -> None:
    fine = CLIMB_UP.read_text() + "\n[terrain]\ncell_size_m = 0.001\n"  # 12,000 cells across 12 m
    assert _refusal(tmp_path / "p.toml", fine) == (
        "terrain.cell_size_m = 0.001: 12000 cells across environment.extent_*_m = [10.0, 12.0]; must be at most 4096")
    crater = (PROFILES / "crater_wall_traverse.toml").read_text()
    narrow = _set(crater, "patch_size_m", "[8.0, 16.0]")
    assert _refusal(tmp_path / "p.toml", narrow) == (
        "payload.start = [10.0, 1.6, 0.0]: outside the terrain patch x in [0, 8], y in [0, 16] (terrain.patch_size_m)")
    boulders = _set(crater, "boulder_density_per_m2", "10.0")
    assert _refusal(tmp_path / "p.toml", _set(boulders, "patch_size_m", "[200.0, 200.0]")).startswith(
        "terrain.boulder_density_per_m2 = 10.0: 4e+05 boulders on terrain.patch_size_m = [200.0, 200.0]; must be at "
        "most 100000")


def test_a_spring_too_stiff_for_the_step_is_refused_until_the_step_resolves_it(tmp_path) -> None:
    """omega = sqrt((k_anchor + k_t + 1.5 k_c sqrt(1 cm)) / m_r), and omega / physics_rate_hz <= 0.5."""
    k_anchor, k_t, k_c, m_r = 1.0e7, 20.0, 1.0e5, 1.0
    omega = math.sqrt((k_anchor + k_t + 1.5 * k_c * math.sqrt(0.01)) / m_r)
    stiff = _set(CLIMB_UP.read_text(), "anchor_stiffness_n_m", repr(k_anchor))
    message = _refusal(tmp_path / "p.toml", stiff)
    assert message.startswith("grip.anchor_stiffness_n_m = 10000000.0 with robots.mass_kg = 1.0: the stiffest "
                              f"oscillation, {omega:.4g} rad/s, needs simulation.physics_rate_hz >= "
                              f"{2 * omega:.4g} (now 1000;")
    fast = _set(_set(stiff, "physics_rate_hz", "10000.0"), "fsw_rate_hz", "100.0")  # 2 omega < 10 kHz
    (tmp_path / "fast.toml").write_text(fast)
    assert load_profile(tmp_path / "fast.toml").grip.anchor_stiffness_n_m == k_anchor
    assert "c dt / m must be <= 0.5" in _refusal(tmp_path / "p.toml",
                                                 _set(CLIMB_UP.read_text(), "anchor_damping_n_s_m", "600.0"))


# ------------------------------------------------------------------------------------------------
# A profile cut short


@pytest.mark.parametrize("shipped", SHIPPED, ids=lambda p: p.stem)
def test_a_shipped_profile_cut_anywhere_is_refused_or_unchanged(tmp_path, shipped: Path) -> None:
    """Cuts at every line start and inside every line (the whole sweep, every byte, is in docs/profile.md)."""
    full = load_profile(shipped)
    data = shipped.read_bytes()
    starts = [0] + [i + 1 for i, byte in enumerate(data) if byte == ord("\n")]
    cuts = sorted(set(starts + [(a + b) // 2 for a, b in zip(starts, starts[1:], strict=False)]))
    unchanged = 0
    for cut in cuts:
        path = tmp_path / "cut.toml"
        path.write_bytes(data[:cut])
        try:
            profile = load_profile(path)
        except ProfileError as error:
            assert "\n" not in str(error)
            continue
        assert dataclasses.replace(profile, source=full.source) == full, cut  # only comments or blanks were cut
        unchanged += 1
    assert unchanged < len(cuts) // 5  # the cuts that kept every key are the trailing comments


def test_a_truncated_profile_lists_what_is_missing(tmp_path) -> None:
    text = CLIMB_UP.read_text()
    message = _refusal(tmp_path / "p.toml", text[: text.index("[tether]") + 30])
    assert message.startswith(f"{tmp_path / 'p.toml'}: incomplete (cut short?): missing tether.damping_n_s_m, "
                              "tether.rest_length_m, [contact], [grip], [hop], [simulation];")
    assert "missing [mission]" in _refusal(
        tmp_path / "p.toml", "[sensors]\nimu_noise_m_s2 = 0.1\n")
    # A file of [surface] alone is what `craterhaul grip` analyses: it is not a mission profile.
    (tmp_path / "surface.toml").write_text("[surface]\nrms_um = 90.0\n")
    assert load_profile(tmp_path / "surface.toml").surface.rms_um == 90.0
    for name in MISSION_SECTIONS:
        assert f"[{name}]" in text


def test_docs_list_every_key_with_its_current_bounds() -> None:
    """docs/profile.md's table of keys is the one users read: it must not drift from the code."""
    rows = {line.split("|")[1].strip(" `"): line for line in (ROOT / "docs" / "profile.md").read_text().splitlines()
            if line.startswith("| `")}
    for section, kind in typing.get_type_hints(Profile).items():
        if typing.get_origin(kind) is list:  # an array of tables: [[faults]] entries
            section, kind = f"{section}[]", typing.get_args(kind)[0]
        if not dataclasses.is_dataclass(kind):
            continue
        for f in dataclasses.fields(kind):
            row = rows.get(f"{section}.{f.name}")
            assert row is not None, f"{section}.{f.name} is not in docs/profile.md"
            assert _describe_limits(dict(f.metadata)) in row, row


# ------------------------------------------------------------------------------------------------
# Through the command line: exit 2, one line, nothing written

BAD_FILES = {
    "big_integer": lambda text: _in_section(text, "payload", "mass_kg", "1" + "0" * 400).encode(),
    "not_utf8": lambda text: text.encode().replace(b"climb_up_15deg\"", b"climb\xff\""),
    "tiny_fsw_rate": lambda text: _set(text, "fsw_rate_hz", "1e-307").encode(),
    "one_point_beacons": lambda text: (text + "\n[sensors]\nbeacons = [[1.0, 1.0, 1.0]]\n").encode(),
    "cut_short": lambda text: text[: text.index("[hop]")].encode(),
}


@pytest.mark.parametrize("command", ["simulate", "sil", "plan"])
@pytest.mark.parametrize("bad", sorted(BAD_FILES))
def test_the_cli_refuses_a_bad_profile_in_one_line_and_writes_nothing(tmp_path, capsys, command, bad) -> None:
    profile = tmp_path / "bad.toml"
    profile.write_bytes(BAD_FILES[bad](CLIMB_UP.read_text()))
    fresh, old = tmp_path / "fresh", tmp_path / "old"
    old.mkdir()
    (old / "summary.json").write_text('{"success": true}')
    for out in (fresh, old):
        assert main([command, str(profile), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"craterhaul {command}: "), err
    assert not fresh.exists()
    assert [p.name for p in old.iterdir()] == ["summary.json"]
    assert (old / "summary.json").read_text() == '{"success": true}'


def test_the_installed_command_prints_no_traceback(tmp_path) -> None:
    profile = tmp_path / "bad.toml"
    profile.write_bytes(BAD_FILES["big_integer"](CLIMB_UP.read_text()))
    result = subprocess.run([sys.executable, "-m", "craterhaul.app.cli", "simulate", str(profile), "--out",
                             str(tmp_path / "out")], capture_output=True, text=True, timeout=300)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.count("\n") == 1 and "payload.mass_kg" in result.stderr
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------------------------
# Fuzzing: mutants of the shipped profiles either load or are refused in one line; the accepted run



def _shipped_data(path: Path) -> dict:
    """The profile's tables, a terrain file named by its absolute path (mutants are written elsewhere)."""
    data = profile_to_dict(load_profile(path))
    if data["terrain"]["file"]:
        data["terrain"]["file"] = str((path.parent / data["terrain"]["file"]).resolve())
    return data


SHIPPED_DATA = {path.stem: _shipped_data(path) for path in SHIPPED}
ODD_VALUES = [1e308, -1e308, 1e-300, 5e-324, 0, 0.0, -1, -1.0, 10**400, -(10**400), 2**63, 2**64,
              float("nan"), float("inf"), float("-inf"), True, False, "x", "", [], [1.0], [[0.0, 0.0, 0.0]] * 3]


@st.composite
def _new_value(draw, old):
    kind = draw(st.sampled_from(["odd", "scaled", "scaled", "float", "integer", "text"]))
    if kind == "scaled" and isinstance(old, int | float) and not isinstance(old, bool):
        factor = draw(st.sampled_from([-1.0, 1.0])) * 10.0 ** draw(st.integers(-8, 8))
        base = old if abs(old) < 1e300 else 1.0  # an earlier mutation may have left 10**400 here
        value = (base or 1.0) * factor
        return int(value) if isinstance(old, int) and math.isfinite(value) else value
    if kind == "float":
        return draw(st.floats(allow_nan=True, allow_infinity=True))
    if kind == "integer":
        return draw(st.integers())
    if kind == "text":
        return draw(st.text(alphabet=st.characters(codec="utf-8"), max_size=8))
    return draw(st.sampled_from(ODD_VALUES))


@st.composite
def profile_mutants(draw) -> bytes:
    """A shipped profile with 1-3 values changed or keys and sections deleted, then maybe bytes cut,
    inserted or appended."""
    data = copy.deepcopy(SHIPPED_DATA[draw(st.sampled_from(sorted(SHIPPED_DATA)))])
    for _ in range(draw(st.integers(1, 3))):
        operation = draw(st.sampled_from(["value"] * 6 + ["delete key", "delete section", "unknown key", "fault"]))
        if operation == "fault":  # a [[faults]] entry, sensible or not
            data["faults"] = [*data.get("faults", []), {
                "kind": draw(st.sampled_from(["thruster_weak", "robot_killed", "link_delayed", "grip_fail", "bogus"])),
                "target": draw(st.integers(-2, 70)), "start_s": draw(_new_value(1.0)),
                "duration_s": draw(_new_value(2.0)), "magnitude": draw(_new_value(0.5))}]
            continue
        tables = sorted(name for name, table in data.items() if isinstance(table, dict))
        if not tables:
            break
        section = draw(st.sampled_from(tables))
        table = data[section]
        if operation == "delete section":
            del data[section]
            continue
        if operation == "unknown key":
            table["bogus"] = 1
            continue
        if not table:
            continue
        key = draw(st.sampled_from(sorted(table)))
        if operation == "delete key":
            del table[key]
            continue
        holder, slot = table, key
        while isinstance(holder[slot], list) and holder[slot] and draw(st.booleans()):
            holder, slot = holder[slot], draw(st.integers(0, len(holder[slot]) - 1))
        holder[slot] = draw(_new_value(holder[slot]))
    raw = dump_toml(data).encode("utf-8", "surrogatepass")
    cut = draw(st.sampled_from(["none"] * 5 + ["truncate", "insert", "append"]))
    if cut == "truncate":
        raw = raw[: draw(st.integers(0, len(raw)))]
    elif cut == "insert":
        at = draw(st.integers(0, len(raw)))
        raw = raw[:at] + draw(st.binary(min_size=1, max_size=4)) + raw[at:]
    elif cut == "append":
        raw += draw(st.binary(min_size=1, max_size=64))
    return raw


# The native steps the shipped profiles already built: (robots, physics rate, steps a frame, beacons).
# A mutant needing another is not run here (a build takes a minute; the loader bounds it, docs/profile.md).
BUILT = {(p.robots.count, p.simulation.physics_rate_hz,
          round(p.simulation.physics_rate_hz / p.simulation.fsw_rate_hz), len(p.sensors.beacons))
         for p in map(load_profile, SHIPPED)}


def first_frames_finite(profile: Profile, frames: int = 60) -> bool:
    """Step the plant: all robots hold, robot 0 releases, hops at full thrust, and engages again."""
    plant = Plant(profile)
    readings = plant.sense_initial()
    limit = profile.robots.thrust_max_n
    for k in range(frames):
        commands = []
        for i in range(plant.robots):
            thrust = [0.0, 0.5 * limit, 0.87 * limit] if i == 0 and 8 <= k < 15 else [0.0, 0.0, 0.0]
            grip = {5: "release", 15: "engage"}.get(k, "keep") if i == 0 else "keep"
            commands.append(ActuatorCommand(robot=i, frame=plant.frame, thrust=thrust, grip=grip))
        readings = plant.step(commands)
    truth = plant.truth()
    numbers = [*truth.robot_positions, *truth.robot_velocities, truth.payload_position, truth.payload_velocity,
               [truth.payload_phi], truth.tensions_n, truth.grip_loads_n,
               *[[*r.imu_specific_force, r.spine_load_n, r.tether_tension_n, *r.tether_direction] for r in readings]]
    return all(math.isfinite(x) for row in numbers for x in row)


OUTCOMES: Counter = Counter()


def check_mutant(raw: bytes, directory: Path, run_every: int = 1) -> str:
    """Load one mutant: 'refused' (one line), 'accepted' (and run if built), or an AssertionError.

    A synthetic crater is built with the plant, and its own check (a patch that folds over the mean
    plane) is a one-line UserError then, not at load: counted apart (docs/profile.md)."""
    path = directory / "mutant.toml"
    path.write_bytes(raw)
    try:
        profile = load_profile(path)
    except ProfileError as error:
        message = str(error)
        assert message and "\n" not in message and len(message) < 1000, message
        return "refused"
    json.dumps(profile_to_dict(profile), allow_nan=False)  # every accepted value is finite
    structure = (profile.robots.count, profile.simulation.physics_rate_hz,
                 round(profile.simulation.physics_rate_hz / profile.simulation.fsw_rate_hz),
                 len(profile.sensors.beacons))
    if structure not in BUILT or OUTCOMES["accepted"] % run_every:
        return "accepted"
    try:
        finite = first_frames_finite(profile)
    except UserError as error:  # the terrain model's own check (a patch folding over the plane), one line
        assert "\n" not in str(error), str(error)
        return "accepted, refused by the plant's terrain"
    assert finite, raw.decode(errors="replace")
    return "accepted and ran"


@settings(max_examples=150, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(profile_mutants())
def test_profile_mutants_load_or_are_refused_in_one_line_and_the_accepted_run_finite(raw: bytes) -> None:
    with tempfile.TemporaryDirectory() as directory:
        outcome = check_mutant(raw, Path(directory))
    OUTCOMES[outcome.split()[0]] += 1
    event(outcome)


# The sections the plant's dynamics and sensors read: their numbers drawn anywhere inside their own bounds.
PLANT_SECTIONS = ("environment", "payload", "robots", "tether", "contact", "grip", "sensors")


@st.composite
def inside_the_bounds(draw) -> dict:
    data = copy.deepcopy(SHIPPED_DATA["climb_up_15deg"])
    for section in PLANT_SECTIONS:
        kind = typing.get_type_hints(Profile)[section]
        for f in dataclasses.fields(kind):
            meta = f.metadata
            low = meta["gt"] if meta["gt"] is not None else meta["ge"]
            high = meta["lt"] if meta["lt"] is not None else meta["le"]
            if typing.get_type_hints(kind)[f.name] is not float or not draw(st.booleans()):
                continue
            if low > 0 and high / low > 100:  # log-uniform over decades
                value = math.exp(draw(st.floats(math.log(low), math.log(high))))
            else:
                value = draw(st.floats(low, high, exclude_min=meta["gt"] is not None,
                                       exclude_max=meta["lt"] is not None))
            data[section][f.name] = min(max(value, low), high)
    return data


@settings(max_examples=60, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(inside_the_bounds())
def test_values_anywhere_inside_their_bounds_are_refused_by_a_rule_or_run_finite(data: dict) -> None:
    """The per-key bounds are wide; the rules across keys (weight, stretch, stiffness per step) refuse
    what the plant cannot step, and the rest stays finite."""
    try:
        profile = profile_from_dict(data)
    except ProfileError as error:
        assert "\n" not in str(error)
        event("refused: " + str(error).split(" = ")[0])
        return
    event("accepted")
    assert first_frames_finite(profile, frames=100), data


if __name__ == "__main__":  # a long run: python tests/test_profile.py [MUTANTS [RUN_EVERY]]
    count = int(sys.argv[1]) if len(sys.argv) > 1 else 20_000
    every = int(sys.argv[2]) if len(sys.argv) > 2 else 5
    tally: Counter = Counter()

    @settings(max_examples=count, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(profile_mutants())
    def _long(raw: bytes) -> None:
        with tempfile.TemporaryDirectory() as directory:
            try:
                outcome = check_mutant(raw, Path(directory), run_every=every)
            except Exception as error:  # counted and kept; the run goes on
                outcome = f"other: {type(error).__name__}"
                kept = Path(tempfile.gettempdir(), "profile_fuzz_failures")
                kept.mkdir(exist_ok=True)
                (kept / f"{sum(tally.values())}.toml").write_bytes(raw)
                print(outcome, str(error)[:200].replace("\n", " "), file=sys.stderr)
        OUTCOMES[outcome.split()[0]] += 1
        tally[outcome] += 1

    _long()
    print(json.dumps(dict(tally), indent=1))
