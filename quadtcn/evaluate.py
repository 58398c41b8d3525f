"""Run a predictor over windows in batches, summarise its errors for results.json, and read them
against hold-last-state, the bar any model must clear."""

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


def predict_all(predictor, windows: Windows, *, progress: bool = False):
    """``predict_windows`` of a ``Predictor`` (its members' mean and spread when it has several), with a
    progress bar on a terminal when ``progress``."""
    predict = predictor.predict_with_spread if predictor.members > 1 else predictor.predict
    return predict_windows(predict, windows, progress=_bar("predict") if progress else None)


def _bar(desc: str):
    """A tqdm wrapper for an iterable, shown only on a terminal."""
    import sys

    from tqdm.auto import tqdm

    return lambda items: tqdm(items, desc=desc, disable=not sys.stderr.isatty(), leave=False)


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


def hold_entry(windows: Windows) -> dict:
    """``summarize`` of hold-last-state (the last measured body rate and velocity at every step) on
    ``windows``: a model whose error is not well below it predicts nothing the last state did not say."""
    from .models import build

    hold = build("hold")
    variables = hold.init(None, gather(windows, np.arange(1)))
    return summarize(*predict_windows(lambda batch: hold.predict(variables, batch), windows))


def ratio_to(entry: dict, reference: dict, *, dt: float, seconds=(0.01, 0.45, 0.90)) -> dict[str, float]:
    """{"vel 0.45 s": MSE ratio, ...}: ``entry``'s error over ``reference``'s at each horizon."""
    future = len(entry["mse_velocity"])
    out = {}
    for k in dict.fromkeys(metrics.horizon_steps(dt, seconds, future)):
        for quantity, label in (("velocity", "vel"), ("body_rate", "rate")):
            base = reference[f"mse_{quantity}"][k]
            out[f"{label} {(k + 1) * dt:.2f} s"] = float(entry[f"mse_{quantity}"][k] / base) if base > 0 else float("inf")
    return out


def beside_hold(name: str, entry: dict, hold: dict, *, dt: float) -> str:
    """The markdown table of a model and hold-last-state, and a line of their MSE ratios."""
    ratios = ", ".join(f"{k} {v:.3g}" for k, v in ratio_to(entry, hold, dt=dt).items())
    table = metrics.markdown_table({name: entry, "hold": hold}, dt=dt, extra_columns=())
    return f"{table}\n\n{name} / hold (MSE ratio; below 1: better than holding the last state): {ratios}"
