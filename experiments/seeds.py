"""Seeds that resolve a ranking: each model's error as the mean and spread over its members.

A run with ``--seeds N`` trains N members per model together; results.json keeps each member's
own MSE per horizon step (``members_mse_velocity``, ``members_mse_body_rate``). Here the members
are seeds: a model's error at a horizon is their mean, its spread their standard deviation
(ddof 1), and a difference between two models counts as resolved only where it exceeds twice
the larger of the two spreads. A model without members (hold, physics, one seed) has spread 0
when it is deterministic (untrained) and no spread (None) when it was trained once: nothing is
resolved against a single draw of a trained model.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from quadtcn import metrics

CHECK_SECONDS = (0.45, 0.90)
QUANTITIES = ("velocity", "body_rate")
RESOLVE_FACTOR = 2.0  # a difference resolves a ranking where it exceeds this many spreads
PRIOR_TOLERANCE = 1.05  # a hybrid "keeps" its prior where its mean error is within this of physics_sysid's


class Stat(NamedTuple):
    """One model's error at one horizon step: mean over seeds, spread (None: one trained draw), n."""

    mean: float
    spread: float | None
    n: int


def stat(entry: dict, quantity: str, step: int) -> Stat:
    """The error of ``entry`` (a results.json model) in ``quantity`` at horizon index ``step``."""
    members = entry.get(f"members_mse_{quantity}")
    if members:
        values = np.asarray(members, np.float64)[:, step]
        return Stat(float(values.mean()), float(values.std(ddof=1)) if len(values) > 1 else None, len(values))
    trained = entry.get("train_steps", 0) > 0
    return Stat(float(entry[f"mse_{quantity}"][step]), None if trained else 0.0, 1)


def resolved(a: Stat, b: Stat) -> bool:
    """Whether the means of ``a`` and ``b`` differ by more than twice the larger spread."""
    if a.spread is None or b.spread is None:
        return False
    return abs(a.mean - b.mean) > RESOLVE_FACTOR * max(a.spread, b.spread)


def checks(record: dict) -> list[tuple[str, int, str]]:
    """(quantity, horizon index, label) of every check horizon of a run."""
    models, dt = record["models"], record["dataset"]["dt"]
    future = len(next(iter(models.values()))["mse_velocity"])
    return [(q, k, f"{'vel' if q == 'velocity' else 'rate'} {(k + 1) * dt:.2f} s")
            for k in metrics.horizon_steps(dt, CHECK_SECONDS, future, distinct=True) for q in QUANTITIES]


def has_members(record: dict) -> bool:
    return any(m.get("members_mse_velocity") for m in record["models"].values())


def seed_table(record: dict) -> list[str]:
    """Markdown rows: each model's mean +- spread over its members at the check horizons."""
    cols = checks(record)
    lines = ["| model | seeds | " + " | ".join(label for *_, label in cols) + " |", "|" + "---|" * (len(cols) + 2)]
    for name, entry in record["models"].items():
        cells = []
        for q, k, _ in cols:
            s = stat(entry, q, k)
            cells.append(f"{s.mean:.3g}" + (f" ± {s.spread:.2g}" if s.spread else ""))
        lines.append(f"| {name} | {stat(entry, 'velocity', 0).n} | " + " | ".join(cells) + " |")
    return lines


def prior_lines(record: dict, prior: str = "physics_sysid") -> list[str]:
    """Markdown rows: every hybrid's mean error over ``prior``'s at the check horizons, bold where
    it exceeds ``PRIOR_TOLERANCE``; empty without the prior's row."""
    models = record["models"]
    hybrids = [n for n in models if n.endswith("_hybrid")]
    if prior not in models or not hybrids:
        return []
    cols = checks(record)
    lines = ["| model | " + " | ".join(f"{label} / {prior}" for *_, label in cols) + " |", "|" + "---|" * (len(cols) + 1)]
    for name in hybrids:
        cells = []
        for q, k, _ in cols:
            ratio = stat(models[name], q, k).mean / stat(models[prior], q, k).mean
            cells.append(f"**{ratio:.3g}**" if ratio > PRIOR_TOLERANCE else f"{ratio:.3g}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def rank_line(record: dict, model: str = "end2end_tcn") -> str:
    """``model``'s rank by mean error at each check, with the models whose difference from it the
    seeds do not resolve; empty when the run lacks ``model``."""
    models = record["models"]
    if model not in models:
        return ""
    parts = []
    for q, k, label in checks(record):
        stats = {n: stat(m, q, k) for n, m in models.items()}
        order = sorted(stats, key=lambda n: stats[n].mean)
        open_ = [n for n in order if n != model and not resolved(stats[model], stats[n])]
        if stats[model].spread is None:
            mark = "one seed: no difference resolved"
        else:
            mark = "resolved against every other row" if not open_ else f"unresolved against {', '.join(open_)}"
        parts.append(f"{label}: {order.index(model) + 1} of {len(order)} ({mark})")
    return f"{model} rank (mean over seeds; resolved: a difference above {RESOLVE_FACTOR:g} spreads): " + "; ".join(parts)


def compare_lines(a: dict, b: dict, label_a: str, label_b: str) -> list[str]:
    """Markdown rows: every model in both runs, ``b``'s mean error over ``a``'s at the check
    horizons, marked resolved where the seeds separate them (``resolved``)."""
    common = [n for n in a["models"] if n in b["models"]]
    cols = checks(a)
    lines = ["| model | " + " | ".join(f"{label} {label_b} / {label_a}" for *_, label in cols) + " |",
             "|" + "---|" * (len(cols) + 1)]
    for name in common:
        cells = []
        for q, k, _ in cols:
            sa, sb = stat(a["models"][name], q, k), stat(b["models"][name], q, k)
            cells.append(f"{sb.mean / sa.mean:.3g}" + (" (resolved)" if resolved(sa, sb) else ""))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def summary_lines(record: dict) -> list[str]:
    """The seed table (with several members), the hybrids against physics_sysid and End2End-TCN's
    rank, each under its heading: what a Table I run's table.md and its report section end with."""
    lines = []
    if has_members(record):
        lines += ["Each member scored on its own, as a seed (mean ± spread over seeds):", "", *seed_table(record), ""]
    prior = prior_lines(record)
    if prior:
        lines += [f"The hybrids against the physics they correct (mean error ratio; bold above {PRIOR_TOLERANCE:g}):",
                  "", *prior, ""]
    rank = rank_line(record)
    return lines + ([rank] if rank else [])
