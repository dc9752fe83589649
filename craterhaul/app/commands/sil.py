"""`craterhaul sil PROFILE --out DIR`: a whole mission as separate OS processes over Zenoh.

Starts the plant, one flight-software process per robot and the ground station, waits for the
ground station to judge the mission, then stops the rest. Exit 0 on mission success, 1 on failure,
2 on bad input, 130 on Ctrl-C and 143 on SIGTERM (every ending: docs/endings.md). Ctrl-C or SIGTERM
stops every process within seconds; the ground station still finishes run.mcap. A ground station that
dies leaves a summary.json saying so (`end: ground lost`). Each process's stderr goes to DIR/logs/ROLE.log.

The profile's `[[faults]]` are applied at their sim time (docs/faults.md): the plant applies its own and the
links', and for a `robot_killed` or `robot_hung` fault this process is the supervisor: the plant asks it (on
`supervisor/request`) at the fault's frame, and it SIGKILLs the robot's process, or SIGSTOPs it and SIGCONTs
it at the fault's end, before the lockstep goes on.

DIR/bus.json names the bus (port, mission key, robots, profile, key file) so that
`craterhaul gcs --from DIR ...` can join the running mission. `--mavlink-out CONNECTION` (a
pymavlink connection string, e.g. udpout:127.0.0.1:14550) bridges the robots' MAVLink to a standard
ground station (see ground/bridge.py).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import random
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterable
from pathlib import Path

from craterhaul.app.commands._bus_args import check_mavlink_out
from craterhaul.errors import UserError
from craterhaul.output import check_output_path, claim_output_dir, write_json
from craterhaul.profile import Profile, load_profile

STOP_GRACE_S = 4.0
# The fault kinds this process carries out on the robots' processes, as the plant asks.
PROCESS_FAULTS = ("robot_killed", "robot_hung")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("profile", help="mission profile (TOML)")
    parser.add_argument("--out", required=True, help="directory for run.mcap, summary.json and logs/")
    parser.add_argument("--realtime", action="store_true", help="pace the plant to the wall clock")
    parser.add_argument("--port", type=int, default=0, help="the plant's port on 127.0.0.1 (default: a free one)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.add_argument("--mavlink-out", default="", metavar="CONNECTION",
                        help="bridge MAVLink to a ground station: a pymavlink connection string, "
                             "e.g. udpout:127.0.0.1:14550")
    parser.add_argument("--mavlink-unsigned-gcs", action="store_true",
                        help="with --mavlink-out on a signed mission: take the outside station's commands unsigned "
                             "(the bridge signs them; anyone who can reach its port then commands the team)")
    parser.add_argument("--foxglove", type=int, default=None, metavar="PORT",
                        help="serve the run live to Foxglove (its WebSocket protocol) on 127.0.0.1:PORT")


def free_port() -> int:
    return free_ports(1)[0]


# Where the SIL's own ports are drawn from: below the kernel's ephemeral range, which every port-0 bind and
# every outgoing connection takes its port from. A port drawn from inside it could be taken by any process's
# next connection in the seconds between choosing it and the child's listen (a robot then stops with "address
# already in use"); below it, only another process choosing ports the same way can, and the probe sees one that did.
CHOSEN_PORTS_BELOW_EPHEMERAL = 12000
_port_draw = random.SystemRandom()  # not a simulation draw: no seed, two concurrent SILs must differ


def _ephemeral_range() -> tuple[int, int]:
    try:
        low, high = (int(part) for part in Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
        return low, high
    except (OSError, ValueError):
        return 32768, 60999  # Linux's default


def free_ports(count: int, taken: Iterable[int] = ()) -> list[int]:
    """`count` different loopback ports free now, none in the kernel's ephemeral range and none of `taken`
    (ports already handed out whose listener may not be up yet; all held at once while chosen, so none repeats)."""
    low = _ephemeral_range()[0]
    candidates = range(max(1024, low - CHOSEN_PORTS_BELOW_EPHEMERAL), low)
    probes: list[socket.socket] = []
    try:
        taken = set(taken)
        for port in _port_draw.sample(candidates, min(len(candidates), 50 * count)):
            if port in taken:
                continue
            probe = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                probe.close()
                continue
            probes.append(probe)
            if len(probes) == count:
                return [probe.getsockname()[1] for probe in probes]
        while len(probes) < count:  # a crowded range below the ephemeral one: the kernel's choice, as before
            probe = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            probe.bind(("127.0.0.1", 0))
            if probe.getsockname()[1] in taken:
                probe.close()
                continue
            probes.append(probe)
        return [probe.getsockname()[1] for probe in probes]
    finally:
        for probe in probes:
            probe.close()


def _last_line(log: Path) -> str:
    lines = [line for line in log.read_text(errors="replace").splitlines() if line.strip()]
    # Its own "craterhaul fsw: " prefix goes: ours comes first.
    return re.sub(r"^craterhaul \w+: ", "", lines[-1].strip()) if lines else "(nothing in its log)"


def _check_port_free(port: int) -> None:
    if not 0 < port < 65536:
        raise UserError(f"--port {port}: must be 1-65535")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        # As Zenoh binds: a port whose last run's connections are in TIME_WAIT is free to listen on.
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(("127.0.0.1", port))
        except OSError as error:
            raise UserError(f"--port {port}: cannot listen on 127.0.0.1 ({error.strerror.lower()})") from None


def _die_with_parent() -> None:
    """Linux: a child gets SIGTERM if `craterhaul sil` itself dies, so no process is orphaned."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _robot_or_ground_child() -> None:
    """A robot or the ground: die with the parent, and never preempt the plant when woken.

    SCHED_BATCH (Linux, no privilege needed) only turns off wakeup preemption; the CPU share stays
    fair, so the ground is not starved (unlike a higher nice value, see docs/architecture.md). Without
    it each of the plant's puts woke a robot that took the plant's core, and the plant sent the last
    robot its frame only after the first ones had answered.
    """
    _die_with_parent()
    if hasattr(os, "SCHED_BATCH"):
        try:
            os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
        except OSError:
            pass


