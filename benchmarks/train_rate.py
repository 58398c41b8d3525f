"""Training rate of End2End-TCN (Table II's 5-layer size) through quadtcn.train's compiled step.

    python -m benchmarks.train_rate [--quick] [--json PATH] [--size 5] [--steps N]

samples/s and train GFLOP/s (XLA cost analysis of the compiled K = 1 train step, as a fraction of a
float32 2048^3 matmul measured in the same run), and the wall time of ``steps`` train steps for
K = 1, 2, 4, 8 vmapped ensemble members (one jit-compiled program each; compile and one warm-up
step excluded). Uses the step ``quadtcn.train.fit`` runs (same optimiser, loss, vmap over members).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import common  # noqa: E402
from quadtcn import train  # noqa: E402
from quadtcn.models import build, common as model_common, default_config  # noqa: E402

ENSEMBLE = (1, 2, 4, 8)


def member_program(model, train_config: train.TrainConfig, k: int, batch: dict):
    """(step(state) -> (state, loss), initial state, compiled-step FLOPs) for K = k members."""
    norm = model_common.norm_from_batch(batch)
    program = train.step_program(model, None, train_config, range(k), batch, norm, total_steps=1_000)
    data = {key: jnp.asarray(v) for key, v in batch.items()}
    args = (data, program.target_std, program.weights)
    compiled, flops = common.compile_with_flops(program.step, program.state, *args)
    return (lambda s: compiled(s, *args)), program.state, flops


def time_steps(step, state, steps: int, matmul=None):
    """Seconds of each of ``steps`` consecutive train steps after one untimed (compiling) step.

    Returns (seconds [steps], matmul GFLOP/s [steps] timed just before each step, or None).
    """
    state, loss = step(state)
    common.block(loss)
    seconds, rates = np.empty(steps), np.empty(steps)
    for i in range(steps):
        if matmul is not None:
            rates[i] = matmul()
        start = time.perf_counter()
        state, loss = step(state)
        common.block((state["params"], loss))
        seconds[i] = time.perf_counter() - start
    return seconds, (rates if matmul is not None else None)


def run(*, quick: bool = False, size: str = "5", batch_size: int = 256, steps: int | None = None,
        ensemble=ENSEMBLE, past: int = common.PAST_STEPS, future: int = common.FUTURE_STEPS,
        matmul_n: int = 2048) -> dict:
    """All measurements as the JSON document. fraction_of_matmul: median over the K = 1 steps of
    (step GFLOP/s) / (GFLOP/s of the matmul timed just before that step)."""
    common.configure()
    steps = steps or (2 if quick else 5)
    out = common.header()
    matmul = common.matmul_program(matmul_n)
    out["matmul_gflops"] = common.median([matmul() for _ in range(7)])
    model = build("end2end_tcn", default_config("end2end_tcn", size=size))
    train_config = train.TrainConfig(batch_size=batch_size)
    batch = common.synthetic_batch(batch_size, past, future)
    out.update(model="end2end_tcn", size=size, batch_size=batch_size, steps=steps, past_steps=past,
               future_steps=future, quick=quick)
    rows, fraction = [], None
    for k in ensemble:
        step, state, flops = member_program(model, train_config, k, batch)
        seconds, rates = time_steps(step, state, steps, matmul if k == 1 else None)
        wall = float(seconds.sum())
        rows.append({"k": k, "wall_s": wall, "step_flops": flops, "samples_per_s": k * batch_size * steps / wall,
                     "gflops": flops * steps / wall / 1e9})
        if rates is not None:
            fraction = common.median(flops / 1e9 / seconds / rates)
            rows[-1]["matmul_gflops_adjacent"] = common.median(rates)
    base = rows[0] if rows[0]["k"] == 1 else None
    for row in rows:
        row["wall_vs_k1"] = row["wall_s"] / base["wall_s"] if base else None
    out["ensemble"] = rows
    if base:
        out["samples_per_s"] = batch_size * steps / base["wall_s"]
        out["train_gflops"] = base["gflops"]
        out["step_flops"] = base["step_flops"]
        out["matmul_gflops_adjacent"] = base["matmul_gflops_adjacent"]
        out["fraction_of_matmul"] = fraction
    else:
        out["samples_per_s"] = out["train_gflops"] = out["step_flops"] = out["fraction_of_matmul"] = None
        out["matmul_gflops_adjacent"] = None
    out["matmul_gflops_after"] = common.median([matmul() for _ in range(7)])
    return out


COLUMNS = [("k", "K members", "d"), ("wall_s", "wall s", ".2f"), ("wall_vs_k1", "wall / wall(K=1)", ".2f"),
           ("samples_per_s", "member-samples/s", ",.0f"), ("gflops", "GFLOP/s", ".1f")]


def report(out: dict) -> str:
    fmt = lambda x, spec: "-" if x is None else format(x, spec)  # noqa: E731
    return "\n".join([
        common.title(out),
        f"End2End-TCN size {out['size']}, batch {out['batch_size']}, {out['steps']} timed steps; float32 matmul "
        f"{out['matmul_gflops']:.1f} GFLOP/s (after: {out['matmul_gflops_after']:.1f})",
        f"K=1: {fmt(out['samples_per_s'], ',.0f')} samples/s, {fmt(out['train_gflops'], '.1f')} GFLOP/s "
        f"= {fmt(out['fraction_of_matmul'], '.2f')} of the adjacent matmul "
        f"({fmt(out['matmul_gflops_adjacent'], '.0f')} GFLOP/s) "
        f"({fmt(out['step_flops'], '.3g')} FLOP per step)", "",
        common.markdown_table(out["ensemble"], COLUMNS)])


def main(argv=None) -> dict:
    parser = common.parser(__doc__, "2 timed steps per K (<= 3 min on 2 CPU cores)")
    parser.add_argument("--size", default="5", help="End2End-TCN size")
    parser.add_argument("--batch", type=int, default=256, help="windows per step")
    parser.add_argument("--steps", type=int, default=None, help="timed steps per K (default 5, quick 2)")
    parser.add_argument("--ensemble", default=",".join(map(str, ENSEMBLE)), help="comma-separated K values")
    parser.add_argument("--matmul-n", type=int, default=2048, help="side of the reference matmul")
    args = parser.parse_args(argv)
    out = run(quick=args.quick, size=args.size, batch_size=args.batch, steps=args.steps,
              ensemble=common.comma_list(args.ensemble, int), past=args.past, future=args.future,
              matmul_n=args.matmul_n)
    return common.finish(out, report, "train_rate", argv, args.json)


if __name__ == "__main__":
    main(sys.argv[1:])
