"""Figures after the paper (Figs. 5-7) plus calibration and error-by-regime plots.

Every function writes one PNG and returns its path; matplotlib runs headless (Agg).
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from quadtcn import fileio, metrics  # noqa: E402

LABELS = {"velocity": "velocity MSE (m/s)$^2$", "body_rate": "body-rate MSE (rad/s)$^2$"}


def error_vs_horizon(models: Mapping[str, Mapping], dt: float, path: Path, *,
                     floors: Mapping[str, Mapping | None] | None = None) -> Path:
    """Fig. 5: MSE against time ahead, log scale, one line per model. models: results.json "models";
    floors: optional reference curves by label, each {"mse_velocity": [F], "mse_body_rate": [F]}
    (results.json "predictability_floor", "gust_blind_floor"), drawn in black, dashed then dotted."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    curves = [(label, f) for label, f in (floors or {}).items() if f is not None]
    for ax, q in zip(axes, ("velocity", "body_rate")):
        for (label, floor), style in zip(curves, ("k--", "k:", "k-.")):
            mse = np.asarray(floor[f"mse_{q}"])
            ax.plot(dt * np.arange(1, len(mse) + 1), np.maximum(mse, 1e-12), style, lw=1.0, label=label)
        for name, m in models.items():
            mse = np.asarray(m[f"mse_{q}"])
            ax.plot(dt * np.arange(1, len(mse) + 1), np.maximum(mse, 1e-12), label=name,
                    lw=2.2 if name == "end2end_tcn" else 1.2)
        ax.set_yscale("log")
        ax.set_xlabel("time ahead (s)")
        ax.set_ylabel(LABELS[q])
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    return _save(fig, path)


def error_distribution(pred, target, dt: float, path: Path, *, quantity: str = "body_rate", n_boxes: int = 10) -> Path:
    """Fig. 6: box-whisker plot of the per-window error over the horizon (median, quartiles, range)."""
    err = metrics.squared_error(pred, target, quantity)
    steps = np.unique(np.linspace(0, err.shape[1] - 1, n_boxes).round().astype(int))
    fig, ax = plt.subplots(figsize=(8, 4), constrained_layout=True)
    ax.boxplot([err[:, k] for k in steps], whis=(0, 100), tick_labels=[f"{(k + 1) * dt:.2f}" for k in steps])
    ax.set_yscale("log")
    ax.set_xlabel("time ahead (s)")
    ax.set_ylabel(LABELS[quantity].replace("MSE", "squared error"))
    return _save(fig, path)


def sample_predictions(pred, target, dt: float, path: Path, *, n_each: int = 2) -> Path:
    """Fig. 7: predicted (dashed) against true (solid) trajectories for low- and high-error windows."""
    err = metrics.squared_error(pred, target, "velocity").mean(axis=1) + metrics.squared_error(pred, target, "body_rate").mean(axis=1)
    order = np.argsort(err)
    picks = [("low error", i) for i in order[:n_each]] + [("high error", i) for i in order[-n_each:]]
    t = dt * np.arange(1, pred.shape[1] + 1)
    fig, axes = plt.subplots(2, len(picks), figsize=(3.4 * len(picks), 5.5), constrained_layout=True, squeeze=False)
    for col, (kind, i) in enumerate(picks):
        for row, (q, part) in enumerate(metrics.QUANTITIES.items()):
            ax = axes[row, col]
            for j, axis in enumerate(metrics.AXES[q]):
                line, = ax.plot(t, target[i, :, part][:, j], label=axis)
                ax.plot(t, pred[i, :, part][:, j], "--", color=line.get_color())
            ax.set_title(f"{kind} (window {i})" if row == 0 else "", fontsize=9)
            ax.set_ylabel("vel (m/s)" if q == "velocity" else "rate (rad/s)")
            ax.set_xlabel("time ahead (s)")
            ax.legend(fontsize=7)
    return _save(fig, path)


