"""Model and training settings per recipe (``quadtcn.recipes``; one place to tune them)."""

from __future__ import annotations

from quadtcn import models
from quadtcn.recipes import Recipe

from .common import Setup


def model_config(name: str, recipe: Recipe, dt: float, vehicle=None):
    """The config of ``name`` for a recipe, integrating ``vehicle`` at the dataset's sample interval."""
    return models.default_config(name, size=recipe.end2end_size, dt_s=dt, vehicle=vehicle)


def for_model(name: str, setup: Setup):
    """(model config, TrainConfig) of ``name`` in an experiment's setup: the run spec's training."""
    return model_config(name, setup.recipe, setup.dt, setup.vehicle_for(name)), setup.run.train
