"""Helpers every model shares: normalisation in and out, config <-> JSON dict, variables layout."""

from __future__ import annotations

import dataclasses
import typing
from typing import Any

import jax
import jax.numpy as jnp

from .. import fileio, physics, vehicles
from ..errors import ConfigError, DataError
from ..data.flight import BODY_RATE, VEL
from ..data.windowing import channel_norm

NORM_KEYS = ("state_mean", "state_std", "command_mean", "command_std", "target_mean", "target_std")
NORM_SHAPES = {"state": 12, "command": 4, "target": 6}


# ----------------------------------------------------------------------------- normalisation
def norm_from_batch(batch: dict) -> dict[str, jax.Array]:
    """Per-channel mean/std of a batch (used when init gets no fitted statistics).

    States from past_states, commands from past and future commands, targets from past and
    future body_rate/vel (targets themselves when present). Returns float32 arrays with the keys
    of ``NORM_KEYS``.
    """
    states = jnp.asarray(batch["past_states"], jnp.float32).reshape(-1, 12)
    commands = jnp.concatenate([jnp.asarray(batch["past_commands"], jnp.float32).reshape(-1, 4),
                                jnp.asarray(batch["future_commands"], jnp.float32).reshape(-1, 4)])
    targets = state_targets(states)
    if "targets" in batch:
        targets = jnp.concatenate([targets, jnp.asarray(batch["targets"], jnp.float32).reshape(-1, 6)])
    return channel_norm({"state": states, "command": commands, "target": targets}, xp=jnp)


def as_norm(norm: dict | None, batch: dict) -> dict[str, jax.Array]:
    """Validated float32 normalisation statistics; fitted from ``batch`` when norm is None."""
    if norm is None:
        return norm_from_batch(batch)
    missing = [k for k in NORM_KEYS if k not in norm]
    if missing:
        raise ConfigError(f"normalisation statistics lack {', '.join(missing)}; expected keys {', '.join(NORM_KEYS)}")
    out = {}
    for key in NORM_KEYS:
        value = jnp.asarray(norm[key], jnp.float32)
        size = NORM_SHAPES[key.split("_")[0]]
        if value.shape != (size,):
            raise ConfigError(f"normalisation statistic '{key}' must have shape ({size},), got {value.shape}")
        out[key] = value
    return out


def state_targets(states: jax.Array) -> jax.Array:
    """[..., 6] body_rate, vel from [..., 12] states."""
    return jnp.concatenate([states[..., BODY_RATE], states[..., VEL]], axis=-1)


def normalize_states(states: jax.Array, norm: dict) -> jax.Array:
    return (states - norm["state_mean"]) / norm["state_std"]


def normalize_commands(commands: jax.Array, norm: dict) -> jax.Array:
    return (commands - norm["command_mean"]) / norm["command_std"]


def normalize_targets(targets: jax.Array, norm: dict) -> jax.Array:
    return (targets - norm["target_mean"]) / norm["target_std"]


def denormalize_targets(targets: jax.Array, norm: dict) -> jax.Array:
    """[..., 6] normalised -> SI body_rate (rad/s), vel (m/s)."""
    return targets * norm["target_std"] + norm["target_mean"]


def step_inputs(states: jax.Array, next_commands: jax.Array, norm: dict) -> jax.Array:
    """[..., 16] input of a hybrid's learned component at position j: [norm state_j, norm u_{j+1}]."""
    return jnp.concatenate([normalize_states(states, norm), normalize_commands(next_commands, norm)], axis=-1)


def teacher_sequence(batch: dict) -> tuple[jax.Array, jax.Array]:
    """True states x_j and next commands u_{j+1} for j = t0-P+1 .. t0+F-1.

    Returns (states [B, P+F-1, 12], next_commands [B, P+F-1, 4]); position P-1+i drives the
    transition to t0+1+i.
    """
    states = jnp.concatenate([batch["past_states"], batch["future_states"][:, :-1]], axis=1)
    commands = jnp.concatenate([batch["past_commands"][:, 1:], batch["future_commands"]], axis=1)
    return states, commands


