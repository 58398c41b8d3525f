"""Table II: End2End-TCN at the paper's four sizes (5, 8, 10, 12 blocks).

    python -m experiments.table2_scaling [--data PATH] [--recipe quick|paper] [--sizes 5,8,10,12]

For each size: parameters and batch-1 forward-pass rate (Hz, median after warm-up, on this
machine's device) at the paper's full width, and MSE at 0.45 s and 0.90 s after training.
The quick recipe trains each depth with its widths divided by ``WIDTH_DIVISOR`` (a 2-core CPU
cannot train 18.5 M parameters in minutes), ``STEPS`` steps each, and says so in the table; the
paper recipe trains the full sizes.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import jax
import numpy as np

from quadtcn import metrics, models
from quadtcn.recipes import Recipe
from quadtcn.data.windowing import gather

from . import common, records
from .runner import run_model

SIZES = ("5", "8", "10", "12")
# Per recipe: each size's widths divided by this for training (1: the paper's), and its steps
# (absent: the recipe's; --steps overrides both).
WIDTH_DIVISOR = {"quick": 8, "test": 32}
STEPS = {"quick": 400, "test": 2}


def forward_rate_hz(name: str, config, setup: common.Setup, *, calls: int = 50) -> float:
    """Batch-1 forward passes per second (median over ``calls`` after warm-up)."""
    model = models.build(name, config)
    batch = {k: jax.numpy.asarray(v) for k, v in gather(setup.test, np.arange(1)).items()}
    variables = model.init(jax.random.PRNGKey(0), batch, norm=setup.norm)
    predict = jax.jit(lambda v, b: model.predict(v, b))
    predict(variables, batch).block_until_ready()
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        predict(variables, batch).block_until_ready()
        times.append(time.perf_counter() - start)
    return 1.0 / statistics.median(times)


def trained_config(size: str, recipe: Recipe):
    full = models.default_config("end2end_tcn", size=size)
    d = WIDTH_DIVISOR.get(recipe.name, 1)
    return models.with_tcn(full, widths=tuple(max(4, w // d) for w in full.tcn.widths))


def main(argv=None) -> int:
    p = common.parser("table2_scaling", __doc__)
    p.add_argument("--sizes", help=f"comma-separated subset of: {', '.join(SIZES)} (default all)")
    args = p.parse_args(argv)
    sizes = common.parse_models(args.sizes, SIZES, flag="--sizes")
    setup = common.prepare(args, "table2_scaling", fit_vehicle=False)  # End2End-TCN only: no physics
    recipe = setup.recipe
    entries, rows = {}, []
    for size in sizes:
        full = models.default_config("end2end_tcn", size=size)
        calls = 50 if recipe.name != "test" else 3
        hz = forward_rate_hz("end2end_tcn", full, setup, calls=calls)
        config = trained_config(size, recipe)
        steps = args.steps or STEPS.get(recipe.name, setup.run.train.steps)
        outcome = run_model(setup, "end2end_tcn", config, dataclasses.replace(setup.run.train, steps=steps),
                            tag=f"end2end_tcn_{size}")
        entry = dict(outcome.entry)
        entry.update({"layers": int(size), "params_full_size": models.param_count("end2end_tcn", full),
                      "forward_hz_batch1_full_size": hz, "params_trained": entry["params"]})
        entries[f"end2end_tcn_{size}"] = entry
        rows.append(entry)
    record = records.results_record(setup, "table2_scaling", entries)
    record["device"] = str(jax.devices()[0])
    records.write_outputs(setup, record, scaling_table(rows, setup))
    return 0


def scaling_table(rows: list[dict], setup: common.Setup) -> str:
    steps = metrics.horizon_steps(setup.dt, (0.45, 0.90), setup.window.future_steps)
    head = ("| layers | params (paper width) | forward Hz, batch 1 | params trained | "
            + " | ".join(f"{q} {(k + 1) * setup.dt:.2f} s" for k in steps for q in ("vel", "rate")) + " |")
    lines = [head, "|" + "---|" * (4 + 2 * len(steps))]
    for r in rows:
        cells = [str(r["layers"]), f"{r['params_full_size']:,}", f"{r['forward_hz_batch1_full_size']:.1f}", f"{r['params_trained']:,}"]
        cells += [f"{r[f'mse_{q}'][k]:.4g}" for k in steps for q in ("velocity", "body_rate")]
        lines.append("| " + " | ".join(cells) + " |")
    note = (f"\nForward rate on {jax.devices()[0].platform}; recipe '{setup.recipe.name}'"
            + (f" (widths divided by {WIDTH_DIVISOR[setup.recipe.name]})" if setup.recipe.name in WIDTH_DIVISOR else ""))
    return "\n".join(lines) + "\n" + note


if __name__ == "__main__":
    raise SystemExit(common.run_main(main))
