"""Room 2, the loop: ``fit`` runs epochs of the compiled step, validates, keeps bests, reports progress.

    result = fit("end2end_tcn", None, FitData(train, val, norm), TrainConfig(epochs=5), seeds=[0, 1, 2])

The data order depends only on ``TrainConfig.seed`` (epoch e visits the training windows in
``windows.epoch_permutation(n, seed, e)``, full batches only); every member keeps its own
best-on-validation variables. With ``out_dir`` the loop checkpoints every ``checkpoint_every``
steps through ``checkpoint`` and resumes from there. Progress goes to stderr: a tqdm bar per
epoch on a terminal, one line per epoch otherwise (a log file).
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from .. import distributed
from ..data import windowing
from ..errors import ConfigError, DataError, DivergenceError
from ..fitting import FitData, FitResult, TrainConfig
from ..models.base import Model, Variables
from . import checkpoint, selection
from .step import check_seeds, compiled, init_members, initial_state, keep_best, loss_weights, resolve_model, \
    state_shardings


def fit(
    model: str | Model,
    config: Any,
    data: FitData,
    train_config: TrainConfig,
    seeds: Sequence[int] = (0,),
    *,
    out_dir: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    callback: Callable[[dict[str, Any]], None] | None = None,
    data_parallel: str = "auto",
    shard: str = "batch",
    devices: Sequence[jax.Device] | None = None,
    init_variables: Variables | None = None,
) -> FitResult:
    """Train K = len(seeds) members of ``model`` together and keep each one's best-on-val variables.

    Args:
        model: a registered model name (built with ``config``, None = default) or a built Model.
        config: the model config, or None.
        data: train / val windows and the normalisation statistics.
        train_config: optimiser, loss, schedule, stopping and checkpointing.
        seeds: one int per member (its init and dropout keys; default one member, seed 0).
        out_dir: where checkpoints (``checkpoints/``) and ``run.json`` go; None = no checkpoints.
        resume: continue from the newest good checkpoint in ``out_dir`` (a fresh start if there is
            none); the model, its config, the train config, the seeds and the number of training
            windows must match the checkpoint's (ConfigError otherwise). Damaged checkpoints are
            passed over and named in ``FitResult.notes``; none good is a DataError. Without it, an
            ``out_dir`` that already holds checkpoints is a ConfigError.
        progress: report each epoch on stderr (a tqdm bar on a terminal, else one line per epoch).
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
        init_variables: a warm start: stacked variables of K members of this model (a previous
            ``FitResult.variables``) to train on from instead of fresh ones; their normalisation
            (``consts``) is kept, so ``data.norm`` only checks the windows. ConfigError if their
            structure or shapes differ from a fresh init's.

    Raises DivergenceError naming the step and member when a loss is NaN or inf (the last good
    checkpoint stays on disk), ConfigError for inconsistent settings or a mismatched checkpoint.
    SIGINT (Ctrl-C) or SIGTERM during training stops it after the current step: that step is
    checkpointed (with ``out_dir``) and ``quadtcn.errors.Interrupted`` (a KeyboardInterrupt) is
    raised; a second signal interrupts at once.
    """
    built = resolve_model(model, config)
    seeds = check_seeds(seeds)
    distributed.check_options(data_parallel, shard)
    train_config = train_config.periods(len(data.train))
    norm, val, example = _inputs(data, train_config)
    variables, dropout_keys = init_members(built, seeds, example, norm)
    if init_variables is not None:
        variables = warm_start(variables, init_variables)
    common = dict(model_name=built.name, config=built.config, train_config=train_config, norm=norm, seeds=seeds,
                  window=_window_info(data.train))
    k, n_train = len(seeds), len(data.train)
    if not jax.tree.leaves(variables["params"]):  # hold, physics: nothing to train
        return FitResult(variables=variables, history=[], best_epoch=(0,) * k, train_seconds=0.0,
                         stopped_early=False, **common)
    if out_dir is None and resume:
        raise ConfigError("fit: resume=True needs out_dir")
    placement = distributed.make_placement(
        data_parallel, shard, members=k, devices=devices,
        batch_sizes=(train_config.batch_size, train_config.eval_batch_size or train_config.batch_size))
    steps_per_epoch = min(n_train // train_config.batch_size, train_config.max_steps_per_epoch or n_train)
    if steps_per_epoch < 1:
        raise DataError(f"fit: {n_train} training windows give no full batch of {train_config.batch_size}")
    programs = compiled(model, config, train_config, train_config.epochs * steps_per_epoch, placement)
    layout = _layout(placement)
    state = layout.put(initial_state(variables, dropout_keys, programs.tx))
    run, notes = checkpoint.Run.fresh(k), ()
    ident = checkpoint.identity(built, train_config, seeds, steps_per_epoch, n_train)
    with contextlib.ExitStack() as stack:  # closes, in reverse: signal handlers, checkpoints, the run lock
        mgr = None
        if out_dir is not None:
            out = Path(out_dir)
            stack.enter_context(checkpoint.run_lock(out))
            mgr = stack.enter_context(contextlib.closing(checkpoint.manager(out, train_config)))
            if mgr.latest_step() is not None:
                if not resume:
                    raise ConfigError(f"fit: {mgr.directory} already holds checkpoints; "
                                      "pass resume=True or use a new out_dir")
                state, run, notes = checkpoint.restore(mgr, state, ident)
            checkpoint.write_run_file(out, dict(ident, norm=norm, window=common["window"]))
        target_std = layout.to_device(norm["target_std"])
        weights = layout.to_device(loss_weights(train_config, example["targets"].shape[1]))
        steps = _Steps(lambda state, batch: programs.train_step(state, batch, target_std, weights),
                       lambda variables, batch, mask: programs.eval_step(variables, batch, mask, target_std, weights),
                       layout.load, layout.fix)
        if not run.done:
            if val is not None and run.initial_val is None and not run.history and run.step_in_epoch == 0:
                state, run = _score_start(state, run, val, steps, train_config)
            state, run = _loop(state, run, data.train, val, steps, train_config, steps_per_epoch,
                               _Saver(mgr, ident, stack.enter_context(checkpoint.deferred_interrupts())),
                               progress, callback)
    if val is not None and train_config.select == "consistent":
        state, run, kept = selection.keep_start_unless_consistent(state, run, variables, val, steps, train_config,
                                                                  placement)
        notes = (*notes, *kept)
    return _result(state, run, val is not None, placement, notes, common)


def warm_start(fresh: Variables, given: Variables) -> Variables:
    """``given`` as float32 arrays, checked against a fresh init's tree structure and shapes."""
    if jax.tree.structure(fresh) != jax.tree.structure(given):
        raise ConfigError("fit: init_variables do not have this model's structure (another model or config?)")
    for a, b in zip(jax.tree.leaves(fresh), jax.tree.leaves(given)):
        if np.shape(a) != np.shape(b):
            raise ConfigError(f"fit: init_variables hold a {np.shape(b)} array where this model and member count "
                              f"have {np.shape(a)}")
    return jax.tree.map(lambda a, b: jnp.asarray(b, a.dtype), fresh, given)


