"""One run, from where its flights are to the windows it trains and is scored on.

A ``RunSpec`` says everything a run is made of: the data and how to read it, the split, the
window, the vehicle, the model and its training. ``prepare(spec)`` is the one path from a spec to
data (load, leave out short flights, split by whole groups, window, normalise on train, identify
the vehicle on the training flights); ``quadtcn train``, ``identify``, the experiments and the
library all go through it. Recipes make specs (``RunSpec.from_recipe``).

    spec = RunSpec.from_recipe("quick", data="my_logs/", model="end2end_tcn")
    prepared = prepare(spec)          # Prepared: train / val / test windows, norm, the vehicle fit
"""

from __future__ import annotations

import ast
import dataclasses
from typing import TYPE_CHECKING, NamedTuple, Sequence

from . import recipes, sim, vehicles
from .data import readers, windowing
from .errors import ConfigError, DataError
from .fitting import TrainConfig
from .data.flight import Flight, check_same_rate

if TYPE_CHECKING:  # imported where used: reading a CSV never loads the optimiser
    from . import identify


@dataclasses.dataclass(frozen=True)
class SplitSpec:
    """How flights become train / val / test windows."""

    seed: int = 0  # of the split, and of the built-in flights
    test_names: tuple[str, ...] | None = None  # flights or groups held out as test (None: ~10 % by seed)
    split_by: str | None = None  # regex: flights equal once its first match is removed are one group
    train_stride: int = 1  # steps between training window starts
    eval_stride: int = 10  # steps between validation and test window starts
    max_train_windows: int | None = None  # thinned evenly to at most this many (``windowing.subsample``)
    max_val_windows: int | None = None  # the test windows are never thinned
    # With fewer than ``tails_below`` groups, the last ``tail_fraction`` of every training flight
    # is held back for validation as well (flight "<name>:tail"): one validation flight cannot tell
    # a model's real gain from luck, a validation window from every training flight can
    # (``TrainConfig.select``). 0 turns it off.
    tails_below: int = 10
    tail_fraction: float = 0.2

    def __post_init__(self):
        if not 0.0 <= self.tail_fraction < 1.0 or self.tails_below < 0:
            raise ConfigError(f"SplitSpec: tail_fraction must be in [0, 1) and tails_below >= 0, got "
                              f"{self.tail_fraction}, {self.tails_below}")


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """Everything a run is made of. ``data`` None: the built-in simulated flights (``sim``, by default
    ``SimConfig(seed=split.seed)``); ``vehicle`` None: ``default_vehicle(data)``; ``past`` / ``future``
    in steps, or seconds with an s suffix; ``seed`` is the initialisation's and the training order's
    (members use seed * 1000 + i)."""

    data: str | None = None
    read: readers.ReadOptions = readers.ReadOptions()
    skip_bad: bool = False
    sim: sim.SimConfig | None = None
    split: SplitSpec = SplitSpec()
    past: str | int = recipes.PAST
    future: str | int = recipes.FUTURE
    vehicle: object = None  # a preset name, vehicle TOML path or vehicles.Vehicle
    identify: bool = True  # the least-squares fit of the vehicle on the training flights
    model: str | None = None
    size: str | None = None  # a named size (quadtcn.models.SIZES)
    train: TrainConfig = TrainConfig()
    members: int = 1
    seed: int = 0

    @classmethod
    def from_recipe(cls, recipe: "str | recipes.Recipe", *, split: SplitSpec | None = None, seed: int = 0,
                    train: dict | None = None, **changes) -> "RunSpec":
        """The spec of a recipe (its strides, window caps, built-in flights, size and training), with
        ``split`` in place of the recipe's, ``train`` TrainConfig fields and other fields changed."""
        recipe = recipes.recipe(recipe) if isinstance(recipe, str) else recipe
        split = split or SplitSpec()
        split = dataclasses.replace(split, train_stride=recipe.train_stride, eval_stride=recipe.test_stride,
                                    max_train_windows=recipe.max_train_windows, max_val_windows=recipe.max_val_windows)
        built_in = sim.SimConfig(n_flights=recipe.sim_flights, seconds=recipe.sim_seconds, seed=split.seed)
        fields = dict(sim=built_in, split=split, past=recipe.past, future=recipe.future, size=recipe.end2end_size,
                      train=TrainConfig.from_recipe(recipe, seed=seed, **(train or {})), seed=seed)
        return cls(**{**fields, **changes})

    def given_vehicle(self) -> vehicles.Vehicle:
        """The vehicle named (``default_vehicle`` when none is); a bad file fails here, before any work."""
        return vehicles.resolve(self.vehicle or default_vehicle(self.data))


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
    """A split dataset cut into windows, with train-only normalisation statistics and, from
    ``prepare``, the dataset, the vehicle given and its least-squares fit on the training flights."""

    window: windowing.WindowSpec
    split: windowing.Split
    train: windowing.Windows
    val: windowing.Windows
    test: windowing.Windows
    truth_test: windowing.Windows | None
    norm: dict
    groups: dict[str, str] | None = None  # flight name -> group (whole groups are held out)
    notes: tuple[str, ...] = ()  # flights left out for being shorter than one window
    dataset: Dataset | None = None
    vehicle: vehicles.Vehicle | None = None  # the vehicle given (nominal physics integrates it)
    identified: "identify.Identified | None" = None  # its least-squares fit on the training flights

    @property
    def dt(self) -> float:
        return self.train.dt


