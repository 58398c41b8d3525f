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

A stream map source is a comma-separated list of variables, optionally led by an event type:
``"stateEstimate.x,stateEstimate.y,stateEstimate.z"`` or ``"estPose:locSrv.x,locSrv.y,locSrv.z"``.
A channel's variables are timestamped together, so they must come from one event type (different
events have different clocks; nothing is interpolated across them): without a leading event
type the one holding all of them is taken, ``fixedFrequency`` first, else the one with the most
events (a note names the others); variables split over event types are a DataError.

Units (``SCALES``: the firmware's log variables, to SI): attitude is 4 variables x y z w
(``stateEstimate.q*``: body to world, not adjusted for the legacy frame; for ``kalman.q0..q3``,
w first, list ``kalman.q1,kalman.q2,kalman.q3,kalman.q0``) or 3 Euler angles roll pitch yaw in
degrees in the legacy CF2 convention, pitch inverted (``stateEstimate.pitch`` = -pitch: the
estimators store ``-pitch * RAD_TO_DEG``); ``gyro.*`` deg/s; ``stateEstimate.x``... m,
``stateEstimate.vx``... m/s (world); ``stateEstimateZ`` mm, mm/s and mrad/s (its ``ratePitch``
inverted too); ``range.zrange`` mm; ``motor.m1``... PWM 0..65535. A variable not in ``SCALES``
is taken in its channel's usual unit (deg and deg/s, m, m/s, as logged), with a note. The
Crazyflie's world is z up and its body x forward, y left, z up: quadtcn's own frames (``world =
"enu"``); with ``world = "ned"`` the map's variables are taken as NED / FRD and turned. One clock
(the log's), so ``[time] clock`` does not apply.
"""

from __future__ import annotations

import dataclasses
import struct
import zlib
from pathlib import Path

import numpy as np

from .. import streams as st
from ..errors import DataError
from .streammap import StreamMap, resolve

MAGIC = 0xBC
# version -> (type of an event's timestamp, seconds per tick)
VERSIONS = {1: ("<u4", 1e-3), 2: ("<u8", 1e-6)}
FIXED_FREQUENCY = "fixedFrequency"
TYPES = {"B": "u1", "b": "i1", "H": "<u2", "h": "<i2", "I": "<u4", "i": "<i4", "f": "<f4", "e": "<f2"}
DEG = np.pi / 180.0
# log variable -> factor to quadtcn's units (and sign, for the legacy pitch)
SCALES = {
    **{f"stateEstimate.{a}": 1.0 for a in ("qx", "qy", "qz", "qw", "x", "y", "z", "vx", "vy", "vz")},
    **{f"kalman.q{i}": 1.0 for i in range(4)},
    **{f"{g}.{a}": DEG for g in ("stateEstimate", "stabilizer") for a in ("roll", "yaw")},
    "stateEstimate.pitch": -DEG, "stabilizer.pitch": -DEG,
    **{f"gyro.{a}": DEG for a in "xyz"},
    **{f"stateEstimateZ.{a}": 1e-3 for a in ("x", "y", "z", "vx", "vy", "vz", "rateRoll", "rateYaw")},
    "stateEstimateZ.ratePitch": -1e-3, "range.zrange": 1e-3,
    **{f"motor.m{i}": 1.0 for i in range(1, 5)},
}
# channel -> the factor of a variable not in SCALES (Euler: roll, pitch, yaw as the stabilizer logs them)
USUAL = {"euler": (DEG, -DEG, DEG), "body_rate": (DEG,) * 3, "position": (1.0,) * 3,
         "velocity": (1.0,) * 3, "commands": (1.0,) * 4, "attitude": (1.0,) * 4}
USUAL_UNIT = {"euler": "deg, legacy pitch", "body_rate": "deg/s", "position": "m", "velocity": "m/s",
              "commands": "as logged", "attitude": "unit quaternion"}

DEFAULT = StreamMap(
    name="crazyflie (built-in)",
    streams={
        "attitude": "stateEstimate.qx,stateEstimate.qy,stateEstimate.qz,stateEstimate.qw",
        "position": "stateEstimate.x,stateEstimate.y,stateEstimate.z",
        "velocity": "stateEstimate.vx,stateEstimate.vy,stateEstimate.vz",
        "body_rate": "gyro.x,gyro.y,gyro.z",
        "commands": "motor.m1,motor.m2,motor.m3,motor.m4",
    },
    world="enu", command_range=(0.0, 65535.0), trim_idle=True, clock="log",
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
    a truncation or corruption (with a note) instead of raising. Raises DataError, one line.
    """
    log = decode(path, skip_bad=skip_bad)
    smap = resolve(stream_map, DEFAULT)
    channels, notes = {}, list(log.notes)
    for channel, source in smap.streams.items():
        if channel in st.CHANNELS:
            channels[channel] = _stream(log, channel, source, smap, notes)
    found = tuple((e.name, len(e.t), st.rate_hz(e.t)) for e in log.events)
    return st.Streams(log.source, channels, smap.command_range, smap.trim_idle, smap.max_gap_factor,
                      found=found, notes=tuple(notes))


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
    problem = _problem(data, stop, count, why, crc_ok, end)
    notes = ()
    if problem:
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


def _problem(data: bytes, stop: int, count: int, why, crc_ok: bool, end: int) -> str | None:
    """What is wrong with the events (None: nothing), from where the scan stopped and the CRC."""
    event = f"(event {count + 1})"
    if why == "unknown id":
        eid = data[stop] | data[stop + 1] << 8
        return f"corrupted at byte {stop} {event}: unknown event id {eid}"
    if crc_ok:
        return None if why is None else f"corrupted at byte {stop} {event}: the last event overruns the CRC"
    if why is None:
        return f"truncated at byte {stop} (after event {count}): the file ends without its CRC"
    if end - stop == 4:  # every event whole, then 4 bytes: the CRC, which does not match
        stored, computed = struct.unpack_from("<I", data, stop)[0], zlib.crc32(data[:stop])
        return f"corrupted: CRC mismatch (stored 0x{stored:08x}, computed 0x{computed:08x})"
    return f"truncated at byte {stop} {event}: the last event is incomplete ({end - stop} bytes)"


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
    kind = "euler" if channel == "attitude" and len(names) == 3 else channel
    want = {"attitude": "4 (x y z w) or 3 (roll pitch yaw)",
            "commands": f"at least {max(smap.motors) + 1} (motors {list(smap.motors)})"}.get(channel, "3")
    fits = {"attitude": len(names) in (3, 4), "commands": len(names) > max(smap.motors)}.get(channel, len(names) == 3)
    if not fits:
        raise DataError(f"{log.source}: {channel} from {source!r}: {len(names)} variables, expected {want}")
    usual = USUAL[kind]
    guessed = [n for n in names if n not in SCALES]
    if guessed:
        notes.append(f"{log.source}: {', '.join(guessed)} taken in {USUAL_UNIT[kind]} (a variable quadtcn "
                     "does not know the unit of)")
    scale = np.array([SCALES.get(n, usual[min(i, len(usual) - 1)]) for i, n in enumerate(names)])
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
    chosen = max(holding, key=lambda e: (e.name == FIXED_FREQUENCY, len(e.t)))
    if len(holding) > 1:
        others = ", ".join(e.name for e in holding if e is not chosen)
        notes.append(f"{log.source}: {channel} from {chosen.name} (also in {others}; "
                     f"'{others.split(', ')[0]}:{','.join(names)}' in a stream map takes that one)")
    return chosen, names


def _convert(kind: str, values: np.ndarray, smap: StreamMap) -> np.ndarray:
    """[N, k] scaled values to the channel: quaternions x y z w body to world, commands by motor."""
    if kind == "euler":
        values = st.quaternion_from_euler(values)
    if kind in ("euler", "attitude"):
        norm = np.linalg.norm(values, axis=1, keepdims=True)
        values = np.where(norm > 0, values, np.nan)  # all zeros is no attitude: left out (checked)
        if smap.world == "ned":
            values = st.quaternion_from_ned_frd(values[:, [3, 0, 1, 2]])
        return values
    if kind == "commands":
        return values[:, list(smap.motors)]
    return st.from_ned_frd(values) if smap.world == "ned" else values
