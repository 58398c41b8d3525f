"""quadtcn: multi-step quadrotor motion prediction in JAX.

The front door, for the shortest path from logs to predictions::

    import quadtcn
    flights = quadtcn.load_flights("my_logs/").flights
    spec = quadtcn.WindowSpec(past_steps=64, future_steps=90)
    data = quadtcn.FitData(quadtcn.make_windows(flights[:-1], spec), quadtcn.make_windows(flights[-1:], spec),
                           quadtcn.fit_normalization(flights[:-1]))
    result = quadtcn.fit("end2end_tcn", quadtcn.default_config("end2end_tcn", size="quick"), data,
                         quadtcn.TrainConfig(epochs=5), seeds=[0])
    predictor = result.predictor()            # a quadtcn.Predictor, no trip through the disk
    quadtcn.save("run/model", result); quadtcn.load("run/model")

Names resolve on first use, so ``import quadtcn`` (and ``quadtcn --help``) stays light: optax,
orbax and diffrax load only with the functions that need them. Every module of the package is an
attribute too, imported on first use (``quadtcn.physics``, ``quadtcn.models``, ``quadtcn.train`` ...).
"""

import functools
import importlib

__version__ = "0.3.0"

# public name -> the module that defines it
_EXPORTS = {
    "load_flights": "data.readers",
    "WindowSpec": "data.windowing",
    "make_windows": "data.windowing",
    "make_batch": "data.windowing",
    "default_config": "models",
    "build": "models",
    "TrainConfig": "fitting",
    "FitData": "fitting",
    "fit_normalization": "data.windowing",
    "gather": "data.windowing",
    "fit": "train",
    "save": "saving",
    "load": "saving",
    "Predictor": "predictor",
    "Vehicle": "vehicles",
    "RunSpec": "runspec",
    "prepare": "runspec",
    "train_and_evaluate": "workflows",
    "score": "evaluate",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    if name in _modules():
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'quadtcn' has no attribute {name!r}")


@functools.cache
def _modules() -> frozenset[str]:
    """The package's modules and subpackages (``quadtcn.models``, ``quadtcn.data.formats`` ...), by name;
    listed once, not on every attribute lookup that misses."""
    import pkgutil

    return frozenset(info.name for info in pkgutil.iter_modules(__path__) if not info.name.startswith("_"))


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS) | _modules())
