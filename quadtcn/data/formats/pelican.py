"""The WAVE Lab AscTec Pelican dataset (``.mat``): a ``flights`` cell array of structs, v5 via
scipy or v7.3 via h5py (layout: ``shared/data/PELICAN_MAT_FORMAT.md``).

Each flight uses the first ``len`` rows of Euler, Pos, pqr, Vel and Motors_CMD, all on the same row
(the authors' one-step Vel offset is not reproduced); t = arange(N) * 0.01 s.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from ...errors import DataError
from ..flight import Flight, from_table
from ..logs import Item, attempt, one_line

# The Pelican dataset is sampled at 100 Hz and has no time column.
PELICAN_DT_S = 0.01
# Pelican struct fields feeding each block of ``COLUMNS`` (after ``t``), with their widths.
PELICAN_FIELDS = (("Euler", 3), ("Pos", 3), ("pqr", 3), ("Vel", 3), ("Motors_CMD", 4))


def read_mat(path: Path) -> Iterator[Item]:
    import h5py

    if h5py.is_hdf5(str(path)):
        records = _mat73_records(path)
    else:
        records = _mat5_records(path)
    items = []
    for i, record in enumerate(records):
        name = f"flight_{i:02d}"
        items.append(attempt(f"{path} {name}", lambda record=record, name=name: _pelican_flight(record, name, path)))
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
        raise DataError(f"{path}: cannot read as a MATLAB file ({one_line(error)})") from None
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
        raise DataError(f"{path}: cannot read MATLAB v7.3 'flights' ({one_line(error)})") from None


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
