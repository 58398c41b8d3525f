"""Windows over flights, batches, train/val/test splits and normalisation statistics.

A window is anchored at t0, the last past sample: past = t0-P+1 .. t0, future = t0+1 .. t0+F,
all inside one flight. ``Windows`` stores the flights once, concatenated, plus the t0 of every
window; ``gather`` builds a batch by fancy indexing, so memory stays O(samples), not O(windows * (P+F)).
"""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Iterator, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import ConfigError, DataError
from .flight import BODY_RATE, COMMAND_DIM, STATE_DIM, VEL, Flight, check_same_rate

# Smallest std a normalisation statistic may have; a channel at or below it (relative to its
# mean) is treated as constant and gets std 1, so it is only centred, never blown up.
STD_FLOOR = 1e-6
_SECONDS = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*s\s*$")
_STEPS = re.compile(r"^\s*\+?([0-9]+)\s*$")


@dataclasses.dataclass(frozen=True)
class WindowSpec:
    """Window geometry in samples."""

    past_steps: int  # P: samples t0-P+1 .. t0 given to the model (history, incl. t0)
    future_steps: int  # F: samples t0+1 .. t0+F to predict
    stride: int = 1  # step between consecutive window anchors t0 within a flight

    def __post_init__(self):
        for field in ("past_steps", "future_steps", "stride"):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ConfigError(f"WindowSpec.{field} must be a positive integer, got {value!r}")

    @property
    def window_steps(self) -> int:
        """P + F, the fewest samples a flight needs for one window."""
        return self.past_steps + self.future_steps


def parse_steps(text: str | int, dt: float, *, what: str = "steps") -> int:
    """Number of samples from ``64`` / ``"64"`` (steps) or ``"0.64s"`` (seconds at interval ``dt``).

    Seconds are rounded to the nearest step. Raises ConfigError if unparsable or not positive.
    """
    if isinstance(text, (int, np.integer)) and not isinstance(text, bool):
        steps = int(text)
    elif isinstance(text, str) and _STEPS.match(text):
        steps = int(_STEPS.match(text).group(1))
    elif isinstance(text, str) and _SECONDS.match(text):
        if not dt > 0:
            raise ConfigError(f"{what}: cannot convert {text!r} to steps without a positive sample interval")
        steps = int(round(float(_SECONDS.match(text).group(1)) / dt))
    else:
        raise ConfigError(f"{what}: {text!r} is not a step count like '64' or a duration like '0.64s'")
    if steps < 1:
        raise ConfigError(f"{what}: {text!r} gives {steps} steps at dt={dt:g} s; must be at least 1")
    return steps


@dataclasses.dataclass(frozen=True, eq=False)
class Windows:
    """All windows of a set of flights, as anchors into the concatenated flight arrays.

    Attributes:
        states: [T, 12] float32, all flights' states back to back.
        commands: [T, 4] float32, all flights' commands.
        offsets: [n_flights + 1] int64, flight k occupies rows offsets[k] .. offsets[k+1]-1.
        names: flight names, one per flight.
        starts: [W] int64 global row of each window's t0 (the last past sample).
        flight_ids: [W] int32 index into ``names`` of each window's flight.
        spec: the window geometry.
        dt: sample interval, s.
    """

    states: np.ndarray
    commands: np.ndarray
    offsets: np.ndarray
    names: tuple[str, ...]
    starts: np.ndarray
    flight_ids: np.ndarray
    spec: WindowSpec
    dt: float

    def __len__(self) -> int:
        return int(self.starts.shape[0])

    def flight_names(self, idx) -> list[str]:
        """Names of the flights of windows ``idx``."""
        return [self.names[i] for i in self.flight_ids[np.asarray(idx)].tolist()]


def evaluation_starts(length: int, past_steps: int, future_steps: int, stride: int = 1) -> np.ndarray:
    """[W] int64 local t0 of the windows of one flight of ``length`` samples, every ``stride`` steps."""
    return np.arange(past_steps - 1, length - future_steps, stride, dtype=np.int64)


