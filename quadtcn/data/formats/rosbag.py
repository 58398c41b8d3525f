"""ROS bags: ROS 2 bag folders (``metadata.yaml``; sqlite3 or MCAP storage), bare ``.db3`` and
``.mcap`` storage files (a recording killed before it wrote ``metadata.yaml``), ROS 1 ``.bag``
(rosbags: ``pip install 'quadtcn[rosbag]'``).

A bag has no standard topic names, so a stream map (``--topics FILE``, see ``streammap``) names
the topic of every channel. What each message type gives (ROS REP 103: world ENU, body FLU):

    geometry_msgs/PoseStamped, PoseWithCovarianceStamped, TransformStamped    attitude, position
    tf2_msgs/TFMessage ("/tf:CHILD": the transforms whose child_frame_id is CHILD)    the same
    nav_msgs/Odometry    attitude, position, velocity (its twist is in child_frame_id, the body:
                         rotated to world by the pose's orientation), body_rate (twist angular)
    geometry_msgs/TwistStamped    velocity (in the header's frame: world)
    sensor_msgs/Imu    attitude (orientation), body_rate (angular_velocity)
    px4_msgs ActuatorMotors (control), ActuatorOutputs (output), mavros_msgs ActuatorControl
    (controls), RCOut (channels), std_msgs Float32/Float64MultiArray (data)    commands: the
    outputs ``motors`` of the map become u1..u4

Time: ``clock = "header"`` takes header.stamp (a type without a header needs ``clock = "log"``,
the time the bag recorded each message). Types rosbags does not know (px4_msgs, mavros_msgs) are
decoded from the definitions MCAP and ROS 1 bags (and ROS 2 sqlite bags since Iron) carry.
A bag cut short is read, with ``skip_bad``, up to where it stops (MCAP and sqlite3 storage).
"""

from __future__ import annotations

import dataclasses
import re
from operator import attrgetter
from pathlib import Path
from typing import Callable

import numpy as np

from ...errors import DataError
from ..streams import CHANNELS, Stream, Streams, body_to_world, from_ned_frd, quaternion_from_ned_frd, rate_hz
from . import bagsalvage, require
from .streammap import StreamMap, resolve

DEFAULT = StreamMap("rosbag (no default topics)", {})
EXAMPLE = ('[streams] attitude = "/mocap/pose", position = "/mocap/pose", velocity = "/odom", '
           'body_rate = "/imu", commands = "/motors"')
ODOMETRY = "nav_msgs/Odometry"


@dataclasses.dataclass
class _Bag:
    """An open bag: ``messages(connections)`` yields (connection, log ns, raw) in log-time order."""

    connections: list
    messages: Callable
    ros1: bool
    span_s: float
    close: Callable = lambda: None
    notes: list = dataclasses.field(default_factory=list)


# type -> channel -> its field (attitude: a quaternion x y z w; commands: outputs; the rest x y z)
TAKES = {
    "geometry_msgs/PoseStamped": {"attitude": "pose.orientation", "position": "pose.position"},
    "geometry_msgs/PoseWithCovarianceStamped": {"attitude": "pose.pose.orientation", "position": "pose.pose.position"},
    "geometry_msgs/TransformStamped": {"attitude": "transform.rotation", "position": "transform.translation"},
    "tf2_msgs/TFMessage": {"attitude": "transform.rotation", "position": "transform.translation"},
    ODOMETRY: {"attitude": "pose.pose.orientation", "position": "pose.pose.position", "velocity": "twist.twist.linear",
               "body_rate": "twist.twist.angular"},
    "geometry_msgs/TwistStamped": {"velocity": "twist.linear"},
    "sensor_msgs/Imu": {"attitude": "orientation", "body_rate": "angular_velocity"},
    "px4_msgs/ActuatorMotors": {"commands": "control"},
    "px4_msgs/ActuatorOutputs": {"commands": "output"},
    "mavros_msgs/ActuatorControl": {"commands": "controls"},
    "mavros_msgs/RCOut": {"commands": "channels"},
    "std_msgs/Float32MultiArray": {"commands": "data"},
    "std_msgs/Float64MultiArray": {"commands": "data"},
}


