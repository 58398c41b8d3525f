"""Crazyflie micro-SD card deck logs (``log00`` ...): the deck's event-based binary format.

The layout, all little-endian, as the firmware writes it (``src/deck/drivers/src/usddeck.c``)
and Bitcraze's decoder reads it (``tools/usdlog/cfusdlog.py``, crazyflie-firmware)::

    uint8 0xBC, uint16 version (2; 1 before 2021), uint16 number of event types
    per event type: uint16 id (0xFFFF: "fixedFrequency", the periodic log), its name NUL-ended,
        uint16 number of variables, each "group.name(T)" NUL-ended; T a struct code
        (B b H h I i f, e = float16 in event payloads); an event's own payload comes first,
        named without a group ("distanceDiff(f)"), then the log variables chosen for it
    events: uint16 id, timestamp (version 2: uint64 us since boot; 1: uint32 ms), the values;
        all types interleaved as they happened (the deck drops events when its buffer is full:
        gaps, which split the flight in ``streams``)
    uint32 CRC-32 (zlib's) of every byte before it; a file cut off (power gone) has none

A file ending without its CRC, or in an incomplete event, is how a log ends when logging stops
mid-write (the battery unplugged): it is read up to there, with a note. A CRC that does not match
and an unknown event id are damage: a DataError, or with ``skip_bad`` the events before it.

Each channel's source is ``auto`` by default: the first of ``CANDIDATES`` the log holds (a note
names it; a channel none of them is in is left out, with a note saying what is missing), so the
common logging setups read with no map: motors as ``motor.m1..m4``, ``pwm.m1_pwm..``, ``pwm.m1..``
or ``rpm.m1..`` (rotor speed, taken in rad/s); the state as ``stateEstimate.*`` (m, m/s, the
quaternion or roll / pitch / yaw in degrees) or ``stateEstimateZ.*`` (mm, mm/s, the quaternion
packed into one uint32 ``stateEstimateZ.quat``: ``quat_decompress``, rates in mrad/s).

A stream map source is a comma-separated list of variables, optionally led by an event type:
``"stateEstimate.x,stateEstimate.y,stateEstimate.z"`` or ``"estPose:locSrv.x,locSrv.y,locSrv.z"``.
A channel's variables are timestamped together, so they must come from one event type (different
events have different clocks; nothing is interpolated across them): without a leading event
type the one holding all of them is taken, ``fixedFrequency`` first, else the one with the most
events (a note names the others); variables split over event types are a DataError.

Units (``SCALES``: the firmware's log variables, to SI): attitude is 4 variables x y z w
(``stateEstimate.q*``: body to world, not adjusted for the legacy frame; for ``kalman.q0..q3``,
w first, list ``kalman.q1,kalman.q2,kalman.q3,kalman.q0``), 1 packed quaternion, or 3 Euler
angles roll pitch yaw in degrees in the legacy CF2 convention, pitch inverted
(``stateEstimate.pitch`` = -pitch: the estimators store ``-pitch * RAD_TO_DEG``); ``gyro.*``
deg/s; ``stateEstimate.x``... m, ``stateEstimate.vx``... m/s (world); ``stateEstimateZ`` mm, mm/s
and mrad/s (its ``ratePitch`` inverted too: ``-gyro.y``); ``range.zrange`` mm; ``motor.m1``,
``pwm.*`` PWM 0..65535; ``rpm.m1``... rpm. A variable not in ``SCALES`` is taken in its channel's
usual unit (deg and deg/s, m, m/s, as logged), with a note. The Crazyflie's world is z up and its
body x forward, y left, z up: quadtcn's own frames (``world = "enu"``); with ``world = "ned"`` the
map's variables are taken as NED / FRD and turned. One clock (the log's), so ``[time] clock``
does not apply.
"""

from __future__ import annotations

import dataclasses
import struct
import zlib
from pathlib import Path

import numpy as np

from .. import streams as st
from ...errors import DataError
from . import LACKING
from .streammap import StreamMap, resolve

