"""PX4 ULog (``.ulg``) files to ``streams.Streams``, read with pyulog (``pip install 'quadtcn[ulog]'``).

The default map (``DEFAULT``) takes what every PX4 multicopter logs: attitude from
vehicle_attitude (q, body FRD to world NED, w x y z), position and velocity from
vehicle_local_position (x y z, vx vy vz: NED), body_rate from vehicle_angular_velocity (xyz: FRD),
commands from actuator_motors (control[i], normalised thrust whatever the ESC protocol: PWM, OneShot
or DShot), or where a log has none (PX4 before 1.13) from actuator_outputs (output[i], PWM us); i
from [commands] motors. A stream map may name
other topics; a channel is read from the fields its topic has, so older and newer layouts work:

    attitude   q[0..3]: vehicle_attitude, vehicle_odometry, vehicle_visual_odometry,
               vehicle_mocap_odometry (the odometry topics share one layout)
    position   x y z | position[0..2] (odometry since v1.14)
    velocity   vx vy vz | velocity[0..2]; odometry says its velocity_frame: NED or FRD (world frames
               with z down) or body FRD, turned to the world by the message's own q
    body_rate  xyz | angular_velocity | rollspeed pitchspeed yawspeed (old vehicle_attitude) | gyro_rad
    commands   output[i] (actuator_outputs, PWM) | control[i] (actuator_motors: normalised, NaN while
               disarmed; those samples are left out)

Instances: ``"actuator_outputs[1]"`` reads instance 1 (multi_id) of a topic logged more than once
(AUX outputs, a second IMU); a bare name reads instance 0. ``found`` names instances above 0 so.

Command range: a map whose range is the default's (one that gives none) gets the topic's own,
``TOPIC_RANGES``: actuator_outputs PWM [1000, 2000] (disarmed outputs sit at 900, below: idle ends
are trimmed, idle rows mid-log cut out); actuator_motors [0, 1]. DShot ESCs log actuator_outputs
0 .. 1999: give range = [1, 1999].

Clock: [time] clock = "header" (default) takes ``timestamp_sample`` where a topic has it, else
``timestamp``; "log" always ``timestamp`` (why: ``_times``). Validity: vehicle_local_position samples
it flags not valid (xy_valid, z_valid; v_xy_valid, v_z_valid) become NaN, which ``streams`` leaves out.
Damage: a file cut off or corrupted inside is a DataError naming the byte; ``skip_bad`` reads the
data before it, with a note. pyulog's own printing is kept off the output.
"""

from __future__ import annotations

import contextlib
import difflib
import functools
import io
import re
import struct
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DataError
from ..streams import CHANNELS, Stream, Streams, body_to_world, from_ned_frd, quaternion_from_ned_frd, rate_hz
from . import ULOG_MAGIC, require
from .streammap import StreamMap, resolve

DEFAULT = StreamMap(
    name="ulog default map",
    streams={"attitude": "vehicle_attitude", "position": "vehicle_local_position",
             "velocity": "vehicle_local_position", "body_rate": "vehicle_angular_velocity",
             "commands": "actuator_motors"},
    world="ned", command_range=(0.0, 1.0), trim_idle=True, clock="header")
# the default map's commands where a log has no actuator_motors
FALLBACK_COMMANDS = "actuator_outputs"
# commands topic -> its range where the map gives none (see the module docstring)
TOPIC_RANGES = {"actuator_outputs": (1000.0, 2000.0), "actuator_motors": (0.0, 1.0)}

# channel -> the field groups that can carry it, tried in order
_FIELDS = {
    "attitude": (("q[0]", "q[1]", "q[2]", "q[3]"),),
    "position": (("x", "y", "z"), ("position[0]", "position[1]", "position[2]")),
    "velocity": (("vx", "vy", "vz"), ("velocity[0]", "velocity[1]", "velocity[2]")),
    "body_rate": (("xyz[0]", "xyz[1]", "xyz[2]"), ("angular_velocity[0]", "angular_velocity[1]", "angular_velocity[2]"),
                  ("rollspeed", "pitchspeed", "yawspeed"), ("gyro_rad[0]", "gyro_rad[1]", "gyro_rad[2]")),
}
# validity flags of vehicle_local_position: a sample counts where all are true
_VALID = {"x": ("xy_valid", "z_valid"), "vx": ("v_xy_valid", "v_z_valid")}
# odometry velocity_frame codes for a world frame with z down (NED, or FRD with any heading) and for
# body FRD: before v1.14 (fields vx vy vz) and since (velocity[3])
_VELOCITY_FRAMES = {"vx": ((0, 1), 3), "velocity[0]": ((1, 2), 3)}
_TOPIC = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?$")
ULOG_HEADER = 16
# ULog message types; pyulog skips an unknown type as a newer kind of message unless it is bigger
# than this (then it is damage, as here)
_TYPES = frozenset(b"FDIMPQARSOLCB")
_MAX_UNKNOWN = 10000


