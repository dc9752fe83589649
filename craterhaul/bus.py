"""The Zenoh bus every SIL process talks through: endpoints, key expressions, QoS, presence, shutdown.

One `Bus` (one Zenoh session) per OS process. The plant listens on a known port; every other process
listens on an OS-chosen loopback port and connects to the plant, and Zenoh's gossip then links every
pair directly (a connect-only peer is reachable through nobody: peers do not route for each other).

Message contents live in `craterhaul.messages`, the table of topics in `craterhaul.topics`; this module
moves bytes.
See docs/bus.md for the choices and the measurements behind them.
"""

from __future__ import annotations

import atexit
import gc
import json
import re
import signal
import threading
import time
import weakref
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from craterhaul.errors import UserError
from craterhaul.messages import Control, MessageError, decode  # the one message the bus itself reads
from craterhaul.topics import (
    ALIVE,
    COMMAND,
    CONTROL,
    LOCKSTEP_EVENT,
    LOCKSTEP_LOG,
    LOCKSTEP_LOG_RESEND,
    MAVLINK_DOWN,
    MAVLINK_UP,
    PACE,
    ROOT,
    SENSOR,
    STATS,
    SUPERVISOR_DONE,
    SUPERVISOR_REQUEST,
    TOPICS,
    TRUTH,
    Topic,
    TopicIndex,
)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 7447

# A local-only sample with this attachment wakes a blocked receive; real traffic never carries it.
_WAKE = b"\x00craterhaul-wake"
# The longest the watchdog sleeps: how late a stop request may wake a blocked receive.
_WATCHDOG_MAX_SLEEP_S = 0.05
_FIFO_CAPACITY = 4096
_FORBIDDEN_IN_NAMES = set("/*$?#")


def _check_name(what: str, value: str, allow_slash: bool = False) -> str:
    bad = _FORBIDDEN_IN_NAMES - ({"/"} if allow_slash else set())
    if not value or any(ch in bad for ch in value) or value.startswith("/") or value.endswith("/"):
        raise ValueError(f"{what} {value!r} is not a plain key-expression chunk")
    return value


class Topics:
    """Every key expression of one mission, built from the table in `craterhaul.topics` (which says what
    each carries and who publishes it). `robot="*"` gives the wildcard over robots."""

    def __init__(self, mission: str) -> None:
        self.mission = _check_name("mission", mission)
        self.root = f"{ROOT}/{mission}"
        self.index = TopicIndex(self.root)  # key -> topic, for the readers that take several topics

    def key(self, topic: Topic, chunk: int | str = "*") -> str:
        """The full key of `topic`, with `chunk` for its robot (or role)."""
        return f"{self.root}/{topic.below_root(chunk)}"

    def sensor(self, robot: int | str) -> str:
        return self.key(SENSOR, robot)

    def command(self, robot: int | str) -> str:
        return self.key(COMMAND, robot)

    def answer_robots(self, team: int) -> dict[str, int]:
        """Each robot's answer key (`command`) -> that robot, for a team of `team`."""
        return {self.command(robot): robot for robot in range(team)}

    def truth(self) -> str:
        return self.key(TRUTH)

    def lockstep_event(self) -> str:
        return self.key(LOCKSTEP_EVENT)

    def pace(self) -> str:
        return self.key(PACE)

    def stats(self, who: int | str) -> str:
        """A process's lockstep counters: `stats(i)` robot i's, `stats("plant")` the plant's."""
        return self.key(STATS, who)

    def mavlink_up(self, robot: int | str) -> str:
        return self.key(MAVLINK_UP, robot)

    def mavlink_down(self, robot: int | str) -> str:
        return self.key(MAVLINK_DOWN, robot)

    def control(self) -> str:
        return self.key(CONTROL)

    def supervisor_request(self) -> str:
        return self.key(SUPERVISOR_REQUEST)

    def supervisor_done(self) -> str:
        return self.key(SUPERVISOR_DONE)

    def alive(self, role: str) -> str:
        """Liveliness token of one process (role like 'plant', 'robot/0', 'ground')."""
        return self.key(ALIVE, _check_name("role", role, allow_slash=True))

    def alive_all(self) -> str:
        return self.key(ALIVE, "**")

    def lockstep_log(self) -> str:
        return self.key(LOCKSTEP_LOG)

    def lockstep_log_resend(self) -> str:
        return self.key(LOCKSTEP_LOG_RESEND)

    def everything(self) -> str:
        """Every data key of the mission (a monitor's wildcard)."""
        return f"{self.root}/**"

    def lockstep_keys(self) -> list[str]:
        """The per-frame traffic the recorder takes from the plant's lockstep log, not from the bus."""
        return [self.key(topic) for topic in TOPICS if topic.in_lockstep_log]

    def recorded(self) -> list[str]:
        """What the recorder subscribes to: every data topic but `lockstep_keys`, whose messages reach it
        in the lockstep log."""
        return [self.key(topic) for topic in TOPICS if topic.data and not topic.in_lockstep_log and topic.recorded]

    def role_of(self, alive_key: str) -> str | None:
        """The role named by a liveliness key, or None if the key is not one of this mission's."""
        prefix = self.key(ALIVE, "")
        return alive_key[len(prefix) :] if alive_key.startswith(prefix) else None


