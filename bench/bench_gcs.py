"""Can the ground keep up with a large team's telemetry? (issue 5)

    .venv/bin/python bench/bench_gcs.py [--robots 24] [--rate-hz 50] [--seconds 10] [--unsigned]

A publisher process plays `--robots` robots: each has its own `RobotMavlinkEndpoint` (signing what it
sends, as in a signed SIL) streaming all seven telemetry messages at `--rate-hz`, one Zenoh sample
per robot per tick, paced to the wall clock. This process is the ground's decode path exactly as
`ground/node.py` runs it: a callback subscription that only queues (`BusConsole.feed`) and a main loop
that decodes with the key and updates the team view (`BusConsole.pump` -> `TeamConsole.handle`).
Prints the machine, frames sent and decoded per robot, drops (codec counters and sequence gaps),
the ground's CPU use and the deepest backlog its queue reached.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_description  # noqa: E402

from craterhaul.bus import Bus, BusConfig  # noqa: E402
from craterhaul.mavlink.codec import MavlinkCodec, SigningKey, signing_timestamp  # noqa: E402
from craterhaul.mavlink.interfaces import (  # noqa: E402
    CommandResult,
    CustomMode,
    GripState,
    MessageId,
    SystemStatus,
    TelemetrySnapshot,
)
from fsw.mavlink.endpoint import RobotMavlinkEndpoint  # noqa: E402
from fsw.mavlink.params import ParameterSpec, ParameterTable, ParamType  # noqa: E402
from ground.gcs import BusConsole, TeamConsole  # noqa: E402

KEY = SigningKey(bytes(range(32)))
MISSION = "benchgcs"


class _Sink:
    def execute(self, command_id, params, source):
        return CommandResult.accepted()


def publish(port: int, robots: int, rate_hz: float, seconds: float, signed: bool) -> None:
    """The robots: stream telemetry, then print how many frames each sent (JSON on stdout)."""
    rates = {int(m): rate_hz for m in MessageId}
    endpoints = []
    for robot in range(robots):
        codec = MavlinkCodec(robot + 1, 1, KEY if signed else None, sign_outgoing=signed,
                             initial_timestamp=signing_timestamp(time.time()))
        params = ParameterTable([ParameterSpec("X", ParamType.REAL32, 0.0, -1.0, 1.0, "")])
        endpoints.append(RobotMavlinkEndpoint(robot + 1, codec, params, _Sink(), rates))
    snapshot = TelemetrySnapshot(mode=CustomMode.CLIMB, system_status=SystemStatus.ACTIVE, armed=True,
                                 position_m=(3.0, 4.0, 0.0), grip_state=GripState.ENGAGED, grip_capacity_n=40.0,
                                 energy_remaining_pct=90)
    sent = [0] * robots
    with Bus(BusConfig.for_process("robot/0", port=port, mission=MISSION), announce=False) as bus:
        keys = [bus.topics.mavlink_down(robot) for robot in range(robots)]
        bus.wait_for_subscribers(keys, 10.0)
        period = 1.0 / rate_hz
        began = time.monotonic()
        ticks = int(seconds * rate_hz)
        late = 0
        for tick in range(ticks):
            due = began + tick * period
            pause = due - time.monotonic()
            if pause > 0:
                time.sleep(pause)
            else:
                late += 1
            now = tick * period
            for robot, endpoint in enumerate(endpoints):
                frames = endpoint.telemetry(now, snapshot)
                sent[robot] += len(frames)
                bus.put(keys[robot], b"".join(frames))
        elapsed = time.monotonic() - began
    print(json.dumps({"sent": sent, "elapsed_s": elapsed, "late_ticks": late, "ticks": ticks}))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=24)
    parser.add_argument("--rate-hz", type=float, default=50.0, help="every message's rate per robot")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--unsigned", action="store_true")
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--publisher", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.publisher:
        publish(args.port, args.robots, args.rate_hz, args.seconds, not args.unsigned)
        return 0
    from craterhaul.app.commands.sil import free_port

    port = args.port or free_port()
    print(machine_description())
    signed = not args.unsigned
    console = TeamConsole(args.robots, KEY if signed else None)
    deepest = 0
    with Bus(BusConfig.for_process("plant", port=port, mission=MISSION), announce=False) as bus:
        link = BusConsole(bus, console)
        publisher = subprocess.Popen([sys.executable, __file__, "--publisher", "--port", str(port),
                                      "--robots", str(args.robots), "--rate-hz", str(args.rate_hz),
                                      "--seconds", str(args.seconds), *(["--unsigned"] if args.unsigned else [])],
                                     stdout=subprocess.PIPE, text=True)
        cpu_began, wall_began = time.process_time(), time.monotonic()
        while publisher.poll() is None:
            deepest = max(deepest, len(link.inbox))
            link.pump(0.005)
        cpu, wall = time.process_time() - cpu_began, time.monotonic() - wall_began
        link.run_until(lambda: False, 1.0)  # whatever is still in flight
        report = json.loads(publisher.stdout.read())
    sent = report["sent"]
    decoded = [sum(view.received.values()) for view in console.views]
    lost = [s - d for s, d in zip(sent, decoded, strict=True)]
    print(f"{args.robots} robots x 7 messages x {args.rate_hz:g} Hz, {'signed' if signed else 'unsigned'}, "
          f"{report['ticks']} ticks in {report['elapsed_s']:.2f} s ({report['late_ticks']} late at the publisher)")
    print(f"frames sent {sum(sent)}, decoded {sum(decoded)}, lost {sum(lost)} (worst robot {max(lost)}), "
          f"codec drops {dict(console.codec.dropped) or 0}")
    print(f"ground decode: {sum(decoded) / wall:,.0f} frames/s over the run; CPU {cpu:.2f} s of {wall:.2f} s "
          f"({100 * cpu / wall:.0f}% of one core, receive threads included); deepest backlog {deepest} samples")
    return 0 if sum(lost) == 0 and not console.codec.dropped else 1


if __name__ == "__main__":
    sys.exit(main())
