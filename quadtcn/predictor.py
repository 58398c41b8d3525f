"""A trained model in memory: the built Model, its stacked variables and its metadata.

``Predictor`` is what ``quadtcn.load`` returns and what ``FitResult.predictor()`` builds without a
trip through the disk; ``metadata_of`` gives the ``model.json`` contents both share. This module
knows nothing of training or of orbax, so either side can use it.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import numpy as np

from . import ensemble, fileio
from .errors import ConfigError, DataError
from .models.base import Batch, Model, Variables

FORMAT = "quadtcn-model"
FORMAT_VERSION = 2  # 2: model.json holds "checksums" of the variables' files

def _split_dict(split: Any) -> dict[str, list[str]] | None:
    if split is None:
        return None
    data = split.to_dict() if hasattr(split, "to_dict") else split
    try:
        return {part: [str(name) for name in data[part]] for part in ("train", "val", "test")}
    except (KeyError, TypeError):
        raise ConfigError(
            "save: split must be a windows.Split or a dict of 'train', 'val', 'test' flight names"
        ) from None


def metadata_of(parts: dict[str, Any], split: Any = None, extra: dict | None = None,
                checksums: dict[str, str] | None = None) -> dict[str, Any]:
    """The JSON-ready contents of ``model.json``; checksums: {"variables/...": sha256} (``save``)."""
    from . import __version__  # at call time: the package may re-export this module
    window = parts.get("window") or {}
    train_config = parts.get("train_config")
    return fileio.to_jsonable({
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "quadtcn_version": __version__,
        "model_name": parts["model_name"],
        "config": parts["config"],
        "train_config": train_config.to_dict() if hasattr(train_config, "to_dict") else train_config,
        "norm": parts["norm"],
        "seeds": parts.get("seeds"),
        "members": ensemble.num_members(parts["variables"]),
        "best_epoch": parts.get("best_epoch"),
        "initial_val_loss": parts.get("initial_val_loss"),  # before the first step (best_epoch 0 kept it)
        "train_seconds": parts.get("train_seconds"),
        "history": parts.get("history"),
        "split": _split_dict(split),
        "dt": window.get("dt"),
        "past_steps": window.get("past_steps"),
        "future_steps": window.get("future_steps"),
        "extra": extra,
        "checksums": checksums,
    })


class Predictor:
    """A loaded model: the built Model, its stacked variables and the saved metadata.

    predict(batch) -> ensemble mean [B, F, 6]; predict_with_spread(batch) -> (mean, std), both SI
    (body_rate rad/s, vel m/s; the spread calibrated on validation when saved so), jit-compiled
    once per Predictor.
    """

    def __init__(self, model: Model, variables: Variables, metadata: dict[str, Any]):
        self.model = model
        self.variables = variables
        self.metadata = metadata
        self._predict = ensemble.make_ensemble_predict(model)

    @property
    def config(self) -> Any:
        return self.model.config

    @property
    def vehicle(self):
        """The vehicle the model integrates (physics-based models) or was trained for (``extra``);
        None for a model saved without one."""
        from . import models, vehicles

        if models.vehicle_of(self.config) is not None:
            return models.vehicle_of(self.config)
        saved = (self.metadata.get("extra") or {}).get("vehicle")
        return vehicles.from_dict(saved, where="model.json extra.vehicle") if saved else None

    @property
    def members(self) -> int:
        return ensemble.num_members(self.variables)

    @property
    def norm(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v, np.float32) for k, v in self.metadata["norm"].items()}

    def predict(self, batch: Batch) -> jax.Array:
        """[B, F, 6] ensemble-mean prediction."""
        return self.predict_with_spread(batch)[0]

    @functools.cached_property
    def spread_scale(self) -> np.ndarray | None:
        """[F, 6] scale of the members' spread fitted on the validation windows when the ensemble
        was saved (``evaluate.calibrate_spread``); None for one member or a model saved without it."""
        scale = (self.metadata.get("extra") or {}).get("spread_scale")
        return None if scale is None else np.asarray(scale, np.float32)

    def predict_with_spread(self, batch: Batch) -> tuple[jax.Array, jax.Array]:
        """([B, F, 6] mean, [B, F, 6] std over members (ddof 0), times ``spread_scale`` when saved)."""
        self._check_geometry(batch)
        mean, std = self._predict(self.variables, batch)
        return (mean, std) if self.spread_scale is None else (mean, std * self.spread_scale)

    def predict_members(self, batch: Batch) -> jax.Array:
        """[B, K, F, 6]: every member's own prediction (``evaluate.score`` scores each and their spread)."""
        self._check_geometry(batch)
        return ensemble.member_predictions(self.model, self.variables, batch)

    def _check_geometry(self, batch: Batch) -> None:
        """DataError unless each window array is [B, steps, channels] with the P and F the model was
        trained with (where saved)."""
        p, f = self.metadata.get("past_steps"), self.metadata.get("future_steps")
        for key, steps, channels in (("past_states", p, 12), ("past_commands", p, 4), ("future_commands", f, 4),
                                     ("inputs", None if p is None or f is None else p + f, 16)):
            if key not in batch:
                continue
            shape = tuple(np.shape(batch[key]))
            want = f"[B, {steps if steps is not None else 'T'}, {channels}]"
            if len(shape) != 3 or shape[2] != channels:
                raise DataError(f"{self.model.name}: batch {key} has shape {shape}, expected {want} "
                                f"(one window needs a leading batch axis; windows.make_batch adds it)")
            if steps is not None and shape[1] != steps:
                raise DataError(f"{self.model.name}: batch {key} has shape {shape}, expected {want}: the model was "
                                f"trained with past_steps={p}, future_steps={f} (build windows with those)")

    def __repr__(self) -> str:
        return f"Predictor({self.model.name}, members={self.members})"
