"""CSV flight logs: quadtcn's own layout, and any log a column map describes (``quadtcn.data.columns``).

A mapped log is taken as it comes from the vehicle, and cut rather than rejected:
    - leading / trailing idle rows (every command <= the map's range low end: on the ground) are trimmed;
    - rows with a command outside the map's range (logging glitches) are cut out like a gap;
    - a time step more than ``gap_tolerance`` off the median dt splits the flight into segments,
      named ``<stem>`` when one remains, else ``<stem>_seg1``, ``<stem>_seg2`` ...;
    - a segment shorter than ``min_samples`` (one window, P + F) is dropped.
Each cut is a ``Note``: a message naming the file and its lines, returned to the caller to print.
"""

from __future__ import annotations

import csv
import hashlib
from pathlib import Path
from typing import Callable, Mapping, NamedTuple

import numpy as np

from . import columns as cmaps, streams
from ..errors import DataError
from .flight import COLUMNS, Flight, check_finite, check_increasing, from_table, is_uniform
from .segments import CutRules, Note, cut_log

# One reader result: a label (file or flight), a flight, an error or a note, and the flight
# (file stem) it came from (None: the flight's own name).
Item = tuple[str, "Flight | DataError | Note", "str | None"]


def attempt(label: str, build: Callable[[], Flight]) -> Item:
    """Run one flight's reader, turning its DataError into the item's value."""
    try:
        return label, build(), None
    except DataError as error:
        return label, error, None


class CsvRead(NamedTuple):
    """What one CSV file gave: its items and a digest of its parsed numbers (finds content copies)."""

    items: list[Item]
    content_key: str


def read_csv(path: Path, *, column_map=None, min_samples: int = 0, rate_hz: float | None = None) -> CsvRead:
    """Read one CSV flight log.

    Args:
        column_map: a ``ColumnMap`` or a map file; None picks quadtcn's own layout (a header with
            ``flight.COLUMNS``) or a built-in map whose columns the header holds (``columns.recognise``).
        min_samples: mapped logs drop shorter segments (with a note); own-layout flights are checked later.
        rate_hz: resample every flight to this rate (``streams.regular``); None keeps uniformly
            sampled flights as they are and resamples those whose steps jitter to their median rate.
    Raises:
        DataError / ConfigError: one line naming the file (and line, column or map field).
    """
    path = Path(path)
    column_map = cmaps.as_column_map(column_map)
    try:
        rows, lines = csv_rows(path)
    except (OSError, UnicodeDecodeError, csv.Error) as error:
        raise DataError(f"{path}: cannot read as CSV ({one_line(error)})") from None
    if not rows:
        raise DataError(f"{path}: empty file (expected a header row {','.join(COLUMNS)})")
    header = [cell.strip() for cell in rows[0]]
    body, lines = rows[1:], lines[1:]
    for row, line in zip(body, lines):
        if len(row) != len(header):
            raise DataError(f"{path}: line {line} has {len(row)} cells, the header has {len(header)}")
    mapping = column_map or cmaps.recognise(header)
    if mapping is None:
        positions = _column_positions(header, path)
        table = np.stack([parse_numbers([r[p] for r in body], path, c, lines) for c, p in zip(COLUMNS, positions)], 1) \
            if body else np.empty((0, len(COLUMNS)))
        flights, notes = _own_layout(table, path, lines, rate_hz)
        return CsvRead(_items(path, flights, notes, None), _digest(table))
    mapping.check_header(header, str(path))
    needed = mapping.required_columns()
    at = {c: header.index(c) for c in needed}
    values = {c: parse_numbers([r[at[c]] for r in body], path, c, lines) for c in needed}
    key = _digest(np.stack([values[c] for c in needed], 1) if body else np.empty(0))
    if len(body) < 2:
        raise DataError(f"{path}: {len(body)} data rows; a flight needs at least 2")
    table = cmaps.convert(mapping, values, str(path))
    check_finite(table, COLUMNS, str(path), lines)
    flights, notes = cut_log(table, mapping, path, lines, min_samples=min_samples)
    flights, resampled = streams.regular(flights, rate_hz, str(path))
    return CsvRead(_items(path, flights, notes + resampled, path.stem), key)