def robot_role(robot: int) -> str:
    return f"robot/{robot}"


@dataclass
class BusConfig:
    """How one process joins the bus.

    listen/connect: Zenoh endpoints. lowlatency: Zenoh's low-latency unicast transport (no batching,
    no priorities; every peer must agree). Off: it lost messages (whole lockstep batches at a run's start, in
    about 1 SIL run in 13 with two at once; large puts outright), the default transport none; see docs/bus.md.
    lease_ms: how long a silent peer is trusted; 1000 drops a hung peer in about 1 s (default 10 s).
    connect_retry_ms: first retry period when the plant is not listening yet.
    gossip: find the other processes through the plant (gossip). False: an explicit mesh, every link
    from `connect` and retried until it stands (what `craterhaul sil` uses: a gossip connection that
    fails under load is not retried, and a missing link in the mesh loses every message across it).
    extra: further Zenoh settings, key path -> JSON-able value, applied last.
    """

    role: str = ""
    mission: str = "sil"
    listen: list[str] = field(default_factory=lambda: [f"tcp/{DEFAULT_HOST}:{DEFAULT_PORT}"])
    connect: list[str] = field(default_factory=list)
    lowlatency: bool = False
    lease_ms: int = 1000
    connect_retry_ms: int = 100
    gossip: bool = True
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def for_process(
        cls, role: str, port: int = DEFAULT_PORT, mission: str = "sil", host: str = DEFAULT_HOST, **options: Any
    ) -> BusConfig:
        """The plant listens on `port`; every other role listens on an OS-chosen port and connects to it.

        Each non-plant process listening too is what lets gossip link robots and ground directly;
        port 0 means no two processes ever fight over a port. Start order does not matter: a connect
        with no listener retries in the background.
        """
        plant = f"tcp/{host}:{port}"
        if role == "plant":
            return cls(role=role, mission=mission, listen=[plant], connect=[], **options)
        return cls(role=role, mission=mission, listen=[f"tcp/{host}:0"], connect=[plant], **options)

    @classmethod
    def joining(cls, bus_info: dict, role: str, **options: Any) -> BusConfig:
        """A process joining a running `craterhaul sil` from its bus.json: linked to every process of its
        explicit mesh (`endpoints`), or through the plant's port if the file names no endpoints."""
        config = cls.for_process(role, int(bus_info["port"]), str(bus_info["mission_key"]), **options)
        if bus_info.get("endpoints"):
            config.join_mesh(bus_info["endpoints"].values())
        return config

    def join_mesh(self, endpoints: Iterable[str]) -> None:
        """Link to each of these endpoints, and find no one else (an explicit mesh, no gossip)."""
        self.connect, self.gossip = list(endpoints), False

    def to_zenoh(self) -> zenoh.Config:
        settings: dict[str, Any] = {
            "mode": "peer",
            "scouting/multicast/enabled": False,  # the default scouts every interface by multicast
            "listen/endpoints": list(self.listen),
            "connect/endpoints": list(self.connect),
            "connect/retry": {
                "period_init_ms": self.connect_retry_ms,
                "period_max_ms": max(self.connect_retry_ms, 1000),
                "period_increase_factor": 2,
            },
            # Only the greater ZID of a pair opens the gossip link: without it both sides open at once
            # and the loser's transport is torn down during mesh formation (logged as OpenSyn closes).
            "scouting/gossip/autoconnect_strategy": {"peer": {"to_peer": "greater-zid", "to_router": "always"}},
            "scouting/gossip/enabled": self.gossip,
            "transport/link/tx/lease": self.lease_ms,
            "transport/link/tx/keep_alive": 4,
            "transport/unicast/lowlatency": self.lowlatency,
            # lowlatency refuses to start with QoS on; QoS (priorities) only exists without it.
            "transport/unicast/qos/enabled": not self.lowlatency,
        }
        settings.update(self.extra)
        config = zenoh.Config()
        for key, value in settings.items():
            config.insert_json5(key, json.dumps(value))
        return config


