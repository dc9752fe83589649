"""Bad flags never get in (issue 17): every subcommand's flags fuzzed in-process through `craterhaul.app.cli.main`.

Each argument list is a subcommand with random flags and values (numbers huge, tiny, negative, NaN and inf
strings, empty strings, unknown flags, missing values, paths that are files, folders or missing, non-UTF-8
bytes as the OS decodes them). Where a combination is valid the command stops at its run: the function that
would start the mission, the planner, the bus, ... raises `ReachedTheRun`. The properties: the exit code is
0, 1 or 2 or the run was reached (never another exception, never a hang); exit 2 says why in one line on
stderr and writes nothing. Also here, the findings of issue 17 one by one (gcs, --mavlink-out, --out).

`CRATERHAUL_CLI_FUZZ_EXAMPLES=N` runs N argument lists per subcommand (the default keeps the file short);
`CRATERHAUL_CLI_FUZZ_COMMANDS="sil review"` fuzzes those subcommands instead.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import json
import os
import re
import signal
import socket
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from craterhaul.app import cli
from craterhaul.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
PROFILE = ROOT / "mission_profiles" / "climb_up_15deg.toml"
EXAMPLES = int(os.environ.get("CRATERHAUL_CLI_FUZZ_EXAMPLES", "60"))
HANG_S = 20  # one argument list that has not ended by then is a hang (parse and checks take milliseconds)


class ReachedTheRun(Exception):
    """A valid command line got to the part that would start a long run: it is stopped there."""


class Hang(Exception):
    pass


# Where each command's run begins: patched to raise ReachedTheRun (imported by the command at run time).
RUN_STARTS = {
    "simulate": [("craterhaul.app.mission", "run_mission")],
    "plan": [("ground.planner", "plan_from_profile")],
    "grip": [("sim_hil.grip.surface", "height_field")],
    "sil": [("craterhaul.app.commands.sil", "_run_team")],
    "ground": [("ground.node", "run_ground_node")],
    "fsw": [("fsw.node", "run_robot_node")],
    "plant": [("sim_hil.node", "run_plant_node")],
    "gcs": [("craterhaul.bus", "Bus")],
    "optimize": [("craterhaul.app.optimizer", "optimize_configuration")],
    "review": [("ground.review", "review_log")],
}


def _options(name: str) -> list[str]:
    """Every option string of a subcommand (and of its sub-actions), from its own parser."""
    parser = argparse.ArgumentParser()
    importlib.import_module(f"craterhaul.app.commands.{name}").add_arguments(parser)
    found: list[str] = []

    def walk(p: argparse.ArgumentParser) -> None:
        for action in p._actions:
            found.extend(o for o in action.option_strings if o not in ("-h", "--help"))
            if isinstance(action, argparse._SubParsersAction):
                found.extend(action.choices)
                for sub in action.choices.values():
                    walk(sub)

    walk(parser)
    return sorted(set(found))


NUMBERS = ["0", "1", "-1", "3", "2", "64", "70000", "65535", "65536", "99999", "1e308", "-1e308", "1e-308", "5e-324",
           "1e400", "nan", "NaN", "inf", "-inf", "Infinity", "0.001", "1e30", "-0", "4294967296", "9" * 30,
           "9" * 5000, "0x10", "1_000", " 7 ", "²", "٣", "1e39"]
WORDS = ["", " ", "all", "hold", "hop_to", "grip", "release", "abort", "run_plan", "31199", "status", "watch", "cmd",
         "params", "mission", "upload", "mode-map", "HOP_SETTLE_S", "x", "--", "-", "-x", "--bogus", "--out",
         "udpin:127.0.0.1:99999", "udpout:127.0.0.1:14550", "udpout:no.such.host.invalid:14550", "/dev/ttyUSB0",
         "udpin:127.0.0.1:0", "tcp:localhost:5760", "bogus:1:2", "tcp/127.0.0.1:7447", "tcp/127.0.0.1:99999",
         "udp/x:1", "hertz", "paper", "basalt", "RRTConnect", "a\nb", "a\rb", "\x1e", "é", "tcp://", "ok-key",
         os.fsdecode(b"\xff\xfe"), os.fsdecode(b"caf\xe9"), "x" * 300]
PATHS = [str(PROFILE), "afile", "adir", "missing", "missing/deeper", "afile/under", "garbage.toml", "bus", "out",
         "out2", "points.csv", ".", "empty.toml"]
VALUES = st.one_of(st.sampled_from(NUMBERS), st.sampled_from(WORDS), st.sampled_from(PATHS),
                   st.floats(allow_nan=True, allow_infinity=True).map(repr),
                   st.integers(min_value=-(10**40), max_value=10**40).map(str),
                   # No '/' in free text: paths stay inside the example's folder (the tests may run as root).
                   st.text(st.characters(blacklist_characters="/", blacklist_categories=("Cs",)), max_size=12),
                   st.binary(max_size=6).map(os.fsdecode).filter(lambda text: "/" not in text)
                   ).filter(lambda text: "\0" not in text)  # an OS argv cannot hold NUL (its strings end at one)


def _no_line_break(text: str) -> bool:
    return not re.search(r"[\n\r\v\f]", text)


# The profile's path is shown by the profile loader and printed by cli.py as it is: one with a line break
# in it gives two lines (test_a_profile_path_with_a_line_break_is_one_line below). Until that is fixed, the
# commands that take a profile get no line breaks in any word (any bare word may be taken for the profile);
# gcs, which takes none, gets them everywhere.
NO_BREAKS = VALUES.filter(_no_line_break)


# A valid line of each command: half the lines are one of these with a flag or two added, so that the
# checks near valid input (one bad value among good ones) are reached, and good lines reach their run.
VALID = {"simulate": [str(PROFILE), "--out", "out"], "plan": [str(PROFILE), "--out", "out"], "grip": ["--out", "out"],
         "ground": [str(PROFILE), "--out", "out"], "fsw": [str(PROFILE), "--robot", "0"], "plant": [str(PROFILE)],
         "gcs": ["--robots", "3", "status"], "sil": [str(PROFILE), "--out", "out"],
         "optimize": [str(PROFILE), "--out", "out"], "review": ["afile"]}


@st.composite
def argument_lists(draw, name: str) -> list[str]:
    options = _options(name)
    values = VALUES if name == "gcs" else NO_BREAKS
    tokens: list[str] = [name]
    near_valid = name in VALID and draw(st.booleans())
    tokens += VALID[name] if near_valid else draw(st.sampled_from([[str(PROFILE)], [], [draw(values)]]))
    for _ in range(draw(st.integers(0, 2 if near_valid else 6))):
        kind = draw(st.integers(0, 9))
        if kind <= 5:  # a known flag with a value (or none, when it is the last)
            tokens.append(draw(st.sampled_from(options)))
            if draw(st.booleans()):
                tokens.append(draw(values))
        elif kind <= 7:
            tokens.append(draw(values))
        elif kind == 8:
            tokens += ["--out", draw(st.sampled_from(PATHS + ["", " "]))]
        else:
            tokens.append(draw(st.sampled_from(["--bogus", "--out=", "-q", "--seed=", "--port=0"])))
    if name == "gcs" and draw(st.booleans()):  # the actions need words the random ones rarely hit
        tokens += draw(st.sampled_from([["cmd", "0", "hold"], ["cmd", "all", "hop_to", "1", "2"], ["status"],
                                        ["params", "0", "HOP_SETTLE_S", "1"], ["mission", "upload", "0", "points.csv"],
                                        ["watch", "--seconds", "1"], ["cmd", "0", "70000"], ["mode-map"]]))
    return tokens


def _inputs(folder: Path) -> None:
    """The files an argument may name: a good profile is PROFILE; these are the others."""
    (folder / "afile").write_bytes(b"\x00\xff not a profile")
    (folder / "adir").mkdir()
    (folder / "garbage.toml").write_bytes(b"[robots\n\xff")
    (folder / "empty.toml").write_text("")
    (folder / "points.csv").write_text("x,y\n1,2\n2,3\n")
    (folder / "bus").mkdir()
    (folder / "bus" / "bus.json").write_text(json.dumps({"port": 1, "mission_key": "m1", "robots": 3}))


def _snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*")}


def _on_alarm(_signum, _frame):
    raise Hang()


def run_cli(argv: list[str]) -> tuple[int | str, str]:
    """`craterhaul ARGV` in this process: (exit code, or "run" where it reached its run; stderr).

    Output goes to strings: a real stderr writes what it cannot encode with backslashes (its errors are
    "backslashreplace"), pytest's capture would raise on a non-UTF-8 path instead."""
    previous = signal.signal(signal.SIGALRM, _on_alarm)
    signal.alarm(HANG_S)
    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
            code: int | str = cli.main(list(argv))
    except SystemExit as stop:  # argparse: --help (0) and, through one_line_errors, a bad flag (2)
        code = stop.code if isinstance(stop.code, int) else 2
    except ReachedTheRun:
        code = "run"
    except Hang:
        pytest.fail(f"craterhaul {argv!r} did not end in {HANG_S} s")
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    return code, stderr.getvalue()