def prepare(spec: RunSpec) -> Prepared:
    """The run's data: ``load_dataset``, ``split_windows`` and, with ``spec.identify``, the
    least-squares fit of the vehicle on the training flights."""
    given = spec.given_vehicle()
    dataset = load_dataset(spec.data, sim_config=spec.sim or sim.SimConfig(seed=spec.split.seed),
                           skip_bad=spec.skip_bad, read=spec.read)
    prepared = split_windows(dataset, window_spec(spec.past, spec.future, dataset.dt), spec.split)
    identified = identify_vehicle(prepared.dataset, prepared.split, given) if spec.identify else None
    return prepared._replace(vehicle=given, identified=identified, notes=(*dataset.notes, *prepared.notes))


def load_dataset(path: str | None, *, sim_config: sim.SimConfig | None = None, skip_bad: bool = False,
                 read: readers.ReadOptions | None = None) -> Dataset:
    """Read ``path`` (any format the readers accept, with ``read``: column map, rate, stream map)
    or, if None, the built-in synthetic flights of ``sim_config``."""
    if path:
        result = readers.load_flights(path, skip_bad=skip_bad, **(read or readers.ReadOptions()).keywords())
        return Dataset(result.flights, None, result.source, result.dt, list(result.skipped),
                       notes=tuple(result.notes), origin=dict(result.origin))
    config = sim_config or sim.SimConfig()
    result = sim.builtin_flights(config)
    excitation = f", command_excitation={config.command_excitation}" if config.command_excitation else ""
    plant_class = f", vehicle={config.vehicle}" if config.vehicle != "pelican" else ""
    source = (f"builtin:sim(n_flights={config.n_flights}, seconds={config.seconds}, seed={config.seed}"
              f"{plant_class}{excitation})")
    plant = {f.name: result.plant.flight(i) for i, f in enumerate(result.truth)}
    return Dataset(result.flights, result.truth, source, check_same_rate(result.flights), [], plant)


def split_windows(dataset: Dataset, window: windowing.WindowSpec, split: SplitSpec = SplitSpec(), *,
                  groups=None) -> Prepared:
    """Split by whole groups of flights, window each part, fit normalisation on train.

    Flights shorter than one window (P + F) are left out with a note (``window_flights``).
    ``groups`` (flight -> group) defaults to ``windowing.group_flights`` over the dataset's origins
    with ``split.split_by``: segments of one log, and with e.g. ``split_by='_rep[0-9]+'`` every
    repetition of a trajectory, stay together. Raises DataError naming the usable and left-out
    flights when they cannot fill train, val and test.
    """
    flights, notes = window_flights(dataset.flights, window, dataset.source)
    names = [f.name for f in flights]
    if groups is None:
        groups = windowing.group_flights(names, dataset.origin, split.split_by)
    groups = {n: groups.get(n, n) for n in names}
    parts = _split(names, groups, split, window, dataset.source, notes)
    if len(set(groups.values())) < split.tails_below:
        flights, parts = hold_back_tails(flights, parts, split.tail_fraction, window)
        groups = {**groups, **{n: groups[n.rsplit(TAIL, 1)[0]] for n in parts.val if n.endswith(TAIL)}}
        dataset = dataset._replace(flights=flights)
        held = sum(n.endswith(TAIL) for n in parts.val)
        notes = (*notes, f"validation: the last {split.tail_fraction:.0%} of {held} of the {len(parts.train)} training "
                         f"flights held back as well (fewer than {split.tails_below} groups)")
    by_name = {f.name: f for f in flights}

    def cut(names_, stride, source=by_name, most=None):
        cut_ = windowing.make_windows([source[n] for n in names_], dataclasses.replace(window, stride=stride))
        return windowing.subsample(cut_, max_windows=most) if most else cut_

    truth_test = None
    if dataset.truth is not None:
        truth_test = cut(parts.test, split.eval_stride, {f.name: f for f in dataset.truth})
    return Prepared(window, parts, cut(parts.train, split.train_stride, most=split.max_train_windows),
                    cut(parts.val, split.eval_stride, most=split.max_val_windows), cut(parts.test, split.eval_stride),
                    truth_test, windowing.fit_normalization([by_name[n] for n in parts.train]), groups, notes,
                    dataset=dataset)


TAIL = ":tail"


