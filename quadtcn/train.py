"""One training loop for every model: K ensemble members trained at once, vmapped over seeds.

    result = fit("end2end_tcn", None, FitData(train, val, norm), TrainConfig(epochs=5), seeds=[0, 1, 2])

The train step is one jit-compiled program: ``jax.vmap`` over the member axis of the stacked
params, batch statistics, constants and optimiser states, all members seeing the same batch
(the data order depends only on ``TrainConfig.seed``; init and dropout keys come from each
member's seed). Every member keeps its own best-on-validation variables. Checkpoints (orbax,
atomic: written to ``<step>.orbax-checkpoint-tmp`` and renamed when complete) hold everything
needed to resume a killed run and finish with exactly the parameters of an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import itertools
import json
import math
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

try:
    import fcntl
except ImportError:  # not POSIX: no run lock
    fcntl = None

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from tqdm.auto import tqdm

from . import distributed, ensemble
from . import windows as windows_lib
from .errors import ConfigError, DataError, DivergenceError, Interrupted
from .flight import TARGET_DIM
from .models.base import Model, Variables

SCHEDULES = ("constant", "cosine", "warmup_cosine")
LOSSES = ("l1", "l2", "wl2")
HORIZON_WEIGHTINGS = ("uniform", "linear")
CHECKPOINT_DIR = "checkpoints"
RUN_FILE = "run.json"
LOCK_FILE = "lock"  # held by the run training into out_dir (_run_lock)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """How to train; JSON round-trip with ``to_dict`` / ``from_dict``.

    The loss is computed on normalised errors ``(pred - target) / norm["target_std"]`` over all
    F future steps and 6 outputs:
        l1   mean |e|                      (the paper's best, Table III)
        l2   mean e**2
        wl2  weighted L2: sum(w_h * w_o * e**2) / sum(w_h * w_o), with per-output weights w_o
             (``output_weights``, body_rate p q r then vel x y z) and per-horizon weights w_h
             (``horizon_weighting``: uniform, or linear w_h = h / F to stress long horizons).
    The paper does not give its WL2 weights; the defaults make wl2 equal to l2. Setting weights
    with another loss is an error (they would be ignored).
    """

    epochs: int = 30  # passes over the training windows
    batch_size: int = 256  # windows per step (every member sees the same batch)
    eval_batch_size: int | None = None  # windows per validation batch; None = batch_size
    learning_rate: float = 1e-3  # peak learning rate of Adam with decoupled weight decay (optax.adamw)
    weight_decay: float = 1e-4  # adamw decoupled weight decay, applied to every trainable leaf
    schedule: str = "constant"  # learning-rate schedule over all steps: constant | cosine | warmup_cosine
    warmup_fraction: float = 0.05  # warmup_cosine: fraction of all steps with a linear ramp from 0
    loss: str = "l1"  # l1 | l2 | wl2 (see above)
    output_weights: tuple[float, ...] = (1.0,) * TARGET_DIM  # wl2: weight of each of the 6 outputs
    horizon_weighting: str = "uniform"  # wl2: uniform | linear (weight h / F at horizon h)
    max_steps_per_epoch: int | None = None  # cap on steps per epoch; None = every full batch
    val_every: int = 1  # validate every this many epochs (and after the last)
    patience: int | None = 10  # stop after this many epochs with no member improving; None = never
    checkpoint_every: int = 500  # save a checkpoint every this many steps (and at the end)
    keep_checkpoints: int = 2  # how many recent checkpoints to keep on disk
    grad_clip: float | None = None  # clip each member's gradient to this global norm; None = off
    seed: int = 0  # data-order seed: epoch e uses windows.epoch_permutation(n, seed, e)

    def __post_init__(self):
        _check_choice("schedule", self.schedule, SCHEDULES)
        _check_choice("loss", self.loss, LOSSES)
        _check_choice("horizon_weighting", self.horizon_weighting, HORIZON_WEIGHTINGS)
        for name in ("epochs", "batch_size", "val_every", "checkpoint_every", "keep_checkpoints"):
            _check_positive_int(name, getattr(self, name))
        for name in ("eval_batch_size", "max_steps_per_epoch", "patience"):
            if getattr(self, name) is not None:
                _check_positive_int(name, getattr(self, name))
        if not (self.learning_rate > 0 and math.isfinite(self.learning_rate)):
            raise ConfigError(f"TrainConfig.learning_rate must be positive, got {self.learning_rate!r}")
        if not self.weight_decay >= 0:
            raise ConfigError(f"TrainConfig.weight_decay must be >= 0, got {self.weight_decay!r}")
        if not 0.0 <= self.warmup_fraction < 1.0:
            raise ConfigError(f"TrainConfig.warmup_fraction must be in [0, 1), got {self.warmup_fraction!r}")
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise ConfigError(f"TrainConfig.grad_clip must be positive or None, got {self.grad_clip!r}")
        weights = tuple(float(w) for w in self.output_weights)
        if len(weights) != TARGET_DIM or min(weights) < 0 or sum(weights) <= 0:
            raise ConfigError(
                f"TrainConfig.output_weights must be {TARGET_DIM} non-negative numbers, not all zero; "
                f"got {self.output_weights!r}"
            )
        object.__setattr__(self, "output_weights", weights)
        if self.loss != "wl2" and (weights != (1.0,) * TARGET_DIM or self.horizon_weighting != "uniform"):
            raise ConfigError(f"TrainConfig: output_weights and horizon_weighting apply to loss 'wl2' only, "
                              f"not '{self.loss}'; set loss='wl2' or leave them at their defaults")

    def to_dict(self) -> dict[str, Any]:
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return {name: list(v) if isinstance(v, tuple) else v for name, v in values.items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(
                f"TrainConfig: unknown field(s) {', '.join(unknown)} (allowed: {', '.join(sorted(known))})"
            )
        values = dict(data)
        if "output_weights" in values:
            values["output_weights"] = tuple(values["output_weights"])
        return cls(**values)


class FitData(NamedTuple):
    """What ``fit`` trains on: train windows, validation windows (None or empty: no validation),
    and the normalisation statistics of ``windows.fit_normalization`` (train flights only)."""

    train: windows_lib.Windows
    val: windows_lib.Windows | None
    norm: dict[str, np.ndarray]


class FitResult(NamedTuple):
    """A finished fit.

    variables: stacked {"params", "batch_stats", "consts"}, leading member axis K; each member's
        best-on-validation variables (its last ones when there was no validation).
    history: one dict per completed epoch: epoch (1-based), step, train_loss, val_loss (means over
        members; val_loss None on epochs without validation), train_loss_members, val_loss_members,
        samples_per_s (training windows per second through the whole K-member step, leaving out
        each epoch's first step, which may include compiling; None for a one-step epoch).
    best_epoch: per member, the epoch (1-based) whose variables were kept; 0 = as initialised.
    window: {"past_steps", "future_steps", "dt"} of the training windows.
    """

    variables: Variables
    history: list[dict[str, Any]]
    best_epoch: tuple[int, ...]
    train_seconds: float
    model_name: str
    config: Any
    train_config: TrainConfig
    norm: dict[str, np.ndarray]
    seeds: tuple[int, ...]
    window: dict[str, Any]
    stopped_early: bool

    def predictor(self):
        """This fit as a ``quadtcn.saving.Predictor`` (ensemble mean and spread), without saving it."""
        from .saving import Predictor, metadata_of

        model = _resolve_model(self.model_name, self.config)
        return Predictor(model, self.variables, metadata_of(self._asdict()))


def _check_choice(field: str, value: Any, allowed: Sequence[str]) -> None:
    if value not in allowed:
        raise ConfigError(f"TrainConfig.{field}: unknown {value!r} (allowed: {', '.join(allowed)})")


def _check_positive_int(field: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ConfigError(f"TrainConfig.{field} must be a positive integer, got {value!r}")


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
    """[B] loss of each window: pred, targets [B, F, 6] SI; target_std [6]; weights [F, 6] (wl2)."""
    error = (pred - targets) / target_std
    if kind == "l1":
        return jnp.mean(jnp.abs(error), axis=(1, 2))
    if kind == "l2":
        return jnp.mean(error**2, axis=(1, 2))
    return jnp.mean(weights * error**2, axis=(1, 2))


def make_schedule(train_config: TrainConfig, total_steps: int) -> optax.Schedule:
    """The learning rate as a function of the step."""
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


def _make_train_step(model: Model, tx: optax.GradientTransformation, kind: str,
                     placement: distributed.Placement | None = None) -> Callable:
    """jit(vmap(member step)): (state, batch, target_std [6], weights [F, 6]) -> (state, loss [K]).

    The batch is shared by all members; dropout keys are fold_in(member key, step), so a resumed
    run draws the same masks. With a ``placement`` the new state keeps the layout of
    ``_state_shardings`` and the loss is replicated (readable on every process).
    """

    def member_step(params, batch_stats, consts, opt_state, dropout_key, step, batch, target_std, weights):
        rng = jax.random.fold_in(dropout_key, step)

        def loss_fn(p):
            variables = {"params": p, "batch_stats": batch_stats, "consts": consts}
            pred, new_stats = model.apply(variables, batch, train=True, rng=rng)
            loss = jnp.mean(per_window_loss(pred, batch["targets"], target_std, kind, weights))
            return loss, (batch_stats if new_stats is None else new_stats)

        (loss, new_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), new_stats, opt_state, loss

    vmapped = jax.vmap(member_step, in_axes=(0, 0, 0, 0, 0, None, None, None, None))

    def train_step(state, batch, target_std, weights):
        params, stats, opt_state, loss = vmapped(
            state["params"], state["batch_stats"], state["consts"], state["opt_state"],
            state["dropout_key"], state["step"], batch, target_std, weights,
        )
        new = dict(state, params=params, batch_stats=stats, opt_state=opt_state, step=state["step"] + 1)
        return new, loss

    donate = (0,) if jax.default_backend() != "cpu" else ()
    if placement is None:
        return jax.jit(train_step, donate_argnums=donate)
    out = (_state_shardings(placement), distributed.replicated(placement))
    return jax.jit(train_step, donate_argnums=donate, out_shardings=out)


def _make_eval_step(model: Model, kind: str, placement: distributed.Placement | None = None) -> Callable:
    """jit(vmap(member loss)): (variables, batch, mask [B], target_std, weights) -> summed loss [K]."""

    def member_loss(variables, batch, mask, target_std, weights):
        pred = model.apply(variables, batch, train=False)[0]
        return jnp.sum(per_window_loss(pred, batch["targets"], target_std, kind, weights) * mask)

    vmapped = jax.vmap(member_loss, in_axes=(0, None, None, None, None))
    if placement is None:
        return jax.jit(vmapped)
    return jax.jit(vmapped, out_shardings=distributed.replicated(placement))


def _state_shardings(placement: distributed.Placement) -> dict[str, Any]:
    """A sharding per top-level entry of the training state (a pytree prefix of it). The step and
    the [K] best validation losses are replicated: the host reads them on every process."""
    member, whole = distributed.member_sharding(placement), distributed.replicated(placement)
    names = ("params", "batch_stats", "consts", "opt_state", "dropout_key", "best")
    return dict({name: member for name in names}, step=whole, best_val=whole)


def _build_steps(model: Model, train_config: TrainConfig, total_steps: int,
                 placement: distributed.Placement | None = None) -> tuple[Any, Callable, Callable]:
    tx = make_optimizer(train_config, total_steps)
    return (tx, _make_train_step(model, tx, train_config.loss, placement),
            _make_eval_step(model, train_config.loss, placement))


_STEPS: dict[tuple, tuple[Any, Callable, Callable]] = {}
_MAX_CACHED = 8


def _steps(model: Model, train_config: TrainConfig, total_steps: int,
           placement: distributed.Placement | None = None) -> tuple[Any, Callable, Callable]:
    """(optimiser, train_step, eval_step), cached per model, placement and the settings they depend
    on, so repeated fits in one process reuse the compiled programs."""
    fields = ("learning_rate", "weight_decay", "schedule", "warmup_fraction", "loss", "grad_clip")
    key = (model, tuple(getattr(train_config, f) for f in fields),
           total_steps if train_config.schedule != "constant" else None)
    if placement is not None:
        key = key + (placement,)
    try:
        cached = _STEPS.get(key)
    except TypeError:  # an unhashable model config
        return _build_steps(model, train_config, total_steps, placement)
    if cached is None:
        if len(_STEPS) >= _MAX_CACHED:
            _STEPS.clear()
        cached = _STEPS[key] = _build_steps(model, train_config, total_steps, placement)
    return cached


@jax.jit
def _keep_best(improved, current, best):
    """Per member k: current[k] where improved[k] else best[k] (leading axis K on every leaf)."""

    def pick(c, b):
        return jnp.where(improved.reshape((-1,) + (1,) * (c.ndim - 1)), c, b)

    return jax.tree.map(pick, current, best)


def _host_rows(rows: Callable[[slice], Any], global_rows: int) -> Any:
    """The single-device loader: every row, as host arrays (``distributed.global_batch`` shards them)."""
    return rows(slice(None))


def _validate(eval_step, variables, val: windows_lib.Windows, batch_size: int, load=_host_rows) -> np.ndarray:
    """[K] mean loss over all validation windows (last batch padded and masked: one compile)."""
    n, total = len(val), None
    for begin in range(0, n, batch_size):
        idx = np.arange(begin, min(begin + batch_size, n))
        mask = np.zeros(batch_size, np.float32)
        mask[: len(idx)] = 1.0
        idx = np.concatenate([idx, np.full(batch_size - len(idx), idx[0])])
        batch, batch_mask = load(lambda rows: (windows_lib.gather(val, idx[rows]), mask[rows]), batch_size)
        part = np.asarray(eval_step(variables, batch, batch_mask), np.float64)
        total = part if total is None else total + part
    return total / n


# ----------------------------------------------------------------------------- setup helpers


def _resolve_model(model: str | Model, config: Any) -> Model:
    if isinstance(model, Model):
        if config is not None and config != model.config:
            raise ConfigError(f"fit: model {model.name!r} is already built; pass config=None")
        return model
    if isinstance(model, str):
        try:
            return _build_cached(model, config)
        except TypeError:  # an unhashable config (e.g. a dict)
            from . import models as models_lib

            return models_lib.build(model, config)
    raise ConfigError(f"fit: model must be a model name or a quadtcn Model, got {type(model).__name__}")


@functools.lru_cache(maxsize=16)
def _build_cached(name: str, config: Any) -> Model:
    """One Model object per (name, config), so compiled train steps are reused across fits."""
    from . import models as models_lib

    return models_lib.build(name, config)


def _check_seeds(seeds: Sequence[int]) -> tuple[int, ...]:
    seeds = tuple(seeds) if not isinstance(seeds, (int, np.integer)) else (seeds,)
    if not seeds or any(isinstance(s, bool) or not isinstance(s, (int, np.integer)) for s in seeds):
        raise ConfigError(f"fit: seeds must be a non-empty sequence of ints, got {seeds!r}")
    return tuple(int(s) for s in seeds)


def _init_members(model: Model, seeds: tuple[int, ...], example: dict, norm: dict) -> tuple[Variables, jax.Array]:
    """Stacked initial variables and [K, 2] dropout keys; member k is derived from seeds[k] only."""
    variables, dropout_keys = [], []
    for seed in seeds:
        init_key, dropout_key = jax.random.split(jax.random.PRNGKey(seed))
        variables.append(model.init(init_key, example, norm=norm))
        dropout_keys.append(dropout_key)
    return ensemble.stack(variables), jnp.stack(dropout_keys)


def to_jsonable(value: Any) -> Any:
    """Configs, numpy arrays and tuples as JSON-ready lists/dicts/numbers."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, (np.ndarray, jax.Array)):
        return np.asarray(value).tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON to ``path`` via a temporary file and an atomic rename."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(to_jsonable(data), indent=2, sort_keys=True))
    os.replace(tmp, path)


def _window_info(train: windows_lib.Windows) -> dict[str, Any]:
    spec = getattr(train, "spec", None)
    return {
        "past_steps": getattr(spec, "past_steps", None),
        "future_steps": getattr(spec, "future_steps", None),
        "dt": getattr(train, "dt", None),
    }


class _Run(NamedTuple):
    """The host-side bookkeeping of a run, saved as JSON next to the arrays."""

    epoch: int  # index of the epoch in progress (0-based)
    step_in_epoch: int  # steps already done in that epoch
    epoch_loss_sum: list[float]  # [K] sum of the step losses so far in that epoch
    history: list[dict[str, Any]]
    best_epoch: list[int]  # [K]
    last_improved: list[int]  # [K] epoch (1-based) of each member's last improvement
    train_seconds: float
    done: bool
    stopped_early: bool


def _identity(model: Model, train_config: TrainConfig, seeds, steps_per_epoch: int, n_train: int) -> dict:
    return {
        "model_name": model.name,
        "config": to_jsonable(model.config),
        "train_config": train_config.to_dict(),
        "seeds": list(seeds),
        "steps_per_epoch": steps_per_epoch,
        "train_windows": n_train,
    }


def _manager(out_dir: Path, train_config: TrainConfig) -> ocp.CheckpointManager:
    out_dir.mkdir(parents=True, exist_ok=True)
    options = ocp.CheckpointManagerOptions(
        max_to_keep=train_config.keep_checkpoints, enable_async_checkpointing=False, create=True,
        cleanup_tmp_directories=True,  # a save cut short by a crash leaves only a *.orbax-checkpoint-tmp dir
    )
    return ocp.CheckpointManager((out_dir / CHECKPOINT_DIR).absolute(), options=options)


@contextlib.contextmanager
def _run_lock(out_dir: Path):
    """Hold an exclusive lock on ``out_dir`` (process 0 of a run) so two runs cannot interleave
    their checkpoints there; the OS drops it when the process ends, so a killed run leaves none."""
    if jax.process_index() != 0 or fcntl is None:
        yield
        return
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / LOCK_FILE, "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise ConfigError(f"fit: another training run is using {out_dir} (it holds {out_dir / LOCK_FILE}); "
                              "wait for it to end or use another out_dir") from None
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _save(manager, state, run: _Run, identity: dict) -> None:
    step = int(state["step"])
    if manager.latest_step() == step:
        return
    meta = {"identity": identity, "run": run._asdict()}
    items = ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(to_jsonable(meta)))
    manager.save(step, args=items)
    manager.wait_until_finished()


