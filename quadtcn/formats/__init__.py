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

from ..errors import DataError
from .streammap import applies

# format -> (module in this package, the extra that installs its library, or None)
FORMATS = {
    "ulog": ("ulog", "ulog"),
    "dataflash": ("dataflash", "dataflash"),
    "rosbag": ("rosbag", "rosbag"),
    "crazyflie": ("crazyflie", None),
}
ROSBAG_SUFFIXES = (".bag", ".mcap", ".db3")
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


def report(path, *, stream_map=None, skip_bad: bool = False) -> list[str]:
    """Lines for ``quadtcn inspect``: for each log of streams at ``path`` (the path itself or the
    entries of a folder) the streams found, their rates and gaps, and what becomes which channel
    (``streams.describe``). A log that cannot be read is left to the loader's report."""
    from ..streams import describe

    path = Path(path)
    logs = [path] if detect(path) else sorted(p for p in path.iterdir() if detect(p)) if path.is_dir() else []
    lines = []
    for log in logs:
        try:
            found = read(log, stream_map=stream_map, skip_bad=skip_bad)
        except DataError:
            continue
        lines += [f"{log} ({detect(log)}):"] + describe(found)
    return lines
