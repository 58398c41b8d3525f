"""ArduPilot DataFlash ``.bin`` logs (pymavlink's ``DFReader``: ``pip install 'quadtcn[dataflash]'``).

Each channel comes from one message type, named in the stream map (``DEFAULT`` below):

    attitude   ATT: Roll Pitch Yaw (deg, ZYX, FRD to NED); or a message with Q1..Q4 (XKQ, NKQ,
               AHR2: FRD-to-NED quaternion, scalar first; the EKF's with the board's level trim
               AHRS_TRIM_X / Y taken out, as ATT); any message with Roll Pitch Yaw works
    position   XKF1 (NKF1 in EKF2 logs, EKF1 in 3.2-3.3): PN PE PD (m, NED from the EKF origin)
    velocity   XKF1 (NKF1, EKF1): VN VE VD (m/s, NED)
    body_rate  IMU: GyrX GyrY GyrZ (rad/s, FRD); or RATE: R P Y (deg/s)
    commands   RCOU: C1..C14 (PWM us; Ch1.. in 3.3, Chan1.. in 3.1-3.2); ``[commands] motors``
               picks u1..u4 (0 is C1)

Where the default map's message is missing, the first of ``SOURCES`` present is read, with a note:
attitude from ATT, else the EKF's quaternion (XKQ / NKQ, XKQ1 / NKQ1), else AHR2; body rates from
IMU, else RATE. A note says where a later one is logged ``FASTER`` (RATE at the loop rate under
ATTITUDE_FAST, IMU at 25 Hz): a map naming it reads that one. Time is each message's TimeUS (us
since boot; TimeMS in old logs). A message with several instances (XKF1 and XKQ per EKF core
``C``, IMU per sensor ``I``) gives its instance 0; ``XKF1[1]`` in the map picks core 1.
ArduCopter 3.2 to 4.x named them otherwise (``_names``): EKF3 XKF1 with a core column (4.0+) or
one message per core (3.6: XKF1 core 0, XKF6 core 1; XKQ1, XKQ2), the EKF2 NKF1 / NKQ the same two
ways (3.4-4.0), EKF1 (3.2-3.3), IMU with I (4.0+) or IMU, IMU2, IMU3; the first present is read,
with a note. Where both EKFs log, the default map reads the one AHRS_EKF_TYPE makes active.
Motors and range, where the map leaves them at the default: the outputs whose SERVOn_FUNCTION is
motor 1..4 (33..36), range MOT_PWM_MIN / MOT_PWM_MAX (Q_M_PWM_* on a QuadPlane; RC3_MIN / RC3_MAX
on a copter (``COPTER_PARAMETERS``) where MOT_PWM_* are 0 or absent, as ArduCopter does and
3.3 did), else [1000, 2000]; each with a note. Everything is converted from NED / FRD once, by
``streams.from_ned_frd`` and ``streams.quaternion_from_ned_frd``; ``[frames] world`` must stay
``ned`` and ``[time] clock`` is unused.

A default message the log lacks (a bench log: no RCOU, no XKF1) leaves its channel out, with a note.
A file is checked end to end (``dflayout``): each message must start where the one before it ends.
pymavlink skips bad bytes and stops at a cut-off message silently; here that is an error naming the
byte, or with ``skip_bad`` the bad bytes are skipped, what lies around them is read and a note says
so. A last message cut off (logging stops mid-write at disarm or power-off) is not damage: the log
is read up to it, with a note.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import re
from pathlib import Path

import numpy as np

from .. import streams
from ...errors import ConfigError, DataError
from ..logs import one_line
from . import LACKING, require
from .dflayout import layout
from .streammap import StreamMap, resolve

DEFAULT = StreamMap(
    name="dataflash (built-in)",
    streams={"attitude": "ATT", "position": "XKF1", "velocity": "XKF1", "body_rate": "IMU", "commands": "RCOU"},
    world="ned", command_range=(1000.0, 2000.0), trim_idle=True, motors=(0, 1, 2, 3), clock="log")
# channel -> (fields, kind): the first field set the message has is read
FIELDS = {
    "attitude": ((("Q1", "Q2", "Q3", "Q4"), "quaternion"), (("Roll", "Pitch", "Yaw"), "euler_deg")),
    "position": ((("PN", "PE", "PD"), "ned_frd"),),
    "velocity": ((("VN", "VE", "VD"), "ned_frd"),),
    "body_rate": ((("GyrX", "GyrY", "GyrZ"), "ned_frd"), (("R", "P", "Y"), "ned_frd_deg")),
}
# channel -> the messages the default map reads, best first. ATT is the AHRS the controllers use,
# the active EKF's quaternion where there is one; AHR2 is the backup (DCM), so last. IMU is the gyro
# (25-50 Hz by default); RATE, the AHRS's rates, comes with ATT: 10 Hz under ATTITUDE_MED.
SOURCES = {"attitude": ("ATT", "XKQ", "AHR2"), "body_rate": ("IMU", "RATE")}
FASTER = 2.0  # a later source logged this many times as fast as the one read gets a note
# the EKF's quaternion is the board's attitude; ATT, XKF1's angles and AHR2 are the vehicle's,
# which differs by the level trim AHRS_TRIM_X / Y (``_untrimmed``)
BOARD_FRAME = ("XKQ", "NKQ")
# EKF message -> (its family, the family of the other EKF, number in the family, messages per core
# in the per-core layout); XKQ1 / NKQ1 are core 0's quaternion there
EKF_FAMILIES = {"XKF1": ("XKF", "NKF", 1, 5), "NKF1": ("NKF", "XKF", 1, 5),
                "XKQ": ("XKQ", "NKQ", 0, 1), "NKQ": ("NKQ", "XKQ", 0, 1)}
EKF_NAMES = {"XKF": "EKF3", "XKQ": "EKF3", "NKF": "EKF2", "NKQ": "EKF2", "EKF": "AP_NavEKF"}
LEGACY_EKF = {"XKF1": "EKF1", "NKF1": "EKF1"}  # 3.2-3.3: the first EKF (one core), read last
RCOU_PREFIXES = ("C", "Ch", "Chan")  # RCOU's columns: C1.. (3.4+), Ch1.. (3.3), Chan1.. (3.1-3.2)
# parameters only ArduCopter has (3.3: MOT_SPIN_ARMED; 3.4+: MOT_PWM_MIN): RC3 is its motors' range
COPTER_PARAMETERS = ("MOT_PWM_MIN", "MOT_SPIN_ARMED", "MOT_THST_EXPO")
# SERVOn_FUNCTION of motor 1 (motor k: 32 + k)
MOTOR_FUNCTION = 33
# The instance column when the log has no FMTU to mark it ('#'): right after the time
INSTANCE_COLUMNS = ("C", "I", "IMU", "Instance", "Inst", "Core")
TIME_COLUMNS = (("TimeUS", 1e-6), ("TimeMS", 1e-3))
_SOURCE = re.compile(r"^(\w+)(?:\[(\d+)\])?$")
_NUMPY = {"b": "i1", "B": "u1", "h": "<i2", "H": "<u2", "i": "<i4", "I": "<u4", "f": "<f4", "d": "<f8",
          "e": "<f2", "q": "<i8", "Q": "<u8", "s": "S"}


def read(path, *, stream_map=None, skip_bad: bool = False) -> streams.Streams:
    """The ``Streams`` of one DataFlash log, in quadtcn's frames (see the module docstring).

    stream_map: a map file or ``StreamMap`` overriding ``DEFAULT``. skip_bad: read around bad
    bytes (a truncated or corrupted file) instead of raising. A channel whose default message is not
    logged (a bench log: no RCOU, no XKF1) is left out, with a note; one the map names must be there.
    Raises DataError (ConfigError for a bad map), one line naming the file.
    """
    path = Path(path)
    smap = resolve(stream_map, DEFAULT)
    if smap.world != "ned":
        raise ConfigError(f"{smap.name}: [frames] world must be ned for DataFlash logs (ArduPilot logs NED / FRD)")
    for channel, source in smap.streams.items():
        if not _SOURCE.match(source):
            raise ConfigError(f"{smap.name}: [streams] {channel} = {source!r} is not a DataFlash message "
                              "name (like XKF1, or XKF1[1] for core 1)")
    reader = _open(path)
    try:
        offsets, notes = layout(reader, path, skip_bad)
        log = _Log(path, reader.data_map, {reader.formats[k].name: (reader.formats[k], v) for k, v in offsets.items()})
        smap = _from_parameters(log, smap, notes)
        channels = {c: _channel(log, c, smap, notes) for c in streams.CHANNELS}
        channels = {c: stream for c, stream in channels.items() if stream is not None}
        found = tuple(_found(log))
    finally:
        with _quiet():
            reader.close()
    return streams.Streams(str(path), channels, smap.command_range, smap.trim_idle, smap.max_gap_factor,
                           found=found, notes=tuple(notes))


def _open(path: Path):
    """pymavlink's indexed reader, silenced (it prints, from C too, about bad bytes), no clock."""
    dfreader = require("pymavlink.DFReader", "dataflash", path)

    class Reader(dfreader.DFReader_binary):
        def init_clock(self):
            """Skipped: times come from TimeUS; pymavlink parses the whole log here when there is no GPS."""

    try:
        with _quiet():
            return Reader(str(path))
    except Exception as error:  # noqa: BLE001 - pymavlink raises anything on a malformed file
        raise DataError(f"{path}: cannot read as a DataFlash log ({one_line(error)})") from None


