"""From a ``RunSpec`` to a trained, saved model, and a saved model back to errors and predictions:
what ``quadtcn train`` / ``evaluate`` / ``predict`` / ``identify`` and the experiments share.
Data comes from ``runspec.prepare`` and errors from ``evaluate.score``, the one path each.
Functions take keyword arguments and return values (notes as strings); the CLI prints them."""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from . import fileio, recipes, vehicles
from .data import readers, windowing
from .errors import DataError
from .data.flight import TARGET_COLUMNS, Flight
from .runspec import HYBRIDS, Dataset, Prepared, RunSpec, identify_vehicle, load_dataset, prepare, vehicle_for, window_flights

if TYPE_CHECKING:  # imported where used: the CLI's light commands never load them
    from . import identify, train


class Identification(NamedTuple):
    """What ``identify_run`` found: the vehicle written, the stage-1 fit, each stage's errors on the
    test windows {stage: {quantity: (step-1 MSE, hold's, last-step MSE, hold's)}}, F, and notes."""

    vehicle: vehicles.Vehicle
    identified: "identify.Identified"
    errors: dict[str, dict[str, tuple[float, float, float, float]]]
    future_steps: int
    notes: tuple[str, ...]


def identify_run(spec: RunSpec, out, *, steps: int = 300, progress: bool = True) -> Identification:
    """Both identification stages on the training flights of ``spec``'s data (its vehicle the start),
    the vehicle written to ``out`` (TOML); ``steps``: gradient steps of stage 2 (0: least squares only)."""
    from . import identify, train

    prepared = prepare(dataclasses.replace(spec, identify=True))
    fit = prepared.identified
    stages = {"least squares": fit.vehicle}
    found = fit.vehicle
    if steps > 0:
        found, _ = identify.refine(fit.vehicle, train.FitData(prepared.train, prepared.val, prepared.norm),
                                   dt=prepared.dt, steps=steps, seed=spec.seed, progress=progress)
        stages["gradient fit"] = found
    vehicles.write_vehicle(found, out)
    errors = {stage: vehicle_errors(v, prepared.test, prepared.norm) for stage, v in stages.items()}
    return Identification(found, fit, errors, prepared.window.future_steps, prepared.notes)


def vehicle_errors(vehicle, test: windowing.Windows, norm: dict) -> dict[str, tuple[float, float, float, float]]:
    """{"body rate", "velocity": (physics step-1 MSE, hold's, last-step MSE, hold's)} on ``test``."""
    import jax
    import numpy as np

    from . import models
    from .evaluate import score

    entries = {}
    for name in ("physics", "hold"):
        model, variables = models.untrained(name, windowing.gather(test, np.arange(1)), dt_s=test.dt, vehicle=vehicle,
                                            norm=norm)
        entries[name] = score(functools.partial(jax.jit(model.predict), variables), test).entry
    out = {}
    for label, key in (("body rate", "mse_body_rate"), ("velocity", "mse_velocity")):
        physics, hold = entries["physics"][key], entries["hold"][key]
        out[label] = (physics[0], hold[0], physics[-1], hold[-1])
    return out


def needs_identification(model_name: str, given: vehicles.Vehicle) -> bool:
    """Whether ``model_name`` integrates a vehicle fitted to the training flights: physics_sysid and
    the hybrids, and nominal physics when the vehicle given is no vehicle (``generic``)."""
    if vehicle_for(model_name, given, given) is None:
        return False
    return model_name != "physics" or given.command_unit == "unknown"


def model_setup(spec: RunSpec, prepared: Prepared, *, prior_dir, reuse_prior: bool = True, resume: bool = False,
                progress: bool = False):
    """(config of ``spec.model`` at ``spec.size``, the vehicle it integrates, or the given one): the
    vehicle the model needs (``vehicle_for``: the given one, or its least-squares fit in
    ``prepared``); a hybrid's is ``hybrid_prior``'s."""
    from . import models

    given = prepared.vehicle
    identified = prepared.identified
    if identified is None and needs_identification(spec.model, given):  # a spec made with identify=False
        identified = identify_vehicle(prepared.dataset, prepared.split, given)
    vehicle = vehicle_for(spec.model, given, identified.vehicle if identified else given)
    if spec.model in HYBRIDS:
        vehicle = hybrid_prior(spec, prepared._replace(identified=identified), prior_dir, reuse=reuse_prior,
                               resume=resume, progress=progress)
    config = models.default_config(spec.model, size=spec.size, dt_s=prepared.dt, vehicle=vehicle)
    return config, vehicle or given


