"""Write a quadtcn ``Flight`` as a genuine ArduPilot DataFlash ``.bin`` log, packed by hand.

The layout is ArduPilot's: every message is ``0xA3 0x95 type payload``, little endian; the FMT of
FMT itself (type 128) comes first, then an FMT (and an FMTU naming the instance column ``#``) for
each message type, then the messages in time order. Formats and units are those of ArduCopter 4.x
(``libraries/*/LogStructure.h``): ATT ``QffffffB`` in degrees (or 3.x's ``QccccCCCC``,
centi-degrees), XKF1 ``QBccCfffffffccce`` (angles in centi-degrees, NED m and m/s), XKQ
``QBffff`` (FRD-to-NED quaternion, scalar first), IMU ``QBffffffIIfBBHH`` (FRD rad/s), RATE
(FRD deg/s), RCOU ``Q`` + 14 ``H`` (PWM us). This file converts quadtcn's frames back to NED / FRD
on its own (scipy rotations, not quadtcn's helpers), so the reader is checked against it.

Each message type has its own rate with jitter (IMU 400 Hz, ATT 100 Hz, XKF1 50 Hz, RCOU 200 Hz by
default); IMU and XKF1 carry two instances, the second one offset so a reader that mixes them
fails. Options make the bad files: cut the end off, leave a type out, run one clock backwards.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from quadtcn.data.flight import Flight

# DataFlash format character -> (struct code, scale: the stored integer is value * scale)
CHARS = {"b": ("b", None), "B": ("B", None), "M": ("b", None), "h": ("h", None), "H": ("H", None),
         "i": ("i", None), "I": ("I", None), "f": ("f", None), "d": ("d", None), "q": ("q", None),
         "Q": ("Q", None), "n": ("4s", None), "N": ("16s", None), "Z": ("64s", None),
         "c": ("h", 100), "C": ("H", 100), "e": ("i", 100), "E": ("I", 100), "L": ("i", 10_000_000)}
# name -> (type id, format, columns, FMTU units: '#' marks the instance column, '-' none)
FORMATS = {
    "FMT": (128, "BBnNZ", "Type,Length,Name,Format,Columns", None),
    "FMTU": (177, "QBNN", "TimeUS,FmtType,UnitIds,MultIds", None),
    "ATT": (57, "QffffffB", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,AEKF", "sddddhh-"),
    "XKF1": (71, "QBccCfffffffccce", "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD,GX,GY,GZ,OH",
             "s#ddhnnnnmmmkkkm"),
    "XKQ": (79, "QBffff", "TimeUS,C,Q1,Q2,Q3,Q4", "s#????"),
    "IMU": (91, "QBffffffIIfBBHH", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ,EG,EA,T,GH,AH,GHz,AHz",
            "s#EEEooo--O--zz"),
    "RATE": (93, "Qffffffffffff", "TimeUS,RDes,R,ROut,PDes,P,POut,YDes,Y,YOut,ADes,A,AOut", "skk-kk-kk-oo-"),
    "RCOU": (34, "Q" + "H" * 14, "TimeUS," + ",".join(f"C{k}" for k in range(1, 15)), "s" + "Y" * 14),
}
# ArduCopter 3.x: centi-degrees in int16 / uint16 (pymavlink scales them back to degrees).
ATT_CENTI = (57, "QccccCCCC", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw", "sddddhh--")
MULTI = ("IMU", "XKF1", "XKQ")  # written with two instances (rows of pairs), instance column second
RATES_HZ = {"IMU": 400.0, "ATT": 100.0, "XKF1": 50.0, "XKQ": 50.0, "RATE": 100.0, "RCOU": 200.0}
JITTER = 0.2  # default: time stamps move by up to this fraction of their period
BOOT_S = 12.5  # the log starts this long after boot (TimeUS does not start at 0)
D = np.diag([1.0, -1.0, -1.0])  # quadtcn z-up world / FLU body <-> NED / FRD: the half turn about x


def pack(name: str, values, formats=FORMATS) -> bytes:
    """One message: header, type id, then ``values`` in the columns' units (scaled and packed)."""
    mtype, fmt, _, _ = formats[name]
    if len(values) != len(fmt):
        raise ValueError(f"{name}: {len(values)} values for format {fmt}")
    codes, out = "<", []
    for char, value in zip(fmt, values):
        code, scale = CHARS[char]
        codes += code
        if code.endswith("s"):
            value = value.encode("ascii") if isinstance(value, str) else value
        elif scale is not None:
            value = int(round(value * scale))
        elif code in "fd":
            value = float(value)
        else:
            value = int(value)
        out.append(value)
    return bytes([0xA3, 0x95, mtype]) + struct.pack(codes, *out)


