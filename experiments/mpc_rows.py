"""The MPPI rows of the closed loop (``closed_loop``): the predictor each row flies (loaded,
trained, or End2End-TCN as the ensemble's member 0), the flyer that flies and scores it, the
``--mppi`` overrides and the run's tables (its figure: ``plots.closed_loop``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from quadtcn import closedloop, control, models, runspec, saving, sim
from quadtcn.data.windowing import gather
from quadtcn.errors import ConfigError

from . import aggregation, common
from .runner import run_model

ENSEMBLE = "end2end_ensemble"
ENSEMBLE_MEMBERS = 3
UNTRAINED = ("physics",)


def predictor_name(controller: str) -> str:
    """The saved model a controller row flies with (both ensemble rows share one ensemble)."""
    return ENSEMBLE if controller.startswith(ENSEMBLE) else controller


def saved(path: Path) -> bool:
    """Whether ``path`` holds a saved model (a run's workdir, or an older run's model folder)."""
    return (saving.model_dir(path) / saving.MODEL_FILE).is_file()


def predictor_for(setup: common.Setup, name: str, models_from: Path | None, names=(), test_errors=None):
    """(model, stacked variables, members) of ``name``: loaded, trained, or (physics) initialised.

    With the ensemble among ``names`` (and no ``models_from``), End2End-TCN is its member 0: the
    members train together, each as it would alone, so one training serves both rows; so too from a
    ``models_from`` closed-loop run that saved the ensemble and no End2End-TCN of its own. A model
    trained here leaves its test-window velocity error in ``test_errors[name]`` (run_model scored it).
    """
    member0 = (any(n.startswith(ENSEMBLE) for n in names) if models_from is None else
               not saved(models_from / "models" / name) and saved(models_from / "models" / ENSEMBLE))
    if name == "end2end_tcn" and member0:
        model, variables, _ = predictor_for(setup, ENSEMBLE, models_from, test_errors=test_errors)
        return model, jax.tree.map(lambda x: x[:1], variables), 1
    if name == ENSEMBLE and models_from is not None and not saved(models_from / "models" / name):
        name_in_run = "end2end_tcn"  # a table1_comparison run with --seeds N: its End2End-TCN is an ensemble
    else:
        name_in_run = name
    source = models_from if models_from is not None and saved(models_from / "models" / name_in_run) else setup.out_dir
    if saved(source / "models" / name_in_run):
        loaded = saving.load(source / "models" / name_in_run)
        if name != ENSEMBLE and loaded.members > 1:  # a single model's row flies member 0
            return loaded.model, jax.tree.map(lambda x: x[:1], loaded.variables), 1
        if name == ENSEMBLE and loaded.members < 2:
            raise ConfigError(f"closed_loop: {source / 'models' / name_in_run} has one member: the ensemble rows need "
                              f"a table1_comparison run with --seeds 2 or more")
        return loaded.model, loaded.variables, loaded.members
    if name in UNTRAINED:
        model, variables = models.untrained(name, gather(setup.test, np.arange(1)), dt_s=setup.dt,
                                            vehicle=setup.vehicle_for(name), norm=setup.norm, seed=setup.args.seed)
        return model, jax.tree.map(lambda x: jnp.asarray(x)[None], variables), 1
    if models_from is not None:
        raise ConfigError(f"closed_loop: {models_from / 'models' / name} not found (train it with table1_comparison)")
    model_name = "end2end_tcn" if name == ENSEMBLE else name
    outcome = run_model(setup, model_name, tag=name, members=ENSEMBLE_MEMBERS if name == ENSEMBLE else None)
    if test_errors is not None:
        test_errors[name] = outcome.entry["mse_velocity"]
    return outcome.model, outcome.variables, ENSEMBLE_MEMBERS if name == ENSEMBLE else 1


def flyer(setup: common.Setup, loop: dict, model, members: int, mppi_config, seed: int):
    """MPPI with one predictor as (fly(variables, courses=None: the held-out ones, samples=None:
    the loop's) -> traces, score(variables, traces, test_mse=None: computed here) -> entry)."""
    vehicle = sim.sim_vehicle(setup.sim_config)
    mppi = control.make_mppi(control.predictor_fn(model, members), mppi_config, vehicle, setup.dt)
    hover = np.full(4, control.command_bounds(vehicle)[2], np.float32)
    past, future = setup.window.past_steps, setup.window.future_steps

    def fly(variables, courses=None, samples=None):
        courses = loop["courses"] if courses is None else courses
        return [closedloop.fly(setup.sim_config, c, samples or loop["samples"],
                           closedloop.mppi_policy(mppi, variables, c, past, hover, jax.random.PRNGKey(seed + i)))
                for i, c in enumerate(courses)]

    def score(variables, traces, test_mse=None):
        entry = closedloop.summarize(traces, vehicle.command_range)
        entry.update(closedloop.prediction_error(model, variables, traces, past, future, hover) or {})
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
    """{field: value} from --mppi FIELD=VALUE flags (``runspec.with_settings`` on an MPPIConfig)."""
    fixed = [item for item in items if item.partition("=")[0].strip() in ("samples", "horizon", "hold")]
    if fixed:
        raise ConfigError(f"--mppi {fixed[0]!r}: samples, horizon and hold follow the run (--samples sets K)")
    defaults = control.MPPIConfig()
    changed = runspec.with_settings(defaults, items, flag="--mppi")
    return {f.name: getattr(changed, f.name) for f in dataclasses.fields(changed)
            if getattr(changed, f.name) != getattr(defaults, f.name)}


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
