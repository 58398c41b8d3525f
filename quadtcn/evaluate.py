"""Run a predictor over windows in batches and summarise its errors for results.json."""

from __future__ import annotations

from typing import Callable

import numpy as np

from . import metrics
from .windows import Windows, gather

PredictFn = Callable[[dict], object]


def predict_windows(predict: PredictFn, windows: Windows, idx: np.ndarray | None = None, *,
                    batch_size: int = 512, progress: Callable | None = None):
    """Predictions and targets for the windows at ``idx`` (all if None).

    predict maps a batch dict to [B, F, 6] (or to (mean, std) when it returns a tuple).
    Returns (pred [N, F, 6], target [N, F, 6], std [N, F, 6] or None). The last batch is padded
    to ``batch_size`` (so one compiled shape serves every call) and the padding dropped.
    """
    idx = np.arange(len(windows)) if idx is None else np.asarray(idx)
    preds, stds, targets = [], [], []
    chunks = range(0, len(idx), batch_size)
    for start in (progress(chunks) if progress else chunks):
        part = idx[start:start + batch_size]
        padded = np.concatenate([part, np.repeat(part[-1:], batch_size - len(part))])
        batch = gather(windows, padded)
        out = predict(batch)
        mean, std = out if isinstance(out, tuple) else (out, None)
        preds.append(np.asarray(mean)[: len(part)])
        targets.append(batch["targets"][: len(part)])
        if std is not None:
            stds.append(np.asarray(std)[: len(part)])
    pred, target = np.concatenate(preds), np.concatenate(targets)
    return pred, target, (np.concatenate(stds) if stds else None)


def summarize(pred: np.ndarray, target: np.ndarray, std: np.ndarray | None = None) -> dict:
    """The per-model entry of results.json (errors in SI units; lists of F floats per horizon)."""
    mse = metrics.mse_per_step(pred, target)
    out = {"mse_velocity": mse["velocity"].tolist(), "mse_body_rate": mse["body_rate"].tolist()}
    out.update(metrics.window_percentiles(pred, target))
    out["rmse_per_axis_last_step"] = metrics.rmse_per_axis(pred, target)
    if std is not None:
        cov = metrics.coverage(pred, std, target)
        nll = metrics.gaussian_nll(pred, std, target)
        out["coverage_2sigma"] = {q: v.tolist() for q, v in cov.items()}
        out["nll"] = {q: v.tolist() for q, v in nll.items()}
    return out
