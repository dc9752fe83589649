"""Every topic of a mission's bus, declared once: its key, what it carries, who publishes it and who reads it.

`craterhaul.bus.Topics` builds the keys from this table, the ground recorder names its channels and picks
their schemas from it, the ground station tells a truth from an answer by it, and docs/bus.md's table is
`markdown_table()` (a test checks that the two agree). Keys sit below `craterhaul/<mission>/`; a pattern's
`<robot>` is one chunk, a robot's id (or `*` for every robot), `<role>` a process's role.

A key seen on the bus is matched once and the answer kept (`TopicIndex`): the per-message cost is one
dict read, never a string test.
"""

from __future__ import annotations

from dataclasses import dataclass

from craterhaul.messages import Control, PlantTruth, RobotInput, RobotOutput

ROOT = "craterhaul"

# What a topic carries when it is not one of craterhaul.messages' dataclasses (JSON through encode/decode).
MAVLINK_FRAMES = "MAVLink frames"
LOCKSTEP_BATCH = "lockstep batch"  # messages.pack_records of (key, payload, log time) records
LIVELINESS = "liveliness token"  # no payload: present while its process is up

ROBOT, ROLE = "<robot>", "<role>"


@dataclass(frozen=True)
class Topic:
    """One topic. `name` is the `Topics` method that gives its key. `in_lockstep_log`: the lockstep's own
    traffic, which the recorder takes from the plant's lockstep log instead of subscribing to it (otherwise
    each frame's four lockstep puts reach two processes each, and the recorder wakes for every one)."""

    name: str
    pattern: str
    carries: type | str
    publisher: str
    readers: str
    note: str = ""
    in_lockstep_log: bool = False
    recorded: bool = True  # False: the recorder leaves it out (a request of the ground's own, not the mission's)

    @property
    def data(self) -> bool:
        """A sample with a payload (liveliness is not data: it is never recorded)."""
        return self.carries != LIVELINESS

    @property
    def carries_name(self) -> str:
        return self.carries if isinstance(self.carries, str) else self.carries.__name__

    def below_root(self, chunk: int | str = "*") -> str:
        """The key below `craterhaul/<mission>/`, with `chunk` for the pattern's robot or role."""
        return self.pattern.replace(ROBOT, str(chunk)).replace(ROLE, str(chunk))


SENSOR = Topic("sensor", f"sensor/{ROBOT}", RobotInput, "plant", "robot",
               "one lockstep frame: the robot's sensors and its peers' last status", in_lockstep_log=True)
COMMAND = Topic("command", f"command/{ROBOT}", RobotOutput, "robot", "plant",
                "the answer to a frame: the robot's command, status and events", in_lockstep_log=True)
TRUTH = Topic("truth", "truth", PlantTruth, "plant", "a live monitor",
              "put only while someone subscribes; the recorder reads it in the lockstep log", in_lockstep_log=True)
LOCKSTEP_LOG = Topic("lockstep_log", "log/lockstep", LOCKSTEP_BATCH, "plant", "ground",
                     "every sensor, command and truth message as the plant sent and received it, in batches "
                     "of up to 10 frames")
LOCKSTEP_EVENT = Topic("lockstep_event", "lockstep/event", "lockstep event (JSON)", "plant", "ground",
                       "the lockstep's own events by frame: the team it steps, a robot gone, back or lost, a state "
                       "that diverged, the last frame (gone, back and a loss of cause gone or silent are what wall "
                       "time saw; the rest repeats to the byte with the seed)", in_lockstep_log=True)
LOCKSTEP_LOG_RESEND = Topic("lockstep_log_resend", "log/resend", "batch number (text)", "ground", "plant",
                            "a lockstep log batch never came: the plant sends its batches again from this one on "
                            "(each batch's number rides in its put's attachment)", recorded=False)
PACE = Topic("pace", "pace", "frame limit (JSON)", "ground", "plant",
             "the last frame the plant may step to (the ground's judged frame and a window; at the end the run's "
             "last frame)")