def read(path, *, stream_map=None, skip_bad: bool = False) -> Streams:
    """The streams of the bag at ``path`` (folder, ``.db3``, ``.mcap`` or ``.bag``), in quadtcn's
    frames; ``stream_map``: a map file or ``StreamMap`` naming the topics (required).

    Raises DataError (one line, naming the file): a channel without a topic, a topic not in the bag
    or of a type that cannot give its channel, a type that cannot be decoded, a missing header
    stamp, a bag cut short or damaged (with ``skip_bad``: a note, and what comes before it).
    """
    path = Path(path)
    smap = resolve(stream_map, DEFAULT)
    sources = _sources(smap, path)
    bag = _open(path, skip_bad, {topic for topic, _ in sources.values()})
    try:
        topics = _topics(bag)
        store = _check(bag, sources, topics, path)
        times, rows, logged = _collect(bag, store, sources, topics, smap, path, skip_bad)
    finally:
        bag.close()
    channels = {c: _stream(c, sources[c], topics[sources[c][0]][0], times[c], rows[c], smap.world) for c in sources}
    found = tuple((f"{t} ({kind})", n, _rate(logged.get(t), n, bag.span_s)) for t, (kind, n) in sorted(topics.items()))
    return Streams(str(path), channels, smap.command_range, smap.trim_idle, smap.max_gap_factor, found,
                   tuple(bag.notes))


# ---------------------------------------------------------------- the map and the bag's topics


def _sources(smap: StreamMap, path: Path) -> dict[str, tuple[str, str | None]]:
    """channel -> (topic, child frame of a TFMessage or None); DataError for a missing channel."""
    missing = [c for c in CHANNELS if not smap.streams.get(c)]
    if missing:
        raise DataError(f"{path}: no topic for {', '.join(missing)} in the stream map ({smap.name}); a bag has no "
                        f"standard topic names: write a TOML file and pass it with --topics FILE, e.g. {EXAMPLE}")
    return {c: tuple(smap.streams[c].split(":", 1)) if ":" in smap.streams[c] else (smap.streams[c], None)
            for c in CHANNELS}


def _short(msgtype: str) -> str:
    """``geometry_msgs/msg/PoseStamped`` (ROS 2, rosbags) -> ``geometry_msgs/PoseStamped``."""
    return msgtype.replace("/msg/", "/")


def _topics(bag: _Bag) -> dict[str, tuple[str, int]]:
    """topic -> (type, messages) of every topic in the bag (types joined by | if several)."""
    topics: dict[str, tuple[set, int]] = {}
    for c in bag.connections:
        kinds, count = topics.get(c.topic, (set(), 0))
        topics[c.topic] = (kinds | {c.msgtype}, count + max(c.msgcount, 0))
    return {t: ("|".join(sorted(k)), n) for t, (k, n) in topics.items()}


def _check(bag: _Bag, sources: dict, topics: dict, path: Path):
    """The typestore that decodes the topics of ``sources``, after checking each can give its channel."""
    for channel, (topic, child) in sources.items():
        if topic not in topics:
            listed = ", ".join(f"{t} ({k})" for t, (k, _) in sorted(topics.items())) or "none"
            raise DataError(f"{path}: topic {topic} ({channel}) is not in the bag; topics found: {listed}")
        kind = _short(topics[topic][0])
        if channel not in TAKES.get(kind, {}):
            givers = ", ".join(t for t, takes in TAKES.items() if channel in takes)
            gives = ", ".join(TAKES.get(kind, {})) or "nothing quadtcn reads"
            raise DataError(f"{path}: topic {topic} is {kind}, which gives no {channel} (it gives {gives}); "
                            f"{channel} comes from {givers}")
        if kind == "tf2_msgs/TFMessage" and child is None:
            raise DataError(f"{path}: topic {topic} is {kind}: name the frame in the stream map, e.g. "
                            f'{channel} = "{topic}:base_link" (the transforms whose child_frame_id is base_link)')
    wanted = {topic for topic, _ in sources.values()}
    store = _typestore([c for c in bag.connections if c.topic in wanted], bag.ros1, path)
    undecodable = sorted({topics[topic][0] for topic in wanted} - set(store.fielddefs))
    if undecodable:
        raise DataError(f"{path}: cannot decode {undecodable[0]}: the bag holds no definition of it and rosbags does "
                        "not know it (ROS 2 sqlite bags before Iron store none; MCAP and ROS 1 bags do)")
    return store


