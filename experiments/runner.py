"""Train one model on an experiment's setup, evaluate it on the test windows, save it."""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import jax
import numpy as np

from quadtcn import ensemble, models, saving, train, vehicles, workflows
from quadtcn.evaluate import score

from .common import Setup, eval_batch_size


class Outcome(NamedTuple):
    """One model's results: the results.json entry and its test predictions."""

    entry: dict
    pred: np.ndarray  # [N, F, 6] ensemble mean, SI
    std: np.ndarray | None  # [N, F, 6] calibrated ensemble spread (None for one member)
    target: np.ndarray  # [N, F, 6]
    variables: dict | None = None  # the trained stacked variables (leading member axis)


def count_params(variables, members: int) -> int:
    """Trainable parameters of one ensemble member."""
    return int(sum(np.size(x) for x in jax.tree_util.tree_leaves(variables["params"])) // max(members, 1))


def run_model(setup: Setup, name: str, config, train_config: train.TrainConfig, *, tag: str | None = None,
              members: int | None = None, log=print, **fit_options) -> Outcome:
    """Fit ``name`` (an ensemble of ``members``, default ``--seeds``), evaluate on the test windows, save it.

    ``tag`` names the saved model and its checkpoints (default: the model name); ``fit_options`` go to
    ``train.fit`` (``init_variables``: a warm start).
    """
    tag = tag or name
    model = models.build(name, config)
    members = members or setup.args.seeds
    data = train.FitData(train=setup.train, val=setup.val, norm=setup.norm)
    ckpt_dir = setup.out_dir / "checkpoints" / tag
    resume = bool(setup.args.resume) and ckpt_dir.exists()
    log(f"{tag}: {'resuming' if resume else 'training'} ({len(setup.train)} windows, {members} member(s))")
    extra = {"source": setup.source, "vehicle": vehicles.to_dict(setup.vehicle_for(name) or setup.vehicle)}
    result = workflows.fit_and_save(model, None, data, train_config, seed=setup.args.seed, members=members,
                                    model_dir=setup.out_dir / "models" / tag, checkpoint_dir=ckpt_dir,
                                    split=setup.split, extra=extra, resume=resume, progress=not setup.args.no_progress,
                                    **fit_options)
    # one pass gives every member's prediction, so the ensemble's and each member's errors; compiled
    # once per model and batch shape, the variables an argument (not constants)
    predict = functools.partial(ensemble.member_predictions, model, result.variables)
    start = time.perf_counter()
    scale = (saving.read_metadata(setup.out_dir / "models" / tag).get("extra") or {}).get("spread_scale")
    scored = score(predict, setup.test, spread_scale=scale, batch_size=eval_batch_size(setup))
    entry = {"params": count_params(result.variables, members), "train_seconds": float(result.train_seconds),
             "train_steps": int(result.history[-1]["step"]) if result.history else 0,
             "batch_size": train_config.batch_size, "eval_seconds": time.perf_counter() - start, "members": members,
             "best_epoch": list(result.best_epoch), "initial_val_loss": result.initial_val_loss,
             "best_val_loss": _best_val(result), **scored.entry}
    log(f"{tag}: {entry['params']:,} params, trained in {entry['train_seconds']:.0f} s; "
        f"MSE at {setup.window.future_steps * setup.dt:.2f} s: vel {entry['mse_velocity'][-1]:.4g}, rate {entry['mse_body_rate'][-1]:.4g}")
    return Outcome(entry, scored.pred, scored.std, scored.target, result.variables)


def _best_val(result) -> list[float] | None:
    """Each member's validation error of its kept variables: the lowest it scored, from before the
    first step on (None: no validation)."""
    if result.initial_val_loss is None:
        return None
    scores = [result.initial_val_loss] + [h["val_loss_members"] for h in result.history if h["val_loss_members"]]
    return np.min(np.asarray(scores, np.float64), axis=0).tolist()
