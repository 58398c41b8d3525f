"""Reading and writing flight datasets.

``load_flights(path)`` picks the reader from what ``path`` is:
    folder      every ``*.csv`` (one flight per file), ``*.npz`` file and log in it, sorted by name;
                a byte- or content-identical copy of an earlier file is dropped (with a note)
    ``.csv``    quadtcn's own layout (header ``flight.COLUMNS``) or a log a column map describes:
                given (``column_map=``) or recognised from its header (``columns.recognise``:
                NanoBench); mapped logs are trimmed, cut and split into segments (``quadtcn.data.logs``)
    ``.npz``    one flight (keys = ``flight.COLUMNS``) or many flights written by ``write_npz``
                (keys ``"<name>/<column>"`` plus ``"__flights__"``, the names in order)
    ``.mat``    the WAVE Lab AscTec Pelican dataset (``formats.pelican``)
    a log       of timestamped streams (``formats``: PX4 ``.ulg``, DataFlash ``.bin``, ROS bags and
                ``.mcap``, Crazyflie micro-SD), resampled to one rate (``streams``)

``rate_hz`` resamples every flight to one rate; without it a uniformly sampled flight stays as it
is and one whose time steps jitter is resampled to its median rate.

Every problem raises ``DataError`` with one line naming the file (and row, column or field).
With ``skip_bad=True`` a bad flight or file is recorded in ``LoadResult.skipped`` instead.
"""

from __future__ import annotations

import dataclasses
import zipfile
from pathlib import Path
from typing import Iterator, NamedTuple

import numpy as np

from . import formats, logs, streams
from .formats import pelican
from ..fileio import atomic_write
from ..errors import DataError
from .flight import COLUMNS, COMMAND_COLUMNS, STATE_COLUMNS, Flight, check_same_rate, from_table
from .logs import Item as _Item, Note, attempt, one_line as _one_line

# Key listing the flight names, in order, in a many-flight npz written by ``write_npz``.
NPZ_NAMES_KEY = "__flights__"
# How many reasons the "no usable flights" message lists.
_REASONS_SHOWN = 8


class LoadResult(NamedTuple):
    """A loaded dataset.

    flights: the usable flights (segments of mapped logs), in file / dataset order.
    skipped: (file or flight name, reason) for each flight left out with ``skip_bad=True``.
    source: the path read, as given.
    dt: the common sample interval, s.
    notes: messages about data left out or cut (copies, idle rows, out-of-range rows, gaps, short segments).
    origin: flight name -> the flight (file stem or dataset name) it came from; a segment -> its log.
    """

    flights: list[Flight]
    skipped: list[tuple[str, str]]
    source: str
    dt: float
    notes: list[str] = []
    origin: dict[str, str] = {}


@dataclasses.dataclass(frozen=True)
class ReadOptions:
    """How files become flights, beyond what the files say themselves."""

    column_map: object = None  # a columns.ColumnMap or map TOML for CSV logs (default: recognise)
    rate_hz: float | None = None  # resample every flight to this rate (default: each log's own, see streams)
    topics: object = None  # a formats.streammap.StreamMap or TOML for logs of streams (default: the format's)
    partial: bool | None = None  # read a truncated or corrupted log up to where it stops (None: with skip_bad)

    def keywords(self) -> dict:
        """The options as ``load_flights`` keywords."""
        return {field.name: getattr(self, field.name) for field in dataclasses.fields(self)}


def load_flights(path, *, skip_bad: bool = False, min_samples: int = 0, column_map=None,
                 rate_hz: float | None = None, topics=None, partial: bool | None = None) -> LoadResult:
    """Read a dataset and validate every flight.

    Args:
        path: a folder (every ``*.csv``, ``*.npz`` and log in it), a ``.csv``, an ``.npz``, a Pelican
            ``.mat``, or a log of timestamped streams (``quadtcn.data.formats``: PX4 ULog, DataFlash,
            ROS 1 / 2 bags and MCAP, Crazyflie micro-SD).
        skip_bad: record bad flights in ``skipped`` instead of raising (a missing path or a
            dataset with no usable flight still raises); a truncated log gives what it holds up to
            where it stops.
        min_samples: the fewest samples a flight may have (the window length ``P + F``); a shorter
            segment of a log is dropped with a note, a shorter flight is an error.
        column_map, rate_hz, topics, partial: see ``ReadOptions``.
    Raises:
        DataError: one line naming the file and the problem (ConfigError for a bad column or stream map).
    """
    from .columns import as_column_map

    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such file or directory")
    if rate_hz is not None and not (np.isfinite(rate_hz) and rate_hz > 0):
        raise DataError(f"{path}: sample rate must be a positive number of Hz, got {rate_hz}")
    options = ReadOptions(as_column_map(column_map), rate_hz, topics, skip_bad if partial is None else partial)
    reader = logs.LogReader(options.column_map, min_samples, rate_hz)
    return _collect(_read_any(path, reader, options), str(path), skip_bad=skip_bad, min_samples=min_samples)


