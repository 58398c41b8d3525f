"""Timestamped streams to uniformly sampled flights: the one path every log format takes.

A log holds several streams, each at its own rate and on its own clock: attitude, position,
velocity, body rates and motor commands. A reader (``quadtcn.data.formats``) turns a file into a
``Streams``: one ``Stream`` per channel, already in quadtcn's units and frames (SI; world x y z
with z up, body x forward, z up: see ``from_ned_frd`` for logs in NED / FRD). ``resample`` puts
them on one grid at ``rate_hz``:

    attitude    slerp between unit quaternions (never per component, never Euler angles)
    position, velocity, body_rate    linear
    commands    held: the latest command at or before each grid time (what the motors receive)

A grid time inside a gap of any stream (a step longer than ``max_gap_factor`` times that
stream's median step) is left out, so the flight splits there (``segments.cut_log``). Timestamps
that jitter around their rate are interpolated onto the grid, neither rejected nor taken as
uniform. Each decision is a note that says what was resampled and from which rate.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Mapping

import numpy as np

from ..errors import DataError
from .flight import BODY_RATE, DT_TOLERANCE, EULER, POS, VEL, Flight, from_table, is_uniform
from .segments import CutRules, Note, cut_log

# channel -> width of its values and how it is interpolated onto the grid
CHANNELS = {"attitude": 4, "position": 3, "velocity": 3, "body_rate": 3, "commands": 4}
INTERPOLATION = {"attitude": "slerp", "position": "linear", "velocity": "linear", "body_rate": "linear",
                 "commands": "hold"}
# A step longer than this many median steps of its stream is a gap: one lost sample (2x) is
# interpolated across, two or more split the flight.
GAP_FACTOR = 2.5
# A command stamped up to this fraction of its step after a grid time counts as in force at it:
# where the grid meets the command samples (400 Hz thinned to 100 Hz, or a grid started on the
# first command) their stamps jitter by a few per cent around it, and the previous command would
# be taken for about half the rows.
HOLD_SLACK = 0.25


@dataclasses.dataclass(frozen=True, eq=False)
class Stream:
    """One logged quantity: ``values[k]`` was measured (or commanded) at ``t[k]``.

    name: where it came from in the file (topic and fields), for messages.
    t: [N] s, strictly increasing, on the log's clock.
    values: [N, k] in quadtcn's units and frames; attitude: unit quaternions x y z w (scalar
        last), body to world; commands: vehicle units (PWM, normalised or rotor speed).
    """

    name: str
    t: np.ndarray
    values: np.ndarray

    @property
    def rate_hz(self) -> float:
        """``rate_hz(t)``."""
        return rate_hz(self.t)


def rate_hz(t) -> float:
    """1 / median step of [N] times (s), Hz; nan for fewer than 2 samples or a clock that does not
    advance (the rate every reader lists its streams with)."""
    t = np.asarray(t, dtype=np.float64)
    step = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    return 1.0 / step if step > 0 else float("nan")


def body_to_world(quat_xyzw: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """[N, 3] body-frame vectors turned to the world by [N, 4] x y z w body-to-world quaternions
    (an odometry twist); NaN where a quaternion is not finite or zero, so the sample is left out."""
    from scipy.spatial.transform import Rotation

    quat_xyzw = np.asarray(quat_xyzw, dtype=np.float64)
    ok = np.isfinite(quat_xyzw).all(axis=1) & (np.linalg.norm(np.nan_to_num(quat_xyzw), axis=1) > 0)
    out = np.full(np.shape(vectors), np.nan)
    if ok.any():
        out[ok] = Rotation.from_quat(quat_xyzw[ok]).apply(np.asarray(vectors, dtype=np.float64)[ok])
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class Streams:
    """What a reader found in one log file.

    source: the file, for messages.
    channels: CHANNELS key -> its stream.
    command_range: (low, high) of the commands; rows outside are cut, leading / trailing rows
        with every command <= low (on the ground) are trimmed when ``trim_idle``.
    found: (name, samples, rate Hz) of every stream in the file, for ``quadtcn inspect``.
    notes: what the reader left out or changed (a truncated file read up to where it stops).
    """

    source: str
    channels: Mapping[str, Stream]
    command_range: tuple[float, float]
    trim_idle: bool = True
    max_gap_factor: float = GAP_FACTOR
    found: tuple[tuple[str, int, float], ...] = ()
    notes: tuple[str, ...] = ()


def from_ned_frd(vectors: np.ndarray) -> np.ndarray:
    """[N, 3] vectors in NED (world) or FRD (body) to quadtcn's z-up frames: (x, -y, -z).

    The change of frame is the half turn D = diag(1, -1, -1) about x (north and forward stay):
    positions and velocities become world x north, y west, z up; body rates x forward, y left, z up.
    """
    vectors = np.asarray(vectors, dtype=np.float64)
    return vectors * np.array([1.0, -1.0, -1.0])


def quaternion_from_ned_frd(quat_wxyz: np.ndarray) -> np.ndarray:
    """[N, 4] FRD-to-NED quaternions, scalar first (PX4, ArduPilot), to quadtcn's body-to-world
    quaternions, scalar last. R' = D R D with D the half turn about x: the axis (x, y, z) turns
    to (x, -y, -z) and the angle stays."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    return np.stack([q[:, 1], -q[:, 2], -q[:, 3], q[:, 0]], axis=1)


