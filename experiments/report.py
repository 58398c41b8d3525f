"""A markdown report of finished runs, generated from their results.json (never retyped).

    python -m experiments.report RUN_DIR [RUN_DIR ...] [--out docs/results.md]

Per run: what made it (command, start, wall time, machine, versions, commit), the dataset and
split (groups held out), the vehicle and its identification, the Table-I-shaped MSE table, and
the checks against hold-last-state: each model's error relative to hold at 0.45 s and 0.90 s,
whether it ever exceeds 10x hold or is not finite; with several seeds each model's mean and spread
over them; the hybrids against physics_sysid; End2End-TCN's rank with the differences the seeds
resolve (``experiments.seeds``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from quadtcn import fileio, metrics

from . import seeds
from .readme_block import headline, splice
from .run_record import hold_checks, load_run, paper_lines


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
    p = argparse.ArgumentParser(prog="python -m experiments.report", description=__doc__,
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
    text = "# Results\n\nGenerated by `python -m experiments.report " + " ".join(args.runs) + flags + "`.\n\n"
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