def is_wake(sample: zenoh.Sample) -> bool:
    attachment = sample.attachment
    return attachment is not None and attachment.to_bytes() == _WAKE


def payload_of(sample: zenoh.Sample) -> bytes:
    return bytes(sample.payload.to_bytes())


def batch_number(sample: zenoh.Sample) -> int | None:
    """A lockstep log batch's number, from its put's attachment (None: not numbered, or not a number)."""
    attachment = sample.attachment
    if attachment is None:
        return None
    try:
        return int(bytes(attachment.to_bytes()))
    except ValueError:
        return None


def freeze_startup_objects() -> None:
    """Before a node's loop: move everything built so far (modules, solvers, tables: hundreds of
    thousands of objects) out of the cyclic collector's reach, so its collections scan only what the
    loop allocates. A perf profile of the SIL had the collector at about a fifth of the interpreter's time."""
    gc.collect()
    gc.freeze()


_LOG_STARTED = False


def _init_zenoh_log() -> None:
    """Zenoh's own warnings and errors go to stderr (the process's log); RUST_LOG=... asks for more."""
    global _LOG_STARTED
    if not _LOG_STARTED:
        _LOG_STARTED = True
        zenoh.init_log_from_env_or("error")


class Subscription:
    """A FIFO-channel subscriber with `recv(timeout_s)`.

    The receive blocks in Zenoh's own channel (the fastest receive measured); a deadline is kept by
    the bus's watchdog thread, which wakes a receive whose deadline passed by injecting a session-local
    sample that `recv` swallows. So timeouts cost nothing on the hot path and fire within a few ms.
    """

    def __init__(self, bus: Bus, key: str, capacity: int) -> None:
        self.key = key
        self._bus = bus
        self._subscriber = bus.session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))
        self.deadline: float | None = None  # read by the watchdog; plain attribute writes are atomic
        self.closed = False

    def try_recv(self) -> zenoh.Sample | None:
        """The next sample if one is queued, else None (also once closed); never blocks."""
        while not self.closed:
            try:
                sample = self._subscriber.try_recv()
            except zenoh.ZError:
                return None  # undeclared: the bus closed
            if sample is None or not is_wake(sample):
                return sample
        return None

    def recv(self, timeout_s: float | None = None) -> zenoh.Sample | None:
        """The next sample, or None once `timeout_s` passed or a stop was requested on the bus.

        timeout_s None blocks until a sample or a stop; Ctrl-C raises KeyboardInterrupt unless the
        stop handlers are installed. Timeouts fire up to a few milliseconds late, never early.
        """
        sample = self.try_recv()
        if sample is not None:
            return sample
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        watchdog = self._bus._watchdog()
        try:
            while True:
                if self._bus.stop_requested or self.closed:
                    return None
                if deadline is not None and time.monotonic() >= deadline:
                    return self.try_recv()
                self.deadline = deadline if deadline is not None else float("inf")
                watchdog.watch(self)
                try:
                    sample = self._subscriber.recv()
                except zenoh.ZError:
                    return None  # the channel closed under us: the bus is closing
                finally:
                    self.deadline = None
                if not is_wake(sample):
                    return sample
        finally:
            watchdog.unwatch(self)

    def recv_bytes(self, timeout_s: float | None = None) -> bytes | None:
        sample = self.recv(timeout_s)
        return None if sample is None else payload_of(sample)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self._subscriber.undeclare()
            except zenoh.ZError:
                pass  # the session is already closed


