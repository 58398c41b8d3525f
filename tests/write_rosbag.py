"""Write a quadtcn ``Flight`` into ROS bags for the rosbag reader's tests.

Each topic has its own rate and small jitter around it, as a recorder sees them::

    /mocap/pose   geometry_msgs/PoseStamped     120 Hz   attitude, position
    /odom         nav_msgs/Odometry              50 Hz   pose; twist in the body frame
    /twist        geometry_msgs/TwistStamped     50 Hz   velocity in the world frame
    /imu          sensor_msgs/Imu               250 Hz   orientation, angular velocity
    /motors       ``commands`` type             100 Hz   u1..u4 in the output slots ``motors``
    /tf           tf2_msgs/TFMessage             60 Hz   map -> base_link (the pose), base_link -> camera

Header stamps are ``EPOCH`` + the flight's time; the bag's record (log) time is the stamp plus
``latency``. ``world="ned"`` writes positions, velocities and quaternions in NED / FRD.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from quadtcn.data.flight import Flight
from quadtcn.data.streams import from_ned_frd, quaternion_from_euler

EPOCH = 1_700_000_000  # s: header stamps look like wall-clock times
FLOAT32_ARRAY = "std_msgs/msg/Float32MultiArray"
PX4_MOTORS = "px4_msgs/msg/ActuatorMotors"
MAVROS_CONTROL = "mavros_msgs/msg/ActuatorControl"
TF = "tf2_msgs/msg/TFMessage"
# Definitions of the commands types rosbags does not know, as their packages ship them (abridged).
CUSTOM = {
    PX4_MOTORS: "uint64 timestamp\nuint64 timestamp_sample\nuint16 reversible_flags\n"
                "uint8 NUM_CONTROLS = 12\nfloat32[12] control\n",
    MAVROS_CONTROL: "std_msgs/Header header\nuint8 group_mix\nfloat32[8] controls\n",
}
# commands type -> (field holding the outputs, number of outputs; 0: as many as needed)
OUTPUTS = {FLOAT32_ARRAY: ("data", 0), PX4_MOTORS: ("control", 12), MAVROS_CONTROL: ("controls", 8)}
RATES = {"/mocap/pose": 120.0, "/odom": 50.0, "/twist": 50.0, "/imu": 250.0, "/motors": 100.0, "/tf": 60.0}
TOPICS = {"/mocap/pose": "geometry_msgs/msg/PoseStamped", "/odom": "nav_msgs/msg/Odometry",
          "/twist": "geometry_msgs/msg/TwistStamped", "/imu": "sensor_msgs/msg/Imu", "/tf": TF}
STREAMS = {"attitude": "/mocap/pose", "position": "/mocap/pose", "velocity": "/odom", "body_rate": "/imu",
           "commands": "/motors"}


def stream_map_toml(streams=None, *, world="enu", clock="header", motors=(0, 1, 2, 3)) -> str:
    """The stream-map TOML text for these bags (``STREAMS`` updated by ``streams``)."""
    lines = ["[streams]"] + [f'{c} = "{t}"' for c, t in {**STREAMS, **(streams or {})}.items()]
    lines += ["[frames]", f'world = "{world}"', "[commands]", "range = [0, 1]", f"motors = {list(motors)}",
              "[time]", f'clock = "{clock}"']
    return "\n".join(lines) + "\n"


def sample(flight: Flight, t: np.ndarray) -> dict[str, np.ndarray]:
    """The flight at times ``t`` [N] s: quat [N, 4] x y z w (slerp), pos, vel, body_rate [N, 3]
    (linear), u [N, 4] (held), in quadtcn frames."""
    from scipy.spatial.transform import Rotation, Slerp

    quat = Slerp(flight.t, Rotation.from_quat(quaternion_from_euler(flight.euler)))(t).as_quat()
    def linear(x):
        return np.stack([np.interp(t, flight.t, column) for column in x.T], axis=1)
    held = flight.u[np.clip(np.searchsorted(flight.t, t, side="right") - 1, 0, len(flight) - 1)]
    return {"quat": quat, "pos": linear(flight.pos), "vel": linear(flight.vel),
            "body_rate": linear(flight.body_rate), "u": held}


def write_bag(flight: Flight, path, *, storage: str = "sqlite3", commands: str = FLOAT32_ARRAY,
              world: str = "enu", motors=(0, 1, 2, 3), omit=(), latency: float = 0.0, jitter: float = 0.1,
              backwards: str | None = None, truncate: float | None = None, definitions: bool = True,
              seed: int = 0) -> Path:
    """Write ``flight`` to a bag at ``path`` and return what to read: the bag folder (storage
    ``sqlite3`` or ``mcap``) or the ``.bag`` file (``ros1``).

    commands: the motor topic's type (``OUTPUTS``); motors: the output slots of u1..u4.
    omit: topics left out. latency: s from stamp to record time. jitter: stamp noise, a fraction of
    each topic's step. backwards: a topic whose header clock steps back once, halfway. truncate:
    the fraction of the storage file kept. definitions: False deletes the message definitions
    from a sqlite3 bag (as in bags recorded before ROS 2 Iron).
    """
    path = Path(path)
    store = _typestore(storage == "ros1")
    rng = np.random.default_rng(seed)
    records = []
    for topic, rate in RATES.items():
        if topic in omit:
            continue
        t = flight.t[0] + (np.arange(int((flight.t[-1] - flight.t[0]) * rate)) + 0.5) / rate
        t = t + rng.uniform(-jitter, jitter, t.shape) / rate
        values = _frames(_outputs(sample(flight, t), commands, motors), world)
        stamps = np.round(t * 1e9).astype(np.int64) + EPOCH * 10**9
        record = stamps + int(round(latency * 1e9))
        if topic == backwards:
            stamps[len(stamps) // 2] = stamps[len(stamps) // 2 - 2]
        typename = TOPICS.get(topic, commands)
        for k in range(len(t)):
            message = _build(store, typename, _message(typename, values, k, int(stamps[k])))
            records.append((int(record[k]), topic, typename, message))
    records.sort(key=lambda r: r[0])
    storage_file = (_write_ros1 if storage == "ros1" else _write_ros2)(path, store, records, storage)
    if not definitions:
        import sqlite3

        with sqlite3.connect(storage_file) as db:
            db.execute("DELETE FROM message_definitions")
    if truncate is not None:
        data = storage_file.read_bytes()
        storage_file.write_bytes(data[:int(len(data) * truncate)])
    return path


def _typestore(ros1: bool):
    """rosbags' built-in types with the ``CUSTOM`` ones added."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.LATEST)
    for name, text in {**CUSTOM, TF: "geometry_msgs/TransformStamped[] transforms\n"}.items():
        if name not in store.fielddefs:  # rosbags' ROS 1 store has no tf2_msgs
            store.register(get_types_from_msg(text, name))
    return store