def coverage_plot(coverages: Mapping[str, Mapping[str, list]], dt: float, path: Path) -> Path:
    """Coverage of mean +/- 2 spread per horizon step, per model (ideal 95 %)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    for ax, q in zip(axes, ("velocity", "body_rate")):
        for name, cov in coverages.items():
            c = np.asarray(cov[q])
            ax.plot(dt * np.arange(1, len(c) + 1), 100 * c, label=name)
        ax.axhline(95.4, color="k", ls=":", label="ideal (95.4 %)")
        ax.set_ylim(0, 101)
        ax.set_xlabel("time ahead (s)")
        ax.set_ylabel(f"{q.replace('_', ' ')} coverage of mean $\\pm$ 2 spread (%)")
    axes[0].legend(fontsize=8)
    return _save(fig, path)


def error_by_regime(features: Mapping[str, np.ndarray], errors: Mapping[str, np.ndarray], path: Path, *, n_bins: int = 8) -> Path:
    """Median last-step error against a window feature (speed, attitude), binned by quantile.

    features: {"speed (m/s)": [N], "tilt (rad)": [N]}; errors: {model: [N] per-window squared velocity error}.
    """
    fig, axes = plt.subplots(1, len(features), figsize=(5.5 * len(features), 4), constrained_layout=True, squeeze=False)
    for ax, (fname, fval) in zip(axes[0], features.items()):
        edges = np.unique(np.quantile(fval, np.linspace(0, 1, n_bins + 1)))
        centers = 0.5 * (edges[1:] + edges[:-1])
        which = np.clip(np.searchsorted(edges, fval, side="right") - 1, 0, len(centers) - 1)
        for name, err in errors.items():
            med = [np.median(err[which == b]) if np.any(which == b) else np.nan for b in range(len(centers))]
            ax.plot(centers, med, "o-", label=name)
        ax.set_yscale("log")
        ax.set_xlabel(fname)
        ax.set_ylabel("median squared velocity error, last step")
    axes[0, 0].legend(fontsize=8)
    return _save(fig, path)


def feature_comparison(summary: Mapping[str, Mapping[str, float]], path: Path) -> Path:
    """Fig. (d): mean of each window feature for the >= p90 error windows against the rest."""
    names = list(summary)
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 3.5), constrained_layout=True, squeeze=False)
    for ax, name in zip(axes[0], names):
        s = summary[name]
        ax.bar(["rest", ">= p90"], [s["rest"], s["p90"]], color=["tab:blue", "tab:red"])
        ax.set_title(name, fontsize=9)
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fileio.save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path


def closed_loop(traces: Mapping[str, list], entries: Mapping[str, Mapping], dt: float, path: Path) -> Path:
    """The closed loop's traces (controller -> its Traces): first flight from above, tracking error, prediction error."""
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.2), constrained_layout=True)
    first = next(iter(traces.values()))[0]
    axes[0].plot(first["ref"][:, 0], first["ref"][:, 1], "k--", lw=1.5, label="reference")
    for name, (t, *_) in traces.items():
        axes[0].plot(t["truth"][:, 3], t["truth"][:, 4], lw=1.1, label=name)
        error = np.linalg.norm(t["truth"][:, 3:6] - t["ref"], axis=1)
        axes[1].plot(dt * np.arange(len(error)), error, lw=1.1, label=name)
    for name, mse in ((n, e.get("prediction_mse_velocity")) for n, e in entries.items()):
        if mse:
            axes[2].plot(dt * np.arange(1, len(mse) + 1), mse, lw=1.1, label=name)
    axes[0].set(xlabel="x (m)", ylabel="y (m)", title="first held-out flight, top view")
    axes[1].set(xlabel="time (s)", ylabel="position error (m)", yscale="log", title="tracking error", ylim=(1e-3, None))
    axes[2].set(xlabel="time ahead (s)", ylabel=LABELS["velocity"], yscale="log", title="prediction error along the flown flights")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8)
    return _save(fig, path)
