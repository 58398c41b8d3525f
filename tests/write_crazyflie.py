"""Write a quadtcn ``Flight`` as a Crazyflie micro-SD card log, the way the deck's firmware does
(``src/deck/drivers/src/usddeck.c``: little-endian; magic 0xBC, uint16 version, uint16 event type
count, each type's uint16 id, NUL-ended name, uint16 variable count and "group.name(T)" NUL-ended
entries; then events of uint16 id, uint64 us timestamp (uint32 ms in version 1) and the values; a
CRC-32 of it all at the end), in the firmware's units (``FIXED``), for the format's tests.

The logger's clock jitters: each step is ``period_s`` times (1 + ``jitter`` x a standard normal).
Options make the bad files a reader meets: cut short, a byte flipped, a variable left out, the
clock stepping back.
"""

from __future__ import annotations

import dataclasses
import struct
import zlib
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from quadtcn.data.flight import Flight

PWM_MAX = 65535
PERIOD_S = 0.00988  # the fixed-frequency log's step in real logs (about 101 Hz)
BOOT_S = 12.5  # the first event's time since the Crazyflie booted
FIXED_FREQUENCY_ID = 0xFFFF
# The fixed-frequency event's variables (the firmware's limit: 20 an event) and struct types, by
# logging setup: the state full (``quaternion``: quaternion and Euler angles; ``euler``: Euler
# angles only) or compressed (``stateEstimateZ``: mm, mm/s, packed quaternion, mrad/s, no gyro),
# and the motors as ``motor.m1``, ``pwm.m1_pwm`` (uint32), ``pwm.m1`` or ``rpm.m1``.
STATES = {
    "quaternion": (tuple((f"stateEstimate.q{a}", "f") for a in "xyzw")
                   + tuple((f"stateEstimate.{a}", "f") for a in ("roll", "pitch", "yaw", "x", "y", "z", "vx", "vy", "vz"))
                   + tuple((f"gyro.{a}", "f") for a in "xyz")),
    "euler": (tuple((f"stateEstimate.{a}", "f") for a in ("roll", "pitch", "yaw", "x", "y", "z", "vx", "vy", "vz"))
              + tuple((f"gyro.{a}", "f") for a in "xyz")),
    "compressed": (tuple((f"stateEstimateZ.{a}", "h") for a in ("x", "y", "z", "vx", "vy", "vz"))
                   + (("stateEstimateZ.quat", "I"),)
                   + tuple((f"stateEstimateZ.{a}", "h") for a in ("rateRoll", "ratePitch", "rateYaw"))),
}
MOTORS = {"motor": ("motor.m{}", "H"), "pwm_pwm": ("pwm.m{}_pwm", "I"), "pwm": ("pwm.m{}", "H"), "rpm": ("rpm.m{}", "H")}


def fixed_variables(state: str = "quaternion", motors: str = "motor") -> tuple[tuple[str, str], ...]:
    """The fixed-frequency event's (variable, struct type) for one logging setup (``STATES``, ``MOTORS``)."""
    name, code = MOTORS[motors]
    return STATES[state] + tuple((name.format(i), code) for i in range(1, 5))


FIXED = fixed_variables()
# Extra event types (id, name, variables: payload first, no group, then log variables, period s).
EXTRA = ((11, "estGyroscope", (("gyro.x", "f"), ("gyro.y", "f"), ("gyro.z", "f")), 0.002),
         (3, "estDistance", (("id", "B"), ("distance", "e"), ("range.zrange", "H")), 0.04))


@dataclasses.dataclass(frozen=True)
class Written:
    """What was written: ``starts`` [K] byte of each event, ``ids`` [K] its event id, ``t`` [K] its
    timestamp (s since boot, as stored), ``fixed_t`` the fixed-frequency events' times (s), ``size``
    the file's bytes."""

    path: Path
    starts: np.ndarray
    ids: np.ndarray
    t: np.ndarray
    fixed_t: np.ndarray
    size: int