@contextlib.contextmanager
def _quiet():
    """Python's and the C file descriptors' stdout / stderr discarded for the duration."""
    saved = []
    try:
        with open(os.devnull, "w") as null, contextlib.redirect_stdout(io.StringIO()), \
                contextlib.redirect_stderr(io.StringIO()):
            for fd in (1, 2):
                with contextlib.suppress(OSError):  # a closed descriptor has nothing to silence
                    saved.append((fd, os.dup(fd)))
                    os.dup2(null.fileno(), fd)
            yield
    finally:
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)


# ---------------------------------------------------------------- decoding


class _Log:
    """The trusted messages of one file, decoded per type on first use."""

    def __init__(self, path: Path, data, table):
        self.path, self.data, self.table, self._rows, self.params = path, data, table, {}, {}

    def rows(self, name: str) -> np.ndarray:
        """[n] structured array of the stored values of every ``name`` message (fields f0, f1 ...)."""
        if name not in self._rows:
            fmt, offsets = self.table[name]
            codes = re.findall(r"(\d*)([a-zA-Z])", fmt.msg_struct)
            dtype = np.dtype([(f"f{i}", _NUMPY[c] + (n if c == "s" else "")) for i, (n, c) in enumerate(codes)])
            if dtype.itemsize != fmt.len - 3:
                raise DataError(f"{self.path}: {name}: its FMT says {fmt.len} bytes, format {fmt.format} "
                                f"packs {dtype.itemsize + 3}")
            body = b"".join(self.data[o + 3:o + fmt.len] for o in offsets)
            self._rows[name] = np.frombuffer(body, dtype=dtype)
        return self._rows[name]

    def instances(self, name: str) -> dict[int | None, np.ndarray]:
        """Instance -> its rows; {None: all rows} for a type with one instance."""
        fmt, rows = self.table[name][0], self.rows(name)
        column = _instance_column(fmt)
        if column is None:
            return {None: rows}
        index = _column(rows, fmt, column)
        return {int(v): rows[index == v] for v in np.unique(index)}


