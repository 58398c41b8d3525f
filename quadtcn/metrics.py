"""Error metrics over the prediction horizon, in SI units, and the markdown table.

Every function takes predictions and targets shaped [windows, F, 6] (body_rate rad/s, vel m/s).
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np

from .errors import ConfigError

BODY_RATE = slice(0, 3)
VELOCITY = slice(3, 6)
QUANTITIES = {"velocity": VELOCITY, "body_rate": BODY_RATE}
AXES = {"velocity": ("vx", "vy", "vz"), "body_rate": ("p", "q", "r")}


def squared_error(pred: np.ndarray, target: np.ndarray, quantity: str) -> np.ndarray:
    """[windows, F] squared error of one quantity, averaged over its 3 axes."""
    part = _quantity(quantity)
    _check_shapes(pred, target)
    diff = np.asarray(pred, np.float64)[..., part] - np.asarray(target, np.float64)[..., part]
    return np.mean(diff**2, axis=-1)


def mse_per_step(pred: np.ndarray, target: np.ndarray) -> dict[str, np.ndarray]:
    """{"velocity": [F] (m/s)^2, "body_rate": [F] (rad/s)^2}: mean over windows and axes, k+1 steps ahead."""
    return {q: squared_error(pred, target, q).mean(axis=0) for q in QUANTITIES}


def rmse_per_axis(pred: np.ndarray, target: np.ndarray, step: int = -1) -> dict[str, list[float]]:
    """RMSE per axis at one horizon step: {"velocity": [3] m/s, "body_rate": [3] rad/s}."""
    _check_shapes(pred, target)
    diff = np.asarray(pred, np.float64)[:, step] - np.asarray(target, np.float64)[:, step]
    return {q: np.sqrt(np.mean(diff[:, part] ** 2, axis=0)).tolist() for q, part in QUANTITIES.items()}


def window_percentiles(pred, target, *, step: int = -1, qs: Sequence[float] = (50, 90, 99)) -> dict[str, float]:
    """Percentiles of the per-window squared error at one step: {"p50_velocity": .., "p90_body_rate": ..}."""
    out = {}
    for q in QUANTITIES:
        err = squared_error(pred, target, q)[:, step]
        for p in qs:
            out[f"p{int(p)}_{q}"] = float(np.percentile(err, p))
    return out


def coverage(mean, std, target, *, k: float = 2.0) -> dict[str, np.ndarray]:
    """Fraction of true values inside mean +/- k std, per horizon step: {quantity: [F]}."""
    _check_shapes(mean, target)
    inside = np.abs(np.asarray(target) - np.asarray(mean)) <= k * np.asarray(std)
    return {q: inside[..., part].mean(axis=(0, 2)) for q, part in QUANTITIES.items()}


def gaussian_nll(mean, std, target, *, floor: float = 1e-6) -> dict[str, np.ndarray]:
    """Mean Gaussian negative log-likelihood per horizon step (nats per scalar): {quantity: [F]}."""
    _check_shapes(mean, target)
    var = np.maximum(np.asarray(std, np.float64), floor) ** 2
    resid = (np.asarray(target, np.float64) - np.asarray(mean, np.float64)) ** 2
    nll = 0.5 * (np.log(2 * math.pi * var) + resid / var)
    return {q: nll[..., part].mean(axis=(0, 2)) for q, part in QUANTITIES.items()}


def fit_spread_scale(mean, std, target, *, floor: float = 1e-9) -> np.ndarray:
    """[F, 6] scale s minimising the Gaussian NLL of (mean, s * std): s^2 = E[(y - m)^2 / std^2].

    One scale per output and horizon step, fitted on validation windows.
    """
    _check_shapes(mean, target)
    z2 = (np.asarray(target, np.float64) - mean) ** 2 / np.maximum(np.asarray(std, np.float64), floor) ** 2
    return np.sqrt(z2.mean(axis=0))


def horizon_steps(dt: float, seconds: Sequence[float], future_steps: int, *, distinct: bool = False) -> list[int]:
    """0-based horizon indices for times ahead in seconds (0.01 s at 100 Hz -> index 0), clipped to F;
    ``distinct``: each index once, in order (times past the horizon clip to the same last step)."""
    steps = [min(max(int(round(s / dt)) - 1, 0), future_steps - 1) for s in seconds]
    return list(dict.fromkeys(steps)) if distinct else steps


def markdown_table(models: Mapping[str, Mapping], *, dt: float, seconds: Sequence[float] = (0.01, 0.45, 0.90),
                   extra_columns: Sequence[str] = ("params", "train_seconds")) -> str:
    """A Table-I-shaped markdown table: MSE of velocity and body rate at each horizon; best in bold.

    models: {name: {"mse_velocity": [F], "mse_body_rate": [F], "params": int, "train_seconds": float, ...}}.
    """
    if not models:
        raise ConfigError("markdown_table: no models to tabulate")
    future = len(next(iter(models.values()))["mse_velocity"])
    steps = horizon_steps(dt, seconds, future, distinct=True)
    cols = [(q, k) for k in steps for q in ("velocity", "body_rate")]
    values = {name: [m[f"mse_{q}"][k] for q, k in cols] for name, m in models.items()}
    best = [min(v[i] for v in values.values()) for i in range(len(cols))]
    head = ["model"] + [f"{'vel' if q == 'velocity' else 'rate'} {(k + 1) * dt:.2f} s" for q, k in cols]
    head += list(extra_columns)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, row in values.items():
        cells = [_bold(_fmt(v), v == b) for v, b in zip(row, best)]
        cells += [_fmt_extra(models[name].get(c)) for c in extra_columns]
        lines.append("| " + " | ".join([name] + cells) + " |")
    return "\n".join(lines)


def detail_table(models: Mapping[str, Mapping]) -> str:
    """Per model at the last step: RMSE per axis, p90 and p99 per-window squared error and,
    for ensembles, the mean coverage of mean +/- 2 spread over the horizon (calibrated, raw)."""
    head = ["model"] + [f"RMSE {a}" for q in ("velocity", "body_rate") for a in AXES[q]]
    head += ["p90 vel", "p99 vel", "p90 rate", "p99 rate", "coverage 2 sd vel / rate (raw)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, m in models.items():
        rmse = m.get("rmse_per_axis_last_step", {})
        cells = [_fmt(v) for q in ("velocity", "body_rate") for v in rmse.get(q, [float("nan")] * 3)]
        cells += [_fmt(m.get(k, float("nan"))) for k in ("p90_velocity", "p99_velocity", "p90_body_rate", "p99_body_rate")]
        cells.append(_coverage_cell(m))
        lines.append("| " + " | ".join([name] + cells) + " |")
    return "\n".join(lines)


def _coverage_cell(m: Mapping) -> str:
    if "coverage_2sigma" not in m:
        return "-"
    cov = {q: 100 * float(np.mean(m["coverage_2sigma"][q])) for q in QUANTITIES}
    text = f"{cov['velocity']:.0f} % / {cov['body_rate']:.0f} %"
    if "raw_coverage_2sigma" in m:
        raw = {q: 100 * float(np.mean(m["raw_coverage_2sigma"][q])) for q in QUANTITIES}
        text += f" ({raw['velocity']:.0f} % / {raw['body_rate']:.0f} %)"
    return text


def _fmt(v: float) -> str:
    if not np.isfinite(v):
        return "-"
    return f"{v:.3g}" if v >= 1e-3 else f"{v:.2e}"


def _fmt_extra(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.0f}" if v >= 10 else f"{v:.1f}"
    return f"{v:,}" if isinstance(v, int) else str(v)


def _bold(text: str, flag: bool) -> str:
    return f"**{text}**" if flag else text


def _quantity(name: str) -> slice:
    if name not in QUANTITIES:
        raise ConfigError(f"unknown quantity {name!r}; allowed: {', '.join(QUANTITIES)}")
    return QUANTITIES[name]


def _check_shapes(pred, target) -> None:
    if np.shape(pred) != np.shape(target) or np.ndim(pred) != 3 or np.shape(pred)[-1] != 6:
        raise ConfigError(f"predictions {np.shape(pred)} and targets {np.shape(target)} must both be [windows, F, 6]")