def fmt_message(name: str, formats=FORMATS) -> bytes:
    """The FMT message that defines ``name`` (its Length counts the 3 header bytes)."""
    mtype, fmt, columns, _ = formats[name]
    length = 3 + struct.calcsize("<" + "".join(CHARS[c][0] for c in fmt))
    return pack("FMT", (mtype, length, name, fmt, columns))


def write_bin(flight: Flight, path, *, types=("ATT", "XKF1", "IMU", "RCOU"), seed: int = 0,
              jitter: float = JITTER, att_centi: bool = False, pwm_range=(1000.0, 2000.0), u_range=(0.0, 1.0),
              truncate: int = 0, backwards: str | None = None) -> Path:
    """Write ``flight`` (quadtcn frames, commands in ``u_range``) to ``path`` as a DataFlash log.

    types: the message types written (leave one out for a missing-message log; add XKQ, RATE).
    jitter: each time stamp moves by up to this fraction of its type's period.
    att_centi: ATT in ArduCopter 3.x's centi-degree format instead of 4.x's float degrees.
    truncate: cut this many bytes off the end. backwards: the type whose clock steps back mid-log.
    """
    formats = dict(FORMATS, ATT=ATT_CENTI) if att_centi else FORMATS
    rng = np.random.default_rng(seed)
    records = []  # (time s for the file order, name, values)
    for name in types:
        t = _times(flight, RATES_HZ[name], jitter, rng)
        rows = _ROWS[name](flight, t)
        if name == "RCOU":
            rows = _pwm(rows, u_range, pwm_range)
        if name == "ATT":  # 4.x: AEKF (3 = EKF3); 3.x: ErrRP, ErrYaw
            rows = [(*row, *((0, 0) if att_centi else (3,))) for row in rows]
        stamps = np.round((BOOT_S + t) * 1e6)
        if name == backwards:  # the file order stays; only the clock goes back (two steps)
            stamps[len(t) // 2] -= 2e6 / RATES_HZ[name]
        for time, stamp, row in zip(t, stamps, rows):
            for instance, values in enumerate(row if name in MULTI else [row]):
                head = (stamp, instance) if name in MULTI else (stamp,)
                records.append((time, name, head + tuple(values)))
    records.sort(key=lambda r: r[0])  # stable: instance 0 before 1
    data = b"".join(fmt_message(n, formats) for n in ("FMT", "FMTU") + tuple(types))
    data += b"".join(pack("FMTU", (BOOT_S * 1e6, formats[n][0], formats[n][3], "-" * len(formats[n][3])),
                          formats) for n in types)
    data += b"".join(pack(name, values, formats) for _, name, values in records)
    path = Path(path)
    path.write_bytes(data[:len(data) - truncate])
    return path


def write_messages(path, messages, formats=FORMATS) -> Path:
    """A log of the given ``(name, values)`` messages in that order, after the FMT of each type."""
    names = ["FMT"] + sorted({name for name, _ in messages})
    data = b"".join(fmt_message(n, formats) for n in names)
    path = Path(path)
    path.write_bytes(data + b"".join(pack(name, values, formats) for name, values in messages))
    return path


def _times(flight: Flight, rate_hz: float, jitter: float, rng) -> np.ndarray:
    """[M] s: one type's sample times inside the flight, ``rate_hz`` with jitter."""
    start, stop = float(flight.t[0]), float(flight.t[-1])
    t = start + np.arange(int((stop - start) * rate_hz) + 1) / rate_hz
    t = t + rng.uniform(-jitter, jitter, t.shape) / rate_hz
    return t[(t >= start) & (t <= stop)]


def _rotations(flight: Flight, t: np.ndarray) -> Rotation:
    """Body (FRD) to NED rotations at ``t``: slerp of the flight's, then R' = D R D."""
    r = Rotation.from_euler("ZYX", flight.euler[:, ::-1])
    flu = Slerp(flight.t, r)(t)
    return Rotation.from_matrix(D @ flu.as_matrix() @ D)


def _lerp(flight: Flight, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, flight.t, column) for column in values.T], axis=1)


