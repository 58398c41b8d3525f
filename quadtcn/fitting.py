"""What a fit takes and gives: ``TrainConfig``, ``FitData``, ``FitResult``.

These are plain records, free of optax and orbax, so ``quadtcn.saving`` can read and write a fit
without loading the training code (``quadtcn.train`` re-exports all three). ``TrainConfig``'s
defaults are the ``quick`` recipe's (``quadtcn.recipes.DEFAULT``): a default lives in one place.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple, Sequence

import numpy as np

from . import recipes
from .data import windowing
from .errors import ConfigError
from .data.flight import TARGET_DIM

SCHEDULES = ("constant", "cosine", "warmup_cosine")
LOSSES = ("l1", "l2", "wl2")
SELECTIONS = ("best", "consistent")
HORIZON_WEIGHTINGS = ("uniform", "linear")
# The TrainConfig fields a recipe sets (quadtcn.recipes.Recipe has the same names).
RECIPE_FIELDS = ("epochs", "batch_size", "learning_rate", "weight_decay", "schedule", "loss", "patience",
                 "max_steps_per_epoch", "steps", "validations", "eval_batch_size")
_DEFAULT = recipes.DEFAULT


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """How to train; JSON round-trip with ``to_dict`` / ``from_dict``; ``from_recipe`` for a named recipe.

    The loss is computed on normalised errors ``(pred - target) / norm["target_std"]`` over all
    F future steps and 6 outputs:
        l1   mean |e|                      (the paper's best, Table III)
        l2   mean e**2
        wl2  weighted L2: sum(w_h * w_o * e**2) / sum(w_h * w_o), with per-output weights w_o
             (``output_weights``, body_rate p q r then vel x y z) and per-horizon weights w_h
             (``horizon_weighting``: uniform, or linear w_h = h / F to stress long horizons).
    The paper does not give its WL2 weights; the defaults make wl2 equal to l2. Setting weights
    with another loss is an error (they would be ignored). Fields marked (recipe) default to
    ``quadtcn.recipes.DEFAULT``'s values.
    """

    epochs: int = _DEFAULT.epochs  # (recipe) passes over the training windows
    batch_size: int = _DEFAULT.batch_size  # (recipe) windows per step (every member sees the same batch)
    eval_batch_size: int | None = None  # windows per validation batch; None = batch_size
    learning_rate: float = _DEFAULT.learning_rate  # (recipe) peak learning rate of optax.adamw
    weight_decay: float = _DEFAULT.weight_decay  # (recipe) adamw decoupled weight decay, every trainable leaf
    schedule: str = _DEFAULT.schedule  # (recipe) learning rate over all steps: constant | cosine | warmup_cosine
    warmup_fraction: float = 0.05  # warmup_cosine: fraction of all steps with a linear ramp from 0
    loss: str = _DEFAULT.loss  # (recipe) l1 | l2 | wl2 (see above)
    output_weights: tuple[float, ...] = (1.0,) * TARGET_DIM  # wl2: weight of each of the 6 outputs
    horizon_weighting: str = "uniform"  # wl2: uniform | linear (weight h / F at horizon h)
    max_steps_per_epoch: int | None = _DEFAULT.max_steps_per_epoch  # (recipe) cap; None = every full batch
    # Optimiser steps in all (None: epochs x steps per epoch). When set, "epochs" become ``validations``
    # periods of equal length (at most one pass each), so a small dataset gets many passes and a
    # large one a fraction of a pass; the total is rounded up to whole periods (``periods``).
    steps: int | None = None
    validations: int = 8  # with steps: how many times validation runs (after each period)
    val_every: int = 1  # validate every this many epochs (and after the last)
    patience: int | None = _DEFAULT.patience  # (recipe) stop after this many epochs with no member improving
    checkpoint_every: int = 500  # save a checkpoint every this many steps (and at the end)
    keep_checkpoints: int = 2  # how many recent checkpoints to keep on disk
    grad_clip: float | None = None  # clip each member's gradient to this global norm; None = off
    seed: int = 0  # data-order seed: epoch e uses windows.epoch_permutation(n, seed, e)
    # Which variables a member keeps: "best", its best validation error (the start included);
    # "consistent", the same, but the start (a hybrid's physics, a warm start) unless the best's
    # gain over it, relative and per validation flight, is larger on average than twice its
    # standard error over those flights. A gain of one lucky flight is not a gain.
    select: str = "consistent"

    def __post_init__(self):
        _check_choice("schedule", self.schedule, SCHEDULES)
        _check_choice("loss", self.loss, LOSSES)
        _check_choice("select", self.select, SELECTIONS)
        _check_choice("horizon_weighting", self.horizon_weighting, HORIZON_WEIGHTINGS)
        for name in ("epochs", "batch_size", "val_every", "checkpoint_every", "keep_checkpoints", "validations"):
            _check_positive_int(name, getattr(self, name))
        for name in ("eval_batch_size", "max_steps_per_epoch", "patience", "steps"):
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
        _check_known(data)
        values = dict(data)
        if "output_weights" in values:
            values["output_weights"] = tuple(values["output_weights"])
        return cls(**values)

    def periods(self, n_train: int) -> "TrainConfig":
        """This config for ``n_train`` training windows with ``steps`` spread over ``validations``
        periods (epochs of min(one pass, steps / validations) batches); unchanged without ``steps``."""
        full = n_train // self.batch_size
        if self.steps is None or full < 1:
            return self
        per = min(full, math.ceil(self.steps / self.validations))
        return dataclasses.replace(self, epochs=math.ceil(self.steps / per), max_steps_per_epoch=per)

    @classmethod
    def from_recipe(cls, name_or_recipe: "str | recipes.Recipe", **overrides: Any) -> "TrainConfig":
        """The training settings of a recipe (a name in ``quadtcn.recipes.NAMES`` or a ``Recipe``),
        with any TrainConfig field replaced by ``overrides``."""
        recipe = recipes.recipe(name_or_recipe) if isinstance(name_or_recipe, str) else name_or_recipe
        if not isinstance(recipe, recipes.Recipe):
            raise ConfigError(f"TrainConfig.from_recipe: expected a recipe name or a Recipe, "
                              f"got {type(name_or_recipe).__name__}")
        _check_known(overrides)
        return cls.from_dict(dict({name: getattr(recipe, name) for name in RECIPE_FIELDS}, **overrides))


class FitData(NamedTuple):
    """What ``fit`` trains on: train windows, validation windows (None or empty: no validation),
    and the normalisation statistics of ``windows.fit_normalization`` (train flights only)."""

    train: windowing.Windows
    val: windowing.Windows | None
    norm: dict[str, np.ndarray]


class FitResult(NamedTuple):
    """A finished fit.

    variables: stacked {"params", "batch_stats", "consts"}, leading member axis K; each member's
        best-on-validation variables (its last ones when there was no validation).
    history: one dict per completed epoch: epoch (1-based), step, train_loss, val_loss (means over
        members; val_loss None on epochs without validation), train_loss_members, val_loss_members,
        samples_per_s (training windows per second through the whole K-member step, leaving out
        each epoch's first step, which may include compiling; None for a one-step epoch).
    best_epoch: per member, the epoch (1-based) whose variables were kept; 0 = as initialised
        (validation scores the initial variables before the first step, so they can be kept).
    initial_val_loss: per member, the validation error before the first step (None: no validation).
    train_seconds: wall-clock seconds spent in training steps and validation (s), over all resumes.
    window: {"past_steps", "future_steps", "dt"} of the training windows.
    notes: one-line messages for the caller to show, e.g. that ``resume`` passed over a damaged
        checkpoint for an older one (the library never prints; the CLI prints them).
    """

    variables: Any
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
    notes: tuple[str, ...] = ()
    initial_val_loss: tuple[float, ...] | None = None

    def predictor(self):
        """This fit as a ``quadtcn.Predictor`` (ensemble mean and spread), without saving it.
        The model is rebuilt from the ``quadtcn.models`` registry by name and config."""
        from . import models
        from .predictor import Predictor, metadata_of

        return Predictor(models.build(self.model_name, self.config), self.variables, metadata_of(self._asdict()))


def _check_known(data: dict[str, Any]) -> None:
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"TrainConfig: unknown field(s) {', '.join(unknown)} (allowed: {', '.join(sorted(known))})")


def _check_choice(field: str, value: Any, allowed: Sequence[str]) -> None:
    if value not in allowed:
        raise ConfigError(f"TrainConfig.{field}: unknown {value!r} (allowed: {', '.join(allowed)})")


def _check_positive_int(field: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ConfigError(f"TrainConfig.{field} must be a positive integer, got {value!r}")