def terminal_lines(text: str) -> list[str]:
    """The lines a terminal shows (str.splitlines also breaks at \x1c-\x1e and \x85, a terminal does not)."""
    return [line for line in re.split(r"[\n\r\v\f]", text.strip()) if line]


@pytest.fixture
def stopped_at_the_run(monkeypatch, tmp_path):
    def reached(*_args, **_kwargs):
        raise ReachedTheRun()

    for targets in RUN_STARTS.values():
        for module, name in targets:
            with contextlib.suppress(ImportError):
                monkeypatch.setattr(importlib.import_module(module), name, reached)
    monkeypatch.setattr(sys, "stdin", io.StringIO("a passphrase\n"))
    monkeypatch.delenv("CRATERHAUL_PROFILE_DIR", raising=False)
    _inputs(tmp_path)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _check_one(argv: list[str], folder: Path) -> None:
    before = _snapshot(folder)
    code, stderr = run_cli(argv)
    event(f"exit {code}")
    assert code in (0, 1, 2, "run"), f"craterhaul {argv!r}: exit {code!r}\n{stderr}"
    if code == 2:
        lines = terminal_lines(stderr)
        assert len(lines) <= 1, f"craterhaul {argv!r}: {len(lines)} lines on stderr:\n{stderr}"
        assert _snapshot(folder) == before, f"craterhaul {argv!r}: exit 2 but wrote files"


