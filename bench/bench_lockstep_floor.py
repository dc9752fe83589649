"""The bare Zenoh lockstep floor: what a SIL step costs with no physics and no flight software.

One "plant" process and N "robot" processes, exactly the SIL's process layout, over `craterhaul.bus`:
each step the plant puts a ~300-byte frame on every robot's sensor key and waits for all N replies
on the command keys. Prints steps/s (median of repeats), the per-step round trip (median, p99) and
the machine. `measure_floor(robots, steps)` is importable so the SIL bench can print the floor beside
its own figures.

    .venv/bin/python bench/bench_lockstep_floor.py                 # N = 3 and N = 12
    .venv/bin/python bench/bench_lockstep_floor.py --robots 3 --receive block poll timed
    .venv/bin/python bench/bench_lockstep_floor.py --robots 3 --depth 1 2   # two frames in flight
    .venv/bin/python bench/bench_lockstep_floor.py --robots 3 --transport default lowlatency no-qos no-batching
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import time
import uuid
from importlib import metadata
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import zenoh  # noqa: E402
from machine import cpu_model  # noqa: E402

from craterhaul.bus import BusConfig, Subscription, open_bus, payload_of, robot_role  # noqa: E402

FRAME_BYTES = 300
REPLY_BYTES = 100
RECEIVE_MODES = ("timed", "block", "poll")
STEP_TIMEOUT_S = 5.0  # a lost reply fails the bench instead of hanging it
STARTUP_TIMEOUT_S = 30.0
# Zenoh transports to compare, as BusConfig options: "default" is what the SIL runs (craterhaul.bus).
TRANSPORTS: dict[str, dict] = {
    "default": {},
    "lowlatency": {"lowlatency": True},
    "no-qos": {"extra": {"transport/unicast/qos/enabled": False}},
    "no-batching": {"extra": {"transport/link/tx/queue/batching/enabled": False}},
    "no-qos-no-batching": {"extra": {"transport/unicast/qos/enabled": False,
                                     "transport/link/tx/queue/batching/enabled": False}},
}


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def receive(subscription: Subscription, mode: str, timeout_s: float = STEP_TIMEOUT_S):
    """One receive the way `mode` says: 'timed' is the bus's recv(timeout) (what nodes use), 'block'
    Zenoh's bare blocking recv, 'poll' try_recv with short sleeps (the naive deadline loop)."""
    if mode == "timed":
        return subscription.recv(timeout_s)
    if mode == "block":
        return subscription.recv(None)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        sample = subscription.try_recv()
        if sample is not None:
            return sample
        time.sleep(50e-6)
    return None


def machine() -> dict:
    cpu = cpu_model()
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "zenoh": metadata.version("eclipse-zenoh"),
        "platform": platform.platform(),
    }


def run_robot(robot: int, port: int, mission: str, mode: str, transport: str, lease_ms: int) -> None:
    """A robot that answers each frame with a reply carrying the frame's number; b'stop' ends it."""
    config = BusConfig.for_process(robot_role(robot), port, mission, lease_ms=lease_ms, **TRANSPORTS[transport])
    with open_bus(config, announce=False) as bus:
        sensor = bus.subscribe(bus.topics.sensor(robot))
        reply_key = bus.topics.command(robot)
        bus.publisher(reply_key)
        bus.announce()  # after the subscriber: the token then means "ready"
        padding = b"r" * (REPLY_BYTES - 12)
        while True:
            sample = receive(sensor, mode, timeout_s=STARTUP_TIMEOUT_S)
            if sample is None:
                return
            payload = payload_of(sample)
            if payload == b"stop":
                return
            bus.put(reply_key, payload[:12] + padding)


def _percentile(values: list[float], fraction: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(fraction * len(ordered)))]


