"""Room 1, the step: loss, optimiser and the compiled K-member train and eval steps.

The training state is one pytree with a leading member axis K on every leaf but ``step``:
    params, batch_stats, consts   the stacked model variables
    opt_state                     optax.adamw state of each member
    dropout_key                   [K, 2] PRNG key of each member (masks are fold_in(key, step))
    step                          [] int32, optimiser steps done
    best                          {params, batch_stats} of each member's best validation epoch
    best_val                      [K] float32, each member's best validation loss (inf at first)

``train_step`` and ``eval_step`` build jit(vmap(...)) programs over that member axis; all members
see the same batch. ``compiled`` caches them per model and settings so repeated fits in one process
reuse the compiled programs; ``step_program`` hands the step to benchmarks and custom loops.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import distributed, ensemble
from ..errors import ConfigError
from ..fitting import TrainConfig
from ..models.base import Model, Variables

# What validation scores (``eval_step``): the squared error the tables report, not the training loss.
VALIDATION_LOSS = "l2"
# The TrainConfig fields the optimiser and the compiled steps depend on.
_STEP_FIELDS = ("learning_rate", "weight_decay", "schedule", "warmup_fraction", "loss", "grad_clip")


# ----------------------------------------------------------------------------- loss, optimiser


def loss_weights(train_config: TrainConfig, future_steps: int) -> np.ndarray:
    """[F, 6] float32 weights of the squared errors for wl2, normalised to mean 1."""
    horizon = np.ones(future_steps)
    if train_config.horizon_weighting == "linear":
        horizon = np.arange(1, future_steps + 1) / future_steps
    weights = horizon[:, None] * np.asarray(train_config.output_weights)[None, :]
    return (weights / weights.mean()).astype(np.float32)


def per_window_loss(pred: jax.Array, targets: jax.Array, target_std: jax.Array, kind: str,
                    weights: jax.Array) -> jax.Array:
    """[B] loss of each window: pred, targets [B, F, 6] SI; target_std [6] SI; weights [F, 6] (wl2)."""
    error = (pred - targets) / target_std
    if kind == "l1":
        return jnp.mean(jnp.abs(error), axis=(1, 2))
    if kind == "l2":
        return jnp.mean(error**2, axis=(1, 2))
    return jnp.mean(weights * error**2, axis=(1, 2))


def make_schedule(train_config: TrainConfig, total_steps: int) -> optax.Schedule:
    """The learning rate as a function of the step (0 .. total_steps)."""
    lr, total = train_config.learning_rate, max(int(total_steps), 1)
    if train_config.schedule == "constant":
        return optax.constant_schedule(lr)
    if train_config.schedule == "cosine":
        return optax.cosine_decay_schedule(lr, decay_steps=total)
    warmup = int(round(train_config.warmup_fraction * total))
    return optax.warmup_cosine_decay_schedule(0.0, lr, warmup_steps=warmup, decay_steps=total)


def make_optimizer(train_config: TrainConfig, total_steps: int) -> optax.GradientTransformation:
    """Adam with decoupled weight decay (optax.adamw), optionally after global-norm clipping."""
    adamw = optax.adamw(make_schedule(train_config, total_steps), weight_decay=train_config.weight_decay)
    if train_config.grad_clip is None:
        return adamw
    return optax.chain(optax.clip_by_global_norm(train_config.grad_clip), adamw)


# ----------------------------------------------------------------------------- compiled steps


def train_step(model: Model, tx: optax.GradientTransformation, loss: str = "l1", *,
               placement: distributed.Placement | None = None) -> Callable:
    """jit(vmap(member step)): (state, batch, target_std [6], weights [F, 6]) -> (state, loss [K]).

    One optimiser step of every member on the shared batch (keys of ``windows.gather``, SI units,
    with "targets" [B, F, 6]); ``loss`` is one of ``fitting.LOSSES``. Dropout keys are
    fold_in(member key, step), so a resumed run draws the same masks. With a ``placement`` the
    new state keeps the layout of ``state_shardings`` and the loss is replicated (readable on
    every process). The input state is donated on accelerators: do not reuse it.
    """

    def member_step(params, batch_stats, consts, opt_state, dropout_key, step, batch, target_std, weights):
        rng = jax.random.fold_in(dropout_key, step)

        def loss_fn(p):
            variables = {"params": p, "batch_stats": batch_stats, "consts": consts}
            pred, new_stats = model.apply(variables, batch, train=True, rng=rng)
            value = jnp.mean(per_window_loss(pred, batch["targets"], target_std, loss, weights))
            return value, (batch_stats if new_stats is None else new_stats)

        (value, new_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), new_stats, opt_state, value

    vmapped = jax.vmap(member_step, in_axes=(0, 0, 0, 0, 0, None, None, None, None))

    def step(state, batch, target_std, weights):
        params, stats, opt_state, value = vmapped(
            state["params"], state["batch_stats"], state["consts"], state["opt_state"],
            state["dropout_key"], state["step"], batch, target_std, weights,
        )
        new = dict(state, params=params, batch_stats=stats, opt_state=opt_state, step=state["step"] + 1)
        return new, value

    donate = (0,) if jax.default_backend() != "cpu" else ()
    if placement is None:
        return jax.jit(step, donate_argnums=donate)
    out = (state_shardings(placement), distributed.replicated(placement))
    return jax.jit(step, donate_argnums=donate, out_shardings=out)


def eval_step(model: Model, *, placement: distributed.Placement | None = None) -> Callable:
    """jit(vmap(member error)): (variables, batch, mask [B, G], target_std [6], weights [F, 6]) -> [K, G].

    Each member's validation error summed, for each of G groups of windows (the validation
    flights), over the windows whose mask in that group's column is 1 (a padded last batch masks
    its padding); divide by a group's number of windows for its mean. The error is
    ``VALIDATION_LOSS`` of the model's free F-step prediction (``train=False``: a hybrid rolls out
    even when it trains teacher-forced), whatever the training loss: the tables' multi-step MSE,
    each output scaled by its training std. ``weights`` is accepted for the step's signature.
    """

    def member_loss(variables, batch, mask, target_std, weights):
        pred = model.apply(variables, batch, train=False)[0]
        return per_window_loss(pred, batch["targets"], target_std, VALIDATION_LOSS, weights) @ mask

    vmapped = jax.vmap(member_loss, in_axes=(0, None, None, None, None))
    if placement is None:
        return jax.jit(vmapped)
    return jax.jit(vmapped, out_shardings=distributed.replicated(placement))


def state_shardings(placement: distributed.Placement) -> dict[str, Any]:
    """A sharding per top-level entry of the training state (a pytree prefix of it). The step and
    the [K] best validation losses are replicated: the host reads them on every process."""
    member, whole = distributed.member_sharding(placement), distributed.replicated(placement)
    names = ("params", "batch_stats", "consts", "opt_state", "dropout_key", "best")
    return dict({name: member for name in names}, step=whole, best_val=whole)


class Compiled(NamedTuple):
    """The model a fit trains and the programs ``compiled`` built for it."""

    model: Model
    tx: optax.GradientTransformation
    train_step: Callable
    eval_step: Callable


def compiled(model: str | Model, config: Any, train_config: TrainConfig, total_steps: int,
             placement: distributed.Placement | None = None) -> Compiled:
    """The model (built from the registry for a name) with its optimiser and compiled steps.

    One cache serves every fit in the process: keyed by the model (a name and config, or a
    Model object), the placement and the settings the steps depend on, so repeated fits reuse
    the compiled programs; an unhashable config is built afresh each time.
    """
    check_model(model, config)
    key = model if isinstance(model, Model) else _named(model, config)
    settings = tuple(getattr(train_config, f) for f in _STEP_FIELDS)
    steps = int(total_steps) if train_config.schedule != "constant" else 1  # constant: no schedule length
    try:
        return _compiled(key, settings, steps, placement)
    except TypeError:  # an unhashable model config (e.g. a dict)
        return _compiled.__wrapped__(key, settings, steps, placement)


@functools.lru_cache(maxsize=8)
def _compiled(key: Model | tuple[str, Any], settings: tuple, total_steps: int,
              placement: distributed.Placement | None) -> Compiled:
    """``compiled`` behind its cache: settings are the values of ``_STEP_FIELDS``."""
    train_config = TrainConfig(**dict(zip(_STEP_FIELDS, settings)))
    model = key if isinstance(key, Model) else resolve_model(*key)
    tx = make_optimizer(train_config, total_steps)
    return Compiled(model, tx, train_step(model, tx, train_config.loss, placement=placement),
                    eval_step(model, placement=placement))


def _named(model: Any, config: Any) -> tuple[str, Any]:
    if not isinstance(model, str):
        raise ConfigError(f"fit: model must be a model name or a quadtcn Model, got {type(model).__name__}")
    return model, config


def resolve_model(model: str | Model, config: Any) -> Model:
    """A built Model: ``model`` itself, or the registry's model of that name built with ``config``."""
    check_model(model, config)
    if isinstance(model, Model):
        return model
    from .. import models as models_lib

    return models_lib.build(*_named(model, config))


