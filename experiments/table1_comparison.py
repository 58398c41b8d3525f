"""Table I: every model on the same test flights, MSE at 0.01 s, 0.45 s and 0.90 s.

    python -m experiments.table1_comparison [--data PATH] [--recipe quick|paper] [--models a,b] [--seeds N]

Trains End2End-TCN, the Motor-, AccelError- and Combined-Hybrid, the LSTM-Hybrid and the fitted
physics model (system identification), evaluates them with the nominal physics model and
hold-last-state, prints a markdown table shaped like the paper's Table I and writes
results.json, table.md, the figures and every trained model (loadable with quadtcn.load) to --out.
"""

from __future__ import annotations

import dataclasses
import functools

from quadtcn import metrics, runspec, vehicles
from quadtcn.models import hybrid

from . import common, floors, records, seeds, table1_figures
from .runner import run_model

MODELS = ("end2end_tcn", "motor_hybrid", "accel_error_hybrid", "combined_hybrid", "lstm_hybrid",
          "physics", "physics_sysid", "hold")


def main(argv=None) -> int:
    p = common.parser("table1_comparison", __doc__)
    p.add_argument("--models", help=f"comma-separated subset of: {', '.join(MODELS)} (default all)")
    p.add_argument("--hybrid-train-mode", choices=hybrid.TRAIN_MODES, default=hybrid.HybridConfig.train_mode,
                   help="how the TCN hybrids train: teacher-forced one step at a time (single_step, the paper's), "
                        "in segments of --hybrid-segment-steps from true states (segments), or through the free "
                        f"rollout (multi_step); default {hybrid.HybridConfig.train_mode}")
    p.add_argument("--hybrid-segment-steps", type=int, default=hybrid.HybridConfig.segment_steps,
                   help=f"steps per segment of --hybrid-train-mode segments (default {hybrid.HybridConfig.segment_steps})")
    p.add_argument("--hybrid-frame", choices=("world", "heading"), default="world",
                   help="what the networks inside the TCN hybrids and LSTM-Hybrid see: world-frame states (the papers', "
                        "the default) or the heading frame of the window's last state (End2End-TCN's default)")
    args = p.parse_args(argv)
    names = common.parse_models(args.models, MODELS)
    setup = common.prepare(args, "table1_comparison")
    entries, outcomes, prior = {}, {}, None
    for name in training_order(names):
        outcome = run_model(setup, name, configure=functools.partial(hybrid_options, args, name))
        if name in runspec.HYBRIDS:  # each corrects the physics_sysid trained first, and starts as it
            prior = outcome.vehicle
        if name in names:
            entries[name], outcomes[name] = outcome.entry, outcome
    entries = {name: entries[name] for name in names}  # the table in the order asked for
    noise, predictability = floors.noise_floor(setup), floors.predictability_floor(setup)
    gust_blind = floors.predictability_floor(setup, gust_known=False)
    table = (metrics.markdown_table(entries, dt=setup.dt, extra_columns=("params", "train_steps", "train_seconds"))
             + "\n\n" + metrics.detail_table(entries))
    notes = floors.floor_lines(noise, predictability, setup.dt, gust_blind)
    if notes:
        table += "\n\n" + notes
    record = records.results_record(setup, "table1_comparison", entries)
    record["prior_vehicle"] = vehicles.to_dict(prior) if prior else None
    table += "\n\n" + "\n".join(seeds.summary_lines(record))
    if noise is not None:
        record["noise_floor"] = noise
        record["predictability_floor"] = predictability
        record["gust_blind_floor"] = gust_blind
    records.write_outputs(setup, record, table)
    table1_figures.make_all(setup, record, outcomes, log=print)
    return 0


def hybrid_options(args, name: str, config):
    """``config`` with the --hybrid-* flags: the TCN hybrids' training mode, the networks' frame."""
    if hasattr(config, "train_mode"):
        config = dataclasses.replace(config, train_mode=args.hybrid_train_mode, segment_steps=args.hybrid_segment_steps)
    if hasattr(config, "frame") and name != "end2end_tcn":
        config = dataclasses.replace(config, frame=args.hybrid_frame)
    return config


def training_order(names: tuple[str, ...]) -> tuple[str, ...]:
    """``names`` with physics_sysid first whenever a hybrid is among them (added if missing): the
    hybrids correct its fit (``workflows.hybrid_prior``), so its row is theirs."""
    if not set(names) & set(runspec.HYBRIDS):
        return names
    return ("physics_sysid",) + tuple(n for n in names if n != "physics_sysid")


if __name__ == "__main__":
    raise SystemExit(common.run_main(main))
