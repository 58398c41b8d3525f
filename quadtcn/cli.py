"""The ``quadtcn`` command: simulate, inspect, train, evaluate, predict.

    quadtcn simulate --out flights/ [--flights 54 --seconds 60 --seed 0]
    quadtcn inspect PATH
    quadtcn train --model end2end_tcn --data PATH --out DIR
    quadtcn evaluate DIR --data PATH
    quadtcn predict DIR --data PATH --out predictions.npz
    python -m experiments.table1_comparison [flags]   # from a checkout: the experiments are beside the library

Bad input prints one line ``error: ...`` and exits with status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import sys
from pathlib import Path
from typing import Callable

from . import recipes
from .errors import ConfigError, QuadtcnError

VEHICLE_HELP = "vehicle: a preset (pelican, crazyflie, generic) or a TOML file (default: pelican for the built-in flights, else generic, identified from the training flights)"
COLUMN_MAP_HELP = "TOML column map for CSV logs (default: quadtcn's layout or a recognised log, NanoBench)"
RATE_HELP = ("resample every flight to this rate, Hz: attitude by slerp, commands held, the rest linear (default: "
             "a log's motor-command rate, or its slowest stream's; CSV and npz flights as they are unless their "
             "time steps jitter)")
TOPICS_HELP = ("TOML stream map for logs of streams (ROS bags and MCAP need one; ULog, DataFlash and Crazyflie "
               "logs have defaults it overrides): which topic or message becomes which channel")
EXPERIMENTS = ("baselines", "table1_comparison", "table2_scaling", "table3_ablation", "figures", "report", "closed_loop")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["experiment"]:
        return _experiment(argv[1:])
    args = _parser().parse_args(argv)
    return run_main(args.func, args)


def run_main(main: Callable, argv=None) -> int:
    """``main(argv)`` (a subcommand, an experiment's main); a QuadtcnError becomes one line ``error: ...``
    on stderr and exit status 2, an interrupt (Ctrl-C, SIGTERM) one line and status 130."""
    try:
        return main(argv)
    except QuadtcnError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:
        return interrupted(err)
    except BrokenPipeError:  # the reader of the output went away (``quadtcn inspect logs/ | head``)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the exit's flush finds no pipe
        return 0


def interrupted(err: KeyboardInterrupt) -> int:
    """One line on stderr for Ctrl-C / SIGTERM (what training saved, when it says) and exit status 130."""
    print(f"interrupted: {err}" if str(err) else
          "interrupted outside a training step; checkpoints already written resume with --resume", file=sys.stderr)
    return 130


def _by_recipe(field: str) -> str:
    """'quick 5, paper 50, test 1': a recipe field's value in every recipe, for help texts."""
    value = lambda v: f"{v:g}" if isinstance(v, (int, float)) else str(v)  # noqa: E731
    return ", ".join(f"{name} {value(getattr(r, field))}" for name, r in recipes.RECIPES.items())


def _no_progress(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument("--no-progress", action="store_true", help=f"no progress bars ({what})")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="quadtcn", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    default = recipes.DEFAULT

    s = sub.add_parser("simulate", help="write the built-in synthetic flights as a CSV folder")
    s.add_argument("--out", required=True, help="output folder (one CSV per flight)")
    s.add_argument("--flights", type=int, default=default.sim_flights, help=f"number of flights (default {default.sim_flights})")
    s.add_argument("--seconds", type=float, default=default.sim_seconds,
                   help=f"duration of each flight in s (default {default.sim_seconds:g})")
    s.add_argument("--seed", type=int, default=0, help="generator seed (default 0)")
    s.add_argument("--truth", help="also write the noise-free states to this folder")
    s.add_argument("--vehicle", default="pelican", help="the plant's vehicle class: pelican (default) or crazyflie "
                   "(its rotors, battery, room and sensors: quadtcn.sim.CLASSES)")
    s.add_argument("--command-excitation", type=float, default=0.0, metavar="STD",
                   help="smooth random offsets on every motor command, std as a fraction of the command range "
                        "(like a sampling MPC's candidates; default 0: the cascade's commands alone)")
    _no_progress(s, "the simulator shows none")
    s.set_defaults(func=_simulate)

    i = sub.add_parser("inspect", help="summarise a dataset and report every problem found")
    i.add_argument("path", help="CSV folder, .npz file or folder, the Pelican .mat, or a log (.ulg, DataFlash .bin, "
                   "ROS bag folder, .bag, .mcap, .db3, Crazyflie micro-SD log) or a folder of them")
    read_flags(i)
    i.add_argument("--skip-bad", action="store_true", help="read a truncated or corrupted log up to where it stops")
    _no_progress(i, "inspect shows none")
    i.set_defaults(func=_inspect)

    t = sub.add_parser("train", help="train one model and save it to a directory")
    t.add_argument("--model", required=True, help="model name (quadtcn.models.MODEL_NAMES)")
    t.add_argument("--data", help="dataset path (default: built-in synthetic flights)")
    t.add_argument("--out", required=True, help="directory for checkpoints and the trained model")
    t.add_argument("--recipe", default=default.name, choices=recipes.NAMES,
                   help=f"training settings (quadtcn.recipes; default {default.name}); the flags below override them")
    t.add_argument("--past", default=recipes.PAST, help=f"past window: steps or seconds with an s suffix (default {recipes.PAST})")
    t.add_argument("--future", default=recipes.FUTURE, help=f"horizon: steps or seconds with an s suffix (default {recipes.FUTURE})")
    t.add_argument("--size", help="named size (tiny, quick, 5, 8, 10, 12): End2End-TCN's, and the TCN hybrids' parameter "
                   f"count (default: the recipe's: {_by_recipe('end2end_size')})")
    t.add_argument("--steps", type=int, help="optimiser steps (default: the recipe's: "
                   + ", ".join(f"{n} {r.steps or 'none'}" for n, r in recipes.RECIPES.items()) + ")")
    t.add_argument("--epochs", type=int, help="training epochs instead of steps (default: the recipe's steps, or its "
                   f"epochs where it has none: {_by_recipe('epochs')})")
    t.add_argument("--batch-size", type=int, help=f"batch size (default: the recipe's: {_by_recipe('batch_size')})")
    t.add_argument("--stride", type=int,
                   help=f"steps between training windows (default: the recipe's: {_by_recipe('train_stride')})")
    t.add_argument("--seeds", type=int, default=1, help="ensemble members (default 1)")
    t.add_argument("--seed", type=int, default=0, help="seed of the initialisation and the order of the windows")
    t.add_argument("--split-seed", type=int, default=0, help="seed of the split and the built-in flights")
    t.add_argument("--learning-rate", type=float, help="peak AdamW learning rate, cosine decay "
                   f"(default: the recipe's: {_by_recipe('learning_rate')})")
    t.add_argument("--resume", action="store_true", help="continue an interrupted run from its last checkpoint")
    t.add_argument("--skip-bad", action="store_true", help="skip malformed flights (and say which) instead of stopping")
    read_flags(t)
    set_flag(t)
    t.add_argument("--split-by", metavar="REGEX", help="hold out whole groups: flights equal once the first match "
                   "is removed ('_rep[0-9]+': the repetitions of a trajectory) are one group")
    t.add_argument("--vehicle", help=VEHICLE_HELP)
    _no_progress(t, "the bar per epoch")
    t.add_argument("--data-parallel", default="auto", choices=("auto", "on", "off"),
                   help="shard training over every visible device (auto: when more than one)")
    t.add_argument("--shard", default="batch", choices=("batch", "members"),
                   help="what the devices split: the global batch (default) or the ensemble members")
    t.add_argument("--coordinator", help="multi-host: address host:port of process 0 (or $JAX_COORDINATOR_ADDRESS)")
    t.add_argument("--num-processes", type=int, help="multi-host: number of processes (or $JAX_NUM_PROCESSES)")
    t.add_argument("--process-id", type=int, help="multi-host: this process's index (or $JAX_PROCESS_ID)")
    t.set_defaults(func=_train)

    e = sub.add_parser("evaluate", help="evaluate a trained model on a dataset")
    _saved_model_flags(e)
    e.add_argument("--json", help="also write the errors per horizon step (results.json's model entry) to this file")
    e.add_argument("--vehicle", help="the vehicle the data comes from (preset or TOML): refused unless the model "
                   "was made for one with the same command unit and range")
    _no_progress(e, "the bar over the prediction batches")
    e.set_defaults(func=_evaluate)

    r = sub.add_parser("predict", help="write a trained model's predictions for every window of a dataset to an npz")
    _saved_model_flags(r)
    r.add_argument("--out", required=True, help="npz file: flight, t0_row, t0 (s), pred and target [N, F, 6] "
                   "(p q r rad/s, vx vy vz m/s), spread for ensembles")
    _no_progress(r, "the bar over the prediction batches")
    r.set_defaults(func=_predict)

    d = sub.add_parser("identify", help="identify a vehicle from the training flights and write it as TOML",
                       description="Stage 1: least squares on the training flights (no good guess needed); stage 2: "
                       "the gradient fit through the rollout (physics_sysid). Only thrust per unit mass and torque per "
                       "unit inertia are identifiable: the start vehicle's mass and arm length are kept.")
    d.add_argument("--data", help="dataset path (default: built-in synthetic flights)")
    d.add_argument("--vehicle", default="generic", help="start vehicle: preset or TOML file (default generic)")
    d.add_argument("--out", required=True, help="vehicle TOML file to write")
    d.add_argument("--steps", type=int, default=300, help="gradient steps of stage 2 (0: least squares only; default 300)")
    d.add_argument("--past", default=recipes.PAST, help=f"past window of the stage-2 windows: steps or seconds (default {recipes.PAST})")
    d.add_argument("--future", default=recipes.FUTURE,
                   help=f"horizon of the stage-2 loss and the report: steps or seconds (default {recipes.FUTURE})")
    d.add_argument("--seed", type=int, default=0, help="seed of the split")
    d.add_argument("--split-by", metavar="REGEX", help="hold out whole groups (see train)")
    read_flags(d)
    _no_progress(d, "the bar of the stage-2 gradient fit")
    d.set_defaults(func=_identify)

    _add_export(sub)
    x = sub.add_parser("experiment", help="where the experiments are: python -m experiments.NAME from a checkout")
    x.add_argument("name", choices=EXPERIMENTS)
    return p


def _saved_model_flags(parser: argparse.ArgumentParser) -> None:
    """The flags evaluate and predict share: the model, the dataset, its test flights, the stride."""
    parser.add_argument("model_dir", help="directory written by quadtcn train or an experiment")
    parser.add_argument("--data", help="dataset path (default: built-in synthetic flights)")
    parser.add_argument("--test-only", action="store_true", help="only the flights the model recorded as test")
    read_flags(parser, rate="resample the data to this rate, Hz (default: the model's)")
    stride = recipes.DEFAULT.test_stride
    parser.add_argument("--stride", type=int, default=stride, help=f"steps between windows (default {stride})")


def read_flags(parser: argparse.ArgumentParser, rate: str = RATE_HELP) -> None:
    """The flags that say how files become flights (``readers.ReadOptions``)."""
    parser.add_argument("--column-map", help=COLUMN_MAP_HELP)
    parser.add_argument("--rate", type=float, metavar="HZ", help=rate)
    parser.add_argument("--topics", metavar="FILE", help=TOPICS_HELP)


def set_flag(parser: argparse.ArgumentParser) -> None:
    """``--set PATH=VALUE`` (repeatable): any field of the run's spec (``runspec.with_settings``)."""
    parser.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", dest="settings",
                        help="set any field of the run's spec, e.g. train.learning_rate=1e-3, train.select=best, "
                             "split.tails_below=0 (repeatable; quadtcn.runspec.RunSpec)")


def read_options(args):
    """``readers.ReadOptions`` from the flags of ``_read_flags``."""
    from .data.readers import ReadOptions

    return ReadOptions(column_map=args.column_map, rate_hz=args.rate, topics=args.topics,
                       partial=getattr(args, "skip_bad", None))


def _experiment(argv: list[str]) -> int:
    """The experiments are programs beside the library, not in it: say where they are (exit 2)."""
    name = argv[0] if argv and not argv[0].startswith("-") else "NAME"
    print(f"error: the experiments are not part of the installed package; from a checkout of the repository run "
          f"python -m experiments.{name} [flags] (NAME: {', '.join(EXPERIMENTS)})", file=sys.stderr)
    return 2


def _notes(notes, skipped=()) -> None:
    for name, reason in skipped:
        print(f"skipped {name}: {reason}")
    for note in notes:
        print(f"note: {note}")


def _simulate(args) -> int:
    from . import sim
    from .data import readers

    result = sim.simulate_flights(sim.class_config(args.vehicle, n_flights=args.flights, seconds=args.seconds,
                                                   seed=args.seed, command_excitation=args.command_excitation))
    readers.write_csv(result.flights, args.out)
    print(f"wrote {len(result.flights)} flights of {args.seconds:g} s to {args.out}")
    if args.truth:
        readers.write_csv(result.truth, args.truth)
        print(f"wrote the noise-free states to {args.truth}")
    return 0


def _inspect(args) -> int:
    """Every log's streams and what a flight lacks (exit 0 for each file read, a log with no
    flight too), then the flights; exit 2 for a file that could not be read at all."""
    from .data import formats, logs, readers
    from .errors import DataError

    options = read_options(args)
    found = formats.report(args.path, stream_map=options.topics, skip_bad=args.skip_bad, rate_hz=options.rate_hz)
    for line in found.lines:
        print(line)
    try:
        result = readers.load_flights(args.path, skip_bad=True, column_map=options.column_map, rate_hz=options.rate_hz,
                                      topics=options.topics, partial=args.skip_bad)
    except DataError as err:
        if not found.read or found.unreadable:  # nothing here read as a log: the reason is the answer
            raise
        print(f"no flight: {err}")
        return 0
    _print_flights(result, readers)
    for line in logs.body_rate_report(args.path, column_map=args.column_map):
        print(line)
    read = [str(log) for log in found.read]
    problems = 0
    for name, reason in result.skipped:
        no_flight = any(reason.startswith(log) for log in read)  # a readable log without a flight
        problems += not no_flight
        print(f"{'no flight' if no_flight else 'problem'}: {reason}")
    return 2 if problems or found.unreadable else 0


def _print_flights(result, readers) -> None:
    """inspect's lines on the flights read: count and rate, each flight, channel ranges, notes."""
    logs_read = len(set(result.origin.values()))
    print(f"{result.source}: {len(result.flights)} flights at {1 / result.dt:.4g} Hz (dt {result.dt:.6g} s) "
          f"from {logs_read} logs")
    for f in result.flights:
        print(f"  {f.name}: {len(f)} samples, {f.duration_s:.2f} s")
    print("channel ranges:")
    for channel, (lo, hi) in readers.channel_ranges(result.flights).items():
        print(f"  {channel:>6}: {lo:12.5g} .. {hi:12.5g}")
    if result.notes:
        print(f"left out or cut ({len(result.notes)} notes: copies, idle rows, out-of-range rows, gaps, segments):")
    for note in result.notes:
        print(f"  {note}")


def _identify(args) -> int:
    from . import vehicles
    from .workflows import identify_run

    spec = run_spec(argparse.Namespace(**vars(args), split_seed=args.seed))  # its --seed is the split's too
    report = identify_run(spec, args.out, steps=args.steps, progress=not args.no_progress)
    _notes(report.notes)
    fit = report.identified
    print(f"least squares on {fit.samples} samples: R^2 " + ", ".join(f"{k} {v:.3f}" for k, v in fit.r2.items())
          + f"; motor delay {fit.delay_steps} samples, lag {fit.tau_s:g} s")
    v = report.vehicle
    for key, value in vehicles.identifiable(v).items():
        print(f"{key}: " + ", ".join(f"{x:.6g}" for x in value))
    print(f"command range {v.command_range[0]:g} .. {v.command_range[1]:g}, hover command {v.hover_command():.6g}, "
          f"rotors at {v.rotor_angles_deg} deg, spin {v.spin}")
    for stage, errors in report.errors.items():
        print(f"{stage}: " + "; ".join(f"{q} MSE step 1 {e[0]:.4g} (hold {e[1]:.4g}), step {report.future_steps} "
                                       f"{e[2]:.4g} (hold {e[3]:.4g})" for q, e in errors.items()))
    print(f"wrote {args.out}")
    return 0


def _train(args) -> int:
    from . import distributed, runspec, workflows

    info = distributed.initialize_from_env_or_args(args.coordinator, args.num_processes, args.process_id)
    spec = run_spec(args)
    lead = info.process_id == 0
    prepared = runspec.prepare(spec)
    if lead:
        _notes(prepared.notes, prepared.dataset.skipped)
    out = Path(args.out)
    run = workflows.train_and_evaluate(spec, out, prepared, resume=args.resume, progress=lead and not args.no_progress,
                                       data_parallel=args.data_parallel, shard=args.shard)
    if lead:
        from .evaluate import beside_hold

        _notes(run.notes)
        print(f"trained {args.model} on {len(prepared.train)} windows in {run.entry['train_seconds']:.0f} s; "
              f"saved to {out / workflows.MODEL_DIR}")
        if len(prepared.test):
            print(f"on the {len(prepared.test)} test windows ({out / workflows.EVALUATION_FILE}):")
            print(beside_hold(args.model, run.entry, run.hold, dt=prepared.dt))
        print(f"load it with: quadtcn.load({str(out / workflows.MODEL_DIR)!r})")
    return 0


def run_spec(args, **fields):
    """The one translator from flags to a ``RunSpec``, for ``quadtcn train``, ``identify`` and every
    experiment: the --recipe's spec (default quick) with what the flags give. A flag a command does
    not have, or leaves out, keeps the recipe's value (--epochs without --steps asks for passes, not
    the recipe's steps); ``fields`` are the ones the command fixes; --set comes last."""
    from . import runspec, sim, workflows

    flag = functools.partial(getattr, args)
    recipe = recipes.recipe(flag("recipe", None) or recipes.DEFAULT.name)
    train = {k: flag(k) for k in ("epochs", "batch_size", "learning_rate", "steps") if flag(k, None)}
    if flag("epochs", None) and not flag("steps", None):
        train["steps"] = None
    tests = flag("test_flights", None)
    split = runspec.SplitSpec(seed=flag("split_seed", 0), split_by=flag("split_by", None),
                              test_names=tuple(tests.split(",")) if tests else None)
    spec = runspec.RunSpec.from_recipe(recipe, split=split, seed=flag("seed", 0), train=train, data=args.data,
                                       read=read_options(args), skip_bad=bool(flag("skip_bad", False)),
                                       past=flag("past", recipe.past), future=flag("future", recipe.future),
                                       vehicle=flag("vehicle", None), model=flag("model", None),
                                       members=flag("seeds", 1), size=flag("size", None) or recipe.end2end_size)
    stride = flag("stride", None)
    if stride:
        spec = dataclasses.replace(spec, split=dataclasses.replace(spec.split, train_stride=stride,
                                                                   eval_stride=max(stride, recipe.test_stride)))
    plant, excitation = flag("plant", "pelican"), flag("command_excitation", 0.0)
    for name, given in (("--command-excitation", excitation), ("--plant", plant != "pelican")):
        if args.data and given:
            raise ConfigError(f"{name} shapes the built-in flights; drop it with --data")
    if plant != "pelican" or excitation:
        spec = dataclasses.replace(spec, sim=sim.class_config(plant, n_flights=spec.sim.n_flights, seconds=spec.sim.seconds,
                                                              seed=spec.sim.seed, command_excitation=excitation))
    if spec.model and "identify" not in fields:  # one model: fit the vehicle only where it needs the fit
        fields["identify"] = workflows.needs_identification(spec.model, spec.given_vehicle())
    return runspec.with_settings(dataclasses.replace(spec, **fields), flag("settings", ()))


def _evaluate(args) -> int:
    from .workflows import evaluate_model

    result = evaluate_model(args.model_dir, data=args.data, test_only=args.test_only, read=read_options(args),
                            stride=args.stride, vehicle=args.vehicle, json_path=args.json,
                            progress=not args.no_progress)
    _notes(result.notes)
    print(result.table)
    print(f"{result.record['n_windows']} windows from {len(result.record['flights'])} flights of {result.record['source']}")
    if args.json:
        print(f"wrote {args.json}")
    return 0


def _predict(args) -> int:
    from .workflows import write_predictions

    result = write_predictions(args.model_dir, args.out, data=args.data, test_only=args.test_only,
                               read=read_options(args), stride=args.stride, progress=not args.no_progress)
    _notes(result.notes)
    print(f"wrote {result.n_windows} windows x {result.future_steps} steps from {result.n_flights} flights of "
          f"{result.source} to {result.path}")
    return 0


EXPORT_HELP = """Write a saved model's predict function for FIXED shapes: batch B, past P, future F (defaults:
the model's P and F; End2End-TCN needs its trained F). A caller with other shapes exports again.
Inputs past_states [B, P, 12], past_commands [B, P, 4], future_commands [B, F, 4]; outputs mean and
std [B, F, 6] (body rate rad/s, velocity m/s); export.json lists names, shapes and units.
Files: predict.jax_export (jax.export, StableHLO; jax.export.deserialize) and predict.onnx (jax2onnx,
checked under onnxruntime) for hold, physics, physics_sysid, end2end_tcn and lstm_hybrid; the TCN
hybrids (motor, accel_error, combined) get no ONNX file and no attempt (onnxruntime rejects
jax2onnx's graph of their rollout loop);
export.json's onnx_error says why a file is missing."""


def _add_export(sub) -> None:
    o = sub.add_parser("export", help="write a saved model as a jax.export (StableHLO) artifact and ONNX",
                       description=EXPORT_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    o.add_argument("model_dir", help="directory written by quadtcn train or an experiment")
    o.add_argument("--out", required=True, help="output folder")
    o.add_argument("--batch", type=int, default=1, help="fixed batch size B (default 1)")
    o.add_argument("--past", type=int, help="fixed past steps P (default: the model's)")
    o.add_argument("--future", type=int, help="fixed future steps F (default: the model's)")
    o.add_argument("--no-onnx", action="store_true", help="the jax.export artifact only")
    _no_progress(o, "export shows none")
    o.set_defaults(func=_export)


def _export(args) -> int:
    from .export import export

    result = export(args.model_dir, args.out, batch=args.batch, past=args.past, future=args.future,
                    onnx=not args.no_onnx)
    print(f"wrote {result.jax_path}" + (f" and {result.onnx_path}" if result.onnx_path else
                                          f"; no ONNX file: {result.onnx_error}"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