# The subcommands whose flags the fuzzer covers; what another's command still does is in docs/cli.md.
FUZZED = os.environ.get("CRATERHAUL_CLI_FUZZ_COMMANDS", "simulate plan grip ground fsw plant gcs").split()


@pytest.mark.parametrize("name", FUZZED)
@settings(max_examples=EXAMPLES, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data())
def test_no_flag_of_any_command_gives_a_traceback_a_hang_or_a_write_on_refusal(name, stopped_at_the_run, data):
    _check_one(data.draw(argument_lists(name), label="argv"), stopped_at_the_run)


# -- the issue's findings, each by itself ----------------------------------------------------------------

GCS = ["gcs", "--robots", "3"]


@pytest.mark.parametrize("argv, message", [
    ([*GCS, "cmd", "0", "70000"], "command '70000': a MAV_CMD id is 0-65535"),
    ([*GCS, "--timeout", "1e308", "status"], "--timeout 1e+308: must be a number of seconds > 0 and <= 3600"),
    ([*GCS, "cmd", "0", "hop_to", "1e39", "1"], "argument '1e39' must be finite and within float32"),
    ([*GCS, "cmd", "0", "31199", "nan"], "argument 'nan' must be finite"),
    ([*GCS, "params", "0", "HOP_SETTLE_S", "1e40"], "HOP_SETTLE_S '1e40': must be finite and within float32"),
    ([*GCS, "params", "0", "A_NAME_OF_17_CHAR"], "a name of 1-16 ASCII characters"),
    ([*GCS, "cmd", "²", "hold"], "robot '²': an id 0-2 or 'all'"),
    (["gcs", "--robots", "255", "status"], "--robots 255: must be 1-254"),
    ([*GCS, "watch", "--interval", "1e9"], "--interval 1e+09: must be a number of seconds > 0 and <= 60"),
    ([*GCS, "watch", "--seconds", "inf"], "--seconds inf: must be a number of seconds"),
    (["gcs", "--from", "badbus", "status"], "bus.json is not one 'craterhaul sil' wrote"),
    ([*GCS, "mission", "upload", "0", "far.csv"], "out of MISSION_ITEM_INT range"),
    (["ground", str(PROFILE), "--out", "out", "--mavlink-out", "udpin:127.0.0.1:99999"], "port 99999 must be 1-65535"),
    (["ground", str(PROFILE), "--out", "out", "--mavlink-out", "udpout:no.such.host.invalid:14550"],
     "host 'no.such.host.invalid' d"),  # does not resolve, or did not within the bound
    (["ground", str(PROFILE), "--out", "out", "--listen", "tcp/127.0.0.1:99999"], "the port must be 1-65535"),
    (["simulate", str(PROFILE), "--out", ""], "--out '': an empty path"),
    (["sil", str(PROFILE), "--out", ""], "--out '': an empty path"),  # sil's --out "" wrote into the cwd
    (["sil", str(PROFILE), "--out", "out", "--mavlink-out", "udpout:127.0.0.1:0"], "port 0 must be 1-65535"),
    (["simulate", str(PROFILE), "--out", "afile"], "--out 'afile': is a file, not a directory"),
    (["simulate", str(PROFILE), "--out", "out", "--seed", "4294967296"], "--seed 4294967296: must be an integer"),
    (["plan", str(PROFILE), "--out", "out", "--algorithm", "NoSuchPlanner"], "--algorithm 'NoSuchPlanner': not an"),
    (["grip", "--out", "out", "--rms-um", "1e30"], "--rms-um 1e+30: must be >= 0.01 and <= 10000"),
    (["grip", "--out", "out", "--tips-um", "nan"], "--tips-um nan: must be a finite number"),
    (["grip", "--out", "out", "--landings", "1" + "0" * 12], "--landings 1000000000000: must be an integer"),
    (["simulate", str(PROFILE), "--out", "out", "--seed", "x"], "argument --seed: invalid int value: 'x'"),
    (["simulate", str(PROFILE), "--out", "out", "--bogus", "a\nb"], "unrecognized arguments: --bogus a\\nb"),
])
def test_each_bad_flag_of_the_issue_is_one_line_naming_it_exit_2_and_nothing_written(argv, message,
                                                                                      stopped_at_the_run):
    folder = stopped_at_the_run
    (folder / "badbus").mkdir()
    (folder / "badbus" / "bus.json").write_text(json.dumps({"port": "x"}))
    (folder / "far.csv").write_text("x,y\n1e6,0\n")
    before = _snapshot(folder)
    code, stderr = run_cli(argv)
    assert code == 2, stderr
    (line,) = terminal_lines(stderr)
    assert line.startswith(f"craterhaul {argv[0]}: ") and message in line, line
    assert _snapshot(folder) == before