def log_times(flight: Flight, period_s: float, jitter: float, seed: int) -> np.ndarray:
    """[K] jittered log times (s, the flight's clock) from ``flight.t[0]`` up to its end."""
    rng = np.random.default_rng(seed)
    count = int((flight.t[-1] - flight.t[0]) / period_s * 1.2) + 2
    steps = period_s * (1.0 + jitter * rng.standard_normal(count))
    t = flight.t[0] + np.concatenate([[0.0], np.cumsum(steps)])
    return t[t <= flight.t[-1]]


def firmware_values(flight: Flight, t: np.ndarray, command_scale: float = PWM_MAX) -> dict[str, np.ndarray]:
    """name -> [K] value at times ``t`` (a cubic spline of the flight) in the firmware's units:
    quaternion x y z w body to world, Euler deg with the legacy pitch (-pitch: kalman_core.c stores
    ``-pitch * RAD_TO_DEG``), m, m/s, gyro deg/s, motors PWM (u * command_scale, rounded)."""
    spline = CubicSpline(flight.t, flight.table()[:, 1:], axis=0)
    roll, pitch, yaw, x, y, z, p, q, r, vx, vy, vz, *u = spline(t).T
    quat = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1)).as_quat()
    out = {f"stateEstimate.q{a}": quat[:, i] for i, a in enumerate("xyzw")}
    out.update({"stateEstimate.roll": np.degrees(roll), "stateEstimate.pitch": -np.degrees(pitch),
                "stateEstimate.yaw": np.degrees(yaw)})
    out.update(zip((f"stateEstimate.{a}" for a in ("x", "y", "z", "vx", "vy", "vz")), (x, y, z, vx, vy, vz)))
    out.update(zip(("gyro.x", "gyro.y", "gyro.z"), np.degrees([p, q, r])))
    for name, _ in MOTORS.values():
        out.update({name.format(i + 1): np.clip(np.round(np.asarray(u[i]) * command_scale), 0, PWM_MAX) for i in range(4)})
    # stateEstimateZ as stabilizer.c's compressState: mm, mm/s, mrad/s (pitch rate inverted), packed quaternion
    out.update({f"stateEstimateZ.{a}": v * 1000 for a, v in zip(("x", "y", "z", "vx", "vy", "vz"), (x, y, z, vx, vy, vz))})
    out.update({"stateEstimateZ.rateRoll": p * 1000, "stateEstimateZ.ratePitch": -q * 1000, "stateEstimateZ.rateYaw": r * 1000})
    out["stateEstimateZ.quat"] = np.array([quatcompress(row) for row in quat], dtype=np.uint64)
    out.update({"id": np.full(len(t), 7), "distance": z, "range.zrange": np.clip(z * 1000, 0, PWM_MAX)})
    return out


def quatcompress(quat_xyzw) -> int:
    """One x y z w unit quaternion packed as quatcompress.h's ``quatcompress`` does (float32 there)."""
    q = np.asarray(quat_xyzw, dtype=np.float32)
    largest = int(np.argmax(np.abs(q)))  # the first of equal magnitudes, as the firmware's strict >
    negate = q[largest] < 0
    packed = largest
    for i in range(4):
        if i != largest:
            negative = int((q[i] < 0) ^ negate)
            magnitude = int(np.float32(511) * (abs(q[i]) / np.float32(np.sqrt(0.5))) + np.float32(0.5))
            packed = (packed << 10) | (negative << 9) | magnitude
    return packed