def require_keys(batch: dict, keys, model: str) -> None:
    """Raise DataError naming the batch keys ``model`` needs but ``batch`` lacks."""
    missing = [k for k in keys if k not in batch]
    if missing:
        raise DataError(f"{model}: batch lacks {', '.join(missing)} (keys in quadtcn.models.base)")


# ----------------------------------------------------------------------------- variables
def make_variables(params: dict, batch_stats: dict, consts: dict) -> dict[str, Any]:
    return {"params": params, "batch_stats": batch_stats, "consts": consts}


def command_thrusts(physics_params: dict, batch: dict, vehicle, dt: float) -> jax.Array:
    """[B, P+F, 4] rotor thrusts (N) over a window's past and future commands, with the
    vehicle's motor lag and dead time (``physics.actuator_thrusts``); index P+k drives t0+k -> t0+k+1."""
    commands = jnp.concatenate([batch["past_commands"], batch["future_commands"]], axis=1)
    return physics.actuator_thrusts(physics_params, commands, dt, tau_s=vehicle.motor_tau_s,
                                    delay_s=vehicle.motor_delay_s)


def future_thrusts(physics_params: dict, batch: dict, vehicle, dt: float) -> jax.Array:
    """[B, F, 4] rotor thrusts (N) over the future intervals (``command_thrusts``' last F)."""
    if vehicle.motor_tau_s <= 0 and vehicle.motor_delay_s <= 0:
        return physics.motor_thrusts(physics_params, batch["future_commands"])
    return command_thrusts(physics_params, batch, vehicle, dt)[:, batch["past_commands"].shape[1]:]


# ----------------------------------------------------------------------------- configs
def check_integration(where: str, solver: str, substeps: int, dt_s: float) -> None:
    """Raise ConfigError unless ``solver`` is a ``physics.SOLVERS`` name, substeps >= 1 and dt_s > 0."""
    check_choice(solver, tuple(physics.SOLVERS), f"{where}.solver")
    if substeps < 1 or dt_s <= 0:
        raise ConfigError(f"{where}: substeps must be >= 1 and dt_s > 0, got {substeps}, {dt_s}")


@dataclasses.dataclass(frozen=True)
class PhysicsPrior:
    """The rigid body a hybrid's learned correction drives, how one sample interval of it is
    integrated, and how large one unit of the correction is (HybridConfig.physics, LSTMConfig.physics)."""

    # The vehicle whose rigid body the learned component corrects.
    vehicle: vehicles.Vehicle = vehicles.PELICAN
    # Sample interval integrated per step, s (the paper's data: 100 Hz).
    dt_s: float = 0.01
    # diffrax solver for one interval (see quadtcn.physics.SOLVERS).
    solver: str = "rk4"
    # Fixed solver steps per interval.
    substeps: int = 1
    # Rotor thrust per unit of a thrust correction, as a fraction of the hover thrust per rotor
    # (m g / 4), so one setting suits a 30 g and a 1.6 kg vehicle.
    thrust_scale_hover: float = 0.125
    # rad/s^2 per unit of an angular acceleration correction.
    angular_accel_scale: float = 1.0
    # m/s^2 per unit of a linear acceleration correction.
    linear_accel_scale: float = 1.0

    def __post_init__(self):
        if not isinstance(self.vehicle, vehicles.Vehicle):
            raise ConfigError(f"PhysicsPrior.vehicle: expected a quadtcn.vehicles.Vehicle, got {type(self.vehicle).__name__}")
        check_integration("PhysicsPrior", self.solver, self.substeps, self.dt_s)


def check_type(value, kind: type, field: str) -> None:
    """ConfigError unless ``value`` is a ``kind`` (a nested config given as something else)."""
    if not isinstance(value, kind):
        raise ConfigError(f"{field}: expected a {kind.__name__}, got {type(value).__name__}")