def _inputs(data: FitData, train_config: TrainConfig) -> tuple[dict, windowing.Windows | None, dict]:
    """(float32 norm, validation windows or None, an example batch of up to batch_size windows)."""
    norm = {k: np.asarray(v, np.float32) for k, v in data.norm.items()}
    if "target_std" not in norm:
        raise DataError("fit: normalisation statistics lack 'target_std'")
    if len(data.train) == 0:
        raise DataError("fit: no training windows")
    val = data.val if data.val is not None and len(data.val) > 0 else None
    example = windowing.gather(data.train, np.arange(min(train_config.batch_size, len(data.train))))
    return norm, val, example


def _result(state, run: checkpoint.Run, validated: bool, placement, notes: tuple[str, ...], common: dict) -> FitResult:
    """The FitResult of a finished loop: each member's best variables (its last without validation)."""
    final = state["best"] if validated else {"params": state["params"], "batch_stats": state["batch_stats"]}
    final = {"params": final["params"], "batch_stats": final["batch_stats"], "consts": state["consts"]}
    if placement is not None:  # whole on every device, so every process can read and save it
        final = distributed.reshard(final, distributed.replicated(placement))
    k = len(common["seeds"])
    return FitResult(variables=final, history=run.history,
                     best_epoch=tuple(run.best_epoch) if validated else (len(run.history),) * k,
                     initial_val_loss=None if run.initial_val is None else tuple(run.initial_val),
                     train_seconds=run.train_seconds, stopped_early=run.stopped_early, notes=notes, **common)


def _window_info(train: windowing.Windows) -> dict[str, Any]:
    spec = getattr(train, "spec", None)
    return {
        "past_steps": getattr(spec, "past_steps", None),
        "future_steps": getattr(spec, "future_steps", None),
        "dt": getattr(train, "dt", None),
    }


# ----------------------------------------------------------------------------- device layout


class _Layout(NamedTuple):
    """Where arrays go: put(state) lays the state out, to_device(array) puts a replicated array,
    load(rows, n) builds a batch of n windows from rows(slice), fix(state) restores the step's
    layout after the host-side validation bookkeeping (None: nothing to restore)."""

    put: Callable
    to_device: Callable
    load: Callable
    fix: Callable | None


