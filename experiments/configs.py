"""Model and training settings per experiment budget (one place to tune them)."""

from __future__ import annotations

from quadtcn import models
from quadtcn.train import TrainConfig

from .common import Budget, Setup

# Per-model learning rates on top of the budget's (README: at the quick budget 3e-3 reached a
# lower validation loss than 1e-3 for every learned model).
LEARNING_RATE = {"physics_sysid": 3e-3}
# Quick budget: where the CPU minutes go. End2End-TCN and LSTM-Hybrid (the paper's state of the
# art, the comparison its headline is about) get the budget's epochs: a cap decides that ranking
# (README: LSTM-Hybrid capped at 800 steps trailed End2End-TCN at 0.45 s, given the same epochs it
# leads). The TCN hybrids (slow sequential rollouts) and physics_sysid are capped in steps to fit
# the 15 minutes (600 / 300 until End2End-TCN's linear head, which left too little margin on a
# slower host); table1's ``--equal-epochs`` lifts the caps.
QUICK_STEP_CAP = {"motor_hybrid": 480, "accel_error_hybrid": 480, "combined_hybrid": 480, "physics_sysid": 240}


def model_config(name: str, budget: Budget, dt: float, vehicle=None):
    """The config of ``name`` for a budget, integrating ``vehicle`` at the dataset's sample interval."""
    return models.default_config(name, size=budget.end2end_size, dt_s=dt, vehicle=vehicle)


def train_config(name: str, budget: Budget, seed: int, epochs: int | None = None, *,
                 capped: bool = True) -> TrainConfig:
    """Adam with weight decay, cosine schedule, L1 loss (the paper's best) for every learned model.

    capped=False: no ``QUICK_STEP_CAP``, every model trains for the same epochs as End2End-TCN.
    """
    epochs, cap = epochs or budget.epochs, budget.max_steps_per_epoch
    if capped and budget.name == "quick" and name in QUICK_STEP_CAP:
        epochs, cap = 1, QUICK_STEP_CAP[name]
    return TrainConfig(
        epochs=epochs,
        batch_size=budget.batch_size,
        learning_rate=LEARNING_RATE.get(name, budget.learning_rate),
        weight_decay=1e-4,
        schedule="cosine",
        loss="l1",
        max_steps_per_epoch=cap,
        patience=None,
        seed=seed,
    )


def for_model(name: str, setup: Setup):
    """(model config, TrainConfig) of ``name`` in an experiment's setup."""
    return (model_config(name, setup.budget, setup.dt, setup.vehicle_for(name)),
            train_config(name, setup.budget, setup.args.seed, getattr(setup.args, "epochs", None),
                         capped=not getattr(setup.args, "equal_epochs", False)))
