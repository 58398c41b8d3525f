"""Closed loop: MPC (``quadtcn.control``) with each predictor flies the built-in truth plant.

    python -m experiments.closed_loop [--recipe quick|paper|test] [--aggregate N] [--controllers a,b]
        [--models-from RUN_DIR] [--command-excitation STD]

The truth plant of the built-in flights (``quadtcn.sim``) flies the references of held-out test
flights with their gusts, wind and recording noise (``quadtcn.closedloop``). Rows: ``cascaded``, the
simulator's own controller (nominal parameters, 100 Hz), and ``mppi_<predictor>``: MPPI at 50 Hz
(commands held two 100 Hz samples) with physics, physics_sysid, a learned model, or
``end2end_ensemble`` (End2End-TCN, ``ENSEMBLE_MEMBERS`` members trained together) flown without
(``mppi_end2end_ensemble``) and with (``mppi_end2end_ensemble_risk``) the cost of the members'
spread; trained here, End2End-TCN is the ensemble's member 0 (members train together, each as
alone). MPPI estimates the acceleration its model misses from the measured velocities (offset-free
MPC, ``MPPIConfig.disturbance_gain``). Each MPPI row also gives its predictor's 0.9 s velocity
error along the flights it flew beside its error on the test windows (the cascade's flights), and
every row its compute per control step on this machine.

``--aggregate N`` (``experiments.aggregation``): N rounds of flying training references with MPPI
and End2End-TCN, adding the flown flights to its training set and refitting from where it was;
the rounds table gives each round's tracking and errors. Models come from a table1_comparison run
(``--models-from RUN_DIR``) or are trained here on the recipe; hybrids are built on the trained
physics_sysid, as in Table I.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from quadtcn import control, closedloop, provenance, sim
from quadtcn.errors import ConfigError

from . import aggregation, common, plots, records
from .mpc_rows import ENSEMBLE, flyer, mppi_overrides, predictor_for, predictor_name, tables

MPPI_MODELS = ("physics", "physics_sysid", "end2end_tcn", "lstm_hybrid", "motor_hybrid", "accel_error_hybrid",
               "combined_hybrid", ENSEMBLE, ENSEMBLE + "_risk")
CONTROLLERS = ("cascaded",) + MPPI_MODELS
DEFAULT = ("cascaded", "physics_sysid", "end2end_tcn", "lstm_hybrid", ENSEMBLE, ENSEMBLE + "_risk")


@dataclasses.dataclass(frozen=True)
class LoopBudget:
    flights: int | None  # held-out flights flown (None: all)
    seconds: float  # simulated seconds per flight
    samples: int  # MPPI candidates K
    courses: int  # training references flown per aggregation round
    refit_steps: int  # optimiser steps of each aggregation round's refit


LOOP_SETTINGS = {"quick": LoopBudget(2, 10.0, 128, 2, 1000), "paper": LoopBudget(None, 60.0, 1024, 8, 5000),
                "test": LoopBudget(1, 0.4, 8, 1, 4)}


def main(argv=None) -> int:
    p = common.parser("closed_loop", __doc__)
    p.add_argument("--controllers", help=f"comma-separated subset of: {', '.join(CONTROLLERS)} "
                   f"(default {','.join(DEFAULT)}); MPPI ones are named mppi_<model> in results.json")
    p.add_argument("--aggregate", type=int, default=0, metavar="N",
                   help="rounds of data aggregation for End2End-TCN (fly with MPPI, add the flights, refit; default 0)")
    p.add_argument("--models-from", metavar="RUN_DIR", help="a table1_comparison output folder: use its RUN_DIR/models/<name>")
    p.add_argument("--samples", type=int, help="MPPI candidates K (default by recipe: quick 128, paper 1024, test 8)")
    p.add_argument("--seconds", type=float, help="simulated seconds per flight (default by recipe: quick 10, paper 60)")
    p.add_argument("--flights", type=int, help="held-out flights flown (default by recipe: quick 2, paper all)")
    p.add_argument("--mppi", action="append", default=[], metavar="FIELD=VALUE",
                   help="override an MPPIConfig field for every MPPI row (repeatable), e.g. noise_std=0.05, "
                        "disturbance_gain=0")
    args = p.parse_args(argv)
    if args.data:
        raise ConfigError("closed_loop: the truth plant is the built-in simulator; train on it (drop --data)")
    if args.aggregate < 0:
        raise ConfigError(f"closed_loop: --aggregate must be >= 0, got {args.aggregate}")
    names = common.parse_models(args.controllers, CONTROLLERS) if args.controllers else DEFAULT
    overrides = mppi_overrides(args.mppi)  # a bad flag fails before any work
    if args.aggregate and "end2end_tcn" not in names:
        raise ConfigError("closed_loop: --aggregate refits End2End-TCN; add end2end_tcn to --controllers")
    settings = LOOP_SETTINGS[args.recipe]
    settings = dataclasses.replace(settings, **{k: v for k, v in (("samples", args.samples), ("seconds", args.seconds),
                                                              ("flights", args.flights)) if v is not None})
    models_from = Path(args.models_from) if args.models_from else None
    setup = common.prepare(args, "closed_loop", fit_vehicle=models_from is None and set(names) != {"cascaded", "physics"})
    test_errors = {}  # predictor -> its test-window velocity MSE, computed once (both ensemble rows share one)
    config = setup.sim_config
    samples = min(int(round(settings.seconds / setup.dt)), int(round(config.seconds / config.dt)) - 1)
    test = aggregation.flight_indices(setup.split.test)[: settings.flights]
    loop = {"samples": samples, "courses": [closedloop.course(config, i, samples, setup.window.future_steps) for i in test]}
    hold = max(1, int(round(0.02 / setup.dt)))
    mppi_config = control.MPPIConfig(samples=settings.samples, horizon=setup.window.future_steps, hold=hold,
                                     **overrides)
    traces, entries, rounds = {}, {}, None
    for name in names:
        started = time.perf_counter()
        if name == "cascaded":
            flown = [closedloop.fly(config, c, samples, closedloop.cascaded_policy(config, c)) for c in loop["courses"]]
            traces[name], entries[name] = flown, closedloop.summarize(flown, sim.sim_vehicle(config).command_range)
            continue
        model, variables, members = predictor_for(setup, predictor_name(name), models_from, names, test_errors)
        risk = mppi_config.risk_weight if name.endswith("_risk") else 0.0
        row_config = dataclasses.replace(mppi_config, risk_weight=risk)
        fly, score = flyer(setup, loop, model, members, row_config, args.seed)
        if name == "end2end_tcn" and args.aggregate:
            variables, rounds = aggregation.run(setup, settings, samples, model, variables, args.aggregate, fly, score)
            flown, entry = rounds[-1]["traces"], rounds[-1]["entry"]
        else:
            flown = fly(variables)
            key = predictor_name(name)
            entry = score(variables, flown, test_errors.get(key))
            test_errors[key] = entry["test_mse_velocity"]
        traces[f"mppi_{name}"], entries[f"mppi_{name}"] = flown, entry
        entry["row_seconds"] = time.perf_counter() - started  # its training (if here), flights and scoring
        print(f"mppi_{name}: position RMSE {entries[f'mppi_{name}']['position_rmse_m']:.3f} m, "
              f"{entries[f'mppi_{name}']['ms_per_step']:.1f} ms per control step")
    record = records.results_record(setup, "closed_loop", {})
    del record["models"]
    record["controllers"] = entries
    record["closed_loop"] = {"flights": [f"sim_{i:02d}" for i in test], "seconds": samples * setup.dt,
                             "control_hz": 1.0 / (hold * setup.dt), "mppi": dataclasses.asdict(mppi_config),
                             "crash_distance_m": closedloop.CRASH_DISTANCE_M, "machine": provenance.machine(),
                             "loop_settings": dataclasses.asdict(settings)}
    if rounds is not None:
        record["aggregation"] = [{k: v for k, v in r.items() if k != "traces"} for r in rounds]
    records.write_outputs(setup, record, tables(record))
    plots.closed_loop(traces, entries, setup.dt, setup.out_dir / "closed_loop.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(common.run_main(main))
