"""Train one model on an experiment's setup, evaluate it on the test windows, save it: the library's
``workflows.train_and_evaluate`` with the experiment's flags and folder."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from quadtcn import models, train, workflows

from .common import Setup


class Outcome(NamedTuple):
    """One model's results: the results.json entry and its test predictions."""

    entry: dict
    pred: np.ndarray  # [N, F, 6] ensemble mean, SI
    std: np.ndarray | None  # [N, F, 6] calibrated ensemble spread (None for one member)
    target: np.ndarray  # [N, F, 6]
    variables: dict | None = None  # the trained stacked variables (leading member axis)
    model: object = None  # the Model
    vehicle: object = None  # the vehicle it integrates (a hybrid's: the prior it corrects)


def run_model(setup: Setup, name: str, config=None, train_config: train.TrainConfig | None = None, *,
              configure=None, tag: str | None = None, members: int | None = None, log=print,
              **fit_options) -> Outcome:
    """Fit ``name`` (an ensemble of ``members``, default ``--seeds``; trained as ``train_config``,
    default the run's), evaluate it on the test windows, save it to --out/models/``tag`` (default:
    the model name). ``config`` None: the library's (a hybrid's prior: this run's physics_sysid,
    trained first where missing), then ``configure(config)``; ``fit_options`` go to ``train.fit``
    (``init_variables``: a warm start). An untrained model (hold, physics) is scored alone.
    """
    tag = tag or name
    members = members or setup.args.seeds
    spec = dataclasses.replace(setup.run, model=name, members=members, train=train_config or setup.run.train)
    if name not in models.UNTRAINED:
        log(f"{tag}: {'resuming' if setup.args.resume else 'training'} ({len(setup.train)} windows, {members} member(s))")
    run = workflows.train_and_evaluate(spec, setup.out_dir / "models" / tag, setup.as_prepared(), config=config,
                                       configure=configure, prior_dir=setup.out_dir / "models" / "physics_sysid",
                                       resume=bool(setup.args.resume), progress=not setup.args.no_progress,
                                       **fit_options)
    entry = run.entry
    if name not in models.UNTRAINED:
        log(f"{tag}: {entry['params']:,} params, trained in {entry['train_seconds']:.0f} s; MSE at "
            f"{setup.window.future_steps * setup.dt:.2f} s: vel {entry['mse_velocity'][-1]:.4g}, "
            f"rate {entry['mse_body_rate'][-1]:.4g}")
    return Outcome(entry, run.scored.pred, run.scored.std, run.scored.target, run.variables, run.model, run.vehicle)
