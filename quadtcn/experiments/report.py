"""A markdown report of finished runs, generated from their results.json (never retyped).

    python -m quadtcn.experiments.report RUN_DIR [RUN_DIR ...] [--out docs/results.md]

Per run: what made it (command, start, wall time, machine, versions, commit), the dataset and
split (groups held out), the vehicle and its identification, the Table-I-shaped MSE table, and
the checks against hold-last-state: each model's error relative to hold at 0.45 s and 0.90 s,
whether it ever exceeds 10x hold or is not finite; with several seeds each model's mean and spread
over them; the hybrids against physics_sysid; End2End-TCN's rank with the differences the seeds
resolve (``quadtcn.experiments.seeds``).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from quadtcn import fileio, metrics

from . import seeds
from .readme_block import headline, splice
from .run_record import load_run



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


def controller_table(record: dict) -> list[str]:
    """A closed-loop run's tables, as the run wrote them (``mpc_rows.tables``)."""
    from . import mpc_rows

    return mpc_rows.tables(record).split("\n")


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
    if "residuals" in record:
        lines += ["", *residual_lines({run_dir: record})]
    lines += ["", metrics.markdown_table(record["models"], dt=data["dt"],
                                         extra_columns=("params", "train_steps", "train_seconds"))]
    checks = hold_checks(record)
    if checks:
        lines += ["", "Against hold-last-state (MSE ratio; below 1 beats hold):", "", *checks]
    summary = seeds.summary_lines(record)
    if summary:
        lines += ["", *summary]
    paper = paper_lines(record)
    if paper:
        lines += ["", *paper]
    return "\n".join(lines) + "\n"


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


def residual_lines(records: dict) -> list[str]:
    """A plant_residuals run's (or several side by side) statistics, with what they mean."""
    from .plant_residuals import stats_table

    return [*stats_table(records), "", "One-step residual: the measured change of body rate and velocity over one sample "
            "minus physics_sysid's, over dt, on the test flights; its RMS in total and in each frequency band "
            "(Welch); then physics_sysid's MSE over hold-last-state's."]


def plant_section(runs: list[str]) -> str:
    """The plant_residuals runs among ``runs`` in one table ('' when fewer than two)."""
    records = {r: rec for r in runs if "residuals" in (rec := load_run(r))}
    if len(records) < 2:
        return ""
    return "\n".join(["## Built-in plants beside real flights", "", *residual_lines(records)]) + "\n\n"


def compare_section(run_a: str, run_b: str) -> str:
    """Run B's mean errors over run A's for the models both trained (``seeds.compare_lines``)."""
    a, b = load_run(run_a), load_run(run_b)
    return "\n".join([f"## `{run_b}` over `{run_a}`", "", f"`{(b.get('provenance') or {}).get('command')}` over "
                      f"`{(a.get('provenance') or {}).get('command')}`; mean over seeds, resolved where the "
                      f"difference exceeds {seeds.RESOLVE_FACTOR:g} spreads:", "",
                      *seeds.compare_lines(a, b, "A", "B")]) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m quadtcn.experiments.report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run directories (each with results.json)")
    p.add_argument("--out", help="markdown file to write (default: print)")
    p.add_argument("--readme", help="instead: replace the generated block of this file (README.md) with the first "
                   "run's (its Table I or closed-loop block, by the run's experiment)")
    p.add_argument("--compare", action="append", default=[], metavar="A,B",
                   help="also a section with run B's errors over run A's per model (repeatable)")
    args = p.parse_args(argv)
    if args.readme:
        splice(args.readme, headline(args.runs[0]))
        print(f"wrote {args.readme}")
        return 0
    flags = "".join(f" --compare {pair}" for pair in args.compare)
    text = "# Results\n\nGenerated by `python -m quadtcn.experiments.report " + " ".join(args.runs) + flags + "`.\n\n"
    text += plant_section(args.runs)
    text += "\n".join(compare_section(*pair.split(",")) for pair in args.compare)
    text += "\n".join(run_section(r) for r in args.runs)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        fileio.write_text(args.out, text)
        print(f"wrote {args.out}")
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    from quadtcn.cli import run_main

    raise SystemExit(run_main(main))