def _outputs(values: dict, commands: str, motors) -> dict:
    """``values`` with ``outputs`` [N, k]: u1..u4 in the slots ``motors``, NaN (unused) elsewhere."""
    count = OUTPUTS[commands][1] or max(motors) + 1
    outputs = np.full((len(values["u"]), count), np.nan)
    outputs[:, list(motors)] = values["u"]
    return {**values, "outputs": outputs}


def _frames(values: dict, world: str) -> dict:
    """``values`` with ``vel_body`` (the velocity in the body frame), all in ENU / FLU or NED / FRD."""
    from scipy.spatial.transform import Rotation

    vel_body = Rotation.from_quat(values["quat"]).inv().apply(values["vel"])
    values = {**values, "vel_body": vel_body}
    if world == "enu":
        return values
    # x y z w -> x -y -z w: the inverse of quaternion_from_ned_frd (the half turn is its own inverse)
    converted = {key: from_ned_frd(values[key]) for key in ("pos", "vel", "body_rate", "vel_body")}
    return {**values, **converted, "quat": values["quat"] * np.array([1.0, -1.0, -1.0, 1.0])}


def _message(typename: str, v: dict, k: int, stamp_ns: int) -> dict:
    """The fields of message ``k`` of a topic of ``typename`` (nested dicts, as ``_build`` takes)."""
    def xyz(key):
        return dict(zip("xyz", map(float, v[key][k])))
    quat = dict(zip("xyzw", map(float, v["quat"][k])))
    header = {"stamp": {"sec": stamp_ns // 10**9, "nanosec": stamp_ns % 10**9}, "frame_id": "map"}
    if typename == "geometry_msgs/msg/PoseStamped":
        return {"header": header, "pose": {"position": xyz("pos"), "orientation": quat}}
    if typename == "nav_msgs/msg/Odometry":
        return {"header": header, "child_frame_id": "base_link",
                "pose": {"pose": {"position": xyz("pos"), "orientation": quat}},
                "twist": {"twist": {"linear": xyz("vel_body"), "angular": xyz("body_rate")}}}
    if typename == "geometry_msgs/msg/TwistStamped":
        return {"header": header, "twist": {"linear": xyz("vel")}}
    if typename == "sensor_msgs/msg/Imu":
        return {"header": header, "orientation": quat, "angular_velocity": xyz("body_rate")}
    if typename == TF:  # a camera first, so the pose is not simply the first transform
        camera = {"translation": {"x": 0.1}, "rotation": {"w": 1.0}}
        return {"transforms": [{"header": {**header, "frame_id": "base_link"}, "child_frame_id": "camera",
                                "transform": camera},
                               {"header": header, "child_frame_id": "base_link",
                                "transform": {"translation": xyz("pos"), "rotation": quat}}]}
    fields = {OUTPUTS[typename][0]: v["outputs"][k].astype(np.float32)}
    if typename == PX4_MOTORS:
        fields["timestamp"] = (stamp_ns // 1000) % 10**12  # PX4 boot time, µs: its own clock
    if typename == MAVROS_CONTROL:
        fields["header"] = header
    return fields


def _build(store, typename: str, values: dict):
    """A message object of ``typename`` from nested ``values``; fields not given are zero / empty."""
    from rosbags.interfaces import Nodetype

    kwargs = {}
    for name, (node, spec) in store.fielddefs[typename][1]:
        given = values.get(name)
        if node == Nodetype.NAME:
            kwargs[name] = _build(store, spec, given or {})
        elif node == Nodetype.SEQUENCE and spec[0][0] == Nodetype.NAME:
            kwargs[name] = [_build(store, spec[0][1], item) for item in given or []]
        elif given is not None:
            kwargs[name] = given
        elif node == Nodetype.BASE:
            kwargs[name] = "" if spec[0] == "string" else False if spec[0] == "bool" else 0
        elif spec[0][0] == Nodetype.BASE and spec[0][1][0] != "string":
            dtype = np.uint8 if spec[0][1][0] in ("bool", "byte", "char", "octet") else np.dtype(spec[0][1][0])
            kwargs[name] = np.zeros(spec[1] if node == Nodetype.ARRAY else 0, dtype=dtype)
        else:
            kwargs[name] = []
    return store.types[typename](**kwargs)


def _write_ros2(path: Path, store, records, storage: str) -> Path:
    """A ROS 2 bag folder (version 9) of ``records`` (log ns, topic, type, message); its storage file."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        connections = {}
        for record, topic, typename, message in records:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, typename, typestore=store)
            writer.write(connections[topic], record, store.serialize_cdr(message, typename))
    return next(path.glob("*.mcap" if storage == "mcap" else "*.db3"))


def _write_ros1(path: Path, store, records, storage: str) -> Path:
    """A ROS 1 ``.bag`` of ``records`` (log ns, topic, type, message)."""
    from rosbags.rosbag1 import Writer

    with Writer(path) as writer:
        connections = {}
        for record, topic, typename, message in records:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, typename, typestore=store)
            writer.write(connections[topic], record, store.serialize_ros1(message, typename))
    return path