def read(path, *, stream_map=None, skip_bad: bool = False) -> Streams:
    """The streams of one ULog file, in quadtcn's frames.

    stream_map: a ``StreamMap``, a map file, or None for ``DEFAULT``.
    skip_bad: read a truncated or corrupted file up to the damage (with a note) instead of raising.
    Raises DataError (one line naming the file): damage, a missing topic, instance or field;
    ConfigError: a topic name that is not one.
    """
    path = Path(path).expanduser()
    stream_map = resolve(stream_map, DEFAULT)
    log, notes = _load(path, skip_bad)
    where = str(path)
    channels = {}
    for channel in CHANNELS:
        if channel not in stream_map.streams:
            raise DataError(f"{where}: the stream map ({stream_map.name}) names no topic for {channel}")
        source = stream_map.streams[channel]
        if channel == "commands":
            source = _commands_source(log, source, notes, where)
            command_range = _command_range(stream_map, source)
        data = _topic(log, source, channel, stream_map, where)
        channels[channel], note = _READERS[channel](data, source, stream_map, where)
        if note:
            notes.append(f"{where}: {note}")
    return Streams(where, channels, command_range, stream_map.trim_idle, stream_map.max_gap_factor,
                   found=_found(log), notes=tuple(notes))


# ---------------------------------------------------------------- the file


def _load(path: Path, skip_bad: bool):
    """(pyulog ULog of the undamaged part of the file, notes)."""
    pyulog = require("pyulog", "ulog", path)
    try:
        blob = path.read_bytes()
    except OSError as error:
        raise DataError(f"{path}: cannot read ({error.strerror or error})") from None
    if not blob.startswith(ULOG_MAGIC):
        raise DataError(f"{path}: not a ULog file (it does not start with the ULog header)")
    notes = []
    damage = _damage(blob)
    if damage:
        offset, what = damage
        said = f"truncated or corrupted at byte {offset} of {len(blob)} ({what})"
        if not skip_bad:
            raise DataError(f"{path}: {said}; --skip-bad (skip_bad=True) reads the data before it")
        notes.append(f"{path}: {said}: read the data before it")
        blob = blob[:offset]
    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            log = pyulog.ULog(io.BytesIO(blob))
    except Exception as error:  # pyulog raises assorted errors on bad input: all a file problem here
        raise DataError(f"{path}: cannot read as a ULog file ({_one_line(error)})") from None
    if log.file_corruption:
        said = _one_line(out.getvalue() + err.getvalue()) or "damaged messages"
        if not skip_bad:
            raise DataError(f"{path}: corrupted inside: pyulog skipped damaged messages ({said}); "
                            "--skip-bad (skip_bad=True) reads the rest")
        notes.append(f"{path}: corrupted inside: pyulog skipped damaged messages ({said})")
    return log, notes


def _damage(blob: bytes) -> tuple[int, str] | None:
    """(byte offset, what) of the first break in the file's message framing, or None.

    pyulog stops quietly where a file is cut off (a log of a vehicle that lost power), so the
    framing is walked here: every message is a 3-byte header (size, type) and its payload. Data
    appended after a crash starts at offsets the flags message gives; a message the logger was
    writing there may cross one."""
    if len(blob) < ULOG_HEADER:
        return len(blob), "the 16-byte file header is cut off"
    starts, pos = _appended(blob), ULOG_HEADER
    header = struct.Struct("<HB").unpack_from
    while pos < len(blob):
        if pos + 3 > len(blob):
            return pos, "a message header cut off"
        size, kind = header(blob, pos)
        if size == 0 or kind == 0 or (kind not in _TYPES and size > _MAX_UNKNOWN):
            return pos, f"no ULog message there: type {kind}, {size} bytes"
        end = pos + 3 + size
        if end > len(blob):
            return pos, f"a {size}-byte message cut off after {len(blob) - pos - 3} bytes"
        later = [s for s in starts if pos < s < end]
        pos = later[0] if later else end
    return None


def _appended(blob: bytes) -> list[int]:
    """Offsets of appended data that the flags message (the first, at byte 16) announces, if any:
    its payload is 8 compat flags, 8 incompat flags (bit 0 of the first: data appended), 3 offsets."""
    payload = ULOG_HEADER + 3
    if len(blob) < payload + 40 or blob[payload - 1] != ord("B") or not blob[payload + 8] & 1:
        return []
    return [o for o in struct.unpack_from("<3Q", blob, payload + 16) if o]