def _own_layout(table: np.ndarray, path: Path, lines: list[int], rate_hz: float | None):
    """Flights of a table in quadtcn's layout: as it is when uniformly sampled (and no rate is asked),
    else split at gaps (steps over ``streams.GAP_FACTOR`` times the median) and resampled."""
    if rate_hz is None and (len(table) < 2 or is_uniform(table[:, 0])):
        return [from_table(path.stem, table, source=str(path), lines=lines)], []
    check_finite(table, COLUMNS, str(path), lines)
    check_increasing(table[:, 0], str(path), lines)
    rules = CutRules((-np.inf, np.inf), trim_idle=False, gap_tolerance=streams.GAP_FACTOR - 1)
    segments, notes = cut_log(table, rules, path, lines)
    flights, resampled = streams.regular(segments, rate_hz, str(path))
    return flights, notes + resampled


def _items(path: Path, flights, notes, came_from) -> list[Item]:
    return [(str(path), note, None) for note in notes] + [(str(path), flight, came_from) for flight in flights]


class LogReader:
    """``read_csv`` for one dataset: its column map and ``min_samples``, and the copies seen so far
    (a later byte- or content-identical file is dropped with a note naming both)."""

    def __init__(self, column_map=None, min_samples: int = 0, rate_hz: float | None = None):
        self.column_map, self.min_samples, self.rate_hz = column_map, min_samples, rate_hz
        self._bytes: dict[str, Path] = {}
        self._content: dict[str, Path] = {}

    def byte_copy(self, file: Path) -> Item | None:
        """A note item if ``file`` has the bytes of an earlier file, else None (and remember it)."""
        first = self._bytes.setdefault(file_digest(file), file)
        return None if first == file else (str(file), Note(f"{file}: byte-identical copy of {first.name}; dropped"), None)

    def csv(self, file: Path) -> list[Item]:
        """The items of one CSV log: its flights and notes, its error, or a note that it is a copy."""
        try:
            read = read_csv(file, column_map=self.column_map, min_samples=self.min_samples, rate_hz=self.rate_hz)
        except DataError as error:
            return [(str(file), error, None)]
        first = self._content.setdefault(read.content_key, file)
        if first != file:
            return [(str(file), Note(f"{file}: same numbers as {first.name} (a copy); dropped"), None)]
        return read.items


def body_rate_agreement(quat: np.ndarray, dt: float, candidates: Mapping[str, np.ndarray], *,
                        rows: np.ndarray | None = None) -> dict[str, float]:
    """MSE, (rad/s)^2, of each candidate body rate against the body rate the attitude itself implies.

    The reference at sample k+1 is rotvec(R_k^T R_{k+2}) / (2 dt): a central difference of the
    attitude expressed in the body frame. A candidate in the body frame scores near 0 (up to the
    O(dt^2) difference error and its noise); one in the world frame, or rotated, does not.

    Args:
        quat: [N, 4] scalar-last (x y z w) body-to-world quaternions.
        dt: sample interval, s.
        candidates: name -> [N, 3] rates, rad/s.
        rows: [N] bool, samples to use (e.g. in flight, no gap); a difference needs k, k+1, k+2 all in.
    """
    from scipy.spatial.transform import Rotation

    rotation = Rotation.from_quat(np.asarray(quat, dtype=np.float64))
    reference = (rotation[:-2].inv() * rotation[2:]).as_rotvec() / (2 * dt)
    use = np.ones(len(reference), dtype=bool) if rows is None else rows[:-2] & rows[1:-1] & rows[2:]
    if not use.any():
        raise DataError("body_rate_agreement: no three consecutive samples to difference")
    return {name: float(np.mean((np.asarray(rates)[1:-1][use] - reference[use]) ** 2))
            for name, rates in candidates.items()}


def body_rate_report(path, *, column_map=None) -> list[str]:
    """Lines for ``quadtcn inspect``: how well each ``[inspect] rates`` entry of a log's map, taken as
    body-frame or as world-frame rates, matches the attitude's own body rates (``body_rate_agreement``),
    over the in-flight rows (commands inside the range, above idle) of every CSV log under ``path``
    (one of each set of byte-identical copies).

    The rates are read with the p channel's unit and scale. Empty when no log's map has an [inspect] table.
    """
    path = Path(path)
    files = sorted(path.glob("*.csv")) if path.is_dir() else [path]
    scores: dict[str, list[float]] = {}
    digests = {file_digest(file): file for file in reversed(files)}  # one of each set of copies
    for file in sorted(digests.values()):
        for name, mse in _file_agreement(file, cmaps.as_column_map(column_map)).items():
            scores.setdefault(name, []).append(mse)
    if not scores:
        return []
    ranked = sorted(scores, key=lambda n: np.median(scores[n]))
    text = ", ".join(f"{n} {np.median(scores[n]):.3g}" for n in ranked)
    return [f"body-rate agreement with the attitude's own body rates R_k^T R_k+2 (MSE (rad/s)^2, median over "
            f"{len(scores[ranked[0]])} logs, in flight): {text}; best: {ranked[0]}"]