def read_pelican_mat(path, *, skip_bad: bool = False, min_samples: int = 0) -> LoadResult:
    """Read the WAVE Lab AscTec Pelican ``.mat`` file; flights are named ``flight_00`` ...

    Each flight uses the first ``len`` rows of Euler, Pos, pqr, Vel and Motors_CMD, all on the
    same row (the authors' one-step Vel offset is not reproduced); t = arange(N) * 0.01 s.
    """
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such file or directory")
    return _collect(pelican.read_mat(path), str(path), skip_bad=skip_bad, min_samples=min_samples)


def channel_ranges(flights: list[Flight]) -> dict[str, tuple[float, float]]:
    """(min, max) over all flights of every state and command column, keyed by column name."""
    if not flights:
        raise DataError("no flights to summarise")
    states = np.concatenate([f.states for f in flights])
    commands = np.concatenate([f.u for f in flights])
    table = np.concatenate([states, commands], axis=1)
    names = STATE_COLUMNS + COMMAND_COLUMNS
    return {name: (float(table[:, i].min()), float(table[:, i].max())) for i, name in enumerate(names)}


# ---------------------------------------------------------------- validation of a whole dataset


def _collect(items: Iterator[_Item], source: str, *, skip_bad: bool, min_samples: int) -> LoadResult:
    """Apply the per-flight checks shared by all readers and the dataset-level ones."""
    flights: list[Flight] = []
    skipped: list[tuple[str, str]] = []
    notes: list[str] = []
    origin: dict[str, str] = {}
    seen: dict[str, str] = {}
    for label, value, came_from in items:
        if isinstance(value, Note):
            notes.append(str(value))
            continue
        try:
            flight = _checked(label, value, flights, seen, min_samples)
        except DataError as error:
            if not skip_bad:
                raise
            skipped.append((label, str(error)))
            continue
        seen[flight.name] = label
        origin[flight.name] = came_from or flight.name
        flights.append(flight)
    if not flights:
        _raise_nothing_usable(source, skipped, notes)
    return LoadResult(flights=flights, skipped=skipped, source=source, dt=flights[0].dt, notes=notes, origin=origin)


def _raise_nothing_usable(source: str, skipped: list[tuple[str, str]], notes: list[str]) -> None:
    """One line naming the files and why nothing of them is left."""
    reasons = [reason for _, reason in skipped] + notes
    if len(skipped) == 1 and not notes:
        raise DataError(skipped[0][1])
    if skipped and not notes:
        raise DataError(f"{source}: no usable flights ({len(skipped)} skipped; first: {skipped[0][1]})")
    if reasons:
        more = f"; and {len(reasons) - _REASONS_SHOWN} more" if len(reasons) > _REASONS_SHOWN else ""
        raise DataError(f"{source}: no usable flights: {'; '.join(reasons[:_REASONS_SHOWN])}{more}")
    hint = " (expected *.csv or *.npz files)" if Path(source).is_dir() else ""
    raise DataError(f"{source}: no flights found{hint}")


def _checked(label: str, value, accepted: list[Flight], seen: dict[str, str], min_samples: int) -> Flight:
    """Return the flight or raise its DataError: reader error, length, name clash, sample rate."""
    if isinstance(value, DataError):
        raise value
    flight = value
    if len(flight) < min_samples:
        raise DataError(
            f"{label}: flight '{flight.name}' has {len(flight)} samples, needs at least {min_samples} "
            "(past + future window length)"
        )
    if flight.name in seen:
        raise DataError(f"{label}: flight name '{flight.name}' already used by {seen[flight.name]}")
    if accepted:
        try:
            check_same_rate([accepted[0], flight])
        except DataError as error:
            raise DataError(f"{label}: {error}") from None
    return flight


# ---------------------------------------------------------------- dispatch


def _read_any(path: Path, reader: logs.LogReader, options: ReadOptions) -> Iterator[_Item]:
    if path.is_dir() and formats.detect(path) is None:
        return _read_dir(path, reader, options)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return _at_rate(_read_npz(path), options.rate_hz)
    if suffix == ".mat":
        return _at_rate(pelican.read_mat(path), options.rate_hz)
    if suffix == ".csv":
        return iter(reader.csv(path))
    if formats.detect(path):
        return iter(_read_log(path, options, reader.min_samples))
    raise DataError(f"{path}: unsupported file type '{path.suffix}' (expected a folder, .csv, .npz, .mat, "
                    f"or a log: {', '.join(formats.FORMATS)})")


def _read_dir(directory: Path, reader: logs.LogReader, options: ReadOptions) -> Iterator[_Item]:
    entries = sorted((p for p in directory.iterdir() if _dataset_entry(p)), key=lambda p: p.name)
    for entry in entries:
        copy = reader.byte_copy(entry) if entry.is_file() else None
        if copy:
            yield copy
        elif entry.suffix.lower() == ".csv":
            yield from reader.csv(entry)
        elif entry.suffix.lower() == ".npz":
            try:
                yield from _at_rate(_read_npz(entry), options.rate_hz)
            except DataError as error:
                yield str(entry), error, None
        else:
            yield from _read_log(entry, options, reader.min_samples)


