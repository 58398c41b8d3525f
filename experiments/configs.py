"""Model and training settings per experiment budget (one place to tune them)."""

from __future__ import annotations

import dataclasses

from quadtcn import models
from quadtcn.train import TrainConfig

from .common import Budget, Setup

# Per-model training settings on top of the budget's epochs and batch size.
LEARNING_RATE = {"physics_sysid": 3e-3}


def model_config(name: str, budget: Budget, dt: float):
    """The config of ``name`` for a budget, integrating at the dataset's sample interval."""
    config = models.default_config(name, size=budget.end2end_size)
    if hasattr(config, "dt_s"):
        config = dataclasses.replace(config, dt_s=dt)
    return config


def train_config(name: str, budget: Budget, seed: int) -> TrainConfig:
    return TrainConfig(
        epochs=budget.epochs,
        batch_size=budget.batch_size,
        learning_rate=LEARNING_RATE.get(name, 1e-3),
        weight_decay=1e-4,
        schedule="cosine",
        loss="l1",
        max_steps_per_epoch=budget.max_steps_per_epoch,
        patience=None,
        seed=seed,
    )


def for_model(name: str, setup: Setup):
    """(model config, TrainConfig) of ``name`` in an experiment's setup."""
    return model_config(name, setup.budget, setup.dt), train_config(name, setup.budget, setup.args.seed)
