"""The one data model: a uniformly sampled flight record.

State layout used everywhere downstream (12 channels, SI units):
    0:3   euler      roll, pitch, yaw (rad); body-to-world R = Rz(yaw) Ry(pitch) Rx(roll)
    3:6   pos        x, y, z (m, world frame)
    6:9   body_rate  p, q, r (rad/s, body frame)
    9:12  vel        vx, vy, vz (m/s, world frame)
Commands: 4 motor commands u (vehicle units, Pelican: 0..200).
Targets (what models predict): body_rate (0:3) then vel (3:6).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from ..errors import DataError

EULER = slice(0, 3)
POS = slice(3, 6)
BODY_RATE = slice(6, 9)
VEL = slice(9, 12)
STATE_DIM = 12
COMMAND_DIM = 4
TARGET_DIM = 6
# CSV / npz column names, in state order then commands.
STATE_COLUMNS = ("roll", "pitch", "yaw", "x", "y", "z", "p", "q", "r", "vx", "vy", "vz")
COMMAND_COLUMNS = ("u1", "u2", "u3", "u4")
COLUMNS = ("t",) + STATE_COLUMNS + COMMAND_COLUMNS
TARGET_COLUMNS = STATE_COLUMNS[6:]  # what the models predict: body rate p q r (rad/s), velocity vx vy vz (m/s)
# Relative tolerance on the sample interval.
DT_TOLERANCE = 0.01


@dataclasses.dataclass(frozen=True, eq=False)
class Flight:
    """One flight, N uniformly spaced samples.

    Attributes:
        name: identifier (file stem, or ``flight_07``).
        t: [N] time stamps, s.
        euler: [N, 3] roll, pitch, yaw, rad.
        pos: [N, 3] world-frame position, m.
        body_rate: [N, 3] body-frame rates p, q, r, rad/s.
        vel: [N, 3] world-frame velocity, m/s.
        u: [N, 4] motor commands.
        dt: sample interval, s.
    """

    name: str
    t: np.ndarray
    euler: np.ndarray
    pos: np.ndarray
    body_rate: np.ndarray
    vel: np.ndarray
    u: np.ndarray
    dt: float

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def states(self) -> np.ndarray:
        """[N, 12] euler, pos, body_rate, vel."""
        return np.concatenate([self.euler, self.pos, self.body_rate, self.vel], axis=1)

    @property
    def duration_s(self) -> float:
        return float(len(self) * self.dt)

    def table(self) -> np.ndarray:
        """[N, 17] columns in ``COLUMNS`` order."""
        return np.concatenate([self.t[:, None], self.states, self.u], axis=1)


def from_table(name: str, table: np.ndarray, *, source: str | None = None,
               lines: Sequence[int] | None = None) -> Flight:
    """Build and validate a flight from an [N, 17] array in ``COLUMNS`` order.

    Raises DataError naming ``source`` (file) and the row or column at fault: "line L" when
    ``lines`` gives each row's line in a text file (CSV), else "row R" (1-based data row).
    """
    where = source or name
    table = np.asarray(table, dtype=np.float64)
    if table.ndim != 2 or table.shape[1] != len(COLUMNS):
        raise DataError(f"{where}: expected {len(COLUMNS)} columns {','.join(COLUMNS)}, got shape {table.shape}")
    check_finite(table, COLUMNS, where, lines)
    t = table[:, 0]
    dt = check_uniform_time(t, where, lines)
    return Flight(
        name=name,
        t=t,
        euler=table[:, 1:4],
        pos=table[:, 4:7],
        body_rate=table[:, 7:10],
        vel=table[:, 10:13],
        u=table[:, 13:17],
        dt=dt,
    )


def row_label(index: int, lines: Sequence[int] | None = None) -> str:
    """How an error names data row ``index`` (0-based): "line L" of a text file, else "row index+1"."""
    return f"line {lines[index]}" if lines is not None else f"row {index + 1}"


def check_finite(table: np.ndarray, columns, where: str, lines: Sequence[int] | None = None) -> None:
    """Raise DataError naming the first row (see ``row_label``) and column holding NaN or inf."""
    bad = ~np.isfinite(table)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        value = table[row, col]
        raise DataError(f"{where}: {row_label(row, lines)}, column '{columns[col]}': {value} is not a finite number")


def check_uniform_time(t: np.ndarray, where: str, lines: Sequence[int] | None = None) -> float:
    """Return the sample interval; raise DataError if t is not increasing or not uniform (1 %)."""
    if t.shape[0] < 2:
        raise DataError(f"{where}: a flight needs at least 2 samples, got {t.shape[0]}")
    check_increasing(t, where, lines)
    steps = np.diff(t)
    dt = float(np.median(steps))
    off = np.abs(steps - dt) > DT_TOLERANCE * dt
    if off.any():
        row = int(np.argmax(off)) + 1
        raise DataError(
            f"{where}: {row_label(row, lines)}: time step {steps[row - 1]:.6g} s differs from the median {dt:.6g} s "
            f"by more than {DT_TOLERANCE:.0%} (sampling not uniform)"
        )
    return dt


def check_increasing(t: np.ndarray, where: str, lines: Sequence[int] | None = None) -> None:
    """Raise DataError naming the first row whose time stamp does not follow its predecessor's."""
    steps = np.diff(t)
    if (steps <= 0).any():
        row = int(np.argmax(steps <= 0)) + 1
        raise DataError(f"{where}: {row_label(row, lines)}: time stamps not increasing (t={t[row]} after {t[row - 1]})")


def is_uniform(t: np.ndarray) -> bool:
    """Whether every step of ``t`` is within ``DT_TOLERANCE`` of the median step."""
    steps = np.diff(t)
    dt = float(np.median(steps)) if steps.size else 0.0
    return bool(steps.size) and bool((np.abs(steps - dt) <= DT_TOLERANCE * dt).all())


def check_same_rate(flights: list[Flight]) -> float:
    """Return the common dt of a dataset; raise DataError naming the flight that differs."""
    if not flights:
        raise DataError("no flights")
    dt = flights[0].dt
    for f in flights[1:]:
        if abs(f.dt - dt) > DT_TOLERANCE * dt:
            raise DataError(
                f"{f.name}: sample interval {f.dt:.6g} s differs from {flights[0].name}'s {dt:.6g} s "
                "(one dataset must have one sample rate)"
            )
    return dt
