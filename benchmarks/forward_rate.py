"""Forward-pass rate of End2End-TCN at the Table II sizes, against this machine's matmul rate.

    python -m benchmarks.forward_rate [--quick] [--json PATH] [--sizes 5,8,10,12]

Per size: parameters, FLOPs per window (XLA cost analysis of the compiled batch-1 forward pass),
batch-1 latency (median and p99 over >= 200 calls after warm-up), batch-256 throughput and its
GFLOP/s as a fraction of a float32 2048^3 matmul measured in the same run. P = 64, F = 90.
``--quick`` trims the big sizes (fewer calls; size 12 at batch 256 skipped) to stay within ~3 min
on a 2-core CPU.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import common  # noqa: E402
from quadtcn.models import build, default_config, param_count  # noqa: E402

SIZES = ("5", "8", "10", "12")
BATCH = 256


def plan(size: str, quick: bool, calls: int) -> dict:
    """How much to measure for a size: batch-1 calls, batch-256 calls (0 = skip)."""
    if not quick:
        return {"batch1_calls": calls, "batch256_calls": 3 if size in ("10", "12") else 5}
    return {"batch1_calls": calls, "batch256_calls": {"8": 3, "10": 1, "12": 0}.get(size, 5)}


def measure_size(size: str, matmul, *, batch1_calls: int, batch256_calls: int, batch: int = BATCH,
                 past: int = common.PAST_STEPS, future: int = common.FUTURE_STEPS) -> dict:
    """One row of the table for End2End-TCN of ``size``; matmul() times one reference matmul (GFLOP/s).

    fraction_of_matmul is the median over batch-256 calls of (call GFLOP/s) / (GFLOP/s of the matmul
    timed just before that call).
    """
    config = default_config("end2end_tcn", size=size)
    model = build("end2end_tcn", config)
    big = {k: jnp.asarray(v) for k, v in common.synthetic_batch(batch, past, future).items()}
    one = {k: v[:1] for k, v in big.items()}
    variables = model.init(jax.random.PRNGKey(0), big)
    forward = jax.jit(lambda v, b: model.predict(v, b))
    fn1, flops = common.compile_with_flops(forward, variables, one)
    t1 = common.time_calls(lambda: fn1(variables, one), batch1_calls, warmup=3)
    row = {"name": size, "params": param_count("end2end_tcn", config), "flops_per_window": flops,
           "batch1_hz_median": 1.0 / common.median(t1), "batch1_ms_median": 1e3 * common.median(t1),
           "batch1_p99_ms": 1e3 * common.p99(t1), "batch1_calls": batch1_calls,
           "batch256_windows_per_s": None, "batch256_gflops": None, "matmul_gflops_adjacent": None,
           "fraction_of_matmul": None,
           "batch256_calls": batch256_calls}
    if batch256_calls:
        fn_big = forward.lower(variables, big).compile()
        tb, mm = common.interleaved(lambda: fn_big(variables, big), batch256_calls, matmul)
        rate = batch / common.median(tb)
        row["batch256_windows_per_s"] = rate
        row["batch256_gflops"] = rate * flops / 1e9
        row["matmul_gflops_adjacent"] = common.median(mm)
        row["fraction_of_matmul"] = common.median(batch * flops / 1e9 / tb / mm)
    return row


COLUMNS = [("name", "size", "s"), ("params", "params", ","), ("flops_per_window", "FLOP/window", ".3g"),
           ("batch1_hz_median", "batch-1 Hz (median)", ".0f"), ("batch1_p99_ms", "batch-1 p99 ms", ".2f"),
           ("batch256_windows_per_s", "batch-256 windows/s", ".0f"), ("batch256_gflops", "batch-256 GFLOP/s", ".1f"),
           ("matmul_gflops_adjacent", "matmul GFLOP/s (adjacent)", ".0f"),
           ("fraction_of_matmul", "fraction of matmul", ".2f")]


def run(sizes=SIZES, *, quick: bool = False, calls: int = 200, batch: int = BATCH, past: int = common.PAST_STEPS,
        future: int = common.FUTURE_STEPS, matmul_n: int = 2048) -> dict:
    """All measurements as the JSON document."""
    common.configure()
    out = common.header()
    matmul = common.matmul_program(matmul_n)
    out["matmul_gflops"] = common.median([matmul() for _ in range(7)])
    out["past_steps"], out["future_steps"], out["batch"], out["quick"] = past, future, batch, quick
    out["sizes"] = [measure_size(s, matmul, batch=batch, past=past, future=future, **plan(s, quick, calls))
                    for s in sizes]
    out["matmul_gflops_after"] = common.median([matmul() for _ in range(7)])  # drift check (machine load)
    return out


def report(out: dict) -> str:
    lines = [common.title(out),
             f"float32 matmul {out['matmul_gflops']:.1f} GFLOP/s (after: {out['matmul_gflops_after']:.1f}); "
             f"P={out['past_steps']} F={out['future_steps']}", "",
             common.markdown_table(out["sizes"], COLUMNS)]
    return "\n".join(lines)


def main(argv=None) -> dict:
    parser = common.parser(__doc__, "trim the big sizes (<= 3 min on 2 CPU cores)")
    parser.add_argument("--sizes", default=",".join(SIZES), help="comma-separated End2End-TCN sizes")
    parser.add_argument("--calls", type=int, default=200, help="batch-1 calls per size (>= 200 for the table)")
    parser.add_argument("--batch", type=int, default=BATCH, help="throughput batch size")
    parser.add_argument("--matmul-n", type=int, default=2048, help="side of the reference matmul")
    args = parser.parse_args(argv)
    out = run(common.comma_list(args.sizes), quick=args.quick, calls=args.calls, batch=args.batch,
              past=args.past, future=args.future, matmul_n=args.matmul_n)
    return common.finish(out, report, "forward_rate", argv, args.json)


if __name__ == "__main__":
    main(sys.argv[1:])
