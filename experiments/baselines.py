"""Reference predictors: hold-last-state and the nominal physics model, on the built-in flights.

    python -m experiments.baselines [--data PATH] [--out DIR]

Prints a Table-I-shaped markdown table (MSE of velocity and body rate at 0.01 s, 0.45 s, 0.90 s)
and writes results.json and table.md into --out.
"""

from __future__ import annotations

import functools
import time

import jax
import numpy as np

from quadtcn import metrics, models
from quadtcn.evaluate import score
from quadtcn.data.windowing import gather

from . import common

MODELS = ("hold", "physics")


def evaluate_untrained(setup: common.Setup, name: str) -> dict:
    """Evaluate a predictor with no trainable parameters on the test windows."""
    model, variables = untrained_model(setup, name)
    predict = functools.partial(jax.jit(model.predict), variables)  # variables an argument, not constants
    start = time.perf_counter()
    scored = score(predict, setup.test, batch_size=common.eval_batch_size(setup))
    return {"params": 0, "train_seconds": 0.0, "train_steps": 0, "eval_seconds": time.perf_counter() - start,
            **scored.entry}


def untrained_model(setup: common.Setup, name: str):
    """(Model, variables) of hold or the nominal physics for this setup (``models.untrained``)."""
    return models.untrained(name, gather(setup.test, np.arange(2)), dt_s=setup.dt, vehicle=setup.vehicle_for(name),
                            norm=setup.norm, seed=setup.args.seed)


def main(argv=None) -> int:
    args = common.parser("baselines", __doc__).parse_args(argv)
    setup = common.prepare(args, "baselines")
    entries = {name: evaluate_untrained(setup, name) for name in MODELS}
    common.write_outputs(setup, common.results_record(setup, "baselines", entries),
                         metrics.markdown_table(entries, dt=setup.dt))
    return 0


if __name__ == "__main__":
    raise SystemExit(common.run_main(main))
