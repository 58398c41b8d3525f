"""Cutting one log's table into uniformly sampled flights: idle rows trimmed, glitches cut out,
gaps split (``cut_log``), and the ``Note`` every reader returns about what it left out.

A segment is named ``<stem>`` when one remains, else ``<stem>_seg1``, ``<stem>_seg2`` ...; a segment
shorter than ``min_samples`` (one window, P + F) is dropped.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from .flight import Flight


class Note(str):
    """A message about data left out or changed on the way in; not an error."""

class CutRules(NamedTuple):
    """How ``cut_log`` trims and splits a log (a ``ColumnMap`` has the same fields)."""

    command_range: tuple[float, float]  # rows with a command outside are cut out
    trim_idle: bool  # drop leading / trailing rows whose commands are all <= command_range[0]
    gap_tolerance: float  # a step more than this fraction off the median dt is a gap


def cut_log(table: np.ndarray, rules, path: Path, lines: list, *, min_samples: int = 0,
            stem: str | None = None, rows: tuple[str, str] = ("line", "lines")) -> tuple[list[Flight], list[Note]]:
    """Trim, cut and split an [N, 17] ``COLUMNS`` table (SI units) into uniformly sampled flights.

    ``rules``: a ``CutRules`` or ``ColumnMap``. ``lines`` name the N rows in messages (file lines,
    or times of a resampled log with ``rows=("t =", "t =")``). ``stem`` names the flights
    (default: the file stem). Returns the segments and notes.
    """
    m, where, stem = rules, str(path), stem or path.stem
    one, many = rows
    t, u = table[:, 0], table[:, 13:17]
    lo, hi = m.command_range
    keep = np.ones(len(t), dtype=bool)
    notes: list[Note] = []
    if m.trim_idle:
        active = np.flatnonzero(~(u <= lo).all(axis=1))
        if not active.size:
            return [], [Note(f"{where}: no flight: all {len(t)} rows have every command <= {lo:g} (idle)")]
        keep[:active[0]] = keep[active[-1] + 1:] = False
        if active[0] or active[-1] < len(t) - 1:
            notes.append(Note(f"{where}: trimmed idle rows (every command <= {lo:g}): {active[0]} at the start, "
                              f"{len(t) - 1 - active[-1]} at the end"))
    out = keep & ((u < lo) | (u > hi)).any(axis=1)
    if out.any():
        notes.append(Note(f"{where}: cut {int(out.sum())} rows with a command outside [{lo:g}, {hi:g}] "
                          f"(min {u[out].min():.4g}, max {u[out].max():.4g}): {_line_ranges(out, lines, many)}"))
        keep &= ~out
    steps = np.diff(t)
    inside = keep[:-1] & keep[1:]
    dt = float(np.median(steps[inside] if inside.any() else steps))
    gap = (np.abs(steps - dt) > m.gap_tolerance * dt) | (steps <= 0)
    if (gap & inside).any():
        at = np.flatnonzero(gap & inside)
        shown = ", ".join(f"{one} {lines[i + 1]} ({steps[i]:.4g} s)" for i in at[:5]) + (" ..." if at.size > 5 else "")
        notes.append(Note(f"{where}: {at.size} time gap(s) off the median step {dt:.4g} s by more than "
                          f"{m.gap_tolerance:.0%}: {shown}"))
    runs = _runs(keep, gap)
    need = max(min_samples, 2)
    short = [(a, b) for a, b in runs if b - a < need]
    for a, b in short:
        notes.append(Note(f"{where}: {many} {lines[a]}-{lines[b - 1]} ({b - a} samples) dropped: shorter than "
                          f"{need} samples (one window)"))
    runs = [r for r in runs if r not in short]
    names = [stem] if len(runs) == 1 else [f"{stem}_seg{k + 1}" for k in range(len(runs))]
    if len(runs) > 1:
        notes.append(Note(f"{where}: split into {len(runs)} segments " + ", ".join(
            f"{n} ({many} {lines[a]}-{lines[b - 1]})" for n, (a, b) in zip(names, runs))))
    return [_segment(name, table[a:b]) for name, (a, b) in zip(names, runs)], notes


def _runs(keep: np.ndarray, gap: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) row ranges of kept rows with no gap between consecutive rows."""
    breaks = ~keep[:-1] | ~keep[1:] | gap  # no continuity between row i and i+1
    runs, start = [], None
    for i, kept in enumerate(keep):
        if kept and start is None:
            start = i
        if start is not None and (i == len(keep) - 1 or breaks[i]):
            if kept:
                runs.append((start, i + 1))
            start = None
    return runs


def _segment(name: str, table: np.ndarray) -> Flight:
    """A flight from a gap-free [n, 17] table; dt is the median step (steps within the map's gap
    tolerance, which may be looser than ``from_table``'s 1 %)."""
    return Flight(name=name, t=table[:, 0], euler=table[:, 1:4], pos=table[:, 4:7], body_rate=table[:, 7:10],
                  vel=table[:, 10:13], u=table[:, 13:17], dt=float(np.median(np.diff(table[:, 0]))))


def _line_ranges(mask: np.ndarray, lines: list, word: str = "lines", limit: int = 6) -> str:
    """'lines 12-40, 95-95, ...' for the True runs of ``mask``."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    pairs = list(zip(edges[::2], edges[1::2]))
    text = ", ".join(f"{lines[a]}-{lines[b - 1]}" for a, b in pairs[:limit])
    return f"{word} {text}" + (f" and {len(pairs) - limit} more ranges" if len(pairs) > limit else "")
