"""Readers for the logs people have: each turns one file into ``streams.Streams``.

    ulog        PX4 ``.ulg`` (pyulog: ``pip install 'quadtcn[ulog]'``)
    dataflash   ArduPilot DataFlash ``.bin`` (pymavlink: ``quadtcn[dataflash]``)
    rosbag      ROS 2 bag folders (``metadata.yaml``), ``.mcap``, ``.db3``, ROS 1 ``.bag`` (rosbags:
                ``quadtcn[rosbag]``); the topics come from a stream map (``--topics FILE``)
    crazyflie   Crazyflie micro-SD card logs (``log00`` ...; no extra library)

A format's library is imported only when a file of that format is read, so ``import quadtcn``
loads none of them. ``detect(path)`` names the format of a path, or None for other files.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ...errors import DataError
from .streammap import applies

# format -> (module in this package, the extra that installs its library, or None)
FORMATS = {
    "ulog": ("ulog", "ulog"),
    "dataflash": ("dataflash", "dataflash"),
    "rosbag": ("rosbag", "rosbag"),
    "crazyflie": ("crazyflie", None),
}
ROSBAG_SUFFIXES = (".bag", ".mcap", ".db3")
# channel -> how a reader's note names a log without it (a channel with no source is left out)
LACKING = {"attitude": "no attitude", "position": "no position", "velocity": "no velocity",
           "body_rate": "no body rates", "commands": "no motor outputs"}
# First bytes of a file of each binary format.
DATAFLASH_MAGIC = b"\xa3\x95"
CRAZYFLIE_MAGIC = b"\xbc"
ULOG_MAGIC = b"ULog\x01\x12\x35"


def detect(path) -> str | None:
    """The format of ``path`` (a FORMATS key) from its suffix and first bytes, or None."""
    path = Path(path)
    if path.is_dir():
        return "rosbag" if (path / "metadata.yaml").is_file() else None
    suffix = path.suffix.lower()
    if suffix == ".ulg":
        return "ulog"
    if suffix in ROSBAG_SUFFIXES:
        return "rosbag"
    if suffix in (".bin", ".log", "") or suffix[1:].isdigit():
        head = _head(path)
        if head.startswith(DATAFLASH_MAGIC):
            return "dataflash"
        if head.startswith(CRAZYFLIE_MAGIC):
            return "crazyflie"
        if head.startswith(ULOG_MAGIC):
            return "ulog"
    return None


def read(path, *, stream_map=None, skip_bad: bool = False):
    """``Streams`` of one log of any format here; ``stream_map``: a map file or ``StreamMap`` that
    overrides the format's defaults where it is for this format (``streammap.applies``).
    Raises DataError (ConfigError for a bad map)."""
    path = Path(path)
    name = detect(path)
    if name is None:
        raise DataError(f"{path}: not a log of a known format ({', '.join(FORMATS)})")
    module = importlib.import_module(f".{FORMATS[name][0]}", __name__)
    return module.read(path, stream_map=stream_map if applies(stream_map, name) else None, skip_bad=skip_bad)


def require(module: str, extra: str, path) -> object:
    """Import ``module`` or raise a one-line DataError saying which extra installs it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise DataError(f"{path}: reading this format needs {module.split('.')[0]}: "
                        f"pip install 'quadtcn[{extra}]'") from None


def _head(path: Path) -> bytes:
    try:
        with open(path, "rb") as handle:
            return handle.read(8)
    except OSError:
        return b""


class Report(NamedTuple):
    """What ``report`` found: ``lines`` to print, the logs it ``read`` and those it could not
    (``unreadable``: (path, the one-line reason))."""

    lines: list[str]
    read: list[Path]
    unreadable: list[tuple[Path, str]]


def report(path, *, stream_map=None, skip_bad: bool = False, rate_hz: float | None = None) -> Report:
    """Lines for ``quadtcn inspect``: for each log of streams at ``path`` (the path itself or the
    entries of a folder) the streams found, their rates and gaps, what becomes which channel
    (``streams.describe``), what a flight lacks and why (``lacks``), and how much of the slowest
    channel the grid at ``rate_hz`` (default: the commands' rate) interpolates."""
    from ..streams import describe

    path = Path(path)
    logs = [path] if detect(path) else sorted(p for p in path.iterdir() if detect(p)) if path.is_dir() else []
    lines, read_, unreadable = [], [], []
    for log in logs:
        try:
            found = read(log, stream_map=stream_map, skip_bad=skip_bad)
        except DataError as error:
            unreadable.append((log, str(error)))
            lines += [f"{log} ({detect(log)}): not read: {error}"]
            continue
        read_.append(log)
        lines += [f"{log} ({detect(log)}):"] + describe(found) + [f"  {line}" for line in lacks(found, rate_hz)]
    return Report(lines, read_, unreadable)


def lacks(found, rate_hz: float | None = None) -> list[str]:
    """What keeps the ``Streams`` ``found`` from being a flight (each reason a line), or the one line
    saying it is one; then a note where the slowest channel is far below the grid's rate."""
    from ..streams import CHANNELS, choose_rate

    missing = [c for c in CHANNELS if c not in found.channels]
    why = [f"no flight: no stream for {', '.join(missing)} (the notes above say what was looked for)"] if missing else []
    for channel, stream in found.channels.items():
        values = np.asarray(stream.values, dtype=np.float64)
        finite = np.isfinite(values).all(axis=1) if values.ndim == 2 and len(values) else np.zeros(0, bool)
        if not finite.any():
            why.append(f"no flight: {channel} never valid ({len(values)} samples, none finite)")
        elif channel == "position" and not values[finite].any():
            why.append("no flight: position never valid (0 at every sample: no positioning system?)")
    commands = found.channels.get("commands")
    low = found.command_range[0]
    flying = None
    if commands is not None and len(commands.t):
        above = np.nan_to_num(np.asarray(commands.values, dtype=np.float64), nan=low).max(axis=1) > low
        if not above.any():
            why.append(f"no flight: motors never above idle (every command <= {low:g} at all {len(above)} samples)")
        else:
            flying = float(commands.t[above][-1] - commands.t[above][0])
    if not why:
        why.append(f"flight: every channel found; motors above idle over {flying:.2f} s")
    return why + _slow(found, rate_hz, choose_rate)


# a channel below the grid rate by this factor or more gets a note: most of it is interpolation
SLOW_FACTOR = 2.0


def _slow(found, rate_hz, choose_rate) -> list[str]:
    """The note on the slowest channel when the grid's rate is known and far above it."""
    rates = {c: s.rate_hz for c, s in found.channels.items() if c != "commands" and np.isfinite(s.rate_hz)}
    if rate_hz is None and "commands" in found.channels and np.isfinite(found.channels["commands"].rate_hz):
        rate_hz = choose_rate(found)[0]
    if not rates or rate_hz is None:
        return []
    channel = min(rates, key=rates.get)
    if rates[channel] * SLOW_FACTOR > rate_hz:
        return []
    return [f"note: slowest channel {channel} at {rates[channel]:.3g} Hz, resampled to {rate_hz:g} Hz: "
            f"{1 - rates[channel] / rate_hz:.0%} of its grid samples are interpolated"]
