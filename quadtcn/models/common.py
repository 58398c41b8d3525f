"""Helpers every model shares: normalisation in and out, config <-> JSON dict, variables layout."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from .. import physics, vehicles
from ..errors import ConfigError, DataError
from ..flight import BODY_RATE, VEL

NORM_KEYS = ("state_mean", "state_std", "command_mean", "command_std", "target_mean", "target_std")
NORM_SHAPES = {"state": 12, "command": 4, "target": 6}
# A channel whose std is below this (relative to max(1, |mean|)) is treated as constant (std 1),
# matching quadtcn.windows.fit_normalization.
STD_FLOOR = 1e-6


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
    out = {}
    for key, values in (("state", states), ("command", commands), ("target", targets)):
        mean, std = jnp.mean(values, axis=0), jnp.std(values, axis=0)
        constant = std <= STD_FLOOR * jnp.maximum(1.0, jnp.abs(mean))
        out[f"{key}_mean"] = mean
        out[f"{key}_std"] = jnp.where(constant, 1.0, std)
    return out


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
def config_to_dict(config) -> dict[str, Any]:
    """JSON-ready dict of a frozen dataclass config (tuples become lists)."""
    return _listify(dataclasses.asdict(config))


def _listify(value):
    if isinstance(value, dict):
        return {k: _listify(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_listify(v) for v in value]
    return value


def _tuplify(value):
    if isinstance(value, list):
        return tuple(_tuplify(v) for v in value)
    return value


def config_from_dict(cls, data: dict, *, where: str = "config", complete: bool = False):
    """Rebuild a config dataclass from ``config_to_dict`` output; unknown keys raise ConfigError,
    and so do missing ones when ``complete`` (a saved model must not silently gain new defaults),
    except those in the class's ``SAVED_BEFORE`` {field: the value models saved before it existed had}."""
    if isinstance(data, cls):
        return data
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a dict for {cls.__name__}, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown {cls.__name__} field(s) {', '.join(unknown)}; allowed: {', '.join(sorted(names))}")
    if complete:  # fields added later whose missing value means what every model saved before them did
        data = {**getattr(cls, "SAVED_BEFORE", {}), **data}
    missing = sorted(names - set(data)) if complete else []
    if missing:
        raise ConfigError(f"{where}: lacks {cls.__name__} field(s) {', '.join(missing)} (saved by an older "
                          f"quadtcn, whose defaults differed); add them to model.json to load it")
    values = {k: _tuplify(v) for k, v in data.items()}
    if isinstance(data.get("vehicle"), dict):
        values["vehicle"] = vehicles.from_dict(data["vehicle"], where=f"{where}: vehicle")
    try:
        return cls(**values)
    except TypeError as err:
        raise ConfigError(f"{where}: bad {cls.__name__}: {err}") from None


def check_choice(value, allowed, field: str) -> None:
    if value not in allowed:
        raise ConfigError(f"{field}: '{value}' is not one of {', '.join(map(str, allowed))}")
