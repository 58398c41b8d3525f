"""Dataset to trained model and back: what ``quadtcn train`` / ``evaluate`` / ``predict`` / ``identify``
and the experiments share. Functions take keyword arguments and return values (notes as strings);
the CLI prints them."""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from . import io, readers, recipes, sim, vehicles, windows
from .errors import DataError
from .flight import TARGET_COLUMNS, Flight, check_same_rate

if TYPE_CHECKING:  # imported where used: the CLI's light commands never load them
    from . import identify, train


class Dataset(NamedTuple):
    """Flights of one sample rate, with the simulator's noise-free truth and hidden states when built in."""

    flights: list[Flight]
    truth: list[Flight] | None
    source: str
    dt: float
    skipped: list[tuple[str, str]]
    plant: dict[str, sim.PlantTrace] | None = None  # built in: each flight's hidden plant states, by name
    notes: tuple[str, ...] = ()  # what the reader left out or cut (copies, idle rows, gaps ...)
    origin: dict[str, str] | None = None  # flight (segment) name -> the flight it came from


class Prepared(NamedTuple):
    """A split dataset cut into windows, with train-only normalisation statistics."""

    spec: windows.WindowSpec
    split: windows.Split
    train: windows.Windows
    val: windows.Windows
    test: windows.Windows
    truth_test: windows.Windows | None
    norm: dict
    groups: dict[str, str] | None = None  # flight name -> group (whole groups are held out)
    notes: tuple[str, ...] = ()  # flights left out for being shorter than one window


def load_dataset(path: str | None, *, seed: int = 0, sim_config: sim.SimConfig | None = None,
                 skip_bad: bool = False, read: readers.ReadOptions | None = None) -> Dataset:
    """Read ``path`` (any format the readers accept, with ``read``: column map, rate, stream map)
    or, if None, the built-in synthetic flights."""
    if path:
        result = readers.load_flights(path, skip_bad=skip_bad, **(read or readers.ReadOptions()).keywords())
        return Dataset(result.flights, None, result.source, result.dt, list(result.skipped),
                       notes=tuple(result.notes), origin=dict(result.origin))
    config = sim_config or sim.SimConfig(seed=seed)
    result = sim.builtin_flights(config)
    excitation = f", command_excitation={config.command_excitation}" if config.command_excitation else ""
    source = f"builtin:sim(n_flights={config.n_flights}, seconds={config.seconds}, seed={config.seed}{excitation})"
    plant = {f.name: result.plant.flight(i) for i, f in enumerate(result.truth)}
    return Dataset(result.flights, result.truth, source, check_same_rate(result.flights), [], plant)


def default_vehicle(path: str | None) -> str:
    """The vehicle when none is named: the Pelican for the built-in (Pelican-like) flights, else
    ``generic``, identified from the training flights."""
    return "generic" if path else "pelican"


def model_vehicle(model_name: str, given: vehicles.Vehicle, dataset: Dataset, split: windows.Split):
    """The vehicle ``model_name`` integrates (None for a model without physics), identifying from
    ``given`` on the training flights when it needs to."""
    needs_fit = model_name != "physics" or given.command_unit == "unknown"
    if vehicle_for(model_name, given, given) is None:
        return None
    fitted = identify_vehicle(dataset, split, given).vehicle if needs_fit else given
    return vehicle_for(model_name, given, fitted)


class Identification(NamedTuple):
    """What ``identify_run`` found: the vehicle written, the stage-1 fit, each stage's errors on the
    test windows {stage: {quantity: (step-1 MSE, hold's, last-step MSE, hold's)}}, F, and notes."""

    vehicle: vehicles.Vehicle
    fit: "identify.Fit"
    errors: dict[str, dict[str, tuple[float, float, float, float]]]
    future_steps: int
    notes: tuple[str, ...]


def identify_run(out, *, data: str | None = None, vehicle="generic", steps: int = 300, past: str = recipes.PAST,
                 future: str = recipes.FUTURE, seed: int = 0, split_by: str | None = None,
                 read: readers.ReadOptions | None = None, progress: bool = True) -> Identification:
    """Both identification stages on the training flights of ``data``, the vehicle written to ``out`` (TOML).

    ``vehicle``: the start (preset, TOML path or Vehicle); ``steps``: gradient steps of stage 2
    (0: least squares only); ``past`` / ``future``: the stage-2 windows (steps or seconds).
    """
    from . import identify, train

    start = vehicles.resolve(vehicle)
    dataset = load_dataset(data, seed=seed, read=read)
    spec = window_spec(past, future, dataset.dt)
    prepared = prepare(dataset, spec, seed=seed, train_stride=recipes.DEFAULT.train_stride,
                       eval_stride=recipes.DEFAULT.test_stride, split_by=split_by)
    fit = identify_vehicle(dataset, prepared.split, start)
    stages = {"least squares": fit.vehicle}
    found = fit.vehicle
    if steps > 0:
        found, _ = identify.refine(fit.vehicle, train.FitData(prepared.train, prepared.val, prepared.norm),
                                   dt=dataset.dt, steps=steps, seed=seed, progress=progress)
        stages["gradient fit"] = found
    vehicles.write_vehicle(found, out)
    errors = {stage: vehicle_errors(v, prepared.test, prepared.norm) for stage, v in stages.items()}
    return Identification(found, fit, errors, spec.future_steps, (*dataset.notes, *prepared.notes))


