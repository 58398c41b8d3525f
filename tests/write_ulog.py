"""Real ULog files for the ULog reader's tests, written with pyulog's own writer (``ULog.write_ulog``).

``write_ulog(flight, path)`` logs a quadtcn flight as PX4 would: world NED, body FRD, quaternions
w x y z, commands as PWM (or normalised in actuator_motors), each topic at its own rate (``RATES``),
its samples taken at jittered times (``timestamp_sample``) and published ``LATENCY_US`` later
(``timestamp``). Options leave a topic out, add odometry topics, or damage the file.

pyulog's writer sorts every data message by ``timestamp`` before writing, so it cannot write a clock
that runs backwards: ``backwards`` patches the time stamps of one message in the written bytes.
Truncating and corrupting also act on the bytes (pyulog writes whole files only).
"""

import io
import struct

import numpy as np
from pyulog import ULog
from scipy.spatial.transform import Rotation, Slerp

from quadtcn.data.flight import Flight
from quadtcn.data.streams import quaternion_from_euler

BOOT_US = 20_000_000  # the flight's t = 0 on the log's clock (us since boot)
PWM = (1000.0, 2000.0)  # PWM of u = 0 and u = 1
DISARMED_PWM = 900.0
OUTPUTS = 8  # actuator_outputs noutputs: u1..u4 on outputs 0..3, the rest disarmed
RATES = {"vehicle_attitude": 250.0, "vehicle_local_position": 50.0, "vehicle_angular_velocity": 400.0,
         "actuator_outputs": 100.0, "actuator_motors": 100.0, "vehicle_odometry": 100.0,
         "vehicle_mocap_odometry": 50.0, "vehicle_visual_odometry": 30.0}
# Each topic starts this long after the flight (us), as in a real log. Commands start first: the
# resampled grid starts at the latest start, so it never meets a command's own time stamp.
START_US = {"actuator_outputs": 0, "actuator_motors": 0, "vehicle_angular_velocity": 900, "vehicle_attitude": 1300,
            "vehicle_odometry": 1900, "vehicle_local_position": 2700, "vehicle_mocap_odometry": 3100,
            "vehicle_visual_odometry": 3500}
LATENCY_US = 400  # timestamp - timestamp_sample
JITTER = 0.02  # a sample comes up to this fraction of its topic's step late
ODOMETRY = "uint64_t timestamp;uint64_t timestamp_sample;float[3] position;float[4] q;float[3] velocity;" \
           "float[3] angular_velocity;uint8_t pose_frame;uint8_t velocity_frame;"
FORMATS = {  # PX4 v1.14 layouts, the fields the reader uses (no padding)
    "vehicle_attitude": "uint64_t timestamp;uint64_t timestamp_sample;float[4] q;uint8_t quat_reset_counter;",
    "vehicle_local_position": "uint64_t timestamp;uint64_t timestamp_sample;bool xy_valid;bool z_valid;"
                              "bool v_xy_valid;bool v_z_valid;float x;float y;float z;float vx;float vy;float vz;",
    "vehicle_angular_velocity": "uint64_t timestamp;uint64_t timestamp_sample;float[3] xyz;",
    "actuator_outputs": "uint64_t timestamp;uint32_t noutputs;float[16] output;",
    "actuator_motors": "uint64_t timestamp;uint64_t timestamp_sample;uint16_t reversible_flags;float[12] control;",
    "vehicle_odometry": ODOMETRY, "vehicle_mocap_odometry": ODOMETRY, "vehicle_visual_odometry": ODOMETRY,
    "actuator_controls_0": "uint64_t timestamp;uint64_t timestamp_sample;float[8] control;",
    "sensor_combined": "uint64_t timestamp;float[3] gyro_rad;uint32_t gyro_integral_dt;",
}
# PX4 before v1.10: the estimator's body rates beside its attitude (no vehicle_angular_velocity)
V18_ATTITUDE = "uint64_t timestamp;float rollspeed;float pitchspeed;float yawspeed;float[4] q;"
DEFAULT_TOPICS = ("vehicle_attitude", "vehicle_local_position", "vehicle_angular_velocity")


