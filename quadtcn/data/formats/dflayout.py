"""Where the messages of a DataFlash file lie, checked end to end (``dataflash`` reads them).

Each message must start where the one before it ends. pymavlink indexes every header it finds, a
false one among bad bytes too, and stops at a cut-off message silently; here a message is trusted
only where it is whole and the next one (or the end of the data) starts where it ends. Padding
(erased flash) and a block log's trailing junk after the last message are ignored; a last message
cut off (logging stopped mid-write) is the end of the log, with a note; anything else untrusted is
damage: a DataError naming the byte, or with ``skip_bad`` skipped with a note.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...errors import DataError
from . import DATAFLASH_MAGIC

# Flash that was never written reads 0xFF (or 0x00 once erased): padding, not data.
PADDING = b"\x00\xff"
# pymavlink's own allowance for junk after the last message of a block (page-based) log, bytes
TRAILING_JUNK = 528


def layout(reader, path: Path, skip_bad: bool) -> tuple[dict[int, np.ndarray], list[str]]:
    """Type -> [n] offsets of its whole messages, and notes; a DataError at the first bad byte."""
    listed = [(k, np.asarray(v, dtype=np.int64)) for k, v in enumerate(reader.offsets) if len(v)]
    if not listed:
        raise DataError(f"{path}: no DataFlash messages")
    starts = np.concatenate([v for _, v in listed])
    types = np.concatenate([np.full(len(v), k) for k, v in listed])
    order = np.argsort(starts, kind="stable")
    starts, types = starts[order], types[order]
    lengths = np.zeros(256, dtype=np.int64)
    lengths[list(reader.formats)] = [fmt.len for fmt in reader.formats.values()]
    ends = starts + lengths[types]
    whole = ends <= reader.data_len
    notes = []
    stop = _end_of_data(reader.data_map, int(ends[whole][-1]) if whole.any() else 0, reader.data_len, path, notes,
                        lengths)
    # Trusted: whole, and the next message (or the end) starts where it ends. A false header found
    # among bad bytes, or a message that bad bytes begin inside, is not.
    trusted = whole & (np.append(starts[1:], stop) == ends)
    starts, types, ends = starts[trusted], types[trusted], ends[trusted]
    bad = _bad_spans(starts, ends, stop)
    if bad:
        first, count = bad[0][0], sum(b - a for a, b in bad)
        if not skip_bad:
            raise DataError(f"{path}: truncated or corrupted at byte {first} of {reader.data_len} "
                            f"({count} bad bytes in {len(bad)} place(s); --skip-bad (skip_bad=True) reads around them)")
        notes.append(f"{path}: truncated or corrupted: skipped {count} bad bytes in {len(bad)} place(s), "
                     f"the first at byte {first}; read the whole messages around them")
    return {int(k): starts[types == k] for k in np.unique(types)}, notes


def _end_of_data(data, last_end: int, size: int, path: Path, notes: list[str], lengths: np.ndarray) -> int:
    """Where the messages should stop: the file's end, or before padding or a block log's junk."""
    tail = bytes(data[last_end:size])
    if not tail.strip(PADDING):
        return last_end
    if _cut_off(tail, lengths):
        notes.append(f"{path}: the last message is cut off after {len(tail)} bytes (logging stopped mid-write): "
                     f"read the {last_end} bytes before it")
        return last_end
    if len(tail) < TRAILING_JUNK and not tail.startswith(DATAFLASH_MAGIC):
        notes.append(f"{path}: ignored {len(tail)} bytes of junk after the last message (as block logs have)")
        return last_end
    return size


def _cut_off(tail: bytes, lengths: np.ndarray) -> bool:
    """Whether ``tail`` is the start of one message that stops short: its header (or part of it),
    a type the log defines, fewer bytes than that type's length."""
    if len(tail) < 3:
        return DATAFLASH_MAGIC.startswith(tail)
    return tail.startswith(DATAFLASH_MAGIC) and len(tail) < lengths[tail[2]]


def _bad_spans(starts: np.ndarray, ends: np.ndarray, stop: int) -> list[tuple[int, int]]:
    """[(first, end)] byte ranges that no trusted message covers, in the file's order."""
    edges = np.concatenate([[0], ends])
    nexts = np.concatenate([starts, [stop]])
    return [(int(a), int(b)) for a, b in zip(edges, nexts) if b > a]
