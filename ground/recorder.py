"""MCAP recording of everything on the bus, with a JSON schema for every channel.

Channels are named by the bus key below the mission (`sensor/0`, `command/1`, `truth`, ...), and the
table of topics (`craterhaul.topics`) says what each carries: a message's channel has that dataclass's
schema; MAVLink frames are decoded and recorded per message type (`mavlink/down/0/HEARTBEAT`), each with
the schema of its fields; anything else is recorded raw. Chunks are small and the file is flushed every
second, so a killed run leaves a file readable (by the non-seeking reader) up to its last second or so; a
clean stop writes the index.

The plant's truth is also drawn for Foxglove (~10 Hz of sim time, to keep files small): a
`foxglove.SceneUpdate` on `foxglove/scene` (slope, payload, robots, tethers, in frame `slope`) and
`foxglove.FrameTransform`s on `foxglove/tf` (`world` -> `slope` tilted by the slope angle, `slope` ->
`payload`). Their JSON schemas are written here from Foxglove's published definitions (nothing is
fetched at run time); Foxglove recognises the channels by the schema names.
"""

from __future__ import annotations

import functools
import json
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import orjson
from mcap.writer import CompressionType, Writer

from craterhaul.messages import json_schema
from craterhaul.topics import MAVLINK_FRAMES, TRUTH, TopicIndex

CHUNK_BYTES = 64 * 1024
FLUSH_EVERY_S = 1.0
_MAX_ROUTES = 4096  # keys are few (a handful per robot); a flood of strange ones is not kept

# The integer range of each MAVLink wire type: a schema that says "integer" alone lets any value through.
_INTEGER_BITS = {"int8_t": (8, True), "uint8_t": (8, False), "int16_t": (16, True), "uint16_t": (16, False),
                 "int32_t": (32, True), "uint32_t": (32, False), "int64_t": (64, True), "uint64_t": (64, False)}
# JSON has no NaN or infinity: orjson writes them as null (MAVLink sends NaN for "no value", e.g. in params).
_FLOAT = {"type": ["number", "null"], "description": "null: NaN or infinite on the wire"}
# What the recorder adds to every decoded MAVLink message besides its fields.
LINK_CHECKS = ("valid", "unsigned", "bad_signature", "replay", "no_key", "unchecked")
_LINK_FIELDS = {
    "mavpackettype": {"type": "string"},
    "sysid": {"type": "integer", "minimum": 0, "maximum": 255},
    "compid": {"type": "integer", "minimum": 0, "maximum": 255},
    "signed": {"type": "boolean", "description": "the frame carries a MAVLink 2 signature block"},
    "link_check": {"enum": list(LINK_CHECKS), "description": (
        "what a receiver holding the mission's key makes of the frame: valid (signed with it, fresh), unsigned, "
        "bad_signature, replay (all three rejected by the robots), no_key (an unsigned mission: every frame is "
        "taken), unchecked (the recorder was not given the mission's key)")},
}


def _mavlink_field_schema(kind: str, length: int) -> dict[str, Any]:
    if kind == "char":  # a char array is one string (pymavlink decodes it, undecodable bytes escaped)
        return {"type": "string"}
    if kind in ("float", "double"):
        scalar = _FLOAT
    else:
        bits, signed = _INTEGER_BITS[kind]
        scalar = {"type": "integer", "minimum": -(2 ** (bits - 1)) if signed else 0,
                  "maximum": 2 ** (bits - 1) - 1 if signed else 2 ** bits - 1}
    return {"type": "array", "items": scalar, "minItems": length, "maxItems": length} if length else scalar


@functools.cache
def _mavlink_schema_of(cls: type) -> dict:
    # pymavlink keeps `fieldnames` and `fieldtypes` in declared order, `array_lengths` in wire order (that of
    # `ordered_fieldnames`, sorted by type size): pair each list with its own names.
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    properties: dict[str, Any] = dict(_LINK_FIELDS)
    for name, kind in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        properties[name] = _mavlink_field_schema(kind, lengths[name])
    return {"title": f"mavlink.{cls.msgname}", "type": "object", "properties": properties,
            "required": list(properties), "additionalProperties": False}


def mavlink_schema(message: Any) -> dict:
    """The JSON schema of a pymavlink message type (a message or its class): its declared fields with their
    wire ranges and array lengths, and the fields the recorder adds (`_LINK_FIELDS`)."""
    return _mavlink_schema_of(message if isinstance(message, type) else type(message))