def check_model(model: str | Model, config: Any) -> None:
    """ConfigError for a built Model given with a different config."""
    if isinstance(model, Model) and config is not None and config != model.config:
        raise ConfigError(f"fit: model {model.name!r} is already built; pass config=None")


# ----------------------------------------------------------------------------- the initial state


def check_seeds(seeds: Sequence[int]) -> tuple[int, ...]:
    """The member seeds as a tuple of ints (one int alone is one member)."""
    seeds = tuple(seeds) if not isinstance(seeds, (int, np.integer)) else (seeds,)
    if not seeds or any(isinstance(s, bool) or not isinstance(s, (int, np.integer)) for s in seeds):
        raise ConfigError(f"fit: seeds must be a non-empty sequence of ints, got {seeds!r}")
    return tuple(int(s) for s in seeds)


def init_members(model: Model, seeds: tuple[int, ...], example: dict, norm: dict) -> tuple[Variables, jax.Array]:
    """Stacked initial variables and [K, 2] dropout keys; member k is derived from seeds[k] only."""
    variables, dropout_keys = [], []
    for seed in seeds:
        init_key, dropout_key = jax.random.split(jax.random.PRNGKey(seed))
        variables.append(model.init(init_key, example, norm=norm))
        dropout_keys.append(dropout_key)
    return ensemble.stack(variables), jnp.stack(dropout_keys)


