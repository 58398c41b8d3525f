"""Closed loop: MPC (``quadtcn.control``) with each predictor flies the built-in truth plant.

    python -m quadtcn.experiments.closed_loop [--budget quick|paper|test] [--aggregate N] [--controllers a,b]
        [--models-from RUN_DIR] [--command-excitation STD]

The truth plant of the built-in flights (``quadtcn.sim``) flies the references of held-out test
flights with their gusts, wind and recording noise (``quadtcn.flying``). Rows: ``cascaded``, the
simulator's own controller (nominal parameters, 100 Hz), and ``mppi_<predictor>``: MPPI at 50 Hz
(commands held two 100 Hz samples) with physics, physics_sysid, a learned model, or
``end2end_ensemble`` (End2End-TCN, ``ENSEMBLE_MEMBERS`` members trained together) flown without
(``mppi_end2end_ensemble``) and with (``mppi_end2end_ensemble_risk``) the cost of the members'
spread; trained here, End2End-TCN is the ensemble's member 0 (members train together, each as
alone). MPPI estimates the acceleration its model misses from the measured velocities (offset-free
MPC, ``MPPIConfig.disturbance_gain``). Each MPPI row also gives its predictor's 0.9 s velocity
error along the flights it flew beside its error on the test windows (the cascade's flights), and
every row its compute per control step on this machine.

``--aggregate N`` (``quadtcn.experiments.aggregation``): N rounds of flying training references with MPPI
and End2End-TCN, adding the flown flights to its training set and refitting from where it was;
the rounds table gives each round's tracking and errors. Models come from a table1_comparison run
(``--models-from RUN_DIR``) or are trained here on the budget; hybrids are built on the trained
physics_sysid, as in Table I.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from quadtcn import control, flying, identify, models, saving, sim, windows, workflows
from quadtcn.errors import ConfigError

from . import aggregation, common, configs
from .runner import run_model

ENSEMBLE = "end2end_ensemble"
ENSEMBLE_MEMBERS = 3
MPPI_MODELS = ("physics", "physics_sysid", "end2end_tcn", "lstm_hybrid", "motor_hybrid", "accel_error_hybrid",
               "combined_hybrid", ENSEMBLE, ENSEMBLE + "_risk")
CONTROLLERS = ("cascaded",) + MPPI_MODELS
DEFAULT = ("cascaded", "physics_sysid", "end2end_tcn", "lstm_hybrid", ENSEMBLE, ENSEMBLE + "_risk")
UNTRAINED = ("physics",)


@dataclasses.dataclass(frozen=True)
class LoopBudget:
    flights: int | None  # held-out flights flown (None: all)
    seconds: float  # simulated seconds per flight
    samples: int  # MPPI candidates K
    courses: int  # training references flown per aggregation round
    refit_steps: int  # optimiser steps of each aggregation round's refit


LOOP_BUDGETS = {"quick": LoopBudget(2, 10.0, 128, 2, 1000), "paper": LoopBudget(None, 60.0, 1024, 8, 5000),
                "test": LoopBudget(1, 0.4, 8, 1, 4)}


def predictor_name(controller: str) -> str:
    """The saved model a controller row flies with (both ensemble rows share one ensemble)."""
    return ENSEMBLE if controller.startswith(ENSEMBLE) else controller


def predictor_for(setup: common.Setup, name: str, models_from: Path | None, names=(), test_errors=None):
    """(model, stacked variables, members) of ``name``: loaded, trained, or (physics) initialised.

    With the ensemble among ``names`` (and no ``models_from``), End2End-TCN is its member 0: the
    members train together, each as it would alone, so one training serves both rows; so too from a
    ``models_from`` closed-loop run that saved the ensemble and no End2End-TCN of its own. A model
    trained here leaves its test-window velocity error in ``test_errors[name]`` (run_model scored it).
    """
    member0 = (any(n.startswith(ENSEMBLE) for n in names) if models_from is None else
               not (models_from / "models" / name).is_dir() and (models_from / "models" / ENSEMBLE).is_dir())
    if name == "end2end_tcn" and member0:
        model, variables, _ = predictor_for(setup, ENSEMBLE, models_from, test_errors=test_errors)
        return model, jax.tree.map(lambda x: x[:1], variables), 1
    source = models_from if models_from is not None and (models_from / "models" / name).is_dir() else setup.out_dir
    if (source / "models" / name).is_dir():
        loaded = saving.load(source / "models" / name)
        return loaded.model, loaded.variables, loaded.members
    if name in UNTRAINED:
        model = models.build(name, configs.model_config(name, setup.budget, setup.dt, setup.vehicle_for(name)))
        example = windows.gather(setup.test, np.arange(2))
        variables = model.init(jax.random.PRNGKey(setup.args.seed), example, norm=setup.norm)
        return model, jax.tree.map(lambda x: jnp.asarray(x)[None], variables), 1
    if models_from is not None:
        raise ConfigError(f"closed_loop: {models_from / 'models' / name} not found (train it with table1_comparison)")
    model_name = "end2end_tcn" if name == ENSEMBLE else name
    config, train_config = configs.for_model(model_name, setup)
    outcome = run_model(setup, model_name, config, train_config, tag=name,
                        members=ENSEMBLE_MEMBERS if name == ENSEMBLE else None)
    if test_errors is not None:
        test_errors[name] = outcome.entry["mse_velocity"]
    return models.build(model_name, config), outcome.variables, ENSEMBLE_MEMBERS if name == ENSEMBLE else 1


def with_prior(setup: common.Setup, names, models_from: Path | None, test_errors: dict) -> common.Setup:
    """The setup whose hybrids correct the run's physics_sysid (trained first), as Table I's do."""
    if models_from is not None or not set(names) & set(workflows.HYBRIDS):
        return setup
    model, variables, _ = predictor_for(setup, "physics_sysid", None, test_errors=test_errors)
    return setup._replace(prior=identify.vehicle_from_variables(model.config.vehicle, variables, member=0))


def flyer(setup: common.Setup, loop: dict, model, members: int, mppi_config, seed: int):
    """MPPI with one predictor as (fly(variables, courses=None: the held-out ones, samples=None:
    the loop's) -> traces, score(variables, traces, test_mse=None: computed here) -> entry)."""
    vehicle = sim.sim_vehicle(setup.sim_config)
    mppi = control.make_mppi(control.predictor_fn(model, members), mppi_config, vehicle, setup.dt)
    hover = np.full(4, control.command_bounds(vehicle)[2], np.float32)
    past, future = setup.spec.past_steps, setup.spec.future_steps

    def fly(variables, courses=None, samples=None):
        courses = loop["courses"] if courses is None else courses
        return [flying.fly(setup.sim_config, c, samples or loop["samples"],
                           flying.mppi_policy(mppi, variables, c, past, hover, jax.random.PRNGKey(seed + i)))
                for i, c in enumerate(courses)]

    def score(variables, traces, test_mse=None):
        entry = flying.summarize(traces, vehicle.command_range)
        entry.update(flying.prediction_error(model, variables, traces, past, future, hover) or {})
        entry["test_mse_velocity"] = test_mse or aggregation.test_mse(setup, model, variables)
        return entry

    return fly, score


def table(entries: dict, dt: float, future: int) -> str:
    horizon = f"{future * dt:.2f} s"
    lines = [f"| controller | position RMSE (m) | max error (m) | saturated | crashes | ms per step | "
             f"vel MSE at {horizon} along its flights | on the test windows | ratio |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, e in entries.items():
        lines.append(f"| {name} | {e['position_rmse_m']:.3f} | {e['max_error_m']:.3f} | {e['saturated_fraction']:.3f} | "
                     f"{e['crashes']} | {e['ms_per_step']:.2f} | {aggregation.error_cells(e)} |")
    return "\n".join(lines)


def mppi_overrides(items: list[str]) -> dict:
    """{field: value} from --mppi FIELD=VALUE flags, each value parsed as its field's default is typed."""
    defaults, out = control.MPPIConfig(), {}
    for item in items:
        field, sep, text = item.partition("=")
        if not sep or not hasattr(defaults, field) or field in ("samples", "horizon", "hold"):
            raise ConfigError(f"closed_loop: --mppi {item!r}: expected FIELD=VALUE with an MPPIConfig field other than "
                              "samples, horizon and hold (--samples sets K)")
        default = getattr(defaults, field)
        try:
            out[field] = tuple(float(v) for v in text.split(",")) if isinstance(default, tuple) else type(default)(text)
        except ValueError:
            raise ConfigError(f"closed_loop: --mppi {item!r}: {text!r} is not a {type(default).__name__}") from None
    return out


def tables(record: dict) -> str:
    """A run's markdown: the controllers, the machine of their compute times and, after data
    aggregation, one row per round."""
    dt, future = record["dataset"]["dt"], record["future_steps"]
    text = table(record["controllers"], dt, future)
    text += f"\n\nCompute per control step measured on {record['closed_loop']['machine']}."
    if record.get("aggregation"):
        text += ("\n\nData aggregation, End2End-TCN (round 0: before it):\n\n"
                 + aggregation.table(record["aggregation"], dt, future))
    return text


def main(argv=None) -> int:
    p = common.parser("closed_loop", __doc__)
    p.add_argument("--controllers", help=f"comma-separated subset of: {', '.join(CONTROLLERS)} "
                   f"(default {','.join(DEFAULT)}); MPPI ones are named mppi_<model> in results.json")
    p.add_argument("--aggregate", type=int, default=0, metavar="N",
                   help="rounds of data aggregation for End2End-TCN (fly with MPPI, add the flights, refit; default 0)")
    p.add_argument("--models-from", metavar="RUN_DIR", help="a table1_comparison output folder: use its RUN_DIR/models/<name>")
    p.add_argument("--samples", type=int, help="MPPI candidates K (default by budget: quick 128, paper 1024, test 8)")
    p.add_argument("--seconds", type=float, help="simulated seconds per flight (default by budget: quick 10, paper 60)")
    p.add_argument("--flights", type=int, help="held-out flights flown (default by budget: quick 2, paper all)")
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
    budget = LOOP_BUDGETS[args.budget]
    budget = dataclasses.replace(budget, **{k: v for k, v in (("samples", args.samples), ("seconds", args.seconds),
                                                              ("flights", args.flights)) if v is not None})
    models_from = Path(args.models_from) if args.models_from else None
    setup = common.prepare(args, "closed_loop", fit_vehicle=models_from is None and set(names) != {"cascaded", "physics"})
    test_errors = {}  # predictor -> its test-window velocity MSE, computed once (both ensemble rows share one)
    setup = with_prior(setup, names, models_from, test_errors)
    config = setup.sim_config
    samples = min(int(round(budget.seconds / setup.dt)), int(round(config.seconds / config.dt)) - 1)
    test = aggregation.flight_indices(setup.split.test)[: budget.flights]
    loop = {"samples": samples, "courses": [flying.course(config, i, samples, setup.spec.future_steps) for i in test]}
    hold = max(1, int(round(0.02 / setup.dt)))
    mppi_config = control.MPPIConfig(samples=budget.samples, horizon=setup.spec.future_steps, hold=hold,
                                     **overrides)
    traces, entries, rounds = {}, {}, None
    for name in names:
        started = time.perf_counter()
        if name == "cascaded":
            flown = [flying.fly(config, c, samples, flying.cascaded_policy(config, c)) for c in loop["courses"]]
            traces[name], entries[name] = flown, flying.summarize(flown, sim.sim_vehicle(config).command_range)
            continue
        model, variables, members = predictor_for(setup, predictor_name(name), models_from, names, test_errors)
        risk = mppi_config.risk_weight if name.endswith("_risk") else 0.0
        row_config = dataclasses.replace(mppi_config, risk_weight=risk)
        fly, score = flyer(setup, loop, model, members, row_config, args.seed)
        if name == "end2end_tcn" and args.aggregate:
            variables, rounds = aggregation.run(setup, budget, samples, model, variables, args.aggregate, fly, score)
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
    record = common.results_record(setup, "closed_loop", {})
    del record["models"]
    record["controllers"] = entries
    record["closed_loop"] = {"flights": [f"sim_{i:02d}" for i in test], "seconds": samples * setup.dt,
                             "control_hz": 1.0 / (hold * setup.dt), "mppi": dataclasses.asdict(mppi_config),
                             "crash_distance_m": flying.CRASH_DISTANCE_M, "machine": common.machine(),
                             "loop_budget": dataclasses.asdict(budget)}
    if rounds is not None:
        record["aggregation"] = [{k: v for k, v in r.items() if k != "traces"} for r in rounds]
    common.write_outputs(setup, record, tables(record))
    figure(traces, entries, setup.dt, setup.out_dir / "closed_loop.png")
    return 0


# ----------------------------------------------------------------------------- figure
def figure(traces: dict[str, list[flying.Trace]], entries: dict, dt: float, path: Path) -> Path:
    """Top view of the first flight, position error over time, each predictor's velocity MSE along its flights."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.2), constrained_layout=True)
    first = next(iter(traces.values()))[0]
    axes[0].plot(first["ref"][:, 0], first["ref"][:, 1], "k--", lw=1.5, label="reference")
    for name, flown in traces.items():
        t = flown[0]
        axes[0].plot(t["truth"][:, 3], t["truth"][:, 4], lw=1.1, label=name)
        axes[1].plot(dt * np.arange(len(t["truth"])), np.linalg.norm(t["truth"][:, 3:6] - t["ref"], axis=1),
                     lw=1.1, label=name)
    axes[0].set(xlabel="x (m)", ylabel="y (m)", title="first held-out flight, top view")
    axes[1].set(xlabel="time (s)", ylabel="position error (m)", yscale="log", title="tracking error", ylim=(1e-3, None))
    for name, entry in entries.items():
        mse = entry.get("prediction_mse_velocity")
        if mse:
            axes[2].plot(dt * np.arange(1, len(mse) + 1), mse, lw=1.1, label=name)
    axes[2].set(xlabel="time ahead (s)", ylabel="velocity MSE (m/s)$^2$", yscale="log",
                title="prediction error along the flown flights")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


if __name__ == "__main__":
    raise SystemExit(common.run_main(main))