def _typestore(connections: list, ros1: bool, path: Path):
    """The types the bag defines for ``connections``, on rosbags' own where one comes undefined."""
    from rosbags.interfaces import MessageDefinitionFormat as Format
    from rosbags.typesys import Stores, TypesysError, get_types_from_idl, get_types_from_msg, get_typestore

    types: dict = {}
    try:
        for c in connections:
            if c.msgdef.format == Format.MSG:
                types.update(get_types_from_msg(c.msgdef.data, c.msgtype))
            elif c.msgdef.format == Format.IDL:
                # ROS 2 joins several IDL files in one text, each after a "====\nIDL: name" line
                for part in re.split(r"^=+\nIDL: [^\n]*\n", c.msgdef.data, flags=re.M):
                    types.update(get_types_from_idl(part) if part.strip() else {})
        undefined = any(c.msgdef.format == Format.NONE for c in connections)
        store = get_typestore((Stores.ROS1_NOETIC if ros1 else Stores.LATEST) if undefined else Stores.EMPTY)
        store.register(types)
    except TypesysError as error:
        raise DataError(f"{path}: cannot use the bag's message definitions ({_why(error)})") from None
    return store


# ---------------------------------------------------------------- reading the messages


def _collect(bag: _Bag, store, sources: dict, topics: dict, smap: StreamMap, path: Path, skip_bad: bool):
    """channel -> times (s) and rows (one message's values, ``_values``); topic -> log times (s)."""
    times, rows = {c: [] for c in sources}, {c: [] for c in sources}
    logged: dict[str, list] = {}
    by_topic: dict[str, list] = {}
    for channel, (topic, child) in sources.items():
        by_topic.setdefault(topic, []).append((channel, child))
    deserialize = store.deserialize_ros1 if bag.ros1 else store.deserialize_cdr
    undecoded, frames = 0, set()
    for connection, log_ns, raw in _messages(bag, set(by_topic), path, skip_bad, logged):
        try:
            message = deserialize(raw, connection.msgtype)
        except Exception as error:  # a damaged message: struct, index, unicode or serde errors
            if not skip_bad:
                raise DataError(f"{path}: topic {connection.topic}: message {len(logged[connection.topic])} "
                                f"cannot be decoded ({_why(error)})") from None
            undecoded += 1
            continue
        tf = _short(connection.msgtype) == "tf2_msgs/TFMessage"
        for channel, child in by_topic[connection.topic]:
            part = next((t for t in message.transforms if t.child_frame_id == child), None) if tf else message
            if part is not None:
                rows[channel].append(_values(channel, part, connection, smap.motors, path))
                times[channel].append(_time(part, log_ns, smap.clock, connection, path))
            elif not rows[channel]:
                frames |= {t.child_frame_id for t in message.transforms}
    for channel, (topic, child) in sources.items():
        if child and not rows[channel]:
            raise DataError(f"{path}: topic {topic} has no transform to {child} (child frames: "
                            f"{', '.join(sorted(frames)) or 'none'})")
    if undecoded:
        bag.notes.append(f"{path}: {undecoded} damaged message(s) could not be decoded and were left out")
    return times, rows, logged


def _messages(bag: _Bag, topics: set, path: Path, skip_bad: bool, logged: dict):
    """(connection, log ns, raw) of ``topics`` in log-time order, their log times (s) into ``logged``;
    the bag's storage failing on the way (damage) ends them with a note, or a DataError."""
    messages = bag.messages([c for c in bag.connections if c.topic in topics])
    while True:
        try:
            connection, log_ns, raw = next(messages)
        except StopIteration:
            return
        except Exception as error:  # rosbags and its storage (apsw, zstd, lz4) raise many kinds for damage
            times = [t for log in logged.values() for t in (log[0], log[-1])] or [0.0]
            where = (f"after {sum(map(len, logged.values()))} messages of the mapped topics "
                     f"({max(times) - min(times):.3f} s)")
            if not skip_bad:
                raise DataError(f"{path}: the bag is damaged {where} ({_why(error)}); --skip-bad (skip_bad=True) reads what "
                                "comes before it") from None
            bag.notes.append(f"{path}: the bag is damaged {where} ({_why(error)}); read up to there")
            return
        logged.setdefault(connection.topic, []).append(log_ns * 1e-9)
        yield connection, log_ns, raw


def _values(channel: str, message, connection, motors: tuple, path: Path) -> tuple:
    """One row of ``channel`` from ``message``: x y z w, x y z, or the outputs ``motors`` in order;
    Odometry's velocity: its orientation, then the twist (in the body frame) to turn to world."""
    kind = _short(connection.msgtype)
    field = attrgetter(TAKES[kind][channel])(message)
    if channel == "attitude":
        return (field.x, field.y, field.z, field.w)
    if channel == "velocity" and kind == ODOMETRY:
        return _values("attitude", message, connection, motors, path) + (field.x, field.y, field.z)
    if channel != "commands":
        return (field.x, field.y, field.z)
    if len(field) <= max(motors):
        raise DataError(f"{path}: topic {connection.topic} has {len(field)} outputs; [commands] motors = "
                        f"{list(motors)} names output {max(motors)}")
    return tuple(float(field[i]) for i in motors)