def explicit_mesh(roles: list[str], plant_port: int) -> tuple[dict[str, str], dict[str, list[str]]]:
    """Each role's endpoint, and its bus arguments for an explicit mesh of `roles` (plant first).

    Every process listens on a port of its own and links to every process before it in `roles`
    (retried until the link stands), so no link depends on gossip succeeding under load: a gossip
    link that fails once is never retried, and peers do not forward for each other (docs/bus.md).
    """
    # The plant's port was chosen before (its probe closed, the plant perhaps not listening yet): never again.
    ports = iter(free_ports(len(roles) - 1, taken=[plant_port]))
    endpoints = {role: f"tcp/127.0.0.1:{plant_port if role == 'plant' else next(ports)}" for role in roles}
    mesh = {role: ["--no-gossip", "--listen", endpoints[role],
                   *[a for other in roles[: roles.index(role)] for a in ("--connect", endpoints[other])]]
            for role in roles}
    return endpoints, mesh


def _checked_profile(args: argparse.Namespace) -> tuple[Path, Profile]:
    """The profile, with everything every process would refuse checked before any starts."""
    check_output_path(args.out)
    profile_path = Path(args.profile)
    profile = load_profile(profile_path)  # bad input stops here, before anything starts
    if args.mavlink_out:
        check_mavlink_out(args.mavlink_out)
    if profile.mavlink.key_file:  # every process would fail on it, after all of them had started
        from craterhaul.mavlink.codec import SigningKeyError, signing_key_for

        try:
            signing_key_for(profile)
        except SigningKeyError as error:
            raise UserError(str(error)) from None
    from sim_hil.plant import check_world

    check_world(profile)  # the plant would refuse these after every process had started
    if args.port:
        _check_port_free(args.port)
    if args.foxglove is not None:
        _check_port_free(args.foxglove)
    if args.mavlink_unsigned_gcs and not args.mavlink_out:
        raise UserError("--mavlink-unsigned-gcs: only with --mavlink-out (there is no bridge without it)")
    return profile_path, profile


def _write_bus_info(out: Path, profile_path: Path, profile: Profile, port: int, mission_key: str,
                    endpoints: dict[str, str], mavlink_out: str) -> None:
    """DIR/bus.json, which `craterhaul gcs --from DIR` joins the running mission by."""
    bus_info = {"port": port, "mission_key": mission_key, "robots": profile.robots.count, "endpoints": endpoints,
                "profile": str(profile_path.resolve()),
                "key_file": str(profile.key_file_path()) if profile.mavlink.key_file else "",
                "ground_system_id": profile.mavlink.ground_system_id, "mavlink_out": mavlink_out,
                "pid": os.getpid()}
    write_json(out / "bus.json", bus_info)
    print(f"craterhaul sil: bus tcp/127.0.0.1:{port}, mission key {mission_key} ({out / 'bus.json'}; "
          f"join with: craterhaul gcs --from {out} status)", file=sys.stderr, flush=True)