def quaternion_from_euler(euler: np.ndarray) -> np.ndarray:
    """[N, 4] x y z w quaternions of [N, 3] ZYX roll, pitch, yaw (rad)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("ZYX", np.asarray(euler, dtype=np.float64)[:, ::-1]).as_quat()


def checked(stream: Stream, source: str, width: int) -> Stream:
    """The stream with non-finite samples (and zero attitude quaternions) taken out, or a DataError:
    wrong shape, a clock that runs backwards or repeats, fewer than 2 samples."""
    where = f"{source}: stream {stream.name}"
    t = np.asarray(stream.t, dtype=np.float64)
    values = np.asarray(stream.values, dtype=np.float64)
    if values.ndim == 1:
        values = values[:, None]
    if t.ndim != 1 or values.shape != (t.shape[0], width):
        raise DataError(f"{where}: expected [N] times and [N, {width}] values, got {t.shape} and {values.shape}")
    if not np.isfinite(t).all():
        raise DataError(f"{where}: sample {int(np.argmax(~np.isfinite(t)))}: time stamp is not finite")
    steps = np.diff(t)
    if (steps <= 0).any():
        k = int(np.argmax(steps <= 0)) + 1
        what = "runs backwards" if steps[k - 1] < 0 else "repeats a time stamp"
        raise DataError(f"{where}: clock {what} at sample {k} (t={t[k]:.6f} s after {t[k - 1]:.6f} s)")
    finite = np.isfinite(values).all(axis=1)
    if width == CHANNELS["attitude"]:  # a zero quaternion (an Imu without orientation) is no attitude
        finite &= np.linalg.norm(np.where(np.isfinite(values), values, 0.0), axis=1) > 1e-9
    if finite.sum() < 2:
        raise DataError(f"{where}: {int(finite.sum())} usable samples; a flight needs at least 2")
    if finite.all():  # the same time array: streams on one clock stay recognisably so
        return Stream(stream.name, t, values)
    return Stream(stream.name, t[finite], values[finite])


def choose_rate(streams: Streams) -> tuple[float, str]:
    """The default grid rate and why: the motor commands' rate, in whole Hz above 10 Hz.

    The models take one command per step, and a command is a step function that thinning would
    alias; position, velocity and attitude are smooth, so a slower stream of them is interpolated
    up (the note of ``resample`` names it).
    """
    rate = streams.channels["commands"].rate_hz
    rounded = float(round(rate)) if rate >= 10 else float(f"{rate:.3g}")
    return rounded, "the rate of the motor commands"


def resample(streams: Streams, rate_hz: float | None = None) -> tuple[np.ndarray, list[Note]]:
    """An [M, 17] ``COLUMNS`` table on the grid t0 + k / rate_hz, and notes.

    The grid covers the time every stream covers; grid times inside a gap of any stream are left
    out (the table's time column jumps there, and ``cut_log`` splits the flight).
    Raises DataError: a missing channel, a bad stream, no time all streams cover, a bad rate.
    """
    missing = [c for c in CHANNELS if c not in streams.channels]
    if missing:
        found = ", ".join(streams.channels) or "none"
        raise DataError(f"{streams.source}: no stream for {', '.join(missing)} (found: {found})")
    channels = {c: checked(streams.channels[c], streams.source, width) for c, width in CHANNELS.items()}
    streams = dataclasses.replace(streams, channels=channels)
    why = "given"
    if rate_hz is None:
        rate_hz, why = choose_rate(streams)
    if not np.isfinite(rate_hz) or rate_hz <= 0:
        raise DataError(f"{streams.source}: sample rate must be a positive number of Hz, got {rate_hz}")
    start = max(s.t[0] for s in channels.values())
    stop = min(s.t[-1] for s in channels.values())
    if stop <= start:
        raise DataError(f"{streams.source}: the streams share no time span (latest start {start:.3f} s, "
                        f"earliest end {stop:.3f} s)")
    grid = start + np.arange(int(np.floor((stop - start) * rate_hz * (1 + 1e-9))) + 1) / rate_hz
    keep = np.ones(grid.shape, dtype=bool)
    notes = [Note(f"{streams.source}: resampled to {rate_hz:g} Hz ({why}) from {_rates(channels)}; "
                  "attitude by slerp, commands held, the rest linear")]
    slower = [f"{c} {s.rate_hz:.4g} Hz" for c, s in channels.items() if s.rate_hz < rate_hz * (1 - DT_TOLERANCE)]
    if slower:
        notes.append(Note(f"{streams.source}: upsampled to {rate_hz:g} Hz (commands held, the rest interpolated): "
                          f"{', '.join(slower)}"))
    for channel, stream in channels.items():
        inside, note = _outside_gaps(stream, grid, streams.max_gap_factor, streams.source)
        keep &= inside
        if note:
            notes.append(note)
    columns = [grid[:, None]] + [_interpolate(INTERPOLATION[c], channels[c], grid) for c in CHANNELS]
    table = _to_columns(*columns)
    return table[keep], notes


def to_flights(streams: Streams, stem: str, *, rate_hz: float | None = None,
               min_samples: int = 0) -> tuple[list[Flight], list[Note]]:
    """``resample`` then ``segments.cut_log``: the uniformly sampled flights of one log, and notes."""
    table, notes = resample(streams, rate_hz)
    if len(table) < 2:
        raise DataError(f"{streams.source}: {len(table)} samples left on the grid; a flight needs at least 2")
    rules = CutRules(streams.command_range, streams.trim_idle, gap_tolerance=0.5)
    labels = [f"{t - table[0, 0]:.2f} s" for t in table[:, 0]]
    flights, cut_notes = cut_log(table, rules, Path(streams.source), labels, min_samples=min_samples,
                                 stem=stem, rows=("t =", "t ="))
    return flights, [Note(n) for n in streams.notes] + notes + cut_notes


def regular(flights: list[Flight], rate_hz: float | None, source: str) -> tuple[list[Flight], list[Note]]:
    """Gap-free flights from one clock (a CSV log's segments), each uniform at ``rate_hz``.

    A flight already uniform (steps within ``flight.DT_TOLERANCE``) at that rate, or at any rate
    when ``rate_hz`` is None, stays as it is; any other is resampled (``resample``; default rate:
    its median rate in whole Hz), its yaw kept on the source's branch of 2 pi.
    """
    out, notes = [], []
    for flight in flights:
        steps = np.diff(flight.t)
        at_rate = rate_hz is None or abs(rate_hz * float(np.median(steps)) - 1) <= DT_TOLERANCE
        if at_rate and is_uniform(flight.t):
            out.append(flight)
            continue
        where = f"{source} [{flight.name}]"
        table, more = resample(_one_clock(flight.table(), where), rate_hz)
        yaw = np.interp(table[:, 0], flight.t, flight.euler[:, 2])
        table[:, 3] = yaw + np.angle(np.exp(1j * (table[:, 3] - yaw)))
        out.append(from_table(flight.name, table, source=where))
        notes += more
    return out, notes


def describe(streams: Streams) -> list[str]:
    """Lines for ``quadtcn inspect``: every stream found with its rate, then what becomes which channel
    and the gaps in each."""
    lines = [f"  stream {name}: {count} samples, {rate:.4g} Hz" for name, count, rate in streams.found]
    for channel in CHANNELS:
        stream = streams.channels.get(channel)
        if stream is None:
            lines.append(f"  {channel:<9} <- (none found)")
            continue
        steps, median, gaps = _gaps(np.asarray(stream.t, dtype=np.float64), streams.max_gap_factor)
        jitter = float(np.std(steps) / median) if steps.size else float("nan")
        lines.append(f"  {channel:<9} <- {stream.name}: {len(stream.t)} samples, {stream.rate_hz:.4g} Hz, "
                     f"step jitter {jitter:.1%}, {gaps.size} gap(s) > {streams.max_gap_factor:g} steps")
    return lines + [f"  note: {note}" for note in streams.notes]


def _one_clock(table: np.ndarray, source: str) -> Streams:
    """The streams of a gap-free [N, 17] ``COLUMNS`` table on one clock (a CSV log's segment, already
    cut by its own rules: no command range, no idle trim, no gap left to find here)."""
    t, states, u = table[:, 0], table[:, 1:13], table[:, 13:17]
    channels = {
        "attitude": Stream("roll pitch yaw", t, quaternion_from_euler(states[:, EULER])),
        "position": Stream("x y z", t, states[:, POS]),
        "velocity": Stream("vx vy vz", t, states[:, VEL]),
        "body_rate": Stream("p q r", t, states[:, BODY_RATE]),
        "commands": Stream("u1 u2 u3 u4", t, u),
    }
    return Streams(source, channels, (-np.inf, np.inf), trim_idle=False, max_gap_factor=np.inf,
                   found=(("rows", len(t), rate_hz(t)),))


# ---------------------------------------------------------------- interpolation


def _interpolate(kind: str, stream: Stream, grid: np.ndarray) -> np.ndarray:
    if kind == "slerp":
        from scipy.spatial.transform import Rotation, Slerp

        quat = stream.values / np.linalg.norm(stream.values, axis=1, keepdims=True)
        return Slerp(stream.t, Rotation.from_quat(quat))(np.clip(grid, stream.t[0], stream.t[-1])).as_quat()
    if kind == "hold":
        step = float(np.median(np.diff(stream.t)))
        index = np.searchsorted(stream.t, grid + HOLD_SLACK * step, side="right") - 1
        return stream.values[np.clip(index, 0, len(stream.t) - 1)]
    return np.stack([np.interp(grid, stream.t, column) for column in stream.values.T], axis=1)


def _rates(channels: Mapping[str, Stream]) -> str:
    """'rows at 400 Hz (steps jitter 1.2 %)' for streams on one clock, else each stream's rate."""
    first = next(iter(channels.values()))
    if all(s.t is first.t for s in channels.values()):
        steps = np.diff(first.t)
        return f"rows at {first.rate_hz:.4g} Hz (step jitter {np.std(steps) / np.median(steps):.1%})"
    return ", ".join(f"{c} {s.rate_hz:.4g} Hz ({s.name})" for c, s in channels.items())


def _gaps(t: np.ndarray, factor: float) -> tuple[np.ndarray, float, np.ndarray]:
    """(steps, median step, indices k of the steps t[k] -> t[k+1] longer than ``factor`` medians)."""
    steps = np.diff(t)
    median = float(np.median(steps)) if steps.size else float("nan")
    return steps, median, np.flatnonzero(steps > factor * median)


def _outside_gaps(stream: Stream, grid: np.ndarray, factor: float, source: str) -> tuple[np.ndarray, Note | None]:
    """[M] True where the grid time lies in no gap of ``stream``; a note naming its gaps."""
    steps, median, gaps = _gaps(stream.t, factor)
    if not gaps.size:
        return np.ones(grid.shape, dtype=bool), None
    in_gap_step = np.zeros(steps.shape, dtype=bool)
    in_gap_step[gaps] = True
    before = np.clip(np.searchsorted(stream.t, grid, side="right") - 1, 0, steps.size - 1)  # last sample <= grid
    inside = ~(in_gap_step[before] & (grid > stream.t[before]) & (grid < stream.t[before + 1]))
    longest = int(gaps[np.argmax(steps[gaps])])
    return inside, Note(f"{source}: stream {stream.name} has {gaps.size} gap(s) longer than {factor:g} of its "
                        f"{median * 1e3:.3g} ms steps (longest {steps[longest]:.3g} s at t={stream.t[longest]:.3f} s); "
                        "no samples are made up there")


def _to_columns(t, quat, pos, vel, rates, commands) -> np.ndarray:
    """[M, 17] COLUMNS table from the interpolated channels (Euler angles from the quaternions, yaw
    in (-pi, pi] as every reader gives it)."""
    from .columns import quaternion_to_euler

    return np.concatenate([t, quaternion_to_euler(quat), pos, rates, vel, commands], axis=1)