def _host_rows(rows: Callable[[slice], Any], global_rows: int) -> Any:
    """The single-device loader: every row, as host arrays (``distributed.global_batch`` shards them)."""
    return rows(slice(None))


def _layout(placement: distributed.Placement | None) -> _Layout:
    if placement is None:
        return _Layout(lambda state: state, jnp.asarray, _host_rows, None)
    shardings, batch_sharding = state_shardings(placement), distributed.batch_sharding(placement)
    # multi-device: this process gathers its rows only; the result is global arrays
    load = functools.partial(distributed.global_batch, sharding=batch_sharding)
    return _Layout(functools.partial(distributed.put, shardings=shardings),
                   functools.partial(distributed.put, shardings=distributed.replicated(placement)),
                   load, functools.partial(distributed.reshard, shardings=shardings))


# ----------------------------------------------------------------------------- the loop


class _Steps(NamedTuple):
    """train(state, batch) -> (state, loss [K]); eval(variables, batch, mask) -> summed loss [K];
    the loader and layout fix of ``_Layout``."""

    train: Callable
    eval: Callable
    load: Callable = _host_rows
    fix: Callable | None = None


class _Saver(NamedTuple):
    """The checkpoint side of the loop: manager (None: no out_dir), identity, interrupted()."""

    mgr: Any
    ident: dict
    interrupted: Callable[[], str | None] = lambda: None

    def save(self, state, run: checkpoint.Run) -> None:
        if self.mgr is not None:
            checkpoint.save(self.mgr, state, run, self.ident)


def _loop(state, run: checkpoint.Run, train, val, steps: _Steps, train_config: TrainConfig, steps_per_epoch: int,
          saver: _Saver, progress: bool, callback) -> tuple[dict, checkpoint.Run]:
    """Run epochs from ``run.epoch`` / ``run.step_in_epoch`` until done, checkpointing on the way.

    After each step: the epoch's end (validation, bests, history), a checkpoint every
    ``checkpoint_every`` steps and at the end, the callback, and a caught signal (the loop then
    saves that step and raises Interrupted).
    """
    started, seconds_before = time.perf_counter(), run.train_seconds
    while not run.done:
        epoch = run.epoch
        batches = windowing.iterate_batches(train, train_config.batch_size, seed=train_config.seed, epoch=epoch)
        batches = itertools.islice(batches, run.step_in_epoch, steps_per_epoch)
        loss_sum = np.asarray(run.epoch_loss_sum, np.float64)
        rate = _Rate(train_config.batch_size)
        with _Progress(progress, epoch, train_config.epochs, steps_per_epoch, run.step_in_epoch) as bar:
            for idx in batches:
                step = int(state["step"])
                state, loss = steps.train(state, steps.load(lambda rows: windowing.gather(train, idx[rows]), len(idx)))
                loss = np.asarray(loss, np.float64)
                _check_finite(loss, step + 1, epoch + 1, saver.mgr)
                loss_sum += loss
                bar.step(loss, rate.tick())
                run = run._replace(step_in_epoch=run.step_in_epoch + 1, epoch_loss_sum=loss_sum.tolist(),
                                   train_seconds=seconds_before + time.perf_counter() - started)
                if run.step_in_epoch == steps_per_epoch:
                    state, run = _end_epoch(state, run, val, steps, train_config, steps_per_epoch, rate.value)
                    state = steps.fix(state) if steps.fix is not None else state
                    bar.end(run.history[-1])
                if int(state["step"]) % train_config.checkpoint_every == 0 or run.done:
                    saver.save(state, run)
                if callback is not None:
                    callback({"step": int(state["step"]), "epoch": epoch + 1, "loss": loss.tolist()})
                if saver.interrupted() is not None and not run.done:
                    checkpoint.stop(saver.mgr, state, run, saver.ident, saver.interrupted(),
                                    train_config.epochs * steps_per_epoch)
    return state, run


def _check_finite(loss: np.ndarray, step: int, epoch: int, mgr) -> None:
    """DivergenceError naming the (1-based) step and the first member whose loss is NaN or inf."""
    bad = np.flatnonzero(~np.isfinite(loss))
    if bad.size:
        kept = f"; last good checkpoint at step {mgr.latest_step()}" if mgr is not None else ""
        raise DivergenceError(
            f"training diverged at step {step} (epoch {epoch}): loss {loss[bad[0]]} for member {int(bad[0])}{kept}"
        )


