"""What every experiment shares: its flags, the dataset, the split, the windows and the output folder."""

from __future__ import annotations

import argparse
import datetime as _dt
import time
from pathlib import Path
from typing import Callable, NamedTuple

from quadtcn import identify, provenance, recipes, runspec, sim, vehicles
from quadtcn.data import windowing
from quadtcn.runspec import RunSpec, vehicle_for
from quadtcn import cli
from quadtcn.cli import read_flags, run_main, set_flag  # noqa: F401  every experiment's __main__ runs through it
from quadtcn.errors import ConfigError

RECIPES = recipes.NAMES  # --recipe NAME picks one of quadtcn.recipes.RECIPES


class Setup(NamedTuple):
    """Everything an experiment needs after parsing its flags."""

    args: argparse.Namespace
    recipe: recipes.Recipe  # the recipe --recipe names
    run: RunSpec  # what the flags asked for (``run_spec``)
    source: str
    dt: float
    window: windowing.WindowSpec
    split: windowing.Split
    train: windowing.Windows
    val: windowing.Windows
    test: windowing.Windows
    norm: dict
    out_dir: Path
    truth_test: windowing.Windows | None  # noise-free test windows (built-in flights only)
    sim_config: sim.SimConfig | None = None  # the built-in flights' simulator settings (None with --data)
    plant: dict | None = None  # built-in flights: name -> sim.PlantTrace, the hidden plant states
    groups: dict | None = None  # flight name -> group; the split holds out whole groups
    vehicle: vehicles.Vehicle = vehicles.PELICAN  # the vehicle named by --vehicle (nominal physics)
    identified: identify.Identified | None = None  # stage-1 identification from it on the training flights
    started: float | None = None  # time.time() when the experiment started
    git_at_start: tuple[str, bool] | None = None  # (commit, dirty) when it started: the code it imported
    prepared: runspec.Prepared | None = None  # what runspec.prepare gave (the windows above are its)

    def vehicle_for(self, model_name: str) -> vehicles.Vehicle | None:
        """The vehicle ``model_name`` integrates before training (``runspec.vehicle_for``: the given
        one or its least-squares fit; a hybrid's prior is ``workflows.hybrid_prior``'s)."""
        return vehicle_for(model_name, self.vehicle, self.identified.vehicle if self.identified else self.vehicle)

    def as_prepared(self) -> runspec.Prepared:
        """The run's data as the library takes it, with this setup's windows (an experiment may
        replace them: aggregation adds flown flights to the training windows)."""
        return self.prepared._replace(train=self.train, val=self.val, test=self.test)