def _one_line(error) -> str:
    text = " ".join(str(error).split())
    return text if len(text) <= 200 else text[:197] + "..."


def _found(log) -> tuple[tuple[str, int, float], ...]:
    """(topic, samples, rate Hz) of every topic with samples; instances above 0 as topic[i]."""
    found = []
    for data in log.data_list:
        t = data.data["timestamp"].astype(np.float64) * 1e-6
        name = f"{data.name}[{data.multi_id}]" if data.multi_id else data.name
        found.append((name, len(t), rate_hz(t)))
    return tuple(found)


def _topic(log, source: str, channel: str, stream_map: StreamMap, where: str):
    """The pyulog data of ``source`` ("name" or "name[instance]"), or a DataError naming what the file holds."""
    match = _TOPIC.match(source.strip())
    if not match:
        raise ConfigError(f"{stream_map.name}: [streams] {channel} = {source!r} is not a ULog topic "
                          "(a name, or name[instance])")
    name, instance = match[1], int(match[2] or 0)
    instances = sorted(d.multi_id for d in log.data_list if d.name == name)
    if not instances:
        names = sorted({d.name for d in log.data_list})
        close = difflib.get_close_matches(name, names, n=1)
        empty = " with samples (its format is there, no data)" if name in log.message_formats else ""
        hint = f"; did you mean {close[0]}?" if close else ""
        raise DataError(f"{where}: no topic {name}{empty} for {channel} (from the {stream_map.name}){hint}; "
                        f"topics in the file: {', '.join(names) or 'none'}")
    if instance not in instances:
        raise DataError(f"{where}: topic {name} has instance(s) {', '.join(map(str, instances))}, not {instance} "
                        f"({channel} = {source!r} in the {stream_map.name})")
    return log.get_dataset(name, instance)


def _commands_source(log, source: str, notes: list, where: str) -> str:
    """``source``, or ``FALLBACK_COMMANDS`` where it is the default's and the log does not have it."""
    if source != DEFAULT.streams["commands"] or any(d.name == source for d in log.data_list):
        return source
    notes.append(f"{where}: no {source} topic (PX4 before 1.13): commands from {FALLBACK_COMMANDS}, PWM")
    return FALLBACK_COMMANDS


def _command_range(stream_map: StreamMap, source: str) -> tuple[float, float]:
    if stream_map.command_range != DEFAULT.command_range:
        return stream_map.command_range
    match = _TOPIC.match(source.strip())
    return TOPIC_RANGES.get(match[1], stream_map.command_range) if match else stream_map.command_range


# ---------------------------------------------------------------- channels


def _times(data, stream_map: StreamMap) -> tuple[np.ndarray, str]:
    """[N] s on the log's clock, and the field they come from.

    ``timestamp_sample`` is when the measurement behind a message was taken, ``timestamp`` when the
    message was published, a varying few ms later (an estimator's output waits for its update). The
    sample times line the streams up with each other, so clock = "header" prefers them; a topic
    without them (actuator_outputs: a command takes effect when it is published) or that leaves
    them 0 takes ``timestamp``."""
    sample = data.data.get("timestamp_sample")
    field = "timestamp_sample" if stream_map.clock == "header" and sample is not None and (sample > 0).all() \
        else "timestamp"
    return data.data[field].astype(np.float64) * 1e-6, field


def _columns(data, names) -> np.ndarray:
    """[N, len(names)] float64 of the named fields."""
    return np.stack([data.data[n].astype(np.float64) for n in names], axis=1)


def _pick(data, source: str, channel: str, where: str) -> tuple[str, ...]:
    """The first of the channel's field groups that the topic holds."""
    for names in _FIELDS[channel]:
        if all(n in data.data for n in names):
            return names
    wanted = " or ".join(_names(names) for names in _FIELDS[channel])
    raise DataError(f"{where}: topic {source} has no {channel} fields ({wanted}); it holds {_field_list(data)}")


def _field_list(data, limit: int = 12) -> str:
    names = [n for n in data.data if n != "timestamp"]
    return ", ".join(names[:limit]) + (f" and {len(names) - limit} more" if len(names) > limit else "")


