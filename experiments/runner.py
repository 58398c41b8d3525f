"""Train one model on an experiment's setup, evaluate it on the test windows, save it."""

from __future__ import annotations

import functools
import time
from typing import NamedTuple

import jax
import numpy as np

from quadtcn import ensemble, metrics, models, train, vehicles, workflows
from quadtcn.evaluate import predict_windows, summarize

from .common import Setup, eval_batch_size


class Outcome(NamedTuple):
    """One model's results: the results.json entry and its test predictions."""

    entry: dict
    pred: np.ndarray  # [N, F, 6] ensemble mean, SI
    std: np.ndarray | None  # [N, F, 6] calibrated ensemble spread (None for one member)
    target: np.ndarray  # [N, F, 6]


def count_params(variables, members: int) -> int:
    """Trainable parameters of one ensemble member."""
    return int(sum(np.size(x) for x in jax.tree_util.tree_leaves(variables["params"])) // max(members, 1))


def run_model(setup: Setup, name: str, config, train_config: train.TrainConfig, *, tag: str | None = None,
              log=print) -> Outcome:
    """Fit ``name`` (an ensemble of ``--seeds`` members), evaluate on the test windows, save it.

    ``tag`` names the saved model and its checkpoints (default: the model name).
    """
    tag = tag or name
    model = models.build(name, config)
    members = setup.args.seeds
    data = train.FitData(train=setup.train, val=setup.val, norm=setup.norm)
    ckpt_dir = setup.out_dir / "checkpoints" / tag
    resume = bool(setup.args.resume) and ckpt_dir.exists()
    log(f"{tag}: {'resuming' if resume else 'training'} ({len(setup.train)} windows, {members} member(s))")
    extra = {"source": setup.source, "vehicle": vehicles.to_dict(setup.vehicle_for(name) or setup.vehicle)}
    result = workflows.fit_and_save(model, None, data, train_config, seed=setup.args.seed, members=members,
                                    model_dir=setup.out_dir / "models" / tag, checkpoint_dir=ckpt_dir,
                                    split=setup.split, extra=extra, resume=resume, progress=not setup.args.no_progress)
    # ensemble_predict compiles once per model and batch shape, the variables an argument (not constants)
    predict = functools.partial(ensemble.ensemble_predict, model, result.variables)
    start = time.perf_counter()
    batch = eval_batch_size(setup)
    pred, target, std = predict_windows(predict, setup.test, batch_size=batch)
    eval_seconds = time.perf_counter() - start
    entry = {"params": count_params(result.variables, members), "train_seconds": float(result.train_seconds),
             "train_steps": int(result.history[-1]["step"]) if result.history else 0,
             "eval_seconds": eval_seconds, "members": members, "best_epoch": list(result.best_epoch)}
    calibrated = None
    if members > 1:
        val_pred, val_target, val_std = predict_windows(predict, setup.val, batch_size=batch)
        scale = metrics.fit_spread_scale(val_pred, val_std, val_target)
        calibrated = std * scale[None]
        entry.update({f"raw_{k}": v for k, v in summarize(pred, target, std).items() if k in ("coverage_2sigma", "nll")})
        entry["spread_scale"] = scale.tolist()
    entry.update(summarize(pred, target, calibrated))
    log(f"{tag}: {entry['params']:,} params, trained in {entry['train_seconds']:.0f} s; "
        f"MSE at {setup.spec.future_steps * setup.dt:.2f} s: vel {entry['mse_velocity'][-1]:.4g}, rate {entry['mse_body_rate'][-1]:.4g}")
    return Outcome(entry, pred, calibrated, target)
