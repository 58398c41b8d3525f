"""An ensemble of K members trained together: stacking, slicing, mean and spread.

Stacked variables are the usual ``{"params", "batch_stats", "consts"}`` pytree with a
leading member axis K on every leaf (what ``quadtcn.train.fit`` returns).
"""

from __future__ import annotations

from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .errors import ConfigError
from .models.base import Batch, Model, Variables

EnsembleFn = Callable[[Variables, Batch], tuple[jax.Array, jax.Array]]


def stack(variables: Sequence[Variables]) -> Variables:
    """Stack K same-structured variable pytrees into one with a leading member axis K."""
    if len(variables) == 0:
        raise ConfigError("ensemble.stack: need at least one member, got an empty list")
    return jax.tree.map(_stack_leaves, *variables)


def _stack_leaves(*leaves) -> jax.Array:
    """[K, ...] from K same-shaped leaves: on the host when they are concrete, since an eager
    ``jnp.stack`` compiles one program per leaf shape and member count (tens per model)."""
    if all(not isinstance(x, jax.core.Tracer) and getattr(x, "is_fully_addressable", True) for x in leaves):
        return jnp.asarray(np.stack([np.asarray(x) for x in leaves]))
    return jnp.stack([jnp.asarray(x) for x in leaves])  # traced, or spread over processes


def member(stacked: Variables, i: int) -> Variables:
    """Member ``i`` of stacked variables (leading axis removed)."""
    k = num_members(stacked)
    if not -k <= i < k:
        raise ConfigError(f"ensemble.member: index {i} out of range for {k} members")
    return jax.tree.map(lambda x: x[i], stacked)


def num_members(stacked: Variables) -> int:
    """K, the size of the leading member axis (1 for a pytree with no leaves)."""
    leaves = jax.tree.leaves(stacked)
    return int(leaves[0].shape[0]) if leaves else 1


def _member_predictions(model: Model, stacked: Variables, batch: Batch) -> jax.Array:
    """[K, B, F, 6]: every member predicts the same batch in eval mode (vmapped over the member axis)."""
    return jax.vmap(lambda v: model.apply(v, batch, train=False)[0])(stacked)


def make_ensemble_predict(model: Model) -> EnsembleFn:
    """A jit-compiled ``(stacked_variables, batch) -> (mean, std)`` for ``model``.

    Every member predicts the same batch in eval mode (vmapped over the member axis);
    mean and std ([B, F, 6], SI units) are taken over members, std with ddof=0, so a
    single member has std 0.
    """

    @jax.jit
    def predict(stacked: Variables, batch: Batch) -> tuple[jax.Array, jax.Array]:
        preds = _member_predictions(model, stacked, batch)
        return jnp.mean(preds, axis=0), jnp.std(preds, axis=0)

    return predict


def make_member_predict(model: Model) -> Callable[[Variables, Batch], jax.Array]:
    """A jit-compiled ``(stacked_variables, batch) -> [B, K, F, 6]``: every member's own prediction,
    the member axis after the batch axis so batches concatenate."""
    return jax.jit(lambda stacked, batch: jnp.swapaxes(_member_predictions(model, stacked, batch), 0, 1))


_COMPILED: dict[tuple[Model, Callable], Callable] = {}
_MAX_CACHED = 32


def _cached(model: Model, make: Callable[[Model], Callable]) -> Callable:
    """``make(model)``, compiled once per model (afresh for a model with an unhashable config)."""
    try:
        fn = _COMPILED.get((model, make))
    except TypeError:  # unhashable config
        return make(model)
    if fn is None:
        if len(_COMPILED) >= _MAX_CACHED:
            _COMPILED.clear()
        fn = _COMPILED[(model, make)] = make(model)
    return fn


def ensemble_predict(model: Model, stacked_variables: Variables, batch: Batch) -> tuple[jax.Array, jax.Array]:
    """Ensemble mean and spread, each [B, F, 6] (body_rate rad/s, vel m/s).

    The compiled function is cached per model (models with unhashable configs are
    recompiled on each call; hold ``make_ensemble_predict(model)`` to avoid that).
    """
    return _cached(model, make_ensemble_predict)(stacked_variables, batch)


def member_predictions(model: Model, stacked_variables: Variables, batch: Batch) -> jax.Array:
    """Every member's prediction, [B, K, F, 6] SI (``make_member_predict``, cached like ``ensemble_predict``)."""
    return _cached(model, make_member_predict)(stacked_variables, batch)