def hybrid_prior(spec: RunSpec, prepared: Prepared, prior_dir, *, reuse: bool = True, resume: bool = False,
                 progress: bool = False) -> vehicles.Vehicle:
    """The one rule for the physics a hybrid corrects and starts as: ``physics_sysid`` trained as
    ``spec.train`` on the same data from the least-squares fit (member 0; its members are alike,
    as neither its start nor its data order depends on the member seed), the best physics there is.

    The one saved in ``prior_dir`` (a ``train_and_evaluate`` workdir: Table I's physics_sysid row) is
    taken with ``reuse``; otherwise it is trained there first (``resume``: continuing its checkpoints)."""
    from . import identify, saving

    prior_dir = Path(prior_dir)
    if not (reuse and (prior_dir / MODEL_DIR / saving.MODEL_FILE).is_file()):
        sysid = dataclasses.replace(spec, model="physics_sysid", members=1)
        train_and_evaluate(sysid, prior_dir, prepared, resume=resume, progress=progress)
    loaded = saving.load(prior_dir / MODEL_DIR)
    return identify.vehicle_from_variables(loaded.config.physics.vehicle, loaded.variables, member=0)


def member_seeds(seed: int, members: int) -> list[int]:
    """The init seeds of an ensemble of ``members`` trained with ``seed``: seed * 1000 + i, so the
    members of seeds 0 and 1 never share one."""
    return [seed * 1000 + i for i in range(members)]


def fit_and_save(model, config, data: "train.FitData", train_config: "train.TrainConfig", *, seed: int,
                 members: int, model_dir, checkpoint_dir, split: windowing.Split, extra: dict, resume: bool = False,
                 progress: bool = True, **fit_options) -> tuple["train.FitResult", list | None]:
    """Fit an ensemble of ``members`` (``member_seeds(seed, members)``) with checkpoints in
    ``checkpoint_dir`` (``train.fit``'s out_dir) and save it to ``model_dir`` with its split and ``extra``; returns the FitResult
    and, for an ensemble, its spread's calibration on the validation windows (extra "spread_scale",
    ``Predictor.spread_scale``, which ``evaluate_model`` and ``predict_with_spread`` use).

    ``model`` is a model name (built with ``config``) or a built Model (``config`` None);
    ``fit_options`` go to ``train.fit`` (data_parallel, shard, init_variables).
    """
    from . import saving, train

    result = train.fit(model, config, data, train_config, member_seeds(seed, members), out_dir=checkpoint_dir,
                       resume=resume, progress=progress, **fit_options)
    scale = None
    if members > 1 and data.val is not None and len(data.val):
        from .evaluate import calibrate_spread

        scale = calibrate_spread(result.predictor().predict_members, data.val).tolist()
        extra = dict(extra, spread_scale=scale)
    saving.save(model_dir, result, split=split.to_dict(), overwrite=True, extra=extra)
    return result, scale


MODEL_DIR, EVALUATION_FILE = "model", "evaluation.json"  # beside train.fit's checkpoints/ and run.json


class Trained(NamedTuple):
    """What ``train_and_evaluate`` made: ``entry`` is results.json's model entry (test errors per
    horizon step, parameters, training steps and seconds), ``scored`` the test predictions
    (``evaluate.Scored``), hold-last-state's errors on the same windows (``evaluate.hold_entry``),
    ``model`` and its stacked ``variables`` (leading member axis), the vehicle it integrates (None:
    none), its FitResult (None: untrained) and notes."""

    entry: dict
    scored: object
    hold: dict
    model: object
    variables: dict
    vehicle: vehicles.Vehicle | None
    result: "train.FitResult | None"
    notes: tuple[str, ...] = ()