def measure_floor(
    robots: int = 3,
    steps: int = 2000,
    repeats: int = 3,
    receive_mode: str = "timed",
    transport: str = "default",
    warmup_steps: int = 200,
    lease_ms: int = 1000,
    depth: int = 1,
) -> dict:
    """Run the floor in fresh processes and return its figures (steps/s per repeat and median, round
    trip median and p99 in microseconds, the machine). depth: frames kept in flight (1 is strict
    lockstep; 2 is the SIL with a command delay of one frame), where the "round trip" is a step's time.
    transport: a key of TRANSPORTS (every process uses the same)."""
    if receive_mode not in RECEIVE_MODES:
        raise ValueError(f"receive_mode must be one of {RECEIVE_MODES}")
    if transport not in TRANSPORTS:
        raise ValueError(f"transport must be one of {sorted(TRANSPORTS)}")
    port = free_port()
    mission = f"floor{uuid.uuid4().hex[:8]}"
    config = BusConfig.for_process("plant", port, mission, lease_ms=lease_ms, **TRANSPORTS[transport])
    children: list[subprocess.Popen] = []
    with open_bus(config) as bus:
        topics = bus.topics
        replies = bus.subscribe(topics.command("*"))
        sensor_keys = [topics.sensor(robot) for robot in range(robots)]
        left: list[str] = []  # roles that dropped out: a lease lost under CPU starvation shows here

        def on_change(role: str, alive: bool) -> None:
            if not alive:
                left.append(role)
                bus.request_stop()  # ends even an unbounded 'block' receive: the step then fails

        presence = bus.presence(on_change)
        try:
            for robot in range(robots):
                children.append(
                    subprocess.Popen(
                        [sys.executable, __file__, "--as-robot", str(robot), "--port", str(port), "--mission", mission,
                         "--receive", receive_mode, "--transport", transport,
                         "--lease-ms", str(lease_ms)]
                    )
                )
            roles = [robot_role(robot) for robot in range(robots)]
            if not presence.wait_for(roles, STARTUP_TIMEOUT_S) or not bus.wait_for_subscribers(
                sensor_keys, STARTUP_TIMEOUT_S
            ):
                raise RuntimeError(f"robots not up after {STARTUP_TIMEOUT_S} s: alive {sorted(presence.roles())}")
            padding = b"s" * (FRAME_BYTES - 12)
            published = 0
            answered: dict[int, int] = {}  # frame -> replies so far, for the frames in flight

            def publish() -> None:
                nonlocal published
                published += 1
                answered[published] = 0
                frame = f"{published:012d}".encode() + padding
                for key in sensor_keys:
                    bus.put(key, frame)

            def step() -> None:
                """Keep `depth` frames in flight; a step ends when the oldest is answered by every robot."""
                while len(answered) < depth:
                    publish()
                oldest = min(answered)
                while answered[oldest] < robots:
                    sample = receive(replies, receive_mode)
                    if sample is None:
                        raise RuntimeError(
                            f"no reply to frame {oldest} within {STEP_TIMEOUT_S} s; roles that left: {left}")
                    frame = int(payload_of(sample)[:12])
                    if frame not in answered:
                        raise RuntimeError(f"reply to frame {frame}, not in flight, during frame {oldest}")
                    answered[frame] += 1
                del answered[oldest]

            for _ in range(warmup_steps):
                step()
            rates: list[float] = []
            round_trips: list[float] = []
            for _ in range(repeats):
                started = time.perf_counter()
                for _ in range(steps):
                    before = time.perf_counter()
                    step()
                    round_trips.append(time.perf_counter() - before)
                rates.append(steps / (time.perf_counter() - started))
            for key in sensor_keys:
                bus.put(key, b"stop")
        finally:
            for child in children:
                try:
                    child.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    child.kill()
                    child.wait(timeout=5)
    return {
        "robots": robots,
        "steps": steps,
        "repeats": repeats,
        "receive": receive_mode,
        "depth": depth,
        "transport": transport,
        "frame_bytes": FRAME_BYTES,
        "steps_per_s": statistics.median(rates),
        "steps_per_s_all": rates,
        "round_trip_median_us": statistics.median(round_trips) * 1e6,
        "round_trip_p99_us": _percentile(round_trips, 0.99) * 1e6,
        "machine": machine(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, nargs="+", default=[3, 12])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--receive", nargs="+", default=["timed"], choices=RECEIVE_MODES)
    parser.add_argument("--transport", nargs="+", default=["default"], choices=sorted(TRANSPORTS))
    parser.add_argument("--lease-ms", type=int, default=1000, help="Zenoh link lease (the SIL uses 1000)")
    parser.add_argument("--depth", type=int, nargs="+", default=[1],
                        help="frames in flight: 1 strict lockstep, 2 with a command delay of one frame")
    parser.add_argument("--json", action="store_true", help="print one JSON object per run")
    parser.add_argument("--as-robot", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--mission", help=argparse.SUPPRESS)
    args = parser.parse_args()
    zenoh.try_init_log_from_env()  # RUST_LOG=info shows links closing (a lease lost under load)
    if args.as_robot is not None:
        run_robot(args.as_robot, args.port, args.mission, args.receive[0], args.transport[0], args.lease_ms)
        return
    printed_machine = False
    for transport in args.transport:
        for mode in args.receive:
            for robots, depth in [(r, d) for r in args.robots for d in args.depth]:
                result = measure_floor(robots, args.steps, args.repeats, mode, transport,
                                       lease_ms=args.lease_ms, depth=depth)
                if args.json:
                    print(json.dumps(result), flush=True)
                    continue
                if not printed_machine:
                    m = result["machine"]
                    print(f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, zenoh {m['zenoh']}")
                    printed_machine = True
                each = ", ".join(f"{rate:.0f}" for rate in result["steps_per_s_all"])
                print(
                    f"plant + {robots:2d} robots  {transport:18s} {mode:5s} depth {depth}  "
                    f"{result['steps_per_s']:7.0f} steps/s (repeats {each})  round trip median "
                    f"{result['round_trip_median_us']:6.0f} us  p99 {result['round_trip_p99_us']:6.0f} us",
                    flush=True,
                )


if __name__ == "__main__":
    main()