def _euler_deg(flight, t):
    """[M, 3] roll, pitch, yaw (deg, yaw in 0..360 as ArduPilot logs it) of the NED attitude."""
    yaw, pitch, roll = np.degrees(_rotations(flight, t).as_euler("ZYX")).T
    return np.stack([roll, pitch, np.mod(yaw, 360.0)], axis=1)


def _att(flight, t):
    """Desired = achieved roll, pitch, yaw (deg); the format's last columns are added by the caller."""
    return [(r, r, p, p, y, y) for r, p, y in _euler_deg(flight, t)]


def _xkf1(flight, t):
    e, pos, vel = _euler_deg(flight, t), _lerp(flight, flight.pos, t) @ D, _lerp(flight, flight.vel, t) @ D
    core0 = [(*a, *v, v[2], *p, 0, 0, 0, 0) for a, p, v in zip(e, pos, vel)]
    core1 = [(*a, *(v + 0.5), v[2], *(p + 3.0), 0, 0, 0, 0) for a, p, v in zip(e, pos, vel)]
    return list(zip(core0, core1))


def _xkq(flight, t):
    x, y, z, w = _rotations(flight, t).as_quat().T  # FRD to NED, scalar last
    quat = np.stack([w, x, y, z], axis=1)
    return [((*q,), (*(-q),)) for q in quat]  # core 1: the same rotation, other sign


def _imu(flight, t):
    gyr = _lerp(flight, flight.body_rate, t) @ D  # FLU -> FRD: (p, -q, -r)
    tail = (0.0, 0.0, -9.81, 0, 0, 45.0, 1, 1, 400, 400)
    return [((*g, *tail), (*(g + 0.2), *tail)) for g in gyr]


def _rate(flight, t):
    gyr = np.degrees(_lerp(flight, flight.body_rate, t) @ D)
    return [(g[0], g[0], 0, g[1], g[1], 0, g[2], g[2], 0, 0, 0, 0) for g in gyr]


def _rcou(flight, t):
    """[M, 4] the flight's command at or before each time (the motors hold it until the next)."""
    index = np.searchsorted(flight.t, t + 1e-9, side="right") - 1
    return flight.u[np.clip(index, 0, len(flight) - 1)]


def _pwm(u: np.ndarray, u_range, pwm_range) -> list[tuple]:
    """C1..C14 in us: u1..u4 scaled to ``pwm_range`` on C1..C4, servos idle at 1500 on the rest."""
    (ulo, uhi), (plo, phi) = u_range, pwm_range
    pwm = np.round(plo + (u - ulo) / (uhi - ulo) * (phi - plo))
    return [(*row, *([1500] * 10)) for row in pwm]


_ROWS = {"ATT": _att, "XKF1": _xkf1, "XKQ": _xkq, "IMU": _imu, "RATE": _rate, "RCOU": _rcou}