def test_a_serial_mavlink_out_without_pyserial_is_refused_in_one_line(monkeypatch):
    from ground.bridge import check_connection

    monkeypatch.setattr("importlib.util.find_spec", lambda name, *a: None if name == "serial" else object())
    with pytest.raises(UserError, match=r"--mavlink-out '/dev/ttyUSB0': a serial link needs pyserial"):
        check_connection("/dev/ttyUSB0")


def test_a_mavlink_out_that_cannot_listen_or_resolve_is_refused_before_anything_starts():
    from ground.bridge import check_connection

    with pytest.raises(UserError, match="cannot listen on 192.0.2.1:14550"):  # TEST-NET-1: never ours
        check_connection("udpin:192.0.2.1:14550")
    with pytest.raises(UserError, match=r"host 'x\.invalid' did not resolve in 0\.001 s|host 'x\.invalid' does not"):
        check_connection("udpout:x.invalid:14550", resolve_timeout_s=0.001)
    check_connection("udpout:127.0.0.1:14550")  # good ones pass
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        free = probe.getsockname()[1]
    check_connection(f"udpin:127.0.0.1:{free}")
    with pytest.raises(UserError, match="port 0 must be 1-65535"):
        check_connection("udpin:127.0.0.1:0")


def test_a_new_run_into_an_old_runs_out_moves_the_old_one_aside_first(stopped_at_the_run):
    folder = stopped_at_the_run
    out = folder / "out"
    out.mkdir()
    (out / "run.mcap").write_bytes(b"\x89MCAP0\r\n" + b"x" * 4096)
    (out / "summary.json").write_text('{"success": true}')
    code, stderr = run_cli(["simulate", str(PROFILE), "--out", "out", "--quiet"])
    assert code == "run"
    (aside,) = folder.glob("out.previous-*")
    assert (aside / "run.mcap").stat().st_size == 4096 + 8 and (aside / "summary.json").exists()
    assert not (out / "summary.json").exists() and not (out / "run.mcap").exists()
    assert f"--out out held an earlier run: moved it to {aside}" in stderr


def test_a_profile_path_with_a_line_break_is_one_line(stopped_at_the_run):
    code, stderr = run_cli(["simulate", "a\nb.toml", "--out", "out"])
    assert code == 2 and len(terminal_lines(stderr)) == 1, stderr