def _column(rows: np.ndarray, fmt, name: str) -> np.ndarray:
    """[n] float64 values of one numeric column, scaled as pymavlink scales it (centi-degrees ...)."""
    i = fmt.colhash[name]
    values = rows[f"f{i}"].astype(np.float64)
    mult = fmt.msg_mults[i]
    return values if mult is None else values * mult


def _instance_column(fmt) -> str | None:
    """The FMTU's instance column ('#'), else a numeric C / I ... right after the time."""
    if fmt.instance_field is not None:
        return fmt.instance_field
    second = fmt.columns[1:2]
    numeric = fmt.format[1:2] not in ("", "n", "N", "Z", "a")
    return second[0] if second and second[0] in INSTANCE_COLUMNS and numeric else None


def _times(rows, fmt) -> np.ndarray | None:
    """[n] s since boot, or None without a time field."""
    for column, scale in TIME_COLUMNS:
        if column in fmt.colhash:
            return _column(rows, fmt, column) * scale
    return None


def _names(name: str, index: int, active: float | None) -> list[tuple[str, int | None]]:
    """(message, instance or None for a per-core / per-sensor message) that hold ``name[index]``
    over ArduCopter 3.4 to 4.x, best first; ``active``: AHRS_EKF_TYPE, to put that EKF first."""
    if name == "IMU":
        return [("IMU", index)] + ([(f"IMU{index + 1}", None)] if index else [])
    if name not in EKF_FAMILIES:
        return [(name, index)]
    family, other, number, stride = EKF_FAMILIES[name]
    if active is not None and EKF_NAMES[other] == f"EKF{active:g}":
        family, other = other, family
    out = []
    for prefix in (family, other):
        out += [(f"{prefix}{number or ''}", index)]
        out += [(f"{prefix}{number + stride * index}" if number else f"{prefix}{index + 1}", None)]
    return out + ([(LEGACY_EKF[name], None)] if name in LEGACY_EKF and not index else [])