def write_log(path, flight: Flight, *, period_s: float = PERIOD_S, jitter: float = 0.01, seed: int = 0,
              version: int = 2, state: str = "quaternion", motors: str = "motor",
              omit: tuple[str, ...] = (), extra: bool = False, backwards_at: int | None = None,
              truncate_at: int | None = None, corrupt_at: int | None = None,
              command_scale: float = PWM_MAX) -> Written:
    """Write ``flight`` to ``path`` as a micro-SD log.

    version: 2 (uint64 us stamps) or 1 (uint32 ms). state, motors: the logging setup
    (``fixed_variables``). omit: variables left out of the fixed-frequency event. extra: also the
    ``EXTRA`` event types.
    backwards_at: the K-th fixed-frequency event (0-based) stamped 3 ms before the one ahead of it.
    truncate_at: keep only that many bytes (no CRC then, as when the power goes). corrupt_at: flip
    every bit of that byte after the CRC is computed.
    """
    fixed_t = log_times(flight, period_s, jitter, seed)
    if backwards_at is not None:
        fixed_t[backwards_at] = fixed_t[backwards_at - 1] - 0.003
    fixed = tuple((name, code) for name, code in fixed_variables(state, motors) if name not in omit)
    types = [(FIXED_FREQUENCY_ID, "fixedFrequency", fixed, fixed_t)]
    if extra:
        types += [(eid, name, variables, log_times(flight, step, jitter, seed + eid))
                  for eid, name, variables, step in EXTRA]
    head = _header(version, types)
    body, starts, ids, stamps = _events(types, flight, command_scale, version, len(head))
    data = head + body
    data += struct.pack("<I", zlib.crc32(data))
    if truncate_at is not None:
        data = data[:truncate_at]
    if corrupt_at is not None:
        data = data[:corrupt_at] + bytes([data[corrupt_at] ^ 0xFF]) + data[corrupt_at + 1:]
    Path(path).write_bytes(data)
    return Written(Path(path), starts, ids, stamps, stamps[ids == FIXED_FREQUENCY_ID], len(data))


def _header(version: int, types) -> bytes:
    """Magic, version, event type count, then each type's id, name and "group.name(T)" entries."""
    out = struct.pack("<BHH", 0xBC, version, len(types))
    for eid, name, variables, _ in types:
        out += struct.pack("<H", eid) + name.encode() + b"\0" + struct.pack("<H", len(variables))
        out += b"".join(f"{variable}({code})".encode() + b"\0" for variable, code in variables)
    return out


def _events(types, flight: Flight, command_scale: float, version: int, offset: int):
    """(bytes of every event in time order, [K] start byte, [K] id, [K] time s since boot); the
    first fixed-frequency event is at ``BOOT_S``."""
    rows = []
    tick = 1e-6 if version == 2 else 1e-3
    origin = types[0][3][0]
    for eid, _, variables, t in types:
        values = firmware_values(flight, t, command_scale)
        stamp_s = BOOT_S + t - origin
        pack = struct.Struct("<H" + ("Q" if version == 2 else "I") + "".join(c for _, c in variables))
        ticks = np.round(stamp_s / tick).astype(np.int64)
        for k in range(len(t)):
            fields = [int(values[v][k]) if c in "BbHhIi" else float(values[v][k]) for v, c in variables]
            rows.append((stamp_s[k], eid, pack.pack(eid, int(ticks[k]), *fields), ticks[k]))
    order = _merge(rows)
    chunks = [rows[i][2] for i in order]
    starts = offset + np.concatenate([[0], np.cumsum([len(c) for c in chunks])[:-1]]).astype(int)
    return b"".join(chunks), starts, np.array([rows[i][1] for i in order]), np.array([rows[i][3] * tick for i in order])


def _merge(rows) -> list[int]:
    """Row indices in the order the events happened; each type's own order is kept (so a stamp
    that steps back stays where it was logged)."""
    by_type: dict[int, list[int]] = {}
    for i, row in enumerate(rows):
        by_type.setdefault(row[1], []).append(i)
    times = {eid: np.maximum.accumulate([rows[i][0] for i in idx]) for eid, idx in by_type.items()}
    keyed = [(times[eid][j], eid != FIXED_FREQUENCY_ID, i) for eid, idx in by_type.items() for j, i in enumerate(idx)]
    return [i for *_, i in sorted(keyed)]