MAGIC = 0xBC
# version -> (type of an event's timestamp, seconds per tick)
VERSIONS = {1: ("<u4", 1e-3), 2: ("<u8", 1e-6)}
FIXED_FREQUENCY = "fixedFrequency"
TYPES = {"B": "u1", "b": "i1", "H": "<u2", "h": "<i2", "I": "<u4", "i": "<i4", "f": "<f4", "e": "<f2"}
DEG = np.pi / 180.0
RPM = 2 * np.pi / 60  # rad/s per rpm
PWM_MAX = 65535.0
MOTORS = [f"m{i}" for i in range(1, 5)]
# log variable -> factor to quadtcn's units (and sign, for the legacy pitch)
SCALES = {
    **{f"stateEstimate.{a}": 1.0 for a in ("qx", "qy", "qz", "qw", "x", "y", "z", "vx", "vy", "vz")},
    **{f"kalman.q{i}": 1.0 for i in range(4)}, **{f"kalman.state{a}": 1.0 for a in "XYZ"},
    **{f"{g}.{a}": DEG for g in ("stateEstimate", "stabilizer") for a in ("roll", "yaw")},
    "stateEstimate.pitch": -DEG, "stabilizer.pitch": -DEG,
    **{f"gyro.{a}": DEG for a in "xyz"},
    **{f"stateEstimateZ.{a}": 1e-3 for a in ("x", "y", "z", "vx", "vy", "vz", "rateRoll", "rateYaw")},
    "stateEstimateZ.ratePitch": -1e-3, "range.zrange": 1e-3, "stateEstimateZ.quat": 1.0,
    **{f"{g}.{m}": 1.0 for g in ("motor", "pwm") for m in MOTORS}, **{f"pwm.{m}_pwm": 1.0 for m in MOTORS},
    **{f"rpm.{m}": RPM for m in MOTORS},
}
# channel -> the factor of a variable not in SCALES (Euler: roll, pitch, yaw as the stabilizer logs them)
USUAL = {"euler": (DEG, -DEG, DEG), "body_rate": (DEG,) * 3, "position": (1.0,) * 3,
         "velocity": (1.0,) * 3, "commands": (1.0,) * 4, "attitude": (1.0,) * 4, "packed": (1.0,)}
USUAL_UNIT = {"euler": "deg, legacy pitch", "body_rate": "deg/s", "position": "m", "velocity": "m/s",
              "commands": "as logged", "attitude": "unit quaternion", "packed": "quatcompress.h's uint32"}
AUTO = "auto"


def _vars(group: str, names) -> str:
    return ",".join(f"{group}.{n}" for n in names)


# channel -> (label, source) in the order ``auto`` takes them: full state before compressed, the
# estimate's quaternion before its Euler angles (rounded, legacy pitch), PWM before rotor speed
CANDIDATES = {
    "attitude": (("stateEstimate.q*", _vars("stateEstimate", ("qx", "qy", "qz", "qw"))),
                 ("stateEstimateZ.quat", "stateEstimateZ.quat"),
                 ("kalman.q*", _vars("kalman", ("q1", "q2", "q3", "q0"))),
                 ("stateEstimate.roll/pitch/yaw", _vars("stateEstimate", ("roll", "pitch", "yaw"))),
                 ("stabilizer.roll/pitch/yaw", _vars("stabilizer", ("roll", "pitch", "yaw")))),
    "position": (("stateEstimate.x/y/z", _vars("stateEstimate", "xyz")),
                 ("stateEstimateZ.x/y/z", _vars("stateEstimateZ", "xyz")),
                 ("kalman.stateX/Y/Z", _vars("kalman", ("stateX", "stateY", "stateZ")))),
    "velocity": (("stateEstimate.vx/vy/vz", _vars("stateEstimate", ("vx", "vy", "vz"))),
                 ("stateEstimateZ.vx/vy/vz", _vars("stateEstimateZ", ("vx", "vy", "vz")))),
    "body_rate": (("gyro.x/y/z", _vars("gyro", "xyz")),
                  ("stateEstimateZ.rate*", _vars("stateEstimateZ", ("rateRoll", "ratePitch", "rateYaw")))),
    "commands": (("motor.m1..m4", _vars("motor", MOTORS)),
                 ("pwm.m1_pwm..m4_pwm", _vars("pwm", [f"{m}_pwm" for m in MOTORS])),
                 ("pwm.m1..m4", _vars("pwm", MOTORS)), ("rpm.m1..m4", _vars("rpm", MOTORS))),
}

DEFAULT = StreamMap(
    name="crazyflie (built-in)",
    streams={channel: AUTO for channel in CANDIDATES},
    world="enu", command_range=(0.0, PWM_MAX), trim_idle=True, clock="log",
)


@dataclasses.dataclass(frozen=True, eq=False)
class Events:
    """The events of one type: ``t`` [N] s since boot; ``values`` [N] records, a field per variable
    (as logged: the firmware's units and types)."""

    id: int
    name: str
    variables: tuple[str, ...]
    t: np.ndarray
    values: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class Log:
    """A decoded file: its event types in header order, and what was left out (``notes``)."""

    source: str
    version: int
    events: tuple[Events, ...]
    notes: tuple[str, ...] = ()


