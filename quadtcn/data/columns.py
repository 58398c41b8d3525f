"""Column maps: how a CSV log's columns become quadtcn's channels (``flight.COLUMNS``) in SI units.

A map is a small TOML file::

    [columns]                     # quadtcn channel = source column
    t = "time_us"
    x = "px"                      # ... every channel of flight.COLUMNS except the attitude when
    u1 = "motor_1"                # [attitude] kind = "quaternion"
    [units]                       # by group (time angles rates position velocity) or by channel
    time = "us"                   # s ms us ns
    angles = "deg"                # rad deg
    rates = "deg/s"               # rad/s deg/s
    position = "mm"               # m mm
    velocity = "m/s"              # m/s mm/s
    [scale]                       # optional multiplier per channel after the unit (-1 flips a sign)
    y = -1.0
    [frames]
    body_rate = "world"           # body | world (world rates are rotated into the body frame)
    velocity = "world"            # world | body (body velocities are rotated into the world frame)
    [attitude]
    kind = "quaternion"           # euler (roll pitch yaw, ZYX) | quaternion (converted to ZYX Euler)
    columns = ["qw", "qx", "qy", "qz"]
    order = "scalar_first"        # scalar_last | scalar_first
    [commands]
    range = [0, 65535]            # rows with a command outside it are cut out
    trim_idle = true              # drop leading / trailing rows whose commands are all <= range[0]
    [time]
    gap_tolerance = 0.25          # a step more than this fraction off the median dt is a gap
    [inspect]                     # optional: what `quadtcn inspect` checks the body rates against
    quaternion = ["qx", "qy", "qz", "qw"]
    rates = { gyro = ["gx", "gy", "gz"] }

``NANOBENCH`` is the built-in map of the NanoBench Crazyflie logs (``columnmaps/nanobench.toml``).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..errors import ConfigError, DataError
from .flight import COLUMNS

CHANNEL_GROUPS = {
    "time": ("t",),
    "angles": ("roll", "pitch", "yaw"),
    "position": ("x", "y", "z"),
    "rates": ("p", "q", "r"),
    "velocity": ("vx", "vy", "vz"),
}
# Factor from each allowed unit to SI, per group.
UNITS = {
    "time": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9},
    "angles": {"rad": 1.0, "deg": math.pi / 180},
    "rates": {"rad/s": 1.0, "deg/s": math.pi / 180},
    "position": {"m": 1.0, "mm": 1e-3},
    "velocity": {"m/s": 1.0, "mm/s": 1e-3},
}
COMMAND_CHANNELS = ("u1", "u2", "u3", "u4")
_GROUP_OF = {channel: group for group, channels in CHANNEL_GROUPS.items() for channel in channels}
_SECTIONS = ("columns", "units", "scale", "frames", "attitude", "commands", "time", "inspect")
_ORDERS = ("scalar_last", "scalar_first")


@dataclasses.dataclass(frozen=True, eq=False)
class ColumnMap:
    """Where each quadtcn channel comes from in a log and how to bring it to SI units and frames."""

    name: str  # the map file (or built-in name), for messages
    columns: Mapping[str, str]  # quadtcn channel -> source column
    factors: Mapping[str, float]  # channel -> unit factor to SI times the [scale] entry
    attitude: str = "euler"  # euler | quaternion
    quaternion: tuple[str, ...] = ()  # source columns of the quaternion, in file order
    quaternion_order: str = "scalar_last"
    body_rate_frame: str = "body"  # frame of the logged p q r
    velocity_frame: str = "world"  # frame of the logged vx vy vz
    command_range: tuple[float, float] = (-math.inf, math.inf)  # valid commands, log units
    trim_idle: bool = False  # drop leading / trailing rows whose commands are all <= command_range[0]
    gap_tolerance: float = 0.25  # relative deviation from the median dt that splits a flight
    inspect_quaternion: tuple[str, ...] = ()  # `quadtcn inspect`: quaternion (scalar_last) ...
    inspect_rates: Mapping[str, tuple[str, str, str]] = dataclasses.field(default_factory=dict)  # ... and rates

    def required_columns(self) -> list[str]:
        """Every source column the map reads, in order, without repeats."""
        return list(dict.fromkeys([*self.columns.values(), *self.quaternion]))

    def matches(self, header: Sequence[str]) -> bool:
        """Whether a CSV header holds every column the map reads."""
        return set(self.required_columns()) <= set(header)

    def check_header(self, header: Sequence[str], where: str) -> None:
        """Raise DataError naming the log and the map field whose column the header lacks."""
        present = set(header)
        for channel, column in self.columns.items():
            if column not in present:
                raise DataError(f"{where}: column map {self.name}: columns.{channel} = {column!r} is not in the header")
        for column in self.quaternion:
            if column not in present:
                raise DataError(f"{where}: column map {self.name}: attitude.columns names {column!r}, not in the header")


def read_column_map(path) -> ColumnMap:
    """Read a column map TOML file; ConfigError (one line naming the file and field) if malformed."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise ConfigError(f"{path}: cannot read column map ({type(error).__name__}: {error.strerror or error})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path}: not a valid TOML column map ({' '.join(str(error).split())})") from None
    return column_map_from_dict(data, str(path))


