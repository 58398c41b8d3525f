"""Dataset to trained model and back: what ``quadtcn train`` / ``quadtcn evaluate`` and the experiments share."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import NamedTuple

from . import io, readers, sim, vehicles, windows
from .errors import DataError
from .flight import TARGET_COLUMNS, Flight, check_same_rate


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
                 skip_bad: bool = False, column_map=None) -> Dataset:
    """Read ``path`` (any format the readers accept; ``column_map``: a map file or ``ColumnMap`` for
    CSV logs) or, if None, the built-in synthetic flights."""
    if path:
        result = readers.load_flights(path, skip_bad=skip_bad, column_map=column_map)
        return Dataset(result.flights, None, result.source, result.dt, list(result.skipped),
                       notes=tuple(result.notes), origin=dict(result.origin))
    config = sim_config or sim.SimConfig(seed=seed)
    result = sim.builtin_flights(config)
    source = f"builtin:sim(n_flights={config.n_flights}, seconds={config.seconds}, seed={config.seed})"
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


def identify_run(args) -> dict:
    """``quadtcn identify``: both stages on the training flights, the vehicle written to ``args.out``.

    Returns {"vehicle", "fit" (stage 1), "errors" {stage: {quantity: (step-1 MSE, hold's, last-step
    MSE, hold's)}} on the test windows, "future_steps", "notes"}.
    """
    from . import identify, train

    start = vehicles.resolve(args.vehicle)
    dataset = load_dataset(args.data, seed=args.seed, column_map=args.column_map)
    spec = windows.WindowSpec(windows.parse_steps(args.past, dataset.dt), windows.parse_steps(args.future, dataset.dt))
    data = prepare(dataset, spec, seed=args.seed, train_stride=5, eval_stride=10, split_by=args.split_by)
    fit = identify_vehicle(dataset, data.split, start)
    stages = {"least squares": fit.vehicle}
    vehicle = fit.vehicle
    if args.steps > 0:
        vehicle, _ = identify.refine(fit.vehicle, train.FitData(data.train, data.val, data.norm), dt=dataset.dt,
                                     steps=args.steps, seed=args.seed)
        stages["gradient fit"] = vehicle
    vehicles.write_vehicle(vehicle, args.out)
    errors = {stage: vehicle_errors(v, data.test, data.norm) for stage, v in stages.items()}
    return {"vehicle": vehicle, "fit": fit, "errors": errors, "future_steps": spec.future_steps,
            "notes": [*dataset.notes, *data.notes]}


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
        preds[name], target, _ = predict_windows(jax.jit(lambda b, m=model, v=variables: m.predict(v, b)), test)
    for label, cols in (("body rate", slice(0, 3)), ("velocity", slice(3, 6))):
        mse = {n: ((p[..., cols] - target[..., cols]) ** 2).mean(axis=(0, 2)) for n, p in preds.items()}
        out[label] = (float(mse["physics"][0]), float(mse["hold"][0]), float(mse["physics"][-1]), float(mse["hold"][-1]))
    return out


def identify_vehicle(dataset: Dataset, split: windows.Split, given) -> "identify.Fit":
    """Stage 1 of identification (``identify.least_squares``) on the training flights of ``split``,
    starting from ``given`` (a Vehicle, preset name or TOML path)."""
    from . import identify, vehicles

    by_name = {f.name: f for f in dataset.flights}
    return identify.least_squares([by_name[n] for n in split.train], vehicles.resolve(given), dataset.dt)


def vehicle_for(model_name: str, given, fitted):
    """The vehicle a model integrates: nominal ``physics`` the given one (a ``generic`` start, which is
    no vehicle, its least-squares fit); ``physics_sysid`` starts its gradient fit from the fit, and the
    hybrids and LSTM-Hybrid learn residuals around it; the others integrate none (None)."""
    if model_name == "physics":
        return fitted if given.command_unit == "unknown" else given
    if model_name in ("physics_sysid", "motor_hybrid", "accel_error_hybrid", "combined_hybrid", "lstm_hybrid"):
        return fitted
    return None


def prepare(dataset: Dataset, spec: windows.WindowSpec, *, seed: int = 0, test_names=None,
            train_stride: int = 1, eval_stride: int = 1, max_train_windows: int | None = None,
            groups=None, split_by: str | None = None) -> Prepared:
    """Split by whole groups of flights, window each part, fit normalisation on train.

    Flights shorter than one window (P + F) are left out with a note. ``groups`` (flight -> group)
    defaults to ``windows.group_flights`` over the dataset's origins with ``split_by``: segments of
    one log, and with e.g. ``split_by='_rep[0-9]+'`` every repetition of a trajectory, stay together.
    Raises DataError naming the usable and left-out flights when they cannot fill train, val and test.
    """
    short = [f for f in dataset.flights if len(f) < spec.window_steps]
    notes = tuple(f"{f.name}: left out, {len(f)} samples is shorter than one window ({spec.window_steps})"
                  for f in short)
    flights = [f for f in dataset.flights if len(f) >= spec.window_steps]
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
        raise DataError(f"{dataset.source}: {error}: {len(set(groups.values()))} group(s) of {len(names)} usable "
                        f"flight(s) ({', '.join(names) or 'none'}) cannot fill train, val and test{left_out}") from None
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
    return Prepared(spec, split, train, part(split.val, eval_stride), part(split.test, eval_stride), truth_test, norm,
                    groups, notes)


def train_command(args) -> int:
    """``quadtcn train``: fit one model on a dataset and save it to ``args.out``."""
    from . import distributed, models, saving, train

    info = distributed.initialize_from_env_or_args(args.coordinator, args.num_processes, args.process_id)
    given = vehicles.resolve(args.vehicle or default_vehicle(args.data))  # a bad file fails before any work
    dataset = load_dataset(args.data, seed=args.seed, skip_bad=args.skip_bad, column_map=args.column_map)
    for name, reason in dataset.skipped:
        print(f"skipped {name}: {reason}")
    spec = windows.WindowSpec(windows.parse_steps(args.past, dataset.dt), windows.parse_steps(args.future, dataset.dt))
    data = prepare(dataset, spec, seed=args.seed, train_stride=args.stride, eval_stride=max(args.stride, 10),
                   split_by=args.split_by)
    for note in (*dataset.notes, *data.notes):
        print(f"note: {note}")
    vehicle = model_vehicle(args.model, given, dataset, data.split)
    config = models.default_config(args.model, size=args.size, dt_s=dataset.dt, vehicle=vehicle)
    train_config = train.TrainConfig(epochs=args.epochs, batch_size=args.batch_size, learning_rate=args.learning_rate,
                                     schedule="cosine", seed=args.seed)
    out = Path(args.out)
    result = train.fit(args.model, config, train.FitData(data.train, data.val, data.norm), train_config,
                       [args.seed * 1000 + i for i in range(args.seeds)], out_dir=out / "checkpoints", resume=args.resume,
                       progress=info.process_id == 0 and not args.no_progress, data_parallel=args.data_parallel, shard=args.shard)
    saving.save(out / "model", result, split=data.split.to_dict(), overwrite=True,
                extra={"source": dataset.source, "groups": windows.groups_listing(data.groups),
                       "vehicle": vehicles.to_dict(vehicle or given)})
    if info.process_id != 0:
        return 0
    print(f"trained {args.model} on {len(data.train)} windows in {result.train_seconds:.0f} s; saved to {out / 'model'}")
    print(f"load it with: quadtcn.load({str(out / 'model')!r})")
    return 0


def check_vehicle_matches(predictor, vehicle, where) -> None:
    """DataError unless a saved model was made for commands like ``vehicle``'s (unit and range)."""
    from .errors import DataError

    saved = predictor.vehicle
    if saved is None:
        raise DataError(f"{where}: the model records no vehicle, so it cannot be checked against {vehicle.name}")
    known = saved.command_unit != "unknown" and vehicle.command_unit != "unknown"
    if known and (saved.command_unit, saved.command_range) != (vehicle.command_unit, vehicle.command_range):
        raise DataError(f"{where}: the model was made for {saved.name} ({saved.command_unit} {saved.command_range}), "
                        f"not {vehicle.name} ({vehicle.command_unit} {vehicle.command_range})")


def _saved_model_windows(args):
    """(predictor, dataset, flights, windows) for ``quadtcn evaluate`` / ``predict``: the saved
    model, the dataset at its sample rate, its test flights with --test-only, windows every --stride."""
    from . import saving

    predictor = saving.load(args.model_dir)
    meta = predictor.metadata
    if getattr(args, "vehicle", None):
        check_vehicle_matches(predictor, vehicles.resolve(args.vehicle), args.model_dir)
    dataset = load_dataset(args.data, column_map=args.column_map)
    if abs(dataset.dt - meta.get("dt", dataset.dt)) > 0.01 * dataset.dt:
        raise DataError(f"{dataset.source}: sample interval {dataset.dt:g} s, but the model was trained at {meta['dt']:g} s")
    spec = windows.WindowSpec(meta["past_steps"], meta["future_steps"], stride=args.stride)
    flights = dataset.flights
    if args.test_only:
        wanted = set((meta.get("split") or {}).get("test", []))
        flights = [f for f in flights if f.name in wanted]
        if not flights:
            raise DataError(f"{dataset.source}: none of the model's test flights {sorted(wanted)} are in this dataset")
    return predictor, dataset, flights, windows.make_windows(flights, spec)


def _predict_all(predictor, test):
    from .evaluate import predict_windows

    return predict_windows(predictor.predict_with_spread if predictor.members > 1 else predictor.predict, test)


def evaluate_command(args) -> int:
    """``quadtcn evaluate``: a saved model's MSE table on a dataset (its test flights with --test-only)."""
    from . import metrics
    from .evaluate import summarize
    from .train import write_json_atomic

    predictor, dataset, flights, test = _saved_model_windows(args)
    entry = summarize(*_predict_all(predictor, test))
    name = predictor.metadata.get("model_name", "model")
    print(metrics.markdown_table({name: entry}, dt=dataset.dt, extra_columns=()))
    print(f"{len(test)} windows from {len(flights)} flights of {dataset.source}")
    if args.json:
        record = {"model_dir": str(args.model_dir), "model": name, "source": dataset.source, "dt": dataset.dt,
                  "flights": [f.name for f in flights], "n_windows": len(test), "stride": args.stride,
                  "past_steps": test.spec.past_steps, "future_steps": test.spec.future_steps, **entry}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(Path(args.json), record)
        print(f"wrote {args.json}")
    return 0


def predict_command(args) -> int:
    """``quadtcn predict``: a saved model's predictions for every window of a dataset, to an npz.

    Arrays per window n: flight name, t0_row (row of the last past sample in its flight) and t0
    (its time, s); pred, target [N, F, 6] in ``TARGET_COLUMNS`` order, step k at row t0_row + 1 + k;
    spread (member std) for ensembles; plus columns and dt.
    """
    import numpy as np

    predictor, dataset, flights, test = _saved_model_windows(args)
    pred, target, std = _predict_all(predictor, test)
    arrays = {
        "flight": np.asarray(test.flight_names(np.arange(len(test)))),
        "t0_row": (test.starts - test.offsets[test.flight_ids]).astype(np.int64),  # a row of its own flight
        "t0": np.concatenate([f.t for f in flights])[test.starts],  # windows index the flights back to back
        "pred": pred.astype(np.float32),
        "target": target.astype(np.float32),
        "columns": np.asarray(TARGET_COLUMNS),
        "dt": np.float64(dataset.dt),
    }
    if std is not None:
        arrays["spread"] = std.astype(np.float32)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    io.atomic_write(out, lambda handle: np.savez_compressed(handle, **arrays))
    print(f"wrote {len(test)} windows x {test.spec.future_steps} steps from {len(flights)} flights of "
          f"{dataset.source} to {out}")
    return 0