def vehicle_errors(vehicle, test: windows.Windows, norm: dict) -> dict[str, tuple[float, float, float, float]]:
    """{"body rate", "velocity": (physics step-1 MSE, hold's, last-step MSE, hold's)} on ``test``."""
    import jax
    import numpy as np

    from . import models
    from .evaluate import predict_windows

    out = {}
    preds = {}
    for name in ("physics", "hold"):
        model = models.build(name, models.default_config(name, dt_s=test.dt, vehicle=vehicle))
        variables = model.init(jax.random.PRNGKey(0), windows.gather(test, np.arange(1)), norm=norm)
        preds[name], target, _ = predict_windows(functools.partial(jax.jit(model.predict), variables), test)
    for label, cols in (("body rate", slice(0, 3)), ("velocity", slice(3, 6))):
        mse = {n: ((p[..., cols] - target[..., cols]) ** 2).mean(axis=(0, 2)) for n, p in preds.items()}
        out[label] = (float(mse["physics"][0]), float(mse["hold"][0]), float(mse["physics"][-1]), float(mse["hold"][-1]))
    return out


def identify_vehicle(dataset: Dataset, split: windows.Split, given) -> "identify.Fit":
    """Stage 1 of identification (``identify.least_squares``) on the training flights of ``split``,
    starting from ``given`` (a Vehicle, preset name or TOML path)."""
    from . import identify

    by_name = {f.name: f for f in dataset.flights}
    return identify.least_squares([by_name[n] for n in split.train], vehicles.resolve(given), dataset.dt)


# The models that learn a correction of a rigid body: they start as exactly the physics they correct.
HYBRIDS = ("motor_hybrid", "accel_error_hybrid", "combined_hybrid", "lstm_hybrid")


def vehicle_for(model_name: str, given, fitted):
    """The vehicle a model integrates: nominal ``physics`` the given one (a ``generic`` start, which is
    no vehicle, its least-squares fit); ``physics_sysid`` starts its gradient fit from the fit, and the
    hybrids and LSTM-Hybrid learn residuals around it; the others integrate none (None)."""
    if model_name == "physics":
        return fitted if given.command_unit == "unknown" else given
    if model_name == "physics_sysid" or model_name in HYBRIDS:
        return fitted
    return None


def prepare(dataset: Dataset, spec: windows.WindowSpec, *, seed: int = 0, test_names=None,
            train_stride: int = 1, eval_stride: int = 1, max_train_windows: int | None = None,
            max_val_windows: int | None = None, groups=None, split_by: str | None = None) -> Prepared:
    """Split by whole groups of flights, window each part, fit normalisation on train.

    ``max_train_windows`` / ``max_val_windows`` thin the training / validation windows evenly
    (``windows.subsample``); the test windows are never thinned.

    Flights shorter than one window (P + F) are left out with a note (``window_flights``: a DataError
    naming each flight's length when none is long enough). ``groups`` (flight -> group)
    defaults to ``windows.group_flights`` over the dataset's origins with ``split_by``: segments of
    one log, and with e.g. ``split_by='_rep[0-9]+'`` every repetition of a trajectory, stay together.
    Raises DataError naming the usable and left-out flights when they cannot fill train, val and test.
    """
    flights, notes = window_flights(dataset.flights, spec, dataset.source)
    names = [f.name for f in flights]
    if groups is None:
        groups = windows.group_flights(names, dataset.origin, split_by)
    groups = {n: groups.get(n, n) for n in names}
    try:
        split = windows.split_flights(names, seed=seed, test_names=test_names, groups=groups)
        empty = [part for part in ("train", "val", "test") if not getattr(split, part)]
        if empty:
            raise DataError(f"split: no {' or '.join(empty)} flights")
    except DataError as error:
        left_out = f"; left out: {'; '.join(notes)}" if notes else ""
        raise DataError(f"{dataset.source}: {error}: {len(set(groups.values()))} group(s) of {len(names)} flight(s) "
                        f"at least one window ({spec.window_steps} samples) long ({', '.join(names)}) cannot fill "
                        f"train, val and test{left_out}") from None
    by_name = {f.name: f for f in flights}

    def part(names_, stride, source=by_name):
        return windows.make_windows([source[n] for n in names_], dataclasses.replace(spec, stride=stride))

    train = part(split.train, train_stride)
    if max_train_windows:
        train = windows.subsample(train, max_windows=max_train_windows)
    truth_test = None
    if dataset.truth is not None:
        truth_test = part(split.test, eval_stride, {f.name: f for f in dataset.truth})
    norm = windows.fit_normalization([by_name[n] for n in split.train])
    val = part(split.val, eval_stride)
    if max_val_windows:
        val = windows.subsample(val, max_windows=max_val_windows)
    return Prepared(spec, split, train, val, part(split.test, eval_stride), truth_test, norm, groups, notes)


