"""The figures of a Table I run (Figs. 5-7, what sets the p90 windows apart, coverage, error by regime),
from its outcomes or from its run folder's results.json and predictions.npz.

``python -m quadtcn.experiments.figures`` is the command; ``table1_comparison`` writes them after its table.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from quadtcn import analysis, metrics, plots
from quadtcn.windowing import gather

from . import common

FOCUS = "end2end_tcn"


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
    np.savez_compressed(out / "predictions.npz", **arrays)
    return from_arrays(out, record, arrays, log=log)


def from_arrays(out: Path, record: dict, arrays, *, log=print) -> list[Path]:
    dt = record["dataset"]["dt"]
    target = arrays["target"]
    paths = [plots.error_vs_horizon(record["models"], dt, out / "fig5_error_vs_horizon.png",
                                    floors={"predictability floor": record.get("predictability_floor"),
                                            "gust-blind plant": record.get("gust_blind_floor")})]
    preds = {k[5:]: arrays[k] for k in arrays if k.startswith("pred_")}
    focus = FOCUS if FOCUS in preds else (next(iter(preds)) if preds else None)
    if focus is None:
        return paths
    pred = preds[focus]
    paths.append(plots.error_distribution(pred, target, dt, out / "fig6_body_rate_error_distribution.png"))
    paths.append(plots.sample_predictions(pred, target, dt, out / "fig7_sample_predictions.png"))
    features = {k[8:]: arrays[k] for k in arrays if k.startswith("feature_")}
    err = metrics.squared_error(pred, target, "body_rate")[:, -1] + metrics.squared_error(pred, target, "velocity")[:, -1]
    tail = analysis.compare_tail(features, err)
    (out / "p90_features.json").write_text(json.dumps({"model": focus, "features": tail}, indent=1))
    log(f"what sets the >= p90 error windows of {focus} apart (mean, p90 windows / rest):")
    for name, s in tail.items():
        log(f"  {name:>13}: {s['p90']:.4g} / {s['rest']:.4g}  (x{s['ratio']:.2f})")
    paths.append(plots.feature_comparison(tail, out / "fig_p90_features.png"))
    regime_errors = {name: metrics.squared_error(p, target, "velocity")[:, -1] for name, p in preds.items()}
    paths.append(plots.error_by_regime({"speed (m/s)": features["speed"], "tilt |roll|+|pitch| (rad)": features["tilt"]},
                                       regime_errors, out / "fig_error_by_regime.png"))
    coverages = {n: m["coverage_2sigma"] for n, m in record["models"].items() if "coverage_2sigma" in m}
    if coverages:
        paths.append(plots.coverage_plot(coverages, dt, out / "fig_coverage.png"))
    return paths