def _time(message, log_ns: int, clock: str, connection, path: Path) -> float:
    """s: the message's header stamp (clock "header") or the bag's record time (clock "log")."""
    if clock == "log":
        return log_ns * 1e-9
    stamp = getattr(getattr(message, "header", None), "stamp", None)
    use_log = 'set [time] clock = "log" in the stream map to use the times the bag recorded'
    if stamp is None:
        raise DataError(f"{path}: topic {connection.topic} ({connection.msgtype}) has no header stamp; {use_log}")
    if stamp.sec == 0 and stamp.nanosec == 0:
        raise DataError(f"{path}: topic {connection.topic}: a header stamp is 0 (never set by its publisher); "
                        f"{use_log}")
    return stamp.sec + stamp.nanosec * 1e-9


def _stream(channel: str, source: tuple, msgtype: str, times: list, rows: list, world: str) -> Stream:
    """The channel's ``Stream`` in quadtcn's frames (z up, body FLU): [N] times, [N, k] values."""
    topic, child = source
    values = np.asarray(rows, dtype=np.float64).reshape(len(rows), -1) if rows else np.empty((0, CHANNELS[channel]))
    if channel == "velocity" and _short(msgtype) == ODOMETRY:
        values = body_to_world(values[:, :4], values[:, 4:])
    if channel == "attitude":  # an unset orientation (zeros: an Imu without one) is no sample
        values[np.linalg.norm(values, axis=1) == 0] = np.nan
    if world == "ned" and channel == "attitude":
        values = quaternion_from_ned_frd(values[:, [3, 0, 1, 2]])
    elif world == "ned" and channel != "commands":
        values = from_ned_frd(values)
    turned = " (body, turned to world)" if channel == "velocity" and _short(msgtype) == ODOMETRY else ""
    name = f"{topic}{':' + child if child else ''} {TAKES[_short(msgtype)][channel]}{turned}"
    return Stream(name, np.asarray(times, dtype=np.float64), values)


def _rate(log_times, count: int, span_s: float) -> float:
    """Hz: ``streams.rate_hz`` of a topic read, else its mean rate over the bag."""
    if log_times is not None and len(log_times) > 1:
        return rate_hz(log_times)
    return (count - 1) / span_s if count > 1 and span_s > 0 else float("nan")


def _why(error: BaseException) -> str:
    """The error on one line, led by its type where the text alone says little (a KeyError's key)."""
    text = " ".join(str(error).split())
    return text if text and not isinstance(error, LookupError) else f"{type(error).__name__} {text}".strip()


# ---------------------------------------------------------------- opening, and bags cut short


def _open(path: Path, skip_bad: bool, wanted: set) -> _Bag:
    """The bag at ``path``, open; with ``skip_bad`` the whole messages of one cut short (MCAP, sqlite3),
    those of the ``wanted`` topics with their data."""
    require("rosbags.highlevel", "rosbag", path)
    from rosbags.rosbag1 import Reader as Reader1
    from rosbags.rosbag2 import Reader as Reader2
    from rosbags.rosbag2.storage_mcap import McapReader
    from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader

    if not path.exists():
        raise DataError(f"{path}: not found")
    kind = Reader2 if path.is_dir() else {".bag": Reader1, ".mcap": McapReader}.get(path.suffix.lower(), Sqlite3Reader)
    try:
        reader = kind(path)
        reader.open()
    except Exception as error:  # rosbags and its storage (apsw, zstd, lz4, yaml) raise many kinds for damage
        hint = "; rosbag reindex rebuilds a ROS 1 bag's index" if kind is Reader1 else "; --skip-bad (skip_bad=True) reads what it can"
        if not skip_bad or kind is Reader1:
            raise DataError(f"{path}: cannot open the bag ({_why(error)}): it is cut short, damaged or in a layout "
                            f"rosbags does not read{hint}") from None
        connections, messages, span_s, note = bagsalvage.salvage(path, _why(error), wanted)
        return _Bag(connections, messages, False, span_s, notes=[note])
    span = reader.metadata if kind in (McapReader, Sqlite3Reader) else reader  # a storage file's is in its metadata
    start, end = span.start_time, span.end_time
    return _Bag(reader.connections, reader.messages, kind is Reader1, max(end - start, 0) * 1e-9, reader.close)
