"""What several test files share: profile copies, starting and stopping the SIL's processes, waiting on a
condition, reading a recording; and the SIL runs that tests in several files only read (each started once a
session, the first time a test asks for it: a SIL's five processes cost more to start than a short run)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import settings

# Property tests draw the same examples on every run (derandomize: a suite that passed passes again, on CI as
# here); `pytest --hypothesis-profile explore` draws fresh ones, for looking for new counterexamples.
settings.register_profile("craterhaul", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "craterhaul"))

ROOT = Path(__file__).resolve().parents[1]
PROFILES = ROOT / "mission_profiles"
PYTHON = [sys.executable, "-m", "craterhaul.app.cli"]
ROLES = ["plant", "ground", "robot/0", "robot/1", "robot/2"]


def profile_copy(directory: Path, source: str = "climb_up_15deg.toml", name: str = "short", *,
                 mavlink: str | None = None, **values: object) -> Path:
    """A copy of a shipped profile with `key = value` lines replaced: each key's first line, which for
    time_limit_s is the [mission] one (the crater's [planner] has one too). With `mavlink`, the profile's
    [mavlink] table is replaced by that text. A key the profile lacks is an error, not a copy left unchanged."""
    lines = (PROFILES / source).read_text().splitlines()
    for key, value in values.items():
        at = next((i for i, line in enumerate(lines) if line.split("=")[0].strip() == key), None)
        if at is None:
            raise KeyError(f"{source} has no line {key} = ...")
        lines[at] = f"{key} = {value}"
    if mavlink is not None:
        kept, inside = [], False
        for line in lines:
            if line.strip().startswith("["):
                inside = line.strip() == "[mavlink]"
            if not inside:
                kept.append(line)
        lines = [*kept, "", "[mavlink]", mavlink]
    path = directory / f"{name}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def wait_for(condition: Callable[[], object], what: str, deadline_s: float = 180.0,
             on_fail: Callable[[], str] = lambda: "", every_s: float = 0.05) -> None:
    """Poll a condition (a log line, a file, a process state) until it holds; fail after a generous deadline
    (a guard against a hang, not a duration)."""
    deadline = time.monotonic() + deadline_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"{what}: not within {deadline_s:g} s" + on_fail())
        time.sleep(every_s)


def text_of(path: Path) -> str:
    return path.read_text(errors="replace") if path.exists() else ""


def log_tails(directory: Path, characters: int = 2000) -> str:
    return "".join(f"\n--- {log.name}\n{log.read_text(errors='replace')[-characters:]}"
                   for log in sorted(directory.glob("*.log")))


def start_cli(arguments: list[str], log: Path) -> subprocess.Popen:
    """One `craterhaul` process, its output to a log file."""
    return subprocess.Popen([*PYTHON, *arguments], stdout=open(log, "wb"), stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL)


def start_team(profile: Path, directory: Path, key: str, out: Path) -> dict[str, subprocess.Popen]:
    """The plant, three robots and the ground as separate processes, linked the way `craterhaul sil` links
    them (an explicit mesh; gossip mode has tests of its own in test_bus), each logging to directory/NAME.log."""
    from craterhaul.app.commands.sil import explicit_mesh, free_port

    port = free_port()
    _, mesh = explicit_mesh(ROLES, port)
    common = ["--port", str(port), "--mission-key", key]
    processes = {"plant": start_cli(["plant", str(profile), *common, *mesh["plant"]], directory / "plant.log")}
    for robot in range(3):
        processes[f"robot{robot}"] = start_cli(["fsw", str(profile), "--robot", str(robot), *common,
                                                *mesh[f"robot/{robot}"]], directory / f"robot{robot}.log")
    processes["ground"] = start_cli(["ground", str(profile), "--out", str(out), *common, *mesh["ground"]],
                                    directory / "ground.log")
    return processes


def stop_all(processes: Iterable[subprocess.Popen]) -> None:
    """Terminate what still runs (a stopped process is continued first, so that it can take the signal)."""
    processes = [process for process in processes if process is not None]
    for process in processes:
        if process.poll() is None:
            process.send_signal(signal.SIGCONT)
            process.terminate()
    for process in processes:
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def run_sil(profile: Path, out: Path, *extra: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """`craterhaul sil PROFILE --out OUT --quiet`, to its end."""
    return subprocess.run([*PYTHON, "sil", str(profile), "--out", str(out), "--quiet", *extra], capture_output=True,
                          text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def lockstep_payloads(path: Path, prefixes: tuple[str, ...] = ("sensor/", "command/", "truth")
                      ) -> dict[str, list[bytes]]:
    """Each lockstep channel's payloads (sensor/, command/, truth, or the channels of `prefixes`) in file order,
    each payload at its first appearance only: a resent frame and its repeated answer (the same bytes, sent
    again after a silence, possibly after the next frame) are the lockstep protocol at work, not a difference."""
    from mcap.reader import make_reader

    payloads: dict[str, list[bytes]] = {}
    seen: set[tuple[str, bytes]] = set()
    with open(path, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            if channel.topic.startswith(prefixes) and (channel.topic, message.data) not in seen:
                seen.add((channel.topic, message.data))
                payloads.setdefault(channel.topic, []).append(message.data)
    return payloads


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


# ------------------------------------------------------------------------------------------------
# SIL runs shared by the tests that only read what they leave (each test still checks its own things)


@dataclass(frozen=True)
class SilRun:
    """A finished `craterhaul sil` run: its profile, its output directory and how the command ended."""

    profile: Path
    out: Path
    result: subprocess.CompletedProcess

    @property
    def summary(self) -> dict:
        return json.loads((self.out / "summary.json").read_text())

    @property
    def mcap(self) -> Path:
        return self.out / "run.mcap"


class SilRuns:
    """SIL runs made once a session, by a name and what they run; a second ask for the same run reads it."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.runs: dict[str, SilRun] = {}

    def get(self, name: str, make_profile: Callable[[Path], Path], *extra: str, timeout: float = 600) -> SilRun:
        if name not in self.runs:
            directory = self.directory / name
            directory.mkdir()
            profile = make_profile(directory)
            self.runs[name] = SilRun(profile, directory / "out", run_sil(profile, directory / "out", *extra,
                                                                         timeout=timeout))
        return self.runs[name]


@pytest.fixture(scope="session")
def sil_runs(tmp_path_factory) -> SilRuns:
    return SilRuns(tmp_path_factory.mktemp("shared_sil"))


@pytest.fixture(scope="session")
def short_climb_runs(sil_runs):
    """The climb up cut to 12 s of sim time (600 frames), ended by its time limit, with a command delay of
    0 or 1 frame: `short_climb_runs(delay)`. Read by the lockstep, in-process, review and repair tests."""

    def run(delay: int) -> SilRun:
        return sil_runs.get(f"short_climb_delay{delay}", lambda directory: profile_copy(
            directory, time_limit_s="12.0", command_delay_frames=str(delay)))

    return run


# Halfway along the paper's descent, from R_0 = (3, 8) to R_final = (2.1, 4.1): 21 hops and 70 s of sim time
# instead of 42 hops and 135 s, the same slope, team, gait and controller to a mission that completes.
HALF_DESCENT_GOAL = "[2.55, 6.05, 0.0]"
HALF_DESCENT_HOPS = 21


def half_descent(directory: Path) -> Path:
    """The paper's climb down with its goal halfway along the way (a whole mission, to `complete`)."""
    return profile_copy(directory, "climb_down_15deg.toml", "half_descent", goal=HALF_DESCENT_GOAL)


@pytest.fixture(scope="session")
def descent_run(sil_runs) -> SilRun:
    """The climb down to its halfway goal, whole, in the SIL: read by the in-process comparison and the
    hung-robot test (which flies it again with a hang and compares the two byte for byte)."""
    return sil_runs.get("half_descent", half_descent)


@pytest.fixture(scope="session")
def crater_plan_run(sil_runs) -> SilRun:
    """The crater traverse with a signed plan upload, cut to 40 s of sim time: read by the plan-upload test
    and the review's command matching."""
    from craterhaul.mavlink.codec import write_signing_key

    def make(directory: Path) -> Path:
        write_signing_key(directory / "mission.key")
        return profile_copy(directory, "crater_wall_traverse.toml", "crater", time_limit_s="40.0",
                            mavlink='key_file = "mission.key"\nupload_plan = true')

    return sil_runs.get("crater_plan", make)


# The shared runs' fixtures, most particular first (each of the others asks for sil_runs).
SHARED_RUNS = ("short_climb_runs", "descent_run", "crater_plan_run", "sil_runs")


def _shared_setup(item) -> str | None:
    """The costly setup a test shares with others: the shared SIL run it reads (by its fixture's name), or its
    module, if it uses a fixture made once per module; None if it shares none."""
    names = set(getattr(item, "fixturenames", ()))
    for name in SHARED_RUNS:
        if name in names:
            return name
    definitions = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", {})
    if any(getattr(d, "scope", None) == "module" for defs in definitions.values() for d in defs):
        return item.nodeid.split("::")[0]
    return None


@pytest.hookimpl(tryfirst=True)  # before `-m` selects on the marks
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """A test that reads a shared SIL run is a multi-process test, however quick its own part: slow. With
    pytest-xdist (`--dist loadgroup`), the tests that share a setup run on one worker, so it is made once.
    The files that hold slow tests go first (each file's tests together and in order), so that the two
    workers do not end on one long test each in turn while the other waits."""
    for item in items:
        shared = _shared_setup(item)
        if shared in SHARED_RUNS:
            item.add_marker(pytest.mark.slow)
        if shared is not None:
            item.add_marker(pytest.mark.xdist_group(shared))
    slow_files = {item.nodeid.split("::")[0] for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.nodeid.split("::")[0] not in slow_files)


def pytest_report_header(config) -> str:
    return f"CPUs {os.cpu_count()}, load average {', '.join(f'{x:.2f}' for x in os.getloadavg())}"