def window_spec(past, future, dt: float) -> windows.WindowSpec:
    """The window of ``past`` and ``future`` (steps, or seconds with an s suffix) at sample interval ``dt`` (s)."""
    return windows.WindowSpec(windows.parse_steps(past, dt), windows.parse_steps(future, dt))


def member_seeds(seed: int, members: int) -> list[int]:
    """The init seeds of an ensemble of ``members`` trained with ``seed``: seed * 1000 + i, so the
    members of seeds 0 and 1 never share one."""
    return [seed * 1000 + i for i in range(members)]


def fit_and_save(model, config, data: "train.FitData", train_config: "train.TrainConfig", *, seed: int,
                 members: int, model_dir, checkpoint_dir, split: windows.Split, extra: dict, resume: bool = False,
                 progress: bool = True, **fit_options) -> "train.FitResult":
    """Fit an ensemble of ``members`` (``member_seeds(seed, members)``) with checkpoints in
    ``checkpoint_dir`` and save it to ``model_dir`` with its split and ``extra``; returns the FitResult.

    ``model`` is a model name (built with ``config``) or a built Model (``config`` None);
    ``fit_options`` go to ``train.fit`` (data_parallel, shard).
    """
    from . import saving, train

    result = train.fit(model, config, data, train_config, member_seeds(seed, members), out_dir=checkpoint_dir,
                       resume=resume, progress=progress, **fit_options)
    saving.save(model_dir, result, split=split.to_dict(), overwrite=True, extra=extra)
    return result


class TrainingPlan(NamedTuple):
    """A model to train and its data (``plan_training``); ``skipped`` (name, reason) and ``notes`` say
    what the reader and the split left out."""

    model_name: str
    config: object  # the model config
    dataset: Dataset
    prepared: Prepared
    vehicle: vehicles.Vehicle  # the one recorded with the model: what it integrates, else the one given
    seed: int
    skipped: list[tuple[str, str]]
    notes: tuple[str, ...]


def plan_training(model_name: str, *, data: str | None = None, past=recipes.PAST, future=recipes.FUTURE,
                  size: str | None = None, train_stride: int = 1, eval_stride: int = 10,
                  max_train_windows: int | None = None, max_val_windows: int | None = None, seed: int = 0,
                  split_seed: int = 0, skip_bad: bool = False, read: readers.ReadOptions | None = None,
                  split_by: str | None = None, vehicle=None, prior_steps: int = 1000, progress: bool = False) -> TrainingPlan:
    """Load ``data`` (None: the built-in flights), split it with ``split_seed`` and window it; the
    config of ``model_name`` (``size``) integrating ``vehicle`` (preset, TOML path or None for
    ``default_vehicle``), identified on the training flights when the model needs it. A hybrid
    corrects ``physics_sysid`` trained ``prior_steps`` steps from that fit (``identify.refine``;
    0: the least-squares fit itself), so it starts as the best physics there is. ``seed`` is the
    initialisation's, recorded in the plan."""
    from . import identify, models, train

    given = vehicles.resolve(vehicle or default_vehicle(data))  # a bad file fails before any work
    dataset = load_dataset(data, seed=split_seed, skip_bad=skip_bad, read=read)
    prepared = prepare(dataset, window_spec(past, future, dataset.dt), seed=split_seed, train_stride=train_stride,
                       eval_stride=eval_stride, max_train_windows=max_train_windows, max_val_windows=max_val_windows,
                       split_by=split_by)
    fitted = model_vehicle(model_name, given, dataset, prepared.split)
    if model_name in HYBRIDS and prior_steps > 0:
        fit_data = train.FitData(prepared.train, prepared.val, prepared.norm)
        fitted, _ = identify.refine(fitted, fit_data, dt=dataset.dt, steps=prior_steps, seed=seed, progress=progress)
    config = models.default_config(model_name, size=size, dt_s=dataset.dt, vehicle=fitted)
    return TrainingPlan(model_name, config, dataset, prepared, fitted or given, seed, list(dataset.skipped),
                        (*dataset.notes, *prepared.notes))