class StopSignals:
    """SIGINT and SIGTERM, noted while the team runs (the ground is stopped first, then the rest)."""

    def __init__(self) -> None:
        self.received: int | None = None
        self._previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

    def _on_signal(self, signum: int, _frame: object) -> None:
        self.received = signum

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


class Processes:
    """The SIL's child processes, each with its stderr in logs/ROLE.log (the ground's on the terminal)."""

    def __init__(self, logs: Path, common: list[str], mesh: dict[str, list[str]]) -> None:
        self.logs, self.common, self.mesh = logs, common, mesh
        self.children: dict[str, subprocess.Popen] = {}
        self._log_files: list = []

    def log_of(self, role: str) -> Path:
        return self.logs / f"{role.replace('/', '_')}.log"

    def start(self, role: str, arguments: list[str], to_terminal: bool = False) -> None:
        log = open(self.log_of(role), "wb")  # noqa: SIM115 - closed in stop()
        self._log_files.append(log)
        # A process group of its own: Ctrl-C at the terminal reaches only our group, and we stop the
        # ground first, so that it ends the mission and records it as stopped instead of seeing every
        # robot die at once. Not a session of its own: with the kernel's autogroup scheduling each
        # session is a group that gets an equal CPU share, and the SIL ran about 10% slower that way.
        self.children[role] = subprocess.Popen(
            [sys.executable, "-m", "craterhaul.app.cli", *arguments, *self.common, *self.mesh[role]],
            stdin=subprocess.DEVNULL, stdout=None if to_terminal else log, stderr=None if to_terminal else log,
            process_group=0, preexec_fn=_die_with_parent if role == "plant" else _robot_or_ground_child)

    def refused(self) -> str | None:
        """A process that stopped on bad input (exit 2: a port taken, an address not ours), but the ground,
        whose own code is returned."""
        return next((role for role, child in self.children.items() if role != "ground" and child.poll() == 2), None)

    def stop(self) -> None:
        """The ground first (it sends the team its stop and finishes run.mcap), then the rest; killed after
        `STOP_GRACE_S`."""
        deadline = time.monotonic() + STOP_GRACE_S
        ground = self.children.get("ground")
        if ground is not None and ground.poll() is None:
            ground.send_signal(signal.SIGTERM)
            try:
                ground.wait(timeout=STOP_GRACE_S - 1.0)
            except subprocess.TimeoutExpired:
                pass
        for child in self.children.values():
            if child.poll() is None:
                child.send_signal(signal.SIGTERM)
        for child in self.children.values():
            try:
                child.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
        for log in self._log_files:
            log.close()


class Supervisor:
    """The plant's scheduled kills and hangs of robots' processes, carried out: SIGKILL, SIGSTOP, SIGCONT.

    It joins the bus as role `supervisor`, linked to the plant alone (a link to the ground forming mid-run once
    cost the ground a lockstep batch); each request it answers
    on `supervisor/done` once the signal is sent (the plant steps on only then, so the process stops at the
    same frame in every run)."""

    def __init__(self, processes: Processes, mission_key: str, endpoints: dict[str, str]) -> None:
        from craterhaul.bus import Bus, BusConfig

        self.processes = processes
        config = BusConfig(role="supervisor", mission=mission_key, listen=[],
                           connect=[endpoints["plant"]], gossip=False)
        self.bus = Bus(config)
        self.requests = self.bus.subscribe(self.bus.topics.supervisor_request())
        self.done_key = self.bus.topics.supervisor_done()
        self.stopped: set[str] = set()

    def serve(self, wait_s: float) -> None:
        """Carry out the requests that come within `wait_s`."""
        from craterhaul.bus import payload_of, robot_role  # loaded with the bus already (Supervisor opened one)

        sample = self.requests.recv(timeout_s=wait_s)
        while sample is not None:
            try:
                request = json.loads(payload_of(sample))
                action, role = str(request["action"]), robot_role(int(request["robot"]))
                ok, detail = self._carry_out(action, role)
                answer = {"id": request["id"], "ok": ok, "detail": detail}
            except (ValueError, KeyError, TypeError) as error:
                answer = {"id": None, "ok": False, "detail": f"not a supervisor request ({error})"}
            print(f"craterhaul sil: supervisor: {answer['detail']}", file=sys.stderr, flush=True)
            self.bus.put(self.done_key, json.dumps(answer).encode())
            sample = self.requests.try_recv()

    def _carry_out(self, action: str, role: str) -> tuple[bool, str]:
        child = self.processes.children.get(role)
        if child is None or child.poll() is not None:
            return False, f"{action} {role}: no such process running"
        signals = {"kill": signal.SIGKILL, "hang": signal.SIGSTOP, "resume": signal.SIGCONT}
        if action not in signals:
            return False, f"{action} {role}: unknown action"
        child.send_signal(signals[action])
        if action == "kill":
            child.wait()
        (self.stopped.add if action == "hang" else self.stopped.discard)(role)
        return True, f"{action} {role} (pid {child.pid}) done"

    def close(self) -> None:
        """Let every process it stopped run again (so that it can stop), then leave the bus."""
        for role in sorted(self.stopped):
            child = self.processes.children[role]
            if child.poll() is None:
                child.send_signal(signal.SIGCONT)
        self.stopped.clear()
        self.bus.close()


