"""Model registry: every predictor by name, with its config class and named sizes.

    model = build("end2end_tcn", default_config("end2end_tcn", size="quick"))
    variables = model.init(key, batch, norm=norm)
    pred, _ = model.apply(variables, batch)       # [B, F, 6] SI body_rate, vel

Configs are composed: a TCN model's ``tcn`` is a ``quadtcn.tcn.TCNConfig``, and every model that
integrates a rigid body keeps it in ``physics``, a ``PhysicsPrior`` (vehicle, dt_s, solver);
``vehicle_of``, ``with_vehicle``, ``with_dt`` and ``with_physics`` read and set it, ``with_tcn`` the trunk.
"""

from __future__ import annotations

from ..errors import ConfigError
from . import baselines, common, end2end, hybrid, lstm
from .base import Model
from .common import PhysicsPrior, vehicle_of, with_dt, with_physics, with_tcn, with_vehicle

MODEL_NAMES = ("hold", "physics", "physics_sysid", "end2end_tcn", "motor_hybrid", "accel_error_hybrid",
               "combined_hybrid", "lstm_hybrid")
# Named sizes: "tiny" (tests), "quick" (CPU runs, ~80 k parameters), and Table II's block counts.
SIZES = tuple(end2end.SIZE_WIDTHS)
HYBRID_KINDS = {"motor_hybrid": "motor", "accel_error_hybrid": "accel_error", "combined_hybrid": "combined"}
CONFIG_CLASSES = {
    "hold": baselines.HoldConfig,
    "physics": baselines.PhysicsConfig,
    "physics_sysid": baselines.PhysicsConfig,
    "end2end_tcn": end2end.End2EndConfig,
    "motor_hybrid": hybrid.HybridConfig,
    "accel_error_hybrid": hybrid.HybridConfig,
    "combined_hybrid": hybrid.HybridConfig,
    "lstm_hybrid": lstm.LSTMConfig,
}
LSTM_SIZES = {
    "tiny": dict(hidden=8, context_steps=4, encoder_hidden=16),
    "quick": dict(hidden=64, context_steps=10, encoder_hidden=128),
}


def _check_name(name: str) -> None:
    if name not in CONFIG_CLASSES:
        raise ConfigError(f"unknown model '{name}'; allowed: {', '.join(MODEL_NAMES)}")


def default_config(name: str, size: str | None = None, *, dt_s: float | None = None, vehicle=None):
    """The default config of ``name``; ``size`` in ``SIZES`` picks a named size (TCN models and LSTM).

    Hybrids of a size get the parameter count and block count of the End2End-TCN of that size.
    Sizeless models (hold, physics, physics_sysid) accept any size and ignore it. ``dt_s`` sets
    the sample interval the physics-based models integrate (a dataset's dt); ``vehicle`` (a
    ``quadtcn.vehicles.Vehicle``, preset name or TOML path) the rigid body they integrate; others ignore both.
    """
    config = _sized_config(name, size)
    if vehicle_of(config) is None:
        return config
    if dt_s is not None:
        config = with_dt(config, dt_s)
    if vehicle is not None:
        config = with_vehicle(config, vehicle)
    return config


def _sized_config(name: str, size: str | None):
    _check_name(name)
    cls = CONFIG_CLASSES[name]
    if size is None or cls in (baselines.HoldConfig, baselines.PhysicsConfig):
        return cls()
    if size not in SIZES:
        raise ConfigError(f"unknown size '{size}' for {name}; allowed: {', '.join(SIZES)}")
    e2e = end2end.sized_config(size)
    if name == "end2end_tcn":
        return e2e
    if name in HYBRID_KINDS:
        return hybrid.HybridConfig(tcn=e2e.tcn, target_params=param_count("end2end_tcn", e2e))
    return lstm.LSTMConfig(**LSTM_SIZES.get(size, {}))


def config_from_dict(name: str, data: dict, *, complete: bool = False):
    """Rebuild ``name``'s config from a JSON dict (``common.config_to_dict``); ``complete``: every
    field must be present (saved models)."""
    _check_name(name)
    return common.config_from_dict(CONFIG_CLASSES[name], data, where=f"{name} config", complete=complete)


def config_to_dict(config) -> dict:
    return common.config_to_dict(config)


def build(name: str, config=None) -> Model:
    """The predictor ``name`` bound to ``config`` (a config instance, its dict, or None = default)."""
    _check_name(name)
    cls = CONFIG_CLASSES[name]
    if config is None:
        config = cls()
    elif isinstance(config, dict):
        config = config_from_dict(name, config)
    elif not isinstance(config, cls):
        raise ConfigError(f"{name}: config must be a {cls.__name__}, got {type(config).__name__}")
    if name == "hold":
        return baselines.make_hold(config)
    if name == "physics":
        return baselines.make_physics(config)
    if name == "physics_sysid":
        return baselines.make_physics_sysid(config)
    if name == "end2end_tcn":
        return end2end.make_model(config)
    if name in HYBRID_KINDS:
        return hybrid.make_model(HYBRID_KINDS[name], config)
    return lstm.make_model(config)


UNTRAINED = ("hold", "physics")


def untrained(name: str, example: dict, *, dt_s: float, vehicle=None, norm: dict | None = None, seed: int = 0):
    """(Model, variables) of ``name``, a model with nothing to train (``UNTRAINED``: hold, or the
    nominal physics integrating ``vehicle`` at ``dt_s`` s), initialised on ``example`` (a batch)
    with ``norm``: the one place such a model is set up, for every evaluation of it."""
    import jax

    if name not in UNTRAINED:
        raise ConfigError(f"untrained: {name!r} has parameters to train; untrained models are {', '.join(UNTRAINED)}")
    model = build(name, default_config(name, dt_s=dt_s, vehicle=vehicle))
    return model, model.init(jax.random.PRNGKey(seed), example, norm=norm)


def param_count(name: str, config=None) -> int:
    """Trainable parameters of ``name`` with ``config``, counted from the shapes its TCNs declare
    (``TCN.param_count``: nothing allocated). End2End-TCN's learned anchor gate adds F x 6 more
    (F x 12 with its learned gain), its linear head F x LINEAR_FEATURES x 6."""
    _check_name(name)
    config = config if config is not None else CONFIG_CLASSES[name]()
    if name == "end2end_tcn":
        networks = end2end.networks(config)
    elif name in HYBRID_KINDS:
        networks = hybrid.networks(config, HYBRID_KINDS[name]).values()
    else:
        raise ConfigError(f"param_count: only end2end_tcn and the TCN hybrids are counted without a batch; got {name}")
    return sum(net.param_count() for net in networks)


__all__ = ["MODEL_NAMES", "SIZES", "UNTRAINED", "Model", "PhysicsPrior", "build", "untrained", "default_config", "config_from_dict",
           "config_to_dict", "param_count", "vehicle_of", "with_dt", "with_physics", "with_tcn", "with_vehicle"]