def write_ulog(flight: Flight, path, *, omit=(), commands="actuator_outputs", instance=0, odometry=None,
               disarmed_s=0.0, truncate=None, corrupt=None, stray=None, backwards=None, seed=0):
    """Write ``flight`` as a PX4 log at ``path``; returns the path.

    commands: "actuator_outputs" (PWM) or "actuator_motors" (u itself), logged as ``instance``
        (instance 0 then holds AUX outputs at 1500).
    odometry: {topic: velocity_frame} odometry topics to add (1 NED, 3 body FRD).
    disarmed_s: the first and last seconds are disarmed (PWM 900, actuator_motors NaN).
    truncate / corrupt: cut the file off inside / zero the header of the message at this fraction of it.
    stray: the data message at this fraction of the file names a topic never subscribed (msg_id 999):
        whole framing, damage only pyulog sees.
    backwards: (topic, fraction): that topic's sample at ``fraction`` is stamped 3 steps early.
    """
    rng = np.random.default_rng(seed)
    topics = [t for t in DEFAULT_TOPICS + (commands,) + tuple(odometry or ()) if t not in omit]
    logged = []
    if commands in topics and instance:
        logged.append((commands, 0, _aux(flight, commands, rng)))
    for topic in topics:
        times = _times(flight, topic, rng)
        columns = _commands(flight, topic, times, disarmed_s) if topic == commands \
            else _state(flight, topic, times, (odometry or {}).get(topic, 1))
        logged.append((topic, instance if topic == commands else 0, columns))
    blob = write_topics(logged)
    if backwards:
        blob = _patch_clock(blob, [t for t, _, _ in logged].index(backwards[0]), *backwards)
    if truncate is not None:
        offset, size = _message_at(blob, truncate)
        blob = blob[:offset + 3 + max(1, size // 2)]
    if corrupt is not None:
        offset, _ = _message_at(blob, corrupt)
        blob = blob[:offset] + b"\0\0\0" + blob[offset + 3:]
    if stray is not None:
        offset, _ = _message_at(blob, stray)
        blob = blob[:offset + 3] + struct.pack("<H", 999) + blob[offset + 5:]
    with open(path, "wb") as handle:
        handle.write(blob)
    return path


def write_topics(topics, parameters=None, formats=None) -> bytes:
    """A whole ULog file of [(topic, instance, {field: [N] values})]; fields are flattened
    (``q[0]``), a field left out is 0, msg_id is the position in ``topics``.

    parameters: {name: int or float} logged as the initial parameters. formats: {topic: layout}
    replacing ``FORMATS`` (an older firmware's)."""
    layouts = {**FORMATS, **(formats or {})}
    log = ULog(None)
    log._file_version = 1
    log._start_timestamp = BOOT_US
    log._msg_info_dict, log._msg_info_dict_types = {"sys_name": "PX4"}, {"sys_name": "char[3]"}
    log._initial_parameters = dict(parameters or {})
    for msg_id, (topic, instance, columns) in enumerate(topics):
        if topic not in log._message_formats:
            log._message_formats[topic] = ULog.MessageFormat(f"{topic}:{layouts[topic]}".encode(), None)
        added = ULog._MessageAddLogged(struct.pack("<BH", instance, msg_id) + topic.encode(), None,
                                       log._message_formats)
        table = np.zeros(len(columns["timestamp"]), dtype=added.dtype)
        for field, values in columns.items():
            table[field] = values
        added.buffer = bytearray(table.tobytes())
        log._data_list.append(ULog.Data(added))
    out = io.BytesIO()
    log.write_ulog(out)
    return out.getvalue()


def steady(q_wxyz, velocity_ned, rate_frd, seconds=1.0, pwm=1500.0):
    """[(topic, 0, columns)] of a vehicle held in one PX4 state (q FRD to NED, w x y z; NED
    velocity; FRD body rate) for ``seconds``, at the default topics' rates."""
    out = []
    for topic in DEFAULT_TOPICS + ("actuator_outputs",):
        t = BOOT_US + START_US[topic] + np.arange(int(seconds * RATES[topic])) * (1e6 / RATES[topic])
        n, columns = len(t), _stamps(topic, t.astype(np.int64))
        fields = {"vehicle_attitude": ("q", q_wxyz), "vehicle_local_position": ("v", velocity_ned),
                  "vehicle_angular_velocity": ("xyz", rate_frd), "actuator_outputs": ("output", [pwm] * 4)}
        name, values = fields[topic]
        if name == "v":
            columns.update({f: np.full(n, x) for f, x in zip(("vx", "vy", "vz"), values)})
            columns.update({f: np.ones(n) for f in ("xy_valid", "z_valid", "v_xy_valid", "v_z_valid")})
        else:
            columns.update({f"{name}[{i}]": np.full(n, x) for i, x in enumerate(values)})
        if topic == "actuator_outputs":
            columns["noutputs"] = np.full(n, 4)
        out.append((topic, 0, columns))
    return out


def ned_quaternion(flight: Flight, seconds) -> np.ndarray:
    """[N, 4] the flight's attitude at ``seconds`` (flight clock) as PX4 logs it: FRD to NED, w x y z."""
    slerp = Slerp(flight.t, Rotation.from_quat(quaternion_from_euler(flight.euler)))
    rotations = slerp(np.clip(seconds, flight.t[0], flight.t[-1]))
    x, y, z, w = rotations.as_quat().T
    return np.stack([w, x, -y, -z], axis=1)  # inverse of streams.quaternion_from_ned_frd


# ---------------------------------------------------------------- topics of a flight


def _times(flight: Flight, topic: str, rng) -> np.ndarray:
    """[N] sample times (us since boot) of ``topic`` over the flight: its rate, late by up to JITTER steps."""
    step = 1e6 / RATES[topic]
    start, stop = BOOT_US + flight.t[0] * 1e6 + START_US[topic], BOOT_US + flight.t[-1] * 1e6
    t = start + np.arange(int((stop - start) // step) + 1) * step
    t = t + rng.uniform(0, JITTER * step, size=t.shape)
    return np.round(t[t <= stop]).astype(np.int64)


def _stamps(topic: str, times: np.ndarray) -> dict:
    if "timestamp_sample" in FORMATS[topic]:
        return {"timestamp": times + LATENCY_US, "timestamp_sample": times}
    return {"timestamp": times}


def _state(flight: Flight, topic: str, times: np.ndarray, velocity_frame: int) -> dict:
    """PX4 fields of a state topic at ``times`` (us): the flight interpolated, turned to NED / FRD."""
    seconds = (times - BOOT_US) * 1e-6
    ned = np.array([1.0, -1.0, -1.0])  # quadtcn (z up, FLU) <-> NED / FRD
    at = {name: np.stack([np.interp(seconds, flight.t, c) for c in getattr(flight, name).T], 1) * ned
          for name in ("pos", "vel", "body_rate")}
    q = ned_quaternion(flight, seconds)
    columns = _stamps(topic, times)
    if topic == "vehicle_attitude":
        columns.update(_array("q", q))
    elif topic == "vehicle_angular_velocity":
        columns.update(_array("xyz", at["body_rate"]))
    elif topic == "vehicle_local_position":
        columns.update(dict(zip(("x", "y", "z", "vx", "vy", "vz"), np.concatenate([at["pos"], at["vel"]], 1).T)))
        columns.update({f: np.ones(len(times)) for f in ("xy_valid", "z_valid", "v_xy_valid", "v_z_valid")})
    else:  # odometry
        velocity = at["vel"]
        if velocity_frame == 3:  # body FRD: the world velocity turned back by the attitude
            velocity = Rotation.from_quat(q[:, [1, 2, 3, 0]]).inv().apply(velocity)
        columns.update({**_array("position", at["pos"]), **_array("q", q), **_array("velocity", velocity),
                        **_array("angular_velocity", at["body_rate"]), "pose_frame": np.ones(len(times)),
                        "velocity_frame": np.full(len(times), velocity_frame)})
    return columns


def _commands(flight: Flight, topic: str, times: np.ndarray, disarmed_s: float) -> dict:
    """The command held at each of ``times`` (the flight's latest sample at or before it)."""
    seconds = (times - BOOT_US) * 1e-6
    u = flight.u[np.clip(np.searchsorted(flight.t, seconds + 1e-9, side="right") - 1, 0, len(flight) - 1)]
    off = (seconds < flight.t[0] + disarmed_s) | (seconds > flight.t[-1] - disarmed_s)
    columns = _stamps(topic, times)
    if topic == "actuator_motors":
        columns.update(_array("control", np.where(off[:, None], np.nan, u)))
        columns.update({f"control[{i}]": np.full(len(times), np.nan) for i in range(4, 12)})
        return columns
    pwm = np.where(off[:, None], DISARMED_PWM, PWM[0] + (PWM[1] - PWM[0]) * u)
    columns.update(_array("output", pwm))
    columns.update({f"output[{i}]": np.full(len(times), DISARMED_PWM) for i in range(4, OUTPUTS)})
    columns["noutputs"] = np.full(len(times), OUTPUTS)
    return columns


def _aux(flight: Flight, topic: str, rng) -> dict:
    """Instance 0 of a commands topic when the motors are instance 1: AUX outputs held at mid-range."""
    times = _times(flight, topic, rng)
    columns = _stamps(topic, times)
    field = "control" if topic == "actuator_motors" else "output"
    columns.update({f"{field}[{i}]": np.full(len(times), 1500.0 if field == "output" else 0.5) for i in range(OUTPUTS)})
    if field == "output":
        columns["noutputs"] = np.full(len(times), OUTPUTS)
    return columns


def _array(name: str, values: np.ndarray) -> dict:
    return {f"{name}[{i}]": column for i, column in enumerate(np.asarray(values).T)}


# ---------------------------------------------------------------- damage, on the written bytes


def _messages(blob: bytes):
    """(offset, payload size, type) of every message after the 16-byte file header."""
    pos = 16
    while pos + 3 <= len(blob):
        size, kind = struct.unpack_from("<HB", blob, pos)
        yield pos, size, kind
        pos += 3 + size


def _message_at(blob: bytes, fraction: float) -> tuple[int, int]:
    """(offset, size) of the data message that holds the byte at ``fraction`` of the file."""
    target = int(fraction * len(blob))
    return next((o, s) for o, s, k in _messages(blob) if k == ord("D") and o + 3 + s > target)


def _patch_clock(blob: bytes, msg_id: int, topic: str, fraction: float) -> bytes:
    """``blob`` with the data message of ``msg_id`` (``topic``) at ``fraction`` of its samples stamped
    3 samples early: timestamp, and timestamp_sample where the layout has it (its second field)."""
    mine = [o for o, s, k in _messages(blob) if k == ord("D") and struct.unpack_from("<H", blob, o + 3)[0] == msg_id]
    k = max(3, int(fraction * len(mine)))
    stamps = 2 if "timestamp_sample" in FORMATS[topic] else 1
    out = bytearray(blob)
    struct.pack_into(f"<{stamps}Q", out, mine[k] + 5, *struct.unpack_from(f"<{stamps}Q", blob, mine[k - 3] + 5))
    return bytes(out)