def _restore(manager, state, identity: dict) -> tuple[dict, _Run]:
    """The newest readable checkpoint: a damaged one (a crash mid-write, a bad disk) is passed over
    for the one before it, so a run loses at most ``checkpoint_every`` steps, never its training."""
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, state)
    damaged = []
    for step in sorted(manager.all_steps(), reverse=True):
        try:
            restored = manager.restore(
                step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore())
            )
            break
        except Exception as error:  # orbax raises many types for unreadable files
            damaged.append((step, type(error).__name__))
    else:
        listed = ", ".join(f"step {s} ({kind})" for s, kind in damaged) or "none"
        raise DataError(f"resume: no readable checkpoint in {manager.directory} (damaged: {listed}); "
                        "start again without --resume")
    for bad, _ in damaged:  # the run will write these steps again
        manager.delete(bad)
    saved = restored.meta["identity"]
    for key, value in identity.items():
        if to_jsonable(saved.get(key)) != to_jsonable(value):
            raise ConfigError(
                f"resume: checkpoint step {step} in {manager.directory} was made with a different {key} "
                f"({saved.get(key)!r} != {value!r})"
            )
    return restored.state, _Run(**restored.meta["run"])


# ----------------------------------------------------------------------------- the loop


def fit(
    model: str | Model,
    config: Any,
    data: FitData,
    train_config: TrainConfig,
    seeds: Sequence[int],
    *,
    out_dir: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    callback: Callable[[dict[str, Any]], None] | None = None,
    data_parallel: str = "auto",
    shard: str = "batch",
    devices: Sequence[jax.Device] | None = None,
) -> FitResult:
    """Train K = len(seeds) members of ``model`` together and keep each one's best-on-val variables.

    Args:
        model: a registered model name (built with ``config``, None = default) or a built Model.
        config: the model config, or None.
        data: train / val windows and the normalisation statistics.
        train_config: optimiser, loss, schedule, stopping and checkpointing.
        seeds: one int per member (its init and dropout keys).
        out_dir: where checkpoints (``checkpoints/``) and ``run.json`` go; None = no checkpoints.
        resume: continue from the latest checkpoint in ``out_dir`` (a fresh start if there is none);
            the model, its config, the train config, the seeds and the number of training windows
            must match the checkpoint's (ConfigError otherwise). Without it, an ``out_dir`` that
            already holds checkpoints is a ConfigError.
        progress: show a tqdm bar per epoch (loss, validation loss, samples/s).
        callback: called after every step (and after that step's checkpoint) with
            {"step", "epoch", "loss": [K]}; an exception it raises aborts the run.
        data_parallel: "auto" (spread the run over ``devices`` when there are several), "on" or
            "off" (plain single-device jit). See ``quadtcn.distributed``; the result equals a
            single-device run's up to float rounding, and checkpoints restore on any device count.
        shard: "batch" (split each global batch of ``batch_size`` windows over the devices; it must
            divide evenly) or "members" (split the K members over the devices; K must divide).
        devices: the devices of the mesh; None = ``jax.devices()`` (every process's devices). In a
            multi-process run (``distributed.initialize_from_env_or_args``) every process calls
            ``fit`` with the same arguments and gathers only its own rows of each batch.

    Raises DivergenceError naming the step and member when a loss is NaN or inf (the last good
    checkpoint stays on disk), ConfigError for inconsistent settings or a mismatched checkpoint.
    SIGINT (Ctrl-C) or SIGTERM during training stops it after the current step: that step is
    checkpointed (with ``out_dir``) and ``quadtcn.errors.Interrupted`` (a KeyboardInterrupt) is
    raised; a second signal interrupts at once.
    """
    model = _resolve_model(model, config)
    seeds = _check_seeds(seeds)
    distributed.check_options(data_parallel, shard)
    norm = {k: np.asarray(v, np.float32) for k, v in data.norm.items()}
    if "target_std" not in norm:
        raise DataError("fit: normalisation statistics lack 'target_std'")
    n_train = len(data.train)
    if n_train == 0:
        raise DataError("fit: no training windows")
    val = data.val if data.val is not None and len(data.val) > 0 else None
    example = windows_lib.gather(data.train, np.arange(min(train_config.batch_size, n_train)))
    variables, dropout_keys = _init_members(model, seeds, example, norm)
    common = dict(model_name=model.name, config=model.config, train_config=train_config, norm=norm, seeds=seeds,
                  window=_window_info(data.train))
    k = len(seeds)
    if not jax.tree.leaves(variables["params"]):  # hold, physics: nothing to train
        return FitResult(variables=variables, history=[], best_epoch=(0,) * k, train_seconds=0.0,
                         stopped_early=False, **common)
    placement = distributed.make_placement(
        data_parallel, shard, members=k, devices=devices,
        batch_sizes=(train_config.batch_size, train_config.eval_batch_size or train_config.batch_size))
    steps_per_epoch = min(n_train // train_config.batch_size, train_config.max_steps_per_epoch or n_train)
    if steps_per_epoch < 1:
        raise DataError(f"fit: {n_train} training windows give no full batch of {train_config.batch_size}")

    tx, train_step, eval_step = _steps(model, train_config, train_config.epochs * steps_per_epoch, placement)
    state = _initial_state(variables, dropout_keys, tx)
    to_device, load, fix_layout = jnp.asarray, _host_rows, None
    if placement is not None:
        shardings, batch_sharding = _state_shardings(placement), distributed.batch_sharding(placement)
        state = distributed.put(state, shardings)
        to_device = functools.partial(distributed.put, shardings=distributed.replicated(placement))
        load = functools.partial(_sharded_rows, sharding=batch_sharding)
        fix_layout = functools.partial(distributed.reshard, shardings=shardings)
    run = _Run(0, 0, [0.0] * k, [], [0] * k, [0] * k, 0.0, False, False)
    identity = _identity(model, train_config, seeds, steps_per_epoch, n_train)
    if out_dir is None and resume:
        raise ConfigError("fit: resume=True needs out_dir")
    with contextlib.ExitStack() as stack:  # closes, in reverse: signal handlers, checkpoints, the run lock
        manager = None
        if out_dir is not None:
            stack.enter_context(_run_lock(Path(out_dir)))
            manager = stack.enter_context(contextlib.closing(_manager(Path(out_dir), train_config)))
            if manager.latest_step() is not None:
                if not resume:
                    raise ConfigError(f"fit: {manager.directory} already holds checkpoints; "
                                      "pass resume=True or use a new out_dir")
                state, run = _restore(manager, state, identity)
            if jax.process_index() == 0:  # one writer: processes share out_dir
                write_json_atomic(Path(out_dir) / RUN_FILE, dict(identity, norm=norm, window=common["window"]))
        if not run.done:
            target_std = to_device(norm["target_std"])
            weights = to_device(loss_weights(train_config, example["targets"].shape[1]))
            state, run = _loop(state, run, data.train, val,
                               lambda state, batch: train_step(state, batch, target_std, weights),
                               lambda variables, batch, mask: eval_step(variables, batch, mask, target_std, weights),
                               train_config, steps_per_epoch, manager, identity, progress, callback,
                               load=load, fix_layout=fix_layout, interrupted=stack.enter_context(_deferred_interrupts()))
    final = state["best"] if val is not None else {"params": state["params"], "batch_stats": state["batch_stats"]}
    final = {"params": final["params"], "batch_stats": final["batch_stats"], "consts": state["consts"]}
    if placement is not None:  # whole on every device, so every process can read and save it
        final = distributed.reshard(final, distributed.replicated(placement))
    return FitResult(
        variables=final,
        history=run.history,
        best_epoch=tuple(run.best_epoch) if val is not None else (len(run.history),) * k,
        train_seconds=run.train_seconds,
        stopped_early=run.stopped_early,
        **common,
    )


def _initial_state(variables: Variables, dropout_keys: jax.Array, tx: optax.GradientTransformation) -> dict:
    """The stacked training state of a fresh run (every leaf has the leading member axis but step)."""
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


class StepProgram(NamedTuple):
    """The compiled train step ``fit`` runs, with a fresh state (for benchmarks and custom loops).

    state: the stacked training state of a fresh run (leading member axis K on every leaf but step).
    step: jit-compiled (state, batch, target_std, weights) -> (new state, loss [K]); one optimiser
        step of every member on the shared batch (keys of ``windows.gather`` plus "targets").
    target_std: [6] normalisation of the loss; weights: [F, 6] wl2 weights (its last two arguments).
    """

    state: dict
    step: Callable
    target_std: jax.Array
    weights: jax.Array


def step_program(model: str | Model, config: Any, train_config: TrainConfig, seeds: Sequence[int],
                 example: dict, norm: dict, total_steps: int) -> StepProgram:
    """The single-device train step of ``fit`` for K = len(seeds) members, initialised on
    ``example`` (a batch) with normalisation ``norm``; ``total_steps`` sets the schedule's length."""
    model = _resolve_model(model, config)
    norm = {k: np.asarray(v, np.float32) for k, v in norm.items()}
    variables, dropout_keys = _init_members(model, _check_seeds(seeds), example, norm)
    tx, train_step, _ = _steps(model, train_config, total_steps)
    weights = jnp.asarray(loss_weights(train_config, example["targets"].shape[1]))
    return StepProgram(_initial_state(variables, dropout_keys, tx), train_step, jnp.asarray(norm["target_std"]), weights)


def _sharded_rows(rows: Callable[[slice], Any], global_rows: int, *, sharding) -> Any:
    """The multi-device loader: this process gathers its rows only; the result is global arrays."""
    return distributed.global_batch(rows, global_rows, sharding)


def _loop(state, run: _Run, train, val, train_step, eval_step, train_config: TrainConfig, steps_per_epoch: int,
          manager, identity, progress: bool, callback, *, load=_host_rows, fix_layout=None,
          interrupted=lambda: None) -> tuple[dict, _Run]:
    """Run epochs from ``run.epoch`` / ``run.step_in_epoch`` until done, checkpointing on the way.

    load(rows, n) builds a batch of n windows from rows(slice) (``_host_rows`` or ``_sharded_rows``);
    fix_layout, when given, puts the state back in the train step's layout after each epoch's
    validation bookkeeping; interrupted() names a signal caught since the last step, or None
    (``_deferred_interrupts``): the loop then saves that step and raises Interrupted.
    """
    eval_batch = train_config.eval_batch_size or train_config.batch_size
    started = time.perf_counter()
    seconds_before = run.train_seconds
    while not run.done:
        epoch = run.epoch
        batches = windows_lib.iterate_batches(train, train_config.batch_size, seed=train_config.seed, epoch=epoch)
        batches = itertools.islice(batches, run.step_in_epoch, steps_per_epoch)
        loss_sum = np.asarray(run.epoch_loss_sum, np.float64)
        epoch_start, epoch_steps, rate = time.perf_counter(), 0, float("nan")
        bar = tqdm(total=steps_per_epoch, initial=run.step_in_epoch, desc=f"epoch {epoch + 1}/{train_config.epochs}",
                   disable=not progress or jax.process_index() != 0 or not _stderr_is_terminal(), leave=True,
                   dynamic_ncols=True)
        with bar:
            for idx in batches:
                step = int(state["step"])
                state, loss = train_step(state, load(lambda rows: windows_lib.gather(train, idx[rows]), len(idx)))
                loss = np.asarray(loss, np.float64)
                _check_finite(loss, step + 1, epoch + 1, manager)
                loss_sum += loss
                epoch_steps += 1
                if epoch_steps == 1:  # the rate leaves out the first step (it may include compiling)
                    epoch_start = time.perf_counter()
                    rate = float("nan")
                else:
                    rate = (epoch_steps - 1) * train_config.batch_size / max(time.perf_counter() - epoch_start, 1e-9)
                bar.update(1)
                bar.set_postfix(loss=f"{loss.mean():.4g}", samples_s=_rate_text(rate))
                run = run._replace(step_in_epoch=run.step_in_epoch + 1, epoch_loss_sum=loss_sum.tolist(),
                                   train_seconds=seconds_before + time.perf_counter() - started)
                if run.step_in_epoch == steps_per_epoch:
                    state, run = _end_epoch(state, run, val, eval_step, eval_batch, train_config, steps_per_epoch,
                                            rate, load)
                    if fix_layout is not None:
                        state = fix_layout(state)
                    if run.history[-1]["val_loss"] is not None:
                        bar.set_postfix(loss=f"{run.history[-1]['train_loss']:.4g}",
                                        val=f"{run.history[-1]['val_loss']:.4g}", samples_s=_rate_text(rate))
                if manager is not None and (int(state["step"]) % train_config.checkpoint_every == 0 or run.done):
                    _save(manager, state, run, identity)
                if callback is not None:
                    callback({"step": int(state["step"]), "epoch": epoch + 1, "loss": loss.tolist()})
                if interrupted() is not None and not run.done:
                    _stop(manager, state, run, identity, interrupted(), train_config, steps_per_epoch)
    return state, run


@contextlib.contextmanager
def _deferred_interrupts():
    """While training, SIGINT (Ctrl-C) and SIGTERM (kill, SLURM preemption) only set a flag that
    the loop reads after each step, so it stops on a step boundary with a checkpoint; a second
    signal acts at once. Yields a function naming the caught signal, or returning None. Left to
    Python's defaults outside the main thread, in multi-process runs (every process must join a
    save) and for a signal the process ignores."""
    caught: list[str] = []
    if threading.current_thread() is not threading.main_thread() or jax.process_count() > 1:
        yield lambda: None
        return

    def handler(signum, frame):
        caught.append(signal.Signals(signum).name)
        signal.signal(signum, previous[signum])

    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(sig) is not signal.SIG_IGN:
            previous[sig] = signal.signal(sig, handler) or signal.SIG_DFL  # None: set outside Python
    try:
        yield lambda: caught[0] if caught else None
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _stop(manager, state, run: _Run, identity: dict, signal_name: str, train_config: TrainConfig,
          steps_per_epoch: int) -> None:
    """Save the state of the step just finished (with a checkpoint directory) and raise Interrupted."""
    step, total = int(state["step"]), train_config.epochs * steps_per_epoch
    if manager is None:
        raise Interrupted(f"training stopped by {signal_name} at step {step} of {total}; nothing saved (no out_dir)")
    _save(manager, state, run, identity)
    raise Interrupted(f"training stopped by {signal_name} at step {step} of {total}; checkpoint saved in "
                      f"{manager.directory}; run the same command with --resume (resume=True) to continue")


def _stderr_is_terminal() -> bool:
    """A bar redraws in place on a terminal; written to a log file it would add a line per update."""
    import sys

    return hasattr(sys.stderr, "isatty") and sys.stderr.isatty()


def _rate_text(rate: float) -> str:
    """Samples/s for the progress bar; "..." until a step after the first has been timed."""
    return "..." if np.isnan(rate) else f"{rate:.0f}"


def _check_finite(loss: np.ndarray, step: int, epoch: int, manager) -> None:
    """DivergenceError naming the (1-based) step and the first member whose loss is NaN or inf."""
    bad = np.flatnonzero(~np.isfinite(loss))
    if bad.size:
        kept = f"; last good checkpoint at step {manager.latest_step()}" if manager is not None else ""
        raise DivergenceError(
            f"training diverged at step {step} (epoch {epoch}): loss {loss[bad[0]]} for member {int(bad[0])}{kept}"
        )


def _end_epoch(state, run: _Run, val, eval_step, eval_batch: int, train_config: TrainConfig,
               steps_per_epoch: int, rate: float, load=_host_rows) -> tuple[dict, _Run]:
    """Validate (every ``val_every`` epochs and after the last), keep bests, record history, decide stopping."""
    epoch = run.epoch + 1  # 1-based number of the epoch just finished
    last = epoch == train_config.epochs
    train_members = (np.asarray(run.epoch_loss_sum) / steps_per_epoch).tolist()
    val_members = None
    best_epoch, last_improved = list(run.best_epoch), list(run.last_improved)
    if val is not None and (epoch % train_config.val_every == 0 or last):
        current = {"params": state["params"], "batch_stats": state["batch_stats"], "consts": state["consts"]}
        val_loss = _validate(eval_step, current, val, eval_batch, load)
        bad = np.flatnonzero(~np.isfinite(val_loss))
        if bad.size:
            raise DivergenceError(f"validation loss is {val_loss[bad[0]]} after epoch {epoch} for member {int(bad[0])}")
        improved = val_loss < np.asarray(state["best_val"], np.float64)
        best = _keep_best(jnp.asarray(improved), {"params": state["params"], "batch_stats": state["batch_stats"]},
                          state["best"])
        state = dict(state, best=best, best_val=jnp.where(jnp.asarray(improved), jnp.asarray(val_loss, jnp.float32),
                                                           state["best_val"]))
        for k in np.flatnonzero(improved):
            best_epoch[k] = last_improved[k] = epoch
        val_members = val_loss.tolist()
    entry = {
        "epoch": epoch,
        "step": int(state["step"]),
        "train_loss": float(np.mean(train_members)),
        "val_loss": None if val_members is None else float(np.mean(val_members)),
        "train_loss_members": train_members,
        "val_loss_members": val_members,
        "samples_per_s": float(rate) if math.isfinite(rate) else None,
    }
    patience = train_config.patience
    stop = val is not None and patience is not None and epoch - max(last_improved) >= patience
    return state, run._replace(
        epoch=epoch, step_in_epoch=0, epoch_loss_sum=[0.0] * len(train_members), history=run.history + [entry],
        best_epoch=best_epoch, last_improved=last_improved, done=last or stop, stopped_early=stop and not last,
    )
