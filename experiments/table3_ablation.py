"""Table III: ablation of End2End-TCN's design (BN, dropout, SG, WL2, L1).

    python -m experiments.table3_ablation [--data PATH] [--recipe quick|paper] [--rows plain,bn_l1]

The paper's six rows, all at the comparison size and recipe:
    plain     no batch norm, L2 loss
    bn        batch norm, L2 loss
    bn_drop   batch norm + dropout 0.2, L2 loss
    bn_sg     batch norm + shortened gradient path (future commands join at the middle block), L2
    bn_wl2    batch norm, weighted L2 (body-rate outputs weighted 2x, later horizon steps more: linear)
    bn_l1     batch norm, L1 loss (the paper's final model)
and quadtcn's additions (the paper's rows see world-frame states, unanchored, with no linear head):
    bn_l1_heading           bn_l1 seeing states in the last state's heading frame (End2EndConfig.frame)
    bn_l1_anchored          bn_l1 predicting relative to the last measured state (End2EndConfig.anchored)
    bn_l1_anchored_heading  bn_l1_anchored in the last state's heading frame (End2EndConfig.frame)
    bn_l1_anchored_heading_ramp  that with the fixed anchor ramp (anchor_form="ramp") instead
                            of the learned per-step gain ("ramp_gain", the default)
    bn_l1_anchored_heading_linear  that with a per-step linear path beside the TCN
                            (End2EndConfig.linear_head): quadtcn's default End2End-TCN
Prints MSE of velocity and body rate at 0.01 s, 0.45 s and 0.90 s per row.
"""

from __future__ import annotations

import dataclasses

from quadtcn import metrics, models

from . import common, configs, records
from .runner import run_model

WL2_OUTPUT_WEIGHTS = (2.0, 2.0, 2.0, 1.0, 1.0, 1.0)
# Steps of every row per recipe (absent: the recipe's; --steps overrides).
STEPS = {"quick": 600}
# What every row starts from: the paper's End2End-TCN (quadtcn's additions off).
PAPER_MODEL = dict(anchored=False, frame="world", linear_head=False)
ROWS = {
    "plain": dict(model=dict(tcn=dict(batch_norm=False)), train=dict(loss="l2")),
    "bn": dict(model=dict(), train=dict(loss="l2")),
    "bn_drop": dict(model=dict(tcn=dict(dropout=0.2)), train=dict(loss="l2")),
    "bn_sg": dict(model=dict(sg=True), train=dict(loss="l2")),
    "bn_wl2": dict(model=dict(), train=dict(loss="wl2", output_weights=WL2_OUTPUT_WEIGHTS, horizon_weighting="linear")),
    "bn_l1": dict(model=dict(), train=dict(loss="l1")),
    "bn_l1_heading": dict(model=dict(frame="heading"), train=dict(loss="l1")),
    "bn_l1_anchored": dict(model=dict(anchored=True), train=dict(loss="l1")),
    "bn_l1_anchored_heading": dict(model=dict(anchored=True, frame="heading"), train=dict(loss="l1")),
    "bn_l1_anchored_heading_ramp": dict(model=dict(anchored=True, frame="heading", anchor_form="ramp"),
                                        train=dict(loss="l1")),
    "bn_l1_anchored_heading_linear": dict(model=dict(anchored=True, frame="heading", linear_head=True),
                                          train=dict(loss="l1")),
}


def main(argv=None) -> int:
    p = common.parser("table3_ablation", __doc__)
    p.add_argument("--rows", help=f"comma-separated subset of: {', '.join(ROWS)} (default all)")
    args = p.parse_args(argv)
    rows = common.parse_models(args.rows, tuple(ROWS))
    setup = common.prepare(args, "table3_ablation", fit_vehicle=False)  # End2End-TCN only: no physics
    base_model, base_train = configs.for_model("end2end_tcn", setup)
    base_train = dataclasses.replace(base_train, steps=args.steps or STEPS.get(setup.recipe.name, base_train.steps))
    entries = {}
    for row in rows:
        change = ROWS[row]
        model_config = changed(base_model, {**PAPER_MODEL, **change["model"]})
        train_config = dataclasses.replace(base_train, **change["train"])
        outcome = run_model(setup, "end2end_tcn", model_config, train_config, tag=row)
        entries[row] = {**outcome.entry, "model_changes": change["model"], "train_changes": change["train"]}
    records.write_outputs(setup, records.results_record(setup, "table3_ablation", entries),
                         metrics.markdown_table(entries, dt=setup.dt))
    return 0


def changed(config, changes: dict):
    """``config`` with ``changes``, those under "tcn" made to its TCN trunk."""
    rest = {k: v for k, v in changes.items() if k != "tcn"}
    return dataclasses.replace(models.with_tcn(config, **changes.get("tcn", {})), **rest)


if __name__ == "__main__":
    raise SystemExit(common.run_main(main))