def _messages(log: _Log, source: str, notes: list[str], active: float | None = None):
    """(label, fmt, rows [n]) of the map's ``source`` ("XKF1" or "XKF1[1]"): one instance."""
    match = _SOURCE.match(source)
    name, index = match.group(1), int(match.group(2) or 0)
    present = [(n, i) for n, i in _names(name, index, active) if n in log.table]
    if not present:
        raise DataError(f"{log.path}: no {name} messages (found: {', '.join(sorted(log.table))})")
    for taken, instance in present:
        fmt, instances = log.table[taken][0], log.instances(taken)
        if None in instances and not instance:  # per-core / per-sensor, or core 0 of a log with one
            label, rows = taken, instances[None]
        elif instance is not None and instance in instances:
            label, rows = f"{taken}[{instance}]", instances[instance]
        else:
            continue
        if taken != name:
            why = f"AHRS_EKF_TYPE {active:g}" if active is not None and name in log.table else f"no {source}"
            ekf = f" ({EKF_NAMES[taken[:3]]})" if taken[:3] in EKF_NAMES else ""
            note = f"{log.path}: {why}; read {label}{ekf} for {source}"
            notes += [note] if note not in notes else []
        return label, fmt, rows
    taken = present[0][0]
    fmt, instances = log.table[taken][0], log.instances(taken)
    if None in instances:
        raise DataError(f"{log.path}: {taken} has one instance (no instance field), not [{index}]")
    raise DataError(f"{log.path}: {taken} has no instance {index} (field {_instance_column(fmt)}: "
                    f"{', '.join(map(str, instances))})")


def _parameters(log: _Log) -> dict[str, float]:
    """PARM name -> its first value in the log (the one in force at the start)."""
    if "PARM" not in log.table:
        return {}
    fmt, rows = log.table["PARM"][0], log.rows("PARM")
    if "Name" not in fmt.colhash or "Value" not in fmt.colhash:
        return {}
    out = {}
    for name, value in zip(rows[f"f{fmt.colhash['Name']}"], _column(rows, fmt, "Value")):
        out.setdefault(bytes(name).rstrip(b"\0").decode("ascii", "replace"), float(value))
    return out