def read(path, *, stream_map=None, skip_bad: bool = False) -> st.Streams:
    """``Streams`` of one micro-SD log, in quadtcn's units (see the module docstring).

    stream_map: a TOML file or ``StreamMap`` over ``DEFAULT``. skip_bad: keep the events before
    damage (with a note) instead of raising. A channel with no source in the log is left out, with
    a note saying why. Raises DataError, one line.
    """
    log = decode(path, skip_bad=skip_bad)
    smap = resolve(stream_map, DEFAULT)
    channels, notes, command_range = {}, list(log.notes), smap.command_range
    for channel, source in smap.streams.items():
        if channel not in st.CHANNELS:
            continue
        if source.strip() == AUTO:
            source = _best(log, channel, notes)
            if source is None:
                continue
            if source.startswith("rpm.") and command_range == DEFAULT.command_range:
                command_range = (0.0, PWM_MAX * RPM)  # uint16 rpm, as rad/s
        channels[channel] = _stream(log, channel, source, smap, notes)
    found = tuple((f"{e.name} ({', '.join(e.variables) or 'no variables'})", len(e.t), st.rate_hz(e.t))
                  for e in log.events)
    return st.Streams(log.source, channels, command_range, smap.trim_idle, smap.max_gap_factor,
                      found=found, notes=tuple(notes))


def _best(log: Log, channel: str, notes: list) -> str | None:
    """The first of the channel's ``CANDIDATES`` logged in one event type with events (a note says
    which and what else was there), or None (a note says what is missing)."""
    def logged(source):
        return any(len(e.t) and all(n in e.variables for n in source.split(",")) for e in log.events)

    present = [(label, source) for label, source in CANDIDATES[channel] if logged(source)]
    order = ", ".join(label for label, _ in CANDIDATES[channel])
    if not present:
        notes.append(f"{log.source}: {LACKING[channel]}: none of {order} is logged")
        return None
    also = f"; also logged: {', '.join(label for label, _ in present[1:])}" if len(present) > 1 else ""
    notes.append(f"{log.source}: {channel} from {present[0][0]} (quadtcn's order: {order}{also})")
    return present[0][1]


def decode(path, *, skip_bad: bool = False) -> Log:
    """Every event of the file at ``path``, grouped by type. Raises DataError (see ``read``)."""
    source = str(path)
    try:
        data = Path(path).read_bytes()
    except OSError as error:
        raise DataError(f"{source}: cannot read ({error.strerror or error})") from None
    if not data or data[0] != MAGIC:
        raise DataError(f"{source}: not a Crazyflie micro-SD log (first byte is not 0x{MAGIC:02X})")
    version, types, start = _header(data, source)
    stamp, tick_s = VERSIONS[version]
    crc_ok = len(data) >= start + 4 and zlib.crc32(data[:-4]) == struct.unpack_from("<I", data, len(data) - 4)[0]
    end = len(data) - 4 if crc_ok else len(data)
    chunks, stop, count, why = _scan(data, start, end, types, 2 + np.dtype(stamp).itemsize)
    problem, ending = _problem(data, stop, count, why, crc_ok, end, types)
    notes = ()
    if ending:
        notes = (f"{source}: {problem}: logging stopped mid-write; read the {count} whole events before it",)
    elif problem:
        if not skip_bad:
            raise DataError(f"{source}: {problem}; --skip-bad (skip_bad=True) keeps the events before it")
        notes = (f"{source}: {problem}; kept the {count} whole events read up to there",)
    events = tuple(_events(eid, name, variables, dtype, chunks[eid], stamp, tick_s)
                   for eid, (name, variables, dtype) in types.items())
    return Log(source, version, events, notes)


# ---------------------------------------------------------------- the file's layout