def _dataset_entry(path: Path) -> bool:
    """A file or folder of a dataset folder: a CSV, an npz, or a log of a format ``formats`` reads."""
    if path.is_file() and path.suffix.lower() in (".csv", ".npz"):
        return True
    return formats.detect(path) is not None


def _read_log(path: Path, options: ReadOptions, min_samples: int) -> list[_Item]:
    """The items of one log of streams (``formats``): its resampled flights and notes, or its error."""
    try:
        found = formats.read(path, stream_map=options.topics, skip_bad=bool(options.partial))
        flights, notes = streams.to_flights(found, path.stem, rate_hz=options.rate_hz, min_samples=min_samples)
    except DataError as error:
        return [(str(path), error, None)]
    return [(str(path), note, None) for note in notes] + [(str(path), flight, path.stem) for flight in flights]


def _at_rate(items: Iterator[_Item], rate_hz: float | None) -> Iterator[_Item]:
    """Items with each flight resampled to ``rate_hz`` (``streams.regular``) when one is given."""
    for label, value, came_from in items:
        if rate_hz is None or not isinstance(value, Flight):
            yield label, value, came_from
            continue
        flights, notes = streams.regular([value], rate_hz, label)
        yield from ((label, note, None) for note in notes)
        yield label, flights[0], came_from


# ---------------------------------------------------------------- npz


def _read_npz(path: Path) -> Iterator[_Item]:
    """Items from an npz: one flight (keys = COLUMNS) or many (``write_npz`` layout)."""
    arrays = _load_npz(path)
    if NPZ_NAMES_KEY in arrays or any("/" in key for key in arrays):
        return iter(list(_npz_many(arrays, path)))
    return iter([attempt(str(path), lambda: _npz_flight(arrays, path.stem, "", path))])


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as data:
            return {key: data[key] for key in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
        raise DataError(f"{path}: cannot read as .npz ({_one_line(error)})") from None


def _npz_many(arrays: dict[str, np.ndarray], path: Path) -> Iterator[_Item]:
    if NPZ_NAMES_KEY in arrays:
        names = [str(n) for n in np.atleast_1d(arrays[NPZ_NAMES_KEY])]
    else:
        names = list(dict.fromkeys(key.rpartition("/")[0] for key in arrays if "/" in key))
    for name in names:
        yield attempt(f"{path} [{name}]", lambda name=name: _npz_flight(arrays, name, f"{name}/", path))


def _npz_flight(arrays: dict[str, np.ndarray], name: str, prefix: str, path: Path) -> Flight:
    where = f"{path} [{name}]" if prefix else str(path)
    missing = [c for c in COLUMNS if prefix + c not in arrays]
    if missing:
        raise DataError(f"{where}: missing key(s) {', '.join(repr(prefix + c) for c in missing)}")
    columns = []
    for c in COLUMNS:
        values = arrays[prefix + c]
        if values.ndim != 1 or not np.issubdtype(values.dtype, np.number):
            raise DataError(f"{where}: key '{prefix + c}' must be a 1-D numeric array, got {values.dtype} {values.shape}")
        columns.append(values)
    lengths = {c: v.shape[0] for c, v in zip(COLUMNS, columns)}
    if len(set(lengths.values())) > 1:
        raise DataError(f"{where}: columns have different lengths {lengths}")
    return from_table(name, np.stack(columns, axis=1).astype(np.float64), source=where)


# ---------------------------------------------------------------- writers


def write_csv(flights: list[Flight], directory) -> list[Path]:
    """Write one ``<name>.csv`` per flight (header ``COLUMNS``, exact float repr); return the paths."""
    directory = Path(directory)
    _check_names(flights)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for flight in flights:
        lines = [",".join(COLUMNS)]
        lines += [",".join(map(repr, row)) for row in flight.table().tolist()]
        target = directory / f"{flight.name}.csv"
        atomic_write(target, lambda handle, lines=lines: handle.write(("\n".join(lines) + "\n").encode()))
        paths.append(target)
    return paths


def write_npz(flights: list[Flight], path) -> Path:
    """Write all flights to one npz (keys ``"<name>/<column>"`` and ``"__flights__"``)."""
    path = Path(path)
    _check_names(flights)
    arrays = {NPZ_NAMES_KEY: np.array([f.name for f in flights], dtype=np.str_)}
    for flight in flights:
        table = flight.table()
        for j, column in enumerate(COLUMNS):
            arrays[f"{flight.name}/{column}"] = table[:, j]
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda handle: np.savez(handle, **arrays))
    return path


def _check_names(flights: list[Flight]) -> None:
    if not flights:
        raise DataError("no flights to write")
    seen = set()
    for flight in flights:
        if not flight.name or "/" in flight.name or "\\" in flight.name or flight.name in (".", "..", NPZ_NAMES_KEY):
            raise DataError(f"flight name {flight.name!r} cannot be used as a file or key name")
        if flight.name in seen:
            raise DataError(f"flight name '{flight.name}' appears more than once")
        seen.add(flight.name)