def train_and_evaluate(spec: RunSpec, workdir, prepared: Prepared | None = None, *, config=None, configure=None,
                       prior_dir=None, resume: bool = False, progress: bool = True, **fit_options) -> Trained:
    """One model from ``spec`` (``spec.model``, ``spec.members`` from ``spec.seed``, ``spec.train``):
    trained (an untrained one, ``models.UNTRAINED``, is built), scored on the test windows beside
    hold-last-state, its ensemble spread calibrated on validation, saved. ``prepared``: the run's
    data (default ``prepare(spec)``); ``config``: the model's config (default ``model_setup``'s),
    then ``configure(config)``; ``prior_dir``: where a hybrid's prior is (default ``workdir``/prior).

    Layout of ``workdir``: model/ (``quadtcn.load``), checkpoints/ with run.json (``resume``
    continues there), evaluation.json (the entry with hold's errors and the ratio to them)."""
    from . import ensemble, models, tcn

    prepared = prepared or prepare(spec)
    workdir = Path(workdir)
    if spec.model in models.UNTRAINED:
        return _evaluate_untrained(spec, prepared, workdir)
    vehicle = None
    if config is None:
        config, vehicle = model_setup(spec, prepared, prior_dir=prior_dir or workdir / "prior",
                                      reuse_prior=resume or prior_dir is not None, resume=resume, progress=progress)
    config = configure(config) if configure else config
    physics = getattr(config, "physics", None)
    vehicle = physics.vehicle if physics is not None else vehicle
    model = models.build(spec.model, config)
    extra = {"source": prepared.dataset.source if prepared.dataset else None,
             "groups": windowing.groups_listing(prepared.groups), "vehicle": vehicles.to_dict(vehicle or prepared.vehicle)}
    data = _fit_data(prepared)
    result, scale = fit_and_save(model, None, data, spec.train, seed=spec.seed, members=spec.members,
                                 model_dir=workdir / MODEL_DIR, checkpoint_dir=workdir,
                                 split=prepared.split, extra=extra, resume=resume, progress=progress, **fit_options)
    predict = functools.partial(ensemble.member_predictions, model, result.variables)
    entry, scored = _scored_entry(predict, prepared, spread_scale=scale)
    entry = {"params": tcn.tree_size(result.variables["params"]) // spec.members,
             "train_seconds": float(result.train_seconds),
             "train_steps": int(result.history[-1]["step"]) if result.history else 0,
             "batch_size": spec.train.batch_size, "members": spec.members, "best_epoch": list(result.best_epoch),
             "initial_val_loss": result.initial_val_loss, "best_val_loss": _best_val(result), **entry}
    hold = _write_evaluation(workdir, entry, prepared)
    return Trained(entry, scored, hold, model, result.variables, vehicle, result, result.notes)


def _evaluate_untrained(spec: RunSpec, prepared: Prepared, workdir: Path) -> Trained:
    """hold-last-state or the nominal physics (``models.untrained``) scored as ``train_and_evaluate`` does."""
    import jax
    import numpy as np

    from . import models

    given = prepared.vehicle
    vehicle = vehicle_for(spec.model, given, prepared.identified.vehicle if prepared.identified else given)
    model, variables = models.untrained(spec.model, windowing.gather(prepared.test, np.arange(1)), dt_s=prepared.dt,
                                        vehicle=vehicle, norm=prepared.norm, seed=spec.seed)
    predict = functools.partial(jax.jit(model.predict), variables)  # variables an argument, not constants
    entry, scored = _scored_entry(predict, prepared)
    entry = {"params": 0, "train_seconds": 0.0, "train_steps": 0, **entry}
    hold = _write_evaluation(workdir, entry, prepared)
    return Trained(entry, scored, hold, model, variables, vehicle, None)


def _fit_data(prepared: Prepared) -> "train.FitData":
    from . import train

    return train.FitData(prepared.train, prepared.val, prepared.norm)


