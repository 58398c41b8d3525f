"""Shared helpers of the speed programs: the machine's matmul rate, timing, synthetic windows, JSON.

Every timing blocks on the result (``jax.block_until_ready``) after a warm-up call that compiles,
and reports the median (and p99 where asked) of repeated calls.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

# Window geometry of every benchmark (the paper: P = 64 past samples, F = 90 future steps at 100 Hz).
PAST_STEPS = 64
FUTURE_STEPS = 90


def configure() -> None:
    """Float32 matmuls at full precision on accelerators (TF32 would inflate GPU rates)."""
    jax.config.update("jax_default_matmul_precision", "highest")


def machine() -> str:
    """One line naming the host: CPU model, core count, OS."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}"


def device() -> str:
    """The JAX backend and device kind, e.g. 'cpu: cpu' or 'gpu: NVIDIA H100 80GB HBM3'."""
    d = jax.devices()[0]
    return f"{jax.default_backend()}: {d.device_kind}"


def load_average() -> float | None:
    """The 1-minute load average (None where the OS does not report one)."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


def block(x):
    return jax.block_until_ready(x)


def time_calls(fn: Callable[[], Any], calls: int, *, warmup: int = 2) -> np.ndarray:
    """[calls] seconds of each ``fn()`` (blocked on), after ``warmup`` untimed calls."""
    for _ in range(warmup):
        block(fn())
    out = np.empty(calls)
    for i in range(calls):
        start = time.perf_counter()
        block(fn())
        out[i] = time.perf_counter() - start
    return out


def median(times) -> float:
    return float(statistics.median(list(times)))


def p99(times) -> float:
    return float(np.percentile(np.asarray(times), 99))


def time_within(fn: Callable[[], Any], *, min_calls: int = 3, max_calls: int = 50, seconds: float = 2.0,
                warmup: int = 1) -> np.ndarray:
    """Seconds per call over at least ``min_calls`` calls, more while within ``seconds`` (at most max_calls)."""
    for _ in range(warmup):
        block(fn())
    out, start = [], time.perf_counter()
    while len(out) < max_calls and (len(out) < min_calls or time.perf_counter() - start < seconds):
        t = time.perf_counter()
        block(fn())
        out.append(time.perf_counter() - t)
    return np.asarray(out)


def matmul_program(n: int = 2048) -> Callable[[], float]:
    """A function timing ONE float32 n x n @ n x n product; returns its GFLOP/s (compiled, warmed up)."""
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(1), (n, n), jnp.float32)
    dot = jax.jit(jnp.dot)
    for _ in range(2):
        block(dot(a, b))

    def once() -> float:
        start = time.perf_counter()
        block(dot(a, b))
        return 2.0 * n**3 / (time.perf_counter() - start) / 1e9

    return once


def matmul_gflops(n: int = 2048, repeats: int = 7) -> float:
    """This machine's float32 matrix-product rate, GFLOP/s: median over ``repeats`` n x n @ n x n."""
    once = matmul_program(n)
    return median([once() for _ in range(repeats)])


def interleaved(fn: Callable[[], Any], calls: int, matmul: Callable[[], float], *, warmup: int = 1):
    """(seconds per fn call [calls], matmul GFLOP/s [calls]) with one matmul timed right before each call.

    On a shared machine the load drifts; pairing each call with an adjacent matmul lets the
    ratio of the two rates cancel most of that drift.
    """
    for _ in range(warmup):
        block(fn())
    seconds, rates = np.empty(calls), np.empty(calls)
    for i in range(calls):
        rates[i] = matmul()
        start = time.perf_counter()
        block(fn())
        seconds[i] = time.perf_counter() - start
    return seconds, rates


def compile_with_flops(fn: Callable, *args):
    """(compiled executable of jit(fn) for args, its FLOPs per call from XLA's cost analysis)."""
    fn = fn if hasattr(fn, "lower") else jax.jit(fn)
    compiled = fn.lower(*args).compile()
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):  # older jax returned one dict per device
        cost = cost[0]
    return compiled, float((cost or {}).get("flops", float("nan")))