def _header(data: bytes, source: str) -> tuple[int, dict, int]:
    """(version, {event id: (name, variables, record dtype)}, the first event's byte)."""
    pos = 1
    try:
        version, count = struct.unpack_from("<HH", data, pos)
        pos += 4
        if version not in VERSIONS:
            raise DataError(f"{source}: unsupported Crazyflie log version {version} (supported: "
                            f"{', '.join(map(str, VERSIONS))})")
        types = {}
        for _ in range(count):
            (eid,) = struct.unpack_from("<H", data, pos)
            name, pos = _text(data, pos + 2)
            (size,) = struct.unpack_from("<H", data, pos)
            pos += 2
            fields = []
            for _ in range(size):
                text, pos = _text(data, pos)
                fields.append(_field(text, name, source))
            names = [f[0] for f in fields]
            if eid in types or len(set(names)) < len(names):
                raise DataError(f"{source}: corrupted header: event type {name} (id {eid}) or one of "
                                "its variables declared twice")
            types[eid] = (name, tuple(names), np.dtype(fields))
    except (struct.error, IndexError):
        raise DataError(f"{source}: truncated at byte {len(data)} (in the header)") from None
    return version, types, pos


def _text(data: bytes, pos: int) -> tuple[str, int]:
    """The NUL-ended string at ``pos`` and the byte after its NUL."""
    end = data.find(b"\0", pos)
    if end < 0:
        raise IndexError(pos)
    return data[pos:end].decode("utf-8", errors="replace"), end + 1


def _field(text: str, event: str, source: str) -> tuple[str, str]:
    """("gyro.x", numpy type) of a header entry "gyro.x(f)"."""
    if len(text) < 4 or text[-3] != "(" or text[-1] != ")" or text[-2] not in TYPES:
        raise DataError(f"{source}: corrupted header: variable {text!r} of event type {event} "
                        f"(expected name(T), T one of {''.join(TYPES)})")
    return text[:-3], TYPES[text[-2]]


def _scan(data: bytes, pos: int, end: int, types: dict, head: int):
    """Walk the events from ``pos`` to ``end``: ({id: [record bytes]}, stop byte, events read, why
    it stopped: None at ``end``, "incomplete" or "unknown id")."""
    sizes = {eid: head + dtype.itemsize for eid, (_, _, dtype) in types.items()}
    chunks = {eid: [] for eid in types}
    view, count = memoryview(data), 0
    while pos < end:
        if end - pos < head:
            return chunks, pos, count, "incomplete"
        eid = data[pos] | data[pos + 1] << 8
        size = sizes.get(eid)
        if size is None:
            return chunks, pos, count, "unknown id"
        if pos + size > end:
            return chunks, pos, count, "incomplete"
        chunks[eid].append(view[pos:pos + size])
        pos += size
        count += 1
    return chunks, pos, count, None


def _problem(data: bytes, stop: int, count: int, why, crc_ok: bool, end: int, types: dict):
    """(what is wrong with the events or None, whether it is only how a log ends: no CRC, or an
    incomplete last event), from where the scan stopped and the CRC."""
    event = f"(event {count + 1})"
    if why == "unknown id":
        eid = data[stop] | data[stop + 1] << 8
        return f"corrupted at byte {stop} {event}: unknown event id {eid}", False
    if crc_ok:
        return (None if why is None else f"corrupted at byte {stop} {event}: the last event overruns the CRC"), False
    if why is None:
        return f"ends at byte {stop} (after event {count}) without its CRC", True
    # every event whole, then 4 bytes: the CRC, which does not match (unless they start an event)
    if end - stop == 4 and (data[stop] | data[stop + 1] << 8) not in types:
        stored, computed = struct.unpack_from("<I", data, stop)[0], zlib.crc32(data[:stop])
        return f"corrupted: CRC mismatch (stored 0x{stored:08x}, computed 0x{computed:08x})", False
    return f"ends at byte {stop} {event} in an incomplete event ({end - stop} bytes), without its CRC", True


def _events(eid: int, name: str, variables: tuple, dtype: np.dtype, chunks: list, stamp: str,
            tick_s: float) -> Events:
    """One event type's records from their raw bytes (id, timestamp, values)."""
    # "#" cannot start a firmware variable name, so the two head fields never meet a variable
    layout = np.dtype([("#id", "<u2"), ("#t", stamp)] + dtype.descr)
    records = np.frombuffer(b"".join(chunks), dtype=layout)
    return Events(eid, name, variables, records["#t"].astype(np.float64) * tick_s, records)


# ---------------------------------------------------------------- streams