def as_column_map(value) -> ColumnMap | None:
    """A ``ColumnMap``, a path to a map file, or None, as a ``ColumnMap`` (or None)."""
    if value is None or isinstance(value, ColumnMap):
        return value
    return read_column_map(value)


def column_map_from_dict(data: Mapping, name: str) -> ColumnMap:
    """Build and check a map from parsed TOML; ``name`` (the file) heads every error."""
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        raise ConfigError(f"{name}: unknown section(s) {', '.join(unknown)} (allowed: {', '.join(_SECTIONS)})")
    section = {key: _table(data, key, name) for key in _SECTIONS}
    attitude = choice_field(section["attitude"].get("kind", "euler"), ("euler", "quaternion"), name, "attitude.kind")
    columns = _columns(section["columns"], attitude, name)
    quaternion, order = (), "scalar_last"
    if attitude == "quaternion":
        quaternion = _names(section["attitude"].get("columns"), 4, name, "attitude.columns")
        order = choice_field(section["attitude"].get("order", "scalar_last"), _ORDERS, name, "attitude.order")
    frames = section["frames"]
    lo, hi = range_field(section["commands"].get("range", [-math.inf, math.inf]), name, "commands.range")
    inspect = section["inspect"]
    inspect_quaternion = ()
    if "quaternion" in inspect:
        inspect_quaternion = _names(inspect["quaternion"], 4, name, "inspect.quaternion")
        inspect_order = choice_field(inspect.get("quaternion_order", "scalar_last"), _ORDERS, name,
                                     "inspect.quaternion_order")
        if inspect_order == "scalar_first":
            inspect_quaternion = inspect_quaternion[1:] + inspect_quaternion[:1]
    rates = inspect.get("rates", {})
    if not isinstance(rates, dict):
        raise ConfigError(f"{name}: inspect.rates must be a table of name = [3 columns]")
    return ColumnMap(
        name=name,
        columns=columns,
        factors=_factors(section["units"], section["scale"], attitude, name),
        attitude=attitude,
        quaternion=quaternion,
        quaternion_order=order,
        body_rate_frame=choice_field(frames.get("body_rate", "body"), ("body", "world"), name, "frames.body_rate"),
        velocity_frame=choice_field(frames.get("velocity", "world"), ("world", "body"), name, "frames.velocity"),
        command_range=(lo, hi),
        trim_idle=bool_field(section["commands"].get("trim_idle", False), name, "commands.trim_idle"),
        gap_tolerance=_positive(section["time"].get("gap_tolerance", 0.25), name, "time.gap_tolerance"),
        inspect_quaternion=inspect_quaternion,
        inspect_rates={k: _names(v, 3, name, f"inspect.rates.{k}") for k, v in rates.items()},
    )


def builtin_map(stem: str) -> ColumnMap:
    """A map shipped in ``quadtcn/data/columnmaps/<stem>.toml``."""
    text = resources.files("quadtcn.data.columnmaps").joinpath(f"{stem}.toml").read_text(encoding="utf-8")
    return column_map_from_dict(tomllib.loads(text), f"builtin:{stem}")


def recognise(header: Sequence[str]) -> ColumnMap | None:
    """The built-in map whose columns a CSV header holds (None: quadtcn's own layout, or unknown)."""
    if set(COLUMNS) <= set(header):
        return None
    return next((m for m in BUILTIN_MAPS if m.matches(header)), None)


# ---------------------------------------------------------------- conversion


def convert(column_map: ColumnMap, values: Mapping[str, np.ndarray], where: str) -> np.ndarray:
    """[N, 17] table in ``flight.COLUMNS`` order, SI units and quadtcn frames, from source columns.

    Args:
        values: source column -> [N] float64 (every ``required_columns()`` entry).
    Attitude from a quaternion is its ZYX Euler angles (roll, pitch, yaw in rad; yaw in (-pi, pi]).
    """
    m = column_map

    def channel(name):
        return values[m.columns[name]] * m.factors.get(name, 1.0)

    if m.attitude == "quaternion":
        euler = quaternion_to_euler(np.stack([values[c] for c in m.quaternion], axis=1), m.quaternion_order, where)
        euler = euler * np.array([m.factors.get(c, 1.0) for c in ("roll", "pitch", "yaw")])
    else:
        euler = np.stack([channel(c) for c in ("roll", "pitch", "yaw")], axis=1)
    rates = np.stack([channel(c) for c in ("p", "q", "r")], axis=1)
    vel = np.stack([channel(c) for c in ("vx", "vy", "vz")], axis=1)
    if m.body_rate_frame == "world":
        rates = np.einsum("nji,nj->ni", euler_to_matrix(euler), rates)  # R^T w, R body to world
    if m.velocity_frame == "body":
        vel = np.einsum("nij,nj->ni", euler_to_matrix(euler), vel)
    pos = np.stack([channel(c) for c in ("x", "y", "z")], axis=1)
    commands = np.stack([channel(c) for c in COMMAND_CHANNELS], axis=1)
    return np.concatenate([channel("t")[:, None], euler, pos, rates, vel, commands], axis=1)


