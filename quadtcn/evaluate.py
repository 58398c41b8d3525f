"""Run a predictor over windows in batches, summarise its errors for results.json, and read them
against hold-last-state, the bar any model must clear."""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from . import metrics
from .data.windowing import Windows, gather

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


class Scored(NamedTuple):
    """``score``'s result: the results.json entry and the predictions it was computed from."""

    entry: dict
    pred: np.ndarray  # [N, F, 6] SI; the members' mean for an ensemble
    std: np.ndarray | None  # [N, F, 6] the members' spread (calibrated on ``val`` when given); None: one member
    target: np.ndarray  # [N, F, 6]


def calibrate_spread(predict_members: PredictFn, val: Windows, *, batch_size: int = 512) -> np.ndarray:
    """[F, 6] scale of an ensemble's spread fitted on the validation windows ``val``
    (``metrics.fit_spread_scale``); ``predict_members`` maps a batch to [B, K, F, 6], K >= 2."""
    preds, target, _ = predict_windows(predict_members, val, batch_size=batch_size)
    return metrics.fit_spread_scale(preds.mean(axis=1), preds.std(axis=1), target)


def score(predict: PredictFn, windows: Windows, *, val: Windows | None = None, spread_scale=None,
          batch_size: int = 512, progress: bool = False) -> Scored:
    """The errors of ``predict`` on ``windows``: the one evaluation path of every model, trained,
    untrained or loaded.

    ``predict`` maps a batch to [B, F, 6], or to [B, K, F, 6] for K ensemble members
    (``ensemble.member_predictions``, ``Predictor.predict_members``). With several members the entry
    also scores each member alone (``member_errors``) and the members' spread; the spread is first
    scaled by ``spread_scale`` ([F, 6], a saved ensemble's calibration) or, with ``val``, by the
    scale fitted there (``calibrate_spread``), the raw spread's coverage and NLL kept as "raw_...".
    ``progress``: a bar on a terminal.
    """
    bar = _bar("predict") if progress else None
    preds, target, _ = predict_windows(predict, windows, batch_size=batch_size, progress=bar)
    if preds.ndim == 3 or preds.shape[1] == 1:
        pred = preds if preds.ndim == 3 else preds[:, 0]
        return Scored(summarize(pred, target), pred, None, target)
    pred, std = preds.mean(axis=1), preds.std(axis=1)
    entry = member_errors(preds, target)
    if val is not None and spread_scale is None:
        spread_scale = calibrate_spread(predict, val, batch_size=batch_size)
    if spread_scale is not None:
        scale = np.asarray(spread_scale, np.float64)
        entry.update({f"raw_{k}": v for k, v in summarize(pred, target, std).items() if k in ("coverage_2sigma", "nll")})
        entry["spread_scale"] = scale.tolist()
        std = std * scale[None]
    entry.update(summarize(pred, target, std))
    return Scored(entry, pred, std, target)


def member_errors(preds: np.ndarray, target: np.ndarray) -> dict:
    """Every member scored on its own (preds [N, K, F, 6]): {"members_mse_velocity",
    "members_mse_body_rate": [K][F]}, so a table can give the mean and spread over members as
    seeds, not only the ensemble mean's error."""
    per_member = [metrics.mse_per_step(preds[:, k], target) for k in range(preds.shape[1])]
    return {f"members_mse_{q}": [m[q].tolist() for m in per_member] for q in ("velocity", "body_rate")}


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
    from .models import untrained

    hold, variables = untrained("hold", gather(windows, np.arange(1)), dt_s=windows.dt)
    return score(lambda batch: hold.predict(variables, batch), windows).entry


def ratio_to(entry: dict, reference: dict, *, dt: float, seconds=(0.01, 0.45, 0.90)) -> dict[str, float]:
    """{"vel 0.45 s": MSE ratio, ...}: ``entry``'s error over ``reference``'s at each horizon."""
    future = len(entry["mse_velocity"])
    out = {}
    for k in metrics.horizon_steps(dt, seconds, future, distinct=True):
        for quantity, label in (("velocity", "vel"), ("body_rate", "rate")):
            base = reference[f"mse_{quantity}"][k]
            out[f"{label} {(k + 1) * dt:.2f} s"] = float(entry[f"mse_{quantity}"][k] / base) if base > 0 else float("inf")
    return out


def beside_hold(name: str, entry: dict, hold: dict, *, dt: float) -> str:
    """The markdown table of a model and hold-last-state, and a line of their MSE ratios."""
    ratios = ", ".join(f"{k} {v:.3g}" for k, v in ratio_to(entry, hold, dt=dt).items())
    table = metrics.markdown_table({name: entry, "hold": hold}, dt=dt, extra_columns=())
    return f"{table}\n\n{name} / hold (MSE ratio; below 1: better than holding the last state): {ratios}"
