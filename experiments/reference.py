"""Reference predictors: hold-last-state and the nominal physics model, on the built-in flights.

    python -m experiments.reference [--data PATH] [--out DIR]

Prints a Table-I-shaped markdown table (MSE of velocity and body rate at 0.01 s, 0.45 s, 0.90 s)
and writes results.json and table.md into --out.
"""

from __future__ import annotations

import datetime as _dt
import time

import jax
import numpy as np

from quadtcn import metrics, models
from quadtcn.evaluate import predict_windows, summarize
from quadtcn.windows import gather

from . import common, configs

MODELS = ("hold", "physics")


def evaluate_untrained(setup: common.Setup, name: str) -> dict:
    """Evaluate a predictor with no trainable parameters on the test windows."""
    model = models.build(name, configs.model_config(name, setup.budget, setup.dt))
    example = gather(setup.test, np.arange(2))
    variables = model.init(jax.random.PRNGKey(setup.args.seed), example, norm=setup.norm)
    predict = jax.jit(lambda b: model.predict(variables, b))
    start = time.perf_counter()
    pred, target, _ = predict_windows(predict, setup.test, setup.test_idx)
    entry = {"params": 0, "train_seconds": 0.0, "eval_seconds": time.perf_counter() - start}
    entry.update(summarize(pred, target))
    return entry


def results_record(setup: common.Setup, experiment: str, entries: dict) -> dict:
    return {
        "experiment": experiment,
        "created": _dt.datetime.now().isoformat(timespec="seconds"),
        "machine": common.machine(),
        "dataset": common.dataset_record(setup),
        "past_steps": setup.spec.past_steps,
        "future_steps": setup.spec.future_steps,
        "models": entries,
    }


def main(argv=None) -> int:
    args = common.parser("reference", __doc__).parse_args(argv)
    setup = common.prepare(args, "reference")
    entries = {name: evaluate_untrained(setup, name) for name in MODELS}
    table = metrics.markdown_table(entries, dt=setup.dt)
    print(table)
    (setup.out_dir / "table.md").write_text(table + "\n")
    common.write_json(setup.out_dir / "results.json", results_record(setup, "reference", entries))
    print(f"wrote {setup.out_dir}")
    return 0


if __name__ == "__main__":
    raise SystemExit(common.run_main(main))
