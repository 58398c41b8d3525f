"""A markdown report of finished runs, generated from their results.json (never retyped).

    python -m experiments.report RUN_DIR [RUN_DIR ...] [--out docs/results.md]

Per run: what made it (command, start, wall time, machine, versions, commit), the dataset and
split (groups held out), the vehicle and its identification, the Table-I-shaped MSE table, and
the checks against hold-last-state: each model's error relative to hold at 0.45 s and 0.90 s,
whether it ever exceeds 10x hold or is not finite, and End2End-TCN's rank.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from quadtcn import metrics
from quadtcn.errors import DataError

CHECK_SECONDS = (0.45, 0.90)


def load_run(run_dir) -> dict:
    """results.json of a run directory; DataError naming the file when missing or damaged."""
    path = Path(run_dir) / "results.json"
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"{path}: no such file (is {run_dir} a finished run?)") from None
    except json.JSONDecodeError as err:
        raise DataError(f"{path}: not valid JSON (line {err.lineno}: {err.msg})") from None


def hold_checks(record: dict) -> list[str]:
    """Table rows: model, velocity and body-rate MSE / hold's at the check horizons, worst ratio over
    all steps, finite; empty when the run has no hold row."""
    models = record["models"]
    if "hold" not in models:
        return []
    dt, hold = record["dataset"]["dt"], models["hold"]
    future = len(hold["mse_velocity"])
    steps = metrics.horizon_steps(dt, CHECK_SECONDS, future)
    head = ["model"] + [f"{q} {(k + 1) * dt:.2f} s / hold" for k in steps for q in ("vel", "rate")]
    lines = ["| " + " | ".join(head + ["max over steps / hold", "finite"]) + " |", "|" + "---|" * (len(head) + 2)]
    for name, m in models.items():
        ratios = {q: [a / b for a, b in zip(m[f"mse_{q}"], hold[f"mse_{q}"])] for q in ("velocity", "body_rate")}
        cells = [f"{ratios[q][k]:.3g}" for k in steps for q in ("velocity", "body_rate")]
        worst = max(max(r) for r in ratios.values())
        finite = all(math.isfinite(x) for q in ("velocity", "body_rate") for x in m[f"mse_{q}"])
        lines.append("| " + " | ".join([name, *cells, f"{worst:.3g}", "yes" if finite else "**no**"]) + " |")
    return lines


def ranks(record: dict, model: str = "end2end_tcn") -> str:
    """"rank r of n" of ``model`` at each check horizon and quantity."""
    models, dt = record["models"], record["dataset"]["dt"]
    if model not in models:
        return ""
    future = len(models[model]["mse_velocity"])
    parts = []
    for k in metrics.horizon_steps(dt, CHECK_SECONDS, future):
        for q in ("velocity", "body_rate"):
            order = sorted(models, key=lambda n: models[n][f"mse_{q}"][k])
            parts.append(f"{q.replace('_', ' ')} {(k + 1) * dt:.2f} s: {order.index(model) + 1} of {len(order)}")
    return f"{model} rank: " + "; ".join(parts)


CONTROLLER_COLUMNS = (("position_rmse_m", "position RMSE m", ".3f"), ("max_error_m", "max error m", ".3f"),
                      ("saturated_fraction", "saturated", ".3f"), ("crashes", "crashes", "d"),
                      ("ms_per_step", "ms per step", ".1f"))


def controller_table(record: dict) -> list[str]:
    """A closed-loop run's table: one row per controller, plus each predictor's velocity MSE at the
    last step ahead along the flights it flew (where recorded)."""
    heads = [title for _, title, _ in CONTROLLER_COLUMNS] + ["velocity MSE at F along its flights"]
    lines = ["| controller | " + " | ".join(heads) + " |", "|" + "---|" * (len(heads) + 1)]
    for name, row in record["controllers"].items():
        cells = [format(row[key], spec) if row.get(key) is not None else "-" for key, _, spec in CONTROLLER_COLUMNS]
        along = row.get("prediction_mse_velocity")
        cells.append(f"{along[-1]:.4g}" if along else "-")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def run_section(run_dir) -> str:
    record = load_run(run_dir)
    prov, data = record.get("provenance") or {}, record["dataset"]
    lines = [f"## {record['experiment']}: `{run_dir}`", ""]
    if prov:
        lines += [f"- command: `{prov.get('command')}`",
                  f"- started {prov.get('started_utc')}, {prov.get('wall_seconds')} s; {prov.get('cpu')}, "
                  f"{prov.get('cores')} cores, devices {', '.join(prov.get('devices') or [])}",
                  f"- quadtcn {prov.get('quadtcn')}, jax {prov.get('jax')}, commit {str(prov.get('git_commit'))[:10]}"
                  + (" (dirty tree)" if prov.get("git_dirty") else "")
                  + (f"; the checkout changed during the run: {prov['git_changed_during_run']}"
                     if prov.get("git_changed_during_run") else "")]
    lines.append(f"- data: {data['source']}, test flights: {', '.join(data['test_flights'])}")
    if data.get("group_split"):
        lines.append(f"- groups held out: test {', '.join(data['group_split']['test'])}; "
                     f"val {', '.join(data['group_split']['val'])}")
    if record.get("vehicle"):
        ident = record.get("identification") or {}
        lines.append(f"- vehicle: {record['vehicle']['name']}; least squares R^2 "
                     + ", ".join(f"{k} {v:.3f}" for k, v in (ident.get("r2") or {}).items())
                     + f"; motor delay {ident.get('delay_steps')} samples, lag {ident.get('tau_s')} s")
    if "controllers" in record:
        return "\n".join(lines + ["", *controller_table(record)]) + "\n"
    lines += ["", metrics.markdown_table(record["models"], dt=data["dt"], extra_columns=("params", "train_seconds"))]
    checks = hold_checks(record)
    if checks:
        lines += ["", "Against hold-last-state (MSE ratio; below 1 beats hold):", "", *checks]
    rank = ranks(record)
    if rank:
        lines += ["", rank]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run directories (each with results.json)")
    p.add_argument("--out", help="markdown file to write (default: print)")
    args = p.parse_args(argv)
    text = "# Results\n\nGenerated by `python -m experiments.report " + " ".join(args.runs) + "`.\n\n"
    text += "\n".join(run_section(r) for r in args.runs)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
        print(f"wrote {args.out}")
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    from quadtcn.cli import run_main

    raise SystemExit(run_main(main))
