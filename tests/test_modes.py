"""One vocabulary of modes and grip states (issue 14): the enums, their MAVLink mapping, and every place a
user reads them (the progress lines, `gcs`, summary.json, the review) printing the same words."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")

from craterhaul.mavlink.interfaces import (  # noqa: E402
    MODE_ON_WIRE,
    CustomMode,
    HopPhase,
    SystemStatus,
    mode_from_wire,
    mode_to_wire,
)
from craterhaul.messages import MessageError, RobotOutput, RobotStatus, decode, encode, json_schema  # noqa: E402
from craterhaul.modes import AIRBORNE, GripState, Mode  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DIALECT_XML = ROOT / "craterhaul" / "mavlink" / "craterhaul.xml"


def _dialect_enum(name: str) -> dict[str, int]:
    """{entry name without the enum's prefix: value} of one enum of our dialect's XML."""
    for enum in ET.parse(DIALECT_XML).getroot().iter("enum"):
        if enum.get("name") == name:
            return {entry.get("name").removeprefix(name + "_"): int(entry.get("value")) for entry in enum.iter("entry")}
    raise AssertionError(f"no enum {name} in {DIALECT_XML}")


# -- the enums and their wire mapping ------------------------------------------------------------------------

def test_every_mode_maps_to_the_wire_and_back_to_itself():
    assert set(MODE_ON_WIRE) == set(Mode)
    for mode in Mode:
        wire = mode_to_wire(mode)
        assert mode_to_wire(str(mode)) == wire  # the executive's plain words map the same
        assert mode_from_wire(int(wire.custom_mode), int(wire.system_status), int(wire.hop_phase)) is mode
    # no two modes share all three: an operator can tell every one apart
    assert len(set(MODE_ON_WIRE.values())) == len(Mode)
    # the airborne modes are exactly those that fly a HOP
    assert {mode for mode, wire in MODE_ON_WIRE.items() if wire.custom_mode == CustomMode.HOP} == AIRBORNE
    with pytest.raises(ValueError):
        mode_to_wire("CLIMB")  # a custom mode's name is not a Mode


def test_a_phase_older_than_the_heartbeat_never_changes_which_custom_mode_it_reads():
    active = int(SystemStatus.ACTIVE)
    assert mode_from_wire(CustomMode.HOP, active, HopPhase.IDLE) is Mode.RELEASING  # the phase not heard yet
    assert mode_from_wire(CustomMode.CLIMB, active, HopPhase.FLIGHT) is Mode.GRIPPED  # a landed hop's last phase
    assert mode_from_wire(CustomMode.HOLD, int(SystemStatus.STANDBY), HopPhase.IDLE) is Mode.DONE
    assert mode_from_wire(CustomMode.HOLD, int(SystemStatus.CRITICAL), HopPhase.IDLE) is Mode.HOLD
    assert mode_from_wire(CustomMode.INIT, active, HopPhase.IDLE) is None
    assert mode_from_wire(CustomMode.RUN_PLAN, active, HopPhase.IDLE) is None
    assert mode_from_wire(99, active, HopPhase.IDLE) is None


def test_the_dialect_xml_agrees_with_the_python_mapping():
    assert _dialect_enum("CRATERHAUL_MODE") == {member.name: member.value for member in CustomMode}
    assert _dialect_enum("CRATERHAUL_HOP_PHASE") == {member.name: member.value for member in HopPhase}
    assert _dialect_enum("CRATERHAUL_GRIP_STATE") == {state.name: state.wire for state in GripState}
    for state in GripState:
        assert GripState.from_wire(state.wire) is state
    assert GripState.from_wire(3) is None


# -- the messages ------------------------------------------------------------------------------------------

def _status(**changes) -> RobotStatus:
    fields = dict(robot=1, time_s=0.5, mode=Mode.THRUSTING, grip_state=GripState.RELEASED, hops_done=2,
                  position=[3.0, 4.0, 0.0], position_sigma=[0.01, 0.01, 0.02])
    return RobotStatus(**{**fields, **changes})


def test_statuses_carry_the_words_and_decode_to_the_enums():
    from craterhaul.messages import ActuatorCommand

    payload = encode(RobotOutput(ActuatorCommand(1, 7, [0.0, 0.0, 0.0]), _status()))
    assert b'"mode":"THRUSTING","grip_state":"RELEASED"' in payload  # orjson writes the word
    status = decode(RobotOutput, payload).status
    assert status.mode is Mode.THRUSTING and status.grip_state is GripState.RELEASED
    # A status as the robots wrote it before these were enums (plain words) reads the same.
    before = (b'{"robot":0,"time_s":1.0,"mode":"GRIPPED","grip_state":"ENGAGED","hops_done":0,'
              b'"position":[0,0,0],"position_sigma":[0,0,0],"failed_grips":0,"hold_reason":""}')
    old = decode(RobotStatus, before)
    assert old.mode is Mode.GRIPPED and old.grip_state is GripState.ENGAGED
    # A word of another vocabulary is refused on the way in, naming the field.
    for field, word in (("mode", "CLIMB"), ("grip_state", "GRIPPED")):
        with pytest.raises(MessageError, match=f"{word}.*{field}"):
            decode(RobotStatus, before.replace(b'"GRIPPED"' if field == "mode" else b'"ENGAGED"',
                                               f'"{word}"'.encode()))
    schema = json_schema(RobotStatus)["properties"]
    assert schema["mode"] == {"type": "string", "enum": [mode.value for mode in Mode]}
    assert schema["grip_state"]["enum"] == ["RELEASED", "ENGAGED", "SLIPPING"]


# -- what a user reads ---------------------------------------------------------------------------------------

def test_gcs_status_shows_the_robots_mode_word():
    """The console fed the telemetry a robot in each mode streams: its status row says that Mode."""
    from craterhaul.profile import load_profile
    from craterhaul.statics import initial_robot_positions
    from fsw.flight_software import RobotFlightSoftware
    from fsw.link import RobotLink
    from ground.gcs import TeamConsole

    profile = load_profile(ROOT / "mission_profiles" / "climb_up_15deg.toml")
    fsw = RobotFlightSoftware(profile, 1, initial_robot_positions(profile)[1])
    link, console = RobotLink(fsw), TeamConsole(2)
    now = 0.0
    for mode in (Mode.GRIPPED, Mode.RELEASING, Mode.THRUSTING, Mode.GRIP_ATTEMPT, Mode.GRIPPED, Mode.HOLD,
                 Mode.SAFE, Mode.DONE):
        fsw.mode = str(mode)  # as the executive sets it
        fsw.grip.state = str(GripState.RELEASED if mode.airborne else GripState.ENGAGED)
        now += 1.0  # every stream is due again
        for frame in link.telemetry(now, link.snapshot(True, "", None, [])):
            console.handle(1, frame, now)
        row = console.status_rows(now)[1]
        assert (row[1], row[2]) == (mode, GripState.RELEASED if mode.airborne else GripState.ENGAGED), mode
    assert console.status_rows(now)[0][1] == "?"  # robot 0 was never heard


@pytest.mark.slow  # a whole climb in a process of its own
def test_the_progress_lines_and_summary_json_of_simulate_say_mode_words(tmp_path):
    lines = (ROOT / "mission_profiles" / "climb_up_15deg.toml").read_text().splitlines()
    lines = ["time_limit_s = 12.0" if line.startswith("time_limit_s") else line for line in lines]
    profile = tmp_path / "short.toml"
    profile.write_text("\n".join(lines) + "\n")
    result = subprocess.run([sys.executable, "-m", "craterhaul.app.cli", "simulate", str(profile), "--out",
                             str(tmp_path / "out")], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert result.returncode == 1, result.stderr  # the short time limit ends it
    progress = [line for line in result.stderr.splitlines() if line.startswith("  t = ")]
    assert len(progress) >= 2
    for line in progress:
        words = line.split("modes ")[1].split()
        assert len(words) == 3 and set(words) <= set(Mode), line
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert set(summary["final_modes"]) == {"0", "1", "2"} and set(summary["final_modes"].values()) <= set(Mode)


def test_the_review_reports_mode_and_grip_words(tmp_path, capsys):
    from craterhaul.app.cli import main
    from ground.review import review_log
    from ground.review_synthetic import write_log

    write_log(tmp_path / "log.mcap", 120)  # robot 2's turn ends mid-release: it is THRUSTING at the end
    review = review_log(tmp_path / "log.mcap")
    assert review.summary()["final_modes"] == {"0": "GRIPPED", "1": "GRIPPED", "2": "THRUSTING"}
    assert {state for track in review.robots.values() for _, state in track.grip_changes} == \
        {GripState.ENGAGED, GripState.RELEASED}
    assert main(["review", str(tmp_path / "log.mcap")]) == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if "final mode per robot" in line)
    assert "0: GRIPPED  1: GRIPPED  2: THRUSTING" in row
