"""Reading and writing flight datasets.

``load_flights(path)`` picks the reader from what ``path`` is:
    folder      every ``*.csv`` (one flight per file) and ``*.npz`` file in it, sorted by file name;
                a byte- or content-identical copy of an earlier file is dropped (with a note)
    ``.csv``    quadtcn's own layout (header ``flight.COLUMNS``) or a log a column map describes:
                given (``column_map=``) or recognised from its header (``columns.recognise``:
                NanoBench); mapped logs are trimmed, cut and split into segments (``quadtcn.logs``)
    ``.npz``    one flight (keys = ``flight.COLUMNS``) or many flights written by ``write_npz``
                (keys ``"<name>/<column>"`` plus ``"__flights__"``, the names in order)
    ``.mat``    the WAVE Lab AscTec Pelican dataset (``flights`` cell array of structs; v7.3 via h5py)

Every problem raises ``DataError`` with one line naming the file (and row, column or field).
With ``skip_bad=True`` a bad flight or file is recorded in ``LoadResult.skipped`` instead.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Callable, Iterator, NamedTuple

import numpy as np

from . import logs
from .io import atomic_write
from .errors import DataError
from .flight import COLUMNS, COMMAND_COLUMNS, STATE_COLUMNS, Flight, check_same_rate, from_table
from .logs import Item as _Item, Note, one_line as _one_line

# The Pelican dataset is sampled at 100 Hz and has no time column.
PELICAN_DT_S = 0.01
# Key listing the flight names, in order, in a many-flight npz written by ``write_npz``.
NPZ_NAMES_KEY = "__flights__"
# Pelican struct fields feeding each block of ``COLUMNS`` (after ``t``), with their widths.
PELICAN_FIELDS = (("Euler", 3), ("Pos", 3), ("pqr", 3), ("Vel", 3), ("Motors_CMD", 4))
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


def load_flights(path, *, skip_bad: bool = False, min_samples: int = 0, column_map=None) -> LoadResult:
    """Read a dataset (CSV folder, npz file or folder, Pelican .mat) and validate every flight.

    Args:
        path: a folder of ``*.csv`` / ``*.npz`` files, a ``.csv``, an ``.npz`` or a Pelican ``.mat`` file.
        skip_bad: record bad flights in ``skipped`` instead of raising (a missing path or a
            dataset with no usable flight still raises).
        min_samples: the fewest samples a flight may have (the window length ``P + F``); a shorter
            segment of a mapped log is dropped with a note, a shorter flight is an error.
        column_map: a ``columns.ColumnMap`` or a map TOML file for the CSV logs (default: recognise).
    Raises:
        DataError: one line naming the file and the problem (ConfigError for a bad column map).
    """
    from .columns import as_column_map

    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such file or directory")
    reader = logs.LogReader(as_column_map(column_map), min_samples)
    return _collect(_read_any(path, reader), str(path), skip_bad=skip_bad, min_samples=min_samples)


def read_pelican_mat(path, *, skip_bad: bool = False, min_samples: int = 0) -> LoadResult:
    """Read the WAVE Lab AscTec Pelican ``.mat`` file; flights are named ``flight_00`` ...

    Each flight uses the first ``len`` rows of Euler, Pos, pqr, Vel and Motors_CMD, all on the
    same row (the authors' one-step Vel offset is not reproduced); t = arange(N) * 0.01 s.
    """
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such file or directory")
    return _collect(_read_mat(path), str(path), skip_bad=skip_bad, min_samples=min_samples)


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


def _attempt(label: str, build: Callable[[], Flight]) -> _Item:
    """Run one flight's reader, turning its DataError into the item's value."""
    try:
        return label, build(), None
    except DataError as error:
        return label, error, None


# ---------------------------------------------------------------- dispatch


def _read_any(path: Path, reader: logs.LogReader) -> Iterator[_Item]:
    if path.is_dir():
        return _read_dir(path, reader)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return _read_npz(path)
    if suffix == ".mat":
        return _read_mat(path)
    if suffix == ".csv":
        return iter(reader.csv(path))
    raise DataError(f"{path}: unsupported file type '{path.suffix}' (expected a folder, .csv, .npz or .mat)")


def _read_dir(directory: Path, reader: logs.LogReader) -> Iterator[_Item]:
    files = sorted(
        (p for p in directory.iterdir() if p.is_file() and p.suffix.lower() in (".csv", ".npz")),
        key=lambda p: p.name,
    )
    for file in files:
        copy = reader.byte_copy(file)
        if copy:
            yield copy
        elif file.suffix.lower() == ".csv":
            yield from reader.csv(file)
        else:
            try:
                yield from _read_npz(file)
            except DataError as error:
                yield str(file), error, None


# ---------------------------------------------------------------- npz


def _read_npz(path: Path) -> Iterator[_Item]:
    """Items from an npz: one flight (keys = COLUMNS) or many (``write_npz`` layout)."""
    arrays = _load_npz(path)
    if NPZ_NAMES_KEY in arrays or any("/" in key for key in arrays):
        return iter(list(_npz_many(arrays, path)))
    return iter([_attempt(str(path), lambda: _npz_flight(arrays, path.stem, "", path))])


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
        yield _attempt(f"{path} [{name}]", lambda name=name: _npz_flight(arrays, name, f"{name}/", path))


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


# ---------------------------------------------------------------- Pelican .mat


def _read_mat(path: Path) -> Iterator[_Item]:
    import h5py

    if h5py.is_hdf5(str(path)):
        records = _mat73_records(path)
    else:
        records = _mat5_records(path)
    items = []
    for i, record in enumerate(records):
        name = f"flight_{i:02d}"
        items.append(_attempt(f"{path} {name}", lambda record=record, name=name: _pelican_flight(record, name, path)))
    return iter(items)


def _mat5_records(path: Path, **loadmat_options) -> list[dict[str, np.ndarray]]:
    """Flights of a MATLAB v5 file as dicts of field -> array.

    Any loadmat convention works (``squeeze_me``, ``struct_as_record``): cells of 1x1 structs,
    struct arrays, and ``mat_struct`` objects.
    """
    import scipy.io

    try:
        data = scipy.io.loadmat(str(path), **loadmat_options)
    except Exception as error:  # scipy raises many kinds for a corrupt file
        raise DataError(f"{path}: cannot read as a MATLAB file ({_one_line(error)})") from None
    if "flights" not in data:
        found = ", ".join(k for k in data if not k.startswith("__")) or "none"
        raise DataError(f"{path}: no variable 'flights' (variables: {found})")
    flights = data["flights"]
    if not isinstance(flights, np.ndarray) or not (flights.dtype == object or flights.dtype.names):
        raise DataError(f"{path}: 'flights' must be a cell array or struct array, got {type(flights).__name__}")
    return [_record_fields(element, path, i) for i, element in enumerate(flights.ravel(order="F"))]


def _record_fields(element, path: Path, index: int) -> dict[str, np.ndarray]:
    """Field dict of one flight: a struct in a cell, an element of a struct array, or a mat_struct."""
    element = _unwrap(element)
    if isinstance(element, np.ndarray) and element.dtype.names and element.size == 1:
        element = element.reshape(-1)[0]
    if isinstance(element, np.void) and element.dtype.names:
        return {name: _unwrap(element[name]) for name in element.dtype.names}
    if hasattr(element, "_fieldnames"):
        return {name: _unwrap(getattr(element, name)) for name in element._fieldnames}
    if isinstance(element, dict):
        return {name: _unwrap(value) for name, value in element.items()}
    raise DataError(f"{path}: flights[{index}] is not a struct (got {type(element).__name__})")


def _unwrap(value):
    """Strip the 1x1 object wrappers loadmat puts around cell and struct contents."""
    while isinstance(value, np.ndarray) and value.dtype == object and value.size == 1:
        value = value.reshape(-1)[0]
    return value


def _mat73_records(path: Path) -> list[dict[str, np.ndarray]]:
    """Flights of a MATLAB v7.3 (HDF5) file; arrays are transposed back to MATLAB's N x k."""
    import h5py

    try:
        with h5py.File(str(path), "r") as file:
            if "flights" not in file:
                raise DataError(f"{path}: no variable 'flights' (variables: {', '.join(file.keys()) or 'none'})")
            node = file["flights"]
            if isinstance(node, h5py.Group):  # a struct array: each field holds one reference per flight
                fields = {name: node[name] for name in node.keys()}
                if not all(ds.dtype == h5py.ref_dtype for ds in fields.values()):
                    return [{name: _h5_array(ds) for name, ds in fields.items()}]  # a single 1x1 struct
                count = min(ds.size for ds in fields.values()) if fields else 0
                return [{name: _h5_value(file, ds, i) for name, ds in fields.items()} for i in range(count)]
            refs = node[()].ravel(order="F") if node.ndim else [node[()]]
            return [{name: _h5_array(group[name]) for name in group.keys()} for group in (file[r] for r in refs)]
    except DataError:
        raise
    except Exception as error:  # h5py raises KeyError, OSError, TypeError for odd layouts
        raise DataError(f"{path}: cannot read MATLAB v7.3 'flights' ({_one_line(error)})") from None


def _h5_value(file, dataset, index: int) -> np.ndarray:
    """Field ``index`` of a struct-array field dataset holding one reference per flight."""
    return _h5_array(file[dataset[()].ravel(order="F")[index]])


def _h5_array(dataset) -> np.ndarray:
    return np.asarray(dataset[()]).T


def _pelican_flight(fields: dict[str, np.ndarray], name: str, path: Path) -> Flight:
    where = f"{path} {name}"
    missing = [f for f, _ in PELICAN_FIELDS if f not in fields]
    if missing:
        raise DataError(f"{where}: missing field(s) {', '.join(map(repr, missing))} (has: {', '.join(fields)})")
    blocks = {field: _field_array(fields[field], width, field, where) for field, width in PELICAN_FIELDS}
    rows = {field: block.shape[0] for field, block in blocks.items()}
    if "len" in fields:
        length = _flight_length(fields["len"], where)
        short = {f: n for f, n in rows.items() if n < length}
        if short:
            raise DataError(f"{where}: field(s) shorter than len={length}: {short}")
    else:
        if len(set(rows.values())) > 1:
            raise DataError(f"{where}: no 'len' field and fields have different row counts {rows}")
        length = rows["Pos"]
    t = np.arange(length, dtype=np.float64) * PELICAN_DT_S
    table = np.concatenate([t[:, None]] + [blocks[f][:length] for f, _ in PELICAN_FIELDS], axis=1)
    return from_table(name, table, source=where)


def _field_array(value, width: int, field: str, where: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{where}: field '{field}' is not numeric (got {type(value).__name__})") from None
    if array.ndim == 1 and array.shape[0] == width:  # squeeze_me turned a 1 x k field into [k]
        array = array[None, :]
    if array.ndim != 2 or array.shape[1] != width:
        raise DataError(f"{where}: field '{field}' must be N x {width}, got shape {array.shape}")
    return array


def _flight_length(value, where: str) -> int:
    array = np.asarray(value, dtype=np.float64).ravel()
    if array.size != 1 or not np.isfinite(array[0]) or array[0] != int(array[0]) or array[0] < 0:
        raise DataError(f"{where}: field 'len' must be one non-negative integer, got {array.tolist()}")
    return int(array[0])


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
