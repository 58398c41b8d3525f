"""Rollout rate: the physics model and every hybrid predicting F = 90 steps, jit-compiled and vmapped.

    python -m benchmarks.rollout_rate [--quick] [--json PATH] [--batches 1,256,4096]

Models: ``physics`` (diffrax RK4, one interval per step) and the hybrids motor, accel_error,
combined (stepped TCN: one position per rollout step, warmed on the past window) and lstm, each
at the "quick" size and at Table II's 5-layer size ("5"), labelled ``name@size``.
windows/s = batch / median seconds per ``predict`` call. ``--quick`` skips batch 4096 for the
hybrids (physics keeps it) and times fewer calls.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import common  # noqa: E402
from quadtcn.models import build, default_config  # noqa: E402

HYBRIDS = ("motor_hybrid", "accel_error_hybrid", "combined_hybrid", "lstm_hybrid")
HYBRID_SIZES = ("quick", "5")
BATCHES = (1, 256, 4096)


def cases(batches, *, quick: bool, hybrids=HYBRIDS, sizes=HYBRID_SIZES) -> list[tuple[str, str | None, int]]:
    """(model, size or None, batch) to measure, in table order."""
    out = [("physics", None, b) for b in batches]
    for size in sizes:
        for name in hybrids:
            out += [(name, size, b) for b in batches if not (quick and b > 256)]
    return out


def measure(name: str, size: str | None, batch: int, *, seconds: float, future: int = common.FUTURE_STEPS,
            past: int = common.PAST_STEPS) -> dict:
    """One row: windows/s of jit(model.predict) on ``batch`` windows (median over calls)."""
    model = build(name, default_config(name, size=size))
    data = {k: jnp.asarray(v) for k, v in common.synthetic_batch(batch, past, future).items()}
    variables = model.init(jax.random.PRNGKey(0), data)
    fn = jax.jit(lambda v, b: model.predict(v, b))
    start = time.perf_counter()
    common.block(fn(variables, data))
    compile_s = time.perf_counter() - start
    times = common.time_within(lambda: fn(variables, data), min_calls=3, max_calls=200, seconds=seconds, warmup=1)
    label = name if size is None else f"{name}@{size}"
    return {"model": label, "name": name, "size": size, "batch": batch,
            "windows_per_s": batch / common.median(times), "ms_per_call": 1e3 * common.median(times),
            "calls": len(times), "compile_s": compile_s}


COLUMNS = [("model", "model", "s"), ("batch", "batch", "d"), ("windows_per_s", "windows/s", ",.0f"),
           ("ms_per_call", "ms/call", ".2f")]


def run(batches=BATCHES, *, quick: bool = False, hybrids=HYBRIDS, sizes=HYBRID_SIZES,
        future: int = common.FUTURE_STEPS, past: int = common.PAST_STEPS, seconds: float | None = None) -> dict:
    out = common.window_header(past, future, quick)
    seconds = seconds if seconds is not None else (1.0 if quick else 4.0)
    out["rollouts"] = [measure(n, s, b, seconds=seconds, future=future, past=past)
                       for n, s, b in cases(batches, quick=quick, hybrids=hybrids, sizes=sizes)]
    return out


def report(out: dict) -> str:
    return "\n".join([common.title(out),
                      f"P={out['past_steps']} F={out['future_steps']}", "",
                      common.markdown_table(out["rollouts"], COLUMNS)])


def main(argv=None) -> dict:
    parser = common.parser(__doc__, "skip batch 4096 for hybrids, fewer calls")
    parser.add_argument("--batches", default=",".join(map(str, BATCHES)), help="comma-separated batch sizes")
    parser.add_argument("--models", default=",".join(HYBRIDS), help="comma-separated hybrids (physics always runs)")
    parser.add_argument("--sizes", default=",".join(HYBRID_SIZES), help="comma-separated hybrid sizes")
    parser.add_argument("--seconds", type=float, default=None,
                        help="seconds of timed calls per case, at least 3 calls (default 4, quick 1)")
    args = parser.parse_args(argv)
    out = run(common.comma_list(args.batches, int), quick=args.quick, hybrids=common.comma_list(args.models),
              sizes=common.comma_list(args.sizes), future=args.future, past=args.past, seconds=args.seconds)
    return common.finish(out, report, "rollout_rate", argv, args.json)


if __name__ == "__main__":
    main(sys.argv[1:])