def _vectors(data, source, stream_map, where, channel) -> tuple[Stream, str | None]:
    """position or body_rate: [N, 3], NED / FRD turned to quadtcn's frames; invalid samples NaN."""
    names = _pick(data, source, channel, where)
    t, clock = _times(data, stream_map)
    values = _columns(data, names)
    if stream_map.world == "ned":
        values = from_ned_frd(values)
    name = f"{source} {_names(names)} @{clock}"
    flags = [f for f in _VALID.get(names[0], ()) if f in data.data]
    valid = np.logical_and.reduce([data.data[f] != 0 for f in flags]) if flags else np.ones(len(t), bool)
    if valid.all():
        return Stream(name, t, values), None
    # the stream's name says it, so that "0 usable samples" downstream says why
    said = f"{int((~valid).sum())} of {len(t)} flagged not valid: {' or '.join(flags)} false"
    return Stream(f"{name} ({said})", t, np.where(valid[:, None], values, np.nan)), f"{name}: left out {said}"


def _names(names) -> str:
    """'xyz[0..2]' for consecutive elements of one array field, else the names joined."""
    parts = [re.fullmatch(r"(.+)\[(\d+)\]", n) for n in names]
    if all(parts) and len({p[1] for p in parts}) == 1:
        index = [int(p[2]) for p in parts]
        consecutive = index == list(range(index[0], index[0] + len(index)))
        inside = f"{index[0]}..{index[-1]}" if consecutive else ",".join(map(str, index))
        return f"{parts[0][1]}[{inside}]"
    return " ".join(names)


def _attitude(data, source, stream_map, where) -> tuple[Stream, None]:
    """[N, 4] x y z w body-to-world quaternions (PX4's q is w x y z, FRD to NED)."""
    names = _pick(data, source, "attitude", where)
    t, clock = _times(data, stream_map)
    q = _columns(data, names)
    values = quaternion_from_ned_frd(q) if stream_map.world == "ned" else q[:, [1, 2, 3, 0]]
    return Stream(f"{source} q @{clock}", t, values), None


def _velocity(data, source, stream_map, where) -> tuple[Stream, str | None]:
    """[N, 3] world velocity; an odometry topic's body FRD samples turned by its own attitude."""
    stream, note = _vectors(data, source, stream_map, where, "velocity")
    names = _pick(data, source, "velocity", where)
    if "velocity_frame" not in data.data:
        if names[0] == "vx" and "q[0]" in data.data:  # odometry before v1.11: no frame given
            raise DataError(f"{where}: topic {source} has no velocity_frame field, so the frame of its velocity "
                            "is unknown; take velocity from vehicle_local_position")
        return stream, note
    world, body = _VELOCITY_FRAMES[names[0]]
    frame = data.data["velocity_frame"].astype(int)
    bad = ~np.isin(frame, world + (body,))
    if bad.any():
        raise DataError(f"{where}: topic {source} sample {int(np.argmax(bad))}: velocity_frame {frame[bad][0]} "
                        f"is neither a world frame ({', '.join(map(str, world))}) nor body FRD ({body})")
    values = stream.values.copy()
    inside = frame == body
    if inside.any():
        values[inside] = body_to_world(_attitude(data, source, stream_map, where)[0].values[inside], values[inside])
    return Stream(stream.name + (" (body FRD turned to the world)" if inside.any() else ""), stream.t, values), note


def _commands(data, source, stream_map, where) -> tuple[Stream, str | None]:
    """[N, 4] the outputs ``stream_map.motors`` picks, in vehicle units (NaN while disarmed)."""
    pattern = "output[{}]" if "output[0]" in data.data else "control[{}]" if "control[0]" in data.data else None
    if pattern is None:
        raise DataError(f"{where}: topic {source} has no motor command fields (output[i] of actuator_outputs, "
                        f"control[i] of actuator_motors); it holds {_field_list(data)}")
    names = [pattern.format(i) for i in stream_map.motors]
    missing = [n for n in names if n not in data.data]
    count = int(data.data["noutputs"].max()) if "noutputs" in data.data else None
    if missing or (count is not None and max(stream_map.motors) >= count):
        holds = f"{count} outputs (noutputs)" if count is not None and not missing else f"no field {missing[0]}"
        raise DataError(f"{where}: topic {source} has {holds}; the map's motors are {list(stream_map.motors)}")
    t, clock = _times(data, stream_map)
    values = _columns(data, names)
    off = ~np.isfinite(values).all(axis=1)
    note = f"left out {int(off.sum())} of {len(t)} {source} samples that are NaN (disarmed)" if off.any() else None
    return Stream(f"{source} {_names(names)} @{clock}", t, values), note


_READERS = {"attitude": _attitude, "position": functools.partial(_vectors, channel="position"),
            "velocity": _velocity, "body_rate": functools.partial(_vectors, channel="body_rate"),
            "commands": _commands}
