"""Reference predictors: hold-last-state and the nominal physics model, on the built-in flights.

    python -m experiments.baselines [--data PATH] [--out DIR]

Prints a Table-I-shaped markdown table (MSE of velocity and body rate at 0.01 s, 0.45 s, 0.90 s)
and writes results.json and table.md into --out.
"""

from __future__ import annotations

from quadtcn import metrics

from . import common, records
from .runner import run_model

MODELS = ("hold", "physics")


def main(argv=None) -> int:
    args = common.parser("baselines", __doc__).parse_args(argv)
    setup = common.prepare(args, "baselines")
    entries = {name: run_model(setup, name).entry for name in MODELS}
    records.write_outputs(setup, records.results_record(setup, "baselines", entries),
                         metrics.markdown_table(entries, dt=setup.dt))
    return 0


if __name__ == "__main__":
    raise SystemExit(common.run_main(main))