def _scored_entry(predict, prepared: Prepared, *, spread_scale=None):
    """(errors on the test windows with "eval_seconds", ``evaluate.Scored``)."""
    import time

    from .evaluate import score

    start = time.perf_counter()
    scored = score(predict, prepared.test, spread_scale=spread_scale, batch_size=eval_batch_size(prepared))
    return {"eval_seconds": time.perf_counter() - start, **scored.entry}, scored


def _write_evaluation(workdir: Path, entry: dict, prepared: Prepared) -> dict:
    """Write evaluation.json (``entry`` beside hold-last-state on the same test windows); returns hold's entry."""
    from .evaluate import hold_entry, ratio_to

    hold = hold_entry(prepared.test)
    workdir.mkdir(parents=True, exist_ok=True)
    fileio.write_json(workdir / EVALUATION_FILE, {**entry, "n_windows": len(prepared.test), "hold": hold,
                                                  "ratio_to_hold": ratio_to(entry, hold, dt=prepared.dt)})
    return hold


def eval_batch_size(prepared: Prepared, most: int = 512) -> int:
    """Windows per prediction batch: ``most``, or fewer when the test and val windows are fewer (each
    call pads its last batch to this size, so one compiled shape serves both)."""
    return max(1, min(most, max(len(prepared.test), len(prepared.val))))


def _best_val(result) -> list[float] | None:
    """Each member's validation error of its kept variables: the lowest it scored, from before the
    first step on (None: no validation)."""
    import numpy as np

    if result.initial_val_loss is None:
        return None
    scores = [result.initial_val_loss] + [h["val_loss_members"] for h in result.history if h["val_loss_members"]]
    return np.min(np.asarray(scores, np.float64), axis=0).tolist()


def check_vehicle_matches(predictor, vehicle, where) -> None:
    """DataError unless a saved model was made for commands like ``vehicle``'s (unit and range)."""
    saved = predictor.vehicle
    if saved is None:
        raise DataError(f"{where}: the model records no vehicle, so it cannot be checked against {vehicle.name}")
    known = saved.command_unit != "unknown" and vehicle.command_unit != "unknown"
    if known and (saved.command_unit, saved.command_range) != (vehicle.command_unit, vehicle.command_range):
        raise DataError(f"{where}: the model was made for {saved.name} ({saved.command_unit} {saved.command_range}), "
                        f"not {vehicle.name} ({vehicle.command_unit} {vehicle.command_range})")


class SavedModelWindows(NamedTuple):
    """A saved model with the windows of a dataset to run it on (``saved_model_windows``)."""

    predictor: object  # predictor.Predictor
    dataset: Dataset
    flights: list[Flight]
    windows: windowing.Windows
    notes: tuple[str, ...]  # flights left out for being shorter than one window


def saved_model_windows(model_dir, *, data: str | None = None, test_only: bool = False, read=None,
                        stride: int = recipes.DEFAULT.test_stride, vehicle=None) -> SavedModelWindows:
    """The saved model in ``model_dir``, the dataset read with ``read`` (``readers.ReadOptions``; rate:
    the model's unless given), its recorded test flights with ``test_only``, and its windows of the
    model's P and F every ``stride`` steps; ``vehicle`` is refused unless made for the model's commands."""
    from . import saving

    predictor = saving.load(model_dir)
    meta = predictor.metadata
    if vehicle:
        check_vehicle_matches(predictor, vehicles.resolve(vehicle), model_dir)
    read = read or readers.ReadOptions()
    if read.rate_hz is None and meta.get("dt"):  # a log at another rate is resampled to the model's
        read = dataclasses.replace(read, rate_hz=1.0 / meta["dt"])
    dataset = load_dataset(data, read=read)
    if abs(dataset.dt - meta.get("dt", dataset.dt)) > 0.01 * dataset.dt:
        raise DataError(f"{dataset.source}: sample interval {dataset.dt:g} s, but the model was trained at {meta['dt']:g} s")
    spec = windowing.WindowSpec(meta["past_steps"], meta["future_steps"], stride=stride)
    flights = dataset.flights
    if test_only:
        wanted = set((meta.get("split") or {}).get("test", []))
        flights = [f for f in flights if f.name in wanted]
        if not flights:
            raise DataError(f"{dataset.source}: none of the model's test flights {sorted(wanted)} are in this dataset")
    flights, notes = window_flights(flights, spec, dataset.source)
    return SavedModelWindows(predictor, dataset, flights, windowing.make_windows(flights, spec), notes)