def train_model(plan: TrainingPlan, train_config: "train.TrainConfig", out, *, members: int = 1,
                resume: bool = False, progress: bool = True, **fit_options) -> "train.FitResult":
    """Fit ``plan``'s model (``members`` seeds from the plan's seed) and save it to ``out``/model,
    checkpoints in ``out``/checkpoints; ``fit_options`` go to ``train.fit`` (data_parallel, shard)."""
    from . import train

    data = plan.prepared
    out = Path(out)
    extra = {"source": plan.dataset.source, "groups": windows.groups_listing(data.groups),
             "vehicle": vehicles.to_dict(plan.vehicle)}
    return fit_and_save(plan.model_name, plan.config, train.FitData(data.train, data.val, data.norm), train_config,
                        seed=plan.seed, members=members, model_dir=out / "model", checkpoint_dir=out / "checkpoints",
                        split=data.split, extra=extra, resume=resume, progress=progress, **fit_options)


def check_vehicle_matches(predictor, vehicle, where) -> None:
    """DataError unless a saved model was made for commands like ``vehicle``'s (unit and range)."""
    saved = predictor.vehicle
    if saved is None:
        raise DataError(f"{where}: the model records no vehicle, so it cannot be checked against {vehicle.name}")
    known = saved.command_unit != "unknown" and vehicle.command_unit != "unknown"
    if known and (saved.command_unit, saved.command_range) != (vehicle.command_unit, vehicle.command_range):
        raise DataError(f"{where}: the model was made for {saved.name} ({saved.command_unit} {saved.command_range}), "
                        f"not {vehicle.name} ({vehicle.command_unit} {vehicle.command_range})")


def window_flights(flights: list[Flight], spec: windows.WindowSpec, source: str) -> tuple[list[Flight], tuple[str, ...]]:
    """(the flights at least one window of ``spec`` long, a note for each shorter one); DataError
    naming every flight, its length and the window when none is long enough."""
    notes = tuple(f"{f.name}: left out, {len(f)} samples is shorter than one window "
                  f"({spec.past_steps} past + {spec.future_steps} future = {spec.window_steps})"
                  for f in flights if len(f) < spec.window_steps)
    kept = [f for f in flights if len(f) >= spec.window_steps]
    if not kept:
        lengths = ", ".join(f"{f.name} ({len(f)})" for f in flights) or "none"
        raise DataError(f"{source}: no flight is one window long ({spec.past_steps} past + {spec.future_steps} "
                        f"future = {spec.window_steps} samples); flights (samples): {lengths}")
    return kept, notes


class SavedModelWindows(NamedTuple):
    """A saved model with the windows of a dataset to run it on (``saved_model_windows``)."""

    predictor: object  # predictor.Predictor
    dataset: Dataset
    flights: list[Flight]
    windows: windows.Windows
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
    spec = windows.WindowSpec(meta["past_steps"], meta["future_steps"], stride=stride)
    flights = dataset.flights
    if test_only:
        wanted = set((meta.get("split") or {}).get("test", []))
        flights = [f for f in flights if f.name in wanted]
        if not flights:
            raise DataError(f"{dataset.source}: none of the model's test flights {sorted(wanted)} are in this dataset")
    flights, notes = window_flights(flights, spec, dataset.source)
    return SavedModelWindows(predictor, dataset, flights, windows.make_windows(flights, spec), notes)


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
    from .evaluate import beside_hold, hold_entry, predict_all, ratio_to, summarize

    saved = saved_model_windows(model_dir, data=data, test_only=test_only, read=read, stride=stride, vehicle=vehicle)
    test, dt = saved.windows, saved.dataset.dt
    entry, hold = summarize(*predict_all(saved.predictor, test, progress=progress)), hold_entry(saved.windows)
    name = saved.predictor.metadata.get("model_name", "model")
    record = {"model_dir": str(model_dir), "model": name, "source": saved.dataset.source, "dt": dt,
              "flights": [f.name for f in saved.flights], "n_windows": len(test), "stride": stride,
              "past_steps": test.spec.past_steps, "future_steps": test.spec.future_steps, **entry,
              "hold": hold, "ratio_to_hold": ratio_to(entry, hold, dt=dt)}
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        io.write_json(json_path, record)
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

    from .evaluate import predict_all

    saved = saved_model_windows(model_dir, data=data, test_only=test_only, read=read, stride=stride)
    test = saved.windows
    pred, target, std = predict_all(saved.predictor, test, progress=progress)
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
    io.atomic_write(out, lambda handle: np.savez_compressed(handle, **arrays))
    return Predictions(out, len(test), test.spec.future_steps, len(saved.flights), saved.dataset.source, saved.notes)
