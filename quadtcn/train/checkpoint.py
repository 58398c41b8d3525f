"""Room 3, the disk: checkpoints (orbax), their checksums, the run lock and deferred interrupts.

A run training into ``out_dir`` holds ``out_dir/lock`` (``run_lock``) and writes
    checkpoints/<step>/state/...          the training state (orbax StandardSave, atomic: written to
                                          ``<step>.orbax-checkpoint-tmp`` and renamed when complete)
    checkpoints/<step>/meta/...           {"identity", "run"} as JSON (``identity``, ``Run``)
    checkpoints/<step>/checksums.json     {relative path: sha256} of every other file of the step
    run.json                              the identity with the normalisation and window geometry
Everything needed to resume a killed run and finish with exactly the parameters of an
uninterrupted one is in a checkpoint. ``restore`` takes the newest step whose checksums match and
that orbax can read; one passed over is deleted (the run writes that step again) and named in a note.
"""

from __future__ import annotations

import contextlib
import json
import signal
import threading
from pathlib import Path
from typing import Any, NamedTuple

try:
    import fcntl
except ImportError:  # not POSIX: no run lock
    fcntl = None

import jax
import orbax.checkpoint as ocp

from .. import fileio
from ..errors import ConfigError, DataError, Interrupted
from ..fitting import TrainConfig
from ..models.base import Model

CHECKPOINT_DIR = "checkpoints"
RUN_FILE = "run.json"
LOCK_FILE = "lock"  # held by the run training into out_dir (run_lock)
CHECKSUM_FILE = "checksums.json"  # in each step's directory, written once orbax has committed the step


class Run(NamedTuple):
    """The host-side bookkeeping of a run, saved as JSON next to the arrays."""

    epoch: int  # index of the epoch in progress (0-based)
    step_in_epoch: int  # steps already done in that epoch
    epoch_loss_sum: list[float]  # [K] sum of the step losses so far in that epoch
    history: list[dict[str, Any]]  # FitResult.history so far
    best_epoch: list[int]  # [K]
    last_improved: list[int]  # [K] epoch (1-based) of each member's last improvement
    train_seconds: float  # s
    done: bool
    stopped_early: bool
    initial_val: list[float] | None = None  # [K] validation error before the first step (None: not scored)

    @classmethod
    def fresh(cls, members: int) -> "Run":
        return cls(0, 0, [0.0] * members, [], [0] * members, [0] * members, 0.0, False, False)


def identity(model: Model, train_config: TrainConfig, seeds, steps_per_epoch: int, n_train: int) -> dict:
    """What a checkpoint must match to be resumed: model, configs, seeds and the data's size."""
    return {
        "model_name": model.name,
        "config": fileio.to_jsonable(model.config),
        "train_config": train_config.to_dict(),
        "seeds": list(seeds),
        "steps_per_epoch": steps_per_epoch,
        "train_windows": n_train,
    }