def _run_team(processes: Processes, profile_path: Path, robot_roles: list[str], args: argparse.Namespace, out: Path,
              signals: StopSignals, supervisor: Supervisor | None) -> str | None:
    """Start the plant, the robots and the ground, and wait for the ground to judge the mission (it sees any
    other process go through liveliness), carrying out the supervisor's part meanwhile; the role of a process
    that stopped on bad input, if one did."""
    processes.start("plant", ["plant", str(profile_path), *(["--realtime"] if args.realtime else []),
                              *(["--supervised"] if supervisor is not None else [])])
    for robot, role in enumerate(robot_roles):
        processes.start(role, ["fsw", str(profile_path), "--robot", str(robot)])
    if args.foxglove is not None:
        processes.start("live", ["live", str(profile_path), "--foxglove", str(args.foxglove)])
    processes.start("ground", ["ground", str(profile_path), "--out", str(out), *(["--quiet"] if args.quiet else []),
                               *(["--mavlink-out", args.mavlink_out] if args.mavlink_out else []),
                               *(["--mavlink-unsigned-gcs"] if args.mavlink_unsigned_gcs else [])], to_terminal=True)
    ground = processes.children["ground"]
    refused = None
    while ground.poll() is None and signals.received is None and refused is None:
        refused = processes.refused()
        if supervisor is not None:
            supervisor.serve(0.05)
        else:
            time.sleep(0.05)
    if signals.received is not None:
        print("craterhaul sil: stopping every process", file=sys.stderr, flush=True)
    return refused


def run(args: argparse.Namespace) -> int:
    profile_path, profile = _checked_profile(args)
    out = claim_output_dir(args.out, "sil")  # an earlier run there is moved aside and said so, never cut
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    port = args.port or free_port()
    mission_key = f"m{os.getpid()}"
    from craterhaul.bus import robot_role  # the role names the nodes announce themselves by

    robot_roles = [robot_role(robot) for robot in range(profile.robots.count)]
    endpoints, mesh = explicit_mesh(["plant", "ground", *robot_roles, *(["live"] if args.foxglove is not None else [])],
                                    port)
    _write_bus_info(out, profile_path, profile, port, mission_key, endpoints, args.mavlink_out)
    processes = Processes(logs, ["--port", str(port), "--mission-key", mission_key], mesh)
    signals = StopSignals()
    supervisor = None
    try:
        if any(fault.kind in PROCESS_FAULTS for fault in profile.faults):
            supervisor = Supervisor(processes, mission_key, endpoints)
        refused = _run_team(processes, profile_path, robot_roles, args, out, signals, supervisor)
    finally:
        if supervisor is not None:
            supervisor.close()
        processes.stop()
        signals.restore()
    if signals.received is not None:
        return 130 if signals.received == signal.SIGINT else 143
    if refused is not None:
        raise UserError(f"{refused} stopped on bad input: {_last_line(processes.log_of(refused))}")
    code = processes.children["ground"].returncode
    if code in (0, 1, 2):
        return code  # the ground said why on the terminal and in summary.json
    return _ground_lost(out, code)


def _ground_lost(out: Path, code: int) -> int:
    """The ground died (killed, or crashed) before it wrote its summary: say so, in one line and in summary.json."""
    how = f"killed by signal {-code}" if code < 0 else f"exit {code}"
    message = f"the ground station died ({how}): nothing judged the mission; run.mcap may be unfinished"
    print(f"craterhaul sil: {message}", file=sys.stderr, flush=True)
    write_json(out / "summary.json", {"success": False, "end": "ground lost", "end_message": message})
    return 1