def _from_parameters(log: _Log, smap: StreamMap, notes: list[str]) -> StreamMap:
    """``smap`` with the motors and range the log's parameters give, where it leaves them at the default."""
    params = log.params = _parameters(log)
    motors, command_range = smap.motors, smap.command_range
    outputs = {int(v) - MOTOR_FUNCTION: int(k[5:-9]) - 1 for k, v in params.items()
               if re.fullmatch(r"SERVO\d+_FUNCTION", k) and MOTOR_FUNCTION <= v < MOTOR_FUNCTION + 4}
    if smap.motors == DEFAULT.motors and len(outputs) == 4 and tuple(outputs[k] for k in range(4)) != motors:
        motors = tuple(outputs[k] for k in range(4))
        notes.append(f"{log.path}: SERVOn_FUNCTION: motors 1-4 on RCOU {', '.join(f'C{m + 1}' for m in motors)}")
    if smap.command_range == DEFAULT.command_range:
        copter = any(k in params for k in COPTER_PARAMETERS)
        for low, high in (("MOT_PWM_MIN", "MOT_PWM_MAX"), ("Q_M_PWM_MIN", "Q_M_PWM_MAX"), ("RC3_MIN", "RC3_MAX")):
            if low == "RC3_MIN" and not copter:
                break  # a plane's RC3 is its throttle stick, no motor's range
            if 0 < params.get(low, 0) < params.get(high, 0):
                command_range = (params[low], params[high])
                notes.append(f"{log.path}: motor range [{command_range[0]:g}, {command_range[1]:g}] from {low}, {high}")
                break
    return dataclasses.replace(smap, motors=motors, command_range=command_range)


def _candidates(channel: str, smap: StreamMap):
    """(fields, kind) the channel can come from, in order of preference."""
    if channel == "commands":
        return tuple((tuple(f"{prefix}{m + 1}" for m in smap.motors), "raw") for prefix in RCOU_PREFIXES)
    return FIELDS[channel]


def _channel(log: _Log, channel: str, smap: StreamMap, notes: list[str]) -> streams.Stream | None:
    """One channel's ``Stream`` in quadtcn's frames: attitude [N, 4] x y z w, vectors [N, 3] SI; None
    where the map names no message for it or the default's is not logged (a note says which)."""
    source = smap.streams.get(channel)
    if source is None:
        notes.append(f"{log.path}: {LACKING[channel]}: the stream map ({smap.name}) names no message for it")
        return None
    default = source == DEFAULT.streams[channel]
    if default:
        source = _default_source(log, channel, notes)
        if source is None:
            return None
    label, fmt, rows = _messages(log, source, notes, log.params.get("AHRS_EKF_TYPE") if default else None)
    candidates = _candidates(channel, smap)
    usable = [(fields, kind) for fields, kind in candidates if all(f in fmt.colhash for f in fields)]
    if not usable:
        first = candidates[0][0]
        missing = next(f for f in first if f not in fmt.colhash)
        raise DataError(f"{log.path}: {label} has no field {missing} for {channel} (needs "
                        f"{' or '.join(' '.join(fs) for fs, _ in candidates)}; it has {', '.join(fmt.columns)})")
    fields, kind = usable[0]
    t = _times(rows, fmt)
    if t is None:
        raise DataError(f"{log.path}: {label} has no time field ({' or '.join(c for c, _ in TIME_COLUMNS)})")
    values = np.stack([_column(rows, fmt, f) for f in fields], axis=1)
    if kind == "quaternion" and label[:3] in BOARD_FRAME:
        values = _untrimmed(log, label, values, notes)
    return streams.Stream(f"{label} {' '.join(fields)}", t, _convert(kind, values))


