"""The figures of a Table I run (Figs. 5-7, what sets the p90 windows apart, coverage, error by regime),
from its outcomes or from its run folder's results.json and predictions.npz.

``python -m experiments.figures`` is the command; ``table1_comparison`` writes them after its table.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from quadtcn import fileio, metrics
from quadtcn.errors import ConfigError
from quadtcn.data.windowing import gather

from . import analysis, common, plots

FOCUS = "end2end_tcn"
FIGURES = ("fig5_error_vs_horizon", "fig6_body_rate_error_distribution", "fig7_sample_predictions",
           "fig_p90_features", "fig_error_by_regime", "fig_coverage")  # file names, less .png


def make_all(setup: common.Setup, record: dict, outcomes: dict, *, log=print) -> list[Path]:
    """Write every figure of a Table I run into setup.out_dir and predictions.npz beside them."""
    out = setup.out_dir
    batch = gather(setup.test, np.arange(len(setup.test)))
    features = analysis.window_features(batch, setup.dt)
    arrays = {"target": batch["targets"], **{f"feature_{k}": v for k, v in features.items()}}
    for name, o in outcomes.items():
        arrays[f"pred_{name}"] = o.pred
        if o.std is not None:
            arrays[f"std_{name}"] = o.std
    fileio.atomic_write(out / "predictions.npz", lambda handle: np.savez_compressed(handle, **arrays))
    return from_arrays(out, record, arrays, log=log)


def select(names: str | None) -> tuple[str, ...]:
    """The figures a comma-separated list names, each by a unique prefix of its file name with or
    without the ``fig_`` (``fig5``, ``fig7``, ``coverage``); None: every figure. ConfigError otherwise."""
    if names is None:
        return FIGURES
    chosen = []
    for name in filter(None, (n.strip() for n in names.split(","))):
        matches = [f for f in FIGURES if f.startswith(name) or f.removeprefix("fig_").startswith(name)]
        if len(matches) != 1:
            found = f"matches {len(matches)} figures: {', '.join(matches)}" if matches else "names no figure"
            raise ConfigError(f"figures: --only {name!r} {found} (the figures: {', '.join(FIGURES)})")
        if matches[0] not in chosen:
            chosen.append(matches[0])
    if not chosen:
        raise ConfigError("figures: --only names no figure")
    return tuple(chosen)


def from_arrays(out: Path, record: dict, arrays, *, figures: tuple[str, ...] = FIGURES, log=print) -> list[Path]:
    """Write ``figures`` (names of FIGURES) from a run's record and predictions.npz arrays; the
    p90 comparison is also saved as p90_features.json. Returns the paths written."""
    dt = record["dataset"]["dt"]
    target = arrays["target"]
    paths = []
    if "fig5_error_vs_horizon" in figures:
        paths.append(plots.error_vs_horizon(record["models"], dt, out / "fig5_error_vs_horizon.png",
                                            floors={"predictability floor": record.get("predictability_floor"),
                                                    "gust-blind plant": record.get("gust_blind_floor")}))
    preds = {k[5:]: arrays[k] for k in arrays if k.startswith("pred_")}
    focus = FOCUS if FOCUS in preds else (next(iter(preds)) if preds else None)
    if focus is None:
        return paths
    pred = preds[focus]
    if "fig6_body_rate_error_distribution" in figures:
        paths.append(plots.error_distribution(pred, target, dt, out / "fig6_body_rate_error_distribution.png"))
    if "fig7_sample_predictions" in figures:
        paths.append(plots.sample_predictions(pred, target, dt, out / "fig7_sample_predictions.png"))
    features = {k[8:]: arrays[k] for k in arrays if k.startswith("feature_")}
    if "fig_p90_features" in figures:
        paths.append(_p90_features(out, focus, pred, target, features, log))
    if "fig_error_by_regime" in figures:
        regime_errors = {name: metrics.squared_error(p, target, "velocity")[:, -1] for name, p in preds.items()}
        paths.append(plots.error_by_regime({"speed (m/s)": features["speed"],
                                            "tilt |roll|+|pitch| (rad)": features["tilt"]},
                                           regime_errors, out / "fig_error_by_regime.png"))
    coverages = {n: m["coverage_2sigma"] for n, m in record["models"].items() if "coverage_2sigma" in m}
    if coverages and "fig_coverage" in figures:
        paths.append(plots.coverage_plot(coverages, dt, out / "fig_coverage.png"))
    return paths


def _p90_features(out: Path, focus: str, pred, target, features: dict, log) -> Path:
    """What sets the windows of the top decile of final-step error apart: p90_features.json and its figure."""
    err = metrics.squared_error(pred, target, "body_rate")[:, -1] + metrics.squared_error(pred, target, "velocity")[:, -1]
    tail = analysis.compare_tail(features, err)
    fileio.write_text(out / "p90_features.json", json.dumps({"model": focus, "features": tail}, indent=1))
    log(f"what sets the >= p90 error windows of {focus} apart (mean, p90 windows / rest):")
    for name, s in tail.items():
        log(f"  {name:>13}: {s['p90']:.4g} / {s['rest']:.4g}  (x{s['ratio']:.2f})")
    return plots.feature_comparison(tail, out / "fig_p90_features.png")