def _score_start(state, run: checkpoint.Run, val, steps: _Steps, train_config: TrainConfig):
    """Validate the initial variables and make them every member's best so far: a model that starts
    as a good prior (a hybrid is its physics) keeps it unless training beats it on validation."""
    current = {"params": state["params"], "batch_stats": state["batch_stats"], "consts": state["consts"]}
    val_loss = selection.validate(steps, current, val, train_config.eval_batch_size or train_config.batch_size)
    scored = np.where(np.isfinite(val_loss), val_loss, np.inf)  # a start that diverges is never kept
    state = dict(state, best_val=jnp.asarray(scored, jnp.float32))
    state = steps.fix(state) if steps.fix is not None else state
    return state, run._replace(initial_val=val_loss.tolist())


def _end_epoch(state, run: checkpoint.Run, val, steps: _Steps, train_config: TrainConfig, steps_per_epoch: int,
               rate: float) -> tuple[dict, checkpoint.Run]:
    """Validate (every ``val_every`` epochs and after the last), keep bests, record history, decide stopping."""
    epoch = run.epoch + 1  # 1-based number of the epoch just finished
    last = epoch == train_config.epochs
    train_members = (np.asarray(run.epoch_loss_sum) / steps_per_epoch).tolist()
    val_members = None
    best_epoch, last_improved = list(run.best_epoch), list(run.last_improved)
    if val is not None and (epoch % train_config.val_every == 0 or last):
        current = {"params": state["params"], "batch_stats": state["batch_stats"], "consts": state["consts"]}
        val_loss = selection.validate(steps, current, val, train_config.eval_batch_size or train_config.batch_size)
        bad = np.flatnonzero(~np.isfinite(val_loss))
        if bad.size:
            raise DivergenceError(f"validation loss is {val_loss[bad[0]]} after epoch {epoch} for member {int(bad[0])}")
        improved = jnp.asarray(val_loss < np.asarray(state["best_val"], np.float64))
        best = keep_best(improved, {"params": state["params"], "batch_stats": state["batch_stats"]}, state["best"])
        state = dict(state, best=best, best_val=jnp.where(improved, jnp.asarray(val_loss, jnp.float32),
                                                          state["best_val"]))
        for k in np.flatnonzero(np.asarray(improved)):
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


# ----------------------------------------------------------------------------- progress


class _Rate:
    """Training windows per second in an epoch, leaving out its first step (it may include
    compiling): NaN until a second step has been timed."""

    def __init__(self, batch_size: int):
        self.batch_size, self.steps, self.start, self.value = batch_size, 0, time.perf_counter(), float("nan")

    def tick(self) -> float:
        self.steps += 1
        if self.steps == 1:
            self.start = time.perf_counter()
        else:
            self.value = (self.steps - 1) * self.batch_size / max(time.perf_counter() - self.start, 1e-9)
        return self.value


def _stderr_is_terminal() -> bool:
    """A bar redraws in place on a terminal; written to a log file it would add a line per update."""
    return hasattr(sys.stderr, "isatty") and sys.stderr.isatty()


def _rate_text(rate: float) -> str:
    """Samples/s for the progress report; "..." until a step after the first has been timed."""
    return "..." if np.isnan(rate) else f"{rate:.0f}"


class _Progress:
    """One epoch's progress on stderr (process 0 only, when asked): a tqdm bar on a terminal;
    otherwise one line when the epoch ends (epoch, train loss, validation loss, samples/s)."""

    def __init__(self, enabled: bool, epoch: int, epochs: int, steps: int, done: int):
        enabled = enabled and jax.process_index() == 0
        terminal = _stderr_is_terminal()
        self.label, self.lines, self.rate = f"epoch {epoch + 1}/{epochs}", enabled and not terminal, float("nan")
        self.bar = tqdm(total=steps, initial=done, desc=self.label, disable=not (enabled and terminal), leave=True,
                        dynamic_ncols=True)

    def __enter__(self) -> "_Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.bar.close()

    def step(self, loss: np.ndarray, rate: float) -> None:
        """After a step: loss [K] (the bar shows the mean over members), rate in samples/s."""
        self.rate = rate
        self.bar.update(1)
        self.bar.set_postfix(loss=f"{loss.mean():.4g}", samples_s=_rate_text(rate))

    def end(self, entry: dict[str, Any]) -> None:
        """After the epoch's bookkeeping: ``entry`` is its FitResult.history record."""
        val = entry["val_loss"]
        if val is not None:
            self.bar.set_postfix(loss=f"{entry['train_loss']:.4g}", val=f"{val:.4g}", samples_s=_rate_text(self.rate))
        if self.lines:
            shown = f", val {val:.4g}" if val is not None else ""
            sys.stderr.write(f"{self.label}: step {entry['step']}, loss {entry['train_loss']:.4g}{shown}, "
                             f"{_rate_text(self.rate)} samples/s\n")
            sys.stderr.flush()