def parser(experiment: str, doc: str) -> argparse.ArgumentParser:
    """The shared flags of every experiment."""
    p = argparse.ArgumentParser(prog=f"python -m experiments.{experiment}", description=doc,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", help="dataset: CSV folder, .npz file/folder or the Pelican .mat (default: built-in synthetic flights)")
    p.add_argument("--out", help=f"output folder (default runs/{experiment}-<timestamp>/)")
    p.add_argument("--recipe", default=recipes.DEFAULT.name, choices=RECIPES,
                   help=f"the recipe (quadtcn.recipes) of data, model size and training (default {recipes.DEFAULT.name}): "
                   "quick: about 15 min on a 2-core CPU; paper: the paper's settings, for a GPU; test: seconds")
    p.add_argument("--past", default=recipes.PAST,
                   help=f"past window: steps (64) or seconds with an s suffix (default {recipes.PAST})")
    p.add_argument("--future", default=recipes.FUTURE,
                   help=f"prediction horizon: steps (90) or seconds (default {recipes.FUTURE})")
    p.add_argument("--seeds", type=int, default=1, help="ensemble members trained together per model (default 1)")
    p.add_argument("--steps", type=int, help="optimiser steps of every trained model (default: the recipe's, "
                   "quadtcn.recipes)")
    p.add_argument("--seed", type=int, default=0, help="seed of the initialisation and the order of the training "
                   "windows (members of --seeds N use seed * 1000 + i)")
    p.add_argument("--split-seed", type=int, default=0, help="seed of the split and the built-in flights: change "
                   "--seed alone to see how much training draws move a result on the same data")
    p.add_argument("--command-excitation", type=float, default=0.0, metavar="STD",
                   help="built-in flights: smooth random offsets on the motor commands, std as a fraction of the "
                   "command range (quadtcn simulate --command-excitation; default 0)")
    p.add_argument("--plant", default="pelican", choices=("pelican", *sim.CLASSES),
                   help="built-in flights: the vehicle class of the truth plant and of --vehicle's default "
                   "(quadtcn.sim.CLASSES; default pelican)")
    p.add_argument("--test-flights", help="comma-separated flight or group names to hold out as test (a flight pulls in "
                   "its whole group; default: ~10%% of the groups by seed)")
    p.add_argument("--split-by", metavar="REGEX", help="group flights equal once the first match is removed "
                   "('_rep[0-9]+': the repetitions of a trajectory); segments of one log are always one group")
    read_flags(p)
    set_flag(p)
    p.add_argument("--vehicle", help="a preset (pelican, crazyflie, generic) or a vehicle TOML file: nominal physics "
                   "integrates it, physics_sysid and the hybrids start from its least-squares fit on the training "
                   "flights (default: pelican for the built-in flights, generic with --data)")
    p.add_argument("--skip-bad", action="store_true", help="skip malformed flights (and say which) instead of stopping")
    p.add_argument("--resume", action="store_true", help="continue the interrupted run in --out from its checkpoints")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def run_spec(args: argparse.Namespace, *, fit_vehicle: bool = True) -> RunSpec:
    """The RunSpec of an experiment's flags (``cli.run_spec``, the one translator); --vehicle by
    default: the built-in flights' plant class, else the data's default."""
    vehicle = args.vehicle or (None if args.data or args.plant == "pelican" else args.plant)
    return cli.run_spec(argparse.Namespace(**{**vars(args), "vehicle": vehicle}), identify=fit_vehicle)


def prepare(args: argparse.Namespace, experiment: str, log: Callable[[str], None] = print, *,
            fit_vehicle: bool = True) -> Setup:
    """``runspec.prepare`` of the flags' ``run_spec`` and the output folder; with ``fit_vehicle``
    (experiments with physics-based models) the least-squares fit of --vehicle on the training flights."""
    started, git_at_start = time.time(), provenance.git_state()
    spec = run_spec(args, fit_vehicle=fit_vehicle)
    spec.given_vehicle()  # a bad file fails before any work
    if not args.data:
        log(f"data: built-in synthetic flights ({spec.sim.n_flights} x {spec.sim.seconds:.0f} s, "
            f"seed {spec.sim.seed}; cached after the first run)")
    data = runspec.prepare(spec)
    for name, reason in data.dataset.skipped:
        log(f"skipped {name}: {reason}")
    for note in data.notes:
        log(f"note: {note}")
    fit = data.identified
    if fit is not None:
        log(f"vehicle: {data.vehicle.name}; least squares on the training flights: R^2 "
            + ", ".join(f"{k} {v:.3f}" for k, v in fit.r2.items())
            + f", motor delay {fit.delay_steps} samples, lag {fit.tau_s:g} s")
    out_dir = Path(args.out or f"runs/{experiment}-{_dt.datetime.now():%Y%m%d-%H%M%S}")
    out_dir.mkdir(parents=True, exist_ok=True)
    window, dataset, recipe = data.window, data.dataset, recipes.recipe(args.recipe)
    log(f"data: {dataset.source}: {len(dataset.flights)} flights at {1 / dataset.dt:.0f} Hz; "
        f"P={window.past_steps}, F={window.future_steps}; train {len(data.split.train)} flights ({len(data.train)} windows), "
        f"val {len(data.split.val)} ({len(data.val)} windows), test {len(data.split.test)} ({len(data.test)} windows, "
        f"stride {recipe.test_stride})")
    return Setup(args, recipe, spec, dataset.source, dataset.dt, window, data.split, data.train, data.val, data.test,
                 data.norm, out_dir, data.truth_test, None if args.data else spec.sim, dataset.plant, data.groups,
                 data.vehicle, fit, started, git_at_start, data)


def parse_models(text: str | None, allowed: tuple[str, ...], *, flag: str = "--models") -> tuple[str, ...]:
    """The names in the comma-separated ``text`` in its order (all of ``allowed`` when empty);
    ConfigError naming ``flag`` and the unknown ones."""
    if not text:
        return allowed
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in allowed]
    if unknown:
        raise ConfigError(f"{flag}: unknown {', '.join(unknown)}; allowed: {', '.join(allowed)}")
    return names