class Evaluation(NamedTuple):
    """A saved model's errors on a dataset: ``record`` is results.json's model entry plus what it was
    measured on (model, source, flights, windows, P, F); ``table`` its markdown MSE table."""

    record: dict
    table: str
    notes: tuple[str, ...]


def evaluate_model(model_dir, *, data: str | None = None, test_only: bool = False, read=None,
                   stride: int = recipes.DEFAULT.test_stride, vehicle=None, json_path=None,
                   progress: bool = True) -> Evaluation:
    """The MSE per horizon step of the saved model in ``model_dir`` on ``data`` (``saved_model_windows``)
    beside hold-last-state's on the same windows and their ratio ("hold", "ratio_to_hold"); with
    ``json_path`` the record is also written there as JSON."""
    from .evaluate import beside_hold, hold_entry, ratio_to, score

    saved = saved_model_windows(model_dir, data=data, test_only=test_only, read=read, stride=stride, vehicle=vehicle)
    test, dt = saved.windows, saved.dataset.dt
    entry = score(saved.predictor.predict_members, test, spread_scale=saved.predictor.spread_scale,
                  progress=progress).entry
    hold = hold_entry(test)
    name = saved.predictor.metadata.get("model_name", "model")
    record = {"model_dir": str(model_dir), "model": name, "source": saved.dataset.source, "dt": dt,
              "flights": [f.name for f in saved.flights], "n_windows": len(test), "stride": stride,
              "past_steps": test.spec.past_steps, "future_steps": test.spec.future_steps, **entry,
              "hold": hold, "ratio_to_hold": ratio_to(entry, hold, dt=dt)}
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        fileio.write_json(json_path, record)
    return Evaluation(record, beside_hold(name, entry, hold, dt=dt), saved.notes)


class Predictions(NamedTuple):
    """What ``write_predictions`` wrote: the npz, its windows, F, flights and their source."""

    path: Path
    n_windows: int
    future_steps: int
    n_flights: int
    source: str
    notes: tuple[str, ...]


def write_predictions(model_dir, out, *, data: str | None = None, test_only: bool = False, read=None,
                      stride: int = recipes.DEFAULT.test_stride, progress: bool = True) -> Predictions:
    """The saved model's predictions for every window of ``data`` (``saved_model_windows``), to the npz ``out``.

    Arrays per window n: flight name, t0_row (row of the last past sample in its flight) and t0
    (its time, s); pred, target [N, F, 6] in ``TARGET_COLUMNS`` order, step k at row t0_row + 1 + k;
    spread (member std) for ensembles; plus columns and dt.
    """
    import numpy as np

    from .evaluate import score

    saved = saved_model_windows(model_dir, data=data, test_only=test_only, read=read, stride=stride)
    test = saved.windows
    _, pred, std, target = score(saved.predictor.predict_members, test, spread_scale=saved.predictor.spread_scale,
                                 progress=progress)
    arrays = {
        "flight": np.asarray(test.flight_names(np.arange(len(test)))),
        "t0_row": (test.starts - test.offsets[test.flight_ids]).astype(np.int64),  # a row of its own flight
        "t0": np.concatenate([f.t for f in saved.flights])[test.starts],  # windows index the flights back to back
        "pred": pred.astype(np.float32),
        "target": target.astype(np.float32),
        "columns": np.asarray(TARGET_COLUMNS),
        "dt": np.float64(saved.dataset.dt),
    }
    if std is not None:
        arrays["spread"] = std.astype(np.float32)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fileio.atomic_write(out, lambda handle: np.savez_compressed(handle, **arrays))
    return Predictions(out, len(test), test.spec.future_steps, len(saved.flights), saved.dataset.source, saved.notes)