def quaternion_to_euler(quat: np.ndarray, order: str = "scalar_last", where: str = "quaternion") -> np.ndarray:
    """[N, 3] ZYX Euler angles roll, pitch, yaw (rad) of [N, 4] quaternions (any norm but zero)."""
    from scipy.spatial.transform import Rotation

    quat = np.asarray(quat, dtype=np.float64)
    if order == "scalar_first":
        quat = quat[:, [1, 2, 3, 0]]
    norm = np.linalg.norm(quat, axis=1)
    if (norm < 1e-9).any():
        raise DataError(f"{where}: row {int(np.argmax(norm < 1e-9)) + 1}: quaternion of zero length")
    return Rotation.from_quat(quat / norm[:, None]).as_euler("ZYX")[:, ::-1]


def euler_to_matrix(euler: np.ndarray) -> np.ndarray:
    """[N, 3, 3] body-to-world R = Rz(yaw) Ry(pitch) Rx(roll) of [N, 3] roll, pitch, yaw (rad)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("ZYX", np.asarray(euler)[:, ::-1]).as_matrix()


# ---------------------------------------------------------------- field checks


def _table(data: Mapping, key: str, name: str) -> dict:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise ConfigError(f"{name}: [{key}] must be a table, got {type(value).__name__}")
    return value


def _columns(table: dict, attitude: str, name: str) -> dict[str, str]:
    allowed = COLUMNS
    unknown = [k for k in table if k not in allowed]
    if unknown:
        raise ConfigError(f"{name}: columns.{unknown[0]}: unknown channel (allowed: {', '.join(allowed)})")
    needed = [c for c in allowed if not (attitude == "quaternion" and c in CHANNEL_GROUPS["angles"])]
    missing = [c for c in needed if c not in table]
    if missing:
        raise ConfigError(f"{name}: [columns] has no source column for channel(s) {', '.join(missing)}")
    for channel, column in table.items():
        if not isinstance(column, str) or not column:
            raise ConfigError(f"{name}: columns.{channel} must be a column name (a string), got {column!r}")
    return {c: table[c] for c in needed}


def _factors(units: dict, scale: dict, attitude: str, name: str) -> dict[str, float]:
    """Channel -> SI factor of its unit (group entry, overridden by a channel entry) times its scale.

    Angles from a quaternion are radians already: their factor is the scale alone."""
    factors = {}
    for key in units:
        if key not in UNITS and key not in _GROUP_OF:
            raise ConfigError(f"{name}: units.{key}: unknown group or channel (groups: {', '.join(UNITS)}; "
                              f"or a channel: {', '.join(_GROUP_OF)})")
    for channel, group in _GROUP_OF.items():
        unit = units.get(channel, units.get(group, next(iter(UNITS[group]))))
        field = f"units.{channel if channel in units else group}"
        factors[channel] = UNITS[group][choice_field(unit, tuple(UNITS[group]), name, field)]
        if attitude == "quaternion" and group == "angles":
            factors[channel] = 1.0
    for channel, value in scale.items():
        if channel not in COLUMNS:
            raise ConfigError(f"{name}: scale.{channel}: unknown channel (allowed: {', '.join(COLUMNS)})")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value == 0:
            raise ConfigError(f"{name}: scale.{channel} must be a non-zero number, got {value!r}")
        factors[channel] = factors.get(channel, 1.0) * float(value)
    return factors


def choice_field(value, allowed: tuple[str, ...], name: str, field: str) -> str:
    """A map file's field that must be one of ``allowed``."""
    if value not in allowed:
        raise ConfigError(f"{name}: {field} must be one of {', '.join(allowed)} (it says {field} = {value!r})")
    return value


def _names(value, count: int, name: str, field: str) -> tuple[str, ...]:
    if not isinstance(value, list) or len(value) != count or not all(isinstance(v, str) and v for v in value):
        raise ConfigError(f"{name}: {field} must be a list of {count} column names, got {value!r}")
    return tuple(value)


def range_field(value, name: str, field: str) -> tuple[float, float]:
    """A map file's [low, high] field (``name``: the file, ``field``: where in it) as two floats."""
    ok = isinstance(value, (list, tuple)) and len(value) == 2 and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
    if not ok or not value[0] < value[1]:
        raise ConfigError(f"{name}: {field} must be [low, high] numbers with low < high, got {value!r}")
    return float(value[0]), float(value[1])


def bool_field(value, name: str, field: str) -> bool:
    """A map file's true / false field."""
    if not isinstance(value, bool):
        raise ConfigError(f"{name}: {field} must be true or false, got {value!r}")
    return value


def _positive(value, name: str, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ConfigError(f"{name}: {field} must be a positive number, got {value!r}")
    return float(value)


# Built in, and recognised from a CSV header in this order (read last: they use the checks above).
NANOBENCH = builtin_map("nanobench")
BUILTIN_MAPS = (NANOBENCH,)