def control_actions(control: Subscription, wait_s: float = 0.0) -> list[str]:
    """Drain a subscription to `Topics.control`: the actions that came, in order. Waits up to `wait_s`
    for the first sample (0: only what is queued). A payload that is no `Control` is not an action."""
    sample = control.recv(timeout_s=wait_s) if wait_s > 0 else control.try_recv()
    actions = []
    while sample is not None:
        try:
            actions.append(decode(Control, payload_of(sample)).action)
        except MessageError:
            pass
        sample = control.try_recv()
    return actions


def stop_received(control: Subscription, wait_s: float = 0.0) -> bool:
    """Whether a stop came on the control topic (see `control_actions`)."""
    return "stop" in control_actions(control, wait_s)


# How many frames the plant may run past the newest frame the ground has judged: enough batches of the
# lockstep log in flight that the plant seldom waits, few enough that it never runs far past the end.
PACE_WINDOW_FRAMES = 100
# Lockstep log batches the plant keeps for a resend (`log/resend`, docs/bus.md): more than it can send while the
# ground waits for one (the pace window, paced a frame at a time about two batches a frame, and the events'), and
# at about 9 KB a batch a few MB at most. A batch numbered further ahead of the one due is no batch of the run.
KEPT_LOG_BATCHES = 512
# Why the plant lost a robot, its `lost` lockstep event's `cause`, and what each means (docs/endings.md).
LOSS_CAUSES = {
    "gone": "gone from the bus longer than sil.robot_lost_after_s",
    "silent": "on the bus without answering longer than sil.robot_lost_after_s",
    "outage": "killed or hung by the profile's faults longer than sil.robot_lost_after_s of sim time",
}


def pace_payload(frame: int, last: bool = False) -> bytes:
    """The ground's pace: the plant may step up to `frame`; `last`: and stop there (the run's last frame)."""
    return json.dumps({"frame": int(frame), "last": bool(last)}).encode()


def pace_updates(pace: Subscription, wait_s: float = 0.0) -> list[tuple[int, bool]]:
    """Drain a subscription to `Topics.pace`: the (frame, last) limits that came, in order (a malformed one is
    none). Waits up to `wait_s` for the first."""
    sample = pace.recv(timeout_s=wait_s) if wait_s > 0 else pace.try_recv()
    limits = []
    while sample is not None:
        try:
            value = json.loads(payload_of(sample))
            limits.append((int(value["frame"]), bool(value["last"])))
        except (ValueError, TypeError, KeyError):
            pass
        sample = pace.try_recv()
    return limits


class _Watchdog(threading.Thread):
    """Wakes receives whose deadline passed. One daemon thread per bus, started on first use.

    It sleeps until the earliest deadline (at most `_WATCHDOG_MAX_SLEEP_S`, so a stop flag is seen),
    and is woken early only when a receive brings a deadline earlier than the one it sleeps for. In
    lockstep every new deadline is later than the last, so it wakes about once per timeout, not per
    sample: a fixed 2 ms tick cost the floor about 10% (GIL hand-offs in four processes on two cores).
    """

    def __init__(self, bus: Bus) -> None:
        super().__init__(name="craterhaul-bus-watchdog", daemon=True)
        self._bus = weakref.ref(bus)
        self._watched: set[Subscription] = set()
        self._lock = threading.Lock()
        self._wakeup = threading.Event()
        self._stopping = False
        self._sleeping_until = float("inf")

    def watch(self, subscription: Subscription) -> None:
        if subscription not in self._watched:
            with self._lock:
                self._watched.add(subscription)
        deadline = subscription.deadline
        if deadline is not None and deadline < self._sleeping_until:
            self._wakeup.set()  # never called from a signal handler: Event.set takes a lock

    def unwatch(self, subscription: Subscription) -> None:
        with self._lock:
            self._watched.discard(subscription)

    def stop(self) -> None:
        self._stopping = True
        self._wakeup.set()

    def run(self) -> None:
        while not self._stopping:
            # While scanning, any new deadline wakes the next wait at once (it may not be in the scan).
            self._sleeping_until = float("inf")
            bus = self._bus()
            if bus is None or bus.closed:
                return
            now = time.monotonic()
            with self._lock:
                waiting = [s for s in self._watched if s.deadline is not None]
            earliest = now + _WATCHDOG_MAX_SLEEP_S
            for subscription in waiting:
                deadline = subscription.deadline
                if deadline is None:
                    continue
                if now >= deadline or bus.stop_requested:
                    subscription.deadline = None  # one wake per wait
                    bus._wake(subscription)
                else:
                    earliest = min(earliest, deadline)
            del bus
            self._sleeping_until = earliest
            self._wakeup.wait(max(0.0, earliest - time.monotonic()))
            self._wakeup.clear()  # a set() racing this is covered: the next scan sees its deadline


