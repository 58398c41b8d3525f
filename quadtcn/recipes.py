"""Named recipes: every default of the CLI, the experiments and ``TrainConfig`` in one place.

A recipe is how much data and compute a run spends and how it trains. ``quick`` fits a whole
Table I into about 15 minutes on a 2-core CPU, ``paper`` is the paper's settings (for a GPU) and
``test`` takes seconds (the end-to-end tests). ``TrainConfig()`` takes its values from
``DEFAULT``; ``quadtcn train --recipe NAME`` and the experiments' ``--recipe NAME`` read the same
table. This module imports nothing heavy: the CLI reads it before jax loads.
"""

from __future__ import annotations

import dataclasses

from .errors import ConfigError

# The paper's window: 0.64 s of past and 0.90 s of future (P = 64, F = 90 at 100 Hz).
PAST = "0.64s"
FUTURE = "0.90s"

# Seconds of one training step (K = 1 member, batch 32, quick sizes, P = 64, F = 90) on the
# 2-core reference host, quiet, measured by ``python -m benchmarks.step_cost`` (benchmarks/README.md).
# The quick recipe's step count is derived from them (``steps_within``).
STEP_SECONDS = {"physics_sysid": 0.011, "end2end_tcn": 0.040, "motor_hybrid": 0.058,
                "accel_error_hybrid": 0.043, "combined_hybrid": 0.070, "lstm_hybrid": 0.019}
# Seconds of training the quick main job (Table I, six trained models, one member) may spend on a
# quiet reference host. The rest of its 15 minutes goes to data, identification, compiling and
# evaluation, and to a host up to 1.5x slower (a shared host measured 1.3-1.9x these costs).
QUICK_TRAIN_SECONDS = 480.0


def steps_within(seconds: float, step_seconds: dict[str, float] = STEP_SECONDS, multiple: int = 100) -> int:
    """Optimiser steps that every model of ``step_seconds`` can take, all the same number, with the
    steps of all of them together costing at most ``seconds``; rounded down to ``multiple``.

    Equal steps at one batch size give every model the same training windows (the paper's equal
    epochs), whatever the dataset's size; the cost per step sets how many fit the time.
    """
    per_step = sum(step_seconds.values())
    return max(multiple, int(seconds / per_step) // multiple * multiple)


@dataclasses.dataclass(frozen=True)
class Recipe:
    """Data, model size and training settings of one recipe."""

    name: str
    # Training: AdamW with a cosine schedule on the L1 loss (the paper's best, Table III).
    epochs: int
    batch_size: int
    learning_rate: float
    # Every trained model's optimiser steps (TrainConfig.steps; None: ``epochs`` passes), validated
    # ``validations`` times, each time on at most ``max_val_windows`` validation windows.
    steps: int | None = None
    validations: int = 8
    max_val_windows: int | None = None
    # Windows per validation batch (None: batch_size): a rollout validated in large batches costs
    # fewer sequential steps; the error is the same sum over windows.
    eval_batch_size: int | None = None
    weight_decay: float = 1e-4
    schedule: str = "cosine"
    loss: str = "l1"
    # Stop after this many epochs with no member improving; None trains every epoch.
    patience: int | None = None
    max_steps_per_epoch: int | None = None
    # Data: steps between training window starts, a cap after striding, steps between test windows.
    train_stride: int = 1
    max_train_windows: int | None = None
    test_stride: int = 10
    # End2End-TCN's named size (quadtcn.models.SIZES).
    end2end_size: str = "quick"
    past: str = PAST
    future: str = FUTURE
    # Built-in synthetic flights generated when no dataset is given.
    sim_flights: int = 54
    sim_seconds: float = 60.0


RECIPES = {
    "quick": Recipe("quick", epochs=5, batch_size=32, learning_rate=3e-3, steps=steps_within(QUICK_TRAIN_SECONDS),
                    max_val_windows=512, eval_batch_size=256, train_stride=5, test_stride=10, end2end_size="quick"),
    "paper": Recipe("paper", epochs=50, batch_size=64, learning_rate=1e-3, train_stride=1, test_stride=1,
                    end2end_size="5"),
    "test": Recipe("test", epochs=1, batch_size=16, learning_rate=3e-3, steps=4, validations=1, max_val_windows=64,
                   train_stride=20, max_train_windows=256, test_stride=40, end2end_size="tiny", sim_flights=6,
                   sim_seconds=8.0),
}
NAMES = tuple(RECIPES)
DEFAULT = RECIPES["quick"]


def recipe(name: str) -> Recipe:
    """The recipe called ``name`` (one of ``NAMES``)."""
    try:
        return RECIPES[name]
    except KeyError:
        raise ConfigError(f"unknown recipe {name!r} (choose from {', '.join(NAMES)})") from None
