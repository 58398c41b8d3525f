"""Stream maps: which stream of a flight-controller log or a bag becomes which quadtcn channel.

A small TOML file, like a column map (``quadtcn.data.columns``) but for logs of timestamped streams::

    format = "rosbag"              # optional: the formats it is for (a name or a list; default: all)
    [streams]                      # channel = topic (ROS), topic (ULog) or message (DataFlash)
    attitude = "/vicon/cf1/pose"   # PoseStamped, Odometry, TransformStamped, Imu orientation
    position = "/vicon/cf1/pose"
    velocity = "/odom"             # Odometry (twist, body frame) or TwistStamped (world frame)
    body_rate = "/imu"             # Imu angular_velocity, Odometry twist angular
    commands = "/motors"           # px4_msgs ActuatorMotors / ActuatorOutputs, mavros ActuatorControl,
                                   # RCOut, std_msgs Float32/Float64MultiArray
    [frames]
    world = "enu"                  # enu (z up, body FLU: ROS REP 103) | ned (body FRD: PX4, ArduPilot)
    [commands]
    range = [0, 1]                 # rows with a command outside it are cut out
    trim_idle = true               # drop leading / trailing rows whose commands are all <= range[0]
    motors = [0, 1, 2, 3]          # which outputs are u1 u2 u3 u4, in that order
    [time]
    clock = "header"               # header (the message's stamp) | log (when it was recorded)
    max_gap_factor = 2.5           # a step longer than this many median steps splits the flight

Every format has a built-in map (its ``DEFAULT``); a file given with ``--topics`` replaces the
entries it names and keeps the rest, in the logs of the formats it is for (a folder may mix them).
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Mapping

from ..columns import bool_field, choice_field, range_field
from ...errors import ConfigError
from ..streams import CHANNELS, GAP_FACTOR

# the log formats (``quadtcn.data.formats.FORMATS`` keys) a map may say it is for
FORMAT_NAMES = ("ulog", "dataflash", "rosbag", "crazyflie")
WORLDS = ("enu", "ned")
CLOCKS = ("header", "log")
_KEYS = {
    "streams": tuple(CHANNELS),
    "frames": ("world",),
    "commands": ("range", "trim_idle", "motors"),
    "time": ("clock", "max_gap_factor"),
}


@dataclasses.dataclass(frozen=True)
class StreamMap:
    """Where each channel comes from in a log, and how to read it.

    name: the map file or built-in name, for messages.
    streams: channel -> source (topic or message name).
    world: ``enu`` (z up; body x forward, y left) or ``ned`` (body x forward, y right, z down).
    command_range: (low, high) of valid commands.
    trim_idle: trim leading / trailing rows whose commands are all <= low.
    motors: output indices that become u1..u4.
    clock: ROS ``header`` stamps or ``log`` (record) times.
    max_gap_factor: gap threshold in median steps (``streams.GAP_FACTOR``).
    """

    name: str
    streams: Mapping[str, str]
    world: str = "enu"
    command_range: tuple[float, float] = (0.0, 1.0)
    trim_idle: bool = True
    motors: tuple[int, ...] = (0, 1, 2, 3)
    clock: str = "header"
    max_gap_factor: float = GAP_FACTOR
    formats: tuple[str, ...] = ()  # the log formats it is for (``quadtcn.data.formats.FORMATS``); () all


def read_stream_map(path, base: StreamMap) -> StreamMap:
    """``base`` with the entries of the TOML file at ``path`` replacing its own.

    Raises ConfigError: one line naming the file and the section or key at fault.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: stream map not found") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as error:
        raise ConfigError(f"{path}: cannot read as a TOML stream map ({error})") from None
    return from_dict(data, str(path), base)


def from_dict(data: Mapping, name: str, base: StreamMap) -> StreamMap:
    """``base`` updated by a parsed map (see the module docstring for the layout)."""
    for section, table in data.items():
        if section == "format":
            continue
        if section not in _KEYS:
            raise ConfigError(f"{name}: unknown section [{section}] (allowed: {', '.join(_KEYS)})")
        if not isinstance(table, dict):
            raise ConfigError(f"{name}: [{section}] must be a table")
        unknown = [key for key in table if key not in _KEYS[section]]
        if unknown:
            raise ConfigError(f"{name}: unknown key '{unknown[0]}' in [{section}] (allowed: {', '.join(_KEYS[section])})")
    streams = dict(base.streams)
    for channel, source in data.get("streams", {}).items():
        if not isinstance(source, str) or not source:
            raise ConfigError(f"{name}: [streams] {channel} must be a topic or message name, got {source!r}")
        streams[channel] = source
    frames, commands, time = data.get("frames", {}), data.get("commands", {}), data.get("time", {})
    return dataclasses.replace(
        base, name=name, streams=streams,
        world=choice_field(frames.get("world", base.world), WORLDS, name, "[frames] world"),
        command_range=range_field(commands.get("range", base.command_range), name, "[commands] range"),
        trim_idle=bool_field(commands.get("trim_idle", base.trim_idle), name, "[commands] trim_idle"),
        motors=_motors(commands.get("motors", base.motors), name),
        clock=choice_field(time.get("clock", base.clock), CLOCKS, name, "[time] clock"),
        max_gap_factor=_gap(time.get("max_gap_factor", base.max_gap_factor), name),
        formats=_formats(data.get("format", list(base.formats)), name),
    )


def applies(value, fmt: str) -> bool:
    """Whether a stream map (a ``StreamMap`` or a map file) is for logs of format ``fmt``."""
    if value is None:
        return False
    if not isinstance(value, StreamMap):
        value = read_stream_map(value, StreamMap(str(value), {}))
    return not value.formats or fmt in value.formats


def resolve(value, base: StreamMap) -> StreamMap:
    """``base`` for None, a ``StreamMap`` as it is, a path: ``read_stream_map(path, base)``."""
    if value is None:
        return base
    if isinstance(value, StreamMap):
        return value
    return read_stream_map(value, base)


def _motors(value, name: str) -> tuple[int, ...]:
    ok = isinstance(value, (list, tuple)) and len(value) == 4 and all(
        isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value)
    if not ok or len(set(value)) != 4:
        raise ConfigError(f"{name}: [commands] motors must be 4 different output indices >= 0, got {value!r}")
    return tuple(value)


def _formats(value, name: str) -> tuple[str, ...]:
    names = [value] if isinstance(value, str) else value
    if not isinstance(names, list) or any(n not in FORMAT_NAMES for n in names):
        raise ConfigError(f"{name}: format must be one or a list of {', '.join(FORMAT_NAMES)}, got {value!r}")
    return tuple(names)


def _gap(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 1:
        raise ConfigError(f"{name}: [time] max_gap_factor must be a number > 1, got {value!r}")
    return float(value)