def _file_agreement(file: Path, column_map) -> dict[str, float]:
    try:
        rows, lines = csv_rows(file)
    except (OSError, UnicodeDecodeError, csv.Error):
        return {}
    if len(rows) < 4:
        return {}
    header = [cell.strip() for cell in rows[0]]
    m = column_map or cmaps.recognise(header)
    if m is None or not m.inspect_quaternion or not m.inspect_rates:
        return {}
    wanted = [*m.inspect_quaternion, *(c for cs in m.inspect_rates.values() for c in cs), m.columns["t"],
              *(m.columns[c] for c in cmaps.COMMAND_CHANNELS)]
    if not set(wanted) <= set(header) or any(len(r) != len(header) for r in rows[1:]):
        return {}
    try:
        at = {c: header.index(c) for c in wanted}
        v = {c: parse_numbers([r[at[c]] for r in rows[1:]], file, c, lines[1:]) for c in wanted}
    except DataError:
        return {}
    t = v[m.columns["t"]] * m.factors["t"]
    u = np.stack([v[m.columns[c]] * m.factors.get(c, 1.0) for c in cmaps.COMMAND_CHANNELS], 1)
    lo, hi = m.command_range
    steps = np.diff(t)
    dt = float(np.median(steps))
    regular = np.abs(steps - dt) <= m.gap_tolerance * dt
    rows_ok = ((u > lo) & (u <= hi)).all(axis=1) & np.append(regular, True) & np.insert(regular, 0, True)
    quat = np.stack([v[c] for c in m.inspect_quaternion], 1)
    quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    rotation = cmaps.euler_to_matrix(cmaps.quaternion_to_euler(quat))
    candidates = {}
    for name, cs in m.inspect_rates.items():
        rates = np.stack([v[c] for c in cs], 1) * m.factors["p"]
        candidates[f"{name} as body"] = rates
        candidates[f"{name} as world"] = np.einsum("nji,nj->ni", rotation, rates)
    try:
        return body_rate_agreement(quat, dt, candidates, rows=rows_ok)
    except DataError:
        return {}


# ---------------------------------------------------------------- CSV cells


def csv_rows(path: Path) -> tuple[list[list[str]], list[int]]:
    """The non-blank rows of a CSV file and the (1-based) file line each starts on."""
    rows, lines = [], []
    with open(path, newline="", encoding="utf-8-sig") as handle:
        reader = csv.reader(handle)
        start = 1
        for row in reader:
            if row and any(cell.strip() for cell in row):
                rows.append(row)
                lines.append(start)
            start = reader.line_num + 1
    return rows, lines


def parse_numbers(cells: list[str], path: Path, column: str, lines: list[int]) -> np.ndarray:
    """[N] float64 from strings; a non-numeric cell raises naming its file line."""
    try:
        return np.fromiter(map(float, cells), dtype=np.float64, count=len(cells))
    except ValueError:
        pass
    for cell, line in zip(cells, lines):
        try:
            float(cell)
        except ValueError:
            raise DataError(f"{path}: line {line}, column '{column}': {cell!r} is not a number") from None
    return np.array([float(cell) for cell in cells], dtype=np.float64)


def file_digest(path: Path) -> str:
    """MD5 of a file's bytes (finds byte-identical copies)."""
    return hashlib.md5(Path(path).read_bytes()).hexdigest()


def _column_positions(header: list[str], path: Path) -> list[int]:
    duplicates = sorted({c for c in header if header.count(c) > 1 and c in COLUMNS})
    if duplicates:
        raise DataError(f"{path}: column(s) {', '.join(map(repr, duplicates))} appear more than once in the header")
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise DataError(
            f"{path}: missing column(s) {', '.join(map(repr, missing))} (header has: {','.join(header)}; "
            f"needs {','.join(COLUMNS)}, or a column map: --column-map FILE)"
        )
    return [header.index(c) for c in COLUMNS]


def _digest(array: np.ndarray) -> str:
    return hashlib.md5(np.ascontiguousarray(array, dtype=np.float64).tobytes()).hexdigest()


def one_line(error: BaseException) -> str:
    text = " ".join(str(error).split()) or type(error).__name__
    return f"{type(error).__name__}: {text}"