def _default_source(log: _Log, channel: str, notes: list[str]) -> str | None:
    """The first of the channel's ``SOURCES`` the log holds (under any of its names), with a note
    where it is not the first and where a later one is logged ``FASTER``; None where none is
    (a note says which messages were looked for)."""
    sources = SOURCES.get(channel, (DEFAULT.streams[channel],))
    names = {s: list(dict.fromkeys(n for n, _ in _names(s, 0, None))) for s in sources}
    present = [s for s in sources if any(n in log.table for n in names[s])]
    if not present:
        looked = [n for n in dict.fromkeys(n for s in sources for n in names[s]) if n not in LEGACY_EKF.values()]
        older = " (nor EKF1, as ArduCopter 3.2-3.3 logs it)" if any(s in LEGACY_EKF for s in sources) else ""
        notes.append(f"{log.path}: {LACKING[channel]}: no {' or '.join(looked)} messages in the log{older}")
        return None
    taken, active = present[0], log.params.get("AHRS_EKF_TYPE")
    if taken != sources[0]:
        notes.append(f"{log.path}: no {' or '.join(names[sources[0]])} messages: {channel} from {taken}")
    rates = {s: _rate(*_messages(log, s, [], active)[1:]) for s in present}  # [] : their notes unsaid
    faster = max(present, key=rates.get)
    if faster != taken and rates[faster] >= FASTER * rates[taken]:
        notes.append(f"{log.path}: {channel} from {taken} at {rates[taken]:.3g} Hz; {faster} is logged at "
                     f"{rates[faster]:.3g} Hz ([streams] {channel} = \"{faster}\" in a stream map reads it)")
    return taken


def _untrimmed(log: _Log, label: str, wxyz: np.ndarray, notes: list[str]) -> np.ndarray:
    """[N, 4] the EKF's FRD-to-NED quaternions (w x y z) of the board turned to the vehicle's as
    AP_AHRS turns them for ATT: q_board * q_trim^-1, q_trim of roll AHRS_TRIM_X, pitch AHRS_TRIM_Y (rad)."""
    x, y = (log.params.get(f"AHRS_TRIM_{axis}", 0.0) / 2 for axis in "XY")  # half angles
    if not (x or y):
        return wxyz
    notes.append(f"{log.path}: {label} is the board's attitude: AHRS_TRIM_X {2 * x:.4g}, AHRS_TRIM_Y "
                 f"{2 * y:.4g} rad taken out, as ATT has them")
    tw, tx, ty, tz = np.cos(y) * np.cos(x), -np.cos(y) * np.sin(x), -np.sin(y) * np.cos(x), np.sin(y) * np.sin(x)
    w, a, b, c = wxyz.T
    return np.stack([w * tw - a * tx - b * ty - c * tz, w * tx + a * tw + b * tz - c * ty,
                     w * ty - a * tz + b * tw + c * tx, w * tz + a * ty - b * tx + c * tw], axis=1)


def _rate(fmt, rows) -> float:
    """Hz of one message instance; 0 where it has no time or fewer than 2 samples."""
    times = _times(rows, fmt)
    rate = float("nan") if times is None else streams.rate_hz(times)
    return 0.0 if np.isnan(rate) else rate


def _convert(kind: str, values: np.ndarray) -> np.ndarray:
    """NED / FRD values to quadtcn's frames (``streams`` does the change of frame)."""
    if kind == "quaternion":
        return streams.quaternion_from_ned_frd(values)
    if kind == "euler_deg":  # FRD-to-NED R = Rz(yaw) Ry(pitch) Rx(roll) as x y z w, then scalar first
        xyzw = streams.quaternion_from_euler(np.radians(values))
        return streams.quaternion_from_ned_frd(xyzw[:, [3, 0, 1, 2]])
    if kind == "ned_frd_deg":
        return streams.from_ned_frd(np.radians(values))
    if kind == "ned_frd":
        return streams.from_ned_frd(values)
    return values


def _found(log: _Log):
    """(name, samples, rate Hz) of every message type; one entry per instance where there are several."""
    for name in sorted(log.table):
        fmt = log.table[name][0]
        try:
            instances = log.instances(name)
        except DataError:  # an FMT that does not add up: listed, never read
            yield name, len(log.table[name][1]), float("nan")
            continue
        for index, rows in instances.items():
            label = name if index is None or list(instances) == [0] else f"{name}[{index}]"
            times = _times(rows, fmt)
            yield label, len(rows), float("nan") if times is None else streams.rate_hz(times)

