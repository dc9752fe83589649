"""The paper's two climbs end to end through the CLI, and bad profiles rejected before any output."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _craterhaul(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "craterhaul.app.cli", *args], capture_output=True, text=True,
                          cwd=cwd or ROOT, timeout=300)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["climb_up_15deg", "climb_down_15deg"])
def test_paper_climb_reaches_goal_one_robot_released_at_a_time(name, tmp_path):
    result = _craterhaul("simulate", str(ROOT / "mission_profiles" / f"{name}.toml"), "--out", str(tmp_path),
                         "--quiet")
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    for key in ("payload_final", "goal", "goal_error_m", "hops", "max_released_at_once", "sim_time_s",
                "wall_time_s", "success"):
        assert key in summary
    assert summary["success"] is True
    assert summary["goal_error_m"] < 0.25
    assert summary["max_released_at_once"] == 1
    assert summary["hops"] >= 3 * 10  # each robot hops many times, one at a time
    assert summary["final_modes"] == {"0": "DONE", "1": "DONE", "2": "DONE"}  # the words sil's summary uses
    for figure in ("snapshots.png", "robot_y.png"):
        assert (tmp_path / figure).stat().st_size > 10_000


def test_same_seed_same_mission(tmp_path):
    from craterhaul.app.mission import run_mission
    from craterhaul.profile import profile_from_dict

    profile = profile_from_dict({"mission": {"seed": 5, "time_limit_s": 20.0}})
    first, second = run_mission(profile).summary, run_mission(profile).summary
    for key in ("payload_final", "hops", "sim_time_s", "failed_grips"):
        assert first[key] == second[key]


def test_a_command_delay_holds_each_answer_back_by_its_frames():
    from craterhaul.messages import ActuatorCommand, RobotStatus
    from craterhaul.modes import GripState, Mode
    from sim_hil.lockstep import CommandDelayLine

    def answers(frame: int) -> tuple[list[ActuatorCommand], dict[int, RobotStatus]]:
        commands = [ActuatorCommand(robot=i, frame=frame, thrust=[1.0 + frame, 0.0, 0.0], grip="release")
                    for i in range(2)]
        return commands, {i: RobotStatus(i, 0.02 * frame, Mode.GRIPPED, GripState.ENGAGED, 0, [0, 0, 0], [0, 0, 0])
                          for i in range(2)}

    at_once = CommandDelayLine(2, 0)
    for frame in range(3):
        assert at_once.push(*answers(frame)) == answers(frame)
    delayed = CommandDelayLine(2, 1)
    commands, statuses = delayed.push(*answers(0))
    # Before the first answer is due: no thrust, grips kept, no peers' statuses.
    assert [c.thrust for c in commands] == [[0.0, 0.0, 0.0]] * 2 and {c.grip for c in commands} == {"keep"}
    assert statuses == {}
    for frame in range(1, 4):
        assert delayed.push(*answers(frame)) == answers(frame - 1)


BAD_PROFILES = [
    ("[robots]\nmass_kg = -1.0\n", "robots.mass_kg = -1.0: must be > 0"),
    ("[environment]\nslope_deg = 90\n", "environment.slope_deg = 90.0: must be >= 0 and < 90"),
    ("[payload]\ngoal = [3.0, 40.0, 0.0]\n", "payload.goal = [3.0, 40.0, 0.0]: outside the slope's extent"),
    ("[robots]\ncount = 2\n", "has 3 tether nodes but robots.count = 2"),
    ("[robots]\nmass = 1.0\n", "robots.mass: unknown key"),
    ("[robots]\ncount = \"three\"\n", "robots.count = 'three': must be an integer"),
    ("[robots\n", "not valid TOML"),
    ("[simulation]\ncommand_delay_frames = 7\n", "simulation.command_delay_frames = 7: must be >= 0 and <= 4"),
    ("\n# nothing but a comment\n", "an empty profile (no tables)"),
]


@pytest.mark.parametrize("text, message", BAD_PROFILES)
def test_bad_profile_stops_with_one_line_naming_key_and_value(text, message, tmp_path):
    profile = tmp_path / "bad.toml"
    profile.write_text(text)
    out = tmp_path / "out"
    result = _craterhaul("simulate", str(profile), "--out", str(out))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], result.stderr
    assert "Traceback" not in result.stderr
    assert not out.exists()  # nothing written


def test_an_unknown_flag_shows_the_usage_of_its_own_command(tmp_path):
    result = _craterhaul("sil", str(ROOT / "mission_profiles" / "climb_up_15deg.toml"), "--out", str(tmp_path / "out"),
                         "--bogus")
    assert result.returncode == 2
    # One line naming the command and the flag, and where its usage is (not the usage text itself).
    assert result.stderr.strip() == "craterhaul sil: unrecognized arguments: --bogus (see craterhaul sil --help)"
    assert not (tmp_path / "out").exists()


def test_missing_profile_file_is_one_line(tmp_path):
    result = _craterhaul("simulate", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o"))
    assert result.returncode == 2 and "no such profile file" in result.stderr


@pytest.mark.slow
def test_a_terrain_run_plans_and_flies_on_the_profiles_terrain(tmp_path):
    # The plant simulates the crater's relief now (no note that it is a plane), and with [mavlink] upload_plan
    # the in-process run plans the traverse first, as the SIL's ground does.
    text = (ROOT / "mission_profiles" / "crater_wall_traverse.toml").read_text()
    short = tmp_path / "short.toml"
    short.write_text(text.replace("time_limit_s = ", "time_limit_s = 2.0 # ", 1))
    result = _craterhaul("simulate", str(short), "--out", str(tmp_path / "out"), "--quiet")
    assert result.returncode in (0, 1), result.stderr
    assert "plane" not in result.stderr
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["plan"]["hops"] > 0


@pytest.mark.parametrize("command", ["simulate", "sil"])
def test_an_unknown_surface_material_is_refused_before_out_exists(tmp_path, command):
    # The grip model checks the material; the loader sits below it, so the command asks before --out is made.
    text = (ROOT / "mission_profiles" / "climb_up_15deg_basalt.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('material = "basalt"', 'material = "basallt"', 1))
    assert 'material = "basallt"' in bad.read_text()
    result = _craterhaul(command, str(bad), "--out", str(tmp_path / "out"))
    assert result.returncode == 2 and "surface.material = 'basallt': must be one of" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not (tmp_path / "out").exists()


def test_a_plant_state_that_turns_non_finite_ends_the_run_at_once_as_diverged(tmp_path, monkeypatch):
    import orjson

    from craterhaul.app import mission
    from craterhaul.app.cli import main

    real = mission.run_mission

    def poisoned(profile, **kwargs):
        def each_frame(plant, robots) -> None:
            if plant.time_s > 0.5:
                plant.dynamics.state[0][0] = float("nan")  # as a blown-up integration would leave it
        return real(profile, each_frame=each_frame, **kwargs)

    monkeypatch.setattr(mission, "run_mission", poisoned)
    code = main(["simulate", str(ROOT / "mission_profiles" / "climb_up_15deg.toml"), "--out", str(tmp_path / "o"),
                 "--quiet"])
    summary = orjson.loads((tmp_path / "o" / "summary.json").read_bytes())  # valid JSON: no NaN in it
    assert code == 1 and summary["end"] == "diverged" and summary["success"] is False
    assert summary["sim_time_s"] < 1.0 and "frame" in summary["end_message"]
