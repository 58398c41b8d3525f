"""The data side: flights, their readers and formats, streams and resampling, windows.

    flight      one flight's arrays (``Flight``) and the checks every reader applies
    readers     files and folders to flights (CSV, npz, the Pelican .mat, logs through ``formats``)
    formats     flight-controller logs and bags: PX4 ULog, ArduPilot DataFlash, ROS bags, Crazyflie
    streams     streams at their own rates, resampled onto one grid
    columns     column maps of other CSV logs (``columnmaps/``: the built-in ones)
    logs        a log's table cut into flights (``segments``: where a flight starts and stops)
    windowing   flights cut into (past, future) windows, splits by whole flights, normalisation
"""

import importlib

MODULES = ("columns", "flight", "formats", "logs", "readers", "segments", "streams", "windowing", "columnmaps")


def __getattr__(name: str):
    # each module on first use (``quadtcn.data.readers``), so importing the package stays light
    if name in MODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'quadtcn.data' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(MODULES))
