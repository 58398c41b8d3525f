"""A finished run's record (``results.json``) and the findings generated from it, for the report
and the README's block (never retyped)."""

from __future__ import annotations

import json
import math
from pathlib import Path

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
