"""Which variables a fit keeps: validation per flight, and the rule that keeps a good start.

``steps`` below is the loop's pair of programs (``eval(variables, batch, mask [B, G]) -> [K, G]``
and ``load``, the batch loader of its device layout).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .. import distributed
from ..data import windowing
from ..fitting import TrainConfig
from ..models.base import Variables
from . import checkpoint
from .step import keep_best, state_shardings


def validate(steps, variables, val: windowing.Windows, batch_size: int) -> np.ndarray:
    """[K] mean loss over all validation windows (``validate_flights`` weighted by their windows)."""
    per_flight, counts = validate_flights(steps, variables, val, batch_size)
    return per_flight @ counts / counts.sum()


def validate_flights(steps, variables, val: windowing.Windows, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
    """([K, G] mean loss over each validation flight's windows, [G] their counts) for the G flights
    with windows (the last batch padded and masked: one compile)."""
    flights, column = np.unique(val.flight_ids, return_inverse=True)
    n, total = len(val), None
    for begin in range(0, n, batch_size):
        idx = np.arange(begin, min(begin + batch_size, n))
        mask = np.zeros((batch_size, len(flights)), np.float32)
        mask[np.arange(len(idx)), column[idx]] = 1.0
        idx = np.concatenate([idx, np.full(batch_size - len(idx), idx[0])])
        batch, batch_mask = steps.load(lambda rows: (windowing.gather(val, idx[rows]), mask[rows]), batch_size)
        part = np.asarray(steps.eval(variables, batch, batch_mask), np.float64)
        total = part if total is None else total + part
    counts = np.bincount(column, minlength=len(flights)).astype(np.float64)
    return total / counts, counts


# The best replaces the start only when its mean relative gain over the validation flights exceeds
# this many standard errors of that mean (TrainConfig.select "consistent").
CONSISTENT_GAIN_SE = 2.0


def consistent_gain(start: np.ndarray, best: np.ndarray) -> tuple[bool, float, float]:
    """(whether the gain is consistent, its mean, its standard error) from [G] per-flight validation
    losses of the start and the best: relative gains 1 - best / start, one per flight. With fewer
    than 2 flights there is no spread: any gain counts."""
    gains = 1.0 - best / np.maximum(start, 1e-30)
    if gains.size < 2:
        return bool(gains.mean() > 0), float(gains.mean()), 0.0
    se = float(gains.std(ddof=1) / np.sqrt(gains.size))
    return bool(gains.mean() > CONSISTENT_GAIN_SE * se), float(gains.mean()), se


def keep_start_unless_consistent(state, run: checkpoint.Run, start: Variables, val, steps,
                                  train_config: TrainConfig, placement) -> tuple[dict, checkpoint.Run, tuple[str, ...]]:
    """The state with each member's best replaced by its start where ``consistent_gain`` says the
    gain is not consistent over the validation flights; notes naming those members."""
    if not any(e > 0 for e in run.best_epoch):  # every member kept its start already: nothing to judge
        return state, run, ()
    batch_size = train_config.eval_batch_size or train_config.batch_size
    best = {"params": state["best"]["params"], "batch_stats": state["best"]["batch_stats"], "consts": state["consts"]}
    if placement is not None:
        shardings = state_shardings(placement)
        start = distributed.put(start, shardings={k: shardings[k] for k in start})
    start_loss, _ = validate_flights(steps, start, val, batch_size)
    best_loss, _ = validate_flights(steps, best, val, batch_size)
    revert, notes, best_epoch = [], [], list(run.best_epoch)
    for k in range(start_loss.shape[0]):
        ok, mean, se = consistent_gain(start_loss[k], best_loss[k])
        revert.append(not ok and best_epoch[k] > 0)
        if revert[-1]:
            best_epoch[k] = 0
            notes.append(f"member {k}: kept its start; the best's gain over it on {start_loss.shape[1]} validation "
                         f"flights, {mean:+.3f} +- {se:.3f} (mean, standard error), is not consistent")
    if not any(revert):
        return state, run, ()
    kept = keep_best(jnp.asarray(revert), {"params": start["params"], "batch_stats": start["batch_stats"]}, state["best"])
    return dict(state, best=kept), run._replace(best_epoch=best_epoch), tuple(notes)
