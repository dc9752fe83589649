"""The live view: a running mission served over Foxglove's WebSocket protocol (`craterhaul live`, `sil --foxglove`).

A bus node of its own that watches like a monitor: the plant's truth as it is stepped, the lockstep log
(every robot's sensor frame and answer), both directions of every robot's MAVLink, and the control
topic. Each sample goes through the ground's `Recorder`, whose output here is a Foxglove WebSocket
server (the `foxglove-sdk` package) instead of an MCAP file: the live channels, their schemas and
their messages are exactly run.mcap's (`foxglove/scene` and `foxglove/tf` for the 3D panel, `truth`,
`sensor/<i>`, `command/<i>`, `mavlink/<up|down>/<i>/<TYPE>`, ...), decided in one place.

It sends nothing on the bus and slows no one: the truth is taken as the plant puts it for a live
monitor, the rest as the ground hears it. It ends with the mission's stop, or on SIGINT/SIGTERM.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from typing import TYPE_CHECKING, Any

from craterhaul.bus import Bus, BusConfig, Topics, batch_number, install_stop_handlers, payload_of
from craterhaul.errors import UserError
from craterhaul.mavlink.codec import MavlinkCodec, SigningKeyError, signing_key_for
from craterhaul.messages import Control, MessageError, decode, unpack_records
from craterhaul.profile import Profile
from craterhaul.topics import CONTROL, LOCKSTEP_LOG, TRUTH
from ground.recorder import Recorder, SceneGeometry, schema_data

if TYPE_CHECKING:
    import zenoh

LIVE_ROLE = "live"


class FoxgloveOutput:
    """A Recorder's output to a Foxglove WebSocket server: one advertised channel per recorded channel, with
    the same JSON schema bytes as run.mcap's; a message is sent to the clients subscribed to its channel."""

    def __init__(self, context: Any) -> None:
        self._context = context
        self._channels: list[Any] = []

    def channel(self, topic: str, schema_name: str, schema: dict) -> int:
        import foxglove

        self._channels.append(foxglove.Channel(
            topic, schema=foxglove.Schema(name=schema_name, encoding="jsonschema", data=schema_data(schema)),
            message_encoding="json", context=self._context))
        return len(self._channels) - 1

    def message(self, channel: int, data: bytes, log_time_ns: int, sequence: int) -> None:
        self._channels[channel].log(data, log_time=log_time_ns)

    def close(self) -> None:
        for channel in self._channels:
            channel.close()  # unadvertised: a client sees the channels go


class LiveFeed:
    """The samples the live view takes off the bus, queued on Zenoh's threads (`on_sample`) and passed to
    the recorder by the main loop (`drain`). The truth comes straight from the plant, so the lockstep
    log's copy of it is left out."""

    def __init__(self, topics: Topics, recorder: Recorder) -> None:
        self.topics, self.recorder = topics, recorder
        self.index = topics.index
        self.inbox: deque[tuple[str, bytes, int]] = deque()
        self.arrived = threading.Event()
        self.stopped = False  # the mission's stop came
        self.bad_batches = 0
        self.newest_batch = -1  # the newest numbered lockstep batch shown: one sent again for the ground is not
        self._batch_lock = threading.Lock()  # samples of different subscribers may come on different threads

    def keys(self) -> list[str]:
        """What it subscribes to: the truth, and what the ground's recorder takes (the lockstep log included)."""
        return [self.topics.truth(), *self.topics.recorded()]

    def on_sample(self, sample: zenoh.Sample) -> None:
        number = batch_number(sample)  # a lockstep batch's number (docs/bus.md)
        if number is not None:
            with self._batch_lock:
                if number <= self.newest_batch:
                    return  # a resend the ground asked for: shown once already, or too late to show
                self.newest_batch = number
        self.inbox.append((str(sample.key_expr), payload_of(sample), time.time_ns()))
        self.arrived.set()

    def drain(self) -> int:
        """Everything queued, into the recorder; how many samples were taken."""
        inbox, topic_of, record = self.inbox, self.index.topic_of, self.recorder.record
        taken = 0
        while inbox:
            key, payload, received_ns = inbox.popleft()
            taken += 1
            topic = topic_of(key)
            if topic is LOCKSTEP_LOG:
                self._take_batch(payload)
                continue
            record(key, payload, received_ns)
            if topic is CONTROL:
                self._take_control(payload)
        return taken

    def _take_batch(self, payload: bytes) -> None:
        try:
            records = unpack_records(payload)
        except ValueError:
            self.bad_batches += 1  # not our plant's: nothing of it is shown
            return
        topic_of, record = self.index.topic_of, self.recorder.record
        for key, record_payload, log_time_ns in records:
            if topic_of(key) is not TRUTH:
                record(key, record_payload, log_time_ns)

    def _take_control(self, payload: bytes) -> None:
        try:
            self.stopped = self.stopped or decode(Control, payload).action == "stop"
        except MessageError:
            pass


def start_foxglove_server(port: int, name: str) -> tuple[Any, Any]:
    """A Foxglove WebSocket server on 127.0.0.1:`port` (0: a free port) with a context of its own; a port
    that cannot be had is a one-line UserError."""
    import foxglove

    context = foxglove.Context()
    try:
        server = foxglove.start_server(name=name, host="127.0.0.1", port=port, context=context)
    except RuntimeError as error:
        raise UserError(f"--foxglove {port}: {str(error).removeprefix('FoxgloveError: ')}") from None
    return context, server


def run_live_node(profile: Profile, config: BusConfig, foxglove_port: int) -> int:
    """Serve the mission on the bus live until its stop (or SIGINT/SIGTERM); the exit code."""
    stop = install_stop_handlers()
    try:
        signing_key = signing_key_for(profile, warn=lambda text: None)  # the ground already warns of an unsigned one
    except SigningKeyError as error:
        raise UserError(str(error)) from None
    context, server = start_foxglove_server(foxglove_port, f"craterhaul {profile.mission.name}")
    print(f"live: Foxglove WebSocket on ws://127.0.0.1:{server.port}", file=sys.stderr, flush=True)
    try:
        with Bus(config, announce=False) as bus:
            install_stop_handlers(bus)
            recorder = Recorder(None, bus.topics.root, MavlinkCodec(255, 190), signing_key=signing_key,
                                scene=SceneGeometry.from_profile(profile), output=FoxgloveOutput(context))
            feed = LiveFeed(bus.topics, recorder)
            for key in feed.keys():
                bus.subscribe_callback(key, feed.on_sample)
            bus.announce()
            while not stop.is_set() and not feed.stopped:
                feed.arrived.wait(timeout=0.2)
                feed.arrived.clear()
                feed.drain()
            feed.drain()
            recorder.close()
            print(f"live: {recorder.messages} messages served; "
                  + ("the mission stopped" if feed.stopped else "stopped"), file=sys.stderr, flush=True)
    finally:
        server.stop()
    return 0