STATS = Topic("stats", f"stats/{ROBOT}", "lockstep counters (JSON)", "plant, robot", "ground",
              "each process's lockstep counters at its end (`stats/plant` for the plant's)")
MAVLINK_UP = Topic("mavlink_up", f"mavlink/up/{ROBOT}", MAVLINK_FRAMES, "ground", "robot",
                   "commands and mission upload (also from `craterhaul gcs` and the bridge)")
MAVLINK_DOWN = Topic("mavlink_down", f"mavlink/down/{ROBOT}", MAVLINK_FRAMES, "robot", "ground, `craterhaul gcs`",
                     "telemetry, acknowledgements, status texts")
CONTROL = Topic("control", "control", Control, "ground", "plant, robot", "mission start and stop")
SUPERVISOR_REQUEST = Topic("supervisor_request", "supervisor/request", "supervisor request (JSON)", "plant",
                            "supervisor (`craterhaul sil`)",
                            "a scheduled fault on a robot's process at a frame: kill, hang or resume it "
                            "(docs/faults.md)")
SUPERVISOR_DONE = Topic("supervisor_done", "supervisor/done", "supervisor answer (JSON)",
                        "supervisor (`craterhaul sil`)", "plant",
                        "the request carried out (or why not); the plant steps on only after it")
ALIVE = Topic("alive", f"alive/{ROLE}", LIVELINESS, "every process", "every process",
              "roles `plant`, `robot/<i>`, `ground`, ...")

TOPICS: tuple[Topic, ...] = (SENSOR, COMMAND, TRUTH, LOCKSTEP_LOG, LOCKSTEP_LOG_RESEND, LOCKSTEP_EVENT, PACE, STATS,
                             MAVLINK_UP, MAVLINK_DOWN, CONTROL, SUPERVISOR_REQUEST, SUPERVISOR_DONE, ALIVE)


class TopicIndex:
    """Which topic a full key of one mission is: matched the first time a key is seen, then one dict read."""

    _MAX_KEYS = 4096  # keys are few (a handful per robot); a flood of strange ones is not kept

    def __init__(self, root: str) -> None:
        self.prefix = root + "/"
        self._known: dict[str, Topic | None] = {}

    def topic_of(self, key: str) -> Topic | None:
        """The data topic of a full key; None for a key of no topic (or of another mission)."""
        try:
            return self._known[key]
        except KeyError:
            topic = self._match(key)
            if len(self._known) < self._MAX_KEYS:
                self._known[key] = topic
            return topic

    def _match(self, key: str) -> Topic | None:
        if not key.startswith(self.prefix):
            return None
        chunks = key[len(self.prefix):].split("/")
        for topic in TOPICS:
            pattern = topic.pattern.split("/")
            # <robot> is any one chunk: a key like command/x is still an answer key, whose payload is checked.
            if topic.data and len(pattern) == len(chunks) and all(
                    expected in (ROBOT, chunk) for expected, chunk in zip(pattern, chunks, strict=True)):
                return topic
        return None


def markdown_table() -> str:
    """docs/bus.md's table of topics (tests/test_bus.py checks the document holds exactly this)."""
    rows = ["| key below `craterhaul/<mission>/` | carries | published by | read by | `Topics` method | notes |",
            "|---|---|---|---|---|---|"]
    for topic in TOPICS:
        carries = f"`{topic.carries_name}`" if isinstance(topic.carries, type) else topic.carries
        argument = "robot" if ROBOT in topic.pattern else "role" if ROLE in topic.pattern else ""
        rows.append(f"| `{topic.pattern}` | {carries} | {topic.publisher} | {topic.readers} | "
                    f"`{topic.name}({argument})` | {topic.note} |")
    return "\n".join(rows)


if __name__ == "__main__":  # python -m craterhaul.topics: the table for docs/bus.md
    print(markdown_table())