def nest_fields(data: dict, field: str, kind: type, uncopied: tuple[str, ...]) -> dict:
    """``data`` (a saved config dict) with the fields of ``kind`` found at its top level moved into
    ``data[field]``: how configs that once copied some of a nested config's fields are read now.
    The ``uncopied`` fields take ``kind``'s defaults, which is what those versions built with."""
    names = {f.name for f in dataclasses.fields(kind)}
    flat = {k: v for k, v in data.items() if k in names}
    if not flat:
        return data
    defaults = {f.name: fileio.to_jsonable(f.default) for f in dataclasses.fields(kind) if f.name in uncopied}
    rest = {k: v for k, v in data.items() if k not in names}
    return {**rest, field: {**defaults, **flat}}


def vehicle_of(config) -> vehicles.Vehicle | None:
    """The vehicle a model config integrates (its ``physics`` prior's); None for a model without one."""
    prior = getattr(config, "physics", None)
    return prior.vehicle if isinstance(prior, PhysicsPrior) else None


def with_physics(config, **changes):
    """``config`` with fields of its ``physics`` prior (vehicle, dt_s, solver, substeps, the
    correction scales) replaced."""
    if vehicle_of(config) is None:
        raise ConfigError(f"{type(config).__name__} integrates no rigid body; cannot set {', '.join(changes)}")
    try:
        return dataclasses.replace(config, physics=dataclasses.replace(config.physics, **changes))
    except TypeError as err:
        raise ConfigError(f"PhysicsPrior: {err}") from None


def with_tcn(config, **changes):
    """``config`` with fields of its TCN trunk (``tcn``: widths, kernel_size, dilations, batch_norm,
    dropout ...) replaced."""
    trunk = getattr(config, "tcn", None)
    if trunk is None:
        raise ConfigError(f"{type(config).__name__} has no TCN; cannot set {', '.join(changes)}")
    try:
        return dataclasses.replace(config, tcn=dataclasses.replace(trunk, **changes))
    except TypeError as err:
        raise ConfigError(f"TCNConfig: {err}") from None


def with_vehicle(config, vehicle):
    """``config`` integrating ``vehicle`` (a Vehicle, preset name or TOML path)."""
    return with_physics(config, vehicle=vehicles.resolve(vehicle))


def with_dt(config, dt_s: float):
    """``config`` integrating sample intervals of ``dt_s`` seconds."""
    return with_physics(config, dt_s=float(dt_s))


def config_to_dict(config) -> dict[str, Any]:
    """JSON-ready dict of a frozen dataclass config, nested ones (the vehicle, PhysicsPrior) as dicts."""
    return fileio.to_jsonable(config)


def _tuplify(value):
    if isinstance(value, list):
        return tuple(_tuplify(v) for v in value)
    return value


def config_from_dict(cls, data: dict, *, where: str = "config", complete: bool = False):
    """Rebuild a config dataclass from ``config_to_dict`` output, nested dataclass fields included.

    Unknown keys raise ConfigError; so do missing ones when ``complete`` (a saved model must not
    silently take up defaults it was not trained with).
    """
    if isinstance(data, cls):
        return data
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a dict for {cls.__name__}, got {type(data).__name__}")
    if hasattr(cls, "upgrade"):  # a layout an earlier version saved
        data = cls.upgrade(data)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown {cls.__name__} field(s) {', '.join(unknown)}; allowed: {', '.join(sorted(names))}")
    missing = sorted(names - set(data)) if complete else []
    if missing:
        raise ConfigError(f"{where}: lacks {cls.__name__} field(s) {', '.join(missing)}; a saved config "
                          f"must give every field")
    hints = typing.get_type_hints(cls)
    values = {}
    for name, value in data.items():
        kind = hints.get(name)
        if kind is vehicles.Vehicle and isinstance(value, dict):
            values[name] = vehicles.from_dict(value, where=f"{where}: {name}")
        elif dataclasses.is_dataclass(kind) and isinstance(value, dict):
            values[name] = config_from_dict(kind, value, where=f"{where}: {name}", complete=complete)
        else:
            values[name] = _tuplify(value)
    try:
        return cls(**values)
    except TypeError as err:
        raise ConfigError(f"{where}: bad {cls.__name__}: {err}") from None


def check_choice(value, allowed, field: str) -> None:
    if value not in allowed:
        raise ConfigError(f"{field}: '{value}' is not one of {', '.join(map(str, allowed))}")