def hold_back_tails(flights: list[Flight], parts: windowing.Split, fraction: float,
                    window: windowing.WindowSpec) -> tuple[list[Flight], windowing.Split]:
    """(flights, split) with the last ``fraction`` of every training flight cut off as a validation
    flight named "<name>:tail"; a flight whose head or tail would be shorter than one window stays
    whole. The head keeps the flight's name, so identification and normalisation see only heads."""
    out, tails = [], []
    for f in flights:
        n_tail = int(round(fraction * len(f)))
        if f.name not in parts.train or min(n_tail, len(f) - n_tail) < window.window_steps:
            out.append(f)
            continue
        head, tail = (_rows(f, slice(None, -n_tail), f.name), _rows(f, slice(-n_tail, None), f.name + TAIL))
        out.append(head)
        tails.append(tail)
    split = dataclasses.replace(parts, val=parts.val + tuple(t.name for t in tails))
    return out + tails, split


def _rows(flight: Flight, rows: slice, name: str) -> Flight:
    """The samples ``rows`` of ``flight`` as a flight called ``name``."""
    arrays = {k: getattr(flight, k)[rows] for k in ("t", "euler", "pos", "body_rate", "vel", "u")}
    return dataclasses.replace(flight, name=name, **arrays)


def _split(names, groups, split: SplitSpec, window, source: str, notes) -> windowing.Split:
    """``windowing.split_flights``, or a DataError saying why these flights cannot fill train, val and test."""
    try:
        parts = windowing.split_flights(names, seed=split.seed, test_names=split.test_names, groups=groups)
        empty = [part for part in ("train", "val", "test") if not getattr(parts, part)]
        if empty:
            raise DataError(f"split: no {' or '.join(empty)} flights")
        return parts
    except DataError as error:
        left_out = f"; left out: {'; '.join(notes)}" if notes else ""
        raise DataError(f"{source}: {error}: {len(set(groups.values()))} group(s) of {len(names)} flight(s) "
                        f"at least one window ({window.window_steps} samples) long ({', '.join(names)}) cannot fill "
                        f"train, val and test{left_out}") from None


def window_spec(past, future, dt: float) -> windowing.WindowSpec:
    """The window of ``past`` and ``future`` (steps, or seconds with an s suffix) at sample interval ``dt`` (s)."""
    return windowing.WindowSpec(windowing.parse_steps(past, dt), windowing.parse_steps(future, dt))


def window_flights(flights: list[Flight], window: windowing.WindowSpec, source: str) -> tuple[list[Flight], tuple[str, ...]]:
    """(the flights at least one window of ``window`` long, a note for each shorter one); DataError
    naming every flight, its length and the window when none is long enough."""
    notes = tuple(f"{f.name}: left out, {len(f)} samples is shorter than one window "
                  f"({window.past_steps} past + {window.future_steps} future = {window.window_steps})"
                  for f in flights if len(f) < window.window_steps)
    kept = [f for f in flights if len(f) >= window.window_steps]
    if not kept:
        lengths = ", ".join(f"{f.name} ({len(f)})" for f in flights) or "none"
        raise DataError(f"{source}: no flight is one window long ({window.past_steps} past + {window.future_steps} "
                        f"future = {window.window_steps} samples); flights (samples): {lengths}")
    return kept, notes


def with_settings(spec, settings: Sequence[str] = (), *, flag: str = "--set"):
    """``spec`` (a RunSpec, or any frozen dataclass config) with each "PATH=VALUE" of ``settings`` set
    (``--set train.learning_rate=1e-3``, ``--set split.tail_fraction=0.1``, the closed loop's
    ``--mppi noise_std=0.05``): PATH names a field of ``spec`` or of a config inside it, VALUE a
    Python literal (a bare word is a string; "1,2" a tuple). ConfigError naming ``flag`` and the setting when the path
    or the value is wrong."""
    for setting in settings:
        path, sep, text = setting.partition("=")
        if not sep or not path.strip():
            raise ConfigError(f"{flag} {setting!r}: expected PATH=VALUE, e.g. train.learning_rate=1e-3")
        try:
            value = ast.literal_eval(text.strip())
        except (ValueError, SyntaxError):
            value = text.strip()
        spec = _set_field(spec, path.strip().split("."), value, f"{flag} {setting}")
    return spec


def _set_field(config, names: list[str], value, setting: str):
    """``config`` (a frozen dataclass) with the field at ``names`` replaced by ``value``."""
    fields = {f.name for f in dataclasses.fields(config)} if dataclasses.is_dataclass(config) else set()
    if names[0] not in fields:
        kind = type(config).__name__
        raise ConfigError(f"{setting}: {kind} has no field {names[0]!r}"
                          + (f" (fields: {', '.join(sorted(fields))})" if fields else f" ({kind} has no fields)"))
    current = getattr(config, names[0])
    if len(names) > 1:
        value = _set_field(current, names[1:], value, setting)
    elif isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    elif isinstance(current, tuple) and isinstance(value, list):
        value = tuple(value)
    try:
        return dataclasses.replace(config, **{names[0]: value})
    except TypeError as err:
        raise ConfigError(f"{setting}: {err}") from None


def default_vehicle(path: str | None) -> str:
    """The vehicle when none is named: the Pelican for the built-in (Pelican-like) flights, else
    ``generic``, identified from the training flights."""
    return "generic" if path else "pelican"


def identify_vehicle(dataset: Dataset, split: windowing.Split, given) -> "identify.Identified":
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