def manager(out_dir: Path, train_config: TrainConfig) -> ocp.CheckpointManager:
    """The orbax manager of ``out_dir/checkpoints`` (synchronous saves, ``keep_checkpoints`` kept)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    options = ocp.CheckpointManagerOptions(
        max_to_keep=train_config.keep_checkpoints, enable_async_checkpointing=False, create=True,
        cleanup_tmp_directories=True,  # a save cut short by a crash leaves only a *.orbax-checkpoint-tmp dir
    )
    return ocp.CheckpointManager((out_dir / CHECKPOINT_DIR).absolute(), options=options)


@contextlib.contextmanager
def run_lock(out_dir: Path):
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


def write_run_file(out_dir: Path, record: dict) -> None:
    """``out_dir/run.json`` (process 0 only: processes share out_dir)."""
    if jax.process_index() == 0:
        fileio.write_json(out_dir / RUN_FILE, record)


# ----------------------------------------------------------------------------- save and restore


def save(mgr: ocp.CheckpointManager, state: dict, run: Run, ident: dict) -> None:
    """Checkpoint ``state`` at its step (once per step), then record the checksums of its files."""
    step = int(state["step"])
    if mgr.latest_step() == step:
        return
    meta = {"identity": ident, "run": run._asdict()}
    items = ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(fileio.to_jsonable(meta)))
    mgr.save(step, args=items)
    mgr.wait_until_finished()
    if jax.process_index() == 0:  # the step is committed: every process's files are in place
        directory = _step_dir(mgr, step)
        fileio.write_json(directory / CHECKSUM_FILE, fileio.tree_checksums(directory, exclude=(CHECKSUM_FILE,)))


def _step_dir(mgr: ocp.CheckpointManager, step: int) -> Path:
    return Path(mgr.directory) / str(step)


def damage(mgr: ocp.CheckpointManager, step: int) -> str | None:
    """Why checkpoint ``step`` is damaged by its checksums (a file named), or None when they match."""
    directory = _step_dir(mgr, step)
    try:
        expected = (directory / CHECKSUM_FILE).read_text()
    except FileNotFoundError:
        return f"{directory / CHECKSUM_FILE} missing (the save did not finish)"
    try:
        expected = json.loads(expected)
    except ValueError:
        return f"{directory / CHECKSUM_FILE} is not valid JSON"
    bad = fileio.damaged_files(directory, expected)
    if not bad:
        return None
    kind = "missing" if not (directory / bad[0]).is_file() else "checksum mismatch"
    more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
    return f"{directory / bad[0]}: {kind}{more}"


def restore(mgr: ocp.CheckpointManager, state: dict, ident: dict) -> tuple[dict, Run, tuple[str, ...]]:
    """(state, run, notes) from the newest good checkpoint: checksums matching and readable by orbax.

    A damaged one (a crash mid-write, a bad disk) is passed over for the one before it, so a run
    loses at most ``checkpoint_every`` steps, never its training; the notes say which were passed
    over. DataError when none is good, ConfigError when the good one was made by another run.
    """
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, state)
    damaged: list[tuple[int, str]] = []
    for step in sorted(mgr.all_steps(), reverse=True):
        reason = damage(mgr, step)
        if reason is None:
            try:
                restored = mgr.restore(
                    step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore())
                )
                break
            except Exception as error:  # orbax raises many types for unreadable files
                reason = f"unreadable ({type(error).__name__})"
        damaged.append((step, reason))
    else:
        listed = "; ".join(f"step {s}: {why}" for s, why in damaged) or "none"
        raise DataError(f"resume: no good checkpoint in {mgr.directory} (damaged: {listed}); "
                        "start again without --resume")
    for bad, _ in damaged:  # the run will write these steps again
        mgr.delete(bad)
    _check_identity(restored.meta["identity"], ident, step, mgr)
    notes = tuple(f"resume: checkpoint step {bad} in {mgr.directory} is damaged ({why}); resumed from step {step}"
                  for bad, why in damaged)
    return restored.state, Run(**restored.meta["run"]), notes


def _check_identity(saved: dict, ident: dict, step: int, mgr: ocp.CheckpointManager) -> None:
    saved = dict(saved, config=_current(saved.get("config"), ident["model_name"]))
    for key, value in ident.items():
        if fileio.to_jsonable(saved.get(key)) != fileio.to_jsonable(value):
            raise ConfigError(
                f"resume: checkpoint step {step} in {mgr.directory} was made with a different {key} "
                f"({saved.get(key)!r} != {value!r})"
            )


def _current(config, model_name: str):
    """A checkpoint's model config as this version writes it (a renamed option under its new
    name), so a run checkpointed before a rename resumes; as saved where it does not rebuild."""
    from ..models import config_from_dict

    try:
        return fileio.to_jsonable(config_from_dict(model_name, config))
    except (ConfigError, TypeError, ValueError):
        return config


# ----------------------------------------------------------------------------- signals


@contextlib.contextmanager
def deferred_interrupts():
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


def stop(mgr: ocp.CheckpointManager | None, state: dict, run: Run, ident: dict, signal_name: str,
         total_steps: int) -> None:
    """Save the state of the step just finished (with a checkpoint directory) and raise Interrupted."""
    step = int(state["step"])
    if mgr is None:
        raise Interrupted(f"training stopped by {signal_name} at step {step} of {total_steps}; "
                          "nothing saved (no out_dir)")
    save(mgr, state, run, ident)
    raise Interrupted(f"training stopped by {signal_name} at step {step} of {total_steps}; checkpoint saved in "
                      f"{mgr.directory}; run the same command with --resume (resume=True) to continue")
