"""Throughput of the MAVLink layer (issue 5): encode and decode our telemetry, in one process.

    .venv/bin/python bench/bench_mavlink.py [--frames 50000] [--repeats 5]

Prints the machine, then the median frames per second over the repeats for each case. The target is
50,000 frames/s or more each way.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
import pymavlink  # noqa: E402
from machine import cpu_model  # noqa: E402

from craterhaul.mavlink.codec import MavlinkCodec, signing_timestamp  # noqa: E402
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

KEY = bytes(range(32))
T0 = signing_timestamp(1_800_000_000.0)


def machine() -> str:
    model = cpu_model()
    try:
        import fastcrc  # noqa: F401

        crc = "fastcrc"
    except ImportError:
        crc = "pure-Python CRC"
    return (
        f"{model}, {os.cpu_count()} logical CPUs, {platform.system()} {platform.release()}, "
        f"Python {platform.python_version()}, pymavlink {pymavlink.__version__} ({crc})"
    )


def median_rate(run: Callable[[], int], repeats: int) -> float:
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        frames = run()
        rates.append(frames / (time.perf_counter() - start))
    return statistics.median(rates)


class Sink:
    def execute(self, command_id, params, source):
        return CommandResult.accepted()


def telemetry_messages(codec: MavlinkCodec) -> list:
    d = codec.dialect
    return [
        d.MAVLink_heartbeat_message(10, 0, 129, CustomMode.CLIMB, SystemStatus.ACTIVE, 3),
        d.MAVLink_sys_status_message(0, 0, 0, 10, 11700, -1, 80, 0, 0, 1, 0, 0, 0),
        d.MAVLink_local_position_ned_message(1, 8.0, 3.0, -0.1, 0.2, 0.1, 0.0),
        d.MAVLink_grip_state_message(1, 60.0, 15.0, 0.75, GripState.ENGAGED.wire),
        d.MAVLink_tether_state_message(1, 22.0, 4.5, 2),
        d.MAVLink_hop_progress_message(1, 0.5, 3.1, 8.4, 2, 2),
        d.MAVLink_payload_estimate_message(1, 3.0, 6.0, 0.2, [0.01, 0.02, 0.003]),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=50_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batch", type=int, default=100, help="frames per decoded sample")
    args = parser.parse_args()
    n, repeats, batch = args.frames, args.repeats, args.batch
    print(f"machine: {machine()}")
    print(f"{n} frames per run, median of {repeats} runs, {batch} frames per decoded sample\n")

    results: list[tuple[str, float]] = []

    for label, signed in (("unsigned", False), ("signed", True)):
        codec = MavlinkCodec(1, 1, KEY if signed else None, signed, T0)
        messages = telemetry_messages(codec)
        kinds = len(messages)

        def encode_prebuilt(codec=codec, messages=messages, kinds=kinds) -> int:
            # Pre-built message objects re-packed with fresh field values: the telemetry hot path.
            encode = codec.encode
            for i in range(n):
                message = messages[i % kinds]
                message.time_boot_ms = i
                encode(message)
            return n

        results.append(
            (
                f"encode telemetry, pre-built objects re-packed ({label})",
                median_rate(encode_prebuilt, repeats),
            )
        )

    rates = {msg_id: 1000.0 for msg_id in MessageId}
    params = ParameterTable([ParameterSpec("GRIP_FORCE_N", ParamType.REAL32, 40.0, 0.0, 120.0)])
    endpoint = RobotMavlinkEndpoint(1, MavlinkCodec(1, 1), params, Sink(), rates)
    snap = TelemetrySnapshot(mode=CustomMode.CLIMB, system_status=SystemStatus.ACTIVE, battery_voltage_v=11.7)
    clock = {"t": 0.0}

    def endpoint_telemetry() -> int:
        frames = 0
        while frames < n:
            clock["t"] += 0.01  # every stream due at each call: seven frames built from the snapshot
            frames += len(endpoint.telemetry(clock["t"], snap))
        return frames

    results.append(
        (
            "encode telemetry, endpoint.telemetry(snapshot) (unsigned)",
            median_rate(endpoint_telemetry, repeats),
        )
    )

    for label, signed in (("unsigned", False), ("signed, keyed receiver", True)):
        sender = MavlinkCodec(1, 1, KEY if signed else None, signed, T0)
        messages = telemetry_messages(sender)

        # Signed frames are re-encoded for every run: a keyed receiver rejects the same frame twice.
        def make_samples(sender=sender, messages=messages) -> list[bytes]:
            frames = [sender.encode(messages[i % len(messages)]) for i in range(n)]
            return [b"".join(frames[i : i + batch]) for i in range(0, n, batch)]

        receiver = MavlinkCodec(2, 1, KEY if signed else None, False, T0)
        rates_seen = []
        for _ in range(repeats):
            samples = make_samples()
            start = time.perf_counter()
            decoded = sum(len(receiver.decode(sample)) for sample in samples)
            rates_seen.append(decoded / (time.perf_counter() - start))
            assert decoded == n, (decoded, receiver.dropped)
        results.append(
            (f"decode telemetry, {batch} frames per sample ({label})", statistics.median(rates_seen))
        )

    sender = MavlinkCodec(1, 1)
    singles = [sender.encode(m) for m in telemetry_messages(sender) * (n // 7 + 1)][:n]
    receiver = MavlinkCodec(2, 1)
    results.append(
        (
            "decode telemetry, one frame per sample (unsigned)",
            median_rate(lambda: sum(len(receiver.decode(f)) for f in singles), repeats),
        )
    )
    reference = sender.dialect.MAVLink(None, 2, 1)
    joined = b"".join(singles)
    results.append(
        (
            "reference: pymavlink parse_buffer on the same frames",
            median_rate(lambda: len(reference.parse_buffer(joined)), repeats),
        )
    )

    width = max(len(label) for label, _ in results)
    for label, rate in results:
        print(f"{label:<{width}}  {rate:>10,.0f} frames/s")


if __name__ == "__main__":
    main()
