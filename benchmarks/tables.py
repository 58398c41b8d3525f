"""benchmarks/README.md's tables, generated from the JSON files the programs wrote.

    python -m benchmarks.tables runs/bench/*.json --readme benchmarks/README.md

Each JSON names its program (``program``, from ``common.header``); that program's own ``report``
renders it, under a heading with the command, commit, machine, device and load it ran with. The
text between the README's ``<!-- tables -->`` and ``<!-- /tables -->`` markers is replaced; the
rest of the README is left as written.
"""

from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path

START, END = "<!-- tables -->", "<!-- /tables -->"
PROGRAMS = ("forward_rate", "rollout_rate", "train_rate", "jacobian_rate", "mpc_rate", "scaling")


def section(path: Path) -> tuple[str, str]:
    """(program, markdown) of one benchmark JSON."""
    out = json.loads(path.read_text())
    program = out.get("program")
    if program not in PROGRAMS:
        raise SystemExit(f"error: {path}: 'program' is {program!r}, not one of {', '.join(PROGRAMS)}")
    report = importlib.import_module(f"benchmarks.{program}").report
    head = (f"### {program}\n\n`{out.get('command')}` (commit {out.get('commit')}, {out.get('date')}; "
            f"{out.get('machine')}; {out.get('device')}; load {out.get('load_average')})")
    return program, f"{head}\n\n{report(out)}\n"


def render(paths: list[Path]) -> str:
    """Every JSON's section, in PROGRAMS order."""
    sections = sorted((section(p) for p in paths), key=lambda item: PROGRAMS.index(item[0]))
    return "\n".join(text for _, text in sections)


def replace_tables(readme: str, tables: str) -> str:
    if START not in readme or END not in readme:
        raise SystemExit(f"error: the README lacks the markers {START} ... {END}")
    head, rest = readme.split(START, 1)
    return f"{head}{START}\n\n{tables}\n{END}{rest.split(END, 1)[1]}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("json", nargs="+", type=Path, help="benchmark JSON files (their --json output)")
    p.add_argument("--readme", type=Path, help="rewrite the tables in this README (default: print them)")
    args = p.parse_args(argv)
    tables = render(args.json)
    if args.readme is None:
        print(tables)
    else:
        args.readme.write_text(replace_tables(args.readme.read_text(), tables))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
