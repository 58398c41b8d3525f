"""Model and training settings per experiment budget (a ``quadtcn.recipes`` recipe; one place to tune them)."""

from __future__ import annotations

from quadtcn import models, workflows
from quadtcn.recipes import Recipe
from quadtcn.train import TrainConfig

from .common import Setup

# Per-model learning rates on top of the recipe's (README: at the quick budget 3e-3 reached a
# lower validation loss than 1e-3 for every learned model).
LEARNING_RATE = {"physics_sysid": 3e-3}
# Quick budget: where the CPU minutes go. End2End-TCN and LSTM-Hybrid (the paper's state of the
# art, the comparison its headline is about) get the budget's epochs: a cap decides that ranking
# (README: LSTM-Hybrid capped at 800 steps trailed End2End-TCN at 0.45 s, given the same epochs it
# leads). The TCN hybrids (slow sequential rollouts) and physics_sysid are capped in steps to fit
# the 15 minutes (600 / 300 until End2End-TCN's linear head, which left too little margin on a
# slower host); table1's ``--equal-epochs`` lifts the caps.
QUICK_STEP_CAP = {"motor_hybrid": 480, "accel_error_hybrid": 480, "combined_hybrid": 480, "physics_sysid": 240}


def model_config(name: str, budget: Recipe, dt: float, vehicle=None):
    """The config of ``name`` for a budget, integrating ``vehicle`` at the dataset's sample interval."""
    return models.default_config(name, size=budget.end2end_size, dt_s=dt, vehicle=vehicle)


def train_config(name: str, budget: Recipe, seed: int, epochs: int | None = None, *,
                 capped: bool = True) -> TrainConfig:
    """The recipe's training (AdamW, its schedule and loss) for every learned model, with ``epochs``
    when given and the per-model learning rates of ``LEARNING_RATE``.

    capped=False: no ``QUICK_STEP_CAP``, every model trains for the same epochs as End2End-TCN.
    """
    cap = None
    if capped and budget.name == "quick" and name in QUICK_STEP_CAP:
        epochs, cap = 1, QUICK_STEP_CAP[name]
    return workflows.train_config_for(budget, seed=seed, epochs=epochs, max_steps_per_epoch=cap,
                                      learning_rate=LEARNING_RATE.get(name))


def for_model(name: str, setup: Setup):
    """(model config, TrainConfig) of ``name`` in an experiment's setup."""
    return (model_config(name, setup.budget, setup.dt, setup.vehicle_for(name)),
            train_config(name, setup.budget, setup.args.seed, getattr(setup.args, "epochs", None),
                         capped=not getattr(setup.args, "equal_epochs", False)))