def make_windows(flights: Sequence[Flight], spec: WindowSpec, *, part: str | None = None) -> Windows:
    """Concatenate ``flights`` and enumerate every window of ``spec``.

    ``part`` (e.g. "val split") names what the flights are for in the messages. Raises DataError if
    there are no flights, rates differ, or flights are shorter than P + F (naming them and their
    lengths).
    """
    where = f"{part}: " if part else ""
    if not flights:
        raise DataError(f"{where}no flights to cut into windows of {_window_text(spec)}")
    dt = check_same_rate(list(flights))
    short = [f for f in flights if len(f) < spec.window_steps]
    if short:
        listed = name_list([f"{f.name} ({len(f)} samples)" for f in short])
        raise DataError(f"{where}{len(short)} of {len(flights)} flight(s) shorter than one window of "
                        f"{_window_text(spec)}: {listed}")
    lengths = np.array([len(f) for f in flights], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    local = [evaluation_starts(n, spec.past_steps, spec.future_steps, spec.stride) for n in lengths]
    starts = np.concatenate([s + o for s, o in zip(local, offsets[:-1])])
    flight_ids = np.concatenate([np.full(len(s), k, dtype=np.int32) for k, s in enumerate(local)])
    return Windows(
        states=np.concatenate([f.states for f in flights]).astype(np.float32),
        commands=np.concatenate([f.u for f in flights]).astype(np.float32),
        offsets=offsets,
        names=tuple(f.name for f in flights),
        starts=starts,
        flight_ids=flight_ids,
        spec=spec,
        dt=dt,
    )


def concatenate(parts: Sequence[Windows]) -> Windows:
    """One set of the windows of ``parts`` (same P, F and rate; the first's spec), their flights back to back."""
    if not parts:
        raise ConfigError("windows.concatenate: nothing to concatenate")
    first = parts[0]
    for w in parts[1:]:
        if w.spec.window_steps != first.spec.window_steps or w.spec.past_steps != first.spec.past_steps \
                or not math.isclose(w.dt, first.dt, rel_tol=1e-6):
            raise ConfigError(f"windows.concatenate: {w.names[0]} has {_window_text(w.spec)} at dt {w.dt:g} s, "
                              f"{first.names[0]} {_window_text(first.spec)} at {first.dt:g} s")
    rows = np.cumsum([0] + [len(w.states) for w in parts])
    flights = np.cumsum([0] + [len(w.names) for w in parts])
    return Windows(
        states=np.concatenate([w.states for w in parts]),
        commands=np.concatenate([w.commands for w in parts]),
        offsets=np.concatenate([parts[0].offsets[:1]] + [w.offsets[1:] + r for w, r in zip(parts, rows)]),
        names=tuple(n for w in parts for n in w.names),
        starts=np.concatenate([w.starts + r for w, r in zip(parts, rows)]),
        flight_ids=np.concatenate([w.flight_ids + f for w, f in zip(parts, flights)]).astype(np.int32),
        spec=first.spec,
        dt=first.dt,
    )


def evaluation_windows(flights: Sequence[Flight], spec: WindowSpec, test_stride: int, *,
                       part: str | None = None) -> Windows:
    """Windows of ``spec`` geometry with anchors every ``test_stride`` steps (for test metrics);
    ``part`` as in ``make_windows``."""
    return make_windows(flights, dataclasses.replace(spec, stride=test_stride), part=part)


def name_list(items: Sequence[str], limit: int = 4) -> str:
    """The first ``limit`` of ``items`` joined by commas, then how many more ("a, b, c and 5 more")."""
    items = list(items)
    if len(items) <= limit:
        return ", ".join(items) or "none"
    return f"{', '.join(items[:limit])} and {len(items) - limit} more"


def _window_text(spec: WindowSpec) -> str:
    return f"P + F = {spec.window_steps} samples ({spec.past_steps} past + {spec.future_steps} future)"


def gather(windows: Windows, idx) -> dict[str, np.ndarray]:
    """Build the batch of windows ``idx`` ([B] ints) with the keys of ``quadtcn.models.base``.

    Returns float32 arrays: inputs [B, P+F, 16] (future state slots zero), past_states [B, P, 12],
    past_commands [B, P, 4], future_commands [B, F, 4], last_state [B, 12],
    future_states [B, F, 12], targets [B, F, 6] (body_rate, vel at t0+1 .. t0+F).
    """
    idx = np.asarray(idx)
    if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
        raise DataError(f"gather: idx must be a 1-D integer array, got {idx.dtype} {idx.shape}")
    if idx.size and (idx.min() < -len(windows) or idx.max() >= len(windows)):
        raise DataError(f"gather: window index out of range for {len(windows)} windows")
    p, f = windows.spec.past_steps, windows.spec.future_steps
    t0 = windows.starts[idx]
    rows = t0[:, None] + np.arange(-p + 1, f + 1)  # [B, P+F]
    states = windows.states[rows]
    commands = windows.commands[rows]
    past_states, future_states = states[:, :p], states[:, p:]
    inputs = np.concatenate([states, commands], axis=2)
    inputs[:, p:, :STATE_DIM] = 0.0
    targets = np.concatenate([future_states[..., BODY_RATE], future_states[..., VEL]], axis=2)
    return {
        "inputs": inputs,
        "past_states": past_states,
        "past_commands": commands[:, :p],
        "future_commands": commands[:, p:],
        "last_state": past_states[:, -1],
        "future_states": future_states,
        "targets": targets,
    }


def make_batch(past_states, past_commands, future_commands) -> dict:
    """The model batch of live data (no targets), e.g. inside an MPC or estimator loop.

    Args:
        past_states: [P, 12] or [B, P, 12] euler (rad), pos (m), body_rate (rad/s), vel (m/s) at
            t0-P+1 .. t0 (the last row is the current state).
        past_commands: [P, 4] or [B, P, 4] commands at t0-P+1 .. t0.
        future_commands: [F, 4] or [B, F, 4] candidate commands at t0+1 .. t0+F.
    Returns the float32 jax arrays inputs [B, P+F, 16] (future state slots zero), past_states,
    past_commands, future_commands and last_state [B, 12], as ``gather`` builds them; an
    unbatched window gets B = 1. Traceable: jit it, or differentiate a prediction through it with
    respect to ``future_commands``. Wrong shapes raise DataError; so do NaN or inf in concrete
    (not traced) arrays.
    """
    given = {"past_states": past_states, "past_commands": past_commands, "future_commands": future_commands}
    arrays = {k: jnp.asarray(v, jnp.float32) for k, v in given.items()}
    ranks = {v.ndim for v in arrays.values()}
    if ranks not in ({2}, {3}):
        shapes = ", ".join(f"{k} {tuple(v.shape)}" for k, v in arrays.items())
        raise DataError(f"make_batch: expected [P, 12], [P, 4], [F, 4] (or each with a leading batch axis), got {shapes}")
    lead = arrays["past_states"].shape[:-2]
    p, f = arrays["past_states"].shape[-2], arrays["future_commands"].shape[-2]
    expected = {"past_states": lead + (p, STATE_DIM), "past_commands": lead + (p, COMMAND_DIM),
                "future_commands": lead + (f, COMMAND_DIM)}
    for key, shape in expected.items():
        if arrays[key].shape != shape:
            raise DataError(f"make_batch: {key} has shape {tuple(arrays[key].shape)}, expected {shape} "
                            f"(batch and P from past_states)")
    if p < 1 or f < 1:
        raise DataError(f"make_batch: need at least one past and one future step, got P={p}, F={f}")
    for key, value in given.items():
        if isinstance(value, jax.core.Tracer):  # traced: values unknown until run
            continue
        finite = np.isfinite(np.asarray(value, np.float32))
        if not finite.all():
            raise DataError(f"make_batch: {key} has NaN or inf at index {tuple(np.argwhere(~finite)[0].tolist())}")
    if not lead:
        arrays = {k: v[None] for k, v in arrays.items()}
    xs, us, fu = arrays["past_states"], arrays["past_commands"], arrays["future_commands"]
    future_states = jnp.zeros(fu.shape[:2] + (STATE_DIM,), jnp.float32)
    inputs = jnp.concatenate([jnp.concatenate([xs, future_states], axis=1), jnp.concatenate([us, fu], axis=1)], axis=2)
    return {"inputs": inputs, "past_states": xs, "past_commands": us, "future_commands": fu, "last_state": xs[:, -1]}


def epoch_permutation(n: int, seed: int, epoch: int) -> np.ndarray:
    """[n] int64 permutation of 0..n-1, a pure function of (seed, epoch)."""
    return np.random.default_rng([int(seed), int(epoch)]).permutation(n).astype(np.int64)


def iterate_batches(
    windows: Windows | int,
    batch_size: int,
    *,
    seed: int,
    epoch: int,
    shuffle: bool = True,
    drop_last: bool = True,
) -> Iterator[np.ndarray]:
    """Yield [batch_size] int64 window indices covering one epoch (deterministic in seed, epoch).

    With ``drop_last`` the final partial batch is left out (so fewer windows than
    ``batch_size`` give no batch at all); otherwise it is yielded shorter.
    """
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise ConfigError(f"batch_size must be a positive integer, got {batch_size!r}")
    n = windows if isinstance(windows, (int, np.integer)) else len(windows)
    order = epoch_permutation(n, seed, epoch) if shuffle else np.arange(n, dtype=np.int64)
    stop = n - n % batch_size if drop_last else n
    for begin in range(0, stop, batch_size):
        yield order[begin : begin + batch_size]


def subsample(windows: Windows, *, every: int = 1, max_windows: int | None = None) -> Windows:
    """Thin windows deterministically: keep every ``every``-th, then at most ``max_windows`` evenly spaced.

    The flight arrays are shared with ``windows``, not copied.
    """
    for label, value in (("every", every), ("max_windows", max_windows)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1):
            raise ConfigError(f"subsample: {label} must be a positive integer, got {value!r}")
    keep = np.arange(0, len(windows), every)
    if max_windows is not None and len(keep) > max_windows:
        keep = keep[np.linspace(0, len(keep) - 1, max_windows).round().astype(np.int64)]
    return dataclasses.replace(windows, starts=windows.starts[keep], flight_ids=windows.flight_ids[keep])


@dataclasses.dataclass(frozen=True)
class Split:
    """Flight names in each part; no flight is in two parts."""

    train: tuple[str, ...]  # flights the model is fit on (and normalisation computed from)
    val: tuple[str, ...]  # flights for early stopping / model selection
    test: tuple[str, ...]  # held-out flights for the reported metrics

    def to_dict(self) -> dict[str, list[str]]:
        return {"train": list(self.train), "val": list(self.val), "test": list(self.test)}

    @classmethod
    def from_dict(cls, data: dict) -> "Split":
        try:
            return cls(**{part: tuple(str(n) for n in data[part]) for part in ("train", "val", "test")})
        except (KeyError, TypeError) as error:
            raise DataError(f"split: expected lists 'train', 'val', 'test' ({error})") from None


def split_flights(
    names: Sequence[str],
    *,
    seed: int = 0,
    test_fraction: float = 0.1,
    val_fraction: float = 0.1,
    test_names: Sequence[str] | None = None,
    val_names: Sequence[str] | None = None,
    groups: Mapping[str, str] | None = None,
) -> Split:
    """Split flights by name into train / val / test, holding out whole groups.

    ``groups`` maps a flight name to its group (default: every flight its own group; see
    ``group_flights``); a group's flights always land in one part. By default test is
    ``round(test_fraction * n_groups)`` groups (at least 1) drawn with ``seed``, and val is
    ``round(val_fraction * rest)`` of the other groups (at least 1 when there are >= 3 groups).
    ``test_names`` / ``val_names`` fix a part explicitly: each entry a group or a flight (which
    pulls in its whole group). Parts keep the order of ``names``.
    """
    names = [str(n) for n in names]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise DataError(f"split: flight name(s) appear more than once: {', '.join(duplicates)}")
    for label, fraction in (("test_fraction", test_fraction), ("val_fraction", val_fraction)):
        if not 0.0 <= fraction < 1.0:
            raise ConfigError(f"split: {label} must be in [0, 1), got {fraction}")
    group_of = {n: str((groups or {}).get(n, n)) for n in names}
    members = groups_listing(group_of)
    rng = np.random.default_rng(int(seed))
    test = _explicit(test_names, names, group_of, "test")
    val = _explicit(val_names, names, group_of, "val")
    if test is not None and val is not None and set(test) & set(val):
        raise DataError(f"split: group(s) in both test and val: {', '.join(sorted(set(test) & set(val)))}")
    if test is None and test_fraction > 0 and len(members) < 2:
        raise DataError(f"split: test needs at least 2 flights (groups) to hold one out and train on the "
                        f"rest, got {len(members)}: {name_list(names)}")
    if test is None:
        pool = [g for g in sorted(members) if g not in set(val or ())]
        count = max(1, round(test_fraction * len(members))) if test_fraction > 0 else 0
        test = _draw(pool, min(count, len(pool)), rng)
    if val is None:
        pool = [g for g in sorted(members) if g not in set(test)]
        count = max(1 if len(members) >= 3 else 0, round(val_fraction * len(pool))) if val_fraction > 0 else 0
        val = _draw(pool, min(count, len(pool) - 1), rng)
    held = set(test) | set(val)
    train = [n for n in names if group_of[n] not in held]
    if not train:
        parts = {part: [n for n in names if group_of[n] in set(chosen)] for part, chosen in (("test", test), ("val", val))}
        raise DataError(f"split: no flights left for training: all {len(names)} are held out, test "
                        f"{name_list(parts['test'])}, val {name_list(parts['val'])}")
    return Split(
        train=tuple(train),
        val=tuple(n for n in names if group_of[n] in set(val)),
        test=tuple(n for n in names if group_of[n] in set(test)),
    )


def group_flights(names: Sequence[str], origin: Mapping[str, str] | None = None,
                  regex: str | None = None) -> dict[str, str]:
    """Flight name -> group: its origin flight (a segment's log; default itself) with the first
    match of ``regex`` removed. ``'_rep[0-9]+'`` puts every repetition of a trajectory in one group.

    Raises ConfigError (one line) if ``regex`` does not compile.
    """
    try:
        pattern = re.compile(regex) if regex else None
    except re.error as error:
        raise ConfigError(f"--split-by: {regex!r} is not a regular expression ({error})") from None
    origin = origin or {}
    groups = {}
    for name in names:
        flight = origin.get(name, name)
        groups[name] = pattern.sub("", flight, count=1) if pattern else flight
    return groups


def groups_listing(groups: Mapping[str, str]) -> dict[str, list[str]]:
    """Group -> its flight names (in the order of ``groups``), the inverse of ``group_flights``."""
    listing: dict[str, list[str]] = {}
    for name, group in groups.items():
        listing.setdefault(group, []).append(name)
    return listing


def _explicit(chosen: Sequence[str] | None, names: list[str], group_of: dict[str, str], part: str) -> list[str] | None:
    """The groups a --test-flights style list names (each entry a group or a flight name)."""
    if chosen is None:
        return None
    chosen = [str(n) for n in chosen]
    known = set(group_of.values())
    unknown = [n for n in chosen if n not in group_of and n not in known]
    if unknown:
        groups = f"; groups: {', '.join(sorted(known))}" if known != set(names) else ""
        raise DataError(
            f"split: unknown {part} flight(s) {', '.join(unknown)} (available: {', '.join(names)}{groups})"
        )
    return list(dict.fromkeys(group_of[n] if n in group_of else n for n in chosen))


def _draw(pool: list[str], count: int, rng: np.random.Generator) -> list[str]:
    if count <= 0:
        return []
    return [pool[i] for i in rng.permutation(len(pool))[:count]]


def fit_normalization(flights: Sequence[Flight]) -> dict[str, np.ndarray]:
    """Per-channel mean and std of states, commands and targets over ``flights`` (train only).

    Returns float32 arrays state_mean/state_std [12], command_mean/command_std [4],
    target_mean/target_std [6] (targets = body_rate, vel). A (near-)constant channel gets std 1.
    """
    if not flights:
        raise DataError("fit_normalization: no flights")
    states = np.concatenate([f.states for f in flights]).astype(np.float64)
    commands = np.concatenate([f.u for f in flights]).astype(np.float64)
    targets = np.concatenate([states[:, BODY_RATE], states[:, VEL]], axis=1)
    stats = channel_norm({"state": states, "command": commands, "target": targets})
    return {key: value.astype(np.float32) for key, value in stats.items()}


def channel_norm(groups, xp=np) -> dict:
    """``{name}_mean`` and ``{name}_std`` per channel of each group's [N, k] values (the one
    normalisation: ``fit_normalization`` over flights, ``models.common.norm_from_batch`` over a
    batch with ``xp=jax.numpy``); a channel whose std is below ``STD_FLOOR`` relative to
    max(1, |mean|) is constant and gets std 1."""
    stats = {}
    for key, values in groups.items():
        mean, std = xp.mean(values, axis=0), xp.std(values, axis=0)
        constant = std <= STD_FLOOR * xp.maximum(1.0, xp.abs(mean))
        stats[f"{key}_mean"] = mean
        stats[f"{key}_std"] = xp.where(constant, 1.0, std)
    return stats