def synthetic_batch(batch: int, past: int = PAST_STEPS, future: int = FUTURE_STEPS, seed: int = 0) -> dict:
    """A batch with the keys of ``quadtcn.models.base``: near-hover states, commands around hover.

    Speed does not depend on the values; they are kept physical so rollouts stay finite.
    """
    from quadtcn import vehicles

    rng = np.random.default_rng(seed)
    steps = past + future
    states = np.zeros((batch, steps, 12), np.float32)
    states[..., 0:3] = rng.normal(0, 0.05, (batch, steps, 3))
    states[..., 3:6] = rng.normal(0, 1.0, (batch, steps, 3))
    states[..., 6:9] = rng.normal(0, 0.2, (batch, steps, 3))
    states[..., 9:12] = rng.normal(0, 0.3, (batch, steps, 3))
    hover = vehicles.PELICAN.hover_command()
    commands = (hover + rng.normal(0, 2.0, (batch, steps, 4))).astype(np.float32)
    inputs = np.concatenate([states, commands], axis=2)
    inputs[:, past:, :12] = 0.0
    return {
        "inputs": inputs,
        "past_states": states[:, :past],
        "past_commands": commands[:, :past],
        "future_commands": commands[:, past:],
        "last_state": states[:, past - 1],
        "future_states": states[:, past:],
        "targets": np.concatenate([states[:, past:, 6:9], states[:, past:, 9:12]], axis=2),
    }


def header() -> dict[str, Any]:
    """Fields every benchmark JSON starts with: the commit and the machine (``stamp`` adds the command)."""
    return {"commit": git_commit(), "machine": machine(), "device": device(),
            "date": datetime.datetime.now().isoformat(timespec="seconds"), "load_average": load_average()}


def stamp(out: dict[str, Any], program: str, argv: list[str] | None) -> dict[str, Any]:
    """``out`` with the program's name and the command line that ran it (``benchmarks.tables`` reads both)."""
    args = sys.argv[1:] if argv is None else list(argv)
    out.update(program=program, command=" ".join([f"python -m benchmarks.{program}", *args]))
    return out


def finish(out: dict[str, Any], report: Callable[[dict], str], program: str, argv: list[str] | None,
           json_path: str | os.PathLike | None) -> dict[str, Any]:
    """A program's last step: print its report, stamp the program and command, write the JSON."""
    print(report(out))
    stamp(out, program, argv)
    write_json(json_path, out)
    return out


def git_commit() -> str | None:
    """The checkout's short commit (with "+dirty" for uncommitted changes), or None outside git."""
    from quadtcn.provenance import git_state  # the runs' provenance reads the same two facts

    commit, dirty = git_state()
    return (commit[:7] + ("+dirty" if dirty else "")) or None


def window_header(past: int, future: int, quick: bool) -> dict[str, Any]:
    """``configure()``, then the header fields plus the window geometry and --quick, for a window benchmark."""
    configure()
    return {**header(), "past_steps": past, "future_steps": future, "quick": quick}


def title(out: dict[str, Any]) -> str:
    """The first line of a report: date, machine, device, load."""
    return f"{out['date']}  {out['machine']}  [{out['device']}]  load {out['load_average']}"


def parser(doc: str, quick_help: str) -> argparse.ArgumentParser:
    """The flags every window benchmark shares: --quick, --json, --past, --future."""
    p = argparse.ArgumentParser(description=doc.split("\n")[0])
    p.add_argument("--quick", action="store_true", help=quick_help)
    p.add_argument("--json", metavar="PATH", help="write the results here")
    p.add_argument("--past", type=int, default=PAST_STEPS)
    p.add_argument("--future", type=int, default=FUTURE_STEPS)
    return p


def comma_list(text: str, kind=str) -> tuple:
    """The non-empty items of a comma-separated flag value, each converted by ``kind``."""
    return tuple(kind(item) for item in text.split(",") if item)


def write_json(path: str | os.PathLike | None, data: dict) -> None:
    if path is None:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2))


def markdown_table(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    """A markdown table: columns are (key, title, format spec)."""
    lines = ["| " + " | ".join(title for _, title, _ in columns) + " |",
             "| " + " | ".join("---" for _ in columns) + " |"]
    for row in rows:
        cells = []
        for key, _, spec in columns:
            value = row.get(key)
            cells.append("-" if value is None else format(value, spec))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
