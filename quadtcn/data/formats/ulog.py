"""PX4 ULog (``.ulg``) files to ``streams.Streams``, read with pyulog (``pip install 'quadtcn[ulog]'``).

The default map (``DEFAULT``) takes what every PX4 multicopter logs: vehicle_attitude (q, FRD to
NED, w x y z), vehicle_local_position (NED), vehicle_angular_velocity (FRD), actuator_motors
(normalised whatever the ESC protocol; motors i from [commands] motors). A map may name other
topics; a channel is read from the fields its topic has, so older and newer layouts work:

    attitude   q[0..3]: vehicle_attitude, vehicle_odometry, vehicle_visual_odometry,
               vehicle_mocap_odometry (the odometry topics share one layout)
    position   x y z | position[0..2] (odometry since v1.14)
    velocity   vx vy vz | velocity[0..2]; odometry says its velocity_frame: NED or FRD (world frames
               with z down) or body FRD, turned to the world by the message's own q
    body_rate  xyz | angular_velocity | rollspeed pitchspeed yawspeed (old vehicle_attitude) | gyro_rad
    commands   output[i] (actuator_outputs, PWM) | control[i] (actuator_motors: normalised, NaN while
               disarmed; those samples are left out)

Instances: ``"actuator_outputs[1]"`` reads instance 1 (multi_id) of a topic logged more than once
(AUX outputs, a second IMU); a bare name reads instance 0.

Versions (PX4 v1.8 to today): where the default's topic is missing, the first of ``SOURCES`` present
is taken, with a note: body_rate before v1.10 from vehicle_attitude's rollspeed.., else the gyro;
commands before v1.13 from actuator_outputs, of whose instances (MAIN, AUX ...) the one whose motor
outputs move, best with the thrust demand (``THRUST_SOURCES``), else 0; ``topic[i]`` in a map takes
instance i. A channel none of whose topics is logged (a bench log: no motors, no position) is left
out, with a note saying what was looked for; a topic the map names must be there.

Command range, where the map gives none: actuator_motors [0, 1]; actuator_outputs from its values
and parameters (``_output_range``): normalised, DShot [1, 1999], UAVCAN raw [UAVCAN_EC_MIN,
UAVCAN_EC_MAX], else PWM [PWM_MIN, PWM_MAX] (v1.13+ PWM_MAIN_MINn ...; else [1000, 2000]).

Clock: [time] clock = "header" (default) takes ``timestamp_sample`` where a topic has it, else
``timestamp``; "log" always ``timestamp`` (why: ``_times``). vehicle_local_position samples flagged
not valid (xy_valid, z_valid; v_xy_valid, v_z_valid) become NaN, which ``streams`` leaves out. A
last message cut off (logging stopped mid-write) is read up to, with a note; damage inside is a
DataError naming the byte, or with ``skip_bad`` the data before it is read. pyulog prints nothing.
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

from ...errors import ConfigError, DataError
from ..streams import CHANNELS, Stream, Streams, body_to_world, from_ned_frd, quaternion_from_ned_frd, rate_hz
from . import LACKING, ULOG_MAGIC, require
from .streammap import StreamMap, resolve

DEFAULT = StreamMap(
    name="ulog default map",
    streams={"attitude": "vehicle_attitude", "position": "vehicle_local_position",
             "velocity": "vehicle_local_position", "body_rate": "vehicle_angular_velocity",
             "commands": "actuator_motors"},
    world="ned", command_range=(0.0, 1.0), trim_idle=True, clock="header")
# the default map's commands where a log has no actuator_motors
FALLBACK_COMMANDS = "actuator_outputs"
# commands topic -> its range where the map gives none and the log says nothing (module docstring)
TOPIC_RANGES = {"actuator_outputs": (1000.0, 2000.0), "actuator_motors": (0.0, 1.0)}
# channel -> the topics the default map takes, best first, and the firmware that lacks the first
SOURCES = {"body_rate": (("vehicle_angular_velocity", "vehicle_attitude", "sensor_combined"), "PX4 before v1.10"),
           "commands": (("actuator_motors", FALLBACK_COMMANDS), "PX4 before 1.13")}
# (topic, field, sign) of the collective thrust demand, to find the motors' actuator_outputs
THRUST_SOURCES = (("actuator_controls_0", "control[3]", 1.0), ("vehicle_thrust_setpoint", "xyz[2]", -1.0),
                  ("vehicle_rates_setpoint", "thrust_body[2]", -1.0), ("vehicle_rates_setpoint", "thrust", 1.0))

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
# ULog message types; pyulog skips an unknown type (a newer kind) unless bigger than this: damage
_TYPES = frozenset(b"FDIMPQARSOLCB")
_MAX_UNKNOWN = 10000


def read(path, *, stream_map=None, skip_bad: bool = False) -> Streams:
    """The streams of one ULog file, in quadtcn's frames.

    stream_map: a ``StreamMap``, a map file, or None for ``DEFAULT``. skip_bad: read a corrupted
    file up to the damage (with a note) instead of raising. A channel with no topic is left out.
    Raises DataError (one line naming the file): damage, a topic, instance or field the map names
    missing; ConfigError: a topic name that is not one.
    """
    path = Path(path).expanduser()
    stream_map = resolve(stream_map, DEFAULT)
    log, notes = _load(path, skip_bad)
    where = str(path)
    channels, command_range = {}, stream_map.command_range
    for channel in CHANNELS:
        source = _source(log, channel, stream_map, notes, where)
        if source is None:
            continue
        if channel == "commands":
            source = _motor_instance_source(log, source, stream_map, notes, where)
        data = _topic(log, source, channel, stream_map, where)
        channels[channel], note = _READERS[channel](data, source, stream_map, where)
        if note:
            notes.append(f"{where}: {note}")
        if channel == "commands":
            command_range, said = _command_range(log, stream_map, source, channels[channel].values)
            if said:
                notes.append(f"{where}: {source} {said}")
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
        offset, what, last = damage
        said = f"truncated or corrupted at byte {offset} of {len(blob)} ({what})"
        if last:
            said = f"the last message is cut off ({what}; logging stopped mid-write)"
        elif not skip_bad:
            raise DataError(f"{path}: {said}; --skip-bad (skip_bad=True) reads the data before it")
        notes.append(f"{path}: {said}: read the {offset} bytes before it")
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


def _damage(blob: bytes) -> tuple[int, str, bool] | None:
    """(byte offset, what, only the last message cut off?) of the first break in the framing (3-byte
    header: size, type; the payload), or None: pyulog stops quietly where a file is cut off. A last
    message of a known type (a data message: its topic's size) is cut off, not damaged. Data appended
    after a crash starts at offsets the flags message gives; a message may cross one."""
    if len(blob) < ULOG_HEADER:
        return len(blob), "the 16-byte file header is cut off", False
    starts, pos, sizes = _appended(blob), ULOG_HEADER, {}
    while pos < len(blob):
        if pos + 3 > len(blob):
            return pos, "a message header cut off", True
        size, kind = struct.unpack_from("<HB", blob, pos)
        if size == 0 or kind == 0 or (kind not in _TYPES and size > _MAX_UNKNOWN):
            return pos, f"no ULog message there: type {kind}, {size} bytes", False
        end, topic = pos + 3 + size, blob[pos + 3:pos + 5] if kind == ord("D") else None
        if end > len(blob):
            last = kind in _TYPES and (topic is None or len(topic) < 2 or sizes.get(topic) == size)
            return pos, f"a {size}-byte message cut off after {len(blob) - pos - 3} bytes", last
        sizes.setdefault(topic, size)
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
    return tuple((f"{d.name}[{d.multi_id}]" if d.multi_id else d.name, len(d.data["timestamp"]),
                  rate_hz(d.data["timestamp"].astype(np.float64) * 1e-6)) for d in log.data_list)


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


def _source(log, channel: str, stream_map: StreamMap, notes: list, where: str) -> str | None:
    """The channel's topic: the map's, or for the default's where it is missing the first of
    ``SOURCES`` the log has (with a note); None where none is (a note says what was looked for)."""
    source = stream_map.streams.get(channel)
    if source is None:
        notes.append(f"{where}: {LACKING[channel]}: the stream map ({stream_map.name}) names no topic for it")
        return None
    if source != DEFAULT.streams[channel]:
        return source
    present = {d.name: d for d in sorted(log.data_list, key=lambda d: -d.multi_id)}  # the lowest instance
    topics, older = SOURCES.get(channel, ((source,), None))
    for k, topic in enumerate(topics):
        fields = _fields(present[topic], channel) if topic in present and channel in _FIELDS else None
        if topic in present and (k == 0 or channel == "commands" or fields):
            if k:
                notes.append(f"{where}: no {source} topic ({older}): {channel} from {topic}"
                             + (f" {_names(fields)}" if fields else ""))
            return topic
    said = [f"{t}: no {channel} fields" if t in present else f"{t}: format only, no samples"
            for t in topics if t in present or t in log.message_formats]
    notes.append(f"{where}: {LACKING[channel]}: no topic {' or '.join(topics)} in the log"
                 + (f" ({'; '.join(said)})" if said else ""))
    return None


def _motor_instance_source(log, source: str, stream_map: StreamMap, notes: list, where: str) -> str:
    """``source``; a bare actuator_outputs logged more than once becomes the instance whose outputs
    ``motors`` drive the vehicle: those that move, of them the one that follows the thrust demand
    best; instance 0 where none moves (a note says which and why)."""
    outputs = sorted((d for d in log.data_list if d.name == FALLBACK_COMMANDS), key=lambda d: d.multi_id)
    if source.strip() != FALLBACK_COMMANDS or len(outputs) < 2:
        return source
    motors, thrust, scores = stream_map.motors, _thrust(log), []
    for data in outputs:
        names = [f"output[{m}]" for m in motors]
        if not all(n in data.data for n in names):
            continue
        values = _columns(data, names)
        moving = int((np.nanmax(values, axis=0) > np.nanmin(values, axis=0)).sum())
        follows = _correlation(data, values, thrust) if moving and thrust is not None else 0.0
        scores.append(((moving == len(motors), follows, moving, -data.multi_id), data.multi_id, follows))
    if not scores or not max(scores)[0][2]:
        instance, why = 0, "no instance's motor outputs move: instance 0, the MAIN outputs"
    else:
        _, instance, follows = max(scores)
        said = f", following the thrust demand ({thrust[2]}) with r = {follows:.2f}" if thrust is not None else ""
        why = f"its outputs {', '.join(map(str, motors))} move{said}"
    notes.append(f"{where}: {FALLBACK_COMMANDS} has instances {', '.join(str(d.multi_id) for d in outputs)}: "
                 f"the motors are instance {instance} ({why})")
    return f"{FALLBACK_COMMANDS}[{instance}]" if instance else FALLBACK_COMMANDS


def _thrust(log):
    """(t s, [N] collective thrust demand, its name) from the first of ``THRUST_SOURCES`` that moves, or None."""
    for topic, field, sign in THRUST_SOURCES:
        data = next((d for d in log.data_list if d.name == topic and d.multi_id == 0 and field in d.data), None)
        if data is not None and np.ptp(data.data[field]) > 0:
            return data.data["timestamp"] * 1e-6, sign * data.data[field].astype(np.float64), f"{topic} {field}"
    return None


def _correlation(data, values: np.ndarray, thrust) -> float:
    """Pearson r between the outputs' mean and the thrust demand at the outputs' times."""
    mean, at = np.nanmean(values, axis=1), np.interp(data.data["timestamp"] * 1e-6, *thrust[:2])
    ok = np.isfinite(mean)
    if ok.sum() < 3 or np.ptp(mean[ok]) == 0 or np.ptp(at[ok]) == 0:
        return 0.0
    return float(np.corrcoef(mean[ok], at[ok])[0, 1])


def _command_range(log, stream_map: StreamMap, source: str, values: np.ndarray):
    """(range, note or None): the map's where it gives one, else the topic's (module docstring)."""
    if stream_map.command_range != DEFAULT.command_range:
        return stream_map.command_range, None
    match = _TOPIC.match(source.strip())
    if not match or match[1] != FALLBACK_COMMANDS:
        return (TOPIC_RANGES.get(match[1], stream_map.command_range) if match else stream_map.command_range), None
    return _output_range(log.initial_parameters, values, int(match[2] or 0), stream_map.motors)


def _output_range(params: dict, values: np.ndarray, instance: int, motors) -> tuple[tuple[float, float], str]:
    """(range, what it is) of actuator_outputs ``values`` [N, 4] from their size and the parameters."""
    finite = values[np.isfinite(values)]
    top = float(finite.max()) if finite.size else 0.0
    if finite.size and top <= 1.0 + 1e-6 and finite.min() >= -1.0 - 1e-6:
        low = -1.0 if finite.min() < -1e-6 else 0.0
        return (low, 1.0), f"outputs within [{low:g}, 1]: normalised, range [{low:g}, 1]"
    timers = [v for k, v in params.items() if k.startswith(("PWM_MAIN_TIM", "PWM_AUX_TIM"))]  # v1.13+: < 0 DShot
    if (params.get("DSHOT_CONFIG", 0) > 0 or any(v < 0 for v in timers)) and top <= 1999:
        return (1.0, 1999.0), "DShot (DSHOT_CONFIG or a DShot timer): range [1, 1999]"
    if params.get("UAVCAN_ENABLE", 0) >= 3 and top > 2100:
        low, high = float(params.get("UAVCAN_EC_MIN", 1)), float(params.get("UAVCAN_EC_MAX", 8191))
        return (low, high), f"UAVCAN ESC raw (UAVCAN_ENABLE {params['UAVCAN_ENABLE']}): range [{low:g}, {high:g}]"
    # v1.13+: a pair per output; before: one pair per bank
    bank, single = ("MAIN", ("PWM_MIN", "PWM_MAX")) if instance == 0 else ("AUX", ("PWM_AUX_MIN", "PWM_AUX_MAX"))
    for lows, highs in (([f"PWM_{bank}_MIN{m + 1}" for m in motors], [f"PWM_{bank}_MAX{m + 1}" for m in motors]),
                        ([single[0]], [single[1]])):
        if all(n in params for n in lows + highs):
            low, high = min(params[n] for n in lows), max(params[n] for n in highs)
            if 0 < low < high <= 2500:  # v1.13+ leaves unused outputs at -1
                return (float(low), float(high)), f"PWM: range [{low:g}, {high:g}] from {lows[0]}, {highs[0]}"
    low, high = TOPIC_RANGES[FALLBACK_COMMANDS]
    return (low, high), f"PWM: range [{low:g}, {high:g}] (no PWM_MIN, PWM_MAX in the log that fit)"


# ---------------------------------------------------------------- channels


def _times(data, stream_map: StreamMap) -> tuple[np.ndarray, str]:
    """[N] s on the log's clock, and the field they come from. ``timestamp_sample`` (when the
    measurement was taken; ``timestamp``, a varying few ms later, when it was published) lines the
    streams up, so clock = "header" prefers it; a topic without it (actuator_outputs: a command acts
    when published) or that leaves it 0 takes ``timestamp``."""
    sample = data.data.get("timestamp_sample")
    field = "timestamp_sample" if stream_map.clock == "header" and sample is not None and (sample > 0).all() \
        else "timestamp"
    return data.data[field].astype(np.float64) * 1e-6, field


def _columns(data, names) -> np.ndarray:
    """[N, len(names)] float64 of the named fields."""
    return np.stack([data.data[n].astype(np.float64) for n in names], axis=1)


def _pick(data, source: str, channel: str, where: str) -> tuple[str, ...]:
    """The first of the channel's field groups that the topic holds."""
    names = _fields(data, channel)
    if names:
        return names
    wanted = " or ".join(_names(names) for names in _FIELDS[channel])
    raise DataError(f"{where}: topic {source} has no {channel} fields ({wanted}); it holds {_field_list(data)}")


def _fields(data, channel: str) -> tuple[str, ...] | None:
    return next((names for names in _FIELDS[channel] if all(n in data.data for n in names)), None)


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
    values, inside = stream.values.copy(), frame == body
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
    (t, clock), values = _times(data, stream_map), _columns(data, names)
    off = ~np.isfinite(values).all(axis=1)
    note = f"left out {int(off.sum())} of {len(t)} {source} samples that are NaN (disarmed)" if off.any() else None
    return Stream(f"{source} {_names(names)} @{clock}", t, values), note


_READERS = {"attitude": _attitude, "position": functools.partial(_vectors, channel="position"),
            "velocity": _velocity, "body_rate": functools.partial(_vectors, channel="body_rate"),
            "commands": _commands}
