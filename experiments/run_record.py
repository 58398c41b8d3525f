"""A finished run's record (``results.json``) and the findings generated from it, for the report
and the README's block (never retyped)."""

from __future__ import annotations

import json
import math
from pathlib import Path

from quadtcn import metrics
from quadtcn.errors import DataError

from . import seeds

TRAINED = ("physics_sysid", "end2end_tcn", "motor_hybrid", "accel_error_hybrid", "combined_hybrid", "lstm_hybrid")


def load_run(run_dir) -> dict:
    """results.json of a run directory; DataError naming the file when missing or damaged."""
    path = Path(run_dir) / "results.json"
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"{path}: no such file (is {run_dir} a finished run?)") from None
    except json.JSONDecodeError as err:
        raise DataError(f"{path}: not valid JSON (line {err.lineno}: {err.msg})") from None


def findings(record: dict) -> list[str]:
    """Bulleted lines generated from a Table I run: End2End-TCN's rank with what the seeds resolve,
    the hybrids against physics_sysid, and the trained models against hold-last-state."""
    models, out = record["models"], []
    rank = seeds.rank_line(record)
    if rank:
        out.append(f"- {rank}.")
    if "physics_sysid" in models:
        over = [f"{name} {label} ({seeds.stat(models[name], q, k).mean / seeds.stat(models['physics_sysid'], q, k).mean:.3g}x)"
                for name in models if name.endswith("_hybrid") for q, k, label in seeds.checks(record)
                if seeds.stat(models[name], q, k).mean > seeds.PRIOR_TOLERANCE * seeds.stat(models["physics_sysid"], q, k).mean]
        out.append(f"- Every hybrid within {seeds.PRIOR_TOLERANCE:g}x of physics_sysid, the fit it corrects, at "
                   "0.45 s and 0.90 s." if not over else f"- Hybrids above {seeds.PRIOR_TOLERANCE:g}x physics_sysid: "
                   + "; ".join(over) + ".")
    if "hold" in models:
        hold = models["hold"]
        bad = [n for n in TRAINED if n in models and not all(
            math.isfinite(x) and x <= 10 * h for q in ("velocity", "body_rate")
            for errors in models[n].get(f"members_mse_{q}") or [models[n][f"mse_{q}"]]  # every member
            for x, h in zip(errors, hold[f"mse_{q}"]))]
        out.append("- Every trained model finite and within 10x hold-last-state at every step." if not bad
                   else f"- Non-finite or above 10x hold at some step: {', '.join(bad)}.")
    return out


def hold_checks(record: dict) -> list[str]:
    """Table rows: model, velocity and body-rate MSE / hold's at the check horizons, worst ratio over
    all steps, finite; empty when the run has no hold row."""
    models = record["models"]
    if "hold" not in models:
        return []
    dt, hold = record["dataset"]["dt"], models["hold"]
    future = len(hold["mse_velocity"])
    steps = metrics.horizon_steps(dt, seeds.CHECK_SECONDS, future)
    head = ["model"] + [f"{q} {(k + 1) * dt:.2f} s / hold" for k in steps for q in ("vel", "rate")]
    lines = ["| " + " | ".join(head + ["max over steps / hold", "finite"]) + " |", "|" + "---|" * (len(head) + 2)]
    for name, m in models.items():
        ratios = {q: [a / b for a, b in zip(m[f"mse_{q}"], hold[f"mse_{q}"])] for q in ("velocity", "body_rate")}
        cells = [f"{ratios[q][k]:.3g}" for k in steps for q in ("velocity", "body_rate")]
        worst = max(max(r) for r in ratios.values())
        finite = all(math.isfinite(x) for q in ("velocity", "body_rate") for x in m[f"mse_{q}"])
        lines.append("| " + " | ".join([name, *cells, f"{worst:.3g}", "yes" if finite else "**no**"]) + " |")
    return lines


# The paper's Table I on the real Pelican flights (Looper and Waslander 2021; ../shared/paper/README.md):
# MSE of velocity, (m/s)^2, and body rate, (rad/s)^2, at 0.45 s and 0.90 s.
PAPER_PELICAN = {"physics": {"velocity": (0.0892, 0.938), "body_rate": (0.0981, 1.08)},
                 "end2end_tcn": {"velocity": (0.00881, 0.0357), "body_rate": (0.0352, 0.0464)}}


def paper_lines(record: dict) -> list[str]:
    """A built-in Pelican run's nominal physics and End2End-TCN beside the paper's on real Pelican
    flights: how hard the built-in plant is for each, against the flights it stands in for."""
    models, dt = record["models"], record["dataset"]["dt"]
    if not record["dataset"]["source"].startswith("builtin:") or record["vehicle"]["name"] != "pelican":
        return []
    steps = metrics.horizon_steps(dt, seeds.CHECK_SECONDS, len(next(iter(models.values()))["mse_velocity"]))
    if len(steps) != 2 or not set(PAPER_PELICAN) <= set(models):
        return []
    head = [f"{q} {s:g} s" for s in seeds.CHECK_SECONDS for q in ("vel", "rate")]
    lines = ["| model | flights | " + " | ".join(head) + " |", "|---|---|" + "---|" * len(head)]
    for name, paper in PAPER_PELICAN.items():
        ours = [models[name][f"mse_{q}"][k] for k in steps for q in ("velocity", "body_rate")]
        theirs = [paper[q][i] for i in range(2) for q in ("velocity", "body_rate")]
        lines += [f"| {name} | built-in (this run) | " + " | ".join(f"{v:.3g}" for v in ours) + " |",
                  f"| {name} | real Pelican (the paper's Table I) | " + " | ".join(f"{v:.3g}" for v in theirs) + " |"]
    return ["The paper's models on the real Pelican flights beside the same models here (MSE):", "", *lines]