def initial_state(variables: Variables, dropout_keys: jax.Array, tx: optax.GradientTransformation) -> dict:
    """The stacked training state of a fresh run (see the module docstring)."""
    return {
        "params": variables["params"],
        "batch_stats": variables["batch_stats"],
        "consts": variables["consts"],
        "opt_state": jax.vmap(tx.init)(variables["params"]),
        "dropout_key": dropout_keys,
        "step": jnp.zeros((), jnp.int32),
        # copies: the train step donates its input buffers on accelerators
        "best": jax.tree.map(jnp.copy, {"params": variables["params"], "batch_stats": variables["batch_stats"]}),
        "best_val": jnp.full((dropout_keys.shape[0],), jnp.inf, jnp.float32),
    }


@jax.jit
def keep_best(improved, current, best):
    """Per member k: current[k] where improved[k] else best[k] (improved [K] bool; leading axis K)."""

    def pick(c, b):
        return jnp.where(improved.reshape((-1,) + (1,) * (c.ndim - 1)), c, b)

    return jax.tree.map(pick, current, best)


class StepProgram(NamedTuple):
    """The compiled train step ``fit`` runs, with a fresh state (for benchmarks and custom loops).

    state: the stacked training state of a fresh run (leading member axis K on every leaf but step).
    step: jit-compiled (state, batch, target_std, weights) -> (new state, loss [K]); one optimiser
        step of every member on the shared batch (keys of ``windows.gather`` plus "targets").
    target_std: [6] normalisation of the loss (SI); weights: [F, 6] wl2 weights (its last two arguments).
    """

    state: dict
    step: Callable
    target_std: jax.Array
    weights: jax.Array


def step_program(model: str | Model, config: Any, train_config: TrainConfig, seeds: Sequence[int],
                 example: dict, norm: dict, total_steps: int) -> StepProgram:
    """The single-device train step of ``fit`` for K = len(seeds) members, initialised on
    ``example`` (a batch) with normalisation ``norm``; ``total_steps`` sets the schedule's length."""
    programs = compiled(model, config, train_config, total_steps)
    norm = {k: np.asarray(v, np.float32) for k, v in norm.items()}
    variables, dropout_keys = init_members(programs.model, check_seeds(seeds), example, norm)
    weights = jnp.asarray(loss_weights(train_config, example["targets"].shape[1]))
    return StepProgram(initial_state(variables, dropout_keys, programs.tx), programs.train_step,
                       jnp.asarray(norm["target_std"]), weights)