class CallbackSubscription:
    """A callback subscriber (the ground recorder's). The callback runs on a Zenoh thread: keep it short,
    since with BLOCK congestion control a slow callback backs up the publishers. Exceptions are caught
    and counted (Zenoh would only print them)."""

    def __init__(self, bus: Bus, key: str, callback: Callable[[zenoh.Sample], Any]) -> None:
        self.key = key
        self.errors = 0
        self.last_error: BaseException | None = None
        self.received = 0
        self._callback = callback
        self._subscriber = bus.session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if is_wake(sample):
            return
        self.received += 1
        try:
            self._callback(sample)
        except Exception as error:  # noqa: BLE001 - a callback must never take the Zenoh thread down
            self.errors += 1
            self.last_error = error

    def close(self) -> None:
        try:
            self._subscriber.undeclare()
        except zenoh.ZError:
            pass


class Presence:
    """Which roles are alive, from liveliness tokens (history included, so roles already up count).

    A SIGKILLed peer's token disappears in milliseconds (its TCP link closes); a hung one when its
    lease runs out (about 1 s with BusConfig's lease). `on_change(role, alive)` runs on a Zenoh thread;
    its exceptions are counted in `errors`.
    """

    def __init__(self, bus: Bus, on_change: Callable[[str, bool], Any] | None = None) -> None:
        self._bus = bus
        self._topics = bus.topics
        self._alive: set[str] = set()
        # The same set, frozen again on each change: a hot loop reads it with no lock (one attribute read).
        self.alive_now: frozenset[str] = frozenset()
        self._changed = threading.Condition()
        self._on_change = on_change
        self.errors = 0
        self.last_error: BaseException | None = None
        self._subscriber = bus.session.liveliness().declare_subscriber(
            bus.topics.alive_all(), self._on_sample, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        role = self._topics.role_of(str(sample.key_expr))
        if role is None:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._changed:
            was = role in self._alive
            if alive:
                self._alive.add(role)
            else:
                self._alive.discard(role)
            self.alive_now = frozenset(self._alive)
            self._changed.notify_all()
        if self._on_change is not None and was != alive:
            try:
                self._on_change(role, alive)
            except Exception as error:  # noqa: BLE001 - never let it reach the Zenoh thread
                self.errors += 1
                self.last_error = error

    def alive(self, role: str) -> bool:
        with self._changed:
            return role in self._alive

    def roles(self) -> set[str]:
        with self._changed:
            return set(self._alive)

    def wait_for(self, roles: Iterable[str], timeout_s: float, alive: bool = True) -> bool:
        """Wait until every role in `roles` is alive (or, with alive=False, gone). False on timeout, and
        at once when a stop is requested on the bus (a SIGTERM must not wait out a start-up timeout)."""
        wanted = set(roles)
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while True:
                done = wanted <= self._alive if alive else not (wanted & self._alive)
                remaining = deadline - time.monotonic()
                if done or remaining <= 0 or self._bus.stop_requested:
                    return done
                self._changed.wait(min(remaining, 0.1))

    def close(self) -> None:
        try:
            self._subscriber.undeclare()
        except zenoh.ZError:
            pass


class BusOpenError(UserError):
    """The session would not open on these endpoints; the message is one line naming them."""


def describe_open_error(error: str, config: BusConfig) -> str:
    """Zenoh's open error in one line: the endpoint it names (or ours) and the OS's reason, without
    Zenoh's source locations."""
    text = re.sub(r" at /\S+?\.rs:\d+\.?", "", error).strip()
    reason = re.search(r"([A-Z][A-Za-z ]+) \(os error \d+\)", text)
    endpoint = re.search(r"bound to (\S+?):?\s*\[", text)
    if reason and endpoint:
        return f"the bus would not open: {endpoint.group(1)}: {reason.group(1).lower()}"
    where = "; ".join(f"{what} {', '.join(endpoints)}" for what, endpoints in
                      (("listen", config.listen), ("connect", config.connect)) if endpoints)
    return f"the bus would not open ({where}): {text.rstrip('.]')}"


class _MatchingFlag:
    """Whether a publisher has subscribers, kept up to date by Zenoh's matching listener."""

    def __init__(self, publisher: zenoh.Publisher) -> None:
        self.matching = False
        self._listener = publisher.declare_matching_listener(self._on_status)
        # Read after the listener is declared, so that no change falls between the two.
        self.matching = publisher.matching_status.matching

    def _on_status(self, status: zenoh.MatchingStatus) -> None:
        self.matching = status.matching

    def close(self) -> None:
        try:
            self._listener.undeclare()
        except zenoh.ZError:
            pass


class Bus:
    """One process's Zenoh session. Use as a context manager: closing is what lets a process exit."""

    def __init__(self, config: BusConfig, announce: bool = True) -> None:
        self.config = config
        self.topics = Topics(config.mission)
        self.closed = False
        self.stop_requested = False
        _init_zenoh_log()
        try:
            self.session = zenoh.open(config.to_zenoh())
        except zenoh.ZError as error:  # a port in use, an address not ours, a host that does not resolve
            raise BusOpenError(describe_open_error(str(error), config)) from None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscriptions: list[Subscription] = []
        self._others: list[CallbackSubscription | Presence | _MatchingFlag] = []
        self._matching: dict[str, _MatchingFlag] = {}
        self._token: zenoh.LivelinessToken | None = None
        self._watchdog_thread: _Watchdog | None = None
        self._lock = threading.Lock()
        # Safety net for a caller that forgot `with`: an unclosed session keeps the process alive.
        atexit.register(_close_if_alive, weakref.ref(self))
        if announce:
            self.announce()

    # -- presence -------------------------------------------------------------------------------
    def announce(self) -> None:
        """Declare this role's liveliness token. Declare subscribers first if peers take the token
        as "ready": declarations travel in order on a link, so theirs arrive before the token."""
        if self._token is None and self.config.role:
            self._token = self.session.liveliness().declare_token(self.topics.alive(self.config.role))

    def presence(self, on_change: Callable[[str, bool], Any] | None = None) -> Presence:
        presence = Presence(self, on_change)
        self._others.append(presence)
        return presence

    # -- publishing -----------------------------------------------------------------------------
    def publisher(self, key: str, lossless: bool = True, express: bool = True) -> zenoh.Publisher:
        """The declared publisher for `key`, cached. lossless=True is BLOCK congestion control: a full
        queue waits instead of dropping (lockstep must not lose a frame). express skips batching."""
        publisher = self._publishers.get(key)
        if publisher is None:
            congestion = zenoh.CongestionControl.BLOCK if lossless else zenoh.CongestionControl.DROP
            publisher = self.session.declare_publisher(key, congestion_control=congestion, express=express)
            self._publishers[key] = publisher
        return publisher

    def put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        self.publisher(key).put(payload, attachment=attachment)

    def has_subscribers(self, key: str) -> bool:
        """Whether anyone subscribes to `key` now: a flag kept by a matching listener, so a hot loop
        does not ask Zenoh's routing each time (5-6% of the plant's busy samples when it asked every frame)."""
        flag = self._matching.get(key)
        if flag is None:
            flag = self._matching[key] = _MatchingFlag(self.publisher(key))
            self._others.append(flag)
        return flag.matching

    def wait_for_subscribers(self, keys: Iterable[str], timeout_s: float) -> bool:
        """Wait until every key has at least one remote or local subscriber (so a put is not lost).
        False on timeout."""
        publishers = [self.publisher(key) for key in keys]
        deadline = time.monotonic() + timeout_s
        while not all(p.matching_status.matching for p in publishers):
            if time.monotonic() >= deadline or self.stop_requested:
                return False
            time.sleep(0.005)
        return True

    # -- receiving ------------------------------------------------------------------------------
    def subscribe(self, key: str, capacity: int = _FIFO_CAPACITY) -> Subscription:
        """A FIFO subscriber. A full FIFO blocks Zenoh's receive thread (and, through BLOCK, the
        sender): lossless back-pressure, so drain it."""
        subscription = Subscription(self, key, capacity)
        self._subscriptions.append(subscription)
        return subscription

    def subscribe_callback(self, key: str, callback: Callable[[zenoh.Sample], Any]) -> CallbackSubscription:
        subscription = CallbackSubscription(self, key, callback)
        self._others.append(subscription)
        return subscription

    # -- shutdown -------------------------------------------------------------------------------
    def request_stop(self) -> None:
        """Make every blocked and future `recv` return None soon; loops see `stop_requested`."""
        # Only a flag: the watchdog wakes blocked receives. A put from here (often a signal handler
        # on the consuming thread) could block forever on a full FIFO.
        self.stop_requested = True

    def close(self) -> None:
        """Undeclare everything and close the session. Safe to call twice or from atexit."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
        self.stop_requested = True
        watchdog = self._watchdog_thread
        if watchdog is not None:
            watchdog.stop()
            # It may be inside Zenoh (a wake's put, the GIL released): left running into the interpreter's
            # finalization it aborts the process ("FATAL: exception not rethrown"). It stops within a scan.
            if watchdog is not threading.current_thread():
                watchdog.join(timeout=1.0)
        for subscription in self._subscriptions:
            subscription.close()
        for other in self._others:
            other.close()
        try:
            if self._token is not None:
                self._token.undeclare()
            self.session.close()
        except zenoh.ZError:
            pass

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- internals ------------------------------------------------------------------------------
    def _watchdog(self) -> _Watchdog:
        if self._watchdog_thread is None:
            with self._lock:
                if self._watchdog_thread is None:
                    self._watchdog_thread = _Watchdog(self)
                    self._watchdog_thread.start()
        return self._watchdog_thread

    def _wake(self, subscription: Subscription) -> None:
        if self.session.is_closed():
            return
        try:
            self.session.put(
                subscription.key, b"", attachment=_WAKE, allowed_destination=zenoh.Locality.SESSION_LOCAL
            )
        except zenoh.ZError:
            pass  # closing concurrently


def _close_if_alive(reference: weakref.ref[Bus]) -> None:
    bus = reference()
    if bus is not None:
        bus.close()


def open_bus(config: BusConfig, announce: bool = True) -> Bus:
    """Open this process's session (use `with open_bus(...) as bus:`). With announce, the role's
    liveliness token `craterhaul/<mission>/alive/<role>` is declared at once; pass announce=False and
    call `bus.announce()` after declaring subscribers when peers treat the token as "ready"."""
    return Bus(config, announce=announce)


_STOP = threading.Event()  # a process has one stop, whichever call installed the handlers
_SIGNALS: set[int] = set()  # the signals that set it (a node may set it itself on the ground's stop)


def install_stop_handlers(bus: Bus | None = None) -> threading.Event:
    """SIGINT and SIGTERM set the returned event (and stop `bus`, waking its receives) so node loops
    end cleanly within milliseconds; a second SIGINT raises KeyboardInterrupt for a stuck loop.
    Call from the main thread. Every call returns the same event: a node installs the handlers before
    its bus opens and again with the bus, and a loop may watch the event from either call (the ground's
    watched one that the second call no longer set, so it never saw a SIGTERM)."""
    stop = _STOP
    if bus is None:
        stop.clear()  # a node starting (again, in a test's process): no stop yet
        _SIGNALS.clear()

    def handle(signum: int, _frame: object) -> None:
        if signum == signal.SIGINT and signal.SIGINT in _SIGNALS:
            raise KeyboardInterrupt  # a second Ctrl-C: the loop is stuck somewhere
        _SIGNALS.add(signum)
        stop.set()
        if bus is not None:
            bus.request_stop()

    signal.signal(signal.SIGINT, handle)
    signal.signal(signal.SIGTERM, handle)
    if bus is not None and stop.is_set():
        bus.request_stop()  # the signal came before the bus was there
    return stop