def mavlink_record(message: Any, signed: bool, link_check: str) -> dict[str, Any]:
    """One decoded message as the recorder writes it (and the live view sends it): `mavlink_schema`'s shape."""
    data = message.to_dict()
    header = message.get_header()
    data["sysid"], data["compid"] = header.srcSystem, header.srcComponent
    data["signed"], data["link_check"] = signed, link_check
    return data


def mavlink_json(record: dict[str, Any]) -> bytes:
    """JSON of a MAVLink record: NaN and infinities become null (as `mavlink_schema` allows)."""
    return orjson.dumps(record, default=_jsonable)


# -- Foxglove well-known schemas (JSON encoding) ------------------------------------------------------


def _object(title: str, properties: dict[str, Any], required: list[str] | None = None) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": properties,
            "required": list(properties) if required is None else required}


def _numbers(title: str, names: str) -> dict[str, Any]:
    return _object(title, {name: {"type": "number"} for name in names})


def _array(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


def _enum(title: str, values: list[str]) -> dict[str, Any]:
    return {"title": title, "oneOf": [{"title": name, "const": value} for value, name in enumerate(values)]}


_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_DURATION = {"type": "object", "title": "duration",
             "properties": {"sec": {"type": "integer"},
                            "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_VECTOR3 = _numbers("foxglove.Vector3", "xyz")
_POINT3 = _numbers("foxglove.Point3", "xyz")
_QUATERNION = _numbers("foxglove.Quaternion", "xyzw")
_COLOR = _numbers("foxglove.Color", "rgba")
_POSE = _object("foxglove.Pose", {"position": _VECTOR3, "orientation": _QUATERNION})
_STRING, _BOOLEAN, _NUMBER = {"type": "string"}, {"type": "boolean"}, {"type": "number"}
_INDICES = _array({"type": "integer", "minimum": 0})
_PRIMITIVES = {
    "arrows": _object("foxglove.ArrowPrimitive", {"pose": _POSE, "shaft_length": _NUMBER, "shaft_diameter": _NUMBER,
                                                  "head_length": _NUMBER, "head_diameter": _NUMBER, "color": _COLOR}),
    "cubes": _object("foxglove.CubePrimitive", {"pose": _POSE, "size": _VECTOR3, "color": _COLOR}),
    "spheres": _object("foxglove.SpherePrimitive", {"pose": _POSE, "size": _VECTOR3, "color": _COLOR}),
    "cylinders": _object("foxglove.CylinderPrimitive", {"pose": _POSE, "size": _VECTOR3, "bottom_scale": _NUMBER,
                                                        "top_scale": _NUMBER, "color": _COLOR}),
    "lines": _object("foxglove.LinePrimitive", {
        "type": _enum("foxglove.LineType", ["LINE_STRIP", "LINE_LOOP", "LINE_LIST"]), "pose": _POSE,
        "thickness": _NUMBER, "scale_invariant": _BOOLEAN, "points": _array(_POINT3), "color": _COLOR,
        "colors": _array(_COLOR), "indices": _INDICES}),
    "triangles": _object("foxglove.TriangleListPrimitive", {"pose": _POSE, "points": _array(_POINT3), "color": _COLOR,
                                                            "colors": _array(_COLOR), "indices": _INDICES}),
    "texts": _object("foxglove.TextPrimitive", {"pose": _POSE, "billboard": _BOOLEAN, "font_size": _NUMBER,
                                                "scale_invariant": _BOOLEAN, "color": _COLOR, "text": _STRING}),
    "models": _object("foxglove.ModelPrimitive", {"pose": _POSE, "scale": _VECTOR3, "color": _COLOR,
                                                  "override_color": _BOOLEAN, "url": _STRING, "media_type": _STRING,
                                                  "data": {"type": "string", "contentEncoding": "base64"}}),
}
_SCENE_ENTITY = _object("foxglove.SceneEntity", {
    "timestamp": _TIME, "frame_id": _STRING, "id": _STRING, "lifetime": _DURATION, "frame_locked": _BOOLEAN,
    "metadata": _array(_object("foxglove.KeyValuePair", {"key": _STRING, "value": _STRING})),
    **{name: _array(item) for name, item in _PRIMITIVES.items()}})
SCENE_UPDATE_SCHEMA = _object("foxglove.SceneUpdate", {
    "deletions": _array(_object("foxglove.SceneEntityDeletion", {
        "timestamp": _TIME, "type": _enum("foxglove.SceneEntityDeletionType", ["MATCHING_ID", "ALL"]),
        "id": _STRING})),
    "entities": _array(_SCENE_ENTITY)})
FRAME_TRANSFORM_SCHEMA = _object("foxglove.FrameTransform", {
    "timestamp": _TIME, "parent_frame_id": _STRING, "child_frame_id": _STRING, "translation": _VECTOR3,
    "rotation": _QUATERNION})
SCENE_TOPIC, TRANSFORM_TOPIC = "foxglove/scene", "foxglove/tf"
SCENE_RATE_HZ = 10.0
# Robot colours as in the plots (matplotlib's tab10: red, green, blue, orange, purple, brown, ...).
_ROBOT_RGB = [(0.84, 0.15, 0.16), (0.17, 0.63, 0.17), (0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.58, 0.4, 0.74),
              (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81), (0.5, 0.5, 0.5)]


@dataclass(frozen=True)
class SceneGeometry:
    """What the truth does not carry but a picture needs: sizes, the slope, the tethers' rim nodes."""

    nodes: tuple[tuple[float, float], ...] | None = None  # p_i in the payload frame; None: rim point facing the robot
    payload_radius_m: float = 1.0
    robot_radius_m: float = 0.15
    slope_deg: float = 15.0
    extent_x_m: tuple[float, float] = (0.0, 10.0)
    extent_y_m: tuple[float, float] = (0.0, 12.0)

    @classmethod
    def from_profile(cls, profile: Any) -> SceneGeometry:
        radius = profile.payload.radius_m
        nodes = tuple((radius * math.cos(math.radians(a)), radius * math.sin(math.radians(a)))
                      for a in profile.robots.attach_angles_deg)
        return cls(nodes, radius, profile.robots.radius_m, profile.environment.slope_deg,
                   tuple(profile.environment.extent_x_m), tuple(profile.environment.extent_y_m))


def _stamp(time_ns: int) -> dict[str, int]:
    return {"sec": time_ns // 1_000_000_000, "nsec": time_ns % 1_000_000_000}


def _pose(x: float, y: float, z: float, yaw: float = 0.0) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}


def _colour(rgb: tuple[float, float, float], alpha: float = 1.0) -> dict[str, float]:
    return {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": alpha}


def _entity(entity_id: str, time_ns: int, **primitives: list) -> dict[str, Any]:
    entity: dict[str, Any] = {"timestamp": _stamp(time_ns), "frame_id": "slope", "id": entity_id,
                              "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": []}
    for name in _PRIMITIVES:
        entity[name] = primitives.get(name, [])
    return entity


def tether_nodes(truth: dict[str, Any], geometry: SceneGeometry) -> list[tuple[float, float, float]]:
    """Where each tether leaves the payload's rim, in the slope frame."""
    x, y, z = truth["payload_position"]
    phi = truth["payload_phi"]
    c, s = math.cos(phi), math.sin(phi)
    points = []
    for i, robot in enumerate(truth["robot_positions"]):
        if geometry.nodes is not None and i < len(geometry.nodes):
            px, py = geometry.nodes[i]
            points.append((x + c * px - s * py, y + s * px + c * py, z))
        else:
            dx, dy = robot[0] - x, robot[1] - y
            length = math.hypot(dx, dy) or 1.0
            points.append((x + geometry.payload_radius_m * dx / length, y + geometry.payload_radius_m * dy / length, z))
    return points


def foxglove_scene(truth: dict[str, Any], nodes: SceneGeometry, time_ns: int) -> dict[str, Any]:
    """A foxglove.SceneUpdate of one truth sample: slope, payload, robots (faded when released), tethers."""
    geometry = nodes
    x0, x1 = geometry.extent_x_m
    y0, y1 = geometry.extent_y_m
    slope = _entity("slope", time_ns, cubes=[{
        "pose": _pose((x0 + x1) / 2, (y0 + y1) / 2, -0.01), "size": {"x": x1 - x0, "y": y1 - y0, "z": 0.02},
        "color": _colour((0.55, 0.52, 0.48), 0.8)}])
    px, py, pz = truth["payload_position"]
    phi = truth["payload_phi"]
    radius = geometry.payload_radius_m
    payload = _entity("payload", time_ns, cylinders=[{
        "pose": _pose(px, py, pz + 0.05, phi), "size": {"x": 2 * radius, "y": 2 * radius, "z": 0.1},
        "bottom_scale": 1.0, "top_scale": 1.0, "color": _colour((0.75, 0.75, 0.75))}], lines=[{
            # The body x axis, so the payload's rotation phi shows.
            "type": 2, "pose": _pose(0.0, 0.0, 0.0), "thickness": 0.03, "scale_invariant": False,
            "points": [{"x": px, "y": py, "z": pz + 0.11},
                       {"x": px + radius * math.cos(phi), "y": py + radius * math.sin(phi), "z": pz + 0.11}],
            "color": _colour((0.2, 0.2, 0.2)), "colors": [], "indices": []}])
    entities = [slope, payload]
    hold, tensions = truth["hold"], truth["tensions_n"]
    loads, capacities = truth["grip_loads_n"], truth["capacities_n"]
    size = 2 * geometry.robot_radius_m
    points = []
    for i, (robot, node) in enumerate(zip(truth["robot_positions"], tether_nodes(truth, geometry), strict=False)):
        held = bool(hold[i]) if i < len(hold) else True
        robot_entity = _entity(f"robot/{i}", time_ns, spheres=[{
            "pose": _pose(robot[0], robot[1], robot[2] + geometry.robot_radius_m),
            "size": {"x": size, "y": size, "z": size},
            "color": _colour(_ROBOT_RGB[i % len(_ROBOT_RGB)], 1.0 if held else 0.35)}])
        robot_entity["metadata"] = [
            {"key": "hold", "value": str(held)},
            {"key": "tension_n", "value": f"{tensions[i]:.2f}" if i < len(tensions) else ""},
            {"key": "grip_margin_n", "value": f"{capacities[i] - loads[i]:.2f}" if i < len(loads) else ""}]
        entities.append(robot_entity)
        points += [{"x": node[0], "y": node[1], "z": node[2] + 0.11},
                   {"x": robot[0], "y": robot[1], "z": robot[2] + geometry.robot_radius_m}]
    entities.append(_entity("tethers", time_ns, lines=[{
        "type": 2, "pose": _pose(0.0, 0.0, 0.0), "thickness": 0.02, "scale_invariant": False, "points": points,
        "color": _colour((0.1, 0.1, 0.1)), "colors": [], "indices": []}]))
    return {"deletions": [], "entities": entities}


def foxglove_transforms(truth: dict[str, Any], geometry: SceneGeometry, time_ns: int) -> list[dict[str, Any]]:
    """world -> slope (tilted about x by the slope angle, z up in world) and slope -> payload."""
    tilt = math.radians(geometry.slope_deg)
    px, py, pz = truth["payload_position"]
    phi = truth["payload_phi"]
    return [
        {"timestamp": _stamp(time_ns), "parent_frame_id": "world", "child_frame_id": "slope",
         "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
         "rotation": {"x": math.sin(tilt / 2), "y": 0.0, "z": 0.0, "w": math.cos(tilt / 2)}},
        {"timestamp": _stamp(time_ns), "parent_frame_id": "slope", "child_frame_id": "payload",
         "translation": {"x": px, "y": py, "z": pz},
         "rotation": {"x": 0.0, "y": 0.0, "z": math.sin(phi / 2), "w": math.cos(phi / 2)}},
    ]


@dataclass(frozen=True)
class _Route:
    """How one bus key is recorded, worked out from the table of topics the first time the key comes."""

    channel: str  # the MCAP channel: the key below the mission
    schema_name: str  # "raw" for a key that carries no message of craterhaul.messages
    schema: dict
    mavlink: bool = False  # frames, decoded and recorded per message type
    truth: bool = False  # also drawn for Foxglove


def _route(topics: TopicIndex, key: str) -> _Route:
    topic = topics.topic_of(key)
    channel = key[len(topics.prefix):] if key.startswith(topics.prefix) else key
    if topic is None or (isinstance(topic.carries, str) and topic.carries != MAVLINK_FRAMES):
        return _Route(channel, "raw", RAW_SCHEMA)
    if topic.carries == MAVLINK_FRAMES:
        return _Route(channel, "", {}, mavlink=True)
    return _Route(channel, topic.carries_name, json_schema(topic.carries), truth=topic is TRUTH)


class _NotGiven:
    def __repr__(self) -> str:
        return "NOT_GIVEN"


NOT_GIVEN: Any = _NotGiven()  # the recorder was not told the mission's key (None: the mission is unsigned)


class LinkCheck:
    """Each MAVLink frame of one link as the receiver holding the mission's key judges it (one per bus key,
    as each robot keeps its own signing streams): `check(frame)` -> one of `LINK_CHECKS`. The judging is the
    codec's own (signature first, then the stream's timestamp), on a keyed codec of the recorder's."""

    def __init__(self, signing_key: Any) -> None:
        self._codec = None
        self._verdict = "unchecked" if signing_key is NOT_GIVEN else "no_key" if signing_key is None else ""
        if not self._verdict:
            from craterhaul.mavlink.codec import MavlinkCodec, signing_timestamp

            self._codec = MavlinkCodec(0, 0, signing_key=signing_key, initial_timestamp=signing_timestamp(time.time()))

    def check(self, frame: bytes) -> str:
        codec = self._codec
        if codec is None:
            return self._verdict
        before = dict(codec.dropped)
        if codec.decode(frame):
            return "valid"
        grown = [reason for reason, count in codec.dropped.items() if count > before.get(reason, 0)]
        return next((reason for reason in grown if reason in LINK_CHECKS), "bad_signature")


def schema_data(schema: dict) -> bytes:
    """A channel's JSON schema as the recorder writes it (the live view sends the same bytes)."""
    return json.dumps(schema).encode()


class McapOutput:
    """Where a Recorder writes by default: an MCAP file, in small zstd chunks, flushed every second."""

    def __init__(self, path: Path) -> None:
        self._stream = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._stream, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="craterhaul")
        self._schemas: dict[str, int] = {}
        self._last_flush = time.monotonic()

    def channel(self, topic: str, schema_name: str, schema: dict) -> int:
        """Register a channel (and its schema, once per name); its id for `message`."""
        if schema_name not in self._schemas:
            self._schemas[schema_name] = self._writer.register_schema(
                name=schema_name, encoding="jsonschema", data=schema_data(schema))
        return self._writer.register_channel(topic=topic, message_encoding="json",
                                             schema_id=self._schemas[schema_name])

    def message(self, channel: int, data: bytes, log_time_ns: int, sequence: int) -> None:
        self._writer.add_message(channel_id=channel, log_time=log_time_ns, data=data, publish_time=log_time_ns,
                                 sequence=sequence)
        now = time.monotonic()
        if now - self._last_flush >= FLUSH_EVERY_S:
            self._stream.flush()
            self._last_flush = now

    def close(self) -> None:
        """Finish the file: the summary and index sections a seeking reader needs."""
        self._writer.finish()
        self._stream.close()


class Recorder:
    """Thread-safe recorder of bus samples: `record(key, payload)` from any Zenoh callback thread.

    It decides each channel, its schema and its messages; an output writes them: an MCAP file at `path`
    (`McapOutput`), or `output=` another with the same three methods (the live view's Foxglove server)."""

    def __init__(self, path: str | Path | None, mission_root: str, mavlink_codec=None, *,
                 scene: SceneGeometry | None = None, scene_rate_hz: float = SCENE_RATE_HZ,
                 signing_key: Any = NOT_GIVEN, output: Any = None):
        """`signing_key`: the mission's key (None for an unsigned mission), with which every MAVLink frame is
        judged as the robots judge it (`link_check`); not given, frames are recorded `unchecked`."""
        self.path = Path(path) if path is not None else None
        self._signing_key = signing_key
        self._link_checks: dict[str, LinkCheck] = {}
        self.scene = scene if scene is not None else SceneGeometry()
        self._scene_period_s = 1.0 / scene_rate_hz if scene_rate_hz > 0 else math.inf
        self._last_scene_s: float | None = None
        self.scene_errors = 0
        self._output = output if output is not None else McapOutput(self.path)
        self._topics = TopicIndex(mission_root)
        self._routes: dict[str, _Route] = {}  # bus key -> how it is recorded, built once per key
        self._codec = mavlink_codec
        self._channels: dict[str, int] = {}
        self._sequence = 0
        self._lock = threading.Lock()
        self.messages = 0
        self.closed = False

    def _write(self, topic: str, schema_name: str, schema: dict, data: bytes, log_time_ns: int) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channels[topic] = self._output.channel(topic, schema_name, schema)
        self._sequence += 1
        self._output.message(channel, data, log_time_ns, self._sequence)
        self.messages += 1

    def record(self, key: str, payload: bytes, log_time_ns: int | None = None, *,
               sim_time_s: float | None = None) -> None:
        """Record one bus sample (its key expression and payload). For a truth whose sim time the
        caller already decoded, `sim_time_s` spares parsing it again when no scene is due."""
        log_time_ns = time.time_ns() if log_time_ns is None else log_time_ns
        route = self._routes.get(key)
        with self._lock:
            if self.closed:
                return
            if route is None:
                route = _route(self._topics, key)
                if len(self._routes) < _MAX_ROUTES:
                    self._routes[key] = route
            if route.mavlink:
                self._record_mavlink(route.channel, payload, log_time_ns)
            elif route.schema_name != "raw":
                self._write(route.channel, route.schema_name, route.schema, payload, log_time_ns)
                if route.truth and (sim_time_s is None or self._scene_due(sim_time_s)):
                    self._record_scene(payload, log_time_ns)
            else:
                self._write(route.channel, "raw", route.schema, raw_json(payload), log_time_ns)

    def record_json(self, topic: str, schema_name: str, schema: dict, value: Any) -> None:
        """Record a value the ground station itself produced (events, summaries)."""
        with self._lock:
            if not self.closed:
                self._write(topic, schema_name, schema, ground_json(value), time.time_ns())

    def _record_mavlink(self, topic: str, payload: bytes, log_time_ns: int) -> None:
        if self._codec is None:
            return
        messages = self._codec.decode(payload)  # every frame that parses, forged or not: the log shows what came
        if not messages:
            return
        link = self._link_checks.get(topic)
        if link is None:
            link = LinkCheck(self._signing_key)
            if len(self._link_checks) < _MAX_ROUTES:
                self._link_checks[topic] = link
        for message in messages:
            frame = bytes(message._msgbuf)
            name = message.get_type()
            record = mavlink_record(message, bool(frame[2] & 0x01), link.check(frame))
            self._write(f"{topic}/{name}", f"mavlink.{name}", mavlink_schema(message), mavlink_json(record),
                        log_time_ns)

    def _scene_due(self, time_s: float) -> bool:
        last = self._last_scene_s
        # (The 1e-6 absorbs float steps: 0.1 s of 0.02 s frames must count as 0.1 s.)
        return last is None or not last <= time_s < last + self._scene_period_s - 1e-6

    def _record_scene(self, payload: bytes, log_time_ns: int) -> None:
        """The truth for Foxglove, at most every `scene_period` of sim time (and on a clock reset)."""
        try:
            truth = orjson.loads(payload)
            time_s = float(truth["time_s"])
            if not self._scene_due(time_s):
                return
            self._last_scene_s = time_s
            scene = orjson.dumps(foxglove_scene(truth, self.scene, log_time_ns))
            transforms = [orjson.dumps(t) for t in foxglove_transforms(truth, self.scene, log_time_ns)]
        except (orjson.JSONDecodeError, KeyError, TypeError, ValueError, IndexError):
            self.scene_errors += 1  # a picture is not worth losing the recording over
            return
        self._write(SCENE_TOPIC, "foxglove.SceneUpdate", SCENE_UPDATE_SCHEMA, scene, log_time_ns)
        for transform in transforms:
            self._write(TRANSFORM_TOPIC, "foxglove.FrameTransform", FRAME_TRANSFORM_SCHEMA, transform, log_time_ns)

    def close(self) -> None:
        """Finish the output (for a file, the summary and index sections a seeking reader needs)."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._output.close()


RAW_SCHEMA = {"title": "raw", "type": "object", "description": (
    "a payload of a key that carries no craterhaul message: the JSON object itself, or {\"hex\": its bytes}")}


def raw_json(payload: bytes) -> bytes:
    """A raw payload as a JSON object: itself if it is one, else its bytes in hex (so the channel's schema holds)."""
    if payload[:1] == b"{":
        try:
            if isinstance(orjson.loads(payload), dict):
                return payload
        except orjson.JSONDecodeError:
            pass
    return orjson.dumps({"hex": payload.hex()})


def ground_json(value: Any) -> bytes:
    """A value of the ground's own (events, the summary) as valid JSON: NaN and infinities become null, where
    json.dumps would write NaN, which no JSON reader takes."""
    return orjson.dumps(value, default=_jsonable, option=orjson.OPT_NON_STR_KEYS | orjson.OPT_SERIALIZE_NUMPY)


def _jsonable(value: Any) -> Any:
    if isinstance(value, bytes | bytearray):
        return value.hex()
    return str(value)