def _stream(log: Log, channel: str, source: str, smap: StreamMap, notes: list) -> st.Stream:
    """The channel's stream from the variables ``source`` names, in quadtcn's units and frames."""
    events, names = _locate(log, channel, source, notes)
    kind = {3: "euler", 1: "packed"}.get(len(names), channel) if channel == "attitude" else channel
    want = {"attitude": "4 (x y z w), 3 (roll pitch yaw) or 1 (packed)",
            "commands": f"at least {max(smap.motors) + 1} (motors {list(smap.motors)})"}.get(channel, "3")
    fits = {"attitude": len(names) in (1, 3, 4), "commands": len(names) > max(smap.motors)}.get(channel, len(names) == 3)
    if not fits:
        raise DataError(f"{log.source}: {channel} from {source!r}: {len(names)} variables, expected {want}")
    usual = USUAL[kind]
    guessed = [n for n in names if n not in SCALES]
    if guessed:
        notes.append(f"{log.source}: {', '.join(guessed)} taken in {USUAL_UNIT[kind]} (a variable quadtcn "
                     "does not know the unit of)")
    scale = np.array([SCALES.get(n, usual[min(i, len(usual) - 1)]) for i, n in enumerate(names)])
    if kind == "packed":
        values = quat_decompress(events.values[names[0]])
    else:
        values = np.stack([events.values[n].astype(np.float64) for n in names], axis=1) * scale
    values = _convert(kind, values, smap)
    return st.Stream(f"{events.name}: {','.join(names)}", events.t, values)


def _locate(log: Log, channel: str, source: str, notes: list) -> tuple[Events, list[str]]:
    """The event type holding every variable of ``source`` ("[EVENT:]VAR,VAR,...") and the names."""
    event, _, listed = source.rpartition(":")
    names = [n.strip() for n in listed.split(",") if n.strip()]
    pool = [e for e in log.events if e.name == event.strip()] if event else list(log.events)
    if event and not pool:
        raise DataError(f"{log.source}: {channel}: no event type {event!r} in the log "
                        f"(found: {', '.join(e.name for e in log.events)})")
    for name in names:
        if not any(name in e.variables for e in pool):
            found = "; ".join(f"{e.name}: {', '.join(e.variables) or '-'}" for e in pool)
            raise DataError(f"{log.source}: {channel}: variable {name} is not in the log (found {found})")
    holding = [e for e in pool if all(n in e.variables for n in names)]
    if not holding:
        where = ", ".join(f"{n} in {'/'.join(e.name for e in pool if n in e.variables)}" for n in names)
        raise DataError(f"{log.source}: {channel}: its variables are in different event types ({where}); "
                        "a channel's variables must be logged together: name one as 'EVENT:VAR,...'")
    chosen = max(holding, key=lambda e: (len(e.t) > 0, e.name == FIXED_FREQUENCY, len(e.t)))
    if len(holding) > 1:
        others = ", ".join(e.name for e in holding if e is not chosen)
        notes.append(f"{log.source}: {channel} from {chosen.name} (also in {others}; "
                     f"'{others.split(', ')[0]}:{','.join(names)}' in a stream map takes that one)")
    return chosen, names


def _convert(kind: str, values: np.ndarray, smap: StreamMap) -> np.ndarray:
    """[N, k] scaled values to the channel: quaternions x y z w body to world, commands by motor."""
    if kind == "euler":
        values = st.quaternion_from_euler(values)
    if kind in ("euler", "attitude", "packed"):
        norm = np.linalg.norm(values, axis=1, keepdims=True)
        values = np.where(norm > 0, values, np.nan)  # all zeros is no attitude: left out (checked)
        if smap.world == "ned":
            values = st.quaternion_from_ned_frd(values[:, [3, 0, 1, 2]])
        return values
    if kind == "commands":
        return values[:, list(smap.motors)]
    return st.from_ned_frd(values) if smap.world == "ned" else values


def quat_decompress(packed: np.ndarray) -> np.ndarray:
    """[N] packed quaternions (``quatcompress.h``) to [N, 4] x y z w.

    The top 2 bits index the largest element (taken positive, from the unit norm); the other three
    follow, last index in the lowest bits, each a sign bit and 9 bits of magnitude / (1 / sqrt 2).
    """
    rest = np.asarray(packed).astype(np.int64) & 0xFFFFFFFF  # the firmware's int32 logged as uint32
    largest = rest >> 30
    quat = np.zeros((rest.size, 4))
    for i in (3, 2, 1, 0):
        packed_here = largest != i
        value = np.sqrt(0.5) * (rest & 511) / 511 * np.where((rest >> 9) & 1, -1.0, 1.0)
        quat[:, i] = np.where(packed_here, value, 0.0)
        rest = np.where(packed_here, rest >> 10, rest)
    rows = np.arange(rest.size)
    quat[rows, largest] = np.sqrt(np.maximum(1.0 - (quat**2).sum(axis=1), 0.0))
    return quat
