"""`craterhaul gcs`: the operator console for a running SIL (or any robots on the bus).

    craterhaul gcs keygen FILE [--passphrase-stdin] write a new signing key (mode 0600); from a passphrase
                                                    read on stdin: the key MAVProxy's `signing key PASS` uses
    craterhaul gcs mode-map                         JSON for ~/.pymavlink/custom_mode_map.json: our mode names
                                                    in pymavlink and MAVProxy (`mode HOLD`)
    craterhaul gcs --from DIR status [--json]       one table: mode, grip, position, fuel, link age
    craterhaul gcs --from DIR watch [--seconds N]   the table, live, until Ctrl-C or N seconds
    craterhaul gcs --from DIR cmd ROBOT COMMAND [ARGS]   e.g. cmd 0 hop_to 3.2 2.9, cmd all hold
    craterhaul gcs --from DIR params ROBOT [NAME [VALUE]]
    craterhaul gcs --from DIR mission upload ROBOT FILE  (JSON [[x, y], ...] or CSV x,y lines)

`--from DIR` reads DIR/bus.json as `craterhaul sil --out DIR` writes it (port, mission key, robot
count, key file); `--port/--mission-key/--robots/--key` say the same by hand. ROBOT is an id or
`all`; ABORT always goes to every robot. Exit 0 when every robot accepted (status: was heard), 1 when
one refused or did not answer, 2 on bad input (one line).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import sys
import time
from pathlib import Path

from craterhaul.app.commands._bus_args import add_bus_arguments, bus_config
from craterhaul.errors import UserError, one_line_errors
from craterhaul.output import table

JOIN_TIMEOUT_S = 5.0
MOST_WAIT_S = 3600.0  # --timeout and --seconds: an hour at most, so every wait ends
MOST_INTERVAL_S = 60.0
MOST_ROBOTS = 254  # system ids 1..robots (uint8), 255 is the ground station's
PARAM_NAME_LENGTH = 16  # PARAM_*.param_id is char[16]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--from", dest="from_dir", default=None, metavar="DIR",
                        help="join the SIL whose --out is DIR (reads DIR/bus.json)")
    parser.add_argument("--robots", type=int, default=None, help="robot count (default: from bus.json, else 3)")
    parser.add_argument("--key", default=None, metavar="FILE", help="signing key file (default: bus.json's)")
    parser.add_argument("--unsigned", action="store_true", help="send unsigned even if the mission has a key")
    parser.add_argument("--timeout", type=float, default=None, help="seconds to wait for answers")
    add_bus_arguments(parser)
    sub = parser.add_subparsers(dest="action", metavar="ACTION")
    sub.required = True
    keygen = sub.add_parser("keygen", help="write a new 32-byte signing key file (0600)")
    keygen.add_argument("file")
    keygen.add_argument("--passphrase-stdin", action="store_true",
                        help="derive the key from a passphrase on stdin, as MAVProxy's `signing key` does")
    sub.add_parser("mode-map", help="print our custom modes as pymavlink's custom_mode_map.json")
    status = sub.add_parser("status", help="a table of every robot")
    status.add_argument("--json", action="store_true", help="JSON instead of a table")
    watch = sub.add_parser("watch", help="the status table, live")
    watch.add_argument("--seconds", type=float, default=None, help="stop after this long")
    watch.add_argument("--interval", type=float, default=0.5, help="refresh period (s)")
    cmd = sub.add_parser("cmd", help="send a command and print its ACK")
    cmd.add_argument("robot", help="robot id or 'all'")
    # Not dest "command": that is the CLI's own subcommand name, which prefixes every error line.
    cmd.add_argument("mav_command", metavar="command",
                     help="hop_to, grip, release, hold, resume, abort, run_plan, or a MAV_CMD id")
    cmd.add_argument("arguments", nargs="*", help="the command's parameters")
    params = sub.add_parser("params", help="list, read or set parameters")
    params.add_argument("robot")
    params.add_argument("name", nargs="?")
    params.add_argument("value", nargs="?")
    mission = sub.add_parser("mission", help="hop-plan missions")
    mission_sub = mission.add_subparsers(dest="mission_action", metavar="MISSION_ACTION")
    mission_sub.required = True
    upload = mission_sub.add_parser("upload", help="upload a list of x,y landing points")
    upload.add_argument("robot")
    upload.add_argument("file")
    one_line_errors(parser, "gcs")


def _bus_info(args: argparse.Namespace) -> dict:
    if args.from_dir is None:
        return {}
    path = Path(args.from_dir) / "bus.json"
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"--from {args.from_dir}: no bus.json (is a 'craterhaul sil --out {args.from_dir}' "
                        "running?)") from None
    except (OSError, ValueError) as error:
        raise UserError(f"--from {args.from_dir}: cannot read bus.json ({error})") from None
    try:
        args.port, args.mission_key = int(info["port"]), str(info["mission_key"])
        robots, system_id = int(info.get("robots", 3)), int(info.get("ground_system_id", 255))
        if not isinstance(info.get("key_file", ""), str) or not isinstance(info.get("endpoints", {}), dict):
            raise TypeError("key_file or endpoints")
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise UserError(f"--from {args.from_dir}: bus.json is not one 'craterhaul sil' wrote ({error!r})") from None
    if not 1 <= system_id <= 255:
        raise UserError(f"--from {args.from_dir}: bus.json ground_system_id {system_id} must be 1-255")
    return info | {"robots": robots, "ground_system_id": system_id}


def robots_of(text: str, count: int) -> list[int]:
    if text == "all":
        return list(range(count))
    if not (text.isascii() and text.strip().lstrip("+-").isdigit()):  # int() takes other scripts' digits too
        raise UserError(f"robot {text!r}: an id 0-{count - 1} or 'all'")
    robot = int(text)
    if not 0 <= robot < count:
        raise UserError(f"robot {robot}: the team has robots 0-{count - 1}")
    return [robot]


def read_points(path: str) -> list[tuple[float, float]]:
    """Landing points from JSON ([[x, y], ...] or [{"x":, "y":}, ...]) or CSV (x,y lines, header allowed)."""
    try:
        text = Path(path).read_text()
    except OSError as error:
        raise UserError(f"{path}: cannot read ({error.strerror})") from None
    except UnicodeDecodeError:
        raise UserError(f"{path}: not text; expected a JSON or CSV list of x,y points") from None
    points: list[tuple[float, float]] = []
    try:
        if path.endswith(".json") or text.lstrip().startswith("["):
            for entry in json.loads(text):
                x, y = (entry["x"], entry["y"]) if isinstance(entry, dict) else entry[:2]
                points.append((float(x), float(y)))
        else:
            for row in csv.reader(io.StringIO(text)):
                if not row or row[0].strip().startswith("#"):
                    continue
                try:
                    points.append((float(row[0]), float(row[1])))
                except ValueError:
                    if points:  # only the first line may be a header
                        raise
    except (ValueError, KeyError, TypeError, IndexError) as error:
        raise UserError(f"{path}: not a list of x,y points ({error})") from None
    if not points:
        raise UserError(f"{path}: no points")
    bad = next((point for point in points if not all(map(math.isfinite, point))), None)
    if bad is not None:
        raise UserError(f"{path}: point {bad} is not finite")
    from craterhaul.mavlink.interfaces import HopPoint, hop_to_wire

    if len(points) > 65535:
        raise UserError(f"{path}: {len(points)} points; a mission holds at most 65535 (MISSION_COUNT is uint16)")
    for point in points:
        try:
            hop_to_wire(HopPoint(*point))
        except ValueError as error:
            raise UserError(f"{path}: {error}") from None
    return points


def _check_seconds(flag: str, value: float | None, most: float) -> None:
    if value is not None and not (math.isfinite(value) and 0 < value <= most):
        raise UserError(f"{flag} {value:g}: must be a number of seconds > 0 and <= {most:g}")


def _parameter(args: argparse.Namespace) -> tuple[str | None, float | None]:
    """`params ROBOT [NAME [VALUE]]`: the name as sent (upper case, ASCII, 16 characters at most) and the
    value, checked before the bus is joined."""
    from ground.gcs import FLOAT32_MAX

    if args.name is None:
        return None, None
    name = args.name.upper()
    if not (name.isascii() and name.isprintable() and 0 < len(name) <= PARAM_NAME_LENGTH):
        raise UserError(f"parameter {args.name!r}: a name of 1-{PARAM_NAME_LENGTH} ASCII characters")
    if args.value is None:
        return name, None
    try:
        value = float(args.value)
    except ValueError:
        raise UserError(f"{name} {args.value!r}: not a number") from None
    if not (math.isfinite(value) and abs(value) <= FLOAT32_MAX):
        raise UserError(f"{name} {args.value!r}: must be finite and within float32 (|x| <= {FLOAT32_MAX:.4g})")
    return name, value


def _keygen(args: argparse.Namespace) -> int:
    from craterhaul.mavlink.codec import SigningKeyError, passphrase_key, write_signing_key

    # Checked before the passphrase is read: Path('') is '.', and O_EXCL on a directory says only "exists".
    if not args.file.strip():
        raise UserError(f"signing key file {args.file!r}: an empty path; name the key file to write")
    if Path(args.file).is_dir():
        raise UserError(f"signing key file {args.file}: is a directory; name a key file inside it")
    try:
        key = passphrase_key(sys.stdin.readline().rstrip("\r\n")) if args.passphrase_stdin else None
        key = write_signing_key(args.file, key)
    except SigningKeyError as error:
        raise UserError(str(error)) from None
    print(f"wrote {args.file} (mode 0600, fingerprint {key.fingerprint()})")
    return 0


def run(args: argparse.Namespace) -> int:
    from craterhaul.mavlink.codec import SigningKeyError, load_signing_key

    if args.action == "keygen":
        return _keygen(args)
    if args.action == "mode-map":
        from craterhaul.mavlink.interfaces import pymavlink_mode_map

        print(json.dumps(pymavlink_mode_map(), indent=2))
        return 0
    _check_seconds("--timeout", args.timeout, MOST_WAIT_S)
    if args.action == "watch":
        _check_seconds("--seconds", args.seconds, MOST_WAIT_S)
        _check_seconds("--interval", args.interval, MOST_INTERVAL_S)
    info = _bus_info(args)
    count = args.robots if args.robots is not None else int(info.get("robots", 3))
    if not 1 <= count <= MOST_ROBOTS:
        raise UserError(f"--robots {count}: must be 1-{MOST_ROBOTS}" + (" (from bus.json)" if args.robots is None
                                                                         else ""))
    key = None
    key_file = args.key if args.key is not None else info.get("key_file", "")
    if key_file and not args.unsigned:
        try:
            key = load_signing_key(key_file)
        except SigningKeyError as error:
            raise UserError(str(error)) from None
    # Check what can be checked before joining the bus.
    if args.action == "cmd":
        from ground.gcs import parse_command

        targets = robots_of(args.robot, count)
        try:
            command_id, params = parse_command(args.mav_command, args.arguments)
        except ValueError as error:
            raise UserError(str(error)) from None
    elif args.action in ("params", "mission"):
        targets = robots_of(args.robot, count)
        points = read_points(args.file) if args.action == "mission" else []
        if args.action == "params":
            args.name, args.value = _parameter(args)
    config = bus_config(args, "gcs")
    if info.get("endpoints") and args.connect is None:
        config.join_mesh(info["endpoints"].values())  # the SIL is an explicit mesh: link to each process

    from craterhaul.bus import Bus
    from ground.gcs import STATUS_HEADERS, BusConsole, TeamConsole

    console = TeamConsole(count, key, system_id=int(info.get("ground_system_id", 255)))
    with Bus(config, announce=False) as bus:
        link = BusConsole(bus, console)
        if args.action == "status":
            return _status(link, count, args)
        if args.action == "watch":
            return _watch(link, count, args, STATUS_HEADERS)
        bus.wait_for_subscribers([bus.topics.mavlink_up(robot) for robot in targets], JOIN_TIMEOUT_S)
        if args.action == "cmd":
            return _command(link, targets, count, command_id, params, args)
        if args.action == "params":
            return _params(link, targets, args)
        return _mission(link, targets, points, args)


def _status(link, count: int, args) -> int:
    from ground.gcs import STATUS_HEADERS

    kinds = ("HEARTBEAT", "LOCAL_POSITION_NED", "SYS_STATUS", "GRIP_STATE")
    link.wait_heard(range(count), args.timeout or 3.0, kinds=kinds)
    now = time.monotonic()
    views = link.console.views
    if args.json:
        print(json.dumps([{"robot": v.robot, "mode": v.mode, "grip": v.grip, "position": v.position,
                           "hops": v.hops, "fuel_pct": v.energy_pct,
                           "link_age_s": None if v.heard_s is None else round(now - v.heard_s, 3),
                           "counters": v.counters} for v in views]))
    else:
        print(table(STATUS_HEADERS, link.console.status_rows(now)))
    silent = [v.robot for v in views if v.heard_s is None]
    if silent:
        waited = args.timeout or 3.0
        print(f"craterhaul gcs: no telemetry from robot{'s' if len(silent) > 1 else ''} "
              f"{', '.join(map(str, silent))} in {waited:g} s"
              + (" (is the mission still running? a finished SIL leaves bus.json behind)" if len(silent) == count
                 else ""), file=sys.stderr)
    return 0 if not silent else 1


def _watch(link, count: int, args, headers) -> int:
    began = time.monotonic()
    clear = sys.stdout.isatty()
    try:
        while args.seconds is None or time.monotonic() - began < args.seconds:
            until = time.monotonic() + max(0.05, args.interval)
            link.run_until(lambda until=until: time.monotonic() >= until, args.interval + 1.0)
            text = table(headers, link.console.status_rows(time.monotonic()))
            print(("\x1b[H\x1b[2J" if clear else "") + text + ("" if clear else "\n"), flush=True)
    except KeyboardInterrupt:
        pass
    return 0


def _command(link, targets: list[int], count: int, command_id: int, params, args) -> int:
    from craterhaul.mavlink.interfaces import Command, Result
    from ground.gcs import command_name, result_name

    name = command_name(command_id)
    if command_id == Command.ABORT and targets != list(range(count)):
        print("ABORT goes to every robot: all grip and stay", file=sys.stderr)
        targets = list(range(count))
    views = link.console.views
    seen = {robot: len(views[robot].statustexts) for robot in targets}

    def progress(robot: int, percent: int) -> None:
        print(f"robot {robot}: {name} IN_PROGRESS {percent}%", flush=True)

    timeout = args.timeout or (180.0 if command_id == Command.HOP_TO else 10.0)
    results = link.command(targets, command_id, params, timeout, on_progress=progress)

    def reasons_of(robot: int) -> list[str]:
        return [t for t in views[robot].statustexts[seen[robot]:] if t.startswith(f"cmd {command_id}")]

    # A refusal's STATUSTEXT follows its ACK in a sample of its own: give it a moment to arrive.
    refused = [robot for robot in targets if results[robot] not in (None, Result.ACCEPTED)]
    link.run_until(lambda: all(reasons_of(robot) for robot in refused), 0.5)
    for robot in targets:
        reasons = reasons_of(robot)
        why = f" ({reasons[-1].split(': ', 1)[-1]})" if reasons else ""
        print(f"robot {robot}: {name} {result_name(results[robot])}{why}", flush=True)
    return 0 if all(result == Result.ACCEPTED for result in results.values()) else 1


def _params(link, targets: list[int], args) -> int:
    console = link.console
    timeout = args.timeout or 5.0
    failed = False
    for robot in targets:
        client = console.clients[robot]
        if args.name is None:
            link.send(robot, client.request_parameters())
            link.run_until(lambda c=client: c.param_count is not None and len(c.params) >= c.param_count, timeout)
            rows = [(name, f"{value:g}") for name, value in sorted(client.params.items())]
            print(f"robot {robot}:\n" + table(["parameter", "value"], rows) if rows else
                  f"robot {robot}: no answer")
            failed |= not rows
            continue
        name = args.name  # upper case, checked by _parameter
        link.send(robot, client.request_parameter(name))
        if not link.run_until(lambda c=client, n=name: n in c.params, timeout):
            heard = console.views[robot].heard_s is not None
            print(f"robot {robot}: {name}: " + ("no such parameter (the robot answers, not to this name)" if heard
                                                 else f"no answer in {timeout:g} s"))
            failed = True
            continue
        if args.value is not None:
            value = args.value  # a finite float32, checked by _parameter
            before = len(console.views[robot].statustexts)
            client.params.pop(name, None)
            link.send(robot, client.set_parameter(name, value, client.param_types[name]))
            link.run_until(lambda c=client, n=name: n in c.params, timeout)
            refused = [t for t in console.views[robot].statustexts[before:] if t.startswith("refused")]
            if refused or client.params.get(name) != value:
                print(f"robot {robot}: {name} not set: {refused[-1] if refused else 'no answer'}")
                failed = True
        if name in client.params:
            print(f"robot {robot}: {name} = {client.params[name]:g}")
    return 1 if failed else 0


def _mission(link, targets: list[int], landings: list[tuple[float, float]], args) -> int:
    from craterhaul.mavlink.interfaces import HopPoint
    from ground.ground_client import UploadState

    points = [HopPoint(x, y) for x, y in landings]
    # A hand-made mission is this robot's alone: its hops are the team's first len(points) hops.
    item_params = [(float(i), float(len(points))) for i in range(len(points))]
    states = link.upload({robot: (points, item_params) for robot in targets}, args.timeout or 30.0)
    for robot, state in states.items():
        verdict = "ACCEPTED" if state is UploadState.ACCEPTED else "FAILED"
        print(f"robot {robot}: mission of {len(points)} hops {verdict}")
    return 0 if all(state is UploadState.ACCEPTED for state in states.values()) else 1
